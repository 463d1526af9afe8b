//! The offline experiments: which preset, delays, duration and world
//! settings each starts from, and the run's own `run.*` settings. Everything
//! here is a default: `--preset/--config`, `--t1/--t2`, `--seed` and
//! `--set key=value` (config keys, `world.*`, `run.*`) override it.

use super::impaired::{LinkImpairment, LINK_KEYS};
use super::RunError;
use teleop_common::config::Config;

/// One of the paper's experiments (issue 3).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Scenario {
    /// Open loop, no compensation: the raw hysteresis loops (full-stroke
    /// triangle, 0..10 V); also the identification sweeps.
    Sweep,
    /// The inverse PI model alone, open loop, on a desired triangle.
    Feedforward,
    /// Teleoperated free motion (PI + SMCPE), no cell.
    Free,
    /// Approach, contact, puncture, retract; no delay (Figs 8-9).
    Inject,
    /// The same with T1 = 0.3 s, T2 = 0.1 s (Figs 10-11).
    InjectDelay,
}

/// Scenario names as the CLI spells them.
pub const SCENARIO_NAMES: [&str; 5] = ["sweep", "feedforward", "free", "inject", "inject-delay"];

impl Scenario {
    pub fn from_name(name: &str) -> Option<Scenario> {
        Some(match name {
            "sweep" => Scenario::Sweep,
            "feedforward" => Scenario::Feedforward,
            "free" => Scenario::Free,
            "inject" => Scenario::Inject,
            "inject-delay" => Scenario::InjectDelay,
            _ => return None,
        })
    }

    pub fn name(self) -> &'static str {
        match self {
            Scenario::Sweep => "sweep",
            Scenario::Feedforward => "feedforward",
            Scenario::Free => "free",
            Scenario::Inject => "inject",
            Scenario::InjectDelay => "inject-delay",
        }
    }

    /// Master, link and slave in the loop (SlaveSite + MasterSite), as
    /// opposed to the stage driven open loop.
    pub fn is_teleoperated(self) -> bool {
        matches!(
            self,
            Scenario::Free | Scenario::Inject | Scenario::InjectDelay
        )
    }

    /// `wan` for inject-delay (the only preset certified for 0.4 s; the
    /// paper's gains are not, see DESIGN §5), `loopback` for the rest.
    pub fn default_preset(self) -> &'static str {
        match self {
            Scenario::InjectDelay => "wan",
            _ => "loopback",
        }
    }

    /// (T1, T2) [s]: the paper's 0.3 s and 0.1 s for inject-delay, else 0.
    pub fn default_delays_s(self) -> (f64, f64) {
        match self {
            Scenario::InjectDelay => (0.3, 0.1),
            _ => (0.0, 0.0),
        }
    }

    /// Simulated time after engagement (or of the open-loop drive) [s].
    pub fn default_duration_s(self) -> f64 {
        match self {
            // 3 triangles of 2 s.
            Scenario::Sweep => 6.0,
            // 1 s lead-in and 3 triangles of 2 s.
            Scenario::Feedforward => 7.0,
            // The 0.2 -> 2 Hz chirp (world default operator.free_motion).
            Scenario::Free => 10.0,
            // Approach ~1.3 s, press ~3.5 s, react, hold 1 s, retract ~3 s.
            Scenario::Inject => 10.0,
            // The same, plus T1 before the stage moves and T2 before the
            // hand feels the puncture.
            Scenario::InjectDelay => 11.0,
        }
    }

    /// World settings (`WorldParams::set` keys) applied before the user's
    /// `world.*` overrides.
    pub fn world_defaults(self, cfg: &Config) -> Vec<(String, String)> {
        let mut v: Vec<(String, String)> = Vec::new();
        let mut set = |k: &str, val: String| v.push((k.to_string(), val));
        match self {
            Scenario::Sweep | Scenario::Feedforward => {
                set("cell.enabled", "false".into());
                set("operator.task", "idle".into());
            }
            Scenario::Free => {
                set("cell.enabled", "false".into());
                set("operator.task", "free_motion".into());
                // The whole chirp within the default duration, and the
                // needle within 26..90 um from the 20 um start (1 rad of
                // handle = 31.8 um): inside the travel and the range the
                // identification sweep covered.
                set(
                    "operator.free_motion.sweep_duration_s",
                    format!("{:e}", self.default_duration_s()),
                );
                set("operator.free_motion.center_rad", "1.2".into());
                // Up to 1 Hz: at 2 Hz (the world's default end) the presets'
                // 5 N s/m of handle damping needs more than the motor's
                // 0.5 N m, the master saturates, and theta''_d is no longer
                // the handle's acceleration (105 nm RMS instead of ~30).
                set("operator.free_motion.end_frequency_hz", "1.0".into());
                set("operator.free_motion.amplitude_rad", "1.0".into());
            }
            Scenario::Inject | Scenario::InjectDelay => {
                set("cell.enabled", "true".into());
                set("operator.task", "injection".into());
                // The world's geometry shifted by the 20 um start: the
                // membrane 25 um ahead of the needle (the hand slows at
                // 0.8 rad = 25 um), puncture ~30 um deeper; the hand gives up
                // at 2.3 rad = 93 um, inside the allowed travel.
                set("cell.surface_position_m", "45e-6".into());
                set("operator.injection.max_angle_rad", "2.3".into());
                // The hand takes 1 mN at the needle, as felt (kf x 1 mN), for
                // contact: the world's 0.3 N default suits kf = 400 only, and
                // the presets' kf = 100 render a 3 mN puncture as 0.3 N.
                set(
                    "operator.injection.contact_force_n",
                    format!("{:e}", cfg.scaling.force * 1e-3),
                );
                // The hand watches the rendered force kf Fe (the master's
                // hint), not the whole handle force: the presets' 5 N s/m of
                // handle damping alone is 0.45 N at the approach speed,
                // which the hand would take for contact.
                set("operator.felt_force", "hint".into());
            }
        }
        v
    }
}

