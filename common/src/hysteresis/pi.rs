//! The play operator, the Prandtl-Ishlinskii operator Gamma and its analytic
//! inverse (DESIGN §3; the paper states no formula for them and cites
//! Kuhnen, its ref. 15), and the voltage -> displacement model
//! built on them (input offset, Gamma, optional dead zones, output offset).

use super::error::{check_finite, check_increasing, check_scalar, HysteresisError};
use super::modified::DeadZones;

/// Most play operators a model may have.
pub const MAX_OPERATORS: usize = 64;

/// One play (backlash) operator step, DESIGN §3:
/// z(k) = max(u(k) - r, min(u(k) + r, z(k-1))).
/// Written as two selects so it compiles to branchless min/max: the branches
/// would be unpredictable on noisy inputs.
#[inline(always)]
pub fn play(z_prev: f64, u: f64, r: f64) -> f64 {
    let hi = u + r;
    let lo = u - r;
    let t = if z_prev > hi { hi } else { z_prev };
    if t < lo {
        lo
    } else {
        t
    }
}

/// Gamma[u] = sum_i w_i z_i with thresholds 0 = r_0 < r_1 < ... < r_n
/// (DESIGN §3). The same type holds a forward operator (u in V, output in m,
/// weights in m/V) and its inverse (input in m, output in V, weights V/m,
/// thresholds in m).
#[derive(Debug, Clone, PartialEq)]
pub struct PiOperator {
    thresholds: Vec<f64>,
    weights: Vec<f64>,
    /// S_i = w_0 + ... + w_i, kept for the per-step inverse-state rebuild.
    partial_sums: Vec<f64>,
    state: Vec<f64>,
    output: f64,
}

impl PiOperator {
    /// Thresholds must start at exactly 0 and increase strictly; one finite
    /// weight per threshold; 1..=MAX_OPERATORS operators. Any finite weights
    /// are accepted (the forward operator exists); invertibility is checked
    /// by [`PiOperator::inverse`]. State starts at 0.
    pub fn new(thresholds: &[f64], weights: &[f64]) -> Result<Self, HysteresisError> {
        Self::new_named("thresholds", "weights", thresholds, weights)
    }

    pub(crate) fn new_named(
        f_thr: &str,
        f_w: &str,
        thresholds: &[f64],
        weights: &[f64],
    ) -> Result<Self, HysteresisError> {
        let n = thresholds.len();
        if n == 0 || n > MAX_OPERATORS {
            return Err(HysteresisError::invalid(
                f_thr,
                format!("has {n} elements (need 1..={MAX_OPERATORS})"),
            ));
        }
        if weights.len() != n {
            return Err(HysteresisError::invalid(
                f_w,
                format!("has {} elements but {f_thr} has {n}", weights.len()),
            ));
        }
        check_finite(f_thr, thresholds)?;
        check_finite(f_w, weights)?;
        if thresholds[0] != 0.0 {
            return Err(HysteresisError::invalid(
                f_thr,
                format!("element 0 is {:e} (must be exactly 0)", thresholds[0]),
            ));
        }
        check_increasing(f_thr, thresholds)?;
        let mut partial_sums = Vec::with_capacity(n);
        let mut s = 0.0;
        for &w in weights {
            s += w;
            partial_sums.push(s);
        }
        Ok(PiOperator {
            thresholds: thresholds.to_vec(),
            weights: weights.to_vec(),
            partial_sums,
            state: vec![0.0; n],
            output: 0.0,
        })
    }

    /// Number of play operators (including r_0 = 0).
    pub fn len(&self) -> usize {
        self.thresholds.len()
    }

    /// Never true: construction needs at least one operator.
    pub fn is_empty(&self) -> bool {
        self.thresholds.is_empty()
    }

    pub fn thresholds(&self) -> &[f64] {
        &self.thresholds
    }

    pub fn weights(&self) -> &[f64] {
        &self.weights
    }

    /// S_i = w_0 + ... + w_i.
    pub fn partial_sums(&self) -> &[f64] {
        &self.partial_sums
    }

    /// Play outputs z_i after the last step (z_0 is the last input).
    pub fn state(&self) -> &[f64] {
        &self.state
    }

    /// Output for the current state.
    pub fn output(&self) -> f64 {
        self.output
    }

    /// All plays at 0: the state after a slowly decaying oscillation about
    /// input 0 (the "virgin" state).
    pub fn reset(&mut self) {
        self.state.iter_mut().for_each(|z| *z = 0.0);
        self.output = 0.0;
    }

