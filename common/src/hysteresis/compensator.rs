//! Inverse-PI feedforward for the slave controller (DESIGN §4: v = Hx^{-1}(uF/ks)).
//!
//! The forward model is the one source of truth for "what the stage has
//! seen": `invert` runs the analytic inverse, `applied` steps the forward model
//! with the voltage that really reached the amplifier and rebuilds the
//! inverse's state from it (z'_i = S_i z_i + sum_{j>i} w_j z_j, DESIGN §3).
//! Unsaturated, that reproduces the inverse's own state to rounding;
//! saturated, it puts the inverse where the stage is rather than where the
//! command wanted it. So an unsaturated sample needs neither: when the
//! voltage applied is the one the inverse gave, the forward model is left
//! stale and rebuilt from the inverse's state only when it is next needed
//! (a clipped sample, a query), which halves the compensator's cost a
//! sample (docs/SIMULATION.md, Speed).

use super::error::HysteresisError;
use super::pi::{PiInverse, PiModel};
use super::Compensator;

/// Stateful inverse-PI compensator. Call `invert` then `applied` once per
/// control sample; both are O(number of operators) and allocation-free.
#[derive(Debug, Clone)]
pub struct PiCompensator {
    forward: PiModel,
    inverse: PiInverse,
    /// Where the forward model's true state is while `forward` is stale.
    stale: Stale,
    /// The inverse's plays when it last gave the applied voltage, kept when
    /// `invert` moves it on before `applied` says what the stage got.
    saved_state: Vec<f64>,
    saved_voltage_v: f64,
}

/// Whether `forward` is in step with what was applied, and if not, which
/// inverse state implies the forward's.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Stale {
    /// `forward` is in step.
    No,
    /// The inverse's present state (its voltage is the applied one).
    InverseNow,
    /// `saved_state`: `invert` has moved the inverse since.
    Saved,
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
        let saved_state = inverse.state().to_vec();
        let saved_voltage_v = inverse.voltage_v();
        Ok(PiCompensator {
            forward,
            inverse,
            stale: Stale::No,
            saved_state,
            saved_voltage_v,
        })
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
        self.stale = Stale::No;
    }

    /// Quasi-static displacement [m] the model predicts for the voltages
    /// applied so far.
    pub fn predicted_displacement_m(&self) -> f64 {
        match self.stale {
            Stale::No => self.forward.displacement_m(),
            Stale::InverseNow => self
                .forward
                .displacement_for_inverse_m(self.inverse.state()),
            Stale::Saved => self.forward.displacement_for_inverse_m(&self.saved_state),
        }
    }

    /// Last voltage passed to `applied` (or the initial voltage) [V].
    pub fn applied_voltage_v(&self) -> f64 {
        match self.stale {
            Stale::No => self.forward.state()[0] + self.forward.input_offset_v(),
            Stale::InverseNow => self.inverse.voltage_v(),
            Stale::Saved => self.saved_voltage_v,
        }
    }

    /// The forward model, in step with what was applied.
    pub fn forward(&mut self) -> &PiModel {
        self.refresh_forward();
        &self.forward
    }

    #[inline]
    fn refresh_forward(&mut self) {
        match self.stale {
            Stale::No => {}
            Stale::InverseNow => self.forward.sync_from_inverse(self.inverse.state()),
            Stale::Saved => self.forward.sync_from_inverse(&self.saved_state),
        }
        self.stale = Stale::No;
    }

    pub fn inverse(&self) -> &PiInverse {
        &self.inverse
    }
}

impl Compensator for PiCompensator {
    /// Non-finite targets return the last voltage and change nothing.
    #[inline]
    fn invert(&mut self, target_m: f64) -> f64 {
        if self.stale == Stale::InverseNow {
            self.saved_state.copy_from_slice(self.inverse.state());
            self.saved_voltage_v = self.inverse.voltage_v();
            self.stale = Stale::Saved;
        }
        self.inverse.step(target_m)
    }

    /// Non-finite voltages are ignored.
    #[inline]
    fn applied(&mut self, voltage_v: f64) {
        if !voltage_v.is_finite() {
            return;
        }
        // The voltage the inverse gave (or last applied): the inverse's
        // state already is the stage's (plays are idempotent under a
        // repeated input).
        if voltage_v == self.inverse.voltage_v() {
            self.stale = Stale::InverseNow;
            return;
        }
        self.refresh_forward();
        self.forward.step(voltage_v);
        self.forward.sync_inverse(&mut self.inverse);
    }

    fn predicted_displacement_m(&self) -> Option<f64> {
        Some(PiCompensator::predicted_displacement_m(self))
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
    fn the_stale_forward_model_is_the_one_stepped_with_what_was_applied() {
        // The forward model rebuilt from the inverse (unclipped samples)
        // must say what a model stepped with every applied voltage says,
        // across clipped and unclipped samples, queries in between and
        // repeated voltages.
        let mut c = PiCompensator::new(model(), 0.0).unwrap();
        let mut truth = model();
        truth.reset();
        truth.step(0.0);
        let mut clipped = 0;
        for k in 0..6000 {
            let target = 5e-5 + 4e-5 * (k as f64 * 0.003).sin();
            let v = c.invert(target);
            // A slew-like limit every third sample, the range always.
            let v_app = if k % 3 == 0 {
                v.clamp(0.0, 10.0)
                    .clamp(c.applied_voltage_v() - 0.05, c.applied_voltage_v() + 0.05)
            } else {
                v.clamp(0.0, 10.0)
            };
            clipped += usize::from(v_app != v);
            c.applied(v_app);
            if k % 7 == 0 {
                c.applied(v_app);
            }
            let x = truth.step(v_app);
            let va = c.applied_voltage_v();
            assert!((va - v_app).abs() < 1e-12, "k {k}: {va} vs {v_app}");
            let d = c.predicted_displacement_m();
            assert!((d - x).abs() < 1e-9 * 1e-4, "k {k}: {d:e} vs {x:e}");
            if k % 500 == 0 {
                let f = c.forward().displacement_m();
                assert!((f - x).abs() < 1e-9 * 1e-4, "k {k}: {f:e} vs {x:e}");
            }
        }
        assert!(clipped > 500 && clipped < 5000, "{clipped}");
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
