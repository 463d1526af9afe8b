//! Command line of teleop-client.

use clap::Parser;
use std::path::PathBuf;
use teleop_common::config::Config;
use teleop_net::ZenohArgs;

/// Endpoint the client connects to when neither --connect nor a Zenoh
/// config file says otherwise: the server's default listen endpoint.
pub const DEFAULT_CONNECT: &str = "tcp/127.0.0.1:7447";

/// How the client shows the session.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Ui {
    /// The dashboard when stdout is a terminal, plain status lines otherwise.
    Auto,
    /// The live terminal dashboard (needs a terminal on stdout and stdin).
    Dashboard,
    /// One status line per --status-every (a log line when not a terminal).
    Lines,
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
/// reason is printed: unstable at the measured delay, the two sites'
/// configs differ, the rig busy), 4 when no server answered or the server
/// went away, 5 when the session ended held by a fault or with its link
/// lost, 70 when the loop panicked, 1 on any other failure.
#[derive(Parser, Debug, Clone)]
#[command(name = "teleop-client", version)]
pub struct Args {
    #[command(flatten)]
    pub zenoh: ZenohArgs,
    /// Rig name: every key is under teleop/@v6/<rig>/.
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
    /// Master device driver, by name (`sim`: the simulated handle and
    /// operator's hand, whose task is `world.operator.task`, injection by
    /// default; an unknown name is refused with the list of known ones).
    /// See docs/DRIVERS.md.
    #[arg(long, value_name = "NAME", default_value = "sim")]
    pub driver: String,
    /// The simulated hand follows this scripted trajectory instead of its
    /// task. CSV, one `time_s,angle_rad` point per line: seconds since the
    /// session started (strictly increasing) and the handle angle the hand
    /// pulls toward (1 rad = 31.8 um of stage); linearly interpolated, held
    /// before the first and after the last point; a `time_s,angle_rad`
    /// header, blank lines and `#` comments are skipped.
    #[arg(long, value_name = "FILE", conflicts_with = "keyboard")]
    pub script: Option<PathBuf>,
    /// The simulated hand follows a target angle you move with the keys of
    /// the dashboard (Up/Right/+ and Down/Left/-: 0.05 rad = 1.6 um;
    /// PageUp/PageDown: 0.3 rad; 0: back to the start), for users without a
    /// haptic master. No force is felt by the user: the reflected force is
    /// shown on the dashboard only. Needs the dashboard.
    #[arg(long)]
    pub keyboard: bool,
    /// Dashboard or status lines (auto: the dashboard when stdout is a
    /// terminal). Dashboard keys: e engage (handshake again), h hold,
    /// q quit.
    #[arg(long, value_enum, default_value = "auto")]
    pub ui: Ui,
    /// End the session after this many seconds of engagement.
    #[arg(long, allow_negative_numbers = true, value_name = "SECONDS")]
    pub duration: Option<f64>,
    /// Write one CSV row per loop sample (the simulator's record format).
    #[arg(long, value_name = "FILE")]
    pub record: Option<PathBuf>,
    /// Print the exit summary as one JSON object on stdout (status lines
    /// then go to stderr).
    #[arg(long)]
    pub json: bool,
    /// Busy-wait this long before each loop deadline [us]; 0 = sleep only.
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
    /// Round-trip probes sent to the server before the handshake.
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
    /// Print a status line (and publish the status) this often [s].
    #[arg(
        long,
        allow_negative_numbers = true,
        value_name = "SECONDS",
        default_value_t = 0.5
    )]
    pub status_every: f64,
    /// Wait this long for the server's session queryable [s] [default: 10].
    /// Without this flag a --connect endpoint that refuses the connection
    /// (nothing listens there) ends the wait at once (exit 4); with it the
    /// client waits for a server to start.
    #[arg(long, allow_negative_numbers = true, value_name = "SECONDS")]
    pub wait_server: Option<f64>,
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

    /// Whether the dashboard runs: `--ui dashboard`, or `auto` with stdout
    /// (and stdin, for the keys) on a terminal; never with --json, whose
    /// summary goes to stdout.
    pub fn dashboard(&self, stdout_tty: bool, stdin_tty: bool) -> anyhow::Result<bool> {
        let on = match self.ui {
            Ui::Lines => false,
            Ui::Auto => stdout_tty && stdin_tty && !self.json,
            Ui::Dashboard => {
                if self.json {
                    anyhow::bail!("--ui dashboard and --json: the JSON summary needs stdout");
                }
                if !(stdout_tty && stdin_tty) {
                    anyhow::bail!(
                        "--ui dashboard needs a terminal on stdin and stdout; use --ui lines \
                         in pipes and scripts"
                    );
                }
                true
            }
        };
        if self.keyboard && !on {
            anyhow::bail!(
                "--keyboard moves the hand with the dashboard's keys: it needs the dashboard \
                 (a terminal, without --ui lines or --json)"
            );
        }
        Ok(on)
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
        if let Some(w) = self.wait_server {
            if !(w.is_finite() && w > 0.0 && w <= 3600.0) {
                anyhow::bail!("--wait-server {w}: must be > 0 s and at most 3600 s");
            }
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

#[cfg(test)]
mod tests {
    use super::*;

    fn args(extra: &[&str]) -> Args {
        let mut v = vec!["teleop-client"];
        v.extend_from_slice(extra);
        Args::try_parse_from(v).unwrap()
    }

    #[test]
    fn the_dashboard_runs_only_on_a_terminal_unless_lines_are_asked_for() {
        assert!(args(&[]).dashboard(true, true).unwrap());
        assert!(!args(&[]).dashboard(false, true).unwrap());
        assert!(!args(&[]).dashboard(true, false).unwrap());
        assert!(!args(&["--json"]).dashboard(true, true).unwrap());
        assert!(!args(&["--ui", "lines"]).dashboard(true, true).unwrap());
        assert!(args(&["--ui", "dashboard"]).dashboard(true, true).unwrap());
        let e = args(&["--ui", "dashboard"])
            .dashboard(false, true)
            .unwrap_err();
        assert!(e.to_string().contains("--ui lines"), "{e}");
        let e = args(&["--keyboard"]).dashboard(false, false).unwrap_err();
        assert!(e.to_string().contains("needs the dashboard"), "{e}");
        assert!(args(&["--keyboard"]).dashboard(true, true).unwrap());
    }

    #[test]
    fn keyboard_and_script_exclude_each_other() {
        let r = Args::try_parse_from(["teleop-client", "--keyboard", "--script", "x.csv"]);
        assert!(r.is_err());
        assert!(Args::try_parse_from(["teleop-client", "--ui", "fancy"]).is_err());
    }
}
