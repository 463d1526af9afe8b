//! teleop-client binary: parse, set up, run, print the summary.

use clap::Parser;
use teleop_client::cli::Args;
use teleop_client::node::{self, ClientSetup};
use teleop_client::script::parse_script;
use teleop_sim::world::{SimMaster, TaskKind, WorldParams};

fn setup(args: Args) -> anyhow::Result<ClientSetup> {
    args.validate()?;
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
    let device = SimMaster::new(&world.master, &world.operator, world.seed)
        .map_err(|e| anyhow::anyhow!("world: {e}"))?;
    Ok(ClientSetup {
        args,
        cfg,
        cfg_name,
        device,
    })
}

fn main() {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info,zenoh=warn")),
        )
        .with_writer(std::io::stderr)
        .init();
    let args = Args::parse();
    let json = args.json;
    let setup = match setup(args) {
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
    match runtime.block_on(node::run(setup)) {
        Ok(summary) => {
            if let (Some(r), false) = (
                &summary.refusal,
                summary.handshake == node::HandshakeOutcome::Accepted,
            ) {
                eprintln!("teleop-client: {r}");
            }
            if json {
                match serde_json::to_string(&summary) {
                    Ok(s) => println!("{s}"),
                    Err(e) => eprintln!("teleop-client: cannot encode the summary: {e}"),
                }
            } else {
                node::print_text(&summary);
            }
            std::process::exit(summary.exit_code());
        }
        Err(e) => {
            eprintln!("teleop-client: error: {e:#}");
            std::process::exit(1);
        }
    }
}
