//! Kuhnen's modified PI: a static superposition of dead-zone operators after
//! Gamma, which bends the loop so asymmetric (piezo-typical) loops fit, and
//! its analytic inverse, which is again a dead-zone superposition (DESIGN §3,
//! the "modified" PI of the paper's ref. 15).
//!
//! With s = x - input_centre and thresholds d_k (signed, d = 0 is the linear
//! part):
//!
//!   S[x] = output_centre + g_0 s + sum_{d_k > 0} g_k max(s - d_k, 0)
//!                               + sum_{d_k < 0} g_k min(s - d_k, 0)
//!
//! On each side the slope past the k-th threshold (counted outward from the
//! centre) is the partial sum G_k = g_0 + g_1 + ... + g_k; S is strictly
//! increasing, hence invertible, iff every G_k > 0 on both sides. The inverse
//! uses the same formulas as the PI inverse, side by side:
//!   g'_0 = 1/g_0,  g'_k = -g_k / (G_k G_{k-1}),
//!   d'_k = sum_{j<=k} g_j (d_k - d_j)    (d_0 = 0; d'_k = S(d_k) - output_centre)
//! and the two centres swap.

use super::error::{check_finite, check_increasing, check_scalar, HysteresisError};

/// Most dead zones per side a model may have.
pub const MAX_DEAD_ZONES_PER_SIDE: usize = 32;

/// A static, monotone, piecewise-linear map built from dead-zone operators.
/// Units: input and output in metres (it sits between Gamma and the output).
#[derive(Debug, Clone, PartialEq)]
pub struct DeadZones {
    input_centre_m: f64,
    output_centre_m: f64,
    linear_weight: f64,
    /// Thresholds above the centre, ascending, with their weights.
    upper: Vec<(f64, f64)>,
    /// Thresholds below the centre, descending (nearest the centre first).
    lower: Vec<(f64, f64)>,
}

impl DeadZones {
    /// `thresholds_m`: signed, strictly increasing, none zero, relative to
    /// `input_centre_m`; `weights` [dimensionless] one per threshold;
    /// `linear_weight` = g_0. Any finite weights are accepted here (the map
    /// is then merely not invertible); [`DeadZones::inverse`] checks that.
    pub fn new(
        input_centre_m: f64,
        output_centre_m: f64,
        linear_weight: f64,
        thresholds_m: &[f64],
        weights: &[f64],
    ) -> Result<Self, HysteresisError> {
        Self::new_named(
            "dead_zones",
            input_centre_m,
            output_centre_m,
            linear_weight,
            thresholds_m,
            weights,
        )
    }

    /// As `new`, with errors naming fields under `prefix` (the model file's
    /// table name).
    pub(crate) fn new_named(
        prefix: &str,
        input_centre_m: f64,
        output_centre_m: f64,
        linear_weight: f64,
        thresholds_m: &[f64],
        weights: &[f64],
    ) -> Result<Self, HysteresisError> {
        let f_thr = format!("{prefix}.thresholds_m");
        let f_w = format!("{prefix}.weights");
        check_scalar(&format!("{prefix}.centre_m"), input_centre_m)?;
        check_scalar(&format!("{prefix}.output_centre_m"), output_centre_m)?;
        check_scalar(&format!("{prefix}.linear_weight"), linear_weight)?;
        if thresholds_m.len() != weights.len() {
            return Err(HysteresisError::invalid(
                &f_w,
                format!(
                    "has {} elements but {f_thr} has {}",
                    weights.len(),
                    thresholds_m.len()
                ),
            ));
        }
        check_finite(&f_thr, thresholds_m)?;
        check_finite(&f_w, weights)?;
        check_increasing(&f_thr, thresholds_m)?;
        if let Some(i) = thresholds_m.iter().position(|&d| d == 0.0) {
            return Err(HysteresisError::invalid(
                &f_thr,
                format!("element {i} is 0 (the linear part is linear_weight)"),
            ));
        }
        let mut upper = Vec::new();
        let mut lower = Vec::new();
        for (&d, &g) in thresholds_m.iter().zip(weights) {
            if d > 0.0 {
                upper.push((d, g));
            } else {
                lower.push((d, g));
            }
        }
        lower.reverse();
        if upper.len() > MAX_DEAD_ZONES_PER_SIDE || lower.len() > MAX_DEAD_ZONES_PER_SIDE {
            return Err(HysteresisError::invalid(
                &f_thr,
                format!("at most {MAX_DEAD_ZONES_PER_SIDE} per side of the centre"),
            ));
        }
        Ok(DeadZones {
            input_centre_m,
            output_centre_m,
            linear_weight,
            upper,
            lower,
        })
    }

