//! `teleop-sim demo`: the whole system on one machine. Starts teleop-server
//! and teleop-client as two OS processes talking Zenoh over loopback TCP (a
//! free port), runs the injection scenario with the simulated operator for
//! `--duration`, relays the client's status line, stops the server
//! (SIGTERM: Hold, ramp down, records flushed), reads both sites' JSON
//! summaries (typed: `teleop_common::report`), then writes the plots and
//! prints a summary: text on stdout, or with --json one JSON document on
//! stdout and the text on stderr.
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
//! Exit status (after the summary): the client's when it is not 0, so a
//! script can tell what happened: 3 refused, 4 no server, 5 the session
//! ended in a hold, 70 a loop panicked (the server's loop too); 1 when a
//! process failed otherwise; 2 bad input; 0 the session ran.

mod plots;
mod procs;
mod report;

pub use report::{print_text, DemoSummary, Transparency};

use super::{ConfigSource, Failure, DEFAULT_PRESET};
use anyhow::{anyhow, bail, Context};
use procs::{Binaries, Site, Watch};
use report::{AppliedStep, LinkReport, Parts};
use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::Command;
use std::sync::mpsc;
use std::time::{Duration, Instant};
use teleop_common::config::Config;
use teleop_common::fmt::num;
use teleop_common::report::{ClientSummary, HandshakeOutcome, ServerSummary, EXIT_LOOP_PANIC};
use teleop_sim::relay::{self, LinkParams, Proto, RelayConfig, RelayHandle};
use teleop_sim::runner::{flatten, RunSettings, Scenario};
use teleop_sim::transparency::Events;

/// How far a measured one-way delay may be from the configured one and
/// still agree: 5 % of the configured delay or 1 ms, whichever is larger.
pub const DELAY_AGREEMENT_REL: f64 = 0.05;
pub const DELAY_AGREEMENT_ABS_S: f64 = 1e-3;

/// Whether a measured delay agrees with the configured one.
pub fn delay_agrees(configured_s: f64, measured_s: f64) -> bool {
    (measured_s - configured_s).abs()
        <= (DELAY_AGREEMENT_REL * configured_s).max(DELAY_AGREEMENT_ABS_S)
}

pub use teleop_sim::relay::impair::DelayStep;

/// The longest session `--duration` takes [s].
pub const MAX_DURATION_S: f64 = 3600.0;

#[derive(clap::Args, Debug)]
#[command(after_long_help = "\
Exit status (after the summary; the client's, when it is not 0):
  0   the handshake was accepted and the session ran
  1   a process failed otherwise (no summary, killed)
  2   bad input (unknown preset, bad --set, --duration 0, ...)
  3   the handshake was refused
  4   no server answered, or the server was lost
  5   the session ended in a hold (a fault held the slave)
  70  a loop panicked (the client's or the server's)")]
pub struct Args {
    #[command(flatten)]
    pub source: ConfigSource,
    /// Length of the session [s], > 0 and at most 3600 (the injection
    /// takes about 10 s: a shorter session ends before the puncture).
    #[arg(
        long,
        default_value_t = 15.0,
        value_name = "SECONDS",
        allow_negative_numbers = true
    )]
    pub duration: f64,
    /// Directory for the records (server.csv, client.csv), the logs and the plots.
    #[arg(long, default_value = "demo-out", value_name = "DIR")]
    pub out: PathBuf,
    /// Print the summary as one JSON document on stdout (the text goes to stderr).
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
    #[arg(long, value_name = "US", allow_negative_numbers = true)]
    pub spin_us: Option<f64>,
    /// Run both loop threads SCHED_FIFO at this priority (1-99; 0: normal
    /// scheduling, no --rt-priority passed to the binaries). Without the privilege (CAP_SYS_NICE or an rtprio limit)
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
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub t1: Option<f64>,
    /// One-way delay slave -> master added by the relay [s].
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub t2: Option<f64>,
    /// Half-width of the relay's uniform jitter, both directions [s].
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub jitter: Option<f64>,
    /// Relay drop probability per datagram, each direction (UDP only).
    #[arg(long, value_name = "FRACTION", allow_negative_numbers = true)]
    pub loss: Option<f64>,
    /// Zenoh transport between the sites, and the relay's protocol.
    #[arg(long, value_enum, default_value_t = Proto::Tcp)]
    pub link_proto: Proto,
    /// Change the relay's delays during the run: AT_S:T1_S:T2_S[:LOSS],
    /// seconds after the client starts, the new one-way delays and (UDP
    /// only) the new loss each way (repeatable). Raising the delays above
    /// the certified T puts the server in Hold.
    #[arg(long = "delay-step", value_name = "AT_S:T1_S:T2_S[:LOSS]")]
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
            ..LinkParams::default()
        })
    }
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let (code, summary) = session(&a)?;
    if a.json {
        print_text(&summary, &mut std::io::stderr())?;
        println!("{}", serde_json::to_string(&summary)?);
    } else {
        print_text(&summary, &mut std::io::stdout())?;
    }
    Ok(code)
}

