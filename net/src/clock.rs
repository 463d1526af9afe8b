//! The real monotonic clock, shared by a loop thread and the zenoh
//! callbacks so that arrival stamps and loop times are on one time base.

use std::time::{Duration, Instant};
use teleop_common::clock::Clock;

/// Seconds since a fixed origin on the OS monotonic clock. `Copy`: every
/// copy shares the origin, so times taken through different copies compare.
#[derive(Debug, Clone, Copy)]
pub struct MonotonicClock {
    origin: Instant,
}

impl Default for MonotonicClock {
    fn default() -> Self {
        Self::new()
    }
}

impl MonotonicClock {
    /// A clock whose zero is now.
    pub fn new() -> Self {
        Self {
            origin: Instant::now(),
        }
    }

    pub fn now_s(&self) -> f64 {
        self.origin.elapsed().as_secs_f64()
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
}
