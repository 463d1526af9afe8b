//! The termination lab (`teleop-sim terminations`): Llewellyn's criterion,
//! the handshake's certificate (`teleop_common::protocol::handshake`,
//! `teleop_common::stability`), promises stability for every passive
//! operator and every passive environment. This checks the promise in the
//! time domain: the offline loop of `teleop-sim run` ([`crate::runner`],
//! the live sites' code) against a grid of passive terminations, at zero
//! round trip and at the certified T, and for each case whether the
//! response stays bounded.
//!
//! - [`Grid`], [`Termination`]: the operator side (the handle released, or
//!   a grip of stiffness K and damping B) and the environment side (free,
//!   the cell pressed, a rigid wall pressed).
//! - [`Lab`]: the configuration, the certificate at T, the PI model
//!   (identified once: every case drives the same stage), and the cases:
//!   [`Lab::run_case`], [`Lab::run`].
//! - [`Excitation`]: what each case's hand does. The hand moves the
//!   needle forward at a constant speed, then holds still; a released
//!   handle is held by a reference grip for that motion, then let go
//!   (`world.operator.release_time_s`): from then on the hand exerts no
//!   force at all. The response after the motion is the loop's own.
//! - [`decide`], [`Rule`]: boundedness from the quiet part of the run
//!   (docs/SIMULATION.md, "Terminations").
//!
//! The figures reused from the runner: the saturation shares are its
//! summary's (`voltage_saturated_pct`, `master_torque_saturated_pct`) over
//! the whole run, and over the late window the same flags
//! ([`RunOutput::clipped`]) counted with the same formula
//! ([`pct_of_samples`]); the hold is its summary's.

use crate::record::Row;
use crate::runner::identification::ModelFit;
use crate::runner::impaired::LinkImpairment;
use crate::runner::metrics::ErrorStats;
use crate::runner::summary::pct_of_samples;
use crate::runner::{ParkCache, PreparedRun, RunError, RunOutput, RunRequest, Scenario};
use serde::Serialize;
use std::sync::Mutex;
use teleop_common::config::Config;
use teleop_common::config::PassivityMode;
use teleop_common::protocol::handshake::Certification;
use teleop_common::protocol::messages::HoldCause;
use teleop_common::stability::as_built::AsBuiltCheck;
use teleop_common::stability::{check_stability, StabilityReport};

/// Hand stiffnesses of the default grid [N/m]: none, the world's default
/// hand, a firm and a very stiff grip.
pub const DEFAULT_STIFFNESS_N_PER_M: [f64; 4] = [0.0, 100.0, 1000.0, 5000.0];
/// Hand dampings of the default grid [N s/m]: none to a heavy grip.
pub const DEFAULT_DAMPING_N_S_PER_M: [f64; 4] = [0.0, 0.5, 2.0, 20.0];
/// Environment names as the CLI spells them.
pub const ENVIRONMENT_NAMES: [&str; 3] = ["free", "cell", "wall"];

/// The grip that holds a handle until it is released: the world's default
/// hand (K = 100 N/m, B = 2 N s/m).
pub const RELEASE_GRIP: (f64, f64) = (100.0, 2.0);

/// The needle starts this far before the membrane [m].
pub const CELL_GAP_M: f64 = 5e-6;
/// The hand presses the membrane to this share of its puncture force: a
/// loaded contact that does not break.
pub const CELL_PRESS_FRACTION: f64 = 2.0 / 3.0;
/// The needle starts this far before the wall [m].
pub const WALL_GAP_M: f64 = 1e-6;
/// The hand presses the wall with up to this share of the slave's force
/// limit (static, through its stiffness) [-].
pub const WALL_PRESS_FRACTION: f64 = 0.25;
/// Deepest the hand's intent goes beyond the wall [m] (a grip without
/// stiffness presses with nothing static).
pub const WALL_INTENT_MAX_M: f64 = 1e-6;
/// Needle speed of the hand's motion, free and into the cell [m/s].
pub const PRESS_SPEED_M_S: f64 = 30e-6;
/// Needle speed toward the wall [m/s]: slow, so that the impact stays a
/// few mN (v sqrt(K_w m_s): 2.6 mN at 3 um/s on the default wall).
pub const WALL_SPEED_M_S: f64 = 3e-6;
/// The hand holds still this long before it moves [s].
pub const LEAD_IN_S: f64 = 0.1;
/// Shortest quiet part after the motion [s].
pub const QUIET_MIN_S: f64 = 2.0;
/// The quiet part spans at least this many round trips T.
pub const QUIET_ROUND_TRIPS: f64 = 6.0;
/// A case growing on the default quiet part is looked at again over this
/// many times that quiet part ([`Lab::run_case`]).
pub const CONFIRM_QUIET_FACTOR: f64 = 4.0;
/// Shortest quiet part `--duration` may leave [s] (three windows of 0.1 s).
pub const QUIET_SHORTEST_S: f64 = 0.3;

/// Keys every case sets; a `--set` of one is refused.
pub const GRID_KEYS: [(&str, &str); 9] = [
    ("world.operator.hand_stiffness_n_per_m", "--stiffness"),
    ("world.operator.hand_damping_n_s_per_m", "--damping"),
    ("world.operator.release_time_s", "the grid (released)"),
    ("world.operator.task", "the grid's excitation"),
    ("world.operator.scripted.points", "the grid's excitation"),
    ("world.cell.enabled", "--env"),
    ("world.cell.kind", "--env"),
    ("world.cell.surface_position_m", "--env"),
    ("run.duration_s", "--duration"),
];

/// Why the lab could not run. Every message names the input.
#[derive(Debug, thiserror::Error)]
pub enum LabError {
    #[error("{0}")]
    Run(RunError),
    #[error("{key}: {why}")]
    Input { key: String, why: String },
}

impl From<RunError> for LabError {
    fn from(e: RunError) -> Self {
        LabError::Run(e)
    }
}

fn input(key: &str, why: impl Into<String>) -> LabError {
    LabError::Input {
        key: key.to_string(),
        why: why.into(),
    }
}

/// What stands in front of the needle.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Environment {
    /// No cell: the needle in the medium.
    Free,
    /// The inject scenario's cell (Hunt-Crossley membrane), pressed to
    /// [`CELL_PRESS_FRACTION`] of its puncture force.
    Cell,
    /// A rigid wall (`world.cell.kind = wall`), pressed.
    Wall,
}

impl Environment {
    pub fn from_name(name: &str) -> Option<Environment> {
        Some(match name {
            "free" => Environment::Free,
            "cell" => Environment::Cell,
            "wall" => Environment::Wall,
            _ => return None,
        })
    }
    pub fn name(self) -> &'static str {
        match self {
            Environment::Free => "free",
            Environment::Cell => "cell",
            Environment::Wall => "wall",
        }
    }
}

/// What holds the handle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Hand {
    /// Held by [`RELEASE_GRIP`] for the motion, then let go: no force.
    Released,
    /// A spring-damper grip for the whole run.
    Grip {
        stiffness_n_per_m: f64,
        damping_n_s_per_m: f64,
    },
}

/// One operator side and one environment side.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Termination {
    pub hand: Hand,
    pub environment: Environment,
}

impl Termination {
    /// "released/free", "k=1000 b=2/wall".
    pub fn name(&self) -> String {
        let hand = match self.hand {
            Hand::Released => "released".to_string(),
            Hand::Grip {
                stiffness_n_per_m: k,
                damping_n_s_per_m: b,
            } => format!("k={k} b={b}"),
        };
        format!("{hand}/{}", self.environment.name())
    }