    /// The identity map (plain PI).
    pub fn identity() -> Self {
        DeadZones {
            input_centre_m: 0.0,
            output_centre_m: 0.0,
            linear_weight: 1.0,
            upper: Vec::new(),
            lower: Vec::new(),
        }
    }

    /// S[x] (module doc). Allocation-free; the loops stop at the first
    /// threshold not passed.
    #[inline]
    pub fn map(&self, x_m: f64) -> f64 {
        let s = x_m - self.input_centre_m;
        let mut y = self.output_centre_m + self.linear_weight * s;
        for &(d, g) in &self.upper {
            if s <= d {
                break;
            }
            y += g * (s - d);
        }
        for &(d, g) in &self.lower {
            if s >= d {
                break;
            }
            y += g * (s - d);
        }
        y
    }

    /// The slopes G_k outward from the centre, checked > 0 on both sides;
    /// `Err` names the first that is not.
    pub fn check_invertible(&self, field: &str) -> Result<(), HysteresisError> {
        let g0 = self.linear_weight;
        if g0.is_nan() || g0 <= 0.0 {
            return Err(HysteresisError::NotInvertible {
                field: format!("{field} (linear_weight)"),
                index: 0,
                value: g0,
            });
        }
        for (side, list) in [("above", &self.upper), ("below", &self.lower)] {
            let mut s = g0;
            for (k, &(_, g)) in list.iter().enumerate() {
                s += g;
                if s.is_nan() || s <= 0.0 {
                    return Err(HysteresisError::NotInvertible {
                        field: format!("{field} ({side} the centre)"),
                        index: k + 1,
                        value: s,
                    });
                }
            }
        }
        Ok(())
    }

    /// The analytic inverse (module doc), valid iff every slope G_k > 0.
    pub fn inverse(&self) -> Result<DeadZones, HysteresisError> {
        self.check_invertible("dead-zone weights")?;
        let g0 = self.linear_weight;
        let invert_side = |side: &[(f64, f64)]| -> Vec<(f64, f64)> {
            let mut out = Vec::with_capacity(side.len());
            let mut s_prev = g0;
            for k in 0..side.len() {
                let (d_k, g_k) = side[k];
                let s_k = s_prev + g_k;
                // d'_k = g_0 (d_k - 0) + sum_{1<=j<=k} g_j (d_k - d_j)
                let mut d_inv = g0 * d_k;
                for &(d_j, g_j) in &side[..k] {
                    d_inv += g_j * (d_k - d_j);
                }
                out.push((d_inv, -g_k / (s_k * s_prev)));
                s_prev = s_k;
            }
            out
        };
        let inv = DeadZones {
            input_centre_m: self.output_centre_m,
            output_centre_m: self.input_centre_m,
            linear_weight: 1.0 / g0,
            upper: invert_side(&self.upper),
            lower: invert_side(&self.lower),
        };
        // Rounding could only break the ordering for thresholds ~1e-16 apart.
        let thr = inv.thresholds_m();
        check_increasing("inverse dead-zone thresholds", &thr)?;
        Ok(inv)
    }

