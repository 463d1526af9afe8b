//! teleop-sim: the simulator, the offline experiments and the tools.
//! Exit status: 0 on success (a stability report is a success whether the
//! gains pass or not), 2 on bad input with a message that names the problem;
//! `terminations` also exits 1 (a certified case not bounded) or 3 (the
//! certificate refuses).

mod cli;

use clap::Parser;

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = cli::Cli::parse();
    match cli::run(args) {
        Ok(code) => std::process::exit(code),
        Err(e) => {
            eprintln!("teleop-sim: error: {e:#}");
            std::process::exit(2);
        }
    }
}