/// Run one demo session; returns the exit status and the summary.
pub fn session(a: &Args) -> anyhow::Result<(i32, DemoSummary)> {
    let (cfg, link) = check(a)?;
    let bins = procs::binaries(a.bin_dir.as_deref())?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    let plan = Plan::new(a, &cfg)?;
    let mut server = start_server(a, &bins, &plan)?;
    let relay = match &link {
        None => None,
        Some(p) => match start_relay(a, *p, plan.port, &plan.endpoint) {
            Ok(h) => Some(h),
            Err(e) => {
                let _ = server.child.kill();
                return Err(e);
            }
        },
    };
    let client_endpoint = match &relay {
        Some(h) => format!("{}/{}", a.link_proto, h.local_addr()),
        None => plan.endpoint.clone(),
    };
    let (mut client, status_rx) = start_client(a, &bins, &plan, &client_endpoint)?;
    let (client_status, steps) = follow_client(a, &mut client, relay.as_ref(), &status_rx)?;
    server.terminate();
    let server_status = server.wait_bounded(Duration::from_secs(30))?;
    let relay_stats = relay.map(|h| h.stop());

    // The sites' summaries.
    let c: ClientSummary = procs::read_summary(&client.output()).map_err(|e| {
        Failure(format!(
            "teleop-client ended ({client_status}) without a summary: {e}\n{}",
            client.tail(20)
        ))
    })?;
    let s: Option<ServerSummary> = match procs::read_summary(&server.output()) {
        Ok(s) => Some(s),
        Err(e) => {
            eprintln!(
                "demo: teleop-server ended ({server_status}) without a summary: {e}\n{}",
                server.tail(20)
            );
            None
        }
    };

    // The figures.
    let accepted = c.handshake == HandshakeOutcome::Accepted;
    let (plots, transparency) = if accepted {
        figures(a, &cfg, &plan, s.as_ref())
    } else {
        (Vec::new(), None)
    };
    let summary = report::summarise(Parts {
        config: plan.preset_label.clone(),
        duration_s: a.duration,
        out_dir: &a.out,
        client: &c,
        server: s.as_ref(),
        link: LinkReport {
            configured: link.unwrap_or_default(),
            proto: a.link_proto,
            steps,
            relay: relay_stats,
        },
        plots: plots.iter().map(|p| p.display().to_string()).collect(),
        transparency,
    });
    let code = exit_code(accepted, client_status.code(), server_status.code());
    Ok((code, summary))
}

/// The demo's exit status from the handshake and the two processes'
/// statuses (None: killed by a signal): the client's when it is not 0 (3
/// refused, 4 no server, 5 ended in a hold, 70 a loop panicked), else the
/// server's panic, else 0; 1 for a client that did not exit by itself.
pub fn exit_code(accepted: bool, client: Option<i32>, server: Option<i32>) -> i32 {
    match client {
        Some(0) if !accepted => 3,
        Some(0) if server == Some(EXIT_LOOP_PANIC) => EXIT_LOOP_PANIC,
        Some(0) => 0,
        Some(c) => c,
        None => 1,
    }
}

/// `--duration` of a session: > 0 and at most [`MAX_DURATION_S`].
pub fn check_duration(duration_s: f64) -> anyhow::Result<()> {
    if !(duration_s.is_finite() && duration_s > 0.0 && duration_s <= MAX_DURATION_S) {
        bail!(
            "--duration {}: must be > 0 s and at most {} s",
            num(duration_s),
            num(MAX_DURATION_S)
        );
    }
    Ok(())
}

