//! Shared by the bench binaries of teleop-net: command-line flags, the
//! re-executed peer process, percentiles, RSS.
#![allow(dead_code)]

use std::process::{Child, Command, Stdio};
use std::time::Duration;
use teleop_net::ZenohArgs;

/// Environment variable that turns a bench binary into its peer process.
pub const ROLE_ENV: &str = "TELEOP_BENCH_ROLE";

/// `--name value` from the arguments, parsed; `default` if absent.
/// Unknown flags (cargo's `--bench`, criterion's filters) are ignored.
pub fn flag<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    match args.iter().position(|a| a == name) {
        Some(i) => match args.get(i + 1).map(|v| v.parse::<T>()) {
            Some(Ok(v)) => v,
            _ => {
                eprintln!("error: {name} needs a value");
                std::process::exit(2);
            }
        },
        None => default,
    }
}

pub fn has(args: &[String], name: &str) -> bool {
    args.iter().any(|a| a == name)
}

/// The Zenoh options of both processes (net/src/zenoh_opts.rs defaults):
/// peer, loopback TCP on a fixed port (the first process listens, the peer
/// connects), no multicast scouting.
pub fn zenoh_listen(port: u16) -> ZenohArgs {
    ZenohArgs::loopback(&[&format!("tcp/127.0.0.1:{port}")], &[])
}

pub fn zenoh_connect(port: u16) -> ZenohArgs {
    ZenohArgs::loopback(&[], &[&format!("tcp/127.0.0.1:{port}")])
}

/// Start this same binary again as the peer, with `ROLE_ENV=role` and `args`.
/// Its stdout is piped (it reports there), stderr inherited. The child is
/// killed with the parent (PR_SET_PDEATHSIG).
pub fn spawn_peer(role: &str, args: &[String]) -> Child {
    use std::os::unix::process::CommandExt;
    let exe = std::env::current_exe().expect("own executable path");
    let mut cmd = Command::new(exe);
    cmd.env(ROLE_ENV, role)
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::inherit());
    // SAFETY: prctl in the child before exec; async-signal-safe.
    unsafe {
        cmd.pre_exec(|| {
            libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL);
            Ok(())
        });
    }
    cmd.spawn().expect("cannot start the peer process")
}

/// Kill a peer still running after `grace`.
pub fn reap(mut child: Child, grace: Duration) {
    let t = std::time::Instant::now();
    while t.elapsed() < grace {
        if let Ok(Some(_)) = child.try_wait() {
            return;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let _ = child.kill();
    let _ = child.wait();
}

/// Exact quantile of sorted samples (nearest rank).
pub fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len()) - 1;
    sorted[i]
}

/// Resident set size of this process [KiB], from /proc/self/statm.
pub fn rss_kib() -> Option<u64> {
    let s = std::fs::read_to_string("/proc/self/statm").ok()?;
    let pages: u64 = s.split_whitespace().nth(1)?.parse().ok()?;
    // SAFETY: sysconf has no preconditions.
    let page = unsafe { libc::sysconf(libc::_SC_PAGESIZE) };
    Some(pages * page.max(1) as u64 / 1024)
}

/// Least-squares slope of (t, y).
pub fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    if points.len() < 2 {
        return 0.0;
    }
    let mt = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxy: f64 = points.iter().map(|p| (p.0 - mt) * (p.1 - my)).sum();
    let sxx: f64 = points.iter().map(|p| (p.0 - mt).powi(2)).sum();
    if sxx > 0.0 {
        sxy / sxx
    } else {
        0.0
    }
}
