//! Controllers: master impedance control (DESIGN §2), slave SMCPE (DESIGN §4)
//! and the discrete filters both use.

pub mod filter;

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
    /// A NaN or infinite input; the step did nothing (state unchanged).
    #[error("input `{name}` is not finite ({value})")]
    NonFinite { name: &'static str, value: f64 },
}

impl ControlError {
    pub(crate) fn bad(name: &'static str, value: f64, why: &'static str) -> ControlError {
        ControlError::BadParameter { name, value, why }
    }
}