    /// Set the play outputs, e.g. to start mid-history. The state must be one
    /// a history can produce: |z_i - z_{i-1}| <= r_i - r_{i-1} (checked with
    /// a relative tolerance of 1e-9); z_0 is the last input.
    pub fn set_state(&mut self, state: &[f64]) -> Result<(), HysteresisError> {
        if state.len() != self.len() {
            return Err(HysteresisError::invalid(
                "state",
                format!("has {} elements, operator has {}", state.len(), self.len()),
            ));
        }
        check_finite("state", state)?;
        let scale =
            state.iter().fold(0.0f64, |m, z| m.max(z.abs())) + self.thresholds[self.len() - 1];
        for i in 1..state.len() {
            let gap = self.thresholds[i] - self.thresholds[i - 1];
            if (state[i] - state[i - 1]).abs() > gap + 1e-9 * scale {
                return Err(HysteresisError::invalid(
                    "state",
                    format!(
                        "|z_{i} - z_{}| = {:e} exceeds r_{i} - r_{} = {gap:e}: no history gives this state",
                        i - 1,
                        (state[i] - state[i - 1]).abs(),
                        i - 1
                    ),
                ));
            }
        }
        self.state.copy_from_slice(state);
        self.refresh_output();
        Ok(())
    }

    pub(crate) fn refresh_output(&mut self) {
        self.output = self
            .state
            .iter()
            .zip(&self.weights)
            .map(|(z, w)| z * w)
            .sum();
    }

    /// One sample (DESIGN §3 play and sum). A non-finite input leaves the state untouched
    /// and returns the last output. Allocation-free.
    #[inline]
    pub fn step(&mut self, u: f64) -> f64 {
        if !u.is_finite() {
            return self.output;
        }
        // Four accumulators break the add-latency chain of the sum; chunks
        // of four (not indices) so that no bound is checked per play.
        let mut acc = [0.0f64; 4];
        let mut z = self.state.chunks_exact_mut(4);
        let mut r = self.thresholds.chunks_exact(4);
        let mut w = self.weights.chunks_exact(4);
        for ((z, r), w) in (&mut z).zip(&mut r).zip(&mut w) {
            for l in 0..4 {
                let zn = play(z[l], u, r[l]);
                z[l] = zn;
                acc[l] += w[l] * zn;
            }
        }
        for ((z, &r), &w) in z
            .into_remainder()
            .iter_mut()
            .zip(r.remainder())
            .zip(w.remainder())
        {
            let zn = play(*z, u, r);
            *z = zn;
            acc[0] += w * zn;
        }
        let y = (acc[0] + acc[1]) + (acc[2] + acc[3]);
        self.output = y;
        y
    }

    /// First i with S_i <= 0, if any.
    fn first_non_positive_partial_sum(&self) -> Option<(usize, f64)> {
        self.partial_sums
            .iter()
            .enumerate()
            .find(|(_, &s)| s.is_nan() || s <= 0.0)
            .map(|(i, &s)| (i, s))
    }

    /// Every S_i > 0, or an error naming the first that is not, under `field`.
    pub fn check_invertible(&self, field: &str) -> Result<(), HysteresisError> {
        match self.first_non_positive_partial_sum() {
            Some((index, value)) => Err(HysteresisError::NotInvertible {
                field: field.to_string(),
                index,
                value,
            }),
            None => Ok(()),
        }
    }

    /// The analytic inverse (DESIGN §3), a PI operator again, with its
    /// state taken from this operator's current state, so it can start
    /// mid-history:
    ///   w'_0 = 1/w_0,  w'_i = -w_i / (S_i S_{i-1}),
    ///   r'_i = sum_{j<=i} w_j (r_i - r_j),
    ///   z'_i = S_i z_i + sum_{j>i} w_j z_j.
    /// Valid iff every S_i > 0. The map is an involution: the inverse of the
    /// inverse is this operator again (to rounding).
    pub fn inverse(&self) -> Result<PiOperator, HysteresisError> {
        self.check_invertible("weights")?;
        let n = self.len();
        let (r, w, s) = (&self.thresholds, &self.weights, &self.partial_sums);
        let mut w_inv = Vec::with_capacity(n);
        let mut r_inv = Vec::with_capacity(n);
        for i in 0..n {
            w_inv.push(if i == 0 {
                1.0 / w[0]
            } else {
                -w[i] / (s[i] * s[i - 1])
            });
            r_inv.push((0..=i).map(|j| w[j] * (r[i] - r[j])).sum::<f64>());
        }
        let mut inv =
            PiOperator::new_named("inverse thresholds", "inverse weights", &r_inv, &w_inv)?;
        self.write_inverse_state(&mut inv);
        Ok(inv)
    }

