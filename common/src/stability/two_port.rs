//! The teleoperator as a hybrid two-port (paper eqs. 31, 35-38; corrected form
//! of DESIGN §5) and the parameters that define it.
//!
//! Port 1: effort Fh [N], flow vm = Lm theta' [m/s] (the handle).
//! Port 2: effort -Fe [N], flow xs' [m/s] (the needle).
//! `[Fh; xs'] = H [vm; -Fe]`.

use crate::control::filter::FilterSpec;
use nalgebra::Complex;
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a stability computation refused its input.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum StabilityError {
    /// A parameter is NaN/inf or outside the range the model is defined on.
    #[error("invalid {field} (config key {key}) = {value}: {reason}")]
    InvalidParameter {
        /// Field of [`TwoPortParams`].
        field: &'static str,
        /// Configuration key of the same parameter.
        key: &'static str,
        value: f64,
        reason: &'static str,
    },
    /// The round-trip delay is NaN/inf or negative.
    #[error("invalid delay_s = {value}: the round-trip delay must be finite and >= 0")]
    InvalidDelay { value: f64 },
    /// A suggestion without a passing value was applied, or a design found
    /// nothing that passes.
    #[error("no passing value: {0}")]
    NoPassingValue(String),
    /// A design goal field is out of range.
    #[error("invalid design goal: {0}")]
    InvalidGoal(&'static str),
    /// The loops of the as-built two-port cannot be built from these
    /// parameters (a filter above Nyquist, say).
    #[error("the loops cannot be built: {0}")]
    Loops(String),
    /// A configuration key this module does not know.
    #[error("unknown two-port parameter key {0:?}")]
    UnknownKey(String),
}

/// The desired impedances, scalings and filters that define the two-port.
///
/// Bars of DESIGN §5 (desired values, not the identified plant): `j̄m, b̄m, k̄m`
/// for the master, `m̄s, b̄s, k̄s` for the slave.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TwoPortParams {
    /// Lm: handle lever arm [m].
    pub lever_arm_m: f64,
    /// j̄m: desired master inertia [kg m^2].
    pub master_inertia_kg_m2: f64,
    /// b̄m: desired master damping [N m s/rad].
    pub master_damping_nms_per_rad: f64,
    /// k̄m: desired master stiffness [N m/rad].
    pub master_stiffness_nm_per_rad: f64,
    /// m̄s: desired slave mass [kg].
    pub slave_mass_kg: f64,
    /// b̄s: desired slave damping [N s/m].
    pub slave_damping_ns_per_m: f64,
    /// k̄s: desired slave stiffness [N/m].
    pub slave_stiffness_n_per_m: f64,
    /// kp: position scale, slave reference per handle angle [m/rad].
    pub position_scale_m_per_rad: f64,
    /// kf: force scale, handle force per needle force [-].
    pub force_scale: f64,
    /// Ff: filter on the received force at the master.
    pub force_filter: FilterSpec,
    /// Fp: filter on the received position reference at the slave.
    pub position_filter: FilterSpec,
}

/// (field, config key) of every scalar parameter, in struct order.
pub const PARAMETER_KEYS: [(&str, &str); 13] = [
    ("lever_arm_m", "master.lever_arm"),
    ("master_inertia_kg_m2", "master.desired.inertia"),
    ("master_damping_nms_per_rad", "master.desired.damping"),
    ("master_stiffness_nm_per_rad", "master.desired.stiffness"),
    ("slave_mass_kg", "slave.desired.mass"),
    ("slave_damping_ns_per_m", "slave.desired.damping"),
    ("slave_stiffness_n_per_m", "slave.desired.stiffness"),
    ("position_scale_m_per_rad", "scaling.position"),
    ("force_scale", "scaling.force"),
    ("force_filter.order", "filters.force.order"),
    ("force_filter.cutoff_hz", "filters.force.cutoff_hz"),
    ("position_filter.order", "filters.position.order"),
    ("position_filter.cutoff_hz", "filters.position.cutoff_hz"),
];

fn key_of(field: &'static str) -> &'static str {
    PARAMETER_KEYS
        .iter()
        .find(|(f, _)| *f == field)
        .map(|(_, k)| *k)
        .unwrap_or("?")
}

fn invalid(field: &'static str, value: f64, reason: &'static str) -> StabilityError {
    StabilityError::InvalidParameter {
        field,
        key: key_of(field),
        value,
        reason,
    }
}

fn positive(field: &'static str, value: f64) -> Result<(), StabilityError> {
    if !value.is_finite() {
        Err(invalid(field, value, "must be finite"))
    } else if value <= 0.0 {
        Err(invalid(field, value, "must be > 0"))
    } else {
        Ok(())
    }
}

fn finite(field: &'static str, value: f64) -> Result<(), StabilityError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(invalid(field, value, "must be finite"))
    }
}

