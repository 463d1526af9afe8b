//! `teleop-sim demo`: the whole system on one machine. Starts teleop-server
//! and teleop-client as two OS processes talking Zenoh over loopback TCP (a
//! free port), runs the injection scenario with the simulated operator for
//! `--duration`, relays the client's status line, stops the server
//! (SIGTERM: Hold, ramp down, records flushed), then prints a summary (also
//! as one JSON object with --json) and writes the plots.
//!
//! teleop-sim does not link the server or the client: it runs their
//! binaries, found next to its own executable. Under `cargo run` (the
//! environment variable CARGO is set) it first builds them with the same
//! profile, so `cargo run --release -p teleop-sim -- demo` works from a
//! fresh clone.
//!
//! With `--t1`/`--t2` (and `--jitter`, `--loss`, `--link-proto`,
//! `--delay-step`) the client reaches the server through the delay relay of
//! `teleop-sim link`, run in this process: client -> relay -> server. Both
//! sides measure the one-way delays they experience from the wall-clock stamps
//! of the messages (one host: one clock), and the summary sets them beside the
//! configured ones.
//!
//! Exit status: 0 when the handshake was accepted and the session ran, 3
//! when it was refused (after the summary), 1 when a process failed.

use super::ConfigSource;
use anyhow::{anyhow, bail, Context};
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, IsTerminal, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use teleop_sim::plot::{plot_panels, Panel, Series};
use teleop_sim::record::{read_csv, Row};
use teleop_sim::relay::{self, LinkParams, Proto, RelayConfig, RelayHandle};
use teleop_sim::transparency::session_metrics;

/// How far a measured one-way delay may be from the configured one and
/// still agree: 5 % of the configured delay or 1 ms, whichever is larger.
pub const DELAY_AGREEMENT_REL: f64 = 0.05;
pub const DELAY_AGREEMENT_ABS_S: f64 = 1e-3;

/// Whether a measured delay agrees with the configured one.
pub fn delay_agrees(configured_s: f64, measured_s: f64) -> bool {
    (measured_s - configured_s).abs()
        <= (DELAY_AGREEMENT_REL * configured_s).max(DELAY_AGREEMENT_ABS_S)
}

/// A change of the relay's delays during the run: `AT_S:T1_S:T2_S`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DelayStep {
    /// Seconds after the client starts.
    pub at_s: f64,
    pub t1_s: f64,
    pub t2_s: f64,
}

impl std::str::FromStr for DelayStep {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        let parts: Vec<&str> = text.split(':').collect();
        let [at, t1, t2] = parts.as_slice() else {
            return Err(format!(
                "{text:?}: expected AT_S:T1_S:T2_S (seconds after the client starts, then the new one-way delays)"
            ));
        };
        let num = |what: &str, v: &str| -> Result<f64, String> {
            let x: f64 = v
                .trim()
                .parse()
                .map_err(|_| format!("{text:?}: {what} {v:?} is not a number"))?;
            if x.is_finite() && (0.0..=60.0).contains(&x) {
                Ok(x)
            } else {
                Err(format!("{text:?}: {what} {v} must be within 0..=60 s"))
            }
        };
        Ok(DelayStep {
            at_s: num("AT_S", at)?,
            t1_s: num("T1_S", t1)?,
            t2_s: num("T2_S", t2)?,
        })
    }
}

