//! The `teleop-sim` subcommands, one file each.

mod delay_effects;
mod demo;
mod identify;
mod link;
mod plot;
mod preset;
mod run;
mod stability;
mod terminations;

use clap::{Parser, Subcommand};
use std::path::PathBuf;
use teleop_common::config::Config;

#[derive(Parser, Debug)]
#[command(
    name = "teleop-sim",
    version,
    about = "Simulated micro-teleoperation: experiments, identification, stability checks, the loopback demo"
)]
pub struct Cli {
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Subcommand, Debug)]
pub enum Command {
    /// Print a built-in preset as a TOML config file that --config accepts.
    Preset(preset::Args),
    /// Check Llewellyn's absolute stability of a config at a round-trip delay.
    Stability(stability::Args),
    /// Relay TCP or UDP with delay, jitter and loss (no netem here); stdin takes
    /// commands such as `t1 0.2`.
    Link(link::Args),
    /// Run an offline experiment on virtual time (sweep, feedforward, free, inject, inject-delay).
    Run(run::Args),
    /// Fit the PI hysteresis model to recorded sweeps and write the model file.
    Identify(identify::Args),
    /// Plot a record (run.csv, server.csv, client.csv) or an identification
    /// sweep (train.csv, test.csv) again.
    Plot(plot::Args),
    /// Run teleop-server and teleop-client as two processes over Zenoh on
    /// loopback: the injection scenario, a live status line, a summary, plots.
    Demo(demo::Args),
    /// Run the demo through the delay relay at several delays (0, 10, 100,
    /// 400 ms round trip, and with jitter) and tabulate and plot what the
    /// delay does to tracking, force and the operator's feel.
    DelayEffects(delay_effects::Args),
    /// Check Llewellyn's promise in the time domain: the offline loop against
    /// released, gripped, free, cell and wall terminations at 0 and at the
    /// certified round trip T; is every response bounded? Exit 0 yes, 1 no,
    /// 3 the certificate refuses T (see --help).
    Terminations(terminations::Args),
}

/// The preset every subcommand uses without --config or --preset, unless
/// its help says otherwise (`delay-effects` and `run --scenario
/// inject-delay` need `wan`'s tolerance of 0.5 s of round trip).
pub const DEFAULT_PRESET: &str = "loopback";

/// Where the control configuration comes from: a file or a preset.
#[derive(clap::Args, Debug, Clone)]
#[group(required = false, multiple = false)]
pub struct ConfigSource {
    /// A TOML config file (see `teleop-sim preset paper` for every key).
    #[arg(long, value_name = "FILE")]
    pub config: Option<PathBuf>,
    /// A built-in preset: paper, loopback or wan [default: loopback, when
    /// --config is not given either].
    #[arg(long, value_name = "NAME")]
    pub preset: Option<String>,
}

impl ConfigSource {
    /// Load once; `default_preset` applies when neither flag is given.
    pub fn load(&self, default_preset: &str) -> anyhow::Result<Config> {
        match (&self.config, &self.preset) {
            (Some(path), _) => {
                let text = std::fs::read_to_string(path)
                    .map_err(|e| anyhow::anyhow!("cannot read config {}: {e}", path.display()))?;
                Config::from_toml_str(&text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))
            }
            (None, Some(name)) => Ok(Config::preset(name)?),
            (None, None) => Ok(Config::preset(default_preset)?),
        }
    }

    /// The config's name for a summary ("preset NAME" or the file) and the
    /// preset's name, when it is one.
    pub fn label(&self, default_preset: &str) -> (String, Option<String>) {
        match (&self.config, &self.preset) {
            (Some(p), _) => (p.display().to_string(), None),
            (None, Some(n)) => (format!("preset {n}"), Some(n.clone())),
            (None, None) => (
                format!("preset {default_preset}"),
                Some(default_preset.to_string()),
            ),
        }
    }
}

/// Help text for `--preset` where the default is not [`DEFAULT_PRESET`]
/// (set with `#[command(mut_arg("preset", ...))]`).
pub fn preset_help(default: &str, why: &str) -> String {
    format!(
        "A built-in preset: paper, loopback or wan [default: {default}, when --config is not given \
         either: {why}]"
    )
}

/// A run-time failure that is not bad input (a process or a file failed):
/// exit status 1, where every other error is 2.
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct Failure(pub String);

pub fn run(cli: Cli) -> anyhow::Result<i32> {
    match cli.command {
        Command::Preset(a) => preset::run(a),
        Command::Stability(a) => stability::run(a),
        Command::Link(a) => link::run(a),
        Command::Run(a) => run::run(a),
        Command::Identify(a) => identify::run(a),
        Command::Plot(a) => plot::run(a),
        Command::Demo(a) => demo::run(a),
        Command::DelayEffects(a) => delay_effects::run(a),
        Command::Terminations(a) => terminations::run(a),
    }
}
