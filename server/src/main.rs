//! teleop-server binary: parse, set up, run, print the summary.

use clap::{CommandFactory, FromArgMatches};
use std::io::IsTerminal;
use teleop_common::record::Row;
use teleop_common::report::exit;
use teleop_net::record::{Recorder, RECORD_QUEUE_ROWS};
use teleop_server::cli::Args;
use teleop_server::drivers::{self, DriverContext};
use teleop_server::model;
use teleop_server::node::{self, ServerSetup};
use teleop_server::status_view::StatusView;
use teleop_server::summary;
use tracing::info;

fn setup(args: Args, view: StatusView) -> anyhow::Result<ServerSetup> {
    args.validate()?;
    // The Zenoh config as the session will get it: a bad file or a
    // placeholder password is bad input (exit 2), refused before anything slow.
    teleop_net::zenoh_opts::check_config(&args.zenoh_args())?;
    // Before anything slow: an unknown driver is refused at once.
    let driver = drivers::find(&args.driver)?;
    let (cfg, cfg_name) = args.load_config()?;
    // Opened before anything slow: a record that cannot be written is bad
    // input (exit 2).
    let record = match &args.record {
        Some(p) => Some(Recorder::<Row>::create(p, RECORD_QUEUE_ROWS, &cfg.record)?),
        None => None,
    };
    let ctx = DriverContext { cfg: &cfg };
    let (model, model_origin) = match (&args.model, driver.identify) {
        (Some(path), _) => (
            model::load_model_file(path)?,
            model::ModelOrigin::File {
                path: path.display().to_string(),
            },
        ),
        (None, Some(identify)) => {
            let (m, origin) = identify(&ctx)?;
            if let model::ModelOrigin::Identified { training, held_out } = &origin {
                info!(
                    "no --model given: identified a PI model from the {} stage \
                     (training sweep rms {:.2} %, held-out sweep rms {:.2} % of range)",
                    driver.name, training.rms_pct, held_out.rms_pct
                );
            }
            (m, origin)
        }
        (None, None) => anyhow::bail!(
            "--driver {}: this driver cannot identify its stage at start; give --model FILE \
             (`teleop-sim identify` on a recorded sweep writes one)",
            driver.name
        ),
    };
    let stage = (driver.open)(&ctx)?;
    Ok(ServerSetup {
        args,
        cfg,
        cfg_name,
        model,
        model_origin,
        stage,
        view,
        record,
    })
}

/// The command line, with `--listen`'s help saying the server's own
/// default (the shared Zenoh options say the client's).
fn parse_args() -> Args {
    let help = format!(
        "Endpoint to listen on, e.g. tcp/192.168.1.20:7447 (repeatable) \
         [default: {}, or the config file's]",
        teleop_server::cli::DEFAULT_LISTEN
    );
    let matches = Args::command()
        .mut_arg("listen", |a| a.help(help))
        .get_matches();
    Args::from_arg_matches(&matches).unwrap_or_else(|e| e.exit())
}

fn main() {
    // Parsed first: --view decides where the log lines go around the view.
    let args = parse_args();
    let tty = std::io::stderr().is_terminal();
    let view = StatusView::new(args.view.resolve(tty));
    teleop_net::logging::init(view.clone(), tty);
    let json = args.json;
    let setup = match setup(args, view) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("teleop-server: error: {}", error_text(&e));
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
            eprintln!("teleop-server: cannot start the async runtime: {e}");
            std::process::exit(exit::FAILURE);
        }
    };
    match runtime.block_on(node::run(setup)) {
        Ok(summary) => {
            // With --json stdout holds the JSON document alone; the text
            // goes to stderr.
            if json {
                let _ = summary::print_text(&summary, &mut std::io::stderr());
                match serde_json::to_string(&summary) {
                    Ok(s) => println!("{s}"),
                    Err(e) => eprintln!("teleop-server: cannot encode the summary: {e}"),
                }
            } else {
                let _ = summary::print_text(&summary, &mut std::io::stdout());
            }
            if let Some(p) = &summary.loop_panic {
                eprintln!(
                    "teleop-server: the slave loop panicked ({p}); the stage was ramped down"
                );
            }
            std::process::exit(summary.exit_code());
        }
        Err(e) => {
            eprintln!("teleop-server: error: {}", error_text(&e));
            std::process::exit(teleop_net::exit_code_of(&e));
        }
    }
}

/// An error for a person: its chain, without Zenoh's source locations.
fn error_text(e: &anyhow::Error) -> String {
    teleop_net::zenoh_opts::without_source_paths(&format!("{e:#}"))
}
