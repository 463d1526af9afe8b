//! The simulated world ("truth") that the server and the client drive when no
//! hardware is attached: piezo stage with Bouc-Wen hysteresis and creep, the
//! cell on the needle axis, the master motor, the operator's hand, and their
//! sensors. DESIGN §6: the truth deliberately differs from the controller's
//! model (Bouc-Wen, not Prandtl-Ishlinskii; plant parameters off nominal).
//!
//! Where things live:
//! - [`stage`]: piezo stage truth (amplifier, hysteresis, creep, mechanics,
//!   strain gauge, needle load cell);
//! - [`cell`]: the fish-egg-like cell (contact, puncture, drag inside), or
//!   a rigid wall in its place;
//! - [`master`]: the DC motor of the handle, its encoder and load cell;
//! - [`operator`]: the hand (spring-damper) and its intended trajectories;
//! - [`devices`]: [`SimStage`]/[`SimMaster`], implementing the device traits;
//! - [`sweep`]: open-loop voltage sequences for identification and tests;
//! - [`sensor`]: the small sensor building blocks (lag, ADC, delay line);
//! - [`integrate`]: the trapezoid step of the second-order plants.
//!
//! All parameters are SI (m, s, N, V, rad) and live in serde structs with
//! `deny_unknown_fields` and defaults, collected in [`WorldParams`].
//!
//! "DESIGN §N" in these docs means section N of `docs/DESIGN.md` at the
//! repository's root (§6 is this crate's).

pub mod cell;
pub mod devices;
pub mod integrate;
pub mod master;
pub mod operator;
pub mod phasor;
pub mod sensor;
pub mod stage;
pub mod sweep;

pub use cell::{Cell, CellInputs, CellKind, CellParams, CellState};
pub use devices::{MasterTruth, SimMaster, SimStage, StageTruth};
pub use master::{MasterParams, Motor, MotorInputs, MotorState};
pub use operator::{
    FeltForce, FreeMotionParams, InjectionParams, InjectionPhase, Intent, Operator, OperatorInputs,
    OperatorParams, ScriptedParams, TaskKind,
};
pub use stage::{StageParams, StagePlant, StagePlantState};
pub use sweep::Sweep;

use serde::{Deserialize, Serialize};

/// Table 1 of the paper, as the `paper` preset states it, parsed once: every
/// world's defaults start from it, and a termination lab builds thousands.
pub(crate) fn table1() -> &'static teleop_common::config::Config {
    static TABLE1: std::sync::OnceLock<teleop_common::config::Config> = std::sync::OnceLock::new();
    TABLE1.get_or_init(|| {
        teleop_common::config::Config::preset("paper")
            .expect("the built-in `paper` preset loads (tested in teleop-common)")
    })
}

/// A bad parameter, an unknown key or an unparsable value. Every variant names
/// the dotted key it is about (e.g. `cell.puncture_force_n`).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorldError {
    #[error("{key}: {message}")]
    Invalid { key: String, message: String },
    #[error("unknown parameter key `{0}`")]
    UnknownKey(String),
    #[error("cannot set `{key}` to `{value}`: {message}")]
    BadValue {
        key: String,
        value: String,
        message: String,
    },
    #[error("world parameters: {0}")]
    Parse(String),
}

/// Shorthand for an [`WorldError::Invalid`] naming `key`.
pub(crate) fn invalid(key: &str, message: impl Into<String>) -> WorldError {
    WorldError::Invalid {
        key: key.to_string(),
        message: message.into(),
    }
}

/// `value` must be finite and > 0.
pub(crate) fn check_positive(key: &str, value: f64) -> Result<(), WorldError> {
    if value.is_finite() && value > 0.0 {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be finite and > 0 (got {value})"),
        ))
    }
}

/// `value` must be finite and >= 0.
pub(crate) fn check_non_negative(key: &str, value: f64) -> Result<(), WorldError> {
    if value.is_finite() && value >= 0.0 {
        Ok(())
    } else {
        Err(invalid(
            key,
            format!("must be finite and >= 0 (got {value})"),
        ))
    }
}

/// `value` must be finite.
pub(crate) fn check_finite(key: &str, value: f64) -> Result<(), WorldError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(invalid(key, format!("must be finite (got {value})")))
    }
}