    /// "released" or "grip".
    pub fn hand_name(&self) -> &'static str {
        match self.hand {
            Hand::Released => "released",
            Hand::Grip { .. } => "grip",
        }
    }

    /// (K, B) the hand has while it holds the handle.
    pub fn grip(&self) -> (f64, f64) {
        match self.hand {
            Hand::Released => RELEASE_GRIP,
            Hand::Grip {
                stiffness_n_per_m,
                damping_n_s_per_m,
            } => (stiffness_n_per_m, damping_n_s_per_m),
        }
    }
}

/// The grid: every grip K x B plus the released handle, against every
/// environment.
#[derive(Debug, Clone, PartialEq)]
pub struct Grid {
    pub stiffness_n_per_m: Vec<f64>,
    pub damping_n_s_per_m: Vec<f64>,
    pub environments: Vec<Environment>,
}

impl Default for Grid {
    fn default() -> Self {
        Grid {
            stiffness_n_per_m: DEFAULT_STIFFNESS_N_PER_M.to_vec(),
            damping_n_s_per_m: DEFAULT_DAMPING_N_S_PER_M.to_vec(),
            environments: vec![Environment::Free, Environment::Cell, Environment::Wall],
        }
    }
}

impl Grid {
    /// Values must be finite and >= 0; each list non-empty.
    pub fn validate(&self) -> Result<(), LabError> {
        for (flag, values) in [
            ("--stiffness", &self.stiffness_n_per_m),
            ("--damping", &self.damping_n_s_per_m),
        ] {
            if values.is_empty() {
                return Err(input(flag, "needs at least one value"));
            }
            if let Some(v) = values.iter().find(|v| !(v.is_finite() && **v >= 0.0)) {
                return Err(input(flag, format!("{v}: must be a finite number >= 0")));
            }
        }
        if self.environments.is_empty() {
            return Err(input("--env", "needs at least one environment"));
        }
        Ok(())
    }

    /// Per environment: the released handle, then every K, every B.
    pub fn terminations(&self) -> Vec<Termination> {
        let mut v = Vec::new();
        for &environment in &self.environments {
            v.push(Termination {
                hand: Hand::Released,
                environment,
            });
            for &k in &self.stiffness_n_per_m {
                for &b in &self.damping_n_s_per_m {
                    v.push(Termination {
                        hand: Hand::Grip {
                            stiffness_n_per_m: k,
                            damping_n_s_per_m: b,
                        },
                        environment,
                    });
                }
            }
        }
        v
    }
}

/// What the user asked for.
#[derive(Debug, Clone)]
pub struct LabRequest {
    /// As loaded (preset or file), before `sets`.
    pub config: Config,
    /// "preset NAME" or the file's path.
    pub config_label: String,
    pub preset: Option<String>,
    /// `key=value`, as for `teleop-sim run`; the [`GRID_KEYS`] are refused.
    pub sets: Vec<String>,
    /// The round trip T to check and run at [s]; None: the certified T.
    pub delay_s: Option<f64>,
    /// Simulated time of every case [s]; None: the motion plus the quiet
    /// part ([`QUIET_MIN_S`], [`QUIET_ROUND_TRIPS`]).
    pub duration_s: Option<f64>,
    pub grid: Grid,
}

/// The hand's motion in one case: from `start_rad`, hold until
/// [`LEAD_IN_S`], move at a constant speed to `end_rad` at `end_s`, hold.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Excitation {
    pub start_rad: f64,
    pub end_rad: f64,
    /// When the motion ends (and a released hand lets go) [s].
    pub end_s: f64,
    /// How far it moves the needle [m].
    pub travel_m: f64,
    /// Where the membrane or the wall is (None: free) [m].
    pub surface_m: Option<f64>,
}

impl Excitation {
    /// `world.operator.scripted.points`.
    pub fn points(&self) -> String {
        format!(
            "[[0e0, {:e}], [{:e}, {:e}], [{:e}, {:e}]]",
            self.start_rad, LEAD_IN_S, self.start_rad, self.end_s, self.end_rad
        )
    }
}

/// The stage and link quantities the excitations are built from.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Geometry {
    start_m: f64,
    start_rad: f64,
    kp_m_per_rad: f64,
    kf: f64,
    lever_arm_m: f64,
    force_limit_n: f64,
    /// The slave's desired stiffness k̄s [N/m].
    slave_stiffness_n_per_m: f64,
    /// Membrane indentation at CELL_PRESS_FRACTION of the puncture force [m].
    cell_depth_m: f64,
}

/// The thresholds of [`decide`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rule {
    /// Oscillation RMS of a position (the master's kp theta, the needle)
    /// below which a window is at rest: 50 nm, 4 encoder counts of the
    /// presets' kp (noise and quantisation are ~6 nm) [m].
    pub position_floor_m: f64,
    /// The same for the needle's force (load cell noise 10 uN) [N].
    pub force_floor_n: f64,
    /// Late RMS of a position above this share of the early RMS (and
    /// above the floor): not even halving, a sustained oscillation (limit
    /// cycle) [-]. Not applied to the force: against a wall the needle's
    /// few nm of jitter, noise through the controller, are K_w x 5 nm of
    /// force that never decays either.
    pub persist_ratio: f64,
    /// Late RMS above this multiple of the early RMS (and above the
    /// floor): growing [-].
    pub growth_ratio: f64,
    /// Torque or voltage clipped on more than this share of the late
    /// window's samples: pinned at saturation [%].
    pub late_saturated_pct: f64,
    /// ... or on more than this share of the whole run [%].
    pub run_saturated_pct: f64,
}

impl Default for Rule {
    fn default() -> Self {
        Rule {
            position_floor_m: 50e-9,
            force_floor_n: 0.2e-3,
            persist_ratio: 0.5,
            growth_ratio: 2.0,
            late_saturated_pct: 5.0,
            run_saturated_pct: 50.0,
        }
    }
}

/// Why a case is, or is not, bounded (in order of precedence).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Verdict {
    /// Finite, no hold, not pinned at a limit, and every channel at rest
    /// or decaying in the quiet part.
    Bounded,
    /// A non-finite value in the record, or samples the sites refused.
    NonFinite,
    /// The supervisor held the slave (travel or force limit, ...).
    Held,
    /// Torque or voltage clipped most of the time ([`Rule`]).
    Saturated,
    /// A channel's oscillation grows from the early to the late window.
    Growing,
    /// A position oscillation does not even halve (a limit cycle).
    Persistent,
    /// The slave held, or never came to rest, while parking before the
    /// session: no session ran (the paper's ringing slave hits the wall).
    NotParked,
}

impl Verdict {
    pub fn name(self) -> &'static str {
        match self {
            Verdict::Bounded => "bounded",
            Verdict::NonFinite => "non_finite",
            Verdict::Held => "held",
            Verdict::Saturated => "saturated",
            Verdict::Growing => "growing",
            Verdict::Persistent => "persistent",
            Verdict::NotParked => "not_parked",
        }
    }
}

/// One window of one channel: the residual after the least-squares line
/// through it (which takes out the slow motion and any drift).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize)]
pub struct WindowFigures {
    /// RMS of the residual (the channel's unit: nm or mN).
    pub rms: f64,
    /// Largest |residual|.
    pub peak: f64,
    /// From the residual's crossings of +-rms/2 (a Schmitt trigger, so
    /// that noise on a crossing counts once) [Hz]; None with fewer than
    /// two half periods.
    pub frequency_hz: Option<f64>,
}

