//! The real monotonic clock, shared by a loop thread and the zenoh
//! callbacks so that arrival stamps and loop times are on one time base.

use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};
use teleop_common::clock::Clock;

/// Seconds since a fixed origin on the OS monotonic clock. `Copy`: every
/// copy shares the origin, so times taken through different copies compare.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
    /// UNIX time at `origin` [s], read once: wall-clock stamps are then
    /// `now_s + unix_at_origin_s`, with no system-clock read in the loop and
    /// immune to wall-clock steps during a run.
    unix_at_origin_s: Option<f64>,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        let origin = Instant::now();
        // A system clock before 1970 gives no wall stamps rather than wrong ones.
        let unix_at_origin_s = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .ok()
            .map(|d| d.as_secs_f64());
        Self {
            origin,
            unix_at_origin_s,
        }
    }

    pub fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
    }

    /// UNIX time minus this clock's time [s] (see `Clock::unix_offset_s`).
    pub fn unix_offset_s(&self) -> Option<f64> {
        self.unix_at_origin_s
    }

    /// The instant at clock time `t_s` (clamped at the origin).
    pub fn instant_at(&self, t_s: f64) -> Instant {
        self.origin + Duration::from_secs_f64(t_s.max(0.0))
    }
}

impl Clock for MonotonicClock {
    fn now_s(&self) -> f64 {
        MonotonicClock::now_s(self)
    }
    fn unix_offset_s(&self) -> Option<f64> {
        MonotonicClock::unix_offset_s(self)
    }
}