#[derive(clap::Args, Debug)]
pub struct Args {
    #[command(flatten)]
    pub source: ConfigSource,
    /// Length of the session [s] (the injection takes about 10 s).
    #[arg(long, default_value_t = 15.0, value_name = "SECONDS")]
    pub duration: f64,
    /// Directory for the records (server.csv, client.csv), the logs and the plots.
    #[arg(long, default_value = "demo-out", value_name = "DIR")]
    pub out: PathBuf,
    /// Print the summary as one JSON object on stdout as well.
    #[arg(long)]
    pub json: bool,
    /// Loopback TCP port for the server [default: a free one].
    #[arg(long)]
    pub port: Option<u16>,
    /// Config override for both sides, KEY=VALUE (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Start the server with --allow-unstable (accepts gains that fail the check).
    #[arg(long)]
    pub allow_unstable: bool,
    /// Busy-wait before each loop deadline [us], both loops [default: the binaries'].
    #[arg(long, value_name = "US")]
    pub spin_us: Option<f64>,
    /// Run both loop threads SCHED_FIFO at this priority (1-99; 0 = normal
    /// scheduling). Without the privilege (CAP_SYS_NICE or an rtprio limit)
    /// the binaries warn in their logs and run normally. On a 2-core VM it
    /// cut overruns about three-fold at 10 kHz.
    #[arg(long, value_name = "PRIORITY", default_value_t = 50,
          value_parser = clap::value_parser!(i32).range(0..=99))]
    pub rt_priority: i32,
    /// Directory with teleop-server and teleop-client [default: next to this executable].
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// One-way delay master -> slave added by the relay [s]. Any of the
    /// link flags puts the relay between the client and the server.
    #[arg(long, value_name = "SECONDS")]
    pub t1: Option<f64>,
    /// One-way delay slave -> master added by the relay [s].
    #[arg(long, value_name = "SECONDS")]
    pub t2: Option<f64>,
    /// Half-width of the relay's uniform jitter, both directions [s].
    #[arg(long, value_name = "SECONDS")]
    pub jitter: Option<f64>,
    /// Relay drop probability per datagram, each direction (UDP only).
    #[arg(long, value_name = "FRACTION")]
    pub loss: Option<f64>,
    /// Zenoh transport between the sites, and the relay's protocol.
    #[arg(long, value_enum, default_value_t = Proto::Tcp)]
    pub link_proto: Proto,
    /// Change the relay's delays during the run: AT_S:T1_S:T2_S, seconds
    /// after the client starts (repeatable). Raising them above the
    /// certified T puts the server in Hold.
    #[arg(long = "delay-step", value_name = "AT_S:T1_S:T2_S")]
    pub delay_steps: Vec<DelayStep>,
    /// Seed of the relay's jitter and loss draws.
    #[arg(long, default_value_t = 1)]
    pub link_seed: u64,
}

impl Args {
    /// The relay's starting settings, when any link flag asks for one.
    fn link_params(&self) -> Option<LinkParams> {
        let wanted = self.t1.is_some()
            || self.t2.is_some()
            || self.jitter.is_some()
            || self.loss.is_some()
            || self.link_proto == Proto::Udp
            || !self.delay_steps.is_empty();
        wanted.then(|| LinkParams {
            t1_s: self.t1.unwrap_or(0.0),
            t2_s: self.t2.unwrap_or(0.0),
            jitter_s: self.jitter.unwrap_or(0.0),
            loss: self.loss.unwrap_or(0.0),
        })
    }
}

fn exe_name(name: &str) -> String {
    format!("{name}{}", std::env::consts::EXE_SUFFIX)
}

/// Build the two binaries with this executable's profile when run by cargo.
fn build_binaries(bin_dir: &Path) -> anyhow::Result<()> {
    let Ok(cargo) = std::env::var("CARGO") else {
        return Ok(());
    };
    let manifest = Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .map(|ws| ws.join("Cargo.toml"))
        .filter(|p| p.is_file());
    let release = bin_dir.file_name().is_some_and(|n| n == "release");
    let mut cmd = Command::new(&cargo);
    cmd.arg("build");
    if release {
        cmd.arg("--release");
    }
    if let Some(m) = &manifest {
        cmd.arg("--manifest-path").arg(m);
    }
    cmd.args(["-p", "teleop-server", "-p", "teleop-client"]);
    teleop_sim::cargo_env::remove_inherited_cargo_env(&mut cmd);
    eprintln!(
        "demo: building teleop-server and teleop-client first ({} build{} -p teleop-server -p teleop-client)",
        cargo,
        if release { " --release" } else { "" }
    );
    let status = cmd
        .stdout(Stdio::null())
        .status()
        .with_context(|| format!("cannot run {cargo}"))?;
    if !status.success() {
        bail!("building teleop-server and teleop-client failed ({status})");
    }
    Ok(())
}

fn free_port(proto: Proto) -> anyhow::Result<u16> {
    Ok(match proto {
        Proto::Tcp => std::net::TcpListener::bind("127.0.0.1:0")
            .context("no free loopback TCP port")?
            .local_addr()?
            .port(),
        Proto::Udp => std::net::UdpSocket::bind("127.0.0.1:0")
            .context("no free loopback UDP port")?
            .local_addr()?
            .port(),
    })
}

