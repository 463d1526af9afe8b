//! The demo's child processes: finding (and under cargo, building) the
//! binaries, starting them with their output collected, waiting for them
//! within bounds, and reading the JSON summary each prints on stdout.

use anyhow::{anyhow, bail, Context};
use serde::de::DeserializeOwned;
use std::io::{BufRead, BufReader, Read, Write};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};
use teleop_sim::relay::Proto;

fn exe_name(name: &str) -> String {
    format!("{name}{}", std::env::consts::EXE_SUFFIX)
}

/// The two binaries the demo runs.
pub struct Binaries {
    pub server: PathBuf,
    pub client: PathBuf,
}

/// teleop-server and teleop-client in `bin_dir` (given), or next to this
/// executable (built first when run by cargo).
pub fn binaries(bin_dir: Option<&Path>) -> anyhow::Result<Binaries> {
    let dir = match bin_dir {
        Some(d) => d.to_path_buf(),
        None => {
            let d = std::env::current_exe()?
                .parent()
                .ok_or_else(|| anyhow!("the executable has no directory"))?
                .to_path_buf();
            build_binaries(&d)?;
            d
        }
    };
    let b = Binaries {
        server: dir.join(exe_name("teleop-server")),
        client: dir.join(exe_name("teleop-client")),
    };
    for p in [&b.server, &b.client] {
        if !p.is_file() {
            bail!(
                "{} not found: build it with `cargo build --release -p teleop-server -p teleop-client` \
                 (or run the demo through cargo, which does that)",
                p.display()
            );
        }
    }
    Ok(b)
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

pub fn free_port(proto: Proto) -> anyhow::Result<u16> {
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

/// What to watch for on a child's stderr besides copying it to its log.
#[derive(Default)]
pub struct Watch {
    /// Report once a line contains this marker.
    pub ready: Option<(&'static str, mpsc::Sender<()>)>,
    /// Hand over the lines that start with `[` (status lines).
    pub status: Option<mpsc::Sender<String>>,
}

/// A running child: its stdout collected whole (the JSON summary), its
/// stderr copied line by line to `log`.
pub struct Site {
    pub child: Child,
    pub log: PathBuf,
    stdout: Option<std::thread::JoinHandle<String>>,
    stderr: Option<std::thread::JoinHandle<()>>,
}

impl Site {
    /// Start `cmd` with piped output.
    pub fn spawn(
        name: &'static str,
        cmd: &mut Command,
        log: PathBuf,
        watch: Watch,
    ) -> anyhow::Result<Site> {
        let mut child = cmd
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("cannot start {name}"))?;
        let mut out = child.stdout.take();
        let stdout = std::thread::spawn(move || {
            let mut s = String::new();
            if let Some(o) = out.as_mut() {
                let _ = o.read_to_string(&mut s);
            }
            s
        });
        let err = child
            .stderr
            .take()
            .ok_or_else(|| anyhow!("no {name} stderr"))?;
        let stderr = match pump_stderr(err, &log, watch) {
            Ok(t) => t,
            Err(e) => {
                let _ = child.kill();
                return Err(e);
            }
        };
        Ok(Site {
            child,
            log,
            stdout: Some(stdout),
            stderr: Some(stderr),
        })
    }

    /// The last lines of its log.
    pub fn tail(&self, n: usize) -> String {
        let text = std::fs::read_to_string(&self.log).unwrap_or_default();
        let lines: Vec<&str> = text.lines().collect();
        lines[lines.len().saturating_sub(n)..].join("\n")
    }

    /// SIGTERM: the clean stop.
    pub fn terminate(&self) {
        // SAFETY: kill(2) on a child we started and have not reaped.
        unsafe {
            libc::kill(self.child.id() as libc::pid_t, libc::SIGTERM);
        }
    }

    /// Wait up to `timeout`, then kill it.
    pub fn wait_bounded(&mut self, timeout: Duration) -> anyhow::Result<ExitStatus> {
        let start = Instant::now();
        loop {
            if let Some(s) = self.child.try_wait()? {
                return Ok(s);
            }
            if start.elapsed() > timeout {
                let _ = self.child.kill();
                return Ok(self.child.wait()?);
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    /// After it ended: its stdout (all of it), once its stderr is copied.
    pub fn output(&mut self) -> String {
        if let Some(t) = self.stderr.take() {
            let _ = t.join();
        }
        self.stdout
            .take()
            .map(|t| t.join().unwrap_or_default())
            .unwrap_or_default()
    }
}

impl Drop for Site {
    /// A demo that fails half-way leaves no process behind.
    fn drop(&mut self) {
        if let Ok(None) = self.child.try_wait() {
            let _ = self.child.kill();
            let _ = self.child.wait();
        }
    }
}

/// Copy a child's stderr to `log`, watching it as `watch` asks.
fn pump_stderr(
    from: impl Read + Send + 'static,
    log: &Path,
    watch: Watch,
) -> anyhow::Result<std::thread::JoinHandle<()>> {
    let mut file =
        std::fs::File::create(log).with_context(|| format!("cannot create {}", log.display()))?;
    Ok(std::thread::spawn(move || {
        for line in BufReader::new(from).lines().map_while(Result::ok) {
            let _ = writeln!(file, "{line}");
            if let Some((marker, tx)) = &watch.ready {
                if line.contains(marker) {
                    let _ = tx.send(());
                }
            }
            if let Some(tx) = &watch.status {
                if line.starts_with('[') {
                    let _ = tx.send(line);
                } else if let Some(p) = progress_line(&line) {
                    let _ = tx.send(p);
                }
            }
        }
    }))
}

/// The client's handshake log lines (finding the server, probing, the
/// server's check) for the demo's terminal: a handshake through a slow
/// relay takes tens of seconds, which must not pass in silence.
fn progress_line(log_line: &str) -> Option<String> {
    const TARGET: &str = "teleop_client::handshake: ";
    let at = log_line.find(TARGET)?;
    Some(format!("client: {}", &log_line[at + TARGET.len()..]))
}

/// The JSON summary a site printed: its whole stdout is one document.
pub fn read_summary<T: DeserializeOwned>(stdout: &str) -> Result<T, String> {
    let text = stdout.trim();
    if text.is_empty() {
        return Err("nothing on stdout".into());
    }
    serde_json::from_str(text).map_err(|e| format!("its stdout is not its JSON summary: {e}"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_summary_is_the_whole_stdout() {
        assert_eq!(read_summary::<Vec<u32>>(" [1, 2]\n"), Ok(vec![1, 2]));
        assert!(read_summary::<Vec<u32>>("")
            .unwrap_err()
            .contains("nothing"));
        let e = read_summary::<Vec<u32>>("text\n[1]\n").unwrap_err();
        assert!(e.contains("not its JSON summary"), "{e}");
    }

    #[test]
    fn the_clients_handshake_progress_reaches_the_demos_terminal() {
        let line = "2026-12-21T17:45:16Z  INFO teleop_client::handshake: measuring the round \
                    trip (up to 100 probes, one at a time): 4 s so far";
        assert_eq!(
            progress_line(line).as_deref(),
            Some("client: measuring the round trip (up to 100 probes, one at a time): 4 s so far")
        );
        assert_eq!(
            progress_line("INFO teleop_client::node: zenoh session open"),
            None
        );
    }
}
