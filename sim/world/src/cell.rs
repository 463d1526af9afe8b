//! A fish-egg-like cell on the needle axis (DESIGN §6).
//!
//! Before puncture, a Hunt-Crossley contact: with indentation d = x - x_c
//! (x the needle tip, x_c the membrane surface),
//!     Fe = K d^n (1 + c d')          (d > 0, clamped >= 0)
//! i.e. lambda = K c in the usual K d^n + lambda d^n d' form. When Fe reaches
//! the puncture threshold the membrane breaks: the elastic force decays with
//! `release_time_s` and, while the tip is inside, only a viscous drag and a
//! small residual membrane friction remain:
//!     Fe = F_p exp(-(t - t_p)/tau) + c_in x' + F_fr s(x' / v_fr),
//! s(u) = u / (1 + |u|) a smooth sign.
//! Fe is positive when the cell pushes back against the needle.
//!
//! `kind = "wall"` puts a rigid, passive wall at the same surface instead
//! (the stiffest environment a needle meets, for the termination lab): a
//! unilateral Kelvin-Voigt contact that never breaks,
//!     Fe = max(0, K_w d + B_w d')      (d > 0),
//! K_w far above the membrane's stiffness and the slave's rendered one, so
//! that the needle stops at the surface, and B_w enough to keep the contact
//! passive as simulated (see [`CellParams::wall_damping_n_s_per_m`]).

use super::{check_finite, check_non_negative, check_positive, WorldError};
use serde::{Deserialize, Serialize};

/// x / (1 + |x|): a smooth sign, like tanh but without a libm call per step.
#[inline]
fn smooth_sign(x: f64) -> f64 {
    x / (1.0 + x.abs())
}

/// What stands in front of the needle.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum CellKind {
    /// The cell: Hunt-Crossley membrane that punctures, drag inside.
    #[default]
    Membrane,
    /// A rigid wall (the `wall_*` parameters); never punctures.
    Wall,
}

/// Parameters of the cell. SI units.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct CellParams {
    /// Whether there is a cell at all (off for identification sweeps).
    /// Default true.
    pub enabled: bool,
    /// Membrane surface position in stage coordinates [m]. Default 30e-6.
    pub surface_position_m: f64,
    /// Hunt-Crossley stiffness K [N/m^n]. Default 1.826e4 (3 mN at 30 um
    /// with n = 1.5).
    pub stiffness_n_per_m_pow: f64,
    /// Hunt-Crossley exponent n [-], >= 1. Default 1.5 (1 = linear spring;
    /// 1 and 1.5 avoid a `powf`).
    pub exponent: f64,
    /// Hunt-Crossley damping c = lambda / K [s/m]. Default 200 (+2% force
    /// at 100 um/s).
    pub damping_s_per_m: f64,
    /// Contact force at which the membrane breaks [N]. Default 3e-3.
    pub puncture_force_n: f64,
    /// Time constant of the elastic force's collapse after puncture [s].
    /// Default 1e-3.
    pub release_time_s: f64,
    /// Viscous drag on the needle inside the cell [N s/m]. Default 1.0
    /// (0.05 mN at 50 um/s).
    pub drag_n_s_per_m: f64,
    /// Residual membrane friction on the needle after puncture [N].
    /// Default 1e-4.
    pub friction_n: f64,
    /// Velocity that smooths the friction's sign [m/s]: half the friction
    /// at this speed. Default 1e-6.
    pub friction_velocity_m_s: f64,
    /// The membrane above, or a rigid wall at `surface_position_m`.
    /// Default `membrane`.
    pub kind: CellKind,
    /// Wall stiffness K_w [N/m]. Default 3e5: as stiff as the stage itself,
    /// 3000 x the membrane (~100 N/m) and 12 x the stiffest slave impedance
    /// of the presets but `paper`'s: from the slave's side a wall (1 mN
    /// stops the needle within 3.3 nm). Stiffer is allowed; but the
    /// needle's own few nm of jitter (sensor noise through the controller)
    /// becomes K_w x 5 nm of force, at 1e6 N/m enough to trip the slave's
    /// 20 mN force limit on a stable loop.
    pub wall_stiffness_n_per_m: f64,
    /// Wall damping B_w [N s/m]. Default 50. Fe is computed from the
    /// stage's state at the start of each step and held over it
    /// (`SimStage`), which lags K_w d by half a step: like a damping of
    /// -K_w dt / 2 (-15 N s/m at 3e5 N/m and 10 kHz). B_w must exceed that
    /// for the wall to stay passive in the simulation; 50 does at any step
    /// up to 0.33 ms (scale it with K_w).
    pub wall_damping_n_s_per_m: f64,
}

impl Default for CellParams {
    fn default() -> Self {
        Self {
            enabled: true,
            surface_position_m: 30e-6,
            stiffness_n_per_m_pow: 1.826e4,
            exponent: 1.5,
            damping_s_per_m: 200.0,
            puncture_force_n: 3e-3,
            release_time_s: 1e-3,
            drag_n_s_per_m: 1.0,
            friction_n: 1e-4,
            friction_velocity_m_s: 1e-6,
            kind: CellKind::Membrane,
            wall_stiffness_n_per_m: 3e5,
            wall_damping_n_s_per_m: 50.0,
        }
    }
}