/// The run's own settings, `--set run.<key>=<value>`.
#[derive(Debug, Clone, PartialEq)]
pub struct RunSettings {
    /// Simulated time [s] (`run.duration_s`).
    pub duration_s: f64,
    /// Where the slave site parks the needle (closed loop on its ramp, after
    /// the conditioning cycle) before the session starts at t = 0 [m]
    /// (`run.start_position_m`). At 0 V a
    /// fresh stage rests below the allowed travel, which would hold at once;
    /// after conditioning, 0 V is ~15 um, and the identification sweep
    /// (0..10 V) covered ~15..113 um: 20 um keeps the run inside it.
    pub start_position_m: f64,
    /// Longest that parking may take beyond the ramp's own travel time
    /// (distance / Hold speed), settling included, before the run is
    /// refused [s] (`run.park_s`); not recorded.
    pub park_s: f64,
    /// Play operators of the identified PI model (`run.operators`).
    pub operators: usize,
    /// Identify Kuhnen's modified PI instead of the plain one
    /// (`run.modified`).
    pub modified: bool,
    /// Threads of the teleoperated loop (`run.threads`, default 1): 2 runs
    /// the master's half on a second core, the same run bit for bit. Not
    /// the default: on the 2-vCPU machines this is measured on, two busy
    /// threads sometimes run at half speed each (the host shares a core
    /// between the vCPUs), and then a split run is slower than one thread
    /// (docs/SIMULATION.md, Speed).
    pub threads: usize,
    /// The link beyond its constant delays T1, T2 (`run.link.*`): jitter,
    /// delay steps, loss, TCP or UDP (`runner::impaired`).
    pub link: LinkImpairment,
}

/// The `run.*` keys, for messages.
pub const RUN_KEYS: [&str; 6] = [
    "run.duration_s",
    "run.start_position_m",
    "run.park_s",
    "run.operators",
    "run.modified",
    "run.threads",
];

impl RunSettings {
    pub fn defaults(scenario: Scenario) -> RunSettings {
        RunSettings {
            duration_s: scenario.default_duration_s(),
            start_position_m: 20e-6,
            park_s: 1.0,
            operators: 5,
            modified: false,
            threads: 1,
            link: LinkImpairment::default(),
        }
    }

    /// Set one `run.*` key; unknown keys and bad values are named.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), RunError> {
        let bad = |why: String| RunError::Setting {
            key: key.to_string(),
            why,
        };
        let num = || -> Result<f64, RunError> {
            value
                .trim()
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| bad(format!("`{value}` is not a finite number")))
        };
        match key {
            "run.duration_s" => {
                let d = num()?;
                if !(d > 0.0 && d <= 3600.0) {
                    return Err(bad("must be in (0, 3600] s".into()));
                }
                self.duration_s = d;
            }
            "run.start_position_m" => self.start_position_m = num()?,
            "run.park_s" => {
                let p = num()?;
                if !(0.01..=60.0).contains(&p) {
                    return Err(bad("must be in [0.01, 60] s".into()));
                }
                self.park_s = p;
            }
            "run.operators" => {
                self.operators = value
                    .trim()
                    .parse::<usize>()
                    .map_err(|_| bad(format!("`{value}` is not a whole number")))?;
            }
            "run.modified" => {
                self.modified = value
                    .trim()
                    .parse::<bool>()
                    .map_err(|_| bad(format!("`{value}` is not true or false")))?;
            }
            "run.threads" => {
                self.threads = match value.trim() {
                    "1" => 1,
                    "2" => 2,
                    _ => return Err(bad(format!("`{value}` is not 1 or 2"))),
                };
            }
            _ if key.starts_with("run.link.") => self.link.set(key, value)?,
            _ => {
                return Err(bad(format!(
                    "unknown run setting (known: {}, {})",
                    RUN_KEYS.join(", "),
                    LINK_KEYS.join(", ")
                )))
            }
        }
        Ok(())
    }

    /// What no single key can check, once every `run.*` key is set.
    pub fn check(&self, scenario: Scenario) -> Result<(), RunError> {
        self.link.check()?;
        if !self.link.is_impaired() {
            return Ok(());
        }
        if !scenario.is_teleoperated() {
            return Err(RunError::Setting {
                key: "run.link".into(),
                why: format!("the {} scenario has no link", scenario.name()),
            });
        }
        if self.threads == 2 {
            // The split loop's halves meet on the constant line's schedule.
            return Err(RunError::Setting {
                key: "run.threads".into(),
                why: "2 runs only on a constant-delay link; with run.link.* (jitter, delay \
                      steps, loss, udp) use run.threads=1"
                    .into(),
            });
        }
        Ok(())
    }
}