/// Check the arguments before anything starts: the config (loaded once
/// here, so a bad one is reported first), the relay's settings, the steps.
pub fn check(a: &Args) -> anyhow::Result<(Config, Option<LinkParams>)> {
    check_duration(a.duration)?;
    let cfg = a.source.load(DEFAULT_PRESET)?.with_overrides(&a.set)?;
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
            if st.loss.is_some_and(|l| l > 0.0) && a.link_proto == Proto::Tcp {
                bail!(
                    "--delay-step at {} s: a loss on TCP: the relay drops datagrams, not parts \
                     of a stream (--link-proto udp)",
                    num(st.at_s)
                );
            }
            if st.at_s >= a.duration {
                bail!(
                    "--delay-step at {} s: after the end of the {} s session",
                    num(st.at_s),
                    num(a.duration)
                );
            }
        }
    }
    Ok((cfg, link))
}

/// Where the sites meet and the flags both get.
struct Plan {
    port: u16,
    /// The server's listen endpoint.
    endpoint: String,
    /// Flags for both sites: rig, config, the world's defaults
    /// ([`world_sets`]), the user's overrides, loop scheduling.
    common: Vec<String>,
    /// The config's name for the summary: the file or the preset.
    preset_label: String,
    server_csv: PathBuf,
    client_csv: PathBuf,
}

/// The `world.*` overrides the demo gives both sites before the user's
/// `--set`s (which win): the offline `inject` scenario's world defaults, by
/// the function `teleop-sim run` applies ([`Scenario::world_defaults`]),
/// computed from `cfg` (the config with the user's overrides: its kf),
/// except the keys the config's `[world]` already sets, as offline (where
/// the config's `[world]` comes after the defaults). Without them the
/// simulated hand watched the whole handle force (its damping included)
/// against the world's 0.3 N, never felt the puncture and pressed on to its
/// angle limit. With them it feels what the offline hand feels: the force
/// the handle renders, which the client hands it exactly as the offline
/// runner does (`site::master::master_sample_linked`, the hint before the
/// torque), against kf x 1 mN.
///
/// One value is moved, not copied: the cell's surface. The offline session
/// starts with the needle at `run.start_position_m` (20 um); the live
/// server parks it at the safe position `slave.safety.hold_position_m` (the
/// presets' 2 um), and the session starts where it parked (the reference's
/// offset is fixed at engagement). The surface moves by the difference, so
/// the membrane is as far ahead of the needle as offline: 25 um, where the
/// hand slows.
pub fn world_sets(cfg: &Config) -> Vec<String> {
    let mut given = Vec::new();
    flatten("", &cfg.world, &mut given);
    let shift_m =
        cfg.slave.safety.hold_position_m - RunSettings::defaults(Scenario::Inject).start_position_m;
    Scenario::Inject
        .world_defaults(cfg)
        .into_iter()
        .filter(|(k, _)| !given.iter().any(|(g, _)| g == k))
        .map(|(k, v)| {
            let v = match (k.as_str(), v.parse::<f64>()) {
                ("cell.surface_position_m", Ok(x)) => format!("{:e}", x + shift_m),
                _ => v,
            };
            format!("world.{k}={v}")
        })
        .collect()
}