/// Everything the simulated world needs. Load from TOML with
/// [`WorldParams::from_toml_str`], change one key with [`WorldParams::set`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WorldParams {
    /// Piezo stage truth, amplifier and slave sensors.
    pub stage: StageParams,
    /// The cell on the needle axis.
    pub cell: CellParams,
    /// Master motor, encoder and handle load cell.
    pub master: MasterParams,
    /// The operator's hand and intended trajectory.
    pub operator: OperatorParams,
    /// Seed of all sensor noise (ChaCha8); same seed, same run. Must fit in
    /// an i64 to round-trip through TOML. Default 1.
    pub seed: u64,
}

impl Default for WorldParams {
    fn default() -> Self {
        Self {
            stage: StageParams::default(),
            cell: CellParams::default(),
            master: MasterParams::default(),
            operator: OperatorParams::default(),
            seed: 1,
        }
    }
}

impl WorldParams {
    /// Check every field; the error names the first bad key.
    pub fn validate(&self) -> Result<(), WorldError> {
        self.stage.validate()?;
        self.cell.validate()?;
        self.master.validate()?;
        self.operator.validate()?;
        if self.seed > i64::MAX as u64 {
            return Err(invalid(
                "seed",
                "must be <= i64::MAX (TOML integers are i64)",
            ));
        }
        Ok(())
    }

    /// Parse a TOML document (missing keys take their defaults, unknown keys
    /// are refused) and validate it.
    pub fn from_toml_str(text: &str) -> Result<Self, WorldError> {
        let params: Self = toml::from_str(text).map_err(|e| WorldError::Parse(e.to_string()))?;
        params.validate()?;
        Ok(params)
    }

    /// Read the `[world]` table of a config (`teleop_common::config::Config::world`)
    /// the way [`from_toml_str`](Self::from_toml_str) reads a document.
    pub fn from_table(table: &toml::Table) -> Result<Self, WorldError> {
        let params: Self = toml::Value::Table(table.clone())
            .try_into()
            .map_err(|e: toml::de::Error| WorldError::Parse(e.to_string()))?;
        params.validate()?;
        Ok(params)
    }

    /// The parameters as a TOML document (for records and `--dump-config`).
    pub fn to_toml_string(&self) -> Result<String, WorldError> {
        toml::to_string_pretty(self).map_err(|e| WorldError::Parse(e.to_string()))
    }

    /// Set one parameter by dotted key, e.g. `set("cell.puncture_force_n",
    /// "3e-3")`. The value is read as a TOML value (`3e-3`, `true`,
    /// `[0.1, 1.0]`); anything that is not one is taken as a string (so
    /// `operator.task = free_motion` works unquoted). Unknown keys, wrong
    /// types and values that fail [`validate`](Self::validate) are refused
    /// and leave `self` unchanged.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), WorldError> {
        let bad = |message: String| WorldError::BadValue {
            key: key.to_string(),
            value: value.to_string(),
            message,
        };
        let mut root = toml::Value::try_from(&*self).map_err(|e| bad(e.to_string()))?;
        let mut node = &mut root;
        let parts: Vec<&str> = key.split('.').collect();
        for (i, part) in parts.iter().enumerate() {
            let table = node
                .as_table_mut()
                .ok_or_else(|| WorldError::UnknownKey(key.to_string()))?;
            let child = table
                .get_mut(*part)
                .ok_or_else(|| WorldError::UnknownKey(key.to_string()))?;
            if i + 1 == parts.len() {
                if child.is_table() {
                    return Err(bad("is a section, not a value".to_string()));
                }
                let mut parsed = value
                    .parse::<toml::Value>()
                    .unwrap_or_else(|_| toml::Value::String(value.to_string()));
                // `3` for a float field is meant as 3.0.
                if let (true, Some(i)) = (child.is_float(), parsed.as_integer()) {
                    parsed = toml::Value::Float(i as f64);
                }
                *child = parsed;
                break;
            }
            node = child;
        }
        let new: Self = root.try_into().map_err(|e| bad(e.to_string()))?;
        new.validate()?;
        *self = new;
        Ok(())
    }

    /// Build the two simulated devices; the stage and the master draw their
    /// noise from different ChaCha streams of the same seed.
    pub fn build(&self) -> Result<(SimStage, SimMaster), WorldError> {
        self.validate()?;
        Ok((
            SimStage::new(&self.stage, &self.cell, self.seed)?,
            SimMaster::new(&self.master, &self.operator, self.seed)?,
        ))
    }
}
