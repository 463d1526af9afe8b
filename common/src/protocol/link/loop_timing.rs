//! Timing of a periodic loop: period, work, lateness, overruns.

use super::super::validate::{finite, optional, Validate, ValidationError};
use super::percentiles::LogHistogram;
use serde::{Deserialize, Serialize};

/// Timing of a periodic loop: start-to-start period, work time per tick,
/// wake-up lateness behind the deadline, overruns. Histograms are allocated
/// in `new`; `record_tick` never allocates.
#[derive(Debug, Clone)]
pub struct LoopTiming {
    pub nominal_period_s: f64,
    period: LogHistogram,
    work: LogHistogram,
    lateness: LogHistogram,
    last_start_s: Option<f64>,
    pub ticks: u64,
    /// Ticks whose work ended after the next deadline.
    pub overruns: u64,
    /// Deadlines skipped entirely after overruns.
    pub missed_ticks: u64,
}

impl LoopTiming {
    pub fn new(nominal_period_s: f64) -> Self {
        Self {
            nominal_period_s,
            period: LogHistogram::for_times(),
            work: LogHistogram::for_times(),
            lateness: LogHistogram::for_times(),
            last_start_s: None,
            ticks: 0,
            overruns: 0,
            missed_ticks: 0,
        }
    }

    /// One tick that was due at `deadline_s`, started at `start_s` and
    /// finished its work at `end_s` (same clock, seconds).
    pub fn record_tick(&mut self, deadline_s: f64, start_s: f64, end_s: f64) {
        self.ticks += 1;
        if let Some(prev) = self.last_start_s {
            self.period.record(start_s - prev);
        }
        self.last_start_s = Some(start_s);
        self.work.record(end_s - start_s);
        self.lateness.record((start_s - deadline_s).max(0.0));
    }

    /// The tick's work ran past the next deadline and `missed` later
    /// deadlines were skipped.
    pub fn record_overrun(&mut self, missed: u64) {
        self.overruns += 1;
        self.missed_ticks += missed;
    }

    pub fn period(&self) -> &LogHistogram {
        &self.period
    }
    pub fn work(&self) -> &LogHistogram {
        &self.work
    }
    pub fn lateness(&self) -> &LogHistogram {
        &self.lateness
    }

    /// Start a new reporting interval for the histograms (counters go on).
    pub fn reset_interval(&mut self) {
        self.period.reset();
        self.work.reset();
        self.lateness.reset();
    }

    pub fn summary(&self) -> LoopTimingSummary {
        LoopTimingSummary {
            nominal_period_s: self.nominal_period_s,
            ticks: self.ticks,
            overruns: self.overruns,
            missed_ticks: self.missed_ticks,
            period_p50_s: self.period.quantile(0.5),
            period_p99_s: self.period.quantile(0.99),
            period_p999_s: self.period.quantile(0.999),
            period_max_s: self.period.max(),
            work_p99_s: self.work.quantile(0.99),
            work_max_s: self.work.max(),
            lateness_p99_s: self.lateness.quantile(0.99),
            lateness_max_s: self.lateness.max(),
        }
    }
}

/// Snapshot of [`LoopTiming`] for the status message.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopTimingSummary {
    pub nominal_period_s: f64,
    pub ticks: u64,
    pub overruns: u64,
    pub missed_ticks: u64,
    pub period_p50_s: Option<f64>,
    pub period_p99_s: Option<f64>,
    pub period_p999_s: Option<f64>,
    pub period_max_s: Option<f64>,
    pub work_p99_s: Option<f64>,
    pub work_max_s: Option<f64>,
    pub lateness_p99_s: Option<f64>,
    pub lateness_max_s: Option<f64>,
}

impl Validate for LoopTimingSummary {
    fn validate(&self) -> Result<(), ValidationError> {
        finite("nominal_period_s", self.nominal_period_s)?;
        for (name, v) in [
            ("period_p50_s", self.period_p50_s),
            ("period_p99_s", self.period_p99_s),
            ("period_p999_s", self.period_p999_s),
            ("period_max_s", self.period_max_s),
            ("work_p99_s", self.work_p99_s),
            ("work_max_s", self.work_max_s),
            ("lateness_p99_s", self.lateness_p99_s),
            ("lateness_max_s", self.lateness_max_s),
        ] {
            optional(name, v, finite)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loop_timing_reports_periods_and_overruns() {
        let mut lt = LoopTiming::new(1e-4);
        let mut t = 0.0;
        for k in 0..10_000u64 {
            let deadline = k as f64 * 1e-4;
            let late = if k % 1000 == 999 { 40e-6 } else { 2e-6 };
            let start = deadline + late;
            t = start + 10e-6;
            lt.record_tick(deadline, start, t);
        }
        lt.record_overrun(2);
        let s = lt.summary();
        assert_eq!(s.ticks, 10_000);
        assert_eq!((s.overruns, s.missed_ticks), (1, 2));
        assert!((s.period_p50_s.unwrap() / 1e-4 - 1.0).abs() < 0.012);
        // Late ticks stretch one period to 138 us and shrink the next to 62 us.
        assert!((s.period_max_s.unwrap() - 138e-6).abs() < 1e-9);
        assert!((s.lateness_max_s.unwrap() - 40e-6).abs() < 1e-9);
        assert!((s.work_p99_s.unwrap() / 10e-6 - 1.0).abs() < 0.012);
        assert!(t > 0.99);
        assert!(s.validate().is_ok());
    }
}
