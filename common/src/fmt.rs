//! Numbers for people: what a message, a log line or a table shows.
//!
//! `{}` of an f64 prints every digit of its shortest round trip
//! (0.40040000000000003, or 301 digits for 1e300); a person wants four
//! significant digits, and scientific notation where fixed would be long.

use std::fmt;

/// A number with `digits` significant digits: fixed notation for
/// 1e-3 <= |x| < 1e6, scientific outside, trailing zeros dropped.
#[derive(Debug, Clone, Copy)]
pub struct Sig {
    pub x: f64,
    pub digits: usize,
}

/// `x` with four significant digits (see [`Sig`]).
pub fn num(x: f64) -> Sig {
    Sig { x, digits: 4 }
}

impl fmt::Display for Sig {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let x = self.x;
        let digits = self.digits.clamp(1, 17);
        if !x.is_finite() {
            return write!(f, "{x}");
        }
        if x == 0.0 {
            return f.write_str("0");
        }
        let a = x.abs();
        if !(1e-3..1e6).contains(&a) {
            // 1.235e-5, 1e300: the mantissa without trailing zeros.
            let s = format!("{:.*e}", digits - 1, x);
            let (mantissa, exp) = s.split_once('e').unwrap_or((&s, "0"));
            return write!(f, "{}e{}", trim_zeros(mantissa), exp);
        }
        let magnitude = a.log10().floor() as i32;
        let decimals = (digits as i32 - 1 - magnitude).max(0) as usize;
        let s = format!("{:.*}", decimals, x);
        // Rounding may carry into a new digit (9.9996 -> 10.000): fine, the
        // zeros go.
        let s = trim_zeros(&s);
        f.write_str(if s == "-0" { "0" } else { s })
    }
}

fn trim_zeros(s: &str) -> &str {
    if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.')
    } else {
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn four_significant_digits_and_no_noise() {
        assert_eq!(num(0.40040000000000003).to_string(), "0.4004");
        assert_eq!(num(0.0102).to_string(), "0.0102");
        assert_eq!(num(1e300).to_string(), "1e300");
        assert_eq!(num(-1.23456e-7).to_string(), "-1.235e-7");
        assert_eq!(num(3600.0).to_string(), "3600");
        assert_eq!(num(123456.7).to_string(), "123457");
        assert_eq!(num(9.99996).to_string(), "10");
        assert_eq!(num(0.0).to_string(), "0");
        assert_eq!(num(-0.0).to_string(), "0");
        assert_eq!(num(-0.00001).to_string(), "-1e-5");
        assert_eq!(num(f64::NAN).to_string(), "NaN");
        assert_eq!(num(f64::INFINITY).to_string(), "inf");
        assert_eq!(
            Sig {
                x: 2.5e-6,
                digits: 2
            }
            .to_string(),
            "2.5e-6"
        );
    }
}