/// One signal over the quiet part: early, middle and late thirds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct ChannelFigures {
    /// "master" (kp theta, the encoder), "needle" (true position) or
    /// "force" (the needle's load cell).
    pub name: &'static str,
    /// "nm" or "mN".
    pub unit: &'static str,
    /// The rule's floor in `unit`.
    pub floor: f64,
    /// A sustained oscillation of this channel fails (positions), not
    /// only a growing one (force).
    pub sustained_fails: bool,
    pub early: WindowFigures,
    pub middle: WindowFigures,
    pub late: WindowFigures,
    /// late RMS / early RMS (None when the early window is flat).
    pub growth: Option<f64>,
}

impl ChannelFigures {
    /// Largest peak of the three windows.
    pub fn peak(&self) -> f64 {
        self.early.peak.max(self.middle.peak).max(self.late.peak)
    }

    /// The window with the largest RMS.
    pub fn loudest(&self) -> &WindowFigures {
        [&self.early, &self.middle, &self.late]
            .into_iter()
            .fold(&self.early, |a, w| if w.rms > a.rms { w } else { a })
    }

    /// Growing, persistent, or neither (at rest or decaying).
    pub fn verdict(&self, rule: &Rule) -> Option<Verdict> {
        let late = self.late.rms;
        if late.is_nan() || late <= self.floor {
            return None;
        }
        let early = self.early.rms;
        if late > rule.growth_ratio * early {
            Some(Verdict::Growing)
        } else if self.sustained_fails && late > rule.persist_ratio * early {
            Some(Verdict::Persistent)
        } else {
            None
        }
    }
}

/// Residual of `x` after its least-squares line over `t`.
pub fn detrended(t: &[f64], x: &[f64]) -> Vec<f64> {
    let n = t.len().min(x.len());
    if n == 0 {
        return Vec::new();
    }
    let nf = n as f64;
    let mt = t[..n].iter().sum::<f64>() / nf;
    let mx = x[..n].iter().sum::<f64>() / nf;
    let (mut stt, mut stx) = (0.0, 0.0);
    for i in 0..n {
        let dt = t[i] - mt;
        stt += dt * dt;
        stx += dt * (x[i] - mx);
    }
    let slope = if stt > 0.0 { stx / stt } else { 0.0 };
    (0..n).map(|i| x[i] - mx - slope * (t[i] - mt)).collect()
}

/// Frequency of `r` from its alternations between above +h and below -h:
/// (alternations - 1) half periods between the first and the last [Hz].
pub fn crossing_frequency_hz(t: &[f64], r: &[f64], h: f64) -> Option<f64> {
    let mut above: Option<bool> = None;
    let (mut first, mut last, mut count) = (None, 0.0, 0u64);
    for (&ti, &ri) in t.iter().zip(r) {
        let side = if ri > h {
            true
        } else if ri < -h {
            false
        } else {
            continue;
        };
        if above.is_some_and(|a| a != side) {
            count += 1;
            first.get_or_insert(ti);
            last = ti;
        }
        above = Some(side);
    }
    let first = first?;
    (count >= 3 && last > first).then(|| (count - 1) as f64 / (2.0 * (last - first)))
}

/// RMS, peak and frequency of the detrended `x` over `t`, scaled by
/// `scale` (m -> nm, N -> mN).
pub fn window_figures(t: &[f64], x: &[f64], scale: f64) -> WindowFigures {
    let r: Vec<f64> = detrended(t, x).into_iter().map(|v| v * scale).collect();
    let mut s = ErrorStats::default();
    for &v in &r {
        s.push(v);
    }
    let rms = s.rms_opt().unwrap_or(0.0);
    WindowFigures {
        rms,
        peak: s.max_abs_opt().unwrap_or(0.0),
        frequency_hz: if rms > 0.0 {
            crossing_frequency_hz(t, &r, 0.5 * rms)
        } else {
            None
        },
    }
}

/// The quiet part [from_s, to_s) in thirds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Windows {
    pub from_s: f64,
    pub to_s: f64,
}

impl Windows {
    fn third(&self, k: usize) -> (f64, f64) {
        let w = (self.to_s - self.from_s) / 3.0;
        (self.from_s + k as f64 * w, self.from_s + (k + 1) as f64 * w)
    }

    /// Index range of `t_s` (sorted) in [a, b).
    fn range(t_s: &[f64], (a, b): (f64, f64)) -> std::ops::Range<usize> {
        let lo = t_s.partition_point(|&t| t < a);
        let hi = t_s.partition_point(|&t| t < b);
        lo..hi.max(lo)
    }

    /// Late third of `t_s` as an index range.
    pub fn late(&self, t_s: &[f64]) -> std::ops::Range<usize> {
        Self::range(t_s, self.third(2))
    }

    /// One channel's figures over the three thirds.
    #[allow(clippy::too_many_arguments)]
    pub fn channel(
        &self,
        name: &'static str,
        unit: &'static str,
        floor: f64,
        sustained_fails: bool,
        t_s: &[f64],
        x: &[f64],
        scale: f64,
    ) -> ChannelFigures {
        let fig = |k| {
            let r = Self::range(t_s, self.third(k));
            window_figures(&t_s[r.clone()], &x[r], scale)
        };
        let (early, middle, late) = (fig(0), fig(1), fig(2));
        ChannelFigures {
            name,
            unit,
            floor,
            sustained_fails,
            early,
            middle,
            late,
            growth: (early.rms > 0.0).then(|| late.rms / early.rms),
        }
    }
}

/// What [`decide`] looks at, apart from the channels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Evidence {
    pub finite: bool,
    pub hold: Option<(f64, HoldCause)>,
    /// Whole run [%].
    pub torque_saturated_pct: f64,
    pub voltage_saturated_pct: f64,
    /// Late third of the quiet part [%].
    pub late_torque_saturated_pct: f64,
    pub late_voltage_saturated_pct: f64,
}

/// The boundedness rule: in order, non-finite, held, pinned at
/// saturation, then the first channel that grows or persists; else
/// bounded. Returns the verdict and a sentence for a person.
pub fn decide(e: &Evidence, channels: &[ChannelFigures], rule: &Rule) -> (Verdict, String) {
    if !e.finite {
        return (
            Verdict::NonFinite,
            "a non-finite value in the loop".to_string(),
        );
    }
    if let Some((t, cause)) = e.hold {
        return (Verdict::Held, format!("held at {t:.3} s: {cause}"));
    }
    for (what, run, late) in [
        (
            "master torque",
            e.torque_saturated_pct,
            e.late_torque_saturated_pct,
        ),
        (
            "stage voltage",
            e.voltage_saturated_pct,
            e.late_voltage_saturated_pct,
        ),
    ] {
        if late > rule.late_saturated_pct || run > rule.run_saturated_pct {
            return (
                Verdict::Saturated,
                format!("{what} clipped on {late:.1}% of the late window ({run:.1}% of the run)"),
            );
        }
    }
    for c in channels {
        if let Some(v) = c.verdict(rule) {
            let how = if v == Verdict::Growing {
                "grows"
            } else {
                "does not decay (not halved)"
            };
            return (
                v,
                format!(
                    "{} oscillation {how}: {:.1} -> {:.1} {} RMS (floor {})",
                    c.name, c.early.rms, c.late.rms, c.unit, c.floor
                ),
            );
        }
    }
    (
        Verdict::Bounded,
        "at rest or decaying after the motion".to_string(),
    )
}

