//! The operator's hand (DESIGN §6): a spring-damper pulling the handle
//! toward an intended trajectory,
//!     Fh = K_hand Lm (theta_i - theta) + B_hand Lm (theta_i' - theta'),
//! so the force the motor reflects moves the handle away from the intent and
//! the operator visibly feels it. The intent is one of:
//! - `injection`: approach, press until the felt force drops (the puncture is
//!   felt through the handle), keep pressing for a reaction time, hold,
//!   retract to the start;
//! - `free_motion`: a faded-in sinusoid or linear chirp within the travel;
//! - `scripted`: (time_s, angle_rad) points, linearly interpolated;
//! - `idle`: hold the start angle.
//!
//! The hand may let go (`release_time_s`): from then on Fh = 0, the
//! released handle of the termination lab.
//!
//! Angles are handle angles: kp = 1e-4/pi m/rad, so 1 rad of handle is
//! 31.8 um of stage and pi rad is the 100 um travel.

use super::{check_finite, check_non_negative, check_positive, invalid, WorldError};
use crate::phasor::{Phasor, QuadraticPhase};
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Which intended trajectory the hand follows.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum TaskKind {
    /// Hold the start angle.
    Idle,
    /// Approach, press until puncture is felt, hold, retract.
    #[default]
    Injection,
    /// Faded-in sinusoid or chirp (see [`FreeMotionParams`]).
    FreeMotion,
    /// Piecewise-linear (time, angle) points.
    Scripted,
}

/// What the simulated hand "feels" when it watches for the puncture.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FeltForce {
    /// The true force between hand and handle (physical coupling only).
    #[default]
    Handle,
    /// The reflected force the master reports through
    /// `reflected_force_hint` (kf Fe as received).
    Hint,
}

/// Parameters of the injection intent. Angles [rad], speeds [rad/s].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InjectionParams {
    /// Approach speed [rad/s]. Default 0.6 (19 um/s of stage).
    pub approach_speed_rad_s: f64,
    /// Angle where the hand slows to the press speed even without contact
    /// [rad]. Default 0.8 (25 um; the default cell is at 30 um).
    pub press_start_angle_rad: f64,
    /// Press speed [rad/s]. Default 0.3 (9.5 um/s).
    pub press_speed_rad_s: f64,
    /// Felt force that means contact: ends the approach, and the smallest
    /// peak after which a drop counts as puncture [N]. Default 0.3.
    pub contact_force_n: f64,
    /// Drop of the felt force below its peak, as a fraction of the peak, that
    /// the hand takes as the puncture [-]. Default 0.3.
    pub puncture_drop_fraction: f64,
    /// The hand keeps pressing this long after feeling the drop [s].
    /// Default 0.15.
    pub reaction_time_s: f64,
    /// Hold after reacting [s]. Default 1.0.
    pub hold_s: f64,
    /// Retract speed back to the start angle [rad/s]. Default 0.6.
    pub retract_speed_rad_s: f64,
    /// The hand gives up pressing (holds, then retracts) at this angle
    /// [rad]. Default 2.9 (92 um).
    pub max_angle_rad: f64,
}

impl Default for InjectionParams {
    fn default() -> Self {
        Self {
            approach_speed_rad_s: 0.6,
            press_start_angle_rad: 0.8,
            press_speed_rad_s: 0.3,
            contact_force_n: 0.3,
            puncture_drop_fraction: 0.3,
            reaction_time_s: 0.15,
            hold_s: 1.0,
            retract_speed_rad_s: 0.6,
            max_angle_rad: 2.9,
        }
    }
}

/// Parameters of the free-motion intent:
/// theta_i = s + w(t) (c - s + A sin phi(t)), w a raised-cosine fade-in,
/// phi' = 2 pi f(t), f going linearly from the start to the end frequency
/// over the sweep duration, then staying there. Equal frequencies give a
/// sinusoid. s is the start angle. Disable or move the cell for free motion.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FreeMotionParams {
    /// Centre c [rad]. Default pi/2 (50 um).
    pub center_rad: f64,
    /// Amplitude A [rad]. Default 1.2 (+-38 um).
    pub amplitude_rad: f64,
    /// Frequency at t = 0 [Hz]. Default 0.2.
    pub start_frequency_hz: f64,
    /// Frequency at the end of the sweep [Hz]. Default 2.
    pub end_frequency_hz: f64,
    /// Sweep duration [s]. Default 20.
    pub sweep_duration_s: f64,
    /// Fade-in duration [s]; 0 = none. Default 1.
    pub fade_in_s: f64,
}