    /// Thresholds relative to the input centre, signed, ascending.
    pub fn thresholds_m(&self) -> Vec<f64> {
        self.lower
            .iter()
            .rev()
            .chain(&self.upper)
            .map(|&(d, _)| d)
            .collect()
    }

    /// Weights in the order of [`DeadZones::thresholds_m`].
    pub fn weights(&self) -> Vec<f64> {
        self.lower
            .iter()
            .rev()
            .chain(&self.upper)
            .map(|&(_, g)| g)
            .collect()
    }

    pub fn linear_weight(&self) -> f64 {
        self.linear_weight
    }

    pub fn input_centre_m(&self) -> f64 {
        self.input_centre_m
    }

    pub fn output_centre_m(&self) -> f64 {
        self.output_centre_m
    }

    /// Number of dead-zone operators (both sides).
    pub fn len(&self) -> usize {
        self.upper.len() + self.lower.len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn example() -> DeadZones {
        DeadZones::new(
            1e-6,
            2e-6,
            0.8,
            &[-3e-5, -1e-5, 1e-5, 2e-5, 4e-5],
            &[0.3, -0.2, 0.4, -0.5, 0.25],
        )
        .unwrap()
    }

    #[test]
    fn inverse_undoes_map_across_all_segments() {
        let s = example();
        let inv = s.inverse().unwrap();
        let mut worst: f64 = 0.0;
        for k in 0..=2000 {
            let x = -8e-5 + 1.6e-4 * k as f64 / 2000.0;
            let y = s.map(x);
            worst = worst.max((inv.map(y) - x).abs());
        }
        assert!(worst < 1e-12 * 8e-5, "worst {worst:e}");
    }

    #[test]
    fn map_is_piecewise_linear_with_partial_sum_slopes() {
        let s = example();
        let slope = |x: f64| (s.map(x + 1e-9) - s.map(x - 1e-9)) / 2e-9;
        // Just above the centre: g0; past +1e-5: g0 + 0.4; past +2e-5: g0 - 0.1.
        assert!((slope(1e-6 + 5e-6) - 0.8).abs() < 1e-6);
        assert!((slope(1e-6 + 1.5e-5) - 1.2).abs() < 1e-6);
        assert!((slope(1e-6 + 3e-5) - 0.7).abs() < 1e-6);
        // Below: past -1e-5 the slope is g0 - 0.2, past -3e-5 it is g0 + 0.1.
        assert!((slope(1e-6 - 2e-5) - 0.6).abs() < 1e-6);
        assert!((slope(1e-6 - 5e-5) - 0.9).abs() < 1e-6);
        assert!((s.map(1e-6) - 2e-6).abs() < 1e-20);
    }

    #[test]
    fn refuses_non_positive_slope() {
        let s = DeadZones::new(0.0, 0.0, 0.5, &[1e-5, 2e-5], &[-0.2, -0.3]).unwrap();
        match s.inverse() {
            Err(HysteresisError::NotInvertible { index, value, .. }) => {
                assert_eq!(index, 2);
                assert!(value <= 0.0);
            }
            other => panic!("expected NotInvertible, got {other:?}"),
        }
        let neg = DeadZones::new(0.0, 0.0, -0.5, &[], &[]).unwrap();
        assert!(neg.inverse().is_err());
    }

    #[test]
    fn refuses_malformed_thresholds() {
        let e = DeadZones::new(0.0, 0.0, 1.0, &[1e-5, 0.0], &[0.1, 0.1]).unwrap_err();
        assert!(e.to_string().contains("dead_zones.thresholds_m"), "{e}");
        let e = DeadZones::new(0.0, 0.0, 1.0, &[2e-5, 1e-5], &[0.1, 0.1]).unwrap_err();
        assert!(e.to_string().contains("strictly increasing"), "{e}");
        let e = DeadZones::new(0.0, 0.0, 1.0, &[1e-5], &[0.1, 0.1]).unwrap_err();
        assert!(e.to_string().contains("dead_zones.weights"), "{e}");
    }
}
