//! Low-pass filters for the received force (at the master, Ff) and the
//! received position reference (at the slave, Fp).
//!
//! One [`FilterSpec`] is both what the code runs and what the stability model
//! of DESIGN §5 assumes: the model evaluates [`FilterSpec::response`], the
//! analog Butterworth prototype, and the loops run its bilinear discretisation
//! prewarped at the cutoff, which matches the prototype at DC and at the cutoff
//! and closely below a tenth of the sample rate.

use nalgebra::Complex;
use serde::{Deserialize, Serialize};

/// A Butterworth low-pass: order 0 (no filter), 1 or 2, cutoff in Hz.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FilterSpec {
    /// 0 = pass-through, 1 or 2 = Butterworth order.
    pub order: u8,
    /// -3 dB frequency [Hz]; ignored for order 0.
    pub cutoff_hz: f64,
}

impl FilterSpec {
    pub const NONE: FilterSpec = FilterSpec {
        order: 0,
        cutoff_hz: 0.0,
    };

    /// Analog prototype F(j omega), omega in rad/s.
    pub fn response(&self, omega_rad_s: f64) -> Complex<f64> {
        let wc = 2.0 * std::f64::consts::PI * self.cutoff_hz;
        let s = Complex::new(0.0, omega_rad_s / wc);
        match self.order {
            0 => Complex::new(1.0, 0.0),
            1 => Complex::new(1.0, 0.0) / (s + 1.0),
            _ => Complex::new(1.0, 0.0) / (s * s + s * std::f64::consts::SQRT_2 + 1.0),
        }
    }

    /// |F(j omega)|^2 = 1 / (1 + (omega/omega_c)^(2n)): monotone decreasing,
    /// which the stability tail bound relies on.
    pub fn magnitude_sq(&self, omega_rad_s: f64) -> f64 {
        if self.order == 0 {
            return 1.0;
        }
        let wc = 2.0 * std::f64::consts::PI * self.cutoff_hz;
        1.0 / (1.0 + (omega_rad_s / wc).powi(2 * self.order as i32))
    }
}

use super::ControlError;

/// The discrete realisation of a [`FilterSpec`] at a fixed sample rate: a
/// biquad in transposed direct form II (order 1 uses only its first half).
///
/// Bilinear transform prewarped at the cutoff, so the -3 dB point is exact
/// and DC gain is exactly 1; below a tenth of the sample rate the response is
/// within a fraction of a percent and a degree of [`FilterSpec::response`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LowPass {
    spec: FilterSpec,
    b0: f64,
    b1: f64,
    b2: f64,
    a1: f64,
    a2: f64,
    z1: f64,
    z2: f64,
}

/// `1 / tan(omega_c T / 2)`: the prewarped bilinear transform maps
/// s / omega_c to `c (z - 1) / (z + 1)`.
fn prewarp(cutoff_hz: f64, sample_rate_hz: f64) -> f64 {
    1.0 / (std::f64::consts::PI * cutoff_hz / sample_rate_hz).tan()
}

fn check_rate(name: &'static str, sample_rate_hz: f64) -> Result<(), ControlError> {
    if sample_rate_hz.is_finite() && sample_rate_hz > 0.0 {
        Ok(())
    } else {
        Err(ControlError::bad(
            name,
            sample_rate_hz,
            "must be a finite number > 0",
        ))
    }
}

fn check_cutoff(
    name: &'static str,
    cutoff_hz: f64,
    sample_rate_hz: f64,
) -> Result<(), ControlError> {
    if !(cutoff_hz.is_finite() && cutoff_hz > 0.0) {
        return Err(ControlError::bad(
            name,
            cutoff_hz,
            "must be a finite number > 0",
        ));
    }
    if cutoff_hz >= sample_rate_hz / 2.0 {
        return Err(ControlError::bad(
            name,
            cutoff_hz,
            "must be below half the sample rate (Nyquist)",
        ));
    }
    Ok(())
}