fn check_filter(
    order_field: &'static str,
    cutoff_field: &'static str,
    f: &FilterSpec,
) -> Result<(), StabilityError> {
    if f.order > 2 {
        return Err(invalid(
            order_field,
            f.order as f64,
            "order must be 0, 1 or 2",
        ));
    }
    if f.order > 0 {
        positive(cutoff_field, f.cutoff_hz)?;
    }
    Ok(())
}

/// Checks a round-trip delay [s].
pub fn validate_delay(delay_s: f64) -> Result<(), StabilityError> {
    if delay_s.is_finite() && delay_s >= 0.0 {
        Ok(())
    } else {
        Err(StabilityError::InvalidDelay { value: delay_s })
    }
}

impl TwoPortParams {
    /// Rejects what the model is not defined for: non-finite values, a
    /// non-positive lever arm, inertia, mass or scale, a bad filter.
    /// Negative damping or stiffness is *not* an error: it is a well-defined
    /// two-port that Llewellyn's conditions reject (poles or Re h11 < 0).
    pub fn validate(&self) -> Result<(), StabilityError> {
        positive("lever_arm_m", self.lever_arm_m)?;
        positive("master_inertia_kg_m2", self.master_inertia_kg_m2)?;
        finite(
            "master_damping_nms_per_rad",
            self.master_damping_nms_per_rad,
        )?;
        finite(
            "master_stiffness_nm_per_rad",
            self.master_stiffness_nm_per_rad,
        )?;
        positive("slave_mass_kg", self.slave_mass_kg)?;
        finite("slave_damping_ns_per_m", self.slave_damping_ns_per_m)?;
        finite("slave_stiffness_n_per_m", self.slave_stiffness_n_per_m)?;
        positive("position_scale_m_per_rad", self.position_scale_m_per_rad)?;
        crate::config::ScalingConfig::check_force_scale(self.force_scale)
            .map_err(|why| invalid("force_scale", self.force_scale, why))?;
        check_filter(
            "force_filter.order",
            "force_filter.cutoff_hz",
            &self.force_filter,
        )?;
        check_filter(
            "position_filter.order",
            "position_filter.cutoff_hz",
            &self.position_filter,
        )?;
        Ok(())
    }

    /// Value of a parameter by config key (see [`PARAMETER_KEYS`]).
    pub fn get(&self, key: &str) -> Result<f64, StabilityError> {
        Ok(match key {
            "master.lever_arm" => self.lever_arm_m,
            "master.desired.inertia" => self.master_inertia_kg_m2,
            "master.desired.damping" => self.master_damping_nms_per_rad,
            "master.desired.stiffness" => self.master_stiffness_nm_per_rad,
            "slave.desired.mass" => self.slave_mass_kg,
            "slave.desired.damping" => self.slave_damping_ns_per_m,
            "slave.desired.stiffness" => self.slave_stiffness_n_per_m,
            "scaling.position" => self.position_scale_m_per_rad,
            "scaling.force" => self.force_scale,
            "filters.force.order" => self.force_filter.order as f64,
            "filters.force.cutoff_hz" => self.force_filter.cutoff_hz,
            "filters.position.order" => self.position_filter.order as f64,
            "filters.position.cutoff_hz" => self.position_filter.cutoff_hz,
            _ => return Err(StabilityError::UnknownKey(key.to_string())),
        })
    }

