//! Piezo hysteresis: the Prandtl-Ishlinskii (PI) operator and Kuhnen's
//! modified PI, their analytic inverses, and identification (DESIGN §3).
//!
//! - [`pi`]: play operator, PI operator Gamma and its inverse, the
//!   voltage -> displacement model [`PiModel`] and its inverse [`PiInverse`].
//! - [`modified`]: Kuhnen's dead-zone superposition [`DeadZones`] (modified PI).
//! - [`model`]: the serialisable model file [`HysteresisModel`] (TOML text).
//! - [`compensator`]: [`PiCompensator`], the slave's inverse feedforward.
//! - [`identify`]: constrained least-squares identification and [`evaluate`].
//! - [`select`]: the model's structure chosen by cross-validation on the
//!   training data.

pub mod compensator;
pub mod error;
pub mod identify;
pub mod model;
pub mod modified;
pub mod pi;
pub mod select;

pub use compensator::PiCompensator;
pub use error::HysteresisError;
pub use identify::{
    evaluate, identify, warmup_samples, Identified, IdentifyOptions, WeightConstraint,
};
pub use model::{DeadZoneParams, FitReport, HysteresisModel, ModelKind, MODEL_FORMAT_VERSION};
pub use modified::{DeadZones, MAX_DEAD_ZONES_PER_SIDE};
pub use pi::{play, PiInverse, PiModel, PiOperator, MAX_OPERATORS};
pub use select::{select, Candidate, CvScore, SelectOptions, Selection};

/// Inverse-hysteresis feedforward as the slave controller sees it: given the
/// displacement wanted now, the amplifier voltage that produces it.
pub trait Compensator: Send {
    /// Voltage [V] that produces quasi-static displacement `target_m` [m],
    /// given the history so far; advances the compensator's state.
    fn invert(&mut self, target_m: f64) -> f64;
    /// The voltage actually applied after saturation [V], called once every
    /// sample after `invert`, saturated or not: the compensator brings its
    /// state to what the stage saw, so a saturated sample does not leave the
    /// inverse out of step with the stage.
    fn applied(&mut self, voltage_v: f64);
    /// Quasi-static displacement [m] the compensator's forward model gives
    /// for the voltages applied so far, if it has one. The slave controller
    /// engages with it: the force the model believes applied is then ks
    /// times this, not ks xs, so the first command is the voltage already
    /// on the amplifier even where the model is off (a bumpless start).
    fn predicted_displacement_m(&self) -> Option<f64> {
        None
    }
}

/// A hysteresis-free stage, x = gain * v: for controller tests and for a
/// stage driven without compensation.
#[derive(Debug, Clone, Copy)]
pub struct LinearCompensator {
    pub gain_m_per_v: f64,
}

impl Compensator for LinearCompensator {
    fn invert(&mut self, target_m: f64) -> f64 {
        target_m / self.gain_m_per_v
    }
    fn applied(&mut self, _voltage_v: f64) {}
}
