//! The master: a 1-DOF DC servo motor with a handle (DESIGN §2, eq. 1):
//!     jm theta'' + bm theta' + km theta = um + Lm Fh,
//! Table 1 plant values by default. The operator's hand is a spring-damper
//! to a moving target, so Lm Fh = Kc (theta_i - theta) + Bc (theta_i' -
//! theta') with Kc = K_hand Lm^2, Bc = B_hand Lm^2; it is folded into the
//! integration (trapezoidal rule, A-stable) because a stiff grip on a light
//! rotor is a fast mode. Encoder and handle load cell are at the end.

use super::integrate::Trapezoid2;
use super::sensor::{fast_floor, FirstOrderLag};
use super::{check_non_negative, check_positive, invalid, WorldError};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// Parameters of the master motor and its sensors. SI units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct MasterParams {
    /// Rotor + handle inertia jm [kg m^2]. Default: Table 1 (`paper`
    /// preset, `master.plant`), 3.5e-5.
    pub inertia_kg_m2: f64,
    /// Viscous damping bm [N m s/rad]. Default: Table 1, 0.0023.
    pub damping_n_m_s_per_rad: f64,
    /// Stiffness km [N m/rad]. Default: Table 1, 0.
    pub stiffness_n_m_per_rad: f64,
    /// Lever arm Lm from the shaft to the operator's force [m]. Default 0.15.
    pub lever_arm_m: f64,
    /// Motor torque limit, symmetric [N m]. Default 0.5.
    pub torque_limit_nm: f64,
    /// Encoder lines per revolution (x4 quadrature counts); 0 = ideal.
    /// Default 4096 (16384 counts, 0.38 mrad).
    pub encoder_lines: u32,
    /// Handle load-cell white noise on Fh [N RMS]. Default 5e-3.
    pub force_noise_n: f64,
    /// Handle load-cell first-order bandwidth [Hz]; 0 = unfiltered.
    /// Default 1000.
    pub force_bandwidth_hz: f64,
    /// Handle angle at t = 0 [rad]. Default 0.
    pub initial_angle_rad: f64,
}

impl Default for MasterParams {
    fn default() -> Self {
        // The simulated motor is the identified one: Table 1, as the
        // `paper` preset states it (`master.plant`).
        let table1 = &crate::table1().master.plant;
        Self {
            inertia_kg_m2: table1.inertia,
            damping_n_m_s_per_rad: table1.damping,
            stiffness_n_m_per_rad: table1.stiffness,
            lever_arm_m: 0.15,
            torque_limit_nm: 0.5,
            encoder_lines: 4096,
            force_noise_n: 5e-3,
            force_bandwidth_hz: 1000.0,
            initial_angle_rad: 0.0,
        }
    }
}

impl MasterParams {
    /// Check every field; the error names the bad key (`master.<field>`).
    pub fn validate(&self) -> Result<(), WorldError> {
        check_positive("master.inertia_kg_m2", self.inertia_kg_m2)?;
        check_non_negative("master.damping_n_m_s_per_rad", self.damping_n_m_s_per_rad)?;
        check_non_negative("master.stiffness_n_m_per_rad", self.stiffness_n_m_per_rad)?;
        check_positive("master.lever_arm_m", self.lever_arm_m)?;
        check_positive("master.torque_limit_nm", self.torque_limit_nm)?;
        check_non_negative("master.force_noise_n", self.force_noise_n)?;
        check_non_negative("master.force_bandwidth_hz", self.force_bandwidth_hz)?;
        if !self.initial_angle_rad.is_finite() {
            return Err(invalid("master.initial_angle_rad", "must be finite"));
        }
        Ok(())
    }

    /// Encoder resolution [rad per count] (0 when ideal).
    pub fn encoder_resolution_rad(&self) -> f64 {
        if self.encoder_lines == 0 {
            0.0
        } else {
            2.0 * std::f64::consts::PI / (4.0 * self.encoder_lines as f64)
        }
    }
}

/// Inputs of one motor step. The spring-damper coupling is the hand.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MotorInputs {
    /// Motor torque um, already limited [N m], held over the step.
    pub torque_nm: f64,
    /// Coupling stiffness Kc [N m/rad].
    pub coupling_stiffness_nm_per_rad: f64,
    /// Coupling damping Bc [N m s/rad].
    pub coupling_damping_nm_s_per_rad: f64,
    /// Coupling target angle, averaged over the step [rad].
    pub target_angle_rad: f64,
    /// Coupling target velocity, averaged over the step [rad/s].
    pub target_velocity_rad_s: f64,
}

