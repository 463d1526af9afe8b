//! The one error type of the hysteresis module: every message names the
//! field or the data problem, so a bad model file or a bad sweep is fixable
//! from the message alone.

/// What went wrong building, loading or identifying a hysteresis model.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum HysteresisError {
    /// A parameter is malformed (length, ordering, finiteness, range).
    #[error("{field}: {reason}")]
    Invalid { field: String, reason: String },
    /// A partial sum of weights is not positive, so the analytic inverse
    /// (DESIGN §3) does not exist.
    #[error(
        "{field}: partial sum S_{index} = {value:e} must be > 0 for the analytic inverse (DESIGN §3)"
    )]
    NotInvertible {
        field: String,
        index: usize,
        value: f64,
    },
    /// The model text is not valid TOML for a model (unknown or missing
    /// field, wrong type); the message is the parser's, which names the field.
    #[error("model text: {0}")]
    Parse(String),
    /// Identification or evaluation data are unusable.
    #[error("identification data: {0}")]
    Data(String),
    /// The constrained least-squares solver failed.
    #[error("least-squares solver: {0}")]
    Solver(String),
}

impl HysteresisError {
    pub(crate) fn invalid(field: impl Into<String>, reason: impl Into<String>) -> Self {
        HysteresisError::Invalid {
            field: field.into(),
            reason: reason.into(),
        }
    }
}

/// Every value finite.
pub(crate) fn check_finite(field: &str, values: &[f64]) -> Result<(), HysteresisError> {
    match values.iter().position(|x| !x.is_finite()) {
        Some(i) => Err(HysteresisError::invalid(
            field,
            format!("element {i} is {} (must be finite)", values[i]),
        )),
        None => Ok(()),
    }
}

/// Strictly increasing.
pub(crate) fn check_increasing(field: &str, values: &[f64]) -> Result<(), HysteresisError> {
    for i in 1..values.len() {
        if values[i] <= values[i - 1] {
            return Err(HysteresisError::invalid(
                field,
                format!(
                    "must be strictly increasing, but element {i} = {:e} <= element {} = {:e}",
                    values[i],
                    i - 1,
                    values[i - 1]
                ),
            ));
        }
    }
    Ok(())
}

/// A finite scalar.
pub(crate) fn check_scalar(field: &str, value: f64) -> Result<(), HysteresisError> {
    if value.is_finite() {
        Ok(())
    } else {
        Err(HysteresisError::invalid(
            field,
            format!("is {value} (must be finite)"),
        ))
    }
}
