//! The one integrator of the world's second-order plants
//! m q'' + b q' + k q = u (stage: eq. 6; master: eq. 1 plus the hand):
//! the trapezoidal rule, A-stable and second order, so a stiff mode (a stiff
//! grip on a light rotor, a fast stage) stays stable at any step while the
//! 58 Hz stage mode is resolved to ~1e-4 relative at 10 kHz.

/// z+ = P z + q u for z = [q, q'] and u held over the step (use its mean).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Trapezoid2 {
    p: [[f64; 2]; 2],
    q: [f64; 2],
}

impl Trapezoid2 {
    /// For m q'' + b q' + k q = u and step `dt_s`. With A = [[0, 1],
    /// [-k/m, -b/m]], B = [0, 1/m], h = dt/2: P = (I - hA)^-1 (I + hA),
    /// q = (I - hA)^-1 B dt.
    pub fn new(mass: f64, damping: f64, stiffness: f64, dt_s: f64) -> Self {
        let (m, b, k) = (mass, damping, stiffness);
        let h = 0.5 * dt_s;
        let det = 1.0 + h * b / m + h * h * k / m;
        let inv = [[1.0 + h * b / m, h], [-h * k / m, 1.0]];
        let n = [[1.0, h], [-h * k / m, 1.0 - h * b / m]];
        let mut p = [[0.0; 2]; 2];
        for (p_row, inv_row) in p.iter_mut().zip(&inv) {
            for (c, p_rc) in p_row.iter_mut().enumerate() {
                *p_rc = (inv_row[0] * n[0][c] + inv_row[1] * n[1][c]) / det;
            }
        }
        let q = [inv[0][1] * dt_s / m / det, inv[1][1] * dt_s / m / det];
        Self { p, q }
    }

    /// The identity step (used before the first dt is known).
    pub fn identity() -> Self {
        Self {
            p: [[1.0, 0.0], [0.0, 1.0]],
            q: [0.0; 2],
        }
    }

    /// One step from (position, velocity) under the mean input `u`.
    #[inline]
    pub fn step(&self, position: f64, velocity: f64, u: f64) -> (f64, f64) {
        (
            self.p[0][0] * position + self.p[0][1] * velocity + self.q[0] * u,
            self.p[1][0] * position + self.p[1][1] * velocity + self.q[1] * u,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn matches_the_exact_step_response_of_a_damped_oscillator() {
        // m = 1, k = 100 (10 rad/s), zeta = 0.1, unit step force.
        let (m, b, k) = (1.0, 2.0, 100.0);
        let dt = 1e-4;
        let t = Trapezoid2::new(m, b, k, dt);
        let (mut x, mut v) = (0.0, 0.0);
        let n = 10_000; // 1 s
        for _ in 0..n {
            (x, v) = t.step(x, v, 1.0);
        }
        let wn: f64 = 10.0;
        let zeta: f64 = 0.1;
        let wd = wn * (1.0 - zeta * zeta).sqrt();
        let time = n as f64 * dt;
        let exact = (1.0
            - (-zeta * wn * time).exp() * ((wd * time).cos() + zeta * wn / wd * (wd * time).sin()))
            / k;
        assert!(
            (x - exact).abs() < 1e-6 * exact.abs().max(1e-3),
            "{x} vs {exact}"
        );
        assert!(v.is_finite());
    }

    #[test]
    fn stays_bounded_for_very_stiff_plants() {
        let t = Trapezoid2::new(1e-5, 1.0, 1e6, 1e-3);
        let (mut x, mut v) = (1.0, 0.0);
        for _ in 0..1000 {
            (x, v) = t.step(x, v, 0.0);
            assert!(x.abs() <= 1.0 + 1e-12);
        }
        // A-stable, not L-stable: a mode 300x faster than the step rings
        // but decays (|z| = 0.9975 per step here).
        assert!(x.abs() < 0.2 && v.is_finite(), "{x}");
    }
}