    /// z'_i = S_i z_i + sum_{j>i} w_j z_j into `inv`, which must be this
    /// operator's inverse (same length). The inverse's output sum_i w'_i z'_i
    /// then equals z_0, this operator's last input, and is set to it.
    /// O(n), allocation-free.
    #[inline]
    pub(crate) fn write_inverse_state(&self, inv: &mut PiOperator) {
        debug_assert_eq!(inv.len(), self.len());
        let n = self.len();
        let (z, s, w) = (
            &self.state[..n],
            &self.partial_sums[..n],
            &self.weights[..n],
        );
        let zi = &mut inv.state[..n];
        let mut tail = 0.0;
        for i in (0..n).rev() {
            zi[i] = s[i] * z[i] + tail;
            tail += w[i] * z[i];
        }
        inv.output = z[0];
    }

    /// The converse of [`PiOperator::write_inverse_state`]: this operator's
    /// plays from its inverse's `inv_state`, z_i = (z'_i - sum_{j>i} w_j z_j)
    /// / S_i, and its output sum_i w_i z_i. O(n), allocation-free.
    #[inline]
    pub(crate) fn read_inverse_state(&mut self, inv_state: &[f64]) {
        debug_assert_eq!(inv_state.len(), self.len());
        let n = self.len();
        let mut tail = 0.0;
        for i in (0..n).rev() {
            let zi = (inv_state[i] - tail) / self.partial_sums[i];
            self.state[i] = zi;
            tail += self.weights[i] * zi;
        }
        self.output = tail;
    }

    /// The output sum_i w_i z_i this operator would have with its inverse
    /// in state `inv_state` ([`PiOperator::read_inverse_state`] without
    /// writing).
    #[inline]
    pub(crate) fn output_for_inverse_state(&self, inv_state: &[f64]) -> f64 {
        let mut tail = 0.0;
        for i in (0..self.len()).rev() {
            tail += self.weights[i] * (inv_state[i] - tail) / self.partial_sums[i];
        }
        tail
    }
}

/// The quasi-static hysteresis Hx of eq. 4 (ks Hx(v) = H_F(v)): amplifier input voltage [V] to
/// displacement [m]. displacement = output_offset + S[Gamma[v - input_offset]],
/// S the dead zones of the modified PI (identity for a plain PI).
///
/// The input offset centres a one-sided voltage range: with 0..U and plays
/// starting at 0, a play with r >= U/2 would never leave its first loading
/// (DESIGN §3 pitfall).
#[derive(Debug, Clone, PartialEq)]
pub struct PiModel {
    input_offset_v: f64,
    output_offset_m: f64,
    gamma: PiOperator,
    dead_zones: Option<DeadZones>,
    output_m: f64,
}

impl PiModel {
    /// `gamma`: thresholds [V], weights [m/V]; `dead_zones`: None for a plain
    /// PI. The state is reset (all plays 0, i.e. input = input_offset_v).
    pub fn new(
        input_offset_v: f64,
        output_offset_m: f64,
        gamma: PiOperator,
        dead_zones: Option<DeadZones>,
    ) -> Result<Self, HysteresisError> {
        check_scalar("input_offset_v", input_offset_v)?;
        check_scalar("output_offset_m", output_offset_m)?;
        let mut m = PiModel {
            input_offset_v,
            output_offset_m,
            gamma,
            dead_zones,
            output_m: 0.0,
        };
        m.reset();
        Ok(m)
    }

    /// One sample: the displacement [m] for amplifier voltage `voltage_v`.
    /// A non-finite voltage leaves the state untouched and returns the last
    /// displacement. Allocation-free.
    #[inline]
    pub fn step(&mut self, voltage_v: f64) -> f64 {
        if !voltage_v.is_finite() {
            return self.output_m;
        }
        let x = self.gamma.step(voltage_v - self.input_offset_v);
        self.output_m = self.finish(x);
        self.output_m
    }

    /// The displacement [m] for a Gamma output `gamma_m` [m]: dead zones
    /// and output offset, (3.5) after Gamma.
    pub(crate) fn output_for_gamma(&self, gamma_m: f64) -> f64 {
        self.finish(gamma_m)
    }

    #[inline]
    fn finish(&self, x_m: f64) -> f64 {
        self.output_offset_m
            + match &self.dead_zones {
                Some(dz) => dz.map(x_m),
                None => x_m,
            }
    }

    /// All plays at 0 (input at `input_offset_v` after a decaying oscillation).
    pub fn reset(&mut self) {
        self.gamma.reset();
        self.output_m = self.finish(0.0);
    }

    /// Play outputs [V] (z_0 = last centred input).
    pub fn state(&self) -> &[f64] {
        self.gamma.state()
    }

