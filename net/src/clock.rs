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
    /// The origin as CLOCK_MONOTONIC nanoseconds (read right after
    /// `origin`; both are CLOCK_MONOTONIC on Linux), for absolute-deadline
    /// sleeps (`clock_nanosleep(TIMER_ABSTIME)`).
    origin_mono_ns: i128,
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
        let origin_mono_ns = monotonic_ns();
        // A system clock before 1970 gives no wall stamps rather than wrong ones.
        let unix_at_origin_s = SystemTime::now()
            .duration_since(UNIX_EPOCH)
            .ok()
            .map(|d| d.as_secs_f64());
        Self {
            origin,
            unix_at_origin_s,
            origin_mono_ns,
        }
    }

    /// CLOCK_MONOTONIC time [ns] of clock time `t_s`.
    pub fn monotonic_ns_at(&self, t_s: f64) -> i128 {
        self.origin_mono_ns + (t_s * 1e9).round() as i128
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

/// CLOCK_MONOTONIC now [ns].
pub fn monotonic_ns() -> i128 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer to a timespec; CLOCK_MONOTONIC always exists.
    unsafe { libc::clock_gettime(libc::CLOCK_MONOTONIC, &mut ts) };
    ts.tv_sec as i128 * 1_000_000_000 + ts.tv_nsec as i128
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn monotonic_origin_matches_the_instant_origin() {
        let c = MonotonicClock::new();
        std::thread::sleep(Duration::from_millis(20));
        // A time read between two CLOCK_MONOTONIC reads maps between them
        // (to the gap between the two origin reads, well below 1 ms).
        let before = monotonic_ns();
        let t = c.now_s();
        let after = monotonic_ns();
        let at = c.monotonic_ns_at(t);
        assert!(
            at >= before - 1_000_000 && at <= after + 1_000_000,
            "{before} {at} {after}"
        );
        assert!(t >= 0.02);
    }
}