impl Default for FreeMotionParams {
    fn default() -> Self {
        Self {
            center_rad: PI / 2.0,
            amplitude_rad: 1.2,
            start_frequency_hz: 0.2,
            end_frequency_hz: 2.0,
            sweep_duration_s: 20.0,
            fade_in_s: 1.0,
        }
    }
}

/// A scripted intent: `points` are [time_s, angle_rad] pairs with strictly
/// increasing times, linearly interpolated, held before the first and after
/// the last. Parsing a file into them is the CLI's job.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ScriptedParams {
    /// [time_s, angle_rad] points. Default empty (holds the start angle).
    pub points: Vec<[f64; 2]>,
}

/// Parameters of the operator's hand and intent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct OperatorParams {
    /// Hand stiffness at the handle, along the lever [N/m]. Default 100.
    pub hand_stiffness_n_per_m: f64,
    /// Hand damping at the handle [N s/m]. Default 2.
    pub hand_damping_n_s_per_m: f64,
    /// The hand lets go of the handle at this time [s]: from then on it
    /// exerts no force at all (Fh = 0, neither stiffness nor damping act;
    /// the intent runs on and moves nothing). 0 = never. Default 0. A
    /// handle released while the hand moves it, as opposed to one never
    /// held (stiffness and damping 0), starts the released loop from a
    /// state with energy in it.
    pub release_time_s: f64,
    /// Intended trajectory. Default `injection`.
    pub task: TaskKind,
    /// Which force the hand watches for the puncture. Default `handle`.
    pub felt_force: FeltForce,
    /// Bandwidth of the hand's force perception (first order) [Hz].
    /// Default 10.
    pub perception_bandwidth_hz: f64,
    pub injection: InjectionParams,
    pub free_motion: FreeMotionParams,
    pub scripted: ScriptedParams,
}

impl Default for OperatorParams {
    fn default() -> Self {
        Self {
            hand_stiffness_n_per_m: 100.0,
            hand_damping_n_s_per_m: 2.0,
            release_time_s: 0.0,
            task: TaskKind::Injection,
            felt_force: FeltForce::Handle,
            perception_bandwidth_hz: 10.0,
            injection: InjectionParams::default(),
            free_motion: FreeMotionParams::default(),
            scripted: ScriptedParams::default(),
        }
    }
}

impl OperatorParams {
    /// Check every field; the error names the bad key (`operator.<field>`).
    pub fn validate(&self) -> Result<(), WorldError> {
        check_non_negative(
            "operator.hand_stiffness_n_per_m",
            self.hand_stiffness_n_per_m,
        )?;
        check_non_negative(
            "operator.hand_damping_n_s_per_m",
            self.hand_damping_n_s_per_m,
        )?;
        check_non_negative("operator.release_time_s", self.release_time_s)?;
        check_positive(
            "operator.perception_bandwidth_hz",
            self.perception_bandwidth_hz,
        )?;
        let i = &self.injection;
        check_positive(
            "operator.injection.approach_speed_rad_s",
            i.approach_speed_rad_s,
        )?;
        check_finite(
            "operator.injection.press_start_angle_rad",
            i.press_start_angle_rad,
        )?;
        check_positive("operator.injection.press_speed_rad_s", i.press_speed_rad_s)?;
        check_positive("operator.injection.contact_force_n", i.contact_force_n)?;
        if !(i.puncture_drop_fraction > 0.0 && i.puncture_drop_fraction < 1.0) {
            return Err(invalid(
                "operator.injection.puncture_drop_fraction",
                format!("must be in (0, 1) (got {})", i.puncture_drop_fraction),
            ));
        }
        check_non_negative("operator.injection.reaction_time_s", i.reaction_time_s)?;
        check_non_negative("operator.injection.hold_s", i.hold_s)?;
        check_positive(
            "operator.injection.retract_speed_rad_s",
            i.retract_speed_rad_s,
        )?;
        check_finite("operator.injection.max_angle_rad", i.max_angle_rad)?;
        let f = &self.free_motion;
        check_finite("operator.free_motion.center_rad", f.center_rad)?;
        check_non_negative("operator.free_motion.amplitude_rad", f.amplitude_rad)?;
        check_non_negative(
            "operator.free_motion.start_frequency_hz",
            f.start_frequency_hz,
        )?;
        check_non_negative("operator.free_motion.end_frequency_hz", f.end_frequency_hz)?;
        check_positive("operator.free_motion.sweep_duration_s", f.sweep_duration_s)?;
        check_non_negative("operator.free_motion.fade_in_s", f.fade_in_s)?;
        let pts = &self.scripted.points;
        for (k, p) in pts.iter().enumerate() {
            if !(p[0].is_finite() && p[1].is_finite()) {
                return Err(invalid(
                    "operator.scripted.points",
                    format!("point {k} is not finite ({:?})", p),
                ));
            }
            if k > 0 && p[0] <= pts[k - 1][0] {
                return Err(invalid(
                    "operator.scripted.points",
                    format!(
                        "times must increase strictly (point {k}: {} after {})",
                        p[0],
                        pts[k - 1][0]
                    ),
                ));
            }
        }
        Ok(())
    }
}

