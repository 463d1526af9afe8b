//! Injected time. Loops ask a [`Clock`] for the time instead of reading the
//! system clock, so timing logic (watchdogs, rate estimates, hold times) runs
//! in tests on a [`ManualClock`] without sleeping.

/// A monotonic time source, in seconds since an arbitrary origin.
pub trait Clock {
    fn now_s(&self) -> f64;
    /// UNIX time minus this clock's time [s], for a clock tied to the wall
    /// clock (the live sites); `None` for virtual time. It lets messages
    /// carry wall-clock send stamps for one-way delay measurement without
    /// reading the system clock in the loop.
    fn unix_offset_s(&self) -> Option<f64> {
        None
    }
}

/// A clock that only moves when told to: for tests and for virtual-time
/// simulation.
#[derive(Debug, Default, Clone)]
pub struct ManualClock {
    t_s: std::cell::Cell<f64>,
}

impl ManualClock {
    pub fn new(t0_s: f64) -> Self {
        Self {
            t_s: std::cell::Cell::new(t0_s),
        }
    }
    pub fn advance(&self, dt_s: f64) {
        self.t_s.set(self.t_s.get() + dt_s);
    }
    pub fn set(&self, t_s: f64) {
        self.t_s.set(t_s);
    }
}

impl Clock for ManualClock {
    fn now_s(&self) -> f64 {
        self.t_s.get()
    }
}