/// Copy a child's stderr to `log`; report when a line contains `marker`,
/// and hand lines starting with `[` (status lines) to `status`.
fn pump_stderr(
    from: impl Read + Send + 'static,
    log: PathBuf,
    marker: Option<&'static str>,
    ready: Option<mpsc::Sender<()>>,
    status: Option<mpsc::Sender<String>>,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let mut file =
        std::fs::File::create(&log).with_context(|| format!("cannot create {}", log.display()))?;
    Ok(std::thread::spawn(move || {
        for line in BufReader::new(from).lines().map_while(Result::ok) {
            let _ = writeln!(file, "{line}");
            if let (Some(m), Some(tx)) = (marker, &ready) {
                if line.contains(m) {
                    let _ = tx.send(());
                }
            }
            if let Some(tx) = &status {
                if line.starts_with('[') {
                    let _ = tx.send(line);
                }
            }
        }
    }))
}

fn read_stdout(child: &mut Child) -> std::thread::JoinHandle<String> {
    let mut out = child.stdout.take();
    std::thread::spawn(move || {
        let mut s = String::new();
        if let Some(o) = out.as_mut() {
            let _ = o.read_to_string(&mut s);
        }
        s
    })
}

/// Wait for `child` up to `timeout`; kill it after that.
fn wait_bounded(child: &mut Child, timeout: Duration) -> anyhow::Result<std::process::ExitStatus> {
    let start = Instant::now();
    loop {
        if let Some(s) = child.try_wait()? {
            return Ok(s);
        }
        if start.elapsed() > timeout {
            let _ = child.kill();
            return Ok(child.wait()?);
        }
        std::thread::sleep(Duration::from_millis(20));
    }
}

fn terminate(child: &Child) {
    // SAFETY: kill(2) on a child we started and have not reaped.
    unsafe {
        libc::kill(child.id() as libc::pid_t, libc::SIGTERM);
    }
}

/// The last JSON object printed on a child's stdout.
fn last_json(stdout: &str) -> Option<Value> {
    stdout
        .lines()
        .rev()
        .find_map(|l| serde_json::from_str::<Value>(l.trim()).ok())
}

fn tail(path: &Path, n: usize) -> String {
    let text = std::fs::read_to_string(path).unwrap_or_default();
    let lines: Vec<&str> = text.lines().collect();
    lines[lines.len().saturating_sub(n)..].join("\n")
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let (code, summary) = session(&a)?;
    print_text(&summary);
    if a.json {
        println!("{summary}");
    }
    Ok(code)
}