/// Phases of the injection intent.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InjectionPhase {
    Approach,
    Press,
    /// The drop was felt at `felt_s`; still pressing until the reaction ends.
    Reacting {
        felt_s: f64,
    },
    Hold {
        since_s: f64,
    },
    Retract,
    Done,
}

/// Inputs of one operator step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct OperatorInputs {
    /// Time at the start of the step [s].
    pub t_s: f64,
    /// Force the hand feels now [N] (see [`FeltForce`]), positive when it
    /// has to push the handle forward.
    pub felt_force_n: f64,
}

/// Where the hand wants the handle.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Intent {
    pub angle_rad: f64,
    pub velocity_rad_s: f64,
}

/// The operator: hand impedance plus intent generator.
#[derive(Debug, Clone)]
pub struct Operator {
    p: OperatorParams,
    start_angle_rad: f64,
    intent: Intent,
    phase: InjectionPhase,
    felt_filtered_n: f64,
    peak_felt_n: f64,
    puncture_felt_s: Option<f64>,
    cached_dt_s: f64,
    perception_gain: f64,
    script_cursor: usize,
    external: Option<Intent>,
    /// The free motion's fade-in and chirp, sample to sample.
    fade_phasor: Phasor,
    chirp_phasor: Phasor,
}

impl Operator {
    /// An operator whose hand is on the handle at `start_angle_rad`.
    /// Params must be valid.
    pub fn new(params: &OperatorParams, start_angle_rad: f64) -> Self {
        let mut op = Self {
            p: params.clone(),
            start_angle_rad,
            intent: Intent {
                angle_rad: start_angle_rad,
                velocity_rad_s: 0.0,
            },
            phase: InjectionPhase::Approach,
            felt_filtered_n: 0.0,
            peak_felt_n: 0.0,
            puncture_felt_s: None,
            cached_dt_s: f64::NAN,
            perception_gain: 1.0,
            script_cursor: 0,
            external: None,
            fade_phasor: Phasor::default(),
            chirp_phasor: Phasor::default(),
        };
        op.intent = op.analytic_intent(0.0, f64::NAN).unwrap_or(op.intent);
        op
    }

    pub fn params(&self) -> &OperatorParams {
        &self.p
    }

    /// The current intent (at the end of the last step).
    #[inline]
    pub fn intent(&self) -> Intent {
        self.intent
    }

    /// Let an input driver (a keyboard, a gamepad) set the intent instead of
    /// the task: from the next step on the hand pulls toward `intent`;
    /// `None` gives the task back. Non-finite values are ignored.
    pub fn set_external_intent(&mut self, intent: Option<Intent>) {
        match intent {
            Some(i) if !(i.angle_rad.is_finite() && i.velocity_rad_s.is_finite()) => {}
            other => self.external = other,
        }
    }

    /// Injection phase (stays `Approach` for the other tasks).
    pub fn phase(&self) -> InjectionPhase {
        self.phase
    }

