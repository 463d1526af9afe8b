//! Post-decode validation: a message that decodes is not yet a message the
//! loops may use. NaN, infinities and out-of-range values are refused here,
//! with the offending field named, so they never reach a controller.

use std::fmt;

/// Highest loop or link rate accepted [Hz].
pub const MAX_RATE_HZ: f64 = 100_000.0;

/// Longest delay any field may state [s]; more is not a teleoperation link.
pub const MAX_DELAY_S: f64 = 60.0;

/// A field that failed validation: its path in the message and what is wrong.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ValidationError {
    /// Dotted path of the field, e.g. `header.sent_at_s`.
    pub field: String,
    /// What is wrong with it, e.g. `is NaN`.
    pub problem: String,
}

impl fmt::Display for ValidationError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "field `{}` {}", self.field, self.problem)
    }
}

impl std::error::Error for ValidationError {}

impl ValidationError {
    pub fn new(field: impl Into<String>, problem: impl Into<String>) -> Self {
        Self {
            field: field.into(),
            problem: problem.into(),
        }
    }

    /// Prefix the field path with the name of the enclosing field.
    pub fn within(mut self, parent: &str) -> Self {
        self.field = format!("{parent}.{}", self.field);
        self
    }
}

/// Implemented by every message: the codec calls it after decoding and
/// before encoding, so nothing invalid crosses the wire in either direction.
pub trait Validate {
    fn validate(&self) -> Result<(), ValidationError>;
}

/// `v` must be finite (not NaN, not infinite).
pub fn finite(field: &str, v: f64) -> Result<(), ValidationError> {
    if v.is_nan() {
        Err(ValidationError::new(field, "is NaN"))
    } else if v.is_infinite() {
        Err(ValidationError::new(field, format!("is infinite ({v})")))
    } else {
        Ok(())
    }
}

/// `v` must be finite and within `[lo, hi]`.
pub fn in_range(field: &str, v: f64, lo: f64, hi: f64) -> Result<(), ValidationError> {
    finite(field, v)?;
    if v < lo || v > hi {
        return Err(ValidationError::new(
            field,
            format!("= {v} is outside [{lo}, {hi}]"),
        ));
    }
    Ok(())
}

/// `v` must be finite and strictly positive, at most `hi`.
pub fn positive(field: &str, v: f64, hi: f64) -> Result<(), ValidationError> {
    finite(field, v)?;
    if v <= 0.0 || v > hi {
        return Err(ValidationError::new(
            field,
            format!("= {v} must be > 0 and <= {hi}"),
        ));
    }
    Ok(())
}

/// An optional value, checked with `check` when present.
pub fn optional(
    field: &str,
    v: Option<f64>,
    check: impl Fn(&str, f64) -> Result<(), ValidationError>,
) -> Result<(), ValidationError> {
    match v {
        Some(x) => check(field, x),
        None => Ok(()),
    }
}

/// A free-text string: at most `max_len` bytes and no control characters, so
/// it can be shown to an operator and logged safely.
pub fn text(field: &str, s: &str, max_len: usize) -> Result<(), ValidationError> {
    if s.len() > max_len {
        return Err(ValidationError::new(
            field,
            format!("is {} bytes long, at most {max_len} allowed", s.len()),
        ));
    }
    if let Some(c) = s.chars().find(|c| c.is_control()) {
        return Err(ValidationError::new(
            field,
            format!("contains the control character {c:?}"),
        ));
    }
    Ok(())
}
