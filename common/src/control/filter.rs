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