    /// When the hand felt the puncture (injection only) [s].
    pub fn puncture_felt_time_s(&self) -> Option<f64> {
        self.puncture_felt_s
    }

    /// The hand's filtered perception of the force [N].
    pub fn felt_force_filtered_n(&self) -> f64 {
        self.felt_filtered_n
    }

    /// The hand is on the handle at `t_s` (it lets go at
    /// `release_time_s`, if that is not 0).
    #[inline]
    pub fn holds_handle(&self, t_s: f64) -> bool {
        self.p.release_time_s == 0.0 || t_s < self.p.release_time_s
    }

    /// Hand stiffness and damping as a rotary coupling at the shaft:
    /// (K_hand Lm^2 [N m/rad], B_hand Lm^2 [N m s/rad]).
    pub fn coupling(&self, lever_arm_m: f64) -> (f64, f64) {
        let l2 = lever_arm_m * lever_arm_m;
        (
            self.p.hand_stiffness_n_per_m * l2,
            self.p.hand_damping_n_s_per_m * l2,
        )
    }

    /// Fh [N] for the handle at (angle, velocity) and the intent `intent`.
    #[inline]
    pub fn hand_force_n(
        &self,
        lever_arm_m: f64,
        intent: Intent,
        angle_rad: f64,
        velocity_rad_s: f64,
    ) -> f64 {
        lever_arm_m
            * (self.p.hand_stiffness_n_per_m * (intent.angle_rad - angle_rad)
                + self.p.hand_damping_n_s_per_m * (intent.velocity_rad_s - velocity_rad_s))
    }

    /// Intent of the time-only tasks at `t_s`; None for injection.
    #[inline]
    /// `step_s` is the spacing of the calls (NaN if unknown): the chirp is
    /// then advanced by its phasors rather than evaluated afresh.
    fn analytic_intent(&mut self, t_s: f64, step_s: f64) -> Option<Intent> {
        let s = self.start_angle_rad;
        match self.p.task {
            TaskKind::Injection => None,
            TaskKind::Idle => Some(Intent {
                angle_rad: s,
                velocity_rad_s: 0.0,
            }),
            TaskKind::FreeMotion => {
                let f = &self.p.free_motion;
                let t = t_s.max(0.0);
                let (w, dw) = if f.fade_in_s > 0.0 && t < f.fade_in_s {
                    let fade = QuadraticPhase {
                        phi0_rad: 0.0,
                        phi1_rad_s: PI / f.fade_in_s,
                        phi2_rad_s2: 0.0,
                    };
                    let (cos_a, sin_a) = self.fade_phasor.cos_sin(fade, t, step_s);
                    (0.5 * (1.0 - cos_a), 0.5 * PI / f.fade_in_s * sin_a)
                } else {
                    (1.0, 0.0)
                };
                let td = f.sweep_duration_s;
                let df = f.end_frequency_hz - f.start_frequency_hz;
                // phi(t) = 2 pi (f0 t + df t^2 / (2 td)) over the sweep, then
                // on at the end frequency.
                let phase = if t <= td {
                    QuadraticPhase {
                        phi0_rad: 0.0,
                        phi1_rad_s: 2.0 * PI * f.start_frequency_hz,
                        phi2_rad_s2: 2.0 * PI * df / td,
                    }
                } else {
                    QuadraticPhase {
                        phi0_rad: 2.0
                            * PI
                            * (f.start_frequency_hz * td + 0.5 * df * td - f.end_frequency_hz * td),
                        phi1_rad_s: 2.0 * PI * f.end_frequency_hz,
                        phi2_rad_s2: 0.0,
                    }
                };
                let dphi = phase.phi1_rad_s + phase.phi2_rad_s2 * t;
                let (cos_phi, sin_phi) = self.chirp_phasor.cos_sin(phase, t, step_s);
                let wave = f.center_rad - s + f.amplitude_rad * sin_phi;
                Some(Intent {
                    angle_rad: s + w * wave,
                    velocity_rad_s: dw * wave + w * f.amplitude_rad * cos_phi * dphi,
                })
            }
            TaskKind::Scripted => {
                let pts = &self.p.scripted.points;
                let Some(first) = pts.first() else {
                    return Some(Intent {
                        angle_rad: s,
                        velocity_rad_s: 0.0,
                    });
                };
                let last = pts[pts.len() - 1];
                if t_s <= first[0] {
                    return Some(Intent {
                        angle_rad: first[1],
                        velocity_rad_s: 0.0,
                    });
                }
                if t_s >= last[0] {
                    return Some(Intent {
                        angle_rad: last[1],
                        velocity_rad_s: 0.0,
                    });
                }
                // Time normally moves forward: walk the cursor; restart if not.
                let mut k = self.script_cursor.min(pts.len() - 2);
                if pts[k][0] > t_s {
                    k = 0;
                }
                while pts[k + 1][0] < t_s {
                    k += 1;
                }
                self.script_cursor = k;
                let (a, b) = (pts[k], pts[k + 1]);
                let slope = (b[1] - a[1]) / (b[0] - a[0]);
                Some(Intent {
                    angle_rad: a[1] + slope * (t_s - a[0]),
                    velocity_rad_s: slope,
                })
            }
        }
    }