/// One case's figures.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CaseReport {
    /// "released/free", "k=1000 b=2/wall".
    pub termination: String,
    /// "released" or "grip".
    pub hand: &'static str,
    /// The hand's stiffness and damping while it holds the handle.
    pub hand_stiffness_n_per_m: f64,
    pub hand_damping_n_s_per_m: f64,
    pub environment: Environment,
    /// Network round trip T1 + T2 simulated (half each way) [s].
    pub delay_s: f64,
    /// The certificate accepts the configuration at T, which covers this
    /// case's delay.
    pub certified: bool,
    pub bounded: bool,
    pub verdict: Verdict,
    /// The verdict, for a person.
    pub why: String,
    /// Runner's summary, whole run [%].
    pub torque_saturated_pct: f64,
    pub voltage_saturated_pct: f64,
    /// The same flags over the late window [%].
    pub late_torque_saturated_pct: f64,
    pub late_voltage_saturated_pct: f64,
    /// Largest oscillation of a position (master kp theta or needle) in
    /// the quiet part, after the line through each window [nm].
    pub oscillation_peak_nm: f64,
    /// Its frequency, in the loudest window of that channel, when above
    /// the floor [Hz].
    pub oscillation_hz: Option<f64>,
    /// Which position channel: "master" or "needle".
    pub oscillation_channel: &'static str,
    /// Largest oscillation of the needle's force in the quiet part [mN].
    pub force_oscillation_peak_mn: f64,
    /// Largest true force at the needle over the run [mN].
    pub peak_force_mn: f64,
    /// The supervisor's first Hold: its cause (null: none), and when [s]
    /// (null for a hold while parking, before run time 0).
    pub hold: Option<HoldCause>,
    pub hold_t_s: Option<f64>,
    /// The stage parked at rest before the session (false: it was still
    /// ringing; the session engaged anyway).
    pub parked_settled: bool,
    pub duration_s: f64,
    pub excitation: Excitation,
    /// The quiet part the verdict is drawn from.
    pub windows: Windows,
    pub channels: Vec<ChannelFigures>,
    /// The default quiet part's judgement, when it was "growing" and the
    /// case was looked at again over a longer one ([`Lab::run_case`]); the
    /// rest of the report is that longer run's.
    pub first_look: Option<FirstLook>,
}

/// A case's judgement on the default quiet part, before the longer look.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct FirstLook {
    pub duration_s: f64,
    pub verdict: Verdict,
    pub why: String,
}

/// The whole lab's outcome.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LabReport {
    /// "preset NAME" or the config file.
    pub config: String,
    pub preset: Option<String>,
    /// T: the round trip the certificate is for (the handshake's, or
    /// `--delay`) [s].
    pub certified_delay_s: f64,
    /// T came from `--delay`.
    pub delay_given: bool,
    /// The exchange's sample-and-hold, part of T [s].
    pub exchange_hold_s: f64,
    /// The delayed cases' network round trip: T minus the hold, so that
    /// the loops see at most T [s].
    pub round_trip_s: f64,
    /// The certificate accepts the configuration at T: the ideal two-port
    /// and the loops as built both pass (DESIGN §12).
    pub certificate_accepts: bool,
    /// Llewellyn's check of the ideal two-port at every round trip up to T.
    pub stability: StabilityReport,
    /// The same conditions on the loops as built.
    pub as_built: AsBuiltCheck,
    /// Every case bounded (whatever the certificate says).
    pub all_bounded: bool,
    /// The cases not bounded: "termination @ delay s".
    pub unbounded: Vec<String>,
    /// 0 all bounded and certified; 1 a certified case is not bounded;
    /// 3 the certificate refuses at T.
    pub exit_code: i32,
    pub rule: Rule,
    pub stiffness_n_per_m: Vec<f64>,
    pub damping_n_s_per_m: Vec<f64>,
    pub environments: Vec<Environment>,
    pub cases: Vec<CaseReport>,
    /// The link's impairment every case runs with (`--set run.link.*`),
    /// absent on a constant-delay link.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link: Option<LinkImpairment>,
    /// Wall-clock time of the grid [s] (not deterministic).
    pub run_time_s: f64,
}

/// Exit status of a finished lab: 3 if the certificate refuses the
/// configuration at T, else 1 if any case is not bounded, else 0.
pub fn exit_code(certificate_accepts: bool, cases: &[CaseReport]) -> i32 {
    if !certificate_accepts {
        3
    } else if cases.iter().any(|c| !c.bounded) {
        1
    } else {
        0
    }
}

/// A configuration ready to run its grid.
pub struct Lab {
    request: LabRequest,
    base: PreparedRun,
    /// Identified once, at the end of [`Lab::new`].
    fit: Option<ModelFit>,
    geometry: Geometry,
    certified_delay_s: f64,
    exchange_hold_s: f64,
    round_trip_s: f64,
    stability: StabilityReport,
    as_built: AsBuiltCheck,
    rule: Rule,
    /// The handshake's certificate per round trip run (by its bits): every
    /// case has the lab's config, so two are enough for the whole grid.
    certificates: Mutex<Vec<(u64, Certification)>>,
    /// The stage conditioned and parked, kept for the cases it fits.
    parked: ParkCache,
}

