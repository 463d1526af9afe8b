//! teleop-sim: the simulator, the offline experiments and the tools.
//!
//! Exit status (the project's table, README "Exit status"):
//! - 0 success;
//! - 1 a run-time failure that is not bad input (a process or a file
//!   failed); `terminations`: a certified case is not bounded;
//! - 2 bad input, with a message that names the problem;
//! - 3 refused: `stability` when the gains are not absolutely stable at T
//!   (ideal or as built), `terminations` when the certificate refuses T,
//!   `demo` when the handshake was refused;
//! - 4, 5, 70: `demo` passes on the client's status: no server, the
//!   session ended in a hold, a loop panicked (the server's too).

mod cli;

use clap::Parser;
use std::io::IsTerminal;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        // Colour codes only for a person at a terminal, not into a log file.
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(std::io::stderr)
        .init();
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("teleop-sim: error: {e:#}");
            let failed = e.downcast_ref::<cli::Failure>().is_some();
            std::process::exit(if failed { 1 } else { 2 });
        }
    }
}