impl LowPass {
    /// Discretise `spec` at `sample_rate_hz`. Refuses order > 2, a cutoff that
    /// is not > 0 (for order 1, 2) or not below Nyquist.
    pub fn new(spec: FilterSpec, sample_rate_hz: f64) -> Result<LowPass, ControlError> {
        check_rate("sample_rate_hz", sample_rate_hz)?;
        let (b0, b1, b2, a1, a2) = match spec.order {
            0 => (1.0, 0.0, 0.0, 0.0, 0.0),
            1 => {
                check_cutoff("cutoff_hz", spec.cutoff_hz, sample_rate_hz)?;
                // 1 / (s/wc + 1) with s/wc = c (z-1)/(z+1).
                let c = prewarp(spec.cutoff_hz, sample_rate_hz);
                let b = 1.0 / (1.0 + c);
                (b, b, 0.0, (1.0 - c) / (1.0 + c), 0.0)
            }
            2 => {
                check_cutoff("cutoff_hz", spec.cutoff_hz, sample_rate_hz)?;
                // 1 / ((s/wc)^2 + sqrt2 s/wc + 1), same substitution.
                let c = prewarp(spec.cutoff_hz, sample_rate_hz);
                let r2 = std::f64::consts::SQRT_2;
                let a0 = c * c + r2 * c + 1.0;
                (
                    1.0 / a0,
                    2.0 / a0,
                    1.0 / a0,
                    2.0 * (1.0 - c * c) / a0,
                    (c * c - r2 * c + 1.0) / a0,
                )
            }
            n => return Err(ControlError::bad("order", n as f64, "must be 0, 1 or 2")),
        };
        Ok(LowPass {
            spec,
            b0,
            b1,
            b2,
            a1,
            a2,
            z1: 0.0,
            z2: 0.0,
        })
    }

    pub fn spec(&self) -> FilterSpec {
        self.spec
    }

    /// One sample in, one sample out.
    #[inline]
    pub fn step(&mut self, x: f64) -> f64 {
        let y = self.b0 * x + self.z1;
        self.z1 = self.b1 * x - self.a1 * y + self.z2;
        self.z2 = self.b2 * x - self.a2 * y;
        y
    }

    /// Put the filter at rest with input and output `x0`, so that engaging
    /// does not start with a transient from zero.
    pub fn reset(&mut self, x0: f64) {
        self.z2 = (self.b2 - self.a2) * x0;
        self.z1 = (self.b1 - self.a1) * x0 + self.z2;
    }

    /// Frequency response of the discrete filter at `omega_rad_s` for sample
    /// period `1 / sample_rate_hz`: what the loop really runs, for comparison
    /// with the analog model.
    pub fn discrete_response(&self, omega_rad_s: f64, sample_rate_hz: f64) -> Complex<f64> {
        self.response_z(Complex::from_polar(1.0, omega_rad_s / sample_rate_hz))
    }

    /// Transfer function of the discrete filter at any `z` (the stability
    /// check also evaluates it off the unit circle, DESIGN §12).
    pub fn response_z(&self, z: Complex<f64>) -> Complex<f64> {
        let zi = z.inv();
        let num = Complex::new(self.b0, 0.0) + zi * self.b1 + zi * zi * self.b2;
        let den = Complex::new(1.0, 0.0) + zi * self.a1 + zi * zi * self.a2;
        num / den
    }
}

/// A filtered signal with its first two derivatives.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FilteredState {
    /// Low-passed value.
    pub x: f64,
    /// Its derivative [unit/s].
    pub dx: f64,
    /// Its second derivative [unit/s^2].
    pub ddx: f64,
}

