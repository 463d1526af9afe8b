//! Command line of teleop-server.

use clap::Parser;
use std::path::PathBuf;
use teleop_common::config::Config;
use teleop_net::ZenohArgs;

/// Listen endpoint when neither --listen nor a Zenoh config file is given:
/// loopback on a fixed port, so a client knows where to connect (Zenoh
/// cannot report the port it picked for `:0`).
pub const DEFAULT_LISTEN: &str = "tcp/127.0.0.1:7447";

/// teleop-server: the slave site. Runs the piezo stage loop, answers the
/// handshake (Llewellyn's absolute stability on the combined two-port at the
/// measured delay), follows one client's master state and reflects force.
///
/// Without --listen or a Zenoh config file it listens on tcp/127.0.0.1:7447,
/// where teleop-client connects by default.
///
/// Exit status: 0 after a clean stop (Ctrl-C, SIGTERM, --duration), 2 on bad
/// input (config, model file, record path, flags, an endpoint it cannot
/// listen on), 1 on a runtime failure (or another server live on the rig),
/// 70 when the loop panicked (the stage ramped down first).
#[derive(Parser, Debug, Clone)]
#[command(name = "teleop-server", version)]
pub struct Args {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Rig name: every key is under teleop/@v6/<rig>/.
    #[arg(long, default_value = "rig")]
    pub rig: String,
    /// A TOML config file (`teleop-sim preset loopback` prints one).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    pub config: Option<PathBuf>,
    /// A built-in preset: paper, loopback or wan [default: loopback].
    #[arg(long, value_name = "NAME")]
    pub preset: Option<String>,
    /// Override one config key, e.g. --set link.delay_excess_window_s=2.0
    /// (repeatable; world.* keys reach the simulated world).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// PI hysteresis model file (from `teleop-sim identify`). Without it the
    /// driver identifies the model at start (the sim driver does; a driver
    /// that cannot needs this file).
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Stage driver, by name (`sim`: the simulated stage; an unknown name
    /// is refused with the list of known ones). See docs/DRIVERS.md.
    #[arg(long, value_name = "NAME", default_value = "sim")]
    pub driver: String,
    /// Accept gains that fail the stability check (logged loudly): for
    /// research on the paper's gains only.
    #[arg(long)]
    pub allow_unstable: bool,
    /// Write one CSV row per loop sample (the simulator's record format).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Stop after this many seconds (as if Ctrl-C had been pressed).
    #[arg(long, allow_negative_numbers = true, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Print the exit summary as one JSON object on stdout.
    #[arg(long)]
    pub json: bool,
    /// Busy-wait this long before each loop deadline [us]; 0 = sleep only.
    /// Spinning buys timing accuracy with CPU that Zenoh may need on a
    /// machine with few cores.
    #[arg(
        long,
        allow_negative_numbers = true,
        value_name = "US",
        default_value_t = 10.0
    )]
    pub spin_us: f64,
    /// Run the loop thread SCHED_FIFO at this priority (1-99; 0 = normal
    /// scheduling, as without the flag; needs CAP_SYS_NICE or an rtprio
    /// limit). Falls back to normal scheduling, with a warning, when refused.
    #[arg(long, allow_negative_numbers = true, value_name = "PRIORITY", value_parser = clap::value_parser!(i32).range(0..=99))]
    pub rt_priority: Option<i32>,
    /// Round-trip probes the server sends to a client at the handshake.
    /// Up to N, one at a time: the first 20 always, the rest within 1 s.
    /// With 100 the p99 that enters the certificate is the second largest
    /// round trip, so one stall of the machine does not refuse the session.
    #[arg(
        long,
        allow_negative_numbers = true,
        value_name = "N",
        default_value_t = 100
    )]
    pub probes: usize,
    /// Publish the status on teleop/@v6/<rig>/status/server (and refresh
    /// the status view) this often [s].
    #[arg(
        long,
        allow_negative_numbers = true,
        value_name = "SECONDS",
        default_value_t = 0.5
    )]
    pub status_every: f64,
    /// Status view on stderr: auto = a few lines redrawn in place on a
    /// terminal, one plain `status:` line per refresh otherwise; live,
    /// lines or off to choose.
    #[arg(long, value_enum, default_value = "auto")]
    pub view: crate::status_view::ViewMode,
}

impl Args {
    /// The config, from the file or the preset, with the overrides; and a
    /// name for it (for logs and the summary).
    pub fn load_config(&self) -> anyhow::Result<(Config, String)> {
        teleop_net::config_file::load_config(
            self.config.as_deref(),
            self.preset.as_deref(),
            "loopback",
            &self.set,
        )
    }

    /// Flags that make no sense, named.
    pub fn validate(&self) -> anyhow::Result<()> {
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                anyhow::bail!("--duration {d}: must be a number of seconds > 0");
            }
        }
        if !(self.spin_us.is_finite() && (0.0..=10_000.0).contains(&self.spin_us)) {
            anyhow::bail!("--spin-us {}: must be between 0 and 10000", self.spin_us);
        }
        if !(self.status_every.is_finite() && self.status_every >= 0.01) {
            anyhow::bail!(
                "--status-every {}: must be at least 0.01 s",
                self.status_every
            );
        }
        if self.probes == 0 || self.probes > 1000 {
            anyhow::bail!("--probes {}: must be between 1 and 1000", self.probes);
        }
        teleop_common::protocol::Keys::new(&self.rig).map_err(|e| anyhow::anyhow!("--rig: {e}"))?;
        Ok(())
    }

    /// The Zenoh options with the fixed default listen endpoint filled in
    /// when nothing else says where to listen.
    pub fn zenoh_args(&self) -> ZenohArgs {
        let mut z = self.zenoh.clone();
        let env_file = std::env::var(zenoh::Config::DEFAULT_CONFIG_PATH_ENV)
            .ok()
            .filter(|s| !s.is_empty());
        if z.listen.is_empty() && z.zenoh_config.is_none() && env_file.is_none() {
            z.listen.push(DEFAULT_LISTEN.to_string());
        }
        z
    }
}