impl Lab {
    /// Check the input, resolve the config, certify at T, identify the
    /// stage's model once.
    pub fn new(request: LabRequest) -> Result<Lab, LabError> {
        request.grid.validate()?;
        for set in &request.sets {
            let key = set.split_once('=').map_or(set.as_str(), |(k, _)| k).trim();
            if let Some((_, by)) = GRID_KEYS.iter().find(|(k, _)| *k == key) {
                return Err(input(
                    key,
                    format!("the termination grid sets it in every case (use {by})"),
                ));
            }
        }
        if let Some(d) = request.delay_s {
            if !(d.is_finite() && (0.0..=10.0).contains(&d)) {
                return Err(input(
                    "--delay",
                    format!("{d} s: must be a round trip in [0, 10] s"),
                ));
            }
        }
        if let Some(d) = request.duration_s {
            if !(d.is_finite() && d > 0.0 && d <= 3600.0) {
                return Err(input(
                    "--duration",
                    format!("{d} s: must be in (0, 3600] s"),
                ));
            }
        }
        let base = RunRequest {
            scenario: Scenario::Free,
            config: request.config.clone(),
            config_label: request.config_label.clone(),
            preset: request.preset.clone(),
            sets: request.sets.clone(),
            t1_s: None,
            t2_s: None,
            seed: None,
            model: None,
        }
        .prepare()?;
        let cfg = &base.config;
        let pair = cfg.pair();
        let exchange_hold_s = pair.exchange_hold_delay_s();
        // The handshake's T and its check, or the same check at --delay;
        // with the passivity layer the check is at the loops' own hold
        // only (DESIGN eq. 13.12), T still sets the delayed cases.
        // The zero round trip's certificate is the one the handshake's T
        // comes from (no measured round trip raises it): made once, kept
        // for the cases at zero.
        let mut kept = Vec::new();
        let (certified_delay_s, stability, as_built) = match request.delay_s {
            None => {
                let c = base.certificate()?;
                kept.push(((base.t1_s + base.t2_s).to_bits(), c.clone()));
                (c.certified_delay_s, c.report, c.as_built)
            }
            Some(t) => {
                let checked = match cfg.passivity.mode {
                    PassivityMode::Off => t,
                    PassivityMode::Tdpa => pair.local_hold_delay_s(),
                };
                (
                    t,
                    check_stability(&pair.two_port(), checked).map_err(RunError::from)?,
                    pair.as_built()
                        .and_then(|b| b.check(checked))
                        .map_err(RunError::from)?,
                )
            }
        };
        // Rounded to the picosecond: 0.001 - 0.0004 reads 0.0006.
        let round_trip_s = ((certified_delay_s - exchange_hold_s).max(0.0) * 1e12).round() / 1e12;
        let cell = &base.world.cell;
        let cell_depth_m = (CELL_PRESS_FRACTION * cell.puncture_force_n
            / cell.stiffness_n_per_m_pow)
            .powf(1.0 / cell.exponent);
        let geometry = Geometry {
            start_m: base.settings.start_position_m,
            start_rad: base.world.master.initial_angle_rad,
            kp_m_per_rad: cfg.scaling.position,
            kf: cfg.scaling.force,
            lever_arm_m: base.world.master.lever_arm_m,
            force_limit_n: cfg.slave.safety.force_limit_n,
            slave_stiffness_n_per_m: cfg.slave.desired.stiffness,
            cell_depth_m,
        };
        let mut lab = Lab {
            request,
            base,
            fit: None,
            geometry,
            certified_delay_s,
            exchange_hold_s,
            round_trip_s,
            stability,
            as_built,
            rule: Rule::default(),
            certificates: Mutex::new(kept),
            parked: ParkCache::default(),
        };
        // Every case must leave a quiet part to judge.
        if let Some(d) = lab.request.duration_s {
            for (t, rtt) in lab.cases() {
                let quiet_from = lab.quiet_from_s(&lab.excitation(&t), rtt);
                if d < quiet_from + QUIET_SHORTEST_S {
                    return Err(input(
                        "--duration",
                        format!(
                            "{d} s: the {} case at {rtt} s is quiet from {quiet_from:.3} s \
                             (its motion and a round trip); give at least {:.3} s",
                            t.name(),
                            quiet_from + QUIET_SHORTEST_S
                        ),
                    ));
                }
            }
        }
        // Last: the identification is the slow part of the set-up.
        let (fit, _, _) = lab.base.model_fit()?;
        lab.fit = Some(fit);
        Ok(lab)
    }

    pub fn certified_delay_s(&self) -> f64 {
        self.certified_delay_s
    }
    pub fn certificate_accepts(&self) -> bool {
        self.stability.absolutely_stable && self.as_built.passes
    }
    pub fn stability(&self) -> &StabilityReport {
        &self.stability
    }
    pub fn as_built(&self) -> &AsBuiltCheck {
        &self.as_built
    }
    pub fn exchange_hold_s(&self) -> f64 {
        self.exchange_hold_s
    }
    /// Network round trip of the delayed cases [s].
    pub fn round_trip_s(&self) -> f64 {
        self.round_trip_s
    }
    pub fn rule(&self) -> &Rule {
        &self.rule
    }
    pub fn request(&self) -> &LabRequest {
        &self.request
    }
    /// The link's impairment of every case (`run.link.*`); None: a
    /// constant delay.
    pub fn link(&self) -> Option<&LinkImpairment> {
        Some(&self.base.settings.link).filter(|l| l.is_impaired())
    }

    /// The round trips each termination runs at: 0 and T minus the
    /// exchange hold (once, if that is 0).
    pub fn delays_s(&self) -> Vec<f64> {
        if self.round_trip_s > 0.0 {
            vec![0.0, self.round_trip_s]
        } else {
            vec![0.0]
        }
    }

    /// Every (termination, round trip) in order.
    pub fn cases(&self) -> Vec<(Termination, f64)> {
        let delays = self.delays_s();
        self.request
            .grid
            .terminations()
            .into_iter()
            .flat_map(|t| delays.iter().map(move |&d| (t, d)))
            .collect()
    }

    /// The hand's motion for `t`: free and cell, from the start to the
    /// membrane pressed at CELL_PRESS_FRACTION of its puncture force (free:
    /// the same motion, nothing there) at PRESS_SPEED_M_S; wall, slowly to
    /// the wall and beyond it by what the grip's stiffness turns into
    /// WALL_PRESS_FRACTION of the force limit, at most WALL_INTENT_MAX_M.
    pub fn excitation(&self, t: &Termination) -> Excitation {
        let g = &self.geometry;
        let (travel_m, speed, surface_m) = match t.environment {
            Environment::Free => (CELL_GAP_M + g.cell_depth_m, PRESS_SPEED_M_S, None),
            Environment::Cell => (
                CELL_GAP_M + g.cell_depth_m,
                PRESS_SPEED_M_S,
                Some(g.start_m + CELL_GAP_M),
            ),
            Environment::Wall => {
                // Static balance at the wall: the slave presses Fe with its
                // reference Fe / k̄s into the wall, and the hand holds the
                // handle there against the reflected force, K Lm (theta_i -
                // theta) = kf Fe. Without the first term a stiff grip's
                // intent ended nanometres into the wall: a graze, not a press.
                let (k, _) = t.grip();
                let fe = WALL_PRESS_FRACTION * g.force_limit_n;
                // Needle metres per newton of Fe through a stiffness (none:
                // no bound), `scale` turning its own unit into the needle's.
                let give_m_per_n = |stiffness: f64, scale: f64| {
                    if stiffness > 0.0 {
                        scale / stiffness
                    } else {
                        f64::INFINITY
                    }
                };
                let slave_m = fe * give_m_per_n(g.slave_stiffness_n_per_m, 1.0);
                let grip_m = fe * give_m_per_n(k, g.kf * g.kp_m_per_rad / g.lever_arm_m);
                let beyond = (slave_m + grip_m).min(WALL_INTENT_MAX_M);
                (
                    WALL_GAP_M + beyond,
                    WALL_SPEED_M_S,
                    Some(g.start_m + WALL_GAP_M),
                )
            }
        };
        Excitation {
            start_rad: g.start_rad,
            end_rad: g.start_rad + travel_m / g.kp_m_per_rad,
            end_s: LEAD_IN_S + travel_m / speed,
            travel_m,
            surface_m,
        }
    }

    /// Where the quiet part starts: a round trip after the hand stops, when
    /// the slave has followed the whole motion and the master has felt it.
    pub fn quiet_from_s(&self, e: &Excitation, round_trip_s: f64) -> f64 {
        e.end_s + round_trip_s
    }

    /// Simulated time of a case: `--duration`, or the quiet part's start
    /// plus QUIET_MIN_S, or QUIET_ROUND_TRIPS round trips T if longer.
    pub fn duration_s(&self, e: &Excitation, round_trip_s: f64) -> f64 {
        self.request.duration_s.unwrap_or_else(|| {
            self.quiet_from_s(e, round_trip_s)
                + QUIET_MIN_S.max(QUIET_ROUND_TRIPS * self.certified_delay_s)
        })
    }

