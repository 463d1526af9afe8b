//! teleop-router: a Zenoh router for one site, for routed deployments where
//! the server and the client connect as Zenoh clients to their site's router
//! and the routers connect to each other.
//!
//!   teleop-router --listen tcp/127.0.0.1:7501
//!   teleop-router --listen tcp/127.0.0.1:7502 --connect tcp/127.0.0.1:7501
//!
//! Takes the same Zenoh options as the server and the client (including
//! `--zenoh-config` for TLS and user/password auth); the mode is always router.
//! Runs until SIGINT or SIGTERM, or for `--duration` seconds.

use clap::Parser;
use std::io::IsTerminal;
use teleop_common::report::exit;
use teleop_net::{open_session, ZenohArgs, ZenohMode};

#[derive(Parser, Debug)]
#[command(
    name = "teleop-router",
    version,
    about = "A Zenoh router for one teleoperation site"
)]
struct Cli {
    #[command(flatten)]
    zenoh: ZenohArgs,
    /// Stop after this many seconds (default: run until a signal).
    #[arg(long, allow_negative_numbers = true, value_name = "SECONDS")]
    duration: Option<f64>,
}

fn main() {
    teleop_net::logging::init(std::io::stderr, std::io::stderr().is_terminal());
    let mut cli = Cli::parse();
    if let Some(m) = cli.zenoh.mode.filter(|m| *m != ZenohMode::Router) {
        eprintln!(
            "teleop-router: error: --mode {m:?} given, but a router is always in router mode"
        );
        std::process::exit(2);
    }
    cli.zenoh.mode = Some(ZenohMode::Router);
    if let Some(d) = cli.duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        eprintln!("teleop-router: error: --duration {d}: must be a number of seconds > 0");
        std::process::exit(2);
    }
    let rt = match tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
    {
        Ok(rt) => rt,
        Err(e) => {
            eprintln!("teleop-router: error: cannot start the async runtime: {e}");
            std::process::exit(1);
        }
    };
    let code = rt.block_on(async move {
        let session = match open_session(&cli.zenoh).await {
            Ok(s) => s,
            Err(e) => {
                let text = teleop_net::zenoh_opts::without_source_paths(&format!("{e:#}"));
                eprintln!("teleop-router: error: {text}");
                // A router that cannot listen or connect: its input is wrong.
                return match teleop_net::exit_code_of(&e) {
                    exit::FAILURE => exit::BAD_INPUT,
                    code => code,
                };
            }
        };
        eprintln!(
            "teleop-router: routing (zid {}), listening on {:?}, connecting to {:?}",
            session.zid(),
            cli.zenoh.listen,
            cli.zenoh.connect
        );
        let stop = async {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            tokio::select! {
                _ = tokio::signal::ctrl_c() => {}
                _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
            }
        };
        match cli.duration {
            Some(d) => {
                tokio::select! {
                    _ = stop => {}
                    _ = tokio::time::sleep(std::time::Duration::from_secs_f64(d)) => {}
                }
            }
            None => stop.await,
        }
        if let Err(e) = session.close().await {
            eprintln!("teleop-router: closing: {e}");
        }
        eprintln!("teleop-router: stopped");
        0
    });
    std::process::exit(code);
}
