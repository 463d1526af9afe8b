//! The one configuration type, loaded once (TOML, SI units), and the built-in
//! presets. Every key is documented with its unit in the preset files under
//! `common/presets/`, which are also what `teleop-sim preset NAME` prints.
//!
//! Loading is strict: an unknown key is an error that names it (serde's
//! `deny_unknown_fields`), and [`Config::validate`] names the dotted key of any
//! value out of range. Nothing downstream re-checks ranges.

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::control::filter::FilterSpec;
use crate::control::master::MasterParams;
use crate::control::passivity::PassivityParams;
use crate::control::smcpe::SlaveParams;
use crate::protocol::handshake::{Certificate, MasterSide, Pair, SlaveSide};
use crate::protocol::messages::{MasterImpedance, MasterPlant, SlaveImpedance};
use crate::safety::{ParkedLimits, SupervisorParams, EXCESS_BINS};
use crate::site::master::MasterSiteParams;
use crate::site::slave::SlaveSiteParams;
use crate::stability::TwoPortParams;

/// Why a configuration was refused. The message always names the key.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ConfigError {
    #[error("config is not valid TOML or has an unknown or missing key: {0}")]
    Parse(String),
    #[error("config key `{key}` = {value}: {why}")]
    OutOfRange {
        key: String,
        value: String,
        why: String,
    },
    #[error("unknown preset `{0}` (known: {known})", known = PRESET_NAMES.join(", "))]
    UnknownPreset(String),
    #[error("`--set {0}`: {1}")]
    BadOverride(String, String),
}

/// Mass-spring-damper parameters of a rotary master (about the motor axis).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RotaryImpedance {
    /// Moment of inertia [kg m^2].
    pub inertia: f64,
    /// Viscous damping [N m s/rad].
    pub damping: f64,
    /// Stiffness [N m/rad].
    pub stiffness: f64,
}

/// Mass-spring-damper parameters of the linear slave stage.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinearImpedance {
    /// Mass [kg].
    pub mass: f64,
    /// Viscous damping [N s/m].
    pub damping: f64,
    /// Stiffness [N/m].
    pub stiffness: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MasterConfig {
    /// Lever arm Lm from the motor axis to the handle's load cell [m].
    pub lever_arm: f64,
    /// Master control loop rate [Hz].
    pub rate_hz: f64,
    /// Motor torque limit [N m]; the command is clamped to +-this.
    pub torque_limit: f64,
    /// Cutoff of the filter that estimates the handle's velocity from the
    /// encoder [Hz].
    pub velocity_cutoff_hz: f64,
    /// The impedance the operator should feel (j̄m, b̄m, k̄m).
    pub desired: RotaryImpedance,
    /// The identified motor (jm, bm, km).
    pub plant: RotaryImpedance,
    /// With the slave stream lost (no fresh slave state within the
    /// session's watchdog), the rendered force fades out and the handle's
    /// law blends into damping only over this time [s] (DESIGN eq. 10.12).
    #[serde(default = "default_link_lost_fade_s")]
    pub link_lost_fade_s: f64,
    /// The handle's safe mode: the only torque is this damping on its
    /// velocity [N m s/rad] (on top of the motor's own).
    #[serde(default = "default_safe_damping")]
    pub safe_damping: f64,
}

fn default_link_lost_fade_s() -> f64 {
    0.05
}