    /// The `--set`s of one case, after the user's.
    fn case_sets(&self, t: &Termination, e: &Excitation, duration_s: f64) -> Vec<String> {
        let (k, b) = t.grip();
        let mut v = self.request.sets.clone();
        let mut set = |key: &str, value: String| v.push(format!("{key}={value}"));
        set("run.duration_s", format!("{duration_s:e}"));
        set("world.operator.task", "scripted".into());
        set("world.operator.scripted.points", e.points());
        set("world.operator.hand_stiffness_n_per_m", format!("{k:e}"));
        set("world.operator.hand_damping_n_s_per_m", format!("{b:e}"));
        let release = match t.hand {
            Hand::Released => e.end_s,
            Hand::Grip { .. } => 0.0,
        };
        set("world.operator.release_time_s", format!("{release:e}"));
        // Whatever a config file's [world] says: the environment is the case's.
        set("world.cell.enabled", e.surface_m.is_some().to_string());
        if let Some(x) = e.surface_m {
            set("world.cell.surface_position_m", format!("{x:e}"));
            let kind = if t.environment == Environment::Wall {
                "wall"
            } else {
                "membrane"
            };
            set("world.cell.kind", kind.into());
        }
        v
    }

    /// Run one case and judge it. A case judged growing on the default
    /// quiet part is run again with [`CONFIRM_QUIET_FACTOR`] times the
    /// quiet part and judged on that: what grows without bound still grows
    /// there, a change in the noise (a handle at rest toggling between two
    /// encoder counts in bursts, a contact settling deeper) does not. The first look is kept in the report (`first_look`).
    /// With `--duration` the user's quiet part is the only one.
    pub fn run_case(&self, t: &Termination, round_trip_s: f64) -> Result<CaseReport, LabError> {
        let e = self.excitation(t);
        let duration_s = self.duration_s(&e, round_trip_s);
        let first = self.run_case_for(t, &e, round_trip_s, duration_s)?;
        if first.verdict != Verdict::Growing || self.request.duration_s.is_some() {
            return Ok(first);
        }
        let from_s = self.quiet_from_s(&e, round_trip_s);
        let longer_s = from_s + CONFIRM_QUIET_FACTOR * (duration_s - from_s);
        let mut second = self.run_case_for(t, &e, round_trip_s, longer_s)?;
        second.why = format!(
            "{}, over a {:.1} s quiet part (over {:.1} s: {})",
            second.why,
            longer_s - from_s,
            duration_s - from_s,
            first.why
        );
        second.first_look = Some(FirstLook {
            duration_s: first.duration_s,
            verdict: first.verdict,
            why: first.why,
        });
        Ok(second)
    }

    /// Run one case, its hand doing `e`, for `duration_s` of simulated
    /// time and judge it.
    fn run_case_for(
        &self,
        t: &Termination,
        e: &Excitation,
        round_trip_s: f64,
        duration_s: f64,
    ) -> Result<CaseReport, LabError> {
        let scenario = match t.environment {
            Environment::Free => Scenario::Free,
            Environment::Cell | Environment::Wall => Scenario::Inject,
        };
        let prepared = RunRequest {
            scenario,
            config: self.request.config.clone(),
            config_label: self.request.config_label.clone(),
            preset: self.request.preset.clone(),
            sets: self.case_sets(t, e, duration_s),
            t1_s: Some(0.5 * round_trip_s),
            t2_s: Some(0.5 * round_trip_s),
            seed: None,
            model: None,
        }
        .prepare()?;
        // The identification sweeps see the stage alone: one model fits
        // every case.
        debug_assert_eq!(prepared.world.stage, self.base.world.stage);
        let windows = Windows {
            from_s: self.quiet_from_s(e, round_trip_s),
            to_s: duration_s,
        };
        let Some(fit) = &self.fit else {
            return Err(input("model", "not identified"));
        };
        match self
            .certificate(&prepared, round_trip_s)
            .and_then(|c| prepared.execute_in_batch(fit, &c, &self.parked))
        {
            Ok(out) => Ok(self.judge(t, round_trip_s, e, duration_s, windows, &out)),
            Err(RunError::NotParked { why, cause }) => {
                let (k, b) = t.grip();
                Ok(CaseReport {
                    termination: t.name(),
                    hand: t.hand_name(),
                    hand_stiffness_n_per_m: k,
                    hand_damping_n_s_per_m: b,
                    environment: t.environment,
                    delay_s: round_trip_s,
                    certified: self.certificate_accepts(),
                    bounded: false,
                    verdict: Verdict::NotParked,
                    why: format!("no session: {why}"),
                    torque_saturated_pct: 0.0,
                    voltage_saturated_pct: 0.0,
                    late_torque_saturated_pct: 0.0,
                    late_voltage_saturated_pct: 0.0,
                    oscillation_peak_nm: 0.0,
                    oscillation_hz: None,
                    oscillation_channel: "needle",
                    force_oscillation_peak_mn: 0.0,
                    peak_force_mn: 0.0,
                    hold: cause,
                    hold_t_s: None,
                    parked_settled: false,
                    duration_s,
                    excitation: *e,
                    windows,
                    channels: Vec::new(),
                    first_look: None,
                })
            }
            Err(other) => Err(other.into()),
        }
    }

    fn judge(
        &self,
        t: &Termination,
        round_trip_s: f64,
        e: &Excitation,
        duration_s: f64,
        windows: Windows,
        out: &RunOutput,
    ) -> CaseReport {
        let s = &out.summary;
        let rows = &out.rows;
        let col = |f: fn(&Row) -> Option<f64>| -> Vec<f64> {
            rows.iter().map(|r| f(r).unwrap_or(f64::NAN)).collect()
        };
        let t_s: Vec<f64> = rows.iter().map(|r| r.t_s).collect();
        let kp = self.geometry.kp_m_per_rad;
        let master: Vec<f64> = col(|r| r.master_angle_rad)
            .into_iter()
            .map(|a| kp * a)
            .collect();
        let needle = col(|r| r.true_position_m);
        let force = col(|r| r.fe_n);
        let finite = s.refused_samples == 0
            && [&master, &needle, &force]
                .iter()
                .all(|c| c.iter().all(|x| x.is_finite()));
        let rule = self.rule;
        let channels = vec![
            windows.channel(
                "master",
                "nm",
                rule.position_floor_m * 1e9,
                true,
                &t_s,
                &master,
                1e9,
            ),
            windows.channel(
                "needle",
                "nm",
                rule.position_floor_m * 1e9,
                true,
                &t_s,
                &needle,
                1e9,
            ),
            windows.channel(
                "force",
                "mN",
                rule.force_floor_n * 1e3,
                false,
                &t_s,
                &force,
                1e3,
            ),
        ];
        let late = windows.late(&t_s);
        let clipped = out.clipped.as_deref().unwrap_or(&[]);
        let late_clipped = clipped.get(late.clone()).unwrap_or(&[]);
        let n = late_clipped.len() as u64;
        let count = |f: fn(&crate::runner::Clipped) -> bool| {
            late_clipped.iter().filter(|c| f(c)).count() as u64
        };
        let hold = s.hold.map(|h| (h.t_s, h.cause));
        let evidence = Evidence {
            finite,
            hold,
            torque_saturated_pct: s.master_torque_saturated_pct.unwrap_or(0.0),
            voltage_saturated_pct: s.voltage_saturated_pct,
            late_torque_saturated_pct: pct_of_samples(count(|c| c.torque), n),
            late_voltage_saturated_pct: pct_of_samples(count(|c| c.voltage), n),
        };
        let (verdict, why) = decide(&evidence, &channels, &rule);
        let position = if channels[1].peak() > channels[0].peak() {
            &channels[1]
        } else {
            &channels[0]
        };
        let loudest = position.loudest();
        let (k, b) = t.grip();
        CaseReport {
            termination: t.name(),
            hand: t.hand_name(),
            hand_stiffness_n_per_m: k,
            hand_damping_n_s_per_m: b,
            environment: t.environment,
            delay_s: round_trip_s,
            certified: self.certificate_accepts(),
            bounded: verdict == Verdict::Bounded,
            verdict,
            why,
            torque_saturated_pct: evidence.torque_saturated_pct,
            voltage_saturated_pct: evidence.voltage_saturated_pct,
            late_torque_saturated_pct: evidence.late_torque_saturated_pct,
            late_voltage_saturated_pct: evidence.late_voltage_saturated_pct,
            oscillation_peak_nm: position.peak(),
            oscillation_hz: loudest
                .frequency_hz
                .filter(|_| loudest.rms > position.floor),
            oscillation_channel: position.name,
            force_oscillation_peak_mn: channels[2].peak(),
            peak_force_mn: s.peak_force_n * 1e3,
            hold: hold.map(|h| h.1),
            hold_t_s: hold.map(|h| h.0),
            parked_settled: s.parked_settled.unwrap_or(true),
            duration_s,
            excitation: *e,
            windows,
            channels,
            first_look: None,
        }
    }

