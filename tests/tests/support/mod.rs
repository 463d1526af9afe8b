//! Helpers shared by the integration tests: find (and, under cargo, build)
//! the binaries, pick free loopback ports, start the server and the client
//! as real processes, read their output and JSON summaries.
//!
//! Each test file holds one scenario, so cargo runs them one after another:
//! every scenario runs two 10 kHz loops, and several at once on a 2-core
//! machine would starve each other.

#![allow(dead_code)]

use serde_json::Value;
use std::io::{BufRead, BufReader, Read};
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::{Duration, Instant};

/// target/<profile>/, the directory of the binaries: this test executable
/// is target/<profile>/deps/<name>-<hash>.
fn bin_dir() -> PathBuf {
    let exe = std::env::current_exe().expect("test executable path");
    exe.parent()
        .and_then(|deps| deps.parent())
        .expect("target/<profile>/deps/<test>")
        .to_path_buf()
}

/// Newest modification time of the workspace's sources and manifests.
fn newest_source() -> Option<std::time::SystemTime> {
    fn walk(dir: &std::path::Path, newest: &mut Option<std::time::SystemTime>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(&p, newest);
            } else if let Ok(t) = e.metadata().and_then(|m| m.modified()) {
                if newest.is_none_or(|n| t > n) {
                    *newest = Some(t);
                }
            }
        }
    }
    let ws = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let mut newest = None;
    for c in ["common", "net", "sim", "server", "client"] {
        walk(&ws.join(c).join("src"), &mut newest);
        walk(&ws.join(c).join("presets"), &mut newest);
        if let Ok(t) = std::fs::metadata(ws.join(c).join("Cargo.toml")).and_then(|m| m.modified()) {
            newest = newest.max(Some(t));
        }
    }
    for f in ["Cargo.toml", "Cargo.lock"] {
        if let Ok(t) = std::fs::metadata(ws.join(f)).and_then(|m| m.modified()) {
            newest = newest.max(Some(t));
        }
    }
    newest
}

/// Build teleop-server, teleop-client, teleop-sim and teleop-router once per test binary when run by
/// cargo and a binary is missing or older than the sources (after
/// `cargo test --workspace` they are fresh: no build, so no second feature
/// set compiled), so a test never runs a stale binary.
fn ensure_built() {
    static BUILT: OnceLock<()> = OnceLock::new();
    BUILT.get_or_init(|| {
        let Ok(cargo) = std::env::var("CARGO") else {
            return;
        };
        let dir = bin_dir();
        let newest = newest_source();
        let fresh = ["teleop-server", "teleop-client", "teleop-sim"]
            .iter()
            .all(|b| {
                let p = dir.join(format!("{b}{}", std::env::consts::EXE_SUFFIX));
                match (std::fs::metadata(p).and_then(|m| m.modified()), newest) {
                    (Ok(t), Some(n)) => t >= n,
                    _ => false,
                }
            });
        if fresh {
            return;
        }
        let release = dir.file_name().is_some_and(|n| n == "release");
        let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../Cargo.toml");
        let mut cmd = Command::new(cargo);
        cmd.arg("build").arg("--manifest-path").arg(manifest);
        if release {
            cmd.arg("--release");
        }
        cmd.args([
            "-p",
            "teleop-server",
            "-p",
            "teleop-client",
            "-p",
            "teleop-sim",
        ]);
        teleop_sim::cargo_env::remove_inherited_cargo_env(&mut cmd);
        let status = cmd.status().expect("running cargo build");
        assert!(status.success(), "building the binaries failed: {status}");
    });
}

pub fn bin(name: &str) -> PathBuf {
    ensure_built();
    let p = bin_dir().join(format!("{name}{}", std::env::consts::EXE_SUFFIX));
    assert!(
        p.is_file(),
        "{} not found: run `cargo build --release --bins -p teleop-server -p teleop-client -p teleop-sim -p teleop-net` or `cargo test --workspace`",
        p.display()
    );
    p
}

pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A running server or client: stderr lines are collected as they come.
pub struct Proc {
    pub name: String,
    child: Child,
    stdout: Option<std::thread::JoinHandle<String>>,
    stderr: Arc<Mutex<Vec<String>>>,
    stderr_thread: Option<std::thread::JoinHandle<()>>,
}

/// How a process ended.
pub struct Ended {
    pub status: ExitStatus,
    pub stdout: String,
    pub stderr: String,
}

impl Ended {
    /// The JSON summary (the last JSON line on stdout).
    pub fn json(&self) -> Value {
        self.stdout
            .lines()
            .rev()
            .find_map(|l| serde_json::from_str::<Value>(l.trim()).ok())
            .unwrap_or_else(|| {
                panic!(
                    "no JSON summary on stdout ({}):\nstdout:\n{}\nstderr:\n{}",
                    self.status, self.stdout, self.stderr
                )
            })
    }
}

impl Proc {
    pub fn spawn(name: &str, bin_name: &str, args: &[String]) -> Proc {
        Self::spawn_in(None, name, bin_name, args)
    }

    /// Like [`Proc::spawn`], in the working directory `dir` when given.
    pub fn spawn_in(
        dir: Option<&std::path::Path>,
        name: &str,
        bin_name: &str,
        args: &[String],
    ) -> Proc {
        let mut cmd = Command::new(bin(bin_name));
        if let Some(d) = dir {
            cmd.current_dir(d);
        }
        let mut child = cmd
            .args(args)
            .env("RUST_LOG", "info,zenoh=warn")
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start {bin_name}: {e}"));
        let mut out = child.stdout.take().unwrap();
        let stdout = std::thread::spawn(move || {
            let mut s = String::new();
            let _ = out.read_to_string(&mut s);
            s
        });
        let err = child.stderr.take().unwrap();
        let lines = Arc::new(Mutex::new(Vec::new()));
        let l2 = lines.clone();
        let stderr_thread = std::thread::spawn(move || {
            for line in BufReader::new(err).lines().map_while(Result::ok) {
                l2.lock().unwrap().push(line);
            }
        });
        Proc {
            name: name.to_string(),
            child,
            stdout: Some(stdout),
            stderr: lines,
            stderr_thread: Some(stderr_thread),
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    pub fn stderr_text(&self) -> String {
        self.stderr.lock().unwrap().join("\n")
    }

    /// Wait until a stderr line contains `pat`; panics after `timeout` or if
    /// the process ends first.
    pub fn wait_for_line(&mut self, pat: &str, timeout: Duration) {
        let start = Instant::now();
        loop {
            if self.stderr.lock().unwrap().iter().any(|l| l.contains(pat)) {
                return;
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                // Let the reader catch up with the last lines.
                std::thread::sleep(Duration::from_millis(100));
                if self.stderr.lock().unwrap().iter().any(|l| l.contains(pat)) {
                    return;
                }
                panic!(
                    "{} ended ({st}) before printing {pat:?}:\n{}",
                    self.name,
                    self.stderr_text()
                );
            }
            assert!(
                start.elapsed() < timeout,
                "{} did not print {pat:?} within {timeout:?}:\n{}",
                self.name,
                self.stderr_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Send SIGTERM (the clean stop).
    pub fn terminate(&self) {
        // SAFETY: kill(2) on our own, not yet reaped child.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
    }

    /// kill -9.
    pub fn kill9(&mut self) {
        self.child.kill().expect("SIGKILL");
    }

    /// Wait for the end, at most `timeout` (then kill and panic).
    pub fn wait(mut self, timeout: Duration) -> Ended {
        let start = Instant::now();
        let status = loop {
            if let Some(st) = self.child.try_wait().unwrap() {
                break st;
            }
            if start.elapsed() > timeout {
                let _ = self.child.kill();
                let _ = self.child.wait();
                panic!(
                    "{} did not end within {timeout:?}:\n{}",
                    self.name,
                    self.stderr_text()
                );
            }
            std::thread::sleep(Duration::from_millis(20));
        };
        let stdout = self.stdout.take().unwrap().join().unwrap_or_default();
        if let Some(t) = self.stderr_thread.take() {
            let _ = t.join();
        }
        Ended {
            status,
            stdout,
            stderr: self.stderr_text(),
        }
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        // A failed test must not leave processes behind.
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

pub fn strings(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

/// Start a server listening on `port` with `extra` flags; returns once it
/// is ready (model identified, queryables declared, loop running).
pub fn server(port: u16, extra: &[&str]) -> Proc {
    server_on("tcp", port, extra)
}

/// Start a client connecting to `port` with `extra` flags.
pub fn client(port: u16, extra: &[&str]) -> Proc {
    client_on("tcp", port, extra)
}

/// Seconds, as the tests wait for processes.
pub fn secs(s: f64) -> Duration {
    Duration::from_secs_f64(s)
}

/// `tcp/127.0.0.1:<port>` or `udp/...`.
pub fn endpoint_proto(proto: &str, port: u16) -> String {
    format!("{proto}/127.0.0.1:{port}")
}

/// A free loopback UDP port.
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A running `teleop-sim link` relay: its JSON events as they come, and its
/// stdin for run-time commands (`t1 0.2`, `stats`, `quit`).
pub struct Relay {
    child: Child,
    stdin: Option<std::process::ChildStdin>,
    events: Arc<Mutex<Vec<Value>>>,
    /// The port the relay listens on (the real one: it was asked for 0).
    pub port: u16,
}

impl Relay {
    /// Start a relay in front of `target_port` with `extra` flags (`--t1`,
    /// `--jitter`, ...); returns once it listens.
    pub fn start(proto: &str, target_port: u16, extra: &[&str]) -> Relay {
        let mut args = strings(&[
            "link",
            "--proto",
            proto,
            "--listen",
            "127.0.0.1:0",
            "--target",
            &format!("127.0.0.1:{target_port}"),
            "--jsonl",
        ]);
        args.extend(strings(extra));
        let mut child = Command::new(bin("teleop-sim"))
            .args(&args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("cannot start teleop-sim link: {e}"));
        let stdin = child.stdin.take();
        let out = child.stdout.take().unwrap();
        let events = Arc::new(Mutex::new(Vec::new()));
        let ev = events.clone();
        std::thread::spawn(move || {
            for line in BufReader::new(out).lines().map_while(Result::ok) {
                if let Ok(v) = serde_json::from_str::<Value>(&line) {
                    ev.lock().unwrap().push(v);
                }
            }
        });
        let mut r = Relay {
            child,
            stdin,
            events,
            port: 0,
        };
        let listening = r.wait_event("listening", secs(30.0));
        let listen = listening["listen"].as_str().unwrap_or_default().to_string();
        r.port = listen
            .rsplit(':')
            .next()
            .and_then(|p| p.parse().ok())
            .unwrap_or_else(|| panic!("relay printed no listen port: {listening}"));
        r
    }

    /// Send one control line on the relay's stdin.
    pub fn command(&mut self, line: &str) {
        use std::io::Write;
        let stdin = self.stdin.as_mut().expect("relay stdin");
        writeln!(stdin, "{line}").expect("writing to the relay's stdin");
        stdin.flush().unwrap();
    }

    /// The first event named `name` (waits for it).
    pub fn wait_event(&mut self, name: &str, timeout: Duration) -> Value {
        let start = Instant::now();
        loop {
            if let Some(v) = self
                .events
                .lock()
                .unwrap()
                .iter()
                .find(|v| v["event"] == name)
            {
                return v.clone();
            }
            if let Ok(Some(st)) = self.child.try_wait() {
                std::thread::sleep(Duration::from_millis(100));
                if let Some(v) = self
                    .events
                    .lock()
                    .unwrap()
                    .iter()
                    .find(|v| v["event"] == name)
                {
                    return v.clone();
                }
                panic!("the relay ended ({st}) before its {name:?} event");
            }
            assert!(
                start.elapsed() < timeout,
                "the relay printed no {name:?} event within {timeout:?}"
            );
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// Stop it (`quit`) and return its final counters.
    pub fn stop(mut self) -> Value {
        self.command("quit");
        self.wait_event("final", secs(30.0))
    }
}

impl Drop for Relay {
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Start a server listening on `<proto>/127.0.0.1:<port>`.
pub fn server_on(proto: &str, port: u16, extra: &[&str]) -> Proc {
    let listen = endpoint_proto(proto, port);
    let mut args = vec!["--listen", listen.as_str()];
    args.extend_from_slice(extra);
    server_with(&args)
}

/// Start a client connecting to `<proto>/127.0.0.1:<port>`.
pub fn client_on(proto: &str, port: u16, extra: &[&str]) -> Proc {
    let connect = endpoint_proto(proto, port);
    let mut args = vec!["--connect", connect.as_str()];
    args.extend_from_slice(extra);
    client_with(&args)
}

/// Start a `teleop-router` with these Zenoh flags; returns once it routes.
pub fn router(args: &[&str]) -> Proc {
    let mut p = Proc::spawn("teleop-router", "teleop-router", &strings(args));
    p.wait_for_line("routing", Duration::from_secs(30));
    p
}

/// Start a server (`teleop-server --rig t --json` + `args`, nothing else
/// implied); returns once it is ready.
pub fn server_with(args: &[&str]) -> Proc {
    let mut all = strings(&["--rig", "t", "--json"]);
    all.extend(strings(args));
    let mut p = Proc::spawn("teleop-server", "teleop-server", &all);
    p.wait_for_line("ready:", Duration::from_secs(60));
    p
}

/// Start a client (`teleop-client --rig t --json` + `args`).
pub fn client_with(args: &[&str]) -> Proc {
    let mut all = strings(&["--rig", "t", "--json"]);
    all.extend(strings(args));
    Proc::spawn("teleop-client", "teleop-client", &all)
}

// ---------------------------------------------------------------------------
// The secured deployment (deploy/make-certs.sh, deploy/zenoh/*-secure.json5)

/// The directories `deploy/make-certs.sh 127.0.0.1` writes, in a fresh
/// temporary directory (removed on drop): `issuer/` (the CA), `slave-site/`
/// and `master-site/` (each a site's config and `certs/`, run from inside).
pub struct Sites {
    pub root: PathBuf,
    pub slave: PathBuf,
    pub master: PathBuf,
}

/// The repository's root.
pub fn repo_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Run `deploy/make-certs.sh 127.0.0.1` in a fresh directory named after
/// `tag` and this process.
pub fn make_sites(tag: &str) -> Sites {
    let root = std::env::temp_dir().join(format!("teleop-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&root);
    std::fs::create_dir_all(&root).unwrap();
    let out = Command::new("sh")
        .arg(repo_root().join("deploy/make-certs.sh"))
        .arg("127.0.0.1")
        .current_dir(&root)
        .output()
        .expect("running deploy/make-certs.sh (needs sh and openssl)");
    assert!(
        out.status.success(),
        "make-certs.sh failed: {}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    Sites {
        slave: root.join("slave-site"),
        master: root.join("master-site"),
        root,
    }
}

impl Sites {
    /// The password make-certs.sh wrote into `site`'s config
    /// (`master-site` or `slave-site`).
    pub fn password(&self, site: &str) -> String {
        let dir = if site == "master-site" {
            &self.master
        } else {
            &self.slave
        };
        let text = std::fs::read_to_string(dir.join(format!("{site}-secure.json5"))).unwrap();
        let line = text
            .lines()
            .find(|l| l.trim_start().starts_with("password:"))
            .expect("a password line in the generated config");
        line.split('"')
            .nth(1)
            .expect("a quoted password")
            .to_string()
    }

    /// The slave site's user/password dictionary.
    pub fn dictionary(&self) -> PathBuf {
        self.slave.join("certs/dictionary.txt")
    }

    /// Add `user:password` to the slave site's dictionary.
    pub fn add_user(&self, user: &str, password: &str) {
        use std::io::Write;
        let mut f = std::fs::OpenOptions::new()
            .append(true)
            .open(self.dictionary())
            .unwrap();
        writeln!(f, "{user}:{password}").unwrap();
    }

    /// A client certificate of the sites' CA with common name `cn`, as
    /// make-certs.sh issues the master site's: (key, certificate) in
    /// `root/<cn>/`.
    pub fn issue_client_cert(&self, cn: &str) -> (PathBuf, PathBuf) {
        let dir = self.root.join(cn);
        std::fs::create_dir_all(&dir).unwrap();
        let (key, csr, crt, ext) = (
            dir.join(format!("{cn}.key")),
            dir.join(format!("{cn}.csr")),
            dir.join(format!("{cn}.crt")),
            dir.join(format!("{cn}.ext")),
        );
        std::fs::write(
            &ext,
            "basicConstraints=CA:FALSE\nkeyUsage=digitalSignature,keyEncipherment\nextendedKeyUsage=clientAuth\n",
        )
        .unwrap();
        let run = |args: &[&std::ffi::OsStr]| {
            let out = Command::new("openssl").args(args).output().unwrap();
            assert!(
                out.status.success(),
                "openssl {args:?}: {}",
                String::from_utf8_lossy(&out.stderr)
            );
        };
        let subj = format!("/CN={cn}");
        let os = |s: &str| std::ffi::OsString::from(s);
        run(&[
            &os("req"),
            &os("-newkey"),
            &os("rsa:2048"),
            &os("-nodes"),
            &os("-sha256"),
            &os("-subj"),
            &os(&subj),
            &os("-keyout"),
            key.as_os_str(),
            &os("-out"),
            csr.as_os_str(),
        ]);
        let (ca_crt, ca_key) = (
            self.root.join("issuer/ca.crt"),
            self.root.join("issuer/ca.key"),
        );
        run(&[
            &os("x509"),
            &os("-req"),
            &os("-in"),
            csr.as_os_str(),
            &os("-CA"),
            ca_crt.as_os_str(),
            &os("-CAkey"),
            ca_key.as_os_str(),
            &os("-CAcreateserial"),
            &os("-CAserial"),
            dir.join("ca.srl").as_os_str(),
            &os("-days"),
            &os("2"),
            &os("-sha256"),
            &os("-extfile"),
            ext.as_os_str(),
            &os("-out"),
            crt.as_os_str(),
        ]);
        (key, crt)
    }

    /// A Zenoh JSON5 config (absolute paths) for a session of this test
    /// process that connects to the slave site over QUIC as `user` with
    /// `password` and, if given, the client certificate `cert` (key,
    /// certificate); in `mode` ("client" or "peer"). Written to
    /// `root/<name>.json5`, whose path is returned.
    pub fn session_config(
        &self,
        name: &str,
        mode: &str,
        user: Option<(&str, &str)>,
        cert: Option<(&std::path::Path, &std::path::Path)>,
    ) -> PathBuf {
        let ca = self.master.join("certs/ca.crt");
        let tls = match cert {
            Some((key, crt)) => format!(
                r#"root_ca_certificate: "{}", enable_mtls: true,
                   connect_private_key: "{}", connect_certificate: "{}""#,
                ca.display(),
                key.display(),
                crt.display()
            ),
            None => format!(r#"root_ca_certificate: "{}""#, ca.display()),
        };
        let auth = match user {
            Some((u, p)) => format!(r#"auth: {{ usrpwd: {{ user: "{u}", password: "{p}" }} }},"#),
            None => String::new(),
        };
        let text = format!(
            r#"{{
  mode: "{mode}",
  listen: {{ endpoints: [] }},
  scouting: {{ multicast: {{ enabled: false }}, gossip: {{ enabled: false }} }},
  transport: {{
    link: {{ protocols: ["quic"], tls: {{ {tls} }} }},
    {auth}
  }},
}}"#
        );
        let path = self.root.join(format!("{name}.json5"));
        std::fs::write(&path, text).unwrap();
        path
    }

    /// The master site's own certificate (key, certificate).
    pub fn master_cert(&self) -> (PathBuf, PathBuf) {
        (
            self.master.join("certs/master-site.key"),
            self.master.join("certs/master-site.crt"),
        )
    }
}

impl Drop for Sites {
    fn drop(&mut self) {
        let _ = std::fs::remove_dir_all(&self.root);
    }
}

/// Start the secured server in `sites.slave` on `quic/127.0.0.1:<port>`
/// (rig t, `--json`, wan's gains) with `extra` flags; returns once ready.
pub fn secured_server(sites: &Sites, port: u16, extra: &[&str]) -> Proc {
    let mut args = strings(&[
        "--zenoh-config",
        "slave-site-secure.json5",
        "--listen",
        &format!("quic/127.0.0.1:{port}"),
        "--rig",
        "t",
        "--json",
        "--preset",
        "wan",
    ]);
    args.extend(strings(extra));
    let mut p = Proc::spawn_in(Some(&sites.slave), "teleop-server", "teleop-server", &args);
    p.wait_for_line("ready:", secs(90.0));
    p
}

/// Start a client in `sites.master` with the Zenoh config `config` (a path
/// relative to that directory, or absolute) connecting to
/// `quic/127.0.0.1:<port>` (rig t, `--json`, wan's gains) with `extra`.
pub fn secured_client(sites: &Sites, config: &str, port: u16, extra: &[&str]) -> Proc {
    let mut args = strings(&[
        "--zenoh-config",
        config,
        "--connect",
        &format!("quic/127.0.0.1:{port}"),
        "--rig",
        "t",
        "--json",
        "--preset",
        "wan",
    ]);
    args.extend(strings(extra));
    Proc::spawn_in(Some(&sites.master), "teleop-client", "teleop-client", &args)
}

/// Start a client with `start` until one engages (prints `ENGAGED`), within
/// `timeout` each: a handshake the server refuses because the round trip
/// it measured exceeds what the gains tolerate (on a loaded 2-core machine
/// the probes' p99 reaches hundreds of ms now and then) is tried again, up
/// to `attempts` starts in all. Returns the engaged client and how many
/// such refusals came first; panics on any other end.
pub fn engaged_client(
    mut start: impl FnMut() -> Proc,
    attempts: usize,
    timeout: Duration,
) -> (Proc, u64) {
    let mut refusals = 0;
    loop {
        let mut p = start();
        let t0 = Instant::now();
        loop {
            if p.stderr
                .lock()
                .unwrap()
                .iter()
                .any(|l| l.contains("ENGAGED"))
            {
                return (p, refusals);
            }
            if let Ok(Some(_)) = p.child.try_wait() {
                break;
            }
            assert!(
                t0.elapsed() < timeout,
                "{} did not engage within {timeout:?}:\n{}",
                p.name,
                p.stderr_text()
            );
            std::thread::sleep(Duration::from_millis(20));
        }
        let name = p.name.clone();
        let ended = p.wait(secs(30.0));
        let delay_refusal = ended.status.code() == Some(3)
            && ended.stderr.contains("round-trip delay")
            && ended.stderr.contains("tolerate");
        refusals += 1;
        assert!(
            delay_refusal && (refusals as usize) < attempts,
            "{name} ended ({}) without engaging (start {refusals} of {attempts}):\n{}",
            ended.status,
            ended.stderr
        );
        eprintln!("note: {name}: the handshake was refused for the round trip measured on this loaded machine; starting it again");
    }
}

// ---------------------------------------------------------------------------
// A raw handshake, as a third party on the rig's network can send one

/// Send one handshake request on `key` as any Zenoh peer can (every
/// queryable asked, no consolidation); every answer, decoded.
pub async fn handshake_on(
    z: &zenoh::Session,
    key: &str,
    req: &teleop_common::protocol::HandshakeRequest,
) -> Vec<anyhow::Result<teleop_common::protocol::HandshakeReply>> {
    use teleop_common::protocol::{decode, encode_to_vec, HandshakeReply};
    use zenoh::query::{ConsolidationMode, QueryTarget};
    let replies = z
        .get(key.to_string())
        .payload(encode_to_vec(req).unwrap())
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(secs(60.0))
        .await
        .unwrap();
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        out.push(match r.result() {
            Ok(s) => decode::<HandshakeReply>(&s.payload().to_bytes()).map_err(Into::into),
            Err(e) => Err(anyhow::anyhow!("error reply: {e:?}")),
        });
    }
    out
}
