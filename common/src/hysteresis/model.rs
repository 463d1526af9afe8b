//! The model file: an identified hysteresis model as TOML text, written by
//! `teleop-sim identify --out MODEL` and loaded by the slave server. Strings
//! only here; whoever reads or writes the file does the I/O.
//!
//! ```toml
//! format_version = 1
//! kind = "modified_pi"          # or "pi" (then no [dead_zones])
//! input_offset_v = 5.0          # Gamma sees v - input_offset_v
//! output_offset_m = 4.5e-5
//! thresholds_v = [0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5]
//! weights_m_per_v = [3e-6, 2.2e-6, 1.6e-6, 1.2e-6, -3e-7, 9e-7, 6e-7, 4e-7, 3e-7, 2e-7]
//!
//! [dead_zones]
//! centre_m = 2e-6
//! linear_weight = 1.0
//! thresholds_m = [-3e-5, -1.5e-5, 1e-5, 2.5e-5]
//! weights = [-0.15, -0.2, 0.3, 0.35]
//!
//! [fit]                         # optional, written by identification
//! rms_pct = 0.25
//! max_pct = 1.2
//! samples = 73175
//! ```

use serde::{Deserialize, Serialize};

use super::compensator::PiCompensator;
use super::error::{check_finite, check_scalar, HysteresisError};
use super::modified::DeadZones;
use super::pi::{PiModel, PiOperator};

/// The model-file format this code reads and writes.
pub const MODEL_FORMAT_VERSION: u32 = 1;

/// Plain PI or Kuhnen's modified PI (with dead zones).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ModelKind {
    Pi,
    ModifiedPi,
}

/// The dead-zone superposition of a modified PI, acting on the output of
/// Gamma: see [`DeadZones`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DeadZoneParams {
    /// Gamma output at which the dead zones are centred [m].
    pub centre_m: f64,
    /// g_0, slope at the centre [dimensionless].
    pub linear_weight: f64,
    /// Thresholds relative to `centre_m` [m]: signed, strictly increasing,
    /// none zero.
    pub thresholds_m: Vec<f64>,
    /// One weight per threshold [dimensionless].
    pub weights: Vec<f64>,
}

/// How well a model reproduces a data set, as % of that set's displacement
/// range. Computed after the warm-up samples (the input must first cover
/// twice the largest threshold before the plays forget their unknown
/// initial state).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FitReport {
    /// RMS of (model - measured) [% of range].
    pub rms_pct: f64,
    /// Largest |model - measured| [% of range].
    pub max_pct: f64,
    /// Number of samples compared.
    pub samples: usize,
}

/// Hx(v) = output_offset_m + S[Gamma[v - input_offset_v]] (DESIGN §3), with
/// S the dead zones (identity for a plain PI). Every partial sum of
/// `weights_m_per_v` and every dead-zone slope must be > 0 (the analytic
/// inverse exists); `from_toml_str` and `validate` check that.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HysteresisModel {
    /// Must be [`MODEL_FORMAT_VERSION`].
    pub format_version: u32,
    pub kind: ModelKind,
    /// Voltage subtracted before Gamma [V] (centres the input).
    pub input_offset_v: f64,
    /// Displacement added at the end [m].
    pub output_offset_m: f64,
    /// Play thresholds r_i [V]: r_0 = 0, strictly increasing.
    pub thresholds_v: Vec<f64>,
    /// Play weights w_i [m/V].
    pub weights_m_per_v: Vec<f64>,
    /// Present iff `kind = "modified_pi"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dead_zones: Option<DeadZoneParams>,
    /// Fit on the identification data, if identified.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fit: Option<FitReport>,
}

impl HysteresisModel {
    /// A plain PI model; validated.
    pub fn plain(
        input_offset_v: f64,
        output_offset_m: f64,
        thresholds_v: Vec<f64>,
        weights_m_per_v: Vec<f64>,
    ) -> Result<Self, HysteresisError> {
        let m = HysteresisModel {
            format_version: MODEL_FORMAT_VERSION,
            kind: ModelKind::Pi,
            input_offset_v,
            output_offset_m,
            thresholds_v,
            weights_m_per_v,
            dead_zones: None,
            fit: None,
        };
        m.validate()?;
        Ok(m)
    }

    /// A modified PI model; validated.
    pub fn modified(
        input_offset_v: f64,
        output_offset_m: f64,
        thresholds_v: Vec<f64>,
        weights_m_per_v: Vec<f64>,
        dead_zones: DeadZoneParams,
    ) -> Result<Self, HysteresisError> {
        let m = HysteresisModel {
            format_version: MODEL_FORMAT_VERSION,
            kind: ModelKind::ModifiedPi,
            input_offset_v,
            output_offset_m,
            thresholds_v,
            weights_m_per_v,
            dead_zones: Some(dead_zones),
            fit: None,
        };
        m.validate()?;
        Ok(m)
    }