    /// The certificate of a case's run, computed once per round trip.
    fn certificate(&self, run: &PreparedRun, round_trip_s: f64) -> Result<Certification, RunError> {
        let key = round_trip_s.to_bits();
        let mut cache = self
            .certificates
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner());
        if let Some((_, c)) = cache.iter().find(|(k, _)| *k == key) {
            return Ok(c.clone());
        }
        let c = run.certificate()?;
        cache.push((key, c.clone()));
        Ok(c)
    }

    /// Every case, on as many threads as the machine has cores; `each` sees
    /// each report in case order as soon as it and those before it are made.
    pub fn run(&self, each: impl FnMut(&CaseReport)) -> Result<LabReport, LabError> {
        let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
        self.run_on(cores, each)
    }

    /// [`Self::run`] on `jobs` threads (at least one). The cases are
    /// independent and each is deterministic, so the report is the same
    /// for any `jobs` but `run_time_s`.
    pub fn run_on(
        &self,
        jobs: usize,
        mut each: impl FnMut(&CaseReport),
    ) -> Result<LabReport, LabError> {
        let watch = std::time::Instant::now();
        let todo = self.cases();
        let jobs = jobs.clamp(1, todo.len().max(1));
        let next = std::sync::atomic::AtomicUsize::new(0);
        let failed = std::sync::atomic::AtomicBool::new(false);
        let (tx, rx) = std::sync::mpsc::channel();
        let mut cases = Vec::with_capacity(todo.len());
        let mut first_error = None;
        std::thread::scope(|scope| {
            for _ in 0..jobs {
                let (tx, todo, next, failed) = (tx.clone(), &todo, &next, &failed);
                scope.spawn(move || loop {
                    let i = next.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                    if i >= todo.len() || failed.load(std::sync::atomic::Ordering::Relaxed) {
                        break;
                    }
                    let (t, d) = &todo[i];
                    let r = self.run_case(t, *d);
                    if r.is_err() {
                        failed.store(true, std::sync::atomic::Ordering::Relaxed);
                    }
                    if tx.send((i, r)).is_err() {
                        break;
                    }
                });
            }
            drop(tx);
            // Reports in case order: a finished case waits for those before it.
            let mut waiting: Vec<Option<CaseReport>> = (0..todo.len()).map(|_| None).collect();
            for (i, r) in rx {
                match r {
                    Ok(c) => waiting[i] = Some(c),
                    Err(e) => {
                        // The error of the earliest failing case is the one reported.
                        if first_error.as_ref().is_none_or(|(j, _)| i < *j) {
                            first_error = Some((i, e));
                        }
                    }
                }
                while let Some(c) = waiting.get_mut(cases.len()).and_then(Option::take) {
                    each(&c);
                    cases.push(c);
                }
            }
        });
        if let Some((_, e)) = first_error {
            return Err(e);
        }
        let accepts = self.certificate_accepts();
        let unbounded = cases
            .iter()
            .filter(|c| !c.bounded)
            .map(|c| format!("{} @ {} s", c.termination, c.delay_s))
            .collect::<Vec<_>>();
        let g = &self.request.grid;
        Ok(LabReport {
            config: self.request.config_label.clone(),
            preset: self.request.preset.clone(),
            certified_delay_s: self.certified_delay_s,
            delay_given: self.request.delay_s.is_some(),
            exchange_hold_s: self.exchange_hold_s,
            round_trip_s: self.round_trip_s,
            certificate_accepts: accepts,
            stability: self.stability.clone(),
            as_built: self.as_built.clone(),
            all_bounded: unbounded.is_empty(),
            unbounded,
            exit_code: exit_code(accepts, &cases),
            rule: self.rule,
            stiffness_n_per_m: g.stiffness_n_per_m.clone(),
            damping_n_s_per_m: g.damping_n_s_per_m.clone(),
            environments: g.environments.clone(),
            cases,
            link: self.link().cloned(),
            run_time_s: watch.elapsed().as_secs_f64(),
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::TAU;

    fn times(n: usize, dt: f64) -> Vec<f64> {
        (0..n).map(|k| k as f64 * dt).collect()
    }

    #[test]
    fn detrending_removes_a_line_and_keeps_an_oscillation() {
        let t = times(10_000, 1e-4);
        let x: Vec<f64> = t
            .iter()
            .map(|&t| 3.0 + 20.0 * t + 0.5 * (TAU * 50.0 * t).sin())
            .collect();
        let w = window_figures(&t, &x, 1.0);
        assert!((w.rms - 0.5 / 2f64.sqrt()).abs() < 0.01, "{w:?}");
        assert!((w.peak - 0.5).abs() < 0.02, "{w:?}");
        let f = w.frequency_hz.unwrap();
        assert!((f - 50.0).abs() < 0.5, "{f}");
        let line: Vec<f64> = t.iter().map(|&t| 1.0 - 7.0 * t).collect();
        let w = window_figures(&t, &line, 1.0);
        assert!(w.rms < 1e-12 && w.frequency_hz.is_none(), "{w:?}");
    }

    #[test]
    fn noise_on_a_crossing_counts_once() {
        // A 20 Hz sine with a fast ripple of a tenth of it: the ripple
        // would cross zero many times per half period.
        let t = times(10_000, 1e-4);
        let x: Vec<f64> = t
            .iter()
            .map(|&t| (TAU * 20.0 * t).sin() + 0.1 * (TAU * 2000.0 * t).sin())
            .collect();
        let f = window_figures(&t, &x, 1.0).frequency_hz.unwrap();
        assert!((f - 20.0).abs() < 0.5, "{f}");
    }

    fn channel_of(f: impl Fn(f64) -> f64) -> ChannelFigures {
        let t = times(30_000, 1e-4);
        let x: Vec<f64> = t.iter().map(|&t| f(t)).collect();
        Windows {
            from_s: 0.0,
            to_s: 3.0,
        }
        .channel("needle", "nm", 50.0, true, &t, &x, 1e9)
    }

    fn quiet() -> Evidence {
        Evidence {
            finite: true,
            hold: None,
            torque_saturated_pct: 0.0,
            voltage_saturated_pct: 0.0,
            late_torque_saturated_pct: 0.0,
            late_voltage_saturated_pct: 0.0,
        }
    }

    #[test]
    fn growing_persistent_and_decaying_oscillations_are_told_apart() {
        let rule = Rule::default();
        let sine = |a: f64, t: f64| a * (TAU * 150.0 * t).sin();
        let grows = channel_of(|t| sine(100e-9 * (t / 0.5).exp(), t));
        let cycle = channel_of(|t| sine(300e-9, t));
        let decays = channel_of(|t| sine(2e-6 * (-t / 0.3).exp(), t));
        let at_rest = channel_of(|t| sine(20e-9, t));
        let judge = |c: &ChannelFigures| decide(&quiet(), std::slice::from_ref(c), &rule).0;
        assert_eq!(judge(&grows), Verdict::Growing);
        assert_eq!(judge(&cycle), Verdict::Persistent);
        assert_eq!(judge(&decays), Verdict::Bounded);
        // A constant oscillation below the floor is noise.
        assert_eq!(judge(&at_rest), Verdict::Bounded);
        // A force that chatters at a steady level (the needle's noise
        // against a wall) is not a failure; one that grows is.
        let force = |c: ChannelFigures| ChannelFigures {
            sustained_fails: false,
            ..c
        };
        assert_eq!(judge(&force(cycle)), Verdict::Bounded);
        assert_eq!(judge(&force(grows)), Verdict::Growing);
        let f = cycle.late.frequency_hz.unwrap();
        assert!((f - 150.0).abs() < 1.0, "{f}");
        assert!((cycle.peak() - 300.0).abs() < 3.0, "{}", cycle.peak());
    }

    #[test]
    fn saturation_and_holds_are_failures_whatever_the_amplitude() {
        let rule = Rule::default();
        let calm = channel_of(|_| 0.0);
        let pinned = Evidence {
            late_torque_saturated_pct: 60.0,
            ..quiet()
        };
        assert_eq!(
            decide(&pinned, &[calm], &rule).0,
            Verdict::Saturated,
            "a limit cycle pinned at the torque limit, however small"
        );
        let mostly = Evidence {
            voltage_saturated_pct: 70.0,
            ..quiet()
        };
        assert_eq!(decide(&mostly, &[calm], &rule).0, Verdict::Saturated);
        let held = Evidence {
            hold: Some((0.4, HoldCause::PositionLimit)),
            ..quiet()
        };
        let (v, why) = decide(&held, &[calm], &rule);
        assert_eq!(v, Verdict::Held);
        assert!(why.contains("position limit"), "{why}");
        let nan = Evidence {
            finite: false,
            ..quiet()
        };
        assert_eq!(decide(&nan, &[calm], &rule).0, Verdict::NonFinite);
        assert_eq!(decide(&quiet(), &[calm], &rule).0, Verdict::Bounded);
    }

    #[test]
    fn names_and_exit_codes() {
        let t = Termination {
            hand: Hand::Grip {
                stiffness_n_per_m: 1000.0,
                damping_n_s_per_m: 0.5,
            },
            environment: Environment::Wall,
        };
        assert_eq!(t.name(), "k=1000 b=0.5/wall");
        let r = Termination {
            hand: Hand::Released,
            environment: Environment::Free,
        };
        assert_eq!(r.name(), "released/free");
        assert_eq!(Grid::default().terminations().len(), 3 * 17);
        assert!(Grid {
            damping_n_s_per_m: vec![-1.0],
            ..Grid::default()
        }
        .validate()
        .is_err());
        assert_eq!(exit_code(true, &[]), 0);
        assert_eq!(exit_code(false, &[]), 3);
    }

    fn lab(preset: &str, delay_s: Option<f64>, grid: Grid, duration_s: f64) -> Lab {
        lab_for(preset, delay_s, grid, Some(duration_s))
    }

    fn lab_for(preset: &str, delay_s: Option<f64>, grid: Grid, duration_s: Option<f64>) -> Lab {
        Lab::new(LabRequest {
            config: Config::preset(preset).unwrap(),
            config_label: format!("preset {preset}"),
            preset: Some(preset.into()),
            sets: vec![],
            delay_s,
            duration_s,
            grid,
        })
        .unwrap()
    }

    fn one(k: f64, b: f64, env: Environment) -> Grid {
        Grid {
            stiffness_n_per_m: vec![k],
            damping_n_s_per_m: vec![b],
            environments: vec![env],
        }
    }

    fn grip(k: f64, b: f64, environment: Environment) -> Termination {
        Termination {
            hand: Hand::Grip {
                stiffness_n_per_m: k,
                damping_n_s_per_m: b,
            },
            environment,
        }
    }

    #[test]
    fn the_papers_gains_at_1_ms_are_refused_and_reported_unbounded() {
        let lab = lab(
            "paper",
            Some(0.001),
            one(1000.0, 2.0, Environment::Free),
            1.6,
        );
        assert!(!lab.certificate_accepts());
        let t = grip(1000.0, 2.0, Environment::Free);
        let c = lab.run_case(&t, lab.round_trip_s()).unwrap();
        assert!(!c.bounded, "{c:?}");
        assert!(!c.certified);
        assert_eq!(exit_code(false, &[c]), 3);
    }

    #[test]
    fn a_firm_damped_grip_on_loopback_is_bounded_and_certified() {
        let lab = lab("loopback", None, one(1000.0, 2.0, Environment::Free), 2.0);
        assert!(lab.certificate_accepts());
        let t = grip(1000.0, 2.0, Environment::Free);
        for d in lab.delays_s() {
            let c = lab.run_case(&t, d).unwrap();
            assert!(c.bounded, "{} @ {d}: {}", c.termination, c.why);
            assert!(c.hold.is_none());
            assert_eq!(exit_code(true, &[c]), 0);
        }
    }

    /// Seed 1's k=1000 b=0.5 grip at loopback's wall: the handle, at rest,
    /// toggles between two encoder counts in bursts, and each burst shakes
    /// the wall's force by about 1 mN RMS (the reference steps 12 nm). The
    /// default 2 s happen to end with more of them than they begin with
    /// (0.7 -> 1.4 mN RMS); over 8 s it is at rest. The first look is kept.
    #[test]
    fn a_case_growing_on_the_default_quiet_part_is_judged_over_a_longer_one() {
        let grid = one(1000.0, 0.5, Environment::Wall);
        let lab = lab_for("loopback", None, grid.clone(), None);
        let t = grip(1000.0, 0.5, Environment::Wall);
        let c = lab.run_case(&t, 0.0).unwrap();
        let first = c.first_look.as_ref().expect("looked at again");
        assert_eq!(first.verdict, Verdict::Growing, "{}", first.why);
        assert!(c.bounded, "{}", c.why);
        let quiet = |d: f64| d - c.windows.from_s;
        assert!(
            (quiet(c.duration_s) - CONFIRM_QUIET_FACTOR * quiet(first.duration_s)).abs() < 1e-9
        );
        // With --duration the user's quiet part is the only look.
        let given = lab_for("loopback", None, grid, Some(first.duration_s));
        let c = given.run_case(&t, 0.0).unwrap();
        assert!(c.first_look.is_none());
        assert_eq!(c.verdict, Verdict::Growing);
    }
}