    /// Copy with one parameter (by config key) replaced; the result is not
    /// validated here (the checks do that). Orders must be 0, 1 or 2.
    pub fn with(&self, key: &str, value: f64) -> Result<Self, StabilityError> {
        let mut p = *self;
        let order = |field: &'static str| -> Result<u8, StabilityError> {
            if value == 0.0 || value == 1.0 || value == 2.0 {
                Ok(value as u8)
            } else {
                Err(invalid(field, value, "order must be 0, 1 or 2"))
            }
        };
        match key {
            "master.lever_arm" => p.lever_arm_m = value,
            "master.desired.inertia" => p.master_inertia_kg_m2 = value,
            "master.desired.damping" => p.master_damping_nms_per_rad = value,
            "master.desired.stiffness" => p.master_stiffness_nm_per_rad = value,
            "slave.desired.mass" => p.slave_mass_kg = value,
            "slave.desired.damping" => p.slave_damping_ns_per_m = value,
            "slave.desired.stiffness" => p.slave_stiffness_n_per_m = value,
            "scaling.position" => p.position_scale_m_per_rad = value,
            "scaling.force" => p.force_scale = value,
            "filters.force.order" => p.force_filter.order = order("force_filter.order")?,
            "filters.force.cutoff_hz" => p.force_filter.cutoff_hz = value,
            "filters.position.order" => p.position_filter.order = order("position_filter.order")?,
            "filters.position.cutoff_hz" => p.position_filter.cutoff_hz = value,
            _ => return Err(StabilityError::UnknownKey(key.to_string())),
        }
        Ok(p)
    }

    /// h11(j omega) = (j̄m s + b̄m + k̄m/s) / Lm^2 (eq. 35 with the Lm factors
    /// of DESIGN §5) [N s/m]. Infinite at omega = 0 when k̄m != 0.
    pub fn h11(&self, omega_rad_s: f64) -> Complex<f64> {
        let l2 = self.lever_arm_m * self.lever_arm_m;
        let reactance = self.master_inertia_kg_m2 * omega_rad_s
            - self.master_stiffness_nm_per_rad / omega_rad_s;
        Complex::new(self.master_damping_nms_per_rad / l2, reactance / l2)
    }

    /// h12(j omega) = -kf Ff(j omega) exp(-j omega T2) (eq. 36 with the filter).
    pub fn h12(&self, omega_rad_s: f64, t2_s: f64) -> Complex<f64> {
        -self.force_scale
            * self.force_filter.response(omega_rad_s)
            * Complex::from_polar(1.0, -omega_rad_s * t2_s)
    }

    /// h21(j omega) = (kp/Lm) Fp(j omega) exp(-j omega T1) (eq. 37 corrected:
    /// positive sign, Lm factor, filter) [-, needle m/s per handle m/s].
    pub fn h21(&self, omega_rad_s: f64, t1_s: f64) -> Complex<f64> {
        (self.position_scale_m_per_rad / self.lever_arm_m)
            * self.position_filter.response(omega_rad_s)
            * Complex::from_polar(1.0, -omega_rad_s * t1_s)
    }

    /// h22(j omega) = s / (m̄s s^2 + b̄s s + k̄s) (eq. 38) [m/(N s)].
    pub fn h22(&self, omega_rad_s: f64) -> Complex<f64> {
        let s = Complex::new(0.0, omega_rad_s);
        s / (s * s * self.slave_mass_kg
            + s * self.slave_damping_ns_per_m
            + self.slave_stiffness_n_per_m)
    }

    /// What the operator feels as damping at the handle, b̄m / Lm^2 [N s/m].
    pub fn handle_damping_ns_per_m(&self) -> f64 {
        self.master_damping_nms_per_rad / (self.lever_arm_m * self.lever_arm_m)
    }

    /// Static slave position error per unit cell force, 1/k̄s [m/N]
    /// (numerically equal to mm per N, or um per mN).
    pub fn slave_compliance_m_per_n(&self) -> f64 {
        1.0 / self.slave_stiffness_n_per_m
    }
}

/// Phase lag -arg F(j omega) of a Butterworth prototype [rad], continuous and
/// monotone increasing from 0 to order * pi/2. Equal to `-response(w).arg()`
/// (tested) but computed without the branch cut of `arg`, which the
/// stability check needs because it sums the lags of two filters and the
/// delay. Not in `control/filter.rs` so that file stays as the loops use it.
pub fn filter_lag_rad(f: &FilterSpec, omega_rad_s: f64) -> f64 {
    if f.order == 0 {
        return 0.0;
    }
    let x = omega_rad_s / (2.0 * std::f64::consts::PI * f.cutoff_hz);
    if f.order == 1 {
        x.atan()
    } else {
        (std::f64::consts::SQRT_2 * x).atan2(1.0 - x * x)
    }
}

/// Low-frequency group delay of a filter, lag/omega as omega -> 0 [s]:
/// 1/wc (first order), sqrt(2)/wc (second-order Butterworth).
pub fn filter_dc_lag_s(f: &FilterSpec) -> f64 {
    let wc = 2.0 * std::f64::consts::PI * f.cutoff_hz;
    match f.order {
        0 => 0.0,
        1 => 1.0 / wc,
        _ => std::f64::consts::SQRT_2 / wc,
    }
}