impl CellParams {
    /// Check every field; the error names the bad key (`cell.<field>`).
    pub fn validate(&self) -> Result<(), WorldError> {
        check_finite("cell.surface_position_m", self.surface_position_m)?;
        check_positive("cell.stiffness_n_per_m_pow", self.stiffness_n_per_m_pow)?;
        if !(self.exponent.is_finite() && self.exponent >= 1.0) {
            return Err(super::invalid(
                "cell.exponent",
                format!("must be finite and >= 1 (got {})", self.exponent),
            ));
        }
        check_non_negative("cell.damping_s_per_m", self.damping_s_per_m)?;
        check_positive("cell.puncture_force_n", self.puncture_force_n)?;
        check_positive("cell.release_time_s", self.release_time_s)?;
        check_non_negative("cell.drag_n_s_per_m", self.drag_n_s_per_m)?;
        check_non_negative("cell.friction_n", self.friction_n)?;
        check_positive("cell.friction_velocity_m_s", self.friction_velocity_m_s)?;
        check_positive("cell.wall_stiffness_n_per_m", self.wall_stiffness_n_per_m)?;
        check_non_negative("cell.wall_damping_n_s_per_m", self.wall_damping_n_s_per_m)?;
        Ok(())
    }

    /// Indentation at which the static contact force reaches the puncture
    /// threshold [m]: (F_p / K)^(1/n).
    pub fn puncture_indentation_m(&self) -> f64 {
        (self.puncture_force_n / self.stiffness_n_per_m_pow).powf(1.0 / self.exponent)
    }
}

/// Where the needle tip is.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CellInputs {
    /// Time at the start of the step [s].
    pub t_s: f64,
    /// Needle tip position, stage coordinates [m].
    pub tip_position_m: f64,
    /// Needle tip velocity [m/s].
    pub tip_velocity_m_s: f64,
}

/// The cell's state, for records and plots.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct CellState {
    /// Fe of the last step [N].
    pub force_n: f64,
    /// Tip beyond the surface by this much (0 when outside) [m].
    pub indentation_m: f64,
    /// Tip beyond the surface.
    pub in_contact: bool,
    /// The membrane has broken.
    pub punctured: bool,
    /// When it broke [s].
    pub puncture_time_s: Option<f64>,
    /// Indentation when it broke [m].
    pub puncture_indentation_m: f64,
    /// Largest Fe seen so far [N].
    pub peak_force_n: f64,
}

/// The cell: contact, puncture, drag inside.
#[derive(Debug, Clone)]
pub struct Cell {
    p: CellParams,
    /// Elastic force left after puncture, decaying [N].
    residual_n: f64,
    cached_dt_s: f64,
    release_factor: f64,
    state: CellState,
}

impl Cell {
    /// An intact cell. Params must be valid.
    pub fn new(params: &CellParams) -> Self {
        Self {
            p: params.clone(),
            residual_n: 0.0,
            cached_dt_s: f64::NAN,
            release_factor: 0.0,
            state: CellState::default(),
        }
    }

    pub fn params(&self) -> &CellParams {
        &self.p
    }

    pub fn state(&self) -> &CellState {
        &self.state
    }

    /// d^n without `powf` for the common exponents.
    #[inline]
    fn pow_n(&self, d: f64) -> f64 {
        if self.p.exponent == 1.5 {
            d * d.sqrt()
        } else if self.p.exponent == 1.0 {
            d
        } else {
            d.powf(self.p.exponent)
        }
    }

    /// Drag and residual membrane friction on a needle inside [N].
    #[inline]
    fn inside_force_n(&self, velocity_m_s: f64) -> f64 {
        self.p.drag_n_s_per_m * velocity_m_s
            + self.p.friction_n * smooth_sign(velocity_m_s / self.p.friction_velocity_m_s)
    }

    /// Fe for the tip at `inputs` over the next `dt_s`; updates puncture.
    #[inline]
    pub fn step(&mut self, inputs: CellInputs, dt_s: f64) -> f64 {
        if !self.p.enabled {
            return 0.0;
        }
        let p = &self.p;
        let d = inputs.tip_position_m - p.surface_position_m;
        let d = if d.is_finite() { d } else { 0.0 };
        let vel = if inputs.tip_velocity_m_s.is_finite() {
            inputs.tip_velocity_m_s
        } else {
            0.0
        };
        let in_contact = d > 0.0;
        let mut force = 0.0;
        if p.kind == CellKind::Wall {
            if in_contact {
                // Pushes back, never pulls the needle in (unilateral).
                force = (p.wall_stiffness_n_per_m * d + p.wall_damping_n_s_per_m * vel).max(0.0);
            }
        } else if !self.state.punctured {
            if in_contact {
                // Hunt-Crossley, never pulling the needle in.
                force = (p.stiffness_n_per_m_pow * self.pow_n(d) * (1.0 + p.damping_s_per_m * vel))
                    .max(0.0);
                if force >= p.puncture_force_n {
                    self.state.punctured = true;
                    self.state.puncture_time_s = Some(inputs.t_s);
                    self.state.puncture_indentation_m = d;
                    // Continuous at the break: what drag and friction do not
                    // carry is the elastic part that then collapses.
                    self.residual_n = (force - self.inside_force_n(vel)).max(0.0);
                }
            }
        } else {
            if dt_s != self.cached_dt_s && dt_s > 0.0 {
                self.cached_dt_s = dt_s;
                self.release_factor = (-dt_s / p.release_time_s).exp();
            }
            if in_contact {
                force = self.residual_n + self.inside_force_n(vel);
            }
            if dt_s > 0.0 {
                self.residual_n *= self.release_factor;
            }
        }
        self.state.force_n = force;
        self.state.indentation_m = d.max(0.0);
        self.state.in_contact = in_contact;
        self.state.peak_force_n = self.state.peak_force_n.max(force);
        force
    }
}
