//! Controllers: master impedance control (DESIGN §2), slave SMCPE (DESIGN §4)
//! and the discrete filters both use.

pub mod filter;
pub mod master;
pub mod passivity;
pub mod sampled;
pub mod smcpe;

use thiserror::Error;

/// Why a controller or filter refused its parameters or an input.
#[derive(Debug, Error, Clone, PartialEq)]
pub enum ControlError {
    /// A parameter out of range; `name` is the field.
    #[error("parameter `{name}` = {value}: {why}")]
    BadParameter {
        name: &'static str,
        value: f64,
        why: &'static str,
    },
    /// A NaN or infinite input (or dt_s <= 0): no command was produced and
    /// the controller's state is as before; `voltage_v` names a compensator
    /// that returned a non-finite voltage.
    #[error("input `{name}` = {value} refused: must be finite (and dt_s > 0)")]
    NonFinite { name: &'static str, value: f64 },
}

impl ControlError {
    pub(crate) fn bad(name: &'static str, value: f64, why: &'static str) -> ControlError {
        ControlError::BadParameter { name, value, why }
    }
}

impl ControlError {
    /// Name a filter's fields as they sit in the owner's params.
    pub(crate) fn prefixed(self, order: &'static str, cutoff: &'static str) -> ControlError {
        match self {
            ControlError::BadParameter {
                name: "order",
                value,
                why,
            } => ControlError::bad(order, value, why),
            ControlError::BadParameter {
                name: "cutoff_hz",
                value,
                why,
            } => ControlError::bad(cutoff, value, why),
            other => other,
        }
    }
}

pub(crate) fn positive(name: &'static str, v: f64) -> Result<(), ControlError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(ControlError::bad(name, v, "must be a finite number > 0"))
    }
}

pub(crate) fn non_negative(name: &'static str, v: f64) -> Result<(), ControlError> {
    if v.is_finite() && v >= 0.0 {
        Ok(())
    } else {
        Err(ControlError::bad(name, v, "must be a finite number >= 0"))
    }
}

pub(crate) fn check_finite(name: &'static str, v: f64) -> Result<(), ControlError> {
    if v.is_finite() {
        Ok(())
    } else {
        Err(ControlError::NonFinite { name, value: v })
    }
}