/// Second-order state-variable filter: the low-pass
/// `F(s) = wn^2 / (s^2 + 2 zeta wn s + wn^2)` with zeta = 1/sqrt 2 (the
/// order-2 Butterworth of [`FilterSpec`]), integrated by the trapezoidal rule
/// with wn prewarped, i.e. exactly the bilinear discretisation that
/// [`LowPass`] runs for order 2.
///
/// Why this estimator (DESIGN §4 note): the slave needs x, x' and x'' of the
/// measured position for the perturbation estimate, and a double difference
/// at 10 kHz turns 1 nm of sensor noise into ~0.24 m/s^2. Here x' and x'' are
/// the filter's own states, so they are consistent derivatives of the
/// filtered x (trapezoidal: x_k - x_{k-1} = T/2 (x'_k + x'_{k-1}), likewise
/// for x'); the gain of x'' is bounded by wn^2 even at Nyquist. Butterworth
/// damping gives a flat pass band and no resonant peak, so neither sensor
/// noise nor the perturbation-estimation loop is amplified near the cutoff.
/// The same filter run on a scalar (its `x`) is what makes the one-sample-old
/// uF and Fe "filtered consistently" with x, x', x''.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateVariableFilter {
    half_dt_s: f64,
    wn2: f64,
    two_zeta_wn: f64,
    /// Inverse of the implicit trapezoidal step's 2x2 matrix.
    inv: [[f64; 2]; 2],
    state: FilteredState,
}

impl StateVariableFilter {
    /// Butterworth (zeta = 1/sqrt 2) with -3 dB at `cutoff_hz`, run at
    /// `sample_rate_hz`.
    pub fn new(cutoff_hz: f64, sample_rate_hz: f64) -> Result<StateVariableFilter, ControlError> {
        check_rate("sample_rate_hz", sample_rate_hz)?;
        check_cutoff("cutoff_hz", cutoff_hz, sample_rate_hz)?;
        let dt = 1.0 / sample_rate_hz;
        // Prewarped natural frequency: (2/T) tan(wc T / 2).
        let wn = 2.0 * sample_rate_hz / prewarp(cutoff_hz, sample_rate_hz);
        let zeta = std::f64::consts::FRAC_1_SQRT_2;
        let h = dt / 2.0;
        let wn2 = wn * wn;
        let two_zeta_wn = 2.0 * zeta * wn;
        // Unknowns (x_k, x'_k):
        //   x_k - h x'_k                        = x_{k-1} + h x'_{k-1}
        //   h wn^2 x_k + (1 + h 2 zeta wn) x'_k = x'_{k-1} + h x''_{k-1} + h wn^2 u_k
        let (m00, m01, m10, m11) = (1.0, -h, h * wn2, 1.0 + h * two_zeta_wn);
        let det = m00 * m11 - m01 * m10;
        let inv = [[m11 / det, -m01 / det], [-m10 / det, m00 / det]];
        Ok(StateVariableFilter {
            half_dt_s: h,
            wn2,
            two_zeta_wn,
            inv,
            state: FilteredState::default(),
        })
    }

    /// Feed one measurement; returns the filtered value and its derivatives.
    #[inline]
    pub fn step(&mut self, u: f64) -> FilteredState {
        let h = self.half_dt_s;
        let s = self.state;
        let r0 = s.x + h * s.dx;
        let r1 = s.dx + h * s.ddx + h * self.wn2 * u;
        let x = self.inv[0][0] * r0 + self.inv[0][1] * r1;
        let dx = self.inv[1][0] * r0 + self.inv[1][1] * r1;
        let ddx = self.wn2 * (u - x) - self.two_zeta_wn * dx;
        self.state = FilteredState { x, dx, ddx };
        self.state
    }

    /// At rest at `x0` (zero derivatives): for a bumpless start.
    pub fn reset(&mut self, x0: f64) {
        self.state = FilteredState {
            x: x0,
            dx: 0.0,
            ddx: 0.0,
        };
    }

    pub fn state(&self) -> FilteredState {
        self.state
    }