    /// Advance the intent over [t, t + dt]; returns the intent at t + dt.
    #[inline]
    pub fn step(&mut self, inputs: OperatorInputs, dt_s: f64) -> Intent {
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return self.intent;
        }
        if dt_s != self.cached_dt_s {
            self.cached_dt_s = dt_s;
            self.perception_gain = 1.0 - (-2.0 * PI * self.p.perception_bandwidth_hz * dt_s).exp();
        }
        if inputs.felt_force_n.is_finite() {
            self.felt_filtered_n +=
                self.perception_gain * (inputs.felt_force_n - self.felt_filtered_n);
        }
        if let Some(intent) = self.external {
            self.intent = intent;
            return intent;
        }
        let t_end = inputs.t_s + dt_s;
        if let Some(intent) = self.analytic_intent(t_end, dt_s) {
            self.intent = intent;
            return intent;
        }
        self.step_injection(inputs.t_s, dt_s);
        self.intent
    }

    /// The injection state machine (eq.-free: it is the operator's plan).
    fn step_injection(&mut self, t_s: f64, dt_s: f64) {
        let ip = &self.p.injection;
        let felt = self.felt_filtered_n;
        let angle = self.intent.angle_rad;
        let speed = match self.phase {
            InjectionPhase::Approach => {
                if angle >= ip.press_start_angle_rad || felt >= ip.contact_force_n {
                    self.phase = InjectionPhase::Press;
                    ip.press_speed_rad_s
                } else {
                    ip.approach_speed_rad_s
                }
            }
            InjectionPhase::Press => {
                self.peak_felt_n = self.peak_felt_n.max(felt);
                if self.peak_felt_n >= ip.contact_force_n
                    && felt <= (1.0 - ip.puncture_drop_fraction) * self.peak_felt_n
                {
                    self.puncture_felt_s = Some(t_s);
                    self.phase = InjectionPhase::Reacting { felt_s: t_s };
                    ip.press_speed_rad_s
                } else if angle >= ip.max_angle_rad {
                    self.phase = InjectionPhase::Hold { since_s: t_s };
                    0.0
                } else {
                    ip.press_speed_rad_s
                }
            }
            InjectionPhase::Reacting { felt_s } => {
                if t_s - felt_s >= ip.reaction_time_s {
                    self.phase = InjectionPhase::Hold { since_s: t_s };
                    0.0
                } else {
                    ip.press_speed_rad_s
                }
            }
            InjectionPhase::Hold { since_s } => {
                if t_s - since_s >= ip.hold_s {
                    self.phase = InjectionPhase::Retract;
                    -ip.retract_speed_rad_s
                } else {
                    0.0
                }
            }
            InjectionPhase::Retract => {
                if angle <= self.start_angle_rad {
                    self.phase = InjectionPhase::Done;
                    0.0
                } else {
                    -ip.retract_speed_rad_s
                }
            }
            InjectionPhase::Done => 0.0,
        };
        let mut next = angle + speed * dt_s;
        let mut velocity = speed;
        if matches!(self.phase, InjectionPhase::Retract) && next <= self.start_angle_rad {
            next = self.start_angle_rad;
            velocity = 0.0;
        }
        self.intent = Intent {
            angle_rad: next,
            velocity_rad_s: velocity,
        };
    }
}
