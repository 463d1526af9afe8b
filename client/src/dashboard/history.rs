//! The plots' history: one point per dashboard frame over a sliding window
//! of loop time.

use crate::master_loop::ClientSnapshot;
use std::collections::VecDeque;

/// Window of the plots [s].
pub const DEFAULT_WINDOW_S: f64 = 10.0;
/// Most points kept (a frame every 50 ms fills 10 s with 200).
pub const MAX_POINTS: usize = 2000;

/// One plot point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Point {
    /// Loop time [s].
    pub t_s: f64,
    /// kp theta [um]: where the master asks the stage to be.
    pub master_um: f64,
    /// xs as received [um], once the slave has sent one.
    pub slave_um: Option<f64>,
    /// Operator force Fh [N].
    pub fh_n: f64,
    /// Force rendered at the handle, kf Ff(Fe) [N].
    pub kf_fe_n: f64,
}

#[derive(Debug, Clone)]
pub struct History {
    window_s: f64,
    points: VecDeque<Point>,
}

impl History {
    pub fn new(window_s: f64) -> Self {
        Self {
            window_s: if window_s.is_finite() && window_s > 0.0 {
                window_s
            } else {
                DEFAULT_WINDOW_S
            },
            points: VecDeque::new(),
        }
    }

    pub fn len(&self) -> usize {
        self.points.len()
    }

    pub fn is_empty(&self) -> bool {
        self.points.is_empty()
    }

    /// Add the snapshot's values (ignored if its time does not advance or
    /// is not finite), dropping what left the window.
    pub fn push_snapshot(&mut self, s: &ClientSnapshot, kp_m_per_rad: f64) {
        if !s.t_s.is_finite() || self.points.back().is_some_and(|p| s.t_s <= p.t_s) {
            return;
        }
        self.points.push_back(Point {
            t_s: s.t_s,
            master_um: s.theta_rad * kp_m_per_rad * 1e6,
            slave_um: s.slave_position_m.map(|x| x * 1e6),
            fh_n: s.operator_force_n,
            kf_fe_n: s.reflected_force_n,
        });
        while self.points.len() > MAX_POINTS
            || self
                .points
                .front()
                .is_some_and(|p| s.t_s - p.t_s > self.window_s)
        {
            self.points.pop_front();
        }
    }

    /// (t, value) pairs of the points where `f` has a finite value.
    pub fn points(&self, f: impl Fn(&Point) -> Option<f64>) -> Vec<(f64, f64)> {
        self.points
            .iter()
            .filter_map(|p| f(p).filter(|v| v.is_finite()).map(|v| (p.t_s, v)))
            .collect()
    }

    /// The time axis: the window ending at the newest point.
    pub fn time_bounds(&self) -> [f64; 2] {
        let end = self.points.back().map_or(0.0, |p| p.t_s);
        let end = end.max(self.window_s);
        [end - self.window_s, end]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_window_slides_and_time_must_advance() {
        let mut h = History::new(1.05);
        let kp = 1e-4 / std::f64::consts::PI;
        for k in 0..30 {
            let s = ClientSnapshot {
                t_s: k as f64 * 0.1,
                theta_rad: std::f64::consts::PI,
                slave_position_m: (k > 5).then_some(50e-6),
                ..ClientSnapshot::default()
            };
            h.push_snapshot(&s, kp);
            h.push_snapshot(&s, kp); // a repeated frame adds nothing
        }
        // 1.05 s window at 0.1 s: the points from 1.9 s to 2.9 s.
        assert_eq!(h.len(), 11);
        let m = h.points(|p| Some(p.master_um));
        assert!((m[0].1 - 100.0).abs() < 1e-9, "{m:?}");
        assert!((m[0].0 - 1.9).abs() < 1e-9);
        let [a, b] = h.time_bounds();
        assert!((b - 2.9).abs() < 1e-9 && (b - a - 1.05).abs() < 1e-9);
        assert_eq!(h.points(|p| p.slave_um).len(), 11);
        let mut e = History::new(f64::NAN);
        e.push_snapshot(
            &ClientSnapshot {
                t_s: f64::NAN,
                ..Default::default()
            },
            kp,
        );
        assert!(e.is_empty());
        assert_eq!(e.time_bounds(), [0.0, DEFAULT_WINDOW_S]);
    }
}
