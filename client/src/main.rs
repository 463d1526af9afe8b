//! teleop-client binary: parse, set up, run, print the summary.

use clap::Parser;
use std::io::IsTerminal;
use teleop_client::cli::Args;
use teleop_client::drivers::{self, DriverContext};
use teleop_client::logs::LogRouter;
use teleop_client::node::{self, ClientSetup};
use teleop_client::script::parse_script;
use teleop_client::summary;
use teleop_common::record::Row;
use teleop_common::report::exit;
use teleop_net::record::{Recorder, RECORD_QUEUE_ROWS};

fn setup(args: Args, logs: LogRouter) -> anyhow::Result<ClientSetup> {
    args.validate()?;
    // The Zenoh config as the session will get it: a bad file or a
    // placeholder password is bad input (exit 2), refused before anything slow.
    teleop_net::zenoh_opts::check_config(&args.zenoh_args())?;
    // Before anything slow: an unknown device is refused at once.
    let driver = drivers::find(&args.driver)?;
    let dashboard = args.dashboard(
        std::io::stdout().is_terminal(),
        std::io::stdin().is_terminal(),
    )?;
    let (cfg, cfg_name) = args.load_config()?;
    let script = match &args.script {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("cannot read the script {}: {e}", path.display()))?;
            Some(parse_script(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?)
        }
        None => None,
    };
    // Opened here, before the handshake: a record that cannot be written is
    // bad input (exit 2), found before a server engages this client.
    let record = match &args.record {
        Some(p) => Some(Recorder::<Row>::create(p, RECORD_QUEUE_ROWS, &cfg.record)?),
        None => None,
    };
    let device = driver.open(&DriverContext {
        cfg: &cfg,
        script: script.as_deref(),
        keyboard: args.keyboard,
    })?;
    Ok(ClientSetup {
        args,
        cfg,
        cfg_name,
        device,
        dashboard,
        logs,
        record,
    })
}

fn main() {
    let logs = LogRouter::new();
    teleop_net::logging::init(logs.clone(), std::io::stderr().is_terminal());
    let args = Args::parse();
    let json = args.json;
    let setup = match setup(args, logs) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("teleop-client: error: {}", error_text(&e));
            std::process::exit(exit::BAD_INPUT);
        }
    };
    let runtime = match tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
    {
        Ok(r) => r,
        Err(e) => {
            eprintln!("teleop-client: cannot start the async runtime: {e}");
            std::process::exit(exit::FAILURE);
        }
    };
    let result = runtime.block_on(node::run(setup));
    // Whatever happened, the terminal is the user's again before we print.
    teleop_client::dashboard::restore_terminal();
    match result {
        Ok(summary) => {
            if let (Some(r), false) = (
                &summary.refusal,
                summary.handshake == summary::HandshakeOutcome::Accepted,
            ) {
                eprintln!("teleop-client: {r}");
            }
            // With --json stdout holds the JSON document alone; the text
            // goes to stderr.
            if json {
                let _ = summary::print_text(&summary, &mut std::io::stderr());
                match serde_json::to_string(&summary) {
                    Ok(s) => println!("{s}"),
                    Err(e) => eprintln!("teleop-client: cannot encode the summary: {e}"),
                }
            } else {
                let _ = summary::print_text(&summary, &mut std::io::stdout());
            }
            if let Some(p) = &summary.loop_panic {
                eprintln!("teleop-client: the master loop panicked ({p}); the motor was unpowered");
            }
            std::process::exit(summary.exit_code());
        }
        Err(e) => {
            eprintln!("teleop-client: error: {}", error_text(&e));
            std::process::exit(teleop_net::exit_code_of(&e));
        }
    }
}

/// An error for a person: its chain, without Zenoh's source locations.
fn error_text(e: &anyhow::Error) -> String {
    teleop_net::zenoh_opts::without_source_paths(&format!("{e:#}"))
}