    /// Set the play outputs [V]; see [`PiOperator::set_state`].
    pub fn set_state(&mut self, state: &[f64]) -> Result<(), HysteresisError> {
        self.gamma.set_state(state)?;
        self.output_m = self.finish(self.gamma.output());
        Ok(())
    }

    /// Displacement [m] for the current state.
    pub fn displacement_m(&self) -> f64 {
        self.output_m
    }

    pub fn input_offset_v(&self) -> f64 {
        self.input_offset_v
    }

    pub fn output_offset_m(&self) -> f64 {
        self.output_offset_m
    }

    pub fn gamma(&self) -> &PiOperator {
        &self.gamma
    }

    pub fn dead_zones(&self) -> Option<&DeadZones> {
        self.dead_zones.as_ref()
    }

    /// The analytic inverse, starting from this model's current state.
    /// Errors if a partial sum of the PI weights or a dead-zone slope is not
    /// positive.
    pub fn inverse(&self) -> Result<PiInverse, HysteresisError> {
        let gamma_inv = self.gamma.inverse()?;
        let dead_zones_inv = match &self.dead_zones {
            Some(dz) => Some(dz.inverse()?),
            None => None,
        };
        Ok(PiInverse {
            input_offset_v: self.input_offset_v,
            output_offset_m: self.output_offset_m,
            voltage_v: gamma_inv.output() + self.input_offset_v,
            gamma_inv,
            dead_zones_inv,
        })
    }

    /// Bring `inv` (built by [`PiModel::inverse`] from this model) to this
    /// model's current state. O(n), allocation-free.
    #[inline]
    pub(crate) fn sync_inverse(&self, inv: &mut PiInverse) {
        self.gamma.write_inverse_state(&mut inv.gamma_inv);
        inv.voltage_v = inv.gamma_inv.output() + inv.input_offset_v;
    }

    /// The converse of [`PiModel::sync_inverse`]: this model to the state
    /// its inverse has when its plays are `inv_state` ([`PiInverse::state`]).
    /// O(n), allocation-free.
    #[inline]
    pub(crate) fn sync_from_inverse(&mut self, inv_state: &[f64]) {
        self.gamma.read_inverse_state(inv_state);
        self.output_m = self.finish(self.gamma.output);
    }

    /// The displacement [m] this model would give with its inverse's plays
    /// at `inv_state`.
    #[inline]
    pub(crate) fn displacement_for_inverse_m(&self, inv_state: &[f64]) -> f64 {
        self.finish(self.gamma.output_for_inverse_state(inv_state))
    }
}

/// The inverse hysteresis Hx^{-1}: wanted displacement [m] to voltage [V],
/// v = input_offset + Gamma'[S'[x - output_offset]] with Gamma', S' the
/// analytic inverses of the forward model's parts. Stateful.
#[derive(Debug, Clone, PartialEq)]
pub struct PiInverse {
    input_offset_v: f64,
    output_offset_m: f64,
    gamma_inv: PiOperator,
    dead_zones_inv: Option<DeadZones>,
    voltage_v: f64,
}

impl PiInverse {
    /// One sample: the voltage [V] that gives displacement `target_m` [m].
    /// A non-finite target leaves the state untouched and returns the last
    /// voltage. Allocation-free.
    #[inline]
    pub fn step(&mut self, target_m: f64) -> f64 {
        if !target_m.is_finite() {
            return self.voltage_v;
        }
        let y = target_m - self.output_offset_m;
        let x = match &self.dead_zones_inv {
            Some(dz) => dz.map(y),
            None => y,
        };
        self.voltage_v = self.gamma_inv.step(x) + self.input_offset_v;
        self.voltage_v
    }

    /// Voltage [V] for the current state.
    pub fn voltage_v(&self) -> f64 {
        self.voltage_v
    }

    /// The inverse's play outputs [m].
    pub fn state(&self) -> &[f64] {
        self.gamma_inv.state()
    }

    /// Set the inverse's play outputs [m]; see [`PiOperator::set_state`].
    pub fn set_state(&mut self, state: &[f64]) -> Result<(), HysteresisError> {
        self.gamma_inv.set_state(state)?;
        self.voltage_v = self.gamma_inv.output() + self.input_offset_v;
        Ok(())
    }

    /// The inverse PI operator Gamma' (thresholds [m], weights [V/m]).
    pub fn gamma_inv(&self) -> &PiOperator {
        &self.gamma_inv
    }