    /// The model file's text.
    pub fn to_toml_string(&self) -> Result<String, HysteresisError> {
        self.validate()?;
        toml::to_string(self).map_err(|e| HysteresisError::Parse(e.to_string()))
    }

    /// Parse and validate a model file's text.
    pub fn from_toml_str(text: &str) -> Result<Self, HysteresisError> {
        let m: HysteresisModel =
            toml::from_str(text).map_err(|e| HysteresisError::Parse(e.to_string()))?;
        m.validate()?;
        Ok(m)
    }

    /// Lengths, ordering, finiteness, kind/dead-zone agreement, and that the
    /// analytic inverse exists; errors name the field.
    pub fn validate(&self) -> Result<(), HysteresisError> {
        self.build_parts().map(|_| ())
    }

    fn build_parts(&self) -> Result<(PiOperator, Option<DeadZones>), HysteresisError> {
        if self.format_version != MODEL_FORMAT_VERSION {
            return Err(HysteresisError::invalid(
                "format_version",
                format!(
                    "is {} (this build reads {MODEL_FORMAT_VERSION})",
                    self.format_version
                ),
            ));
        }
        check_scalar("input_offset_v", self.input_offset_v)?;
        check_scalar("output_offset_m", self.output_offset_m)?;
        let gamma = PiOperator::new_named(
            "thresholds_v",
            "weights_m_per_v",
            &self.thresholds_v,
            &self.weights_m_per_v,
        )?;
        gamma.check_invertible("weights_m_per_v")?;
        let dz = match (self.kind, &self.dead_zones) {
            (ModelKind::Pi, None) => None,
            (ModelKind::Pi, Some(_)) => {
                return Err(HysteresisError::invalid(
                    "dead_zones",
                    "present but kind = \"pi\" (use kind = \"modified_pi\")",
                ))
            }
            (ModelKind::ModifiedPi, None) => {
                return Err(HysteresisError::invalid(
                    "dead_zones",
                    "missing but kind = \"modified_pi\"",
                ))
            }
            (ModelKind::ModifiedPi, Some(p)) => {
                let dz = DeadZones::new_named(
                    "dead_zones",
                    p.centre_m,
                    0.0,
                    p.linear_weight,
                    &p.thresholds_m,
                    &p.weights,
                )?;
                dz.check_invertible("dead_zones.weights")?;
                Some(dz)
            }
        };
        if let Some(f) = &self.fit {
            check_finite("fit", &[f.rms_pct, f.max_pct])?;
        }
        Ok((gamma, dz))
    }

    /// The runtime forward model, state reset (all plays 0).
    pub fn build(&self) -> Result<PiModel, HysteresisError> {
        let (gamma, dz) = self.build_parts()?;
        PiModel::new(self.input_offset_v, self.output_offset_m, gamma, dz)
    }

    /// A compensator whose model state is: reset, then `initial_voltage_v`
    /// applied (the stage resting at that voltage).
    pub fn compensator(&self, initial_voltage_v: f64) -> Result<PiCompensator, HysteresisError> {
        PiCompensator::new(self.build()?, initial_voltage_v)
    }

    /// The file form of a runtime forward model (no fit report).
    pub fn from_pi_model(model: &PiModel) -> Result<Self, HysteresisError> {
        let gamma = model.gamma();
        let m = HysteresisModel {
            format_version: MODEL_FORMAT_VERSION,
            kind: if model.dead_zones().is_some() {
                ModelKind::ModifiedPi
            } else {
                ModelKind::Pi
            },
            input_offset_v: model.input_offset_v(),
            output_offset_m: model.output_offset_m(),
            thresholds_v: gamma.thresholds().to_vec(),
            weights_m_per_v: gamma.weights().to_vec(),
            dead_zones: model.dead_zones().map(|dz| DeadZoneParams {
                centre_m: dz.input_centre_m(),
                linear_weight: dz.linear_weight(),
                thresholds_m: dz.thresholds_m(),
                weights: dz.weights(),
            }),
            fit: None,
        };
        if model
            .dead_zones()
            .is_some_and(|dz| dz.output_centre_m() != 0.0)
        {
            return Err(HysteresisError::invalid(
                "dead_zones",
                "output centre must be 0 (the model's output offset carries it)",
            ));
        }
        m.validate()?;
        Ok(m)
    }
}
