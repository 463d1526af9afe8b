//! Command line of teleop-client.

use clap::Parser;
use std::path::PathBuf;
use teleop_common::config::Config;
use teleop_net::ZenohArgs;

/// Endpoint the client connects to when neither --connect nor a Zenoh
/// config file says otherwise: the server's default listen endpoint.
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";

/// Master devices this build knows.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Device {
    /// The simulated motorised handle and the operator's hand of teleop-sim
    /// (`[world]` table; the hand's task is `world.operator.task`, injection
    /// by default).
    Sim,
}

/// teleop-client: the master site. Handshakes with the server (which checks
/// that the pair is absolutely stable at the measured delay), then runs the
/// handle's impedance loop, sends its state and renders the force it gets.
///
/// Without --connect or a Zenoh config file it connects to
/// tcp/127.0.0.1:7447, the server's default listen endpoint.
///
/// Exit status: 0 after a session that ended normally (--duration, Ctrl-C,
/// SIGTERM), 2 on bad input, 3 when the server refused the handshake (the
/// reason is printed), 4 when no server answered or the server went away,
/// 1 on any other failure.
#[derive(Parser, Debug, Clone)]
#[command(name = "teleop-client", version)]
pub struct Args {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Rig name: every key is under teleop/@v1/<rig>/.
    #[arg(long, default_value = "rig")]
    pub rig: String,
    /// Who this operator is (a key-expression chunk: A-Z a-z 0-9 _ . -).
    #[arg(long, default_value = "operator")]
    pub client_id: String,
    /// A TOML config file (`teleop-sim preset loopback` prints one).
    #[arg(long, value_name = "FILE", conflicts_with = "preset")]
    pub config: Option<PathBuf>,
    /// A built-in preset: paper, loopback or wan [default: loopback].
    #[arg(long, value_name = "NAME")]
    pub preset: Option<String>,
    /// Override one config key (repeatable; world.* keys reach the simulated
    /// handle and hand, e.g. --set world.operator.task=free_motion).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Master device.
    #[arg(long, value_enum, default_value = "sim")]
    pub device: Device,
    /// The simulated hand follows this scripted trajectory instead of its
    /// task: CSV lines `time_s,angle_rad` (see the crate docs, `script` module).
    #[arg(long, value_name = "FILE")]
    pub script: Option<PathBuf>,
    /// End the session after this many seconds of engagement.
    #[arg(long, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Write one CSV row per loop sample (the simulator's record format).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Print the exit summary as one JSON object on stdout (status lines
    /// then go to stderr).
    #[arg(long)]
    pub json: bool,
    /// Busy-wait this long before each loop deadline [us]; 0 = sleep only.
    #[arg(long, value_name = "US", default_value_t = 10.0)]
    pub spin_us: f64,
    /// Run the loop thread SCHED_FIFO at this priority (1-99; needs
    /// CAP_SYS_NICE or an rtprio limit). Falls back to normal scheduling,
    /// with a warning, when refused.
    #[arg(long, value_name = "PRIORITY", value_parser = clap::value_parser!(i32).range(1..=99))]
    pub rt_priority: Option<i32>,
    /// Round-trip probes sent to the server before the handshake.
    #[arg(long, value_name = "N", default_value_t = 20)]
    pub probes: usize,
    /// Print a status line (and publish the status) this often [s].
    #[arg(long, value_name = "SECONDS", default_value_t = 0.5)]
    pub status_every: f64,
    /// Wait this long for the server's session queryable [s].
    #[arg(long, value_name = "SECONDS", default_value_t = 10.0)]
    pub wait_server: f64,
}

impl Args {
    /// The config, from the file or the preset, with the overrides, and a name for it.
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
        if !(self.wait_server.is_finite() && self.wait_server > 0.0) {
            anyhow::bail!("--wait-server {}: must be > 0", self.wait_server);
        }
        if self.probes == 0 || self.probes > 1000 {
            anyhow::bail!("--probes {}: must be between 1 and 1000", self.probes);
        }
        let keys = teleop_common::protocol::Keys::new(&self.rig)
            .map_err(|e| anyhow::anyhow!("--rig: {e}"))?;
        keys.alive_client(&self.client_id)
            .map_err(|e| anyhow::anyhow!("--client-id: {e}"))?;
        Ok(())
    }

    /// The Zenoh options, connecting to the server's default endpoint when
    /// nothing else says where the server is.
    pub fn zenoh_args(&self) -> ZenohArgs {
        let mut z = self.zenoh.clone();
        let env_file = std::env::var(zenoh::Config::DEFAULT_CONFIG_PATH_ENV)
            .ok()
            .filter(|s| !s.is_empty());
        if z.connect.is_empty() && z.zenoh_config.is_none() && env_file.is_none() {
            z.connect.push(DEFAULT_CONNECT.to_string());
        }
        z
    }
}
