//! teleop-client binary: parse, set up, run, print the summary.

use clap::Parser;
use std::io::IsTerminal;
use teleop_client::cli::Args;
use teleop_client::hand::{Hand, KeyboardHand, KeyboardTarget};
use teleop_client::logs::LogRouter;
use teleop_client::node::{self, ClientSetup};
use teleop_client::script::parse_script;
use teleop_client::summary;
use teleop_world::{SimMaster, TaskKind, WorldParams};

fn setup(args: Args, logs: LogRouter) -> anyhow::Result<ClientSetup> {
    args.validate()?;
    let dashboard = args.dashboard(
        std::io::stdout().is_terminal(),
        std::io::stdin().is_terminal(),
    )?;
    let (cfg, cfg_name) = args.load_config()?;
    let text = toml::to_string(&cfg.world)
        .map_err(|e| anyhow::anyhow!("cannot re-read the [world] table: {e}"))?;
    let mut world =
        WorldParams::from_toml_str(&text).map_err(|e| anyhow::anyhow!("[world] {e}"))?;
    if let Some(path) = &args.script {
        let text = std::fs::read_to_string(path)
            .map_err(|e| anyhow::anyhow!("cannot read the script {}: {e}", path.display()))?;
        let points = parse_script(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        world.operator.task = TaskKind::Scripted;
        world.operator.scripted.points = points;
    }
    let sim = SimMaster::new(&world.master, &world.operator, world.seed)
        .map_err(|e| anyhow::anyhow!("world: {e}"))?;
    let device = if args.keyboard {
        let target = KeyboardTarget::new(world.master.initial_angle_rad);
        Hand::Keyboard(Box::new(KeyboardHand::new(sim, target)))
    } else {
        Hand::Sim(Box::new(sim))
    };
    Ok(ClientSetup {
        args,
        cfg,
        cfg_name,
        device,
        dashboard,
        logs,
    })
}

fn main() {
    let logs = LogRouter::new();
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_ansi(std::io::stderr().is_terminal())
        .with_writer(logs.clone())
        .init();
    let args = Args::parse();
    let json = args.json;
    let setup = match setup(args, logs) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("teleop-client: error: {e:#}");
            std::process::exit(2);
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
            std::process::exit(1);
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
            std::process::exit(summary.exit_code());
        }
        Err(e) => {
            eprintln!("teleop-client: error: {e:#}");
            std::process::exit(1);
        }
    }
}
