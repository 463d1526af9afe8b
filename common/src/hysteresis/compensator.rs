//! Inverse-PI feedforward for the slave controller (DESIGN §4: v = Hx^{-1}(uF/ks)).
//!
//! The forward model is the one source of truth for "what the stage has
//! seen": `invert` runs the analytic inverse, `applied` steps the forward model
//! with the voltage that really reached the amplifier and rebuilds the
//! inverse's state from it (z'_i = S_i z_i + sum_{j>i} w_j z_j, DESIGN §3).
//! Unsaturated, that reproduces the inverse's own state to rounding;
//! saturated, it puts the inverse where the stage is rather than where the
//! command wanted it.

use super::error::HysteresisError;
use super::pi::{PiInverse, PiModel};
use super::Compensator;

/// Stateful inverse-PI compensator. Call `invert` then `applied` once per
/// control sample; both are O(number of operators) and allocation-free.
#[derive(Debug, Clone)]
pub struct PiCompensator {
    forward: PiModel,
    inverse: PiInverse,
}

impl PiCompensator {
    /// From a forward model: reset it, apply `initial_voltage_v` (the stage
    /// at rest at that voltage), build the inverse from that state.
    pub fn new(mut forward: PiModel, initial_voltage_v: f64) -> Result<Self, HysteresisError> {
        if !initial_voltage_v.is_finite() {
            return Err(HysteresisError::invalid(
                "initial_voltage_v",
                format!("is {initial_voltage_v} (must be finite)"),
            ));
        }
        forward.reset();
        forward.step(initial_voltage_v);
        Self::from_state(forward)
    }

    /// From a forward model in whatever state it is (mid-history).
    pub fn from_state(forward: PiModel) -> Result<Self, HysteresisError> {
        let inverse = forward.inverse()?;
        Ok(PiCompensator { forward, inverse })
    }

    /// Forget the history: reset, apply `voltage_v` (stage at rest there),
    /// rebuild the inverse. Allocation-free; a non-finite voltage is ignored.
    pub fn reset_to(&mut self, voltage_v: f64) {
        if !voltage_v.is_finite() {
            return;
        }
        self.forward.reset();
        self.forward.step(voltage_v);
        self.forward.sync_inverse(&mut self.inverse);
    }

    /// Quasi-static displacement [m] the model predicts for the voltages
    /// applied so far.
    pub fn predicted_displacement_m(&self) -> f64 {
        self.forward.displacement_m()
    }

    /// Last voltage passed to `applied` (or the initial voltage) [V].
    pub fn applied_voltage_v(&self) -> f64 {
        self.forward.state()[0] + self.forward.input_offset_v()
    }

    pub fn forward(&self) -> &PiModel {
        &self.forward
    }

    pub fn inverse(&self) -> &PiInverse {
        &self.inverse
    }
}

impl Compensator for PiCompensator {
    /// Non-finite targets return the last voltage and change nothing.
    #[inline]
    fn invert(&mut self, target_m: f64) -> f64 {
        self.inverse.step(target_m)
    }

    /// Non-finite voltages are ignored.
    #[inline]
    fn applied(&mut self, voltage_v: f64) {
        if !voltage_v.is_finite() {
            return;
        }
        self.forward.step(voltage_v);
        self.forward.sync_inverse(&mut self.inverse);
    }

    fn predicted_displacement_m(&self) -> Option<f64> {
        Some(self.forward.displacement_m())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hysteresis::pi::PiOperator;

    fn model() -> PiModel {
        let g = PiOperator::new(
            &[0.0, 1.0, 2.0, 3.0, 4.0],
            &[2e-6, 1.5e-6, 1e-6, 0.5e-6, 0.3e-6],
        )
        .unwrap();
        PiModel::new(5.0, 5e-5, g, None).unwrap()
    }

    #[test]
    fn unsaturated_invert_then_applied_tracks_target() {
        let mut c = PiCompensator::new(model(), 0.0).unwrap();
        let mut stage = model();
        stage.reset();
        stage.step(0.0);
        for k in 0..2000 {
            let target = 5e-5 + 2e-5 * (k as f64 * 0.01).sin();
            let v = c.invert(target);
            c.applied(v);
            let x = stage.step(v);
            assert!((x - target).abs() < 1e-12 * 1e-4, "k {k}: {x} vs {target}");
            assert!((c.predicted_displacement_m() - target).abs() < 1e-12 * 1e-4);
        }
    }

    #[test]
    fn saturated_sample_keeps_inverse_in_step_with_stage() {
        // The stage is clamped to 0..10 V; targets beyond the reachable range
        // saturate. After returning in range, a compensator told the applied
        // voltage must again hit the target exactly; one left unaware is off.
        let mut told = PiCompensator::new(model(), 0.0).unwrap();
        let mut untold = told.clone();
        let mut stage_told = model();
        let mut stage_untold = model();
        for s in [&mut stage_told, &mut stage_untold] {
            s.reset();
            s.step(0.0);
        }
        // Far beyond the reachable range (about 5e-5 +- 2.5e-5 m), then a ramp
        // back to mid-range.
        let mut targets: Vec<f64> = (0..2500)
            .map(|k| 5e-5 + 9e-5 * (k as f64 * 0.004).sin())
            .collect();
        let last = targets[2499];
        targets.extend((1..=500).map(|k| last + (5.5e-5 - last) * k as f64 / 500.0));
        let mut saturated = 0;
        let (mut x, mut xu, mut v_last) = (0.0, 0.0, 0.0);
        for &t in &targets {
            let v = told.invert(t);
            let v_sat = v.clamp(0.0, 10.0);
            saturated += usize::from(v_sat != v);
            told.applied(v_sat);
            x = stage_told.step(v_sat);
            v_last = v;
            let vu = untold.invert(t).clamp(0.0, 10.0);
            xu = stage_untold.step(vu);
        }
        assert!(saturated > 100, "{saturated}");
        assert!(
            v_last > 0.0 && v_last < 10.0,
            "final command saturated: {v_last}"
        );
        let t = 5.5e-5;
        assert!((x - t).abs() < 1e-15, "told: {x:e} vs {t:e}");
        assert!(
            (xu - t).abs() > 1e-7,
            "untold should be off: {xu:e} vs {t:e}"
        );
    }

    #[test]
    fn non_finite_is_held() {
        let mut c = PiCompensator::new(model(), 3.0).unwrap();
        let v = c.invert(6e-5);
        c.applied(v);
        assert_eq!(c.invert(f64::NAN), v);
        c.applied(f64::NAN);
        assert_eq!(c.applied_voltage_v(), v);
        assert!(PiCompensator::new(model(), f64::NAN).is_err());
        // reset_to gives the same state as a fresh compensator.
        let fresh = PiCompensator::new(model(), 7.0).unwrap();
        c.reset_to(7.0);
        assert_eq!(c.inverse().state(), fresh.inverse().state());
        assert_eq!(c.applied_voltage_v(), 7.0);
    }
}