impl Plan {
    fn new(a: &Args, cfg: &Config) -> anyhow::Result<Plan> {
        let port = match a.port {
            Some(p) => p,
            None => procs::free_port(a.link_proto)?,
        };
        let mut common: Vec<String> = vec!["--rig".into(), "demo".into()];
        match (&a.source.config, &a.source.preset) {
            (Some(p), _) => {
                common.push("--config".into());
                common.push(p.display().to_string());
            }
            (None, p) => {
                common.push("--preset".into());
                common.push(p.clone().unwrap_or_else(|| DEFAULT_PRESET.into()));
            }
        }
        let preset_label = common[3].clone();
        for s in world_sets(cfg).iter().chain(&a.set) {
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
        Ok(Plan {
            port,
            endpoint: format!("{}/127.0.0.1:{port}", a.link_proto),
            common,
            preset_label,
            server_csv: a.out.join("server.csv"),
            client_csv: a.out.join("client.csv"),
        })
    }
}

/// Start teleop-server and wait until it is ready (model identified,
/// stage parked, queryables declared).
fn start_server(a: &Args, bins: &Binaries, plan: &Plan) -> anyhow::Result<Site> {
    let mut cmd = Command::new(&bins.server);
    cmd.args(["--listen", &plan.endpoint])
        .args(&plan.common)
        .arg("--record")
        .arg(&plan.server_csv)
        .arg("--json");
    if a.allow_unstable {
        cmd.arg("--allow-unstable");
    }
    let (ready_tx, ready_rx) = mpsc::channel();
    let mut server = Site::spawn(
        "teleop-server",
        &mut cmd,
        a.out.join("server.log"),
        Watch {
            ready: Some(("ready:", ready_tx)),
            status: None,
        },
    )?;
    eprintln!(
        "demo: teleop-server listening on {} ({}); log in {}",
        plan.endpoint,
        plan.preset_label,
        server.log.display()
    );
    let start = Instant::now();
    loop {
        if ready_rx.recv_timeout(Duration::from_millis(50)).is_ok() {
            return Ok(server);
        }
        if let Some(st) = server.child.try_wait()? {
            let why = format!(
                "teleop-server exited before it was ready ({st}):\n{}",
                server.tail(20)
            );
            // Its 2 is bad input (the flags the demo passed on); anything
            // else is a failure to run.
            if st.code() == Some(2) {
                bail!(why);
            }
            return Err(Failure(why).into());
        }
        if start.elapsed() > Duration::from_secs(60) {
            let _ = server.child.kill();
            return Err(Failure(format!(
                "teleop-server was not ready within 60 s:\n{}",
                server.tail(20)
            ))
            .into());
        }
    }
}

/// The delay relay in this process: the client connects to it, it to the
/// server.
fn start_relay(a: &Args, p: LinkParams, port: u16, endpoint: &str) -> anyhow::Result<RelayHandle> {
    let mut c = RelayConfig::new(
        a.link_proto,
        ([127, 0, 0, 1], 0).into(),
        ([127, 0, 0, 1], port).into(),
    );
    c.params = p;
    c.seed = a.link_seed;
    let h = relay::start(&c).map_err(|e| anyhow!("cannot start the delay relay: {e}"))?;
    eprintln!(
        "demo: relay on {} -> {endpoint}: t1 {} s, t2 {} s, jitter {} s, loss {}",
        h.local_addr(),
        num(p.t1_s),
        num(p.t2_s),
        num(p.jitter_s),
        num(p.loss)
    );
    Ok(h)
}

/// Start teleop-client for the session; its status lines come on the
/// receiver.
fn start_client(
    a: &Args,
    bins: &Binaries,
    plan: &Plan,
    endpoint: &str,
) -> anyhow::Result<(Site, mpsc::Receiver<String>)> {
    let mut cmd = Command::new(&bins.client);
    cmd.args(["--connect", endpoint])
        .args(&plan.common)
        .args(["--client-id", "demo-operator", "--json"])
        .arg("--record")
        .arg(&plan.client_csv)
        .arg("--duration")
        .arg(a.duration.to_string());
    let (status_tx, status_rx) = mpsc::channel::<String>();
    let client = Site::spawn(
        "teleop-client",
        &mut cmd,
        a.out.join("client.log"),
        Watch {
            ready: None,
            status: Some(status_tx),
        },
    )?;
    eprintln!(
        "demo: teleop-client connecting, {} s of the injection task; log in {}",
        num(a.duration),
        client.log.display()
    );
    Ok((client, status_rx))
}

/// Until the client ends (bounded): relay its status lines to stderr and
/// apply the delay steps when due. Returns its exit status and the steps
/// applied.
fn follow_client(
    a: &Args,
    client: &mut Site,
    relay: Option<&RelayHandle>,
    status_rx: &mpsc::Receiver<String>,
) -> anyhow::Result<(std::process::ExitStatus, Vec<AppliedStep>)> {
    let started = Instant::now();
    let tty = std::io::stderr().is_terminal();
    let deadline = Instant::now() + Duration::from_secs_f64(a.duration + 60.0);
    let mut steps = a.delay_steps.clone();
    steps.sort_by(|x, y| x.at_s.total_cmp(&y.at_s));
    let mut steps = steps.into_iter().peekable();
    let mut applied = Vec::new();
    let status = loop {
        if let Some(h) = relay {
            while let Some(st) = steps.next_if(|st| started.elapsed().as_secs_f64() >= st.at_s) {
                let now = h.params();
                let p = match st.loss {
                    // A new loss applies both ways, as the relay's `loss`
                    // command: it clears the one-way settings.
                    Some(loss) => LinkParams {
                        t1_s: st.t1_s,
                        t2_s: st.t2_s,
                        loss,
                        loss_c2s: None,
                        loss_s2c: None,
                        ..now
                    },
                    None => LinkParams {
                        t1_s: st.t1_s,
                        t2_s: st.t2_s,
                        ..now
                    },
                };
                let at = started.elapsed().as_secs_f64();
                match h.set_params(p) {
                    Ok(()) => {
                        if tty {
                            eprintln!();
                        }
                        eprintln!(
                            "demo: at {at:.2} s the relay's delays are now t1 {} s, t2 {} s, loss {}",
                            num(st.t1_s),
                            num(st.t2_s),
                            num(p.loss)
                        );
                        applied.push(AppliedStep {
                            at_s: at,
                            t1_s: st.t1_s,
                            t2_s: st.t2_s,
                            loss: st.loss,
                        });
                    }
                    Err(e) => eprintln!("demo: delay step at {} s refused: {e}", num(st.at_s)),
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
        if let Some(st) = client.child.try_wait()? {
            break st;
        }
        if Instant::now() > deadline {
            let _ = client.child.kill();
            break client.child.wait()?;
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
    Ok((status, applied))
}

/// The plots and the transparency figures of an accepted session; what
/// cannot be made is said on stderr and left out.
fn figures(
    a: &Args,
    cfg: &Config,
    plan: &Plan,
    s: Option<&ServerSummary>,
) -> (Vec<PathBuf>, Option<Transparency>) {
    let plots = plots::write_plots(
        &a.out,
        &plan.server_csv,
        &plan.client_csv,
        s.and_then(|s| s.engaged_at_s),
    )
    .unwrap_or_else(|e| {
        eprintln!("demo: plots not written: {e:#}");
        Vec::new()
    });
    let events = Events {
        punctured: s.is_some_and(|s| s.puncture_time_s.is_some()),
    };
    let transparency = report::transparency_of(
        &plan.server_csv,
        &plan.client_csv,
        cfg.scaling.position,
        cfg.scaling.force,
        events,
    )
    .map_err(|e| eprintln!("demo: transparency not computed: {e:#}"))
    .ok();
    (plots, transparency)
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;
    use teleop_sim::runner::RunRequest;
    use teleop_world::WorldParams;

    #[derive(Parser)]
    struct Cli {
        #[command(flatten)]
        demo: Args,
    }

    fn demo_args(flags: &[&str]) -> Args {
        let argv = ["demo", "--port", "7447"].iter().chain(flags);
        Cli::try_parse_from(argv).unwrap().demo
    }

    /// The config and the world both sites build from the plan's flags, as
    /// teleop-server and teleop-client load them (the config, then every
    /// `--set` in order).
    fn sites_world(a: &Args) -> (Config, WorldParams) {
        let (cfg, _) = check(a).unwrap();
        let plan = Plan::new(a, &cfg).unwrap();
        let sets: Vec<String> = plan
            .common
            .windows(2)
            .filter(|w| w[0] == "--set")
            .map(|w| w[1].clone())
            .collect();
        let cfg = a
            .source
            .load(DEFAULT_PRESET)
            .unwrap()
            .with_overrides(&sets)
            .unwrap();
        let world = WorldParams::from_table(&cfg.world).unwrap();
        (cfg, world)
    }

    /// The live world against the offline `inject` run's with the same
    /// preset and sets: equal, the cell's surface as far ahead of where the
    /// session starts (the server's park, the run's start position).
    fn assert_live_is_offline(a: &Args, preset: &str, sets: &[&str]) {
        let (cfg, mut live) = sites_world(a);
        let offline = RunRequest::preset(Scenario::Inject, preset, sets, 0.0, 0.0)
            .unwrap()
            .prepare()
            .unwrap();
        let ahead_live = live.cell.surface_position_m - cfg.slave.safety.hold_position_m;
        let ahead_offline =
            offline.world.cell.surface_position_m - offline.settings.start_position_m;
        assert!(
            (ahead_live - ahead_offline).abs() < 1e-12,
            "the membrane {ahead_live} m ahead live, {ahead_offline} m offline"
        );
        live.cell.surface_position_m = offline.world.cell.surface_position_m;
        assert_eq!(live, offline.world, "{preset} {sets:?}");
    }

    #[test]
    fn the_demos_world_is_the_inject_scenarios() {
        for preset in ["loopback", "wan", "paper"] {
            assert_live_is_offline(&demo_args(&["--preset", preset]), preset, &[]);
        }
        // The default preset, and the hand's calibration as offline: the
        // rendered force against kf x 1 mN.
        let (cfg, w) = sites_world(&demo_args(&[]));
        assert_live_is_offline(&demo_args(&[]), DEFAULT_PRESET, &[]);
        assert_eq!(w.operator.felt_force, teleop_world::FeltForce::Hint);
        assert_eq!(
            w.operator.injection.contact_force_n,
            cfg.scaling.force * 1e-3
        );
    }

    #[test]
    fn the_users_world_wins_over_the_demos() {
        // --set: kf moves the contact threshold, a world key replaces the
        // default, as offline.
        let sets = [
            "scaling.force=50",
            "world.operator.injection.max_angle_rad=2.0",
        ];
        let mut flags = vec!["--preset", "loopback"];
        for s in sets {
            flags.extend(["--set", s]);
        }
        let a = demo_args(&flags);
        assert_live_is_offline(&a, "loopback", &sets);
        let (_, w) = sites_world(&a);
        assert_eq!(w.operator.injection.max_angle_rad, 2.0);
        assert_eq!(w.operator.injection.contact_force_n, 50e-3);

        // A key of the config's own [world] is not overridden (its value
        // comes from the file, not from a --set).
        let dir = std::env::temp_dir().join(format!("demo-world-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("c.toml");
        let mut text = Config::preset("loopback").unwrap().to_toml_string();
        text.push_str("\n[world.operator]\nfelt_force = \"handle\"\n");
        std::fs::write(&file, text).unwrap();
        let a = demo_args(&["--config", file.to_str().unwrap()]);
        let (cfg, _) = check(&a).unwrap();
        assert!(
            !world_sets(&cfg)
                .iter()
                .any(|s| s.starts_with("world.operator.felt_force=")),
            "{:?}",
            world_sets(&cfg)
        );
        let (_, w) = sites_world(&a);
        assert_eq!(w.operator.felt_force, teleop_world::FeltForce::Handle);
        assert_eq!(w.operator.injection.max_angle_rad, 2.3);
        std::fs::remove_dir_all(&dir).ok();
    }

    #[test]
    fn the_exit_status_is_the_clients_when_it_is_not_0() {
        assert_eq!(exit_code(true, Some(0), Some(0)), 0);
        for c in [3, 4, 5, EXIT_LOOP_PANIC] {
            assert_eq!(exit_code(true, Some(c), Some(0)), c);
        }
        // A refusal is 3 whatever the client said.
        assert_eq!(exit_code(false, Some(0), Some(0)), 3);
        assert_eq!(exit_code(false, Some(3), Some(0)), 3);
        // The server's loop panicked while the client ended well.
        assert_eq!(
            exit_code(true, Some(0), Some(EXIT_LOOP_PANIC)),
            EXIT_LOOP_PANIC
        );
        // Killed (the demo's deadline or a signal).
        assert_eq!(exit_code(true, None, Some(0)), 1);
    }

    #[test]
    fn durations_are_refused_with_their_bounds() {
        for d in [0.0, -5.0, 3601.0, f64::NAN] {
            let e = check_duration(d).unwrap_err().to_string();
            assert!(e.contains("must be > 0 s and at most 3600 s"), "{e}");
            assert!(!e.contains("between"), "{e}");
        }
        assert!(check_duration(0.5).is_ok());
        assert!(check_duration(3600.0).is_ok());
    }
}