/// Run one demo session; returns the exit status and the summary object.
pub fn session(a: &Args) -> anyhow::Result<(i32, Value)> {
    if !(a.duration.is_finite() && a.duration > 0.0 && a.duration <= 3600.0) {
        bail!("--duration {}: must be between 0 and 3600 s", a.duration);
    }
    // Load once here, so a bad config is reported before anything starts.
    let cfg = a.source.load(Some("loopback"))?.with_overrides(&a.set)?;
    let link = a.link_params();
    if let Some(p) = &link {
        let mut c = RelayConfig::new(
            a.link_proto,
            ([127, 0, 0, 1], 0).into(),
            ([127, 0, 0, 1], 0).into(),
        );
        c.params = *p;
        c.validate().map_err(|e| anyhow!("{e}"))?;
        for st in &a.delay_steps {
            if st.at_s >= a.duration {
                bail!(
                    "--delay-step at {} s: after the end of the {} s session",
                    st.at_s,
                    a.duration
                );
            }
        }
    }
    let bin_dir = match &a.bin_dir {
        Some(d) => d.clone(),
        None => std::env::current_exe()?
            .parent()
            .ok_or_else(|| anyhow!("the executable has no directory"))?
            .to_path_buf(),
    };
    if a.bin_dir.is_none() {
        build_binaries(&bin_dir)?;
    }
    let server_bin = bin_dir.join(exe_name("teleop-server"));
    let client_bin = bin_dir.join(exe_name("teleop-client"));
    for b in [&server_bin, &client_bin] {
        if !b.is_file() {
            bail!(
                "{} not found: build it with `cargo build --release -p teleop-server -p teleop-client` \
                 (or run the demo through cargo, which does that)",
                b.display()
            );
        }
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let port = match a.port {
        Some(p) => p,
        None => free_port(a.link_proto)?,
    };
    let endpoint = format!("{}/127.0.0.1:{port}", a.link_proto);
    let mut common: Vec<String> = vec!["--rig".into(), "demo".into()];
    match (&a.source.config, &a.source.preset) {
        (Some(p), _) => {
            common.push("--config".into());
            common.push(p.display().to_string());
        }
        (None, p) => {
            common.push("--preset".into());
            common.push(p.clone().unwrap_or_else(|| "loopback".into()));
        }
    }
    for s in &a.set {
        common.push("--set".into());
        common.push(s.clone());
    }
    if let Some(s) = a.spin_us {
        common.push("--spin-us".into());
        common.push(s.to_string());
    }
    if a.rt_priority > 0 {
        common.push("--rt-priority".into());
        common.push(a.rt_priority.to_string());
    }
    let preset_label = common[3].clone();

    // Server.
    let server_csv = a.out.join("server.csv");
    let client_csv = a.out.join("client.csv");
    let mut cmd = Command::new(&server_bin);
    cmd.args(["--listen", &endpoint])
        .args(&common)
        .arg("--record")
        .arg(&server_csv)
        .arg("--json");
    if a.allow_unstable {
        cmd.arg("--allow-unstable");
    }
    let mut server = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start {}", server_bin.display()))?;
    let server_out = read_stdout(&mut server);
    let (ready_tx, ready_rx) = mpsc::channel();
    let server_log = a.out.join("server.log");
    let server_err = pump_stderr(
        server
            .stderr
            .take()
            .ok_or_else(|| anyhow!("no server stderr"))?,
        server_log.clone(),
        Some("ready:"),
        Some(ready_tx),
        None,
    )?;
    eprintln!(
        "demo: teleop-server listening on {endpoint} ({preset_label}); log in {}",
        server_log.display()
    );
    let start = Instant::now();
    loop {
        if ready_rx.recv_timeout(Duration::from_millis(50)).is_ok() {
            break;
        }
        if let Some(st) = server.try_wait()? {
            bail!(
                "teleop-server exited before it was ready ({st}):\n{}",
                tail(&server_log, 20)
            );
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = server.kill();
            bail!(
                "teleop-server was not ready within 60 s:\n{}",
                tail(&server_log, 20)
            );
        }
    }

    // The relay, when asked for: the client connects to it, it to the server.
    let relay: Option<RelayHandle> = match &link {
        None => None,
        Some(p) => {
            let mut c = RelayConfig::new(
                a.link_proto,
                ([127, 0, 0, 1], 0).into(),
                ([127, 0, 0, 1], port).into(),
            );
            c.params = *p;
            c.seed = a.link_seed;
            let h = relay::start(&c).map_err(|e| {
                let _ = server.kill();
                anyhow!("cannot start the delay relay: {e}")
            })?;
            eprintln!(
                "demo: relay on {} -> {endpoint}: t1 {} s, t2 {} s, jitter {} s, loss {}",
                h.local_addr(),
                p.t1_s,
                p.t2_s,
                p.jitter_s,
                p.loss
            );
            Some(h)
        }
    };
    let client_endpoint = match &relay {
        Some(h) => format!("{}/{}", a.link_proto, h.local_addr()),
        None => endpoint.clone(),
    };

    // Client.
    let client_started = Instant::now();
    let mut client = Command::new(&client_bin)
        .args(["--connect", &client_endpoint])
        .args(&common)
        .args(["--client-id", "demo-operator", "--json"])
        .arg("--record")
        .arg(&client_csv)
        .arg("--duration")
        .arg(a.duration.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("cannot start {}", client_bin.display()))?;
    let client_out = read_stdout(&mut client);
    let (status_tx, status_rx) = mpsc::channel::<String>();
    let client_log = a.out.join("client.log");
    let client_err = pump_stderr(
        client
            .stderr
            .take()
            .ok_or_else(|| anyhow!("no client stderr"))?,
        client_log.clone(),
        None,
        None,
        Some(status_tx),
    )?;
    eprintln!(
        "demo: teleop-client connecting, {} s of the injection task; log in {}",
        a.duration,
        client_log.display()
    );
    let tty = std::io::stderr().is_terminal();
    let deadline = Instant::now() + Duration::from_secs_f64(a.duration + 60.0);
    let mut steps = a.delay_steps.clone();
    steps.sort_by(|x, y| x.at_s.total_cmp(&y.at_s));
    let mut steps = steps.into_iter().peekable();
    let mut applied_steps = Vec::new();
    let client_status = loop {
        if let Some(h) = &relay {
            while let Some(st) =
                steps.next_if(|st| client_started.elapsed().as_secs_f64() >= st.at_s)
            {
                let p = LinkParams {
                    t1_s: st.t1_s,
                    t2_s: st.t2_s,
                    ..h.params()
                };
                let at = client_started.elapsed().as_secs_f64();
                match h.set_params(p) {
                    Ok(()) => {
                        if tty {
                            eprintln!();
                        }
                        eprintln!(
                            "demo: at {at:.2} s the relay's delays are now t1 {} s, t2 {} s",
                            st.t1_s, st.t2_s
                        );
                        applied_steps.push(json!({"at_s": at, "t1_s": st.t1_s, "t2_s": st.t2_s}));
                    }
                    Err(e) => eprintln!("demo: delay step at {} s refused: {e}", st.at_s),
                }
            }
        }
        while let Ok(line) = status_rx.try_recv() {
            if tty {
                eprint!("\r{line}\x1b[K");
            } else {
                eprintln!("{line}");
            }
        }
        if let Some(st) = client.try_wait()? {
            break st;
        }
        if Instant::now() > deadline {
            let _ = client.kill();
            break client.wait()?;
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    while let Ok(line) = status_rx.try_recv() {
        if !tty {
            eprintln!("{line}");
        }
    }
    if tty {
        eprintln!();
    }
    terminate(&server);
    let server_status = wait_bounded(&mut server, Duration::from_secs(30))?;
    let relay_stats = relay.map(|h| h.stop());
    let _ = server_err.join();
    let _ = client_err.join();
    let server_json = last_json(&server_out.join().unwrap_or_default());
    let client_json = last_json(&client_out.join().unwrap_or_default());
    let Some(cj) = client_json else {
        bail!(
            "teleop-client ended ({client_status}) without a summary:\n{}",
            tail(&client_log, 20)
        );
    };
    let sj = server_json.unwrap_or(Value::Null);
    if sj.is_null() {
        eprintln!(
            "demo: teleop-server ended ({server_status}) without a summary:\n{}",
            tail(&server_log, 20)
        );
    }

    let accepted = cj["handshake"] == "accepted";
    let mut plots = Vec::new();
    let mut metrics = Value::Null;
    if accepted {
        match write_plots(&a.out, &server_csv, &client_csv, &sj) {
            Ok(p) => plots = p,
            Err(e) => eprintln!("demo: plots not written: {e:#}"),
        }
        match transparency_of(
            &server_csv,
            &client_csv,
            cfg.scaling.position,
            cfg.scaling.force,
        ) {
            Ok(m) => metrics = m,
            Err(e) => eprintln!("demo: transparency not computed: {e:#}"),
        }
    }
    let link_report = LinkReport {
        configured: link.unwrap_or_default(),
        proto: a.link_proto,
        steps: applied_steps,
        relay: relay_stats
            .map(|r| serde_json::to_value(r).unwrap_or(Value::Null))
            .unwrap_or(Value::Null),
    };
    let mut summary = summarise(a, &preset_label, &cj, &sj, &link_report, &plots);
    summary["transparency"] = metrics;
    let code = if accepted {
        if client_status.success() {
            0
        } else {
            1
        }
    } else {
        3
    };
    Ok((code, summary))
}

/// Position and force tracking and the operator's feel, from the records
/// (`teleop_sim::transparency`).
fn transparency_of(
    server_csv: &Path,
    client_csv: &Path,
    kp: f64,
    kf: f64,
) -> anyhow::Result<Value> {
    let m = session_metrics(&read_csv(server_csv)?, &read_csv(client_csv)?, kp, kf)?;
    let mut v = serde_json::to_value(m)?;
    v["force_error_rms_pct"] = json!(m.force_error_rms_pct());
    Ok(v)
}

/// What the demo knows about the link it made.
struct LinkReport {
    /// The relay's starting settings (all zero without a relay).
    configured: LinkParams,
    proto: Proto,
    /// Delay steps applied: `{at_s, t1_s, t2_s}`.
    steps: Vec<Value>,
    /// The relay's final counters (null without a relay).
    relay: Value,
}

/// The configured and measured delays. The one-way figures are the medians
/// of what each receiver measured from the wall-clock stamps; the round
/// trip is the client's median from the header echoes (DESIGN §8).
fn delay_fields(l: &LinkReport, c: &Value, s: &Value) -> serde_json::Map<String, Value> {
    let p = &l.configured;
    let t1_measured = s["link_to_slave"]["one_way_p50_s"].as_f64();
    let t2_measured = c["link_to_master"]["one_way_p50_s"].as_f64();
    let rtt_measured = c["link_to_master"]["rtt_p50_s"].as_f64();
    // With delay steps the medians mix several settings: no verdict. With
    // jitter neither: order is kept, so a message waits for the one before
    // it and the median delay lies above the configured one.
    let agree = if l.steps.is_empty() && p.jitter_s == 0.0 {
        match (t1_measured, t2_measured) {
            (Some(m1), Some(m2)) => {
                Value::Bool(delay_agrees(p.t1_s, m1) && delay_agrees(p.t2_s, m2))
            }
            _ => Value::Null,
        }
    } else {
        Value::Null
    };
    let mut m = serde_json::Map::new();
    m.insert("link_proto".into(), json!(l.proto.to_string()));
    m.insert("t1_configured_s".into(), json!(p.t1_s));
    m.insert("t2_configured_s".into(), json!(p.t2_s));
    m.insert("jitter_configured_s".into(), json!(p.jitter_s));
    m.insert("loss_configured".into(), json!(p.loss));
    m.insert("t1_measured_s".into(), json!(t1_measured));
    m.insert("t2_measured_s".into(), json!(t2_measured));
    m.insert(
        "t1_measured_p99_s".into(),
        s["link_to_slave"]["one_way_p99_s"].clone(),
    );
    m.insert(
        "t2_measured_p99_s".into(),
        c["link_to_master"]["one_way_p99_s"].clone(),
    );
    m.insert("rtt_measured_s".into(), json!(rtt_measured));
    m.insert(
        "rtt_measured_p99_s".into(),
        c["link_to_master"]["rtt_p99_s"].clone(),
    );
    m.insert("delays_agree".into(), agree);
    m.insert("lost_to_slave".into(), s["link_to_slave"]["lost"].clone());
    m.insert("lost_to_master".into(), c["link_to_master"]["lost"].clone());
    m.insert("delay_steps".into(), Value::Array(l.steps.clone()));
    m.insert("relay".into(), l.relay.clone());
    m
}

/// The demo's summary object.
fn summarise(
    a: &Args,
    preset: &str,
    c: &Value,
    s: &Value,
    l: &LinkReport,
    plots: &[PathBuf],
) -> Value {
    let accepted = c["handshake"] == "accepted";
    let mut v = json!({
        "handshake": if accepted { "accepted" } else { "refused" },
        "refusal": if accepted { Value::Null } else { c["refusal"].clone() },
        "config": preset,
        "duration_s": a.duration,
        "certified_delay_s": c["accept"]["certified_delay_s"],
        "eta_min": c["accept"]["eta_min"],
        "slave_rate_hz": s["slave_rate_hz"],
        "master_rate_hz": c["master_rate_hz"],
        "link_rate_to_slave_hz": s["link_rate_to_slave_hz"],
        "link_rate_to_master_hz": c["link_rate_to_master_hz"],
        "rtt_p50_us": c["rtt_p50_us"],
        "rtt_p99_us": c["rtt_p99_us"],
        "slave_period_p99_us": s["slave_loop"]["period_p99_s"].as_f64().map(|p| p * 1e6),
        "master_period_p99_us": c["master_loop"]["period_p99_s"].as_f64().map(|p| p * 1e6),
        "slave_period_p999_us": s["slave_loop"]["period_p999_s"].as_f64().map(|p| p * 1e6),
        "master_period_p999_us": c["master_loop"]["period_p999_s"].as_f64().map(|p| p * 1e6),
        "slave_period_max_us": s["slave_loop"]["period_max_s"].as_f64().map(|p| p * 1e6),
        "master_period_max_us": c["master_loop"]["period_max_s"].as_f64().map(|p| p * 1e6),
        "slave_overruns": s["slave_loop"]["overruns"],
        "master_overruns": c["master_loop"]["overruns"],
        "slave_missed_ticks": s["slave_loop"]["missed_ticks"],
        "master_missed_ticks": c["master_loop"]["missed_ticks"],
        "tracking_rms_nm": s["tracking_rms_nm"],
        "server_engaged_at_s": s["engaged_at_s"],
        "peak_force_n": s["peak_force_n"],
        "puncture_time_s": s["puncture_time_s"],
        "puncture_felt_s": c["puncture_felt_s"],
        // The server's state as the client last saw it, at the end of the
        // session (the server then holds, and stops when the demo ends it).
        "server_state_final": c["server_state_final"],
        "server_holds": s["holds"],
        "server_ramped_down": s["ramped_down"],
        "out_dir": a.out.display().to_string(),
        "plots": plots.iter().map(|p| p.display().to_string()).collect::<Vec<_>>(),
    });
    if let Value::Object(m) = &mut v {
        m.extend(delay_fields(l, c, s));
    }
    v
}

pub fn print_text(v: &Value) {
    let num = |k: &str, scale: f64, unit: &str, digits: usize| {
        v[k].as_f64().map_or("-".to_string(), |x| {
            format!("{:.*} {unit}", digits, x * scale)
                .trim_end()
                .to_string()
        })
    };
    println!(
        "demo summary ({}, {} s)",
        v["config"].as_str().unwrap_or("?"),
        v["duration_s"]
    );
    if v["handshake"] == "accepted" {
        println!(
            "  handshake: accepted, certified round trip T = {}, eta_min = {}",
            num("certified_delay_s", 1e3, "ms", 3),
            num("eta_min", 1.0, "", 4)
        );
    } else {
        println!(
            "  handshake: REFUSED: {}",
            v["refusal"].as_str().unwrap_or("(no reason given)")
        );
        return;
    }
    println!(
        "  loops: slave {} (period p99 {}, {} overruns), master {} (period p99 {}, {} overruns)",
        num("slave_rate_hz", 1.0, "Hz", 1),
        num("slave_period_p99_us", 1.0, "us", 1),
        v["slave_overruns"],
        num("master_rate_hz", 1.0, "Hz", 1),
        num("master_period_p99_us", 1.0, "us", 1),
        v["master_overruns"]
    );
    println!(
        "  fresh states taken by the loops: master->slave {}, slave->master {}; round trip p50 {} p99 {}",
        num("link_rate_to_slave_hz", 1.0, "Hz", 1),
        num("link_rate_to_master_hz", 1.0, "Hz", 1),
        num("rtt_p50_us", 1.0, "us", 0),
        num("rtt_p99_us", 1.0, "us", 0)
    );
    println!(
        "  delays ({}): configured t1 {} t2 {} (jitter {}, loss {}); measured t1 {} t2 {}, round trip {}{}",
        v["link_proto"].as_str().unwrap_or("?"),
        num("t1_configured_s", 1e3, "ms", 3),
        num("t2_configured_s", 1e3, "ms", 3),
        num("jitter_configured_s", 1e3, "ms", 3),
        v["loss_configured"],
        num("t1_measured_s", 1e3, "ms", 3),
        num("t2_measured_s", 1e3, "ms", 3),
        num("rtt_measured_s", 1e3, "ms", 3),
        match v["delays_agree"].as_bool() {
            Some(true) => "; they agree (within 5 % or 1 ms)",
            Some(false) => "; they DO NOT agree within 5 % or 1 ms",
            None => "",
        }
    );
    if let Some(steps) = v["delay_steps"].as_array().filter(|s| !s.is_empty()) {
        for st in steps {
            println!(
                "  delay step at {:.2} s: t1 {} s, t2 {} s",
                st["at_s"].as_f64().unwrap_or(f64::NAN),
                st["t1_s"],
                st["t2_s"]
            );
        }
    }
    if let Some(holds) = v["server_holds"].as_array().filter(|h| !h.is_empty()) {
        for h in holds {
            println!("  server hold: {h}");
        }
    }
    let tr = &v["transparency"];
    if tr.is_object() {
        let f = |k: &str, scale: f64, unit: &str, d: usize| {
            tr[k]
                .as_f64()
                .map_or("-".into(), |x| format!("{:.*} {unit}", d, x * scale))
        };
        println!(
            "  transparency: master-slave position error rms {} (max {}), force at the handle off by {} rms ({} % of peak), felt the puncture {} late, at {} of the peak force, needle went on {} after it",
            f("position_error_rms_m", 1e6, "um", 3),
            f("position_error_max_m", 1e6, "um", 3),
            f("force_error_rms_n", 1e3, "mN", 2),
            tr["force_error_rms_pct"].as_f64().map_or("-".into(), |x| format!("{x:.1}")),
            f("felt_puncture_lag_s", 1e3, "ms", 1),
            tr["felt_peak_ratio"].as_f64().map_or("-".into(), |x| format!("{:.0} %", 100.0 * x)),
            f("overshoot_after_puncture_m", 1e6, "um", 3),
        );
    }
    println!(
        "  tracking error rms {}, peak cell force {}",
        num("tracking_rms_nm", 1.0, "nm", 1),
        num("peak_force_n", 1e3, "mN", 3)
    );
    println!(
        "  puncture: {} after engagement (the operator felt it at {})",
        num("puncture_time_s", 1.0, "s", 3),
        num("puncture_felt_s", 1.0, "s", 3)
    );
    println!(
        "  server state at the end of the session: {}",
        v["server_state_final"].as_str().unwrap_or("-")
    );
    if let Some(p) = v["plots"].as_array() {
        for p in p {
            println!("  plot: {}", p.as_str().unwrap_or(""));
        }
    }
}

fn series(rows: &[Row], t0: f64, f: impl Fn(&Row) -> Option<f64>) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| f(r).map(|y| (r.t_s - t0, y)))
        .collect()
}

/// Position tracking and forces, on session time (server rows shifted by
/// its engagement time; the client's loop starts at engagement).
fn write_plots(
    out: &Path,
    server_csv: &Path,
    client_csv: &Path,
    s: &Value,
) -> anyhow::Result<Vec<PathBuf>> {
    let srv = read_csv(server_csv)?;
    let cli = read_csv(client_csv)?;
    let t0 = s["engaged_at_s"].as_f64().unwrap_or(0.0);
    let um = |v: Option<f64>| v.map(|x| x * 1e6);
    let tracking = out.join("tracking.png");
    plot_panels(
        &tracking,
        "Loopback demo: position tracking at the slave",
        &[
            Panel {
                title: "stage position".into(),
                x_label: "session time [s]".into(),
                y_label: "position [um]".into(),
                series: vec![
                    Series::new(
                        "reference xr (from the master)",
                        series(&srv, t0, |r| um(r.slave_reference_m)),
                    ),
                    Series::new(
                        "position xs (strain gauge)",
                        series(&srv, t0, |r| um(r.slave_position_m)),
                    ),
                ],
            },
            Panel {
                title: "tracking error".into(),
                x_label: "session time [s]".into(),
                y_label: "xs - xr [nm]".into(),
                series: vec![Series::new(
                    "error",
                    series(&srv, t0, |r| {
                        Some((r.slave_position_m? - r.slave_reference_m?) * 1e9)
                            .filter(|_| r.state == Some(teleop_sim::record::STATE_ENGAGED))
                    }),
                )],
            },
            Panel {
                title: "amplifier input".into(),
                x_label: "session time [s]".into(),
                y_label: "voltage [V]".into(),
                series: vec![Series::new("v", series(&srv, t0, |r| r.voltage_v))],
            },
        ],
    )?;
    let forces = out.join("forces.png");
    plot_panels(
        &forces,
        "Loopback demo: forces",
        &[
            Panel {
                title: "needle force at the slave".into(),
                x_label: "session time [s]".into(),
                y_label: "Fe [mN]".into(),
                series: vec![Series::new(
                    "Fe (load cell)",
                    series(&srv, t0, |r| r.fe_n.map(|f| f * 1e3)),
                )],
            },
            Panel {
                title: "forces at the master handle".into(),
                x_label: "session time [s]".into(),
                y_label: "force [N]".into(),
                series: vec![
                    Series::new("operator Fh", series(&cli, 0.0, |r| r.fh_n)),
                    Series::new(
                        "reflected kf Fe (received, filtered)",
                        series(&cli, 0.0, |r| r.kf_fe_received_n),
                    ),
                ],
            },
            Panel {
                title: "handle angle".into(),
                x_label: "session time [s]".into(),
                y_label: "theta [rad]".into(),
                series: vec![Series::new(
                    "theta",
                    series(&cli, 0.0, |r| r.master_angle_rad),
                )],
            },
        ],
    )?;
    Ok(vec![tracking, forces])
}