    /// Transfer functions from the input to x, x' and x'' at `z`, exactly
    /// what [`StateVariableFilter::step`] runs (DESIGN §12): with the
    /// trapezoidal derivative S = (2/T)(1 - z^-1)/(1 + z^-1),
    /// X = wn^2 / (S^2 + 2 zeta wn S + wn^2), X' = S X, X'' = S^2 X, written
    /// over the common denominator so that z = -1 is no singularity.
    pub fn response_z(&self, z: Complex<f64>) -> [Complex<f64>; 3] {
        let zi = z.inv();
        let one = Complex::new(1.0, 0.0);
        let d = (one - zi) / self.half_dt_s; // (2/T)(1 - z^-1)
        let p = one + zi;
        let den = d * d + d * p * self.two_zeta_wn + p * p * self.wn2;
        let x = p * p * self.wn2 / den;
        let dx = d * p * self.wn2 / den;
        let ddx = d * d * self.wn2 / den;
        [x, dx, ddx]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const FS: f64 = 10_000.0;

    fn spec(order: u8, cutoff_hz: f64) -> FilterSpec {
        FilterSpec { order, cutoff_hz }
    }

    /// What makes the stability model valid: the loop's filter is the model's
    /// filter up to a tenth of the sample rate. The only departure is the
    /// bilinear frequency warping, tan(w T/2)/(w T/2) - 1 <= 3.4 % at fs/10,
    /// which per order shifts |F| by that much where |F| is already small.
    #[test]
    fn discrete_response_matches_the_analog_model_below_a_tenth_of_fs() {
        for order in [1u8, 2] {
            for fc in [10.0, 50.0, 300.0, 999.0] {
                let sp = spec(order, fc);
                let lp = LowPass::new(sp, FS).unwrap();
                for i in 1..=2000 {
                    let w = 2.0 * PI * (FS / 10.0) * i as f64 / 2000.0;
                    let (a, d) = (sp.response(w), lp.discrete_response(w, FS));
                    let rel = d.norm() / a.norm() - 1.0;
                    let dphase = (d.arg() - a.arg()).to_degrees();
                    // Pass band: within 1 %.
                    if w <= 2.0 * PI * fc {
                        assert!(rel.abs() < 0.01, "order {order} fc {fc} w {w}: rel {rel}");
                    }
                    // Everywhere below fs/10: "a few %" = the warping bound.
                    assert!(
                        rel.abs() < 0.035 * order as f64,
                        "order {order} fc {fc} w {w}: {rel}"
                    );
                    assert!((d - a).norm() < 0.025, "order {order} fc {fc} w {w}");
                    assert!(
                        dphase.abs() < 1.5,
                        "order {order} fc {fc} w {w}: {dphase} deg"
                    );
                    // Above the cutoff the discrete filter attenuates at least
                    // as much as the model (the safe side for |h12 h21|).
                    if w > 2.0 * PI * fc * 1.001 {
                        assert!(rel <= 1e-9, "order {order} fc {fc} w {w}: {rel}");
                    }
                }
                // Exact at the cutoff (prewarping): |F| = 1/sqrt 2.
                let at_fc = lp.discrete_response(2.0 * PI * fc, FS).norm();
                assert!(
                    (at_fc - std::f64::consts::FRAC_1_SQRT_2).abs() < 1e-9,
                    "{at_fc}"
                );
            }
        }
    }

    #[test]
    fn dc_gain_is_one_and_order_zero_passes_through() {
        for order in [0u8, 1, 2] {
            let mut lp = LowPass::new(spec(order, 100.0), FS).unwrap();
            assert!((lp.discrete_response(0.0, FS).norm() - 1.0).abs() < 1e-12);
            let mut y = 0.0;
            for _ in 0..20_000 {
                y = lp.step(-3.5);
            }
            assert!((y + 3.5).abs() < 1e-10, "order {order}: {y}");
        }
        let mut lp = LowPass::new(FilterSpec::NONE, FS).unwrap();
        for x in [1.0, -2.0, 1e9, 0.0] {
            assert_eq!(lp.step(x), x);
        }
    }

    #[test]
    fn step_responses_are_those_of_the_butterworth_prototypes() {
        let fc = 100.0;
        let tau = 1.0 / (2.0 * PI * fc);
        // Order 1: monotone, 1 - exp(-t/tau).
        let mut lp = LowPass::new(spec(1, fc), FS).unwrap();
        let mut prev = 0.0;
        for k in 0..2000 {
            let y = lp.step(1.0);
            assert!(y >= prev - 1e-15 && y <= 1.0 + 1e-12, "k {k}: {y}");
            // The bilinear response at t_k equals the analog one at ~t_k + T/2.
            let t = (k as f64 + 0.5) / FS;
            assert!((y - (1.0 - (-t / tau).exp())).abs() < 0.01, "k {k}: {y}");
            prev = y;
        }
        // Order 2: overshoot 4.3 %, peak at t = pi sqrt2 / wc.
        let mut lp = LowPass::new(spec(2, fc), FS).unwrap();
        let (mut peak, mut k_peak) = (0.0, 0);
        for k in 0..5000 {
            let y = lp.step(1.0);
            if y > peak {
                (peak, k_peak) = (y, k);
            }
        }
        assert!(
            (peak - 1.0 - 0.0432).abs() < 0.003,
            "overshoot {}",
            peak - 1.0
        );
        let t_peak = std::f64::consts::SQRT_2 * PI * tau;
        assert!(
            ((k_peak as f64 / FS) - t_peak).abs() < 2e-4,
            "peak at {k_peak}"
        );
    }

    #[test]
    fn reset_puts_the_filter_at_rest() {
        for order in [0u8, 1, 2] {
            let mut lp = LowPass::new(spec(order, 250.0), FS).unwrap();
            lp.step(10.0);
            lp.reset(42.0e-6);
            for _ in 0..100 {
                let y = lp.step(42.0e-6);
                assert!((y - 42.0e-6).abs() < 1e-18, "order {order}: {y}");
            }
        }
    }

    #[test]
    fn bad_specs_are_refused_by_name() {
        let err = |s: FilterSpec| LowPass::new(s, FS).unwrap_err().to_string();
        assert!(err(spec(3, 100.0)).contains("order"));
        assert!(err(spec(1, 0.0)).contains("cutoff_hz"));
        assert!(err(spec(2, -5.0)).contains("cutoff_hz"));
        assert!(err(spec(2, f64::NAN)).contains("cutoff_hz"));
        assert!(err(spec(1, 5000.0)).contains("Nyquist"));
        assert!(LowPass::new(spec(1, 100.0), 0.0)
            .unwrap_err()
            .to_string()
            .contains("sample_rate_hz"));
        // Order 0 ignores the cutoff.
        assert!(LowPass::new(spec(0, -1.0), FS).is_ok());
        assert!(StateVariableFilter::new(6000.0, FS).is_err());
        assert!(StateVariableFilter::new(0.0, FS).is_err());
    }

    /// The estimator's x is the order-2 LowPass, to rounding: one filter,
    /// whether it runs on the position or on a scalar such as the past uF.
    #[test]
    fn state_variable_filter_response_is_what_step_runs() {
        // Drive with a sine, compare the steady state with response_z.
        for f_hz in [3.0, 180.0, 1200.0, 4700.0] {
            let mut svf = StateVariableFilter::new(1000.0, FS).unwrap();
            let w = 2.0 * PI * f_hz;
            let h = svf.response_z(Complex::from_polar(1.0, w / FS));
            let n = 40_000;
            let mut worst = [0.0f64; 3];
            for k in 0..n {
                let t = k as f64 / FS;
                let s = svf.step((w * t).sin());
                if k > n - 2000 {
                    for (i, y) in [s.x, s.dx, s.ddx].into_iter().enumerate() {
                        let want = (h[i] * Complex::from_polar(1.0, w * t)).im;
                        let scale = h[i].norm().max(1e-12);
                        worst[i] = worst[i].max((y - want).abs() / scale);
                    }
                }
            }
            for (i, e) in worst.iter().enumerate() {
                // Round-off of a tiny response near Nyquist: ~1e-8.
                assert!(*e < 1e-7, "{f_hz} Hz output {i}: relative error {e}");
            }
        }
        // The low pass alike.
        let mut lp = LowPass::new(spec(2, 40.0), FS).unwrap();
        let w = 2.0 * PI * 55.0;
        let h = lp.discrete_response(w, FS);
        let mut worst: f64 = 0.0;
        for k in 0..40_000 {
            let t = k as f64 / FS;
            let y = lp.step((w * t).sin());
            if k > 38_000 {
                worst = worst.max((y - (h * Complex::from_polar(1.0, w * t)).im).abs());
            }
        }
        assert!(worst < 1e-9, "low pass: {worst}");
    }

    #[test]
    fn state_variable_filter_is_the_order_two_low_pass() {
        let mut svf = StateVariableFilter::new(300.0, FS).unwrap();
        let mut lp = LowPass::new(spec(2, 300.0), FS).unwrap();
        let mut seed = 12345u64;
        for k in 0..20_000 {
            seed = seed
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let noise = (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
            let u = 1e-5 * (2.0 * PI * 7.0 * k as f64 / FS).sin() + 1e-9 * noise;
            let (a, b) = (svf.step(u).x, lp.step(u));
            assert!((a - b).abs() < 1e-12 * 1e-5, "k {k}: {a} vs {b}");
        }
    }

    /// x' and x'' are the derivatives of the filtered signal: for a sine they
    /// have the amplitude and phase of s F(s) and s^2 F(s).
    #[test]
    fn state_variable_filter_derivatives_follow_a_sine() {
        let (fc, f, amp) = (300.0, 25.0, 2e-6);
        let w = 2.0 * PI * f;
        let sp = spec(2, fc);
        let mut svf = StateVariableFilter::new(fc, FS).unwrap();
        let fr = sp.response(w);
        let s = nalgebra::Complex::new(0.0, w);
        let mut max_err = [0.0f64; 3];
        for k in 0..40_000 {
            let t = k as f64 / FS;
            let st = svf.step(amp * (w * t).sin());
            if k < 10_000 {
                continue; // start-up transient
            }
            // Response to sin(wt) is Im(H e^{jwt}).
            let e = nalgebra::Complex::from_polar(amp, w * t);
            let want = [(fr * e).im, (s * fr * e).im, (s * s * fr * e).im];
            let got = [st.x, st.dx, st.ddx];
            for i in 0..3 {
                let scale = amp * w.powi(i as i32);
                max_err[i] = max_err[i].max((got[i] - want[i]).abs() / scale);
            }
        }
        for (i, e) in max_err.iter().enumerate() {
            assert!(*e < 0.005, "derivative {i}: relative error {e}");
        }
    }

    /// 1 nm RMS of white sensor noise: the double difference gives ~0.24 m/s^2
    /// RMS (DESIGN §4); the estimator's x'' is at least ten times quieter.
    #[test]
    fn state_variable_filter_tames_acceleration_noise() {
        let mut svf = StateVariableFilter::new(300.0, FS).unwrap();
        let mut seed = 99u64;
        let mut gauss = || {
            // Sum of 12 uniforms: unit-variance, near-Gaussian.
            let mut acc = -6.0;
            for _ in 0..12 {
                seed = seed
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                acc += (seed >> 11) as f64 / (1u64 << 53) as f64;
            }
            acc
        };
        let (mut sum_dd, mut sum_fd, n) = (0.0, 0.0, 100_000);
        let (mut x1, mut x2) = (0.0, 0.0);
        for k in 0..n {
            let x = 1e-9 * gauss();
            let st = svf.step(x);
            let fd = (x - 2.0 * x1 + x2) * FS * FS;
            (x2, x1) = (x1, x);
            if k > 1000 {
                sum_dd += st.ddx * st.ddx;
                sum_fd += fd * fd;
            }
        }
        let rms_dd = (sum_dd / (n - 1001) as f64).sqrt();
        let rms_fd = (sum_fd / (n - 1001) as f64).sqrt();
        assert!((rms_fd - 0.245).abs() < 0.01, "double difference {rms_fd}");
        assert!(rms_dd < rms_fd / 10.0, "filtered {rms_dd} vs {rms_fd}");
    }
}
