//! The teleoperator as a two-port and Llewellyn's absolute stability, checked
//! numerically over all frequencies (DESIGN §5), and a gain designer.
//!
//! - [`two_port`]: the parameters and h11, h12, h21, h22 (eqs. 31, 35-38 corrected).
//! - [`llewellyn`]: the check over all omega > 0, at one delay or at every
//!   delay up to it, and the largest delay that passes.
//! - [`designer`]: what to change so a delay passes, and whole gain sets.

pub mod as_built;
pub mod designer;
pub mod llewellyn;
pub mod two_port;

pub use designer::{
    apply_suggestion, design_gain_set, suggest, DesignGoal, GainDesign, Setting, Suggestion,
};
pub use llewellyn::{
    check_at_delay, check_stability, check_up_to_delay, eta_at, eta_from_h, is_absolutely_stable,
    is_stable_up_to_delay, max_delay_s, structural_failure, DelayCheck, FailedCondition,
    StabilityReport, ETA_TOLERANCE, MAX_DELAY_CAP_S,
};
pub use two_port::{
    filter_dc_lag_s, filter_lag_rad, validate_delay, StabilityError, TwoPortParams, PARAMETER_KEYS,
};
