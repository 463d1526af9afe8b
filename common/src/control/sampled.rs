//! The sample-and-hold between a loop and its continuous plant (DESIGN
//! §12): what a command held over one sample does, for the as-built
//! two-port. No state, no loop runs this: it describes how the loops and
//! the devices meet (`device.rs`: a sample reads, steps, then writes a
//! command the device holds until the next write).

use nalgebra::{Complex, Matrix2, Matrix3, Vector2};

/// A zero-order hold's frequency response, normalised to 1 at DC:
/// (1 - e^{-j w Ts}) / (j w Ts) (DESIGN eq. 12.1). Its phase is half a
/// sample; its magnitude falls to 2/pi at the Nyquist frequency.
pub fn zero_order_hold(omega_rad_s: f64, sample_rate_hz: f64) -> Complex<f64> {
    let x = omega_rad_s / sample_rate_hz; // w Ts
    if x.abs() < 1e-9 {
        return Complex::new(1.0, -0.5 * x);
    }
    (Complex::new(1.0, 0.0) - Complex::from_polar(1.0, -x)) / Complex::new(0.0, x)
}

/// The continuous plant 1 / (m s^2 + b s + k) driven through a zero-order
/// hold and read at the sample instants: its exact discrete equivalent
/// x_k = C (zI - Phi)^-1 Gamma u_k (DESIGN eq. 12.2), with Phi = e^{A Ts}
/// and Gamma = integral_0^Ts e^{A t} dt B.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HeldSecondOrder {
    mass_kg: f64,
    damping_n_s_per_m: f64,
    stiffness_n_per_m: f64,
    phi: Matrix2<f64>,
    gamma: Vector2<f64>,
}

impl HeldSecondOrder {
    /// `mass_kg` > 0; damping and stiffness finite (checked by the caller's
    /// parameter validation).
    pub fn new(
        mass_kg: f64,
        damping_n_s_per_m: f64,
        stiffness_n_per_m: f64,
        sample_rate_hz: f64,
    ) -> HeldSecondOrder {
        let ts = 1.0 / sample_rate_hz;
        // exp of [[A, B], [0, 0]] Ts = [[Phi, Gamma], [0, 1]] (Van Loan).
        let m = Matrix3::new(
            0.0,
            1.0,
            0.0,
            -stiffness_n_per_m / mass_kg,
            -damping_n_s_per_m / mass_kg,
            1.0 / mass_kg,
            0.0,
            0.0,
            0.0,
        ) * ts;
        let e = m.exp();
        HeldSecondOrder {
            mass_kg,
            damping_n_s_per_m,
            stiffness_n_per_m,
            phi: Matrix2::new(e[(0, 0)], e[(0, 1)], e[(1, 0)], e[(1, 1)]),
            gamma: Vector2::new(e[(0, 2)], e[(1, 2)]),
        }
    }

    /// Sampled position per held force at `z` [m/N].
    pub fn response_z(&self, z: Complex<f64>) -> Complex<f64> {
        let p = self.phi.map(|v| Complex::new(v, 0.0));
        // (zI - Phi)^-1 for 2x2, first row only (C = [1 0]).
        let a = z - p[(0, 0)];
        let b = -p[(0, 1)];
        let c = -p[(1, 0)];
        let d = z - p[(1, 1)];
        let det = a * d - b * c;
        (d * self.gamma[0] - b * self.gamma[1]) / det
    }

    /// The continuous plant 1 / (m s^2 + b s + k) at s = j omega [m/N].
    pub fn continuous(&self, omega_rad_s: f64) -> Complex<f64> {
        let s = Complex::new(0.0, omega_rad_s);
        (s * s * self.mass_kg + s * self.damping_n_s_per_m + self.stiffness_n_per_m).inv()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn held_plant_matches_a_fine_simulation_of_the_held_input() {
        // Step the plant through a held sine with a fine RK4 and compare the
        // steady state at the sample instants with response_z.
        let (m, b, k, fs) = (2.17, 1078.0, 3.0e5, 10_000.0);
        let plant = HeldSecondOrder::new(m, b, k, fs);
        for f_hz in [20.0, 400.0, 3000.0] {
            let w = 2.0 * std::f64::consts::PI * f_hz;
            let h = plant.response_z(Complex::from_polar(1.0, w / fs));
            let sub = 200;
            let dt = 1.0 / fs / sub as f64;
            let (mut x, mut v) = (0.0f64, 0.0f64);
            let mut worst: f64 = 0.0;
            let n = (0.3 * fs) as usize;
            for kk in 0..n {
                let t = kk as f64 / fs;
                if kk > n - 200 {
                    let want = (h * Complex::from_polar(1.0, w * t)).im;
                    worst = worst.max((x - want).abs() / h.norm());
                }
                let u = (w * t).sin();
                for _ in 0..sub {
                    let f = |x: f64, v: f64| (v, (u - b * v - k * x) / m);
                    let (k1x, k1v) = f(x, v);
                    let (k2x, k2v) = f(x + 0.5 * dt * k1x, v + 0.5 * dt * k1v);
                    let (k3x, k3v) = f(x + 0.5 * dt * k2x, v + 0.5 * dt * k2v);
                    let (k4x, k4v) = f(x + dt * k3x, v + dt * k3v);
                    x += dt / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x);
                    v += dt / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
                }
            }
            assert!(worst < 1e-6, "{f_hz} Hz: relative error {worst}");
        }
    }

    #[test]
    fn hold_is_half_a_sample_late_and_two_over_pi_at_nyquist() {
        let fs = 10_000.0;
        let w = 2.0 * std::f64::consts::PI * 10.0;
        let h = zero_order_hold(w, fs);
        assert!((h.arg() + 0.5 * w / fs).abs() < 1e-12);
        let n = zero_order_hold(std::f64::consts::PI * fs, fs);
        assert!((n.norm() - 2.0 / std::f64::consts::PI).abs() < 1e-12);
        assert!((zero_order_hold(0.0, fs) - Complex::new(1.0, 0.0)).norm() < 1e-12);
    }
}