    /// The forward model again (the inverse formulas are an involution),
    /// starting from this inverse's current state.
    pub fn forward(&self) -> Result<PiModel, HysteresisError> {
        let gamma = self.gamma_inv.inverse()?;
        let dead_zones = match &self.dead_zones_inv {
            Some(dz) => Some(dz.inverse()?),
            None => None,
        };
        let mut m = PiModel {
            input_offset_v: self.input_offset_v,
            output_offset_m: self.output_offset_m,
            gamma,
            dead_zones,
            output_m: 0.0,
        };
        m.output_m = m.finish(m.gamma.output());
        Ok(m)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn play_follows_backlash_rule() {
        // Inside the band the output holds; outside it is dragged along.
        assert_eq!(play(0.0, 0.5, 1.0), 0.0);
        assert_eq!(play(0.0, 2.0, 1.0), 1.0);
        assert_eq!(play(0.0, -3.0, 1.0), -2.0);
        assert_eq!(play(0.7, 0.7, 0.0), 0.7);
    }

    #[test]
    fn refuses_non_positive_partial_sum() {
        // S = 1.0, 0.5, -0.1: the third partial sum is negative.
        let g = PiOperator::new(&[0.0, 1.0, 2.0], &[1.0, -0.5, -0.6]).unwrap();
        match g.inverse() {
            Err(HysteresisError::NotInvertible { index, value, .. }) => {
                assert_eq!(index, 2);
                assert!((value + 0.1).abs() < 1e-12);
            }
            other => panic!("expected NotInvertible, got {other:?}"),
        }
        // Zero is refused too: the inverse slope would be infinite.
        let g = PiOperator::new(&[0.0, 1.0], &[1.0, -1.0]).unwrap();
        assert!(g.inverse().is_err());
        // Negative weights with positive partial sums are fine.
        let g = PiOperator::new(&[0.0, 1.0, 2.0], &[1.0, -0.5, -0.4]).unwrap();
        assert!(g.inverse().is_ok());
    }

    #[test]
    fn refuses_malformed_operator() {
        assert!(PiOperator::new(&[0.1, 1.0], &[1.0, 1.0]).is_err());
        assert!(PiOperator::new(&[0.0, 1.0, 1.0], &[1.0, 1.0, 1.0]).is_err());
        assert!(PiOperator::new(&[0.0, 1.0], &[1.0]).is_err());
        assert!(PiOperator::new(&[0.0, f64::NAN], &[1.0, 1.0]).is_err());
        assert!(PiOperator::new(&[], &[]).is_err());
    }

    #[test]
    fn inverse_parameters_match_formulas() {
        let g = PiOperator::new(&[0.0, 1.0, 3.0], &[2.0, 1.0, -0.5]).unwrap();
        let inv = g.inverse().unwrap();
        // S = 2, 3, 2.5
        let w = inv.weights();
        assert!((w[0] - 0.5).abs() < 1e-15);
        assert!((w[1] + 1.0 / 6.0).abs() < 1e-15);
        assert!((w[2] - 0.5 / 7.5).abs() < 1e-15);
        let r = inv.thresholds();
        assert_eq!(r[0], 0.0);
        assert!((r[1] - 2.0).abs() < 1e-15); // 2*(1-0)
        assert!((r[2] - 8.0).abs() < 1e-15); // 2*3 + 1*2
                                             // Partial sums of the inverse are 1/S_i.
        let s = inv.partial_sums();
        assert!((s[1] - 1.0 / 3.0).abs() < 1e-15);
        assert!((s[2] - 1.0 / 2.5).abs() < 1e-15);
    }

    #[test]
    fn set_state_refuses_unreachable_state() {
        let mut g = PiOperator::new(&[0.0, 1.0, 2.0], &[1.0, 0.5, 0.5]).unwrap();
        assert!(g.set_state(&[0.0, 0.9, 1.8]).is_ok());
        assert!((g.output() - (0.45 + 0.9)).abs() < 1e-15);
        let e = g.set_state(&[0.0, 1.5, 1.5]).unwrap_err();
        assert!(e.to_string().contains("state"), "{e}");
        assert!(g.set_state(&[0.0, 0.0]).is_err());
    }

    #[test]
    fn non_finite_input_holds_state() {
        let g = PiOperator::new(&[0.0, 1.0], &[1.0, 0.5]).unwrap();
        let mut m = PiModel::new(5.0, 1e-5, g, None).unwrap();
        let y = m.step(8.0);
        assert_eq!(m.step(f64::NAN), y);
        assert_eq!(m.step(f64::INFINITY), y);
        assert_eq!(m.step(8.0), y);
        let mut inv = m.inverse().unwrap();
        let v = inv.step(2e-5);
        assert!(v.is_finite());
        assert_eq!(inv.step(f64::NAN), v);
    }
}
