//! The figures of a session, pure data and pure accumulation (no storage
//! beyond a bounded list, no allocation after construction), the same for
//! the live server and client, the offline runner and the demo's
//! transparency figures.
//!
//! - [`ErrorStats`]: RMS and largest magnitude of a stream of errors,
//!   counted over its finite samples.
//! - [`MessageRate`]: how many messages a loop took and their average rate.
//! - [`HoldEvent`], [`HoldLog`]: transitions into Hold, kept up to a bound.
//! - [`SessionFigures`]: the slave's figures of one session (what the live
//!   server measures: tracking of the strain gauge against the reference,
//!   peak measured force, master messages, puncture time).
//!
//! Two figures share a name in the summaries but not a definition; each
//! has its own name here:
//! - "tracking rms": the server's is [`SessionFigures::tracking_rms_m`]
//!   (strain gauge - reference, divided by the engaged samples); the
//!   runner's `tracking_rms_nm` is the true position - reference, its
//!   `tracking_measured_rms_nm` the strain gauge - reference (each an
//!   [`ErrorStats`], divided by its finite samples).
//! - "peak force": the server's is [`SessionFigures::peak_measured_force_n`]
//!   (largest |Fe| measured while engaged); the runner's `peak_force_n` is
//!   the largest true cell force over the whole run.

use crate::protocol::messages::HoldCause;

/// RMS and largest magnitude of a stream of errors (non-finite samples
/// are not counted).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorStats {
    n: u64,
    sum_sq: f64,
    max_abs: f64,
}

impl ErrorStats {
    #[inline]
    pub fn push(&mut self, e: f64) {
        if e.is_finite() {
            self.n += 1;
            self.sum_sq += e * e;
            self.max_abs = self.max_abs.max(e.abs());
        }
    }
    /// Finite samples pushed.
    pub fn count(&self) -> u64 {
        self.n
    }
    /// NaN when empty (serialised as null).
    pub fn rms(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            (self.sum_sq / self.n as f64).sqrt()
        }
    }
    /// NaN when empty.
    pub fn max_abs(&self) -> f64 {
        if self.n == 0 {
            f64::NAN
        } else {
            self.max_abs
        }
    }
    /// [`ErrorStats::rms`], None when empty.
    pub fn rms_opt(&self) -> Option<f64> {
        (self.n > 0).then(|| self.rms())
    }
    /// [`ErrorStats::max_abs`], None when empty.
    pub fn max_abs_opt(&self) -> Option<f64> {
        (self.n > 0).then_some(self.max_abs)
    }
}

/// Messages a loop took, and when the first and the last arrived [s].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MessageRate {
    pub messages: u64,
    pub first_at_s: Option<f64>,
    pub last_at_s: Option<f64>,
}

impl MessageRate {
    #[inline]
    pub fn on_message(&mut self, at_s: f64) {
        self.messages += 1;
        self.first_at_s.get_or_insert(at_s);
        self.last_at_s = Some(at_s);
    }

    /// Average rate of the messages taken [Hz].
    pub fn rate_hz(&self) -> Option<f64> {
        match (self.first_at_s, self.last_at_s) {
            (Some(a), Some(b)) if b > a && self.messages > 1 => {
                Some((self.messages - 1) as f64 / (b - a))
            }
            _ => None,
        }
    }
}

/// A transition into Hold during a session (also a datum of the server's
/// exit summary, `crate::report`).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct HoldEvent {
    /// Loop (or run) time [s].
    pub at_s: f64,
    pub cause: Option<HoldCause>,
    /// Time since the last accepted master message when it happened [s]:
    /// how long a lost client went unnoticed.
    pub since_last_master_s: Option<f64>,
}

/// Most hold events kept (preallocated; later ones are only counted).
pub const MAX_HOLD_EVENTS: usize = 64;

/// The hold events of a run: the first [`MAX_HOLD_EVENTS`] kept, all
/// counted. Pushing never allocates.
#[derive(Debug, Clone, PartialEq)]
pub struct HoldLog {
    events: Vec<HoldEvent>,
    count: u64,
}

impl Default for HoldLog {
    fn default() -> Self {
        HoldLog {
            events: Vec::with_capacity(MAX_HOLD_EVENTS),
            count: 0,
        }
    }
}

impl HoldLog {
    #[inline]
    pub fn push(&mut self, e: HoldEvent) {
        self.count += 1;
        if self.events.len() < MAX_HOLD_EVENTS {
            self.events.push(e);
        }
    }
    /// Every hold event, kept or not.
    pub fn count(&self) -> u64 {
        self.count
    }
    pub fn events(&self) -> &[HoldEvent] {
        &self.events
    }
    pub fn first(&self) -> Option<&HoldEvent> {
        self.events.first()
    }
}