/// True motor state.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MotorState {
    pub angle_rad: f64,
    pub velocity_rad_s: f64,
}

/// The motor's physics.
#[derive(Debug, Clone)]
pub struct Motor {
    p: MasterParams,
    state: MotorState,
    cached: (f64, f64, f64),
    mechanics: Trapezoid2,
}

impl Motor {
    /// At rest at `initial_angle_rad`. Params must be valid.
    pub fn new(params: &MasterParams) -> Self {
        Self {
            p: params.clone(),
            state: MotorState {
                angle_rad: params.initial_angle_rad,
                velocity_rad_s: 0.0,
            },
            cached: (f64::NAN, f64::NAN, f64::NAN),
            mechanics: Trapezoid2::identity(),
        }
    }

    pub fn params(&self) -> &MasterParams {
        &self.p
    }

    pub fn state(&self) -> &MotorState {
        &self.state
    }

    fn cache(&mut self, dt_s: f64, kc: f64, bc: f64) {
        if self.cached == (dt_s, kc, bc) {
            return;
        }
        self.cached = (dt_s, kc, bc);
        self.mechanics = Trapezoid2::new(
            self.p.inertia_kg_m2,
            self.p.damping_n_m_s_per_rad + bc,
            self.p.stiffness_n_m_per_rad + kc,
            dt_s,
        );
    }

    /// Advance by `dt_s` (eq. 1 plus the hand coupling). `dt_s` <= 0 or
    /// non-finite leaves the state untouched; a non-finite drive is treated
    /// as zero torque.
    #[inline]
    pub fn step(&mut self, inputs: MotorInputs, dt_s: f64) -> MotorState {
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return self.state;
        }
        let kc = inputs.coupling_stiffness_nm_per_rad;
        let bc = inputs.coupling_damping_nm_s_per_rad;
        self.cache(dt_s, kc, bc);
        let u = inputs.torque_nm + kc * inputs.target_angle_rad + bc * inputs.target_velocity_rad_s;
        let u = if u.is_finite() { u } else { 0.0 };
        let (angle_rad, velocity_rad_s) =
            self.mechanics
                .step(self.state.angle_rad, self.state.velocity_rad_s, u);
        self.state = MotorState {
            angle_rad,
            velocity_rad_s,
        };
        self.state
    }
}

/// One sample of the master's sensors.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MasterSample {
    /// Encoder angle [rad].
    pub angle_rad: f64,
    /// Handle load-cell reading of Fh [N].
    pub operator_force_n: f64,
}

/// Encoder (quantisation to counts, truncating like a quadrature counter)
/// and the handle load cell (first-order bandwidth, white noise).
#[derive(Debug, Clone)]
pub struct MasterSensorModel {
    resolution_rad: f64,
    counts_per_rad: f64,
    force_noise_n: f64,
    force_lag: FirstOrderLag,
    last: MasterSample,
}

impl MasterSensorModel {
    pub fn new(p: &MasterParams) -> Self {
        let mut s = Self {
            resolution_rad: p.encoder_resolution_rad(),
            counts_per_rad: if p.encoder_lines == 0 {
                0.0
            } else {
                1.0 / p.encoder_resolution_rad()
            },
            force_noise_n: p.force_noise_n,
            force_lag: FirstOrderLag::new(p.force_bandwidth_hz, 0.0),
            last: MasterSample::default(),
        };
        s.last.angle_rad = s.quantise(p.initial_angle_rad);
        s
    }

    /// Encoder resolution [rad per count] (0 when ideal).
    pub fn resolution_rad(&self) -> f64 {
        self.resolution_rad
    }

    fn quantise(&self, angle_rad: f64) -> f64 {
        if self.resolution_rad == 0.0 {
            angle_rad
        } else {
            // A counter holds the count of the last edge passed.
            fast_floor(angle_rad * self.counts_per_rad) * self.resolution_rad
        }
    }

    /// Sample the true angle and Fh at the end of a step.
    #[inline]
    pub fn sample(&mut self, angle_rad: f64, hand_force_n: f64, dt_s: f64, rng: &mut ChaCha8Rng) {
        let n: f64 = StandardNormal.sample(rng);
        let f = self.force_lag.step(hand_force_n, dt_s);
        self.last = MasterSample {
            angle_rad: self.quantise(angle_rad),
            operator_force_n: f + self.force_noise_n * n,
        };
    }

    #[inline]
    pub fn output(&self) -> MasterSample {
        self.last
    }
}
