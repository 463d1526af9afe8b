//! The one reference ramp of the slave's lifecycle (parking, Hold, the
//! shutdown's way to the safe position), the settling test that ends it,
//! and the open-loop conditioning cycle a fresh stage may get first.

/// The stage is at a ramp's target when within this of it [m] ...
pub const SETTLE_TOLERANCE_M: f64 = 100e-9;
/// ... for this long [s] (parking before a session, and before the voltage
/// ramps to 0 V at shutdown).
pub const SETTLE_TIME_S: f64 = 0.05;

/// A reference that moves from where it is to `target_m` at a bounded
/// speed, then rests there.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ramp {
    /// Where the reference is [m].
    pub at_m: f64,
    pub target_m: f64,
    /// Its speed while moving [m/s], > 0.
    pub speed_m_per_s: f64,
}

impl Ramp {
    /// One sample: the new reference [m] and its velocity [m/s].
    #[inline]
    pub fn step(&mut self, dt_s: f64) -> (f64, f64) {
        let to_go = self.target_m - self.at_m;
        let step = self.speed_m_per_s * dt_s;
        if to_go.abs() <= step {
            self.at_m = self.target_m;
            (self.at_m, 0.0)
        } else {
            self.at_m += step.copysign(to_go);
            (self.at_m, self.speed_m_per_s.copysign(to_go))
        }
    }

    /// The reference has reached the target.
    pub fn done(&self) -> bool {
        self.at_m == self.target_m
    }
}

/// Since when the stage has rested at a ramp's target: `since` is kept
/// while the ramp is done and the stage within [`SETTLE_TOLERANCE_M`],
/// cleared otherwise.
#[inline]
pub fn settled_since(ramp: &Ramp, position_m: f64, now_s: f64, since: Option<f64>) -> Option<f64> {
    let there = ramp.done() && (position_m - ramp.target_m).abs() < SETTLE_TOLERANCE_M;
    if there {
        since.or(Some(now_s))
    } else {
        None
    }
}

/// An open-loop voltage cycle for a fresh stage: a raised cosine 0 ->
/// `peak_v` -> 0 V over `duration_s`, as one cycles a piezo before use. It
/// puts the stage on the major loop its hysteresis model was identified on
/// and wipes out the unknown initial state of both the stage and the model
/// (when the input covers more than twice the largest play threshold).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conditioning {
    pub peak_v: f64,
    pub duration_s: f64,
}

impl Conditioning {
    /// The voltage at `t_s` into the cycle [V].
    #[inline]
    pub fn voltage_v(&self, t_s: f64) -> f64 {
        let ph = (t_s / self.duration_s).clamp(0.0, 1.0);
        self.peak_v * (0.5 - 0.5 * (2.0 * std::f64::consts::PI * ph).cos())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_ramp_moves_at_its_speed_and_lands_on_the_target() {
        let mut r = Ramp {
            at_m: 0.0,
            target_m: 1e-6,
            speed_m_per_s: 20e-6,
        };
        let dt = 1e-4;
        let mut last = r.at_m;
        let mut n = 0;
        while !r.done() {
            let (x, v) = r.step(dt);
            assert!(x - last <= 20e-6 * dt * (1.0 + 1e-12));
            assert!(v == 20e-6 || (v == 0.0 && x == 1e-6));
            last = x;
            n += 1;
            assert!(n < 1000);
        }
        assert_eq!(n, 500);
        assert_eq!(r.step(dt), (1e-6, 0.0));
        // Downward too.
        let mut r = Ramp {
            at_m: 1e-6,
            target_m: 0.0,
            speed_m_per_s: 20e-6,
        };
        assert!(r.step(dt).1 < 0.0);
    }

    #[test]
    fn settling_needs_the_ramp_done_and_the_stage_there() {
        let r = Ramp {
            at_m: 1e-6,
            target_m: 1e-6,
            speed_m_per_s: 1e-5,
        };
        assert_eq!(settled_since(&r, 1e-6 + 50e-9, 2.0, None), Some(2.0));
        assert_eq!(settled_since(&r, 1e-6 + 50e-9, 3.0, Some(2.0)), Some(2.0));
        assert_eq!(settled_since(&r, 1e-6 + 150e-9, 3.0, Some(2.0)), None);
        let moving = Ramp { at_m: 0.9e-6, ..r };
        assert_eq!(settled_since(&moving, 1e-6, 3.0, Some(2.0)), None);
    }

    #[test]
    fn conditioning_is_a_raised_cosine_from_zero_to_zero() {
        let c = Conditioning {
            peak_v: 10.0,
            duration_s: 1.0,
        };
        assert_eq!(c.voltage_v(0.0), 0.0);
        assert!((c.voltage_v(0.5) - 10.0).abs() < 1e-12);
        assert!(c.voltage_v(1.0).abs() < 1e-12);
        assert!(c.voltage_v(2.0).abs() < 1e-12);
    }
}