/// The slave's figures of one session, in loop time [s].
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SessionFigures {
    pub token: u64,
    pub engaged_at_s: Option<f64>,
    /// Samples spent Engaged.
    pub engaged_samples: u64,
    /// Sum of (xs - xr)^2 over the engaged samples where it is finite [m^2].
    pub error_sq_sum_m2: f64,
    /// Largest |Fe| measured while engaged [N].
    pub peak_measured_force_n: f64,
    /// Master messages the loop took (fresh values).
    pub master: MessageRate,
    /// When the cell's membrane broke, if it did in this session (known
    /// only to a simulated stage).
    pub puncture_at_s: Option<f64>,
}

impl SessionFigures {
    /// A session engaged at `at_s`.
    pub fn engaged(token: u64, at_s: f64) -> SessionFigures {
        SessionFigures {
            token,
            engaged_at_s: Some(at_s),
            ..SessionFigures::default()
        }
    }

    /// One engaged sample: measured position `xs_m`, reference `xr_m`,
    /// measured force `fe_n`.
    #[inline]
    pub fn on_engaged_sample(&mut self, xs_m: f64, xr_m: f64, fe_n: f64) {
        self.engaged_samples += 1;
        let e = xs_m - xr_m;
        if e.is_finite() {
            self.error_sq_sum_m2 += e * e;
        }
        if fe_n.is_finite() {
            self.peak_measured_force_n = self.peak_measured_force_n.max(fe_n.abs());
        }
    }

    /// The membrane broke by `t_s` (kept once).
    #[inline]
    pub fn on_punctured(&mut self, t_s: f64) {
        self.puncture_at_s.get_or_insert(t_s);
    }

    /// RMS of the position tracking error while engaged, over the engaged
    /// samples [m].
    pub fn tracking_rms_m(&self) -> Option<f64> {
        (self.engaged_samples > 0)
            .then(|| (self.error_sq_sum_m2 / self.engaged_samples as f64).sqrt())
    }

    /// Largest measured |Fe| while engaged [N], None before any engaged sample.
    pub fn peak_force_n(&self) -> Option<f64> {
        (self.engaged_samples > 0).then_some(self.peak_measured_force_n)
    }

    /// Average rate of the master messages the loop took [Hz].
    pub fn master_rate_hz(&self) -> Option<f64> {
        self.master.rate_hz()
    }

    /// Puncture time after engagement [s].
    pub fn puncture_after_engagement_s(&self) -> Option<f64> {
        Some(self.puncture_at_s? - self.engaged_at_s?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn error_stats_rms_and_max() {
        let mut s = ErrorStats::default();
        assert!(s.rms().is_nan());
        assert_eq!(s.rms_opt(), None);
        for e in [3.0, -4.0, f64::NAN] {
            s.push(e);
        }
        assert_eq!(s.count(), 2);
        assert!((s.rms() - (12.5f64).sqrt()).abs() < 1e-12);
        assert_eq!(s.max_abs(), 4.0);
        assert_eq!(s.max_abs_opt(), Some(4.0));
    }

    #[test]
    fn message_rate_needs_two_messages_apart() {
        let mut r = MessageRate::default();
        r.on_message(1.0);
        assert_eq!(r.rate_hz(), None);
        for k in 1..=10 {
            r.on_message(1.0 + k as f64 * 1e-3);
        }
        assert!((r.rate_hz().unwrap() - 1000.0).abs() < 1e-6);
    }

    #[test]
    fn hold_log_keeps_a_bounded_list_and_counts_all() {
        let mut h = HoldLog::default();
        let cap = h.events.capacity();
        for k in 0..100 {
            h.push(HoldEvent {
                at_s: k as f64,
                cause: Some(HoldCause::Watchdog),
                since_last_master_s: None,
            });
        }
        assert_eq!(h.count(), 100);
        assert_eq!(h.events().len(), MAX_HOLD_EVENTS);
        assert_eq!(h.events.capacity(), cap, "pushing must not allocate");
        assert_eq!(h.first().unwrap().at_s, 0.0);
    }

    #[test]
    fn session_figures_over_engaged_samples() {
        let mut s = SessionFigures::engaged(7, 2.0);
        assert_eq!(s.tracking_rms_m(), None);
        assert_eq!(s.peak_force_n(), None);
        s.on_engaged_sample(1.0, 0.0, -0.5);
        s.on_engaged_sample(f64::NAN, 0.0, f64::NAN);
        s.on_engaged_sample(-1.0, 0.0, 0.25);
        // The NaN sample counts as engaged, adds no error.
        assert_eq!(s.engaged_samples, 3);
        assert!((s.tracking_rms_m().unwrap() - (2.0f64 / 3.0).sqrt()).abs() < 1e-15);
        assert_eq!(s.peak_force_n(), Some(0.5));
        s.on_punctured(5.0);
        s.on_punctured(6.0);
        assert_eq!(s.puncture_after_engagement_s(), Some(3.0));
    }
}