/// About twice the paper's motor damping: a released handle stops within
/// milliseconds, a held one still moves under the hand.
fn default_safe_damping() -> f64 {
    0.005
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AmplifierConfig {
    /// Lowest amplifier input voltage [V] (E-500/E-501: -2 V = -20 V at the piezo).
    pub min_v: f64,
    /// Highest amplifier input voltage [V] (E-500/E-501: 12 V = 120 V at the piezo).
    pub max_v: f64,
    /// Largest change of the commanded input voltage [V/s]; bounds every step.
    pub slew_v_per_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SafetyConfig {
    /// Lowest stage position allowed while engaged [m]; reaching it holds.
    pub travel_min_m: f64,
    /// Highest stage position allowed while engaged [m]; reaching it holds.
    pub travel_max_m: f64,
    /// Cell-safety limit on |Fe| [N]; exceeding it holds.
    pub force_limit_n: f64,
    /// Safe position the stage returns to in Hold [m].
    pub hold_position_m: f64,
    /// Speed of the ramp to the safe position in Hold [m/s].
    pub hold_ramp_m_per_s: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlaveConfig {
    /// Slave control loop rate [Hz].
    pub rate_hz: f64,
    /// Stage travel [m] (100 um for a P-611.1S).
    pub travel_m: f64,
    /// The impedance the slave should realise against the cell (m̄s, b̄s, k̄s).
    pub desired: LinearImpedance,
    /// The identified stage (ms, bs, ks).
    pub plant: LinearImpedance,
    pub amplifier: AmplifierConfig,
    pub safety: SafetyConfig,
}

/// Sliding-mode gains (DESIGN §4).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SmcpeConfig {
    /// Switching gain gamma [N]; must exceed |P - Pest|.
    pub gamma: f64,
    /// Boundary-layer width phi [m/s] (units of S).
    pub phi: f64,
    /// Linear gain lambda on S [N s/m].
    pub lambda: f64,
    /// Cutoff of the second-order filter on x, x', x'' and the past uF [Hz].
    pub estimator_cutoff_hz: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ScalingConfig {
    /// Position scale kp: stage metres per handle radian [m/rad].
    pub position: f64,
    /// Force scale kf: handle newtons per cell newton [-].
    pub force: f64,
}

impl ScalingConfig {
    /// The one rule for kf, wherever it is checked (config, handshake
    /// request, master controller, two-port): a finite number > 0. kf = 0
    /// would reflect no force, and the two-port check divides by it.
    pub fn check_force_scale(kf: f64) -> Result<(), &'static str> {
        if kf.is_finite() && kf > 0.0 {
            Ok(())
        } else {
            Err("must be a finite number > 0")
        }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FiltersConfig {
    /// Ff: low-pass on the received force, at the master.
    pub force: FilterSpec,
    /// Fp: low-pass on the received position reference, at the slave.
    pub position: FilterSpec,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LinkConfig {
    /// State exchange rate in each direction [Hz].
    pub rate_hz: f64,
    /// Declared round-trip delay bound T1 + T2 the gains are certified for [s].
    pub delay_bound_s: f64,
    /// Margin applied to the measured round-trip p99 at the handshake [-] (>= 1).
    pub rtt_margin: f64,
    /// Hold if no master message arrives for this long [s]; 0 = derive it
    /// from the rates and the certified delay.
    pub watchdog_s: f64,
    /// W: the sliding window over which the time above the certified delay
    /// is measured (DESIGN §10, eq. 10.10) [s].
    pub delay_excess_window_s: f64,
    /// Hold when the round trip (with the exchange hold, as T counts it)
    /// was above T for more than this fraction of W [-].
    ///
    /// The defaults (`paper.toml`: W = 1 s, 0.25) are safe because: a link
    /// above T throughout holds after 0.25 s and one above T a quarter of
    /// the time or more within about W, however its good samples fall; a
    /// silent link holds on the watchdog (10 link periods + T: 20 ms for
    /// `loopback`, 0.51 s for `wan`), and a round trip not measured afresh
    /// for that long counts as above T, so neither waits for W; and W spans
    /// more than three of the presets' slowest slave time constants
    /// (b̄s/k̄s: 10 ms `loopback`, 0.31 s `wan`), so the fraction reads how
    /// the link is, not one transient of the loop, while the force and
    /// travel limits still act on every sample.
    pub delay_excess_fraction: f64,
    /// On the server: the largest delay bound, or measured round-trip p99,
    /// a client may declare at the handshake [s]. Both set T, and T the
    /// watchdog: the server, not the client, bounds how long the stage may
    /// follow a silent stream.
    #[serde(default = "default_max_client_delay_s")]
    pub max_client_delay_s: f64,
}

/// Default of `link.max_client_delay_s`: twice the `wan` preset's bound.
fn default_max_client_delay_s() -> f64 {
    1.0
}

/// How the sites write their records (`--record`): a bounded batch per
/// write and a bounded time to the disk, so that a crash loses little and
/// never leaves a torn row (net/src/record.rs).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RecordConfig {
    /// Most rows the writer serialises into one write [rows]: bounds the
    /// writer's buffer and the time it spends between two writes.
    #[serde(default = "default_batch_rows")]
    pub batch_rows: usize,
    /// Longest time between two fsyncs of the record [s]: what a power cut
    /// can lose (a killed process loses only the rows of the writer's last
    /// poll, 10 ms, whatever this is).
    #[serde(default = "default_fsync_interval_s")]
    pub fsync_interval_s: f64,
}

/// Default of `record.batch_rows`: 0.1 s of a 10 kHz loop, about 20 KB.
fn default_batch_rows() -> usize {
    1000
}

/// Default of `record.fsync_interval_s`: rows on the disk within 100 ms of
/// their sample with the writer's 10 ms poll and an fsync's own time.
fn default_fsync_interval_s() -> f64 {
    0.05
}

impl Default for RecordConfig {
    fn default() -> Self {
        Self {
            batch_rows: default_batch_rows(),
            fsync_interval_s: default_fsync_interval_s(),
        }
    }
}

pub use crate::control::passivity::PassivityMode;

/// `[passivity]`: the time-domain passivity layer (DESIGN §13). Optional in
/// a file; every bound has a default sized in §13 (eqs. 13.13-13.15).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PassivityConfig {
    /// `off` or `tdpa`.
    pub mode: PassivityMode,
    /// Largest damping the handle's passivity controller adds, at the load
    /// cell [N s/m]; 0: derived from the handle's loop (eq. 13.13).
    pub damping_max_n_s_per_m: f64,
    /// Largest admittance on the slave's reference [m/(N s)] (eq. 13.14).
    pub admittance_max_m_per_n_s: f64,
    /// Largest drift of the slave's reference from the master's [m].
    pub drift_max_m: f64,
    /// Fastest drift return [m/s] (eq. 13.10).
    pub drift_return_m_per_s: f64,
    /// Needle forces within +- this are no contact (eq. 13.3) [N].
    pub force_deadband_n: f64,
    /// J: each site plays the peer's stream this long after its fastest
    /// transit, interpolated (eq. 13.16), so that jitter reaches the loops
    /// as a constant delay; 0: the newest value as it arrives [s].
    pub playout_s: f64,
}

impl Default for PassivityConfig {
    fn default() -> Self {
        PassivityConfig {
            mode: PassivityMode::Off,
            damping_max_n_s_per_m: 0.0,
            admittance_max_m_per_n_s: 10.0,
            drift_max_m: 20e-6,
            drift_return_m_per_s: 10e-6,
            force_deadband_n: 50e-6,
            playout_s: 0.0,
        }
    }
}

/// Everything the control system needs, loaded once.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    pub master: MasterConfig,
    pub slave: SlaveConfig,
    pub smcpe: SmcpeConfig,
    pub scaling: ScalingConfig,
    pub filters: FiltersConfig,
    pub link: LinkConfig,
    /// The records' batching and syncing; optional in a file (defaults).
    #[serde(default)]
    pub record: RecordConfig,
    /// The time-domain passivity layer; optional in a file (off).
    #[serde(default)]
    pub passivity: PassivityConfig,
    /// Parameters of the simulated world (stage truth, cell, operator);
    /// validated by teleop-sim, which owns their meaning.
    #[serde(default, skip_serializing_if = "toml::Table::is_empty")]
    pub world: toml::Table,
}

/// Largest `record.batch_rows`: 10 s of a 10 kHz loop in one write.
const MAX_BATCH_ROWS: usize = 100_000;
/// Largest `record.fsync_interval_s` [s]: beyond it a power cut would lose
/// more than a short experiment.
const MAX_FSYNC_INTERVAL_S: f64 = 10.0;
/// Longest playout J [s]: what `link.max_client_delay_s` allows by default.
const MAX_PLAYOUT_S: f64 = 1.0;

/// The built-in presets, in the order they are listed.
pub const PRESET_NAMES: [&str; 3] = ["paper", "loopback", "wan"];

/// The preset files, kept as documented TOML so that what `teleop-sim preset`
/// prints is exactly what the loader reads.
pub fn preset_text(name: &str) -> Result<&'static str, ConfigError> {
    match name {
        "paper" => Ok(include_str!("../presets/paper.toml")),
        "loopback" => Ok(include_str!("../presets/loopback.toml")),
        "wan" => Ok(include_str!("../presets/wan.toml")),
        other => Err(ConfigError::UnknownPreset(other.to_string())),
    }
}

impl Config {
    /// Parse and validate a TOML document.
    ///
    /// A top-level `include = "NAME"` starts from built-in preset NAME and
    /// lets the document restate only what differs (tables merge key by
    /// key; a value replaces the included one). The presets use it so that
    /// Table 1 of the paper is written once, in `paper`.
    pub fn from_toml_str(text: &str) -> Result<Config, ConfigError> {
        let doc: toml::Table =
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?;
        let cfg: Config = if doc.contains_key(INCLUDE_KEY) {
            toml::Value::Table(resolve_includes(doc, 0)?)
                .try_into()
                .map_err(|e: toml::de::Error| ConfigError::Parse(e.to_string()))?
        } else {
            // Straight from the text: serde's errors then carry the line.
            toml::from_str(text).map_err(|e| ConfigError::Parse(e.to_string()))?
        };
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn preset(name: &str) -> Result<Config, ConfigError> {
        Config::from_toml_str(preset_text(name)?)
    }

    pub fn to_toml_string(&self) -> String {
        // Serialising plain structs of numbers cannot fail.
        toml::to_string(self).unwrap_or_default()
    }

    /// Apply `key=value` overrides on dotted keys ("smcpe.gamma=300"), then
    /// validate. Unknown keys are refused by name.
    pub fn with_overrides(&self, sets: &[String]) -> Result<Config, ConfigError> {
        let mut doc = toml::Table::try_from(self)
            .map_err(|e| ConfigError::Parse(format!("cannot re-read config: {e}")))?;
        for set in sets {
            let (key, value) = set.split_once('=').ok_or_else(|| {
                ConfigError::BadOverride(set.clone(), "expected key=value".into())
            })?;
            set_dotted(
                &mut doc,
                key.trim(),
                value.trim(),
                key.starts_with("world."),
            )
            .map_err(|why| ConfigError::BadOverride(set.clone(), why))?;
        }
        let text = toml::to_string(&doc).map_err(|e| ConfigError::Parse(e.to_string()))?;
        Config::from_toml_str(&text)
    }

    /// Range checks; each error names the dotted key.
    pub fn validate(&self) -> Result<(), ConfigError> {
        let m = &self.master;
        positive("master.lever_arm", m.lever_arm)?;
        rate("master.rate_hz", m.rate_hz)?;
        positive("master.torque_limit", m.torque_limit)?;
        positive("master.velocity_cutoff_hz", m.velocity_cutoff_hz)?;
        if m.velocity_cutoff_hz >= m.rate_hz / 2.0 {
            return Err(range(
                "master.velocity_cutoff_hz",
                m.velocity_cutoff_hz,
                "must be below half of master.rate_hz",
            ));
        }
        rotary("master.desired", &m.desired)?;
        rotary("master.plant", &m.plant)?;
        positive("master.link_lost_fade_s", m.link_lost_fade_s)?;
        if m.link_lost_fade_s > 1.0 {
            return Err(range(
                "master.link_lost_fade_s",
                m.link_lost_fade_s,
                "must be at most 1 s: the force of a lost link must go quickly",
            ));
        }
        finite("master.safe_damping", m.safe_damping)?;
        // The sampled damper on the motor's inertia has its pole at
        // 1 - b / (jm f): keep it well inside the unit circle.
        if !(0.0..=0.5 * m.plant.inertia * m.rate_hz).contains(&m.safe_damping) {
            return Err(range(
                "master.safe_damping",
                m.safe_damping,
                "must be >= 0 and <= 0.5 master.plant.inertia master.rate_hz (a sampled damper \
                 stronger than that rings)",
            ));
        }
        let s = &self.slave;
        rate("slave.rate_hz", s.rate_hz)?;
        positive("slave.travel_m", s.travel_m)?;
        linear("slave.desired", &s.desired)?;
        linear("slave.plant", &s.plant)?;
        let a = &s.amplifier;
        finite("slave.amplifier.min_v", a.min_v)?;
        finite("slave.amplifier.max_v", a.max_v)?;
        if a.max_v <= a.min_v {
            return Err(range(
                "slave.amplifier.max_v",
                a.max_v,
                "must exceed slave.amplifier.min_v",
            ));
        }
        positive("slave.amplifier.slew_v_per_s", a.slew_v_per_s)?;
        let sf = &s.safety;
        finite("slave.safety.travel_min_m", sf.travel_min_m)?;
        finite("slave.safety.travel_max_m", sf.travel_max_m)?;
        if sf.travel_max_m <= sf.travel_min_m {
            return Err(range(
                "slave.safety.travel_max_m",
                sf.travel_max_m,
                "must exceed slave.safety.travel_min_m",
            ));
        }
        if sf.travel_min_m < 0.0 || sf.travel_max_m > s.travel_m {
            return Err(range(
                "slave.safety.travel_max_m",
                sf.travel_max_m,
                "the allowed range must lie within 0..slave.travel_m",
            ));
        }
        if !(sf.travel_min_m..=sf.travel_max_m).contains(&sf.hold_position_m) {
            return Err(range(
                "slave.safety.hold_position_m",
                sf.hold_position_m,
                "must lie within travel_min_m..travel_max_m",
            ));
        }
        positive("slave.safety.force_limit_n", sf.force_limit_n)?;
        positive("slave.safety.hold_ramp_m_per_s", sf.hold_ramp_m_per_s)?;
        let c = &self.smcpe;
        non_negative("smcpe.gamma", c.gamma)?;
        positive("smcpe.phi", c.phi)?;
        non_negative("smcpe.lambda", c.lambda)?;
        positive("smcpe.estimator_cutoff_hz", c.estimator_cutoff_hz)?;
        if c.estimator_cutoff_hz >= s.rate_hz / 2.0 {
            return Err(range(
                "smcpe.estimator_cutoff_hz",
                c.estimator_cutoff_hz,
                "must be below half of slave.rate_hz",
            ));
        }
        positive("scaling.position", self.scaling.position)?;
        ScalingConfig::check_force_scale(self.scaling.force)
            .map_err(|why| range("scaling.force", self.scaling.force, why))?;
        filter("filters.force", &self.filters.force, m.rate_hz)?;
        filter("filters.position", &self.filters.position, s.rate_hz)?;
        let l = &self.link;
        rate("link.rate_hz", l.rate_hz)?;
        if l.rate_hz > m.rate_hz.min(s.rate_hz) {
            return Err(range(
                "link.rate_hz",
                l.rate_hz,
                "cannot exceed the master or slave loop rate",
            ));
        }
        non_negative("link.delay_bound_s", l.delay_bound_s)?;
        if l.delay_bound_s > 10.0 {
            return Err(range(
                "link.delay_bound_s",
                l.delay_bound_s,
                "must be at most 10 s",
            ));
        }
        if !(l.max_client_delay_s.is_finite()
            && l.max_client_delay_s >= l.delay_bound_s
            && l.max_client_delay_s <= 10.0)
        {
            return Err(range(
                "link.max_client_delay_s",
                l.max_client_delay_s,
                "must be at least link.delay_bound_s and at most 10 s",
            ));
        }
        if !(l.rtt_margin.is_finite() && l.rtt_margin >= 1.0) {
            return Err(range(
                "link.rtt_margin",
                l.rtt_margin,
                "must be a number >= 1",
            ));
        }
        non_negative("link.watchdog_s", l.watchdog_s)?;
        // Each of the window's bins spans at least one link period: it
        // measures messages, not the gaps between them.
        let shortest_window_s = EXCESS_BINS as f64 / l.rate_hz;
        if !(l.delay_excess_window_s.is_finite() && l.delay_excess_window_s >= shortest_window_s) {
            return Err(range(
                "link.delay_excess_window_s",
                l.delay_excess_window_s,
                &format!(
                    "must be at least {EXCESS_BINS} link periods ({shortest_window_s} s at link.rate_hz)"
                ),
            ));
        }
        if !(0.0..1.0).contains(&l.delay_excess_fraction) {
            return Err(range(
                "link.delay_excess_fraction",
                l.delay_excess_fraction,
                "must be >= 0 and < 1 (0: any time above T holds)",
            ));
        }
        let pv = &self.passivity;
        non_negative("passivity.damping_max_n_s_per_m", pv.damping_max_n_s_per_m)?;
        positive(
            "passivity.admittance_max_m_per_n_s",
            pv.admittance_max_m_per_n_s,
        )?;
        positive("passivity.drift_max_m", pv.drift_max_m)?;
        if pv.drift_max_m > s.travel_m {
            return Err(range(
                "passivity.drift_max_m",
                pv.drift_max_m,
                "must be at most slave.travel_m",
            ));
        }
        non_negative("passivity.drift_return_m_per_s", pv.drift_return_m_per_s)?;
        non_negative("passivity.force_deadband_n", pv.force_deadband_n)?;
        if pv.force_deadband_n >= sf.force_limit_n {
            return Err(range(
                "passivity.force_deadband_n",
                pv.force_deadband_n,
                "must be below slave.safety.force_limit_n",
            ));
        }
        non_negative("passivity.playout_s", pv.playout_s)?;
        if pv.playout_s > MAX_PLAYOUT_S {
            return Err(range(
                "passivity.playout_s",
                pv.playout_s,
                &format!("must be at most {MAX_PLAYOUT_S} s"),
            ));
        }
        if pv.playout_s > 0.0 && pv.mode != PassivityMode::Tdpa {
            // The playout delays the loops by J beyond the network: the
            // layer covers any delay, the certificate of mode off only the
            // round trip it is checked at (DESIGN §13, eq. 13.16).
            return Err(range(
                "passivity.playout_s",
                pv.playout_s,
                "needs passivity.mode = \"tdpa\": only the passivity layer covers the delay the playout adds",
            ));
        }
        let derived = self.damping_bound_n_s_per_m();
        if pv.mode == PassivityMode::Tdpa && pv.damping_max_n_s_per_m == 0.0 && derived <= 0.0 {
            return Err(range(
                "passivity.damping_max_n_s_per_m",
                derived,
                "derived bound (eq. 13.13) is not positive: the handle's own damping already \
                 uses the velocity filter's bandwidth; set it, or raise master.velocity_cutoff_hz",
            ));
        }
        let r = &self.record;
        if !(1..=MAX_BATCH_ROWS).contains(&r.batch_rows) {
            return Err(range(
                "record.batch_rows",
                r.batch_rows as f64,
                &format!("must be between 1 and {MAX_BATCH_ROWS} rows"),
            ));
        }
        if !(r.fsync_interval_s.is_finite()
            && r.fsync_interval_s > 0.0
            && r.fsync_interval_s <= MAX_FSYNC_INTERVAL_S)
        {
            return Err(range(
                "record.fsync_interval_s",
                r.fsync_interval_s,
                &format!("must be > 0 and at most {MAX_FSYNC_INTERVAL_S} s"),
            ));
        }
        Ok(())
    }

    /// The slave controller's parameters (DESIGN §4), from this config.
    pub fn slave_params(&self) -> SlaveParams {
        let s = &self.slave;
        SlaveParams {
            plant_mass_kg: s.plant.mass,
            plant_damping_n_s_per_m: s.plant.damping,
            plant_stiffness_n_per_m: s.plant.stiffness,
            desired_mass_kg: s.desired.mass,
            desired_damping_n_s_per_m: s.desired.damping,
            desired_stiffness_n_per_m: s.desired.stiffness,
            gamma_n: self.smcpe.gamma,
            phi_m_per_s: self.smcpe.phi,
            lambda_n_s_per_m: self.smcpe.lambda,
            position_scale_m_per_rad: self.scaling.position,
            reference_filter: self.filters.position,
            estimator_cutoff_hz: self.smcpe.estimator_cutoff_hz,
            v_min_v: s.amplifier.min_v,
            v_max_v: s.amplifier.max_v,
            slew_v_per_s: s.amplifier.slew_v_per_s,
            sample_rate_hz: s.rate_hz,
        }
    }

    /// The master controller's parameters (DESIGN §2), from this config.
    pub fn master_params(&self) -> MasterParams {
        let m = &self.master;
        MasterParams {
            plant_inertia_kg_m2: m.plant.inertia,
            plant_damping_n_m_s_per_rad: m.plant.damping,
            plant_stiffness_n_m_per_rad: m.plant.stiffness,
            desired_inertia_kg_m2: m.desired.inertia,
            desired_damping_n_m_s_per_rad: m.desired.damping,
            desired_stiffness_n_m_per_rad: m.desired.stiffness,
            lever_arm_m: m.lever_arm,
            force_scale: self.scaling.force,
            force_filter: self.filters.force,
            torque_limit_nm: m.torque_limit,
            sample_rate_hz: m.rate_hz,
        }
    }

    /// The slave site: controller, Hold ramp, and the supervisor's limits
    /// for a session certified at `certified_delay_s`.
    pub fn slave_site_params(&self, certified_delay_s: f64) -> SlaveSiteParams {
        SlaveSiteParams {
            controller: self.slave_params(),
            hold_position_m: self.slave.safety.hold_position_m,
            hold_ramp_m_per_s: self.slave.safety.hold_ramp_m_per_s,
            supervisor: self.supervisor_params(certified_delay_s),
            // No session, no link: no watchdog, no delay check; any
            // position below the travel's upper limit (a fresh stage rests
            // at 0 m, below the engaged travel).
            parked: ParkedLimits {
                force_limit_n: self.slave.safety.force_limit_n,
                travel_min_m: -self.slave.travel_m,
                travel_max_m: self.slave.safety.travel_max_m,
            },
            shutdown_timeout_s: self.shutdown_timeout_s(),
            passivity: self.passivity_params(),
        }
    }

    /// Longest shutdown [s]: the slowest ramp to the safe position crosses
    /// the whole travel, then the voltage crosses the amplifier's range at
    /// the slew limit, plus a second.
    pub fn shutdown_timeout_s(&self) -> f64 {
        let amp = &self.slave.amplifier;
        self.slave.travel_m / self.slave.safety.hold_ramp_m_per_s
            + (amp.max_v - amp.min_v) / amp.slew_v_per_s
            + 1.0
    }

    /// What the supervisor enforces for a session certified at
    /// `certified_delay_s`, with this config on both sides.
    pub fn supervisor_params(&self, certified_delay_s: f64) -> SupervisorParams {
        let sf = &self.slave.safety;
        SupervisorParams {
            watchdog_s: self.watchdog_s(certified_delay_s),
            delay_excess_window_s: self.link.delay_excess_window_s,
            delay_excess_fraction: self.link.delay_excess_fraction,
            certified_delay_s,
            exchange_hold_delay_s: self.pair().exchange_hold_delay_s(),
            force_limit_n: sf.force_limit_n,
            travel_min_m: sf.travel_min_m,
            travel_max_m: sf.travel_max_m,
        }
    }

    /// What the supervisor enforces in a session the handshake certified:
    /// this (the server's) config's limits with the certificate's T,
    /// watchdog and exchange hold (the pair's rates, not only this side's).
    pub fn session_supervisor_params(&self, cert: &Certificate) -> SupervisorParams {
        SupervisorParams {
            watchdog_s: cert.watchdog_s(),
            exchange_hold_delay_s: cert.pair.exchange_hold_delay_s(),
            ..self.supervisor_params(cert.certified_delay_s())
        }
    }

    /// The master site: controller and velocity estimate.
    pub fn master_site_params(&self) -> MasterSiteParams {
        MasterSiteParams {
            controller: self.master_params(),
            velocity_cutoff_hz: self.master.velocity_cutoff_hz,
            safe_damping_n_m_s_per_rad: self.master.safe_damping,
            passivity: self.passivity_params(),
        }
    }

    /// N = kf Lm / kp [-] (DESIGN eq. 13.2): work at the slave port times N
    /// is work at the handle, for the same force and motion through the
    /// scales.
    pub fn power_scale(&self) -> f64 {
        self.scaling.force * self.master.lever_arm / self.scaling.position
    }

    /// The damper bound eq. 13.13 [N s/m at the load cell]: half the handle
    /// loop's bandwidth on the desired inertia, less the desired damping
    /// that already uses it.
    pub fn damping_bound_n_s_per_m(&self) -> f64 {
        let m = &self.master;
        let lm2 = m.lever_arm * m.lever_arm;
        let omega_v = std::f64::consts::TAU * m.velocity_cutoff_hz;
        (0.5 * m.desired.inertia * omega_v - m.desired.damping) / lm2
    }

    /// The layer's parameters (DESIGN §13), or None with `passivity.mode =
    /// off`.
    pub fn passivity_params(&self) -> Option<PassivityParams> {
        let pv = &self.passivity;
        (pv.mode == PassivityMode::Tdpa).then(|| PassivityParams {
            power_scale: self.power_scale(),
            damping_max_n_s_per_m: if pv.damping_max_n_s_per_m > 0.0 {
                pv.damping_max_n_s_per_m
            } else {
                self.damping_bound_n_s_per_m()
            },
            admittance_max_m_per_n_s: pv.admittance_max_m_per_n_s,
            drift_max_m: pv.drift_max_m,
            drift_return_m_per_s: pv.drift_return_m_per_s,
            force_deadband_n: pv.force_deadband_n,
            playout_s: pv.playout_s,
        })
    }

    /// The certificate a handshake between two sites loading this config
    /// would give for `measured_rtt_p99_s` (DESIGN §9): with `passivity.mode
    /// = tdpa` the two-port is checked only at the delay the layer does not
    /// cover (eq. 13.12), the supervisor's T staying (9.2).
    pub fn certify(
        &self,
        measured_rtt_p99_s: Option<f64>,
    ) -> Result<crate::protocol::handshake::Certification, crate::stability::StabilityError> {
        self.pair().certify_mode(measured_rtt_p99_s)
    }

    /// The client's side of the handshake (DESIGN §9): what this config's
    /// master runs. `master_side().request(..)` is the handshake request.
    pub fn master_side(&self) -> MasterSide {
        let m = &self.master;
        MasterSide {
            impedance: MasterImpedance {
                inertia_kg_m2: m.desired.inertia,
                damping_n_m_s_per_rad: m.desired.damping,
                stiffness_n_m_per_rad: m.desired.stiffness,
                lever_arm_m: m.lever_arm,
            },
            plant: MasterPlant {
                inertia_kg_m2: m.plant.inertia,
                damping_n_m_s_per_rad: m.plant.damping,
                stiffness_n_m_per_rad: m.plant.stiffness,
            },
            velocity_cutoff_hz: m.velocity_cutoff_hz,
            position_scale_m_per_rad: self.scaling.position,
            force_scale: self.scaling.force,
            force_filter: self.filters.force,
            master_rate_hz: m.rate_hz,
            link_rate_hz: self.link.rate_hz,
            declared_delay_bound_s: self.link.delay_bound_s,
            passivity_mode: self.passivity.mode,
        }
    }

    /// The server's side of the handshake: what this config's slave runs.
    pub fn slave_side(&self) -> SlaveSide {
        let s = &self.slave;
        SlaveSide {
            impedance: SlaveImpedance {
                mass_kg: s.desired.mass,
                damping_n_s_per_m: s.desired.damping,
                stiffness_n_per_m: s.desired.stiffness,
            },
            position_scale_m_per_rad: self.scaling.position,
            position_filter: self.filters.position,
            slave_rate_hz: s.rate_hz,
            controller: self.slave_params(),
            link_rate_hz: self.link.rate_hz,
            declared_delay_bound_s: self.link.delay_bound_s,
            rtt_margin: self.link.rtt_margin,
            watchdog_s: self.link.watchdog_s,
            max_client_delay_s: self.link.max_client_delay_s,
            passivity_mode: self.passivity.mode,
        }
    }

    /// This config on both sides: the pair the offline runner runs and a
    /// handshake between two sites loading it would certify.
    pub fn pair(&self) -> Pair {
        Pair::new(self.master_side(), self.slave_side())
    }

    /// The two-port the stability check sees (DESIGN §5) for this config on
    /// both sides.
    pub fn two_port(&self) -> TwoPortParams {
        self.pair().two_port()
    }

    /// The round trip T a session of this config on both sides is certified
    /// for [s] ([`crate::protocol::handshake::certified_delay_s`]).
    pub fn certified_delay_s(&self, measured_rtt_p99_s: Option<f64>) -> f64 {
        self.pair().certified_delay_s(measured_rtt_p99_s)
    }

    /// The master watchdog [s] for this config on both sides
    /// ([`crate::protocol::handshake::watchdog_s`]).
    pub fn watchdog_s(&self, certified_delay_s: f64) -> f64 {
        self.pair().watchdog_s(certified_delay_s)
    }
}

/// The top-level key naming the preset a document starts from.
const INCLUDE_KEY: &str = "include";
/// Deepest chain of includes followed (a preset including one that includes...).
const MAX_INCLUDE_DEPTH: usize = 4;

/// `doc` over the preset its `include` names, recursively.
fn resolve_includes(mut doc: toml::Table, depth: usize) -> Result<toml::Table, ConfigError> {
    let Some(include) = doc.remove(INCLUDE_KEY) else {
        return Ok(doc);
    };
    let name = include.as_str().ok_or_else(|| {
        ConfigError::Parse(format!(
            "`{INCLUDE_KEY}` must name a preset ({}), not {include}",
            PRESET_NAMES.join(", ")
        ))
    })?;
    if depth >= MAX_INCLUDE_DEPTH {
        return Err(ConfigError::Parse(format!(
            "`{INCLUDE_KEY} = \"{name}\"`: more than {MAX_INCLUDE_DEPTH} nested includes (a cycle?)"
        )));
    }
    let base: toml::Table =
        toml::from_str(preset_text(name)?).map_err(|e| ConfigError::Parse(e.to_string()))?;
    let mut base = resolve_includes(base, depth + 1)?;
    merge(&mut base, doc);
    Ok(base)
}

/// Put `over` onto `base`: tables merge key by key, anything else replaces.
fn merge(base: &mut toml::Table, over: toml::Table) {
    for (k, v) in over {
        match (base.get_mut(&k), v) {
            (Some(toml::Value::Table(b)), toml::Value::Table(o)) => merge(b, o),
            (_, v) => {
                base.insert(k, v);
            }
        }
    }
}

fn set_dotted(doc: &mut toml::Table, key: &str, value: &str, create: bool) -> Result<(), String> {
    let mut parts: Vec<&str> = key.split('.').collect();
    let last = parts.pop().filter(|s| !s.is_empty()).ok_or("empty key")?;
    let mut table = doc;
    let mut path = String::new();
    for p in parts {
        path = if path.is_empty() {
            p.to_string()
        } else {
            format!("{path}.{p}")
        };
        if create && !table.contains_key(p) {
            table.insert(p.to_string(), toml::Value::Table(toml::Table::new()));
        }
        table = match table.get_mut(p) {
            Some(toml::Value::Table(t)) => t,
            Some(_) => return Err(format!("`{path}` is a value, not a section")),
            None => return Err(format!("unknown section `{path}`")),
        };
    }
    let parsed: toml::Value = match value.parse::<toml::Value>() {
        Ok(v) => v,
        // A bare word is taken as a string ("kind=bouc_wen").
        Err(_) => toml::Value::String(value.to_string()),
    };
    match table.get(last) {
        Some(old) if !create => {
            // Keep the type: integers given to float keys are accepted.
            let parsed = match (old, &parsed) {
                (toml::Value::Float(_), toml::Value::Integer(i)) => toml::Value::Float(*i as f64),
                _ => parsed,
            };
            if std::mem::discriminant(old) != std::mem::discriminant(&parsed) {
                return Err(format!("`{key}` expects a {}", old.type_str()));
            }
            table.insert(last.to_string(), parsed);
        }
        Some(_) | None if create => {
            table.insert(last.to_string(), parsed);
        }
        _ => return Err(format!("unknown key `{key}`")),
    }
    Ok(())
}

fn range(key: &str, value: f64, why: &str) -> ConfigError {
    ConfigError::OutOfRange {
        key: key.to_string(),
        // Six digits: enough to recognise what was written, never 300.
        value: crate::fmt::Sig {
            x: value,
            digits: 6,
        }
        .to_string(),
        why: why.to_string(),
    }
}
fn finite(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(range(key, v, "must be a finite number"))
    }
}
fn positive(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(range(key, v, "must be a finite number > 0"))
    }
}
fn non_negative(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(range(key, v, "must be a finite number >= 0"))
    }
}
fn rate(key: &str, v: f64) -> Result<(), ConfigError> {
    if v.is_finite() && (1.0..=100_000.0).contains(&v) {
        Ok(())
    } else {
        Err(range(key, v, "must be between 1 and 100000 Hz"))
    }
}
fn rotary(key: &str, r: &RotaryImpedance) -> Result<(), ConfigError> {
    positive(&format!("{key}.inertia"), r.inertia)?;
    non_negative(&format!("{key}.damping"), r.damping)?;
    non_negative(&format!("{key}.stiffness"), r.stiffness)
}
fn linear(key: &str, l: &LinearImpedance) -> Result<(), ConfigError> {
    positive(&format!("{key}.mass"), l.mass)?;
    non_negative(&format!("{key}.damping"), l.damping)?;
    non_negative(&format!("{key}.stiffness"), l.stiffness)
}
fn filter(key: &str, f: &FilterSpec, loop_rate_hz: f64) -> Result<(), ConfigError> {
    if f.order > 2 {
        return Err(range(
            &format!("{key}.order"),
            f.order as f64,
            "must be 0, 1 or 2",
        ));
    }
    if f.order > 0 {
        positive(&format!("{key}.cutoff_hz"), f.cutoff_hz)?;
        if f.cutoff_hz >= loop_rate_hz / 10.0 {
            return Err(range(
                &format!("{key}.cutoff_hz"),
                f.cutoff_hz,
                "must be below a tenth of the loop rate that runs it (where the discrete filter matches the model)",
            ));
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_preset_loads_and_validates() {
        for name in PRESET_NAMES {
            let cfg = Config::preset(name).unwrap_or_else(|e| panic!("{name}: {e}"));
            // What we print is what we read back.
            let again = Config::from_toml_str(&cfg.to_toml_string()).unwrap();
            assert_eq!(cfg, again, "{name}");
        }
    }

    #[test]
    fn presets_pass_or_fail_the_check_as_documented() {
        use crate::stability::check_stability;
        for (name, stable) in [("paper", false), ("loopback", true), ("wan", true)] {
            let cfg = Config::preset(name).unwrap();
            let t = cfg.certified_delay_s(None);
            let r = check_stability(&cfg.two_port(), t).unwrap();
            assert_eq!(r.absolutely_stable, stable, "{name} at T = {t} s: {r:?}");
        }
        let paper = Config::preset("paper").unwrap();
        let r = check_stability(&paper.two_port(), 0.0).unwrap();
        assert!(r.absolutely_stable, "paper gains pass at T = 0");
        // loopback covers at least 5 ms, wan at least 0.5 s.
        let lb = Config::preset("loopback").unwrap();
        assert!(lb.certified_delay_s(None) >= 0.005);
        let wan = Config::preset("wan").unwrap();
        assert!(wan.certified_delay_s(None) >= 0.5);
    }

    #[test]
    fn table_1_is_written_once_and_the_other_presets_include_it() {
        let paper = Config::preset("paper").unwrap();
        for name in ["loopback", "wan"] {
            let text = preset_text(name).unwrap();
            assert!(text.contains("include = \"paper\""), "{name}");
            assert!(
                !text.contains("[master.plant]") && !text.contains("[slave.plant]"),
                "{name} restates Table 1"
            );
            let cfg = Config::preset(name).unwrap();
            assert_eq!(cfg.master.plant, paper.master.plant, "{name}");
            assert_eq!(cfg.slave.plant, paper.slave.plant, "{name}");
        }
        // Table 1 (Zareinejad et al. 2009).
        assert_eq!(paper.slave.plant.mass, 2.17);
        assert_eq!(paper.slave.plant.damping, 1078.0);
        assert_eq!(paper.slave.plant.stiffness, 3.0e5);
        assert_eq!(paper.master.plant.inertia, 3.5e-5);
        assert_eq!(paper.master.plant.damping, 0.0023);
    }

    #[test]
    fn a_document_may_include_a_preset_and_restate_only_what_differs() {
        let cfg =
            Config::from_toml_str("include = \"loopback\"\n[smcpe]\ngamma = 300.0\n").unwrap();
        let lb = Config::preset("loopback").unwrap();
        assert_eq!(cfg.smcpe.gamma, 300.0);
        assert_eq!(cfg.smcpe.phi, lb.smcpe.phi);
        assert_eq!(cfg.slave.desired, lb.slave.desired);
        let err = Config::from_toml_str("include = \"lan\"")
            .unwrap_err()
            .to_string();
        assert!(err.contains("unknown preset `lan`"), "{err}");
        let err = Config::from_toml_str("include = 3")
            .unwrap_err()
            .to_string();
        assert!(err.contains("`include` must name a preset"), "{err}");
        // Unknown keys are still named through an include.
        let err = Config::from_toml_str("include = \"paper\"\n[smcpe]\ngama = 1.0\n")
            .unwrap_err()
            .to_string();
        assert!(err.contains("gama"), "{err}");
    }

    #[test]
    fn the_record_section_is_optional_and_its_keys_are_checked_by_name() {
        // A file written before the section existed still loads, with the
        // defaults the preset states.
        let paper = preset_text("paper").unwrap();
        let (before, _) = paper.split_once("[record]").unwrap();
        let old = Config::from_toml_str(before).unwrap();
        assert_eq!(old.record, RecordConfig::default());
        assert_eq!(Config::preset("paper").unwrap().record, old.record);
        let lb = Config::preset("loopback").unwrap();
        for (set, key) in [
            ("record.batch_rows=0", "record.batch_rows"),
            ("record.fsync_interval_s=0", "record.fsync_interval_s"),
            ("record.fsync_interval_s=60", "record.fsync_interval_s"),
        ] {
            let err = lb
                .with_overrides(&[set.to_string()])
                .unwrap_err()
                .to_string();
            assert!(err.contains(key), "{set}: {err}");
        }
        let ok = lb
            .with_overrides(&[
                "record.batch_rows=50".into(),
                "record.fsync_interval_s=0.01".into(),
            ])
            .unwrap();
        assert_eq!(
            (ok.record.batch_rows, ok.record.fsync_interval_s),
            (50, 0.01)
        );
    }

    #[test]
    fn unknown_key_is_named() {
        let text = preset_text("paper")
            .unwrap()
            .replace("[smcpe]", "[smcpe]\ngama = 1.0");
        let err = Config::from_toml_str(&text).unwrap_err().to_string();
        assert!(err.contains("gama"), "{err}");
    }

    #[test]
    fn out_of_range_is_named() {
        let cfg = Config::preset("paper").unwrap();
        let err = cfg
            .with_overrides(&["smcpe.phi=-1".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("smcpe.phi"), "{err}");
        let err = cfg
            .with_overrides(&["filters.force.order=3".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("filters.force.order"), "{err}");
        let err = cfg
            .with_overrides(&["slave.amplifier.max_v=-5".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("slave.amplifier.max_v"), "{err}");
    }

    #[test]
    fn overrides_apply_and_refuse_unknown_keys() {
        let cfg = Config::preset("paper").unwrap();
        let c2 = cfg.with_overrides(&["smcpe.gamma=300".into()]).unwrap();
        assert_eq!(c2.smcpe.gamma, 300.0);
        let err = cfg
            .with_overrides(&["smcpe.gammma=3".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("smcpe.gammma"), "{err}");
        let err = cfg
            .with_overrides(&["nosuch.key=3".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("nosuch"), "{err}");
        let err = cfg
            .with_overrides(&["smcpe.gamma=fast".into()])
            .unwrap_err()
            .to_string();
        assert!(err.contains("expects a float"), "{err}");
        // World keys are passed through for teleop-sim to validate.
        let c3 = cfg
            .with_overrides(&["world.cell.puncture_force_n=0.003".into()])
            .unwrap();
        assert!(c3.world.contains_key("cell"));
    }

    #[test]
    fn bad_toml_is_an_error_not_a_panic() {
        for text in ["", "[master", "master = 3", "\u{0}"] {
            assert!(Config::from_toml_str(text).is_err());
        }
    }
}
