//! Operator inputs: who moves the (simulated) handle.
//!
//! Input drivers are kept apart from the controllers (as ros2_control keeps
//! hardware interfaces apart from controllers): they only decide where the
//! simulated hand *intends* the handle to be. The hand model of teleop-sim
//! (a spring-damper at the lever, DESIGN §6) then pulls the motor toward
//! that intent, the master's impedance controller runs unchanged, and the
//! force reflected from the slave pushes the handle away from the intent.
//!
//! - [`Hand::Sim`]: the simulated hand follows its task (`world.operator.task`,
//!   or a `--script` file);
//! - [`Hand::Keyboard`]: the simulated hand follows a target angle the user
//!   moves with the keys of the dashboard. No force is felt by the user: the
//!   reflected force is shown on the dashboard only.

use crate::drivers::ClientDevice;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use teleop_common::device::{MasterDevice, MasterSensors};
use teleop_world::{Intent, SimMaster};

/// Largest |target angle| the keys can set [rad]: pi rad of handle is the
/// 100 um travel (kp = 1e-4/pi m/rad), so this is the whole travel.
pub const MAX_TARGET_RAD: f64 = std::f64::consts::PI;
/// Small key step (arrows, +/-) [rad]: 1.6 um of stage.
pub const SMALL_STEP_RAD: f64 = 0.05;
/// Large key step (PageUp/PageDown) [rad]: 9.5 um of stage.
pub const LARGE_STEP_RAD: f64 = 0.3;
/// Speed at which the intent moves toward a new target [rad/s]: the
/// injection task's approach speed, 19 um/s of stage, so a key press is a
/// ramp, not a force step.
pub const TARGET_SPEED_RAD_S: f64 = 0.6;

/// The target angle shared between the dashboard (writer) and the loop
/// thread (reader): one atomic, never a lock.
#[derive(Debug, Clone)]
pub struct KeyboardTarget {
    bits: Arc<AtomicU64>,
    start_rad: f64,
}

impl KeyboardTarget {
    /// A target at the handle's start angle [rad].
    pub fn new(start_rad: f64) -> Self {
        Self {
            bits: Arc::new(AtomicU64::new(start_rad.to_bits())),
            start_rad,
        }
    }

    /// The target [rad].
    pub fn get(&self) -> f64 {
        f64::from_bits(self.bits.load(Ordering::Relaxed))
    }

    /// Set the target, clamped to +-[`MAX_TARGET_RAD`]; non-finite values
    /// are ignored. Returns the target now in force.
    pub fn set(&self, target_rad: f64) -> f64 {
        if target_rad.is_finite() {
            let t = target_rad.clamp(-MAX_TARGET_RAD, MAX_TARGET_RAD);
            self.bits.store(t.to_bits(), Ordering::Relaxed);
        }
        self.get()
    }

    /// Move the target by `delta_rad`.
    pub fn nudge(&self, delta_rad: f64) -> f64 {
        self.set(self.get() + delta_rad)
    }

    /// Back to the start angle.
    pub fn reset(&self) -> f64 {
        self.set(self.start_rad)
    }
}

/// The simulated handle driven by the keyboard target: every tick the
/// hand's intent moves toward the target at [`TARGET_SPEED_RAD_S`].
#[derive(Debug)]
pub struct KeyboardHand {
    inner: SimMaster,
    target: KeyboardTarget,
    intent_rad: f64,
}

impl KeyboardHand {
    pub fn new(mut inner: SimMaster, target: KeyboardTarget) -> Self {
        let intent_rad = inner.truth().angle_rad;
        inner.set_external_intent(Some(Intent {
            angle_rad: intent_rad,
            velocity_rad_s: 0.0,
        }));
        Self {
            inner,
            target,
            intent_rad,
        }
    }

    pub fn sim(&self) -> &SimMaster {
        &self.inner
    }

    /// The intent for the next `dt_s`: a ramp toward the target.
    fn advance_intent(&mut self, dt_s: f64) -> Intent {
        let to_go = self.target.get() - self.intent_rad;
        let step = TARGET_SPEED_RAD_S * dt_s;
        let velocity_rad_s = if to_go.abs() <= step {
            self.intent_rad += to_go;
            0.0
        } else {
            self.intent_rad += step.copysign(to_go);
            TARGET_SPEED_RAD_S.copysign(to_go)
        };
        Intent {
            angle_rad: self.intent_rad,
            velocity_rad_s,
        }
    }
}

/// The `sim` driver's master device (`crate::drivers::sim`): the simulated
/// hand on its task, or on the keyboard target.
#[derive(Debug)]
pub enum Hand {
    Sim(Box<SimMaster>),
    Keyboard(Box<KeyboardHand>),
}

impl MasterDevice for Hand {
    fn name(&self) -> &str {
        match self {
            Hand::Sim(_) => "sim",
            Hand::Keyboard(_) => "sim+keyboard",
        }
    }

    fn read(&mut self, t_s: f64) -> MasterSensors {
        match self {
            Hand::Sim(m) => m.read(t_s),
            Hand::Keyboard(k) => k.inner.read(t_s),
        }
    }

    fn write_torque(&mut self, torque_nm: f64, dt_s: f64) -> f64 {
        match self {
            Hand::Sim(m) => m.write_torque(torque_nm, dt_s),
            Hand::Keyboard(k) => {
                if dt_s > 0.0 && dt_s.is_finite() {
                    let intent = k.advance_intent(dt_s);
                    k.inner.set_external_intent(Some(intent));
                }
                k.inner.write_torque(torque_nm, dt_s)
            }
        }
    }

    fn reflected_force_hint(&mut self, force_n: f64) {
        match self {
            Hand::Sim(m) => m.reflected_force_hint(force_n),
            Hand::Keyboard(k) => k.inner.reflected_force_hint(force_n),
        }
    }
}

impl ClientDevice for Hand {
    fn puncture_felt_s(&self) -> Option<f64> {
        match self {
            Hand::Sim(m) => m.puncture_felt_s(),
            // The keyboard user, not the simulated hand, decides.
            Hand::Keyboard(_) => None,
        }
    }
    fn task_done(&self) -> bool {
        match self {
            Hand::Sim(m) => m.task_done(),
            Hand::Keyboard(_) => false,
        }
    }
    fn keyboard_target(&self) -> Option<KeyboardTarget> {
        match self {
            Hand::Sim(_) => None,
            Hand::Keyboard(k) => Some(k.target.clone()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_world::WorldParams;

    fn sim() -> SimMaster {
        let w = WorldParams::default();
        SimMaster::new(&w.master, &w.operator, 7).unwrap()
    }

    #[test]
    fn the_target_is_clamped_and_ignores_nan() {
        let t = KeyboardTarget::new(0.0);
        assert_eq!(t.nudge(0.25), 0.25);
        assert_eq!(t.set(f64::NAN), 0.25);
        assert_eq!(t.set(10.0), MAX_TARGET_RAD);
        assert_eq!(t.set(-10.0), -MAX_TARGET_RAD);
        assert_eq!(t.reset(), 0.0);
    }

    #[test]
    fn the_hand_ramps_to_the_keyboard_target_and_the_handle_follows() {
        // Unpowered motor (torque 0): only the hand moves the handle.
        let target = KeyboardTarget::new(0.0);
        let mut hand = Hand::Keyboard(Box::new(KeyboardHand::new(sim(), target.clone())));
        target.set(0.5);
        let dt = 1e-4;
        let mut max_intent_step = 0.0f64;
        let mut last_intent = 0.0;
        for _ in 0..30_000 {
            hand.write_torque(0.0, dt);
            let Hand::Keyboard(k) = &hand else {
                unreachable!()
            };
            max_intent_step = max_intent_step.max((k.intent_rad - last_intent).abs());
            last_intent = k.intent_rad;
        }
        let Hand::Keyboard(k) = &hand else {
            unreachable!()
        };
        // A ramp at the target speed, not a step ...
        assert!(
            max_intent_step <= TARGET_SPEED_RAD_S * dt * (1.0 + 1e-9),
            "{max_intent_step}"
        );
        assert_eq!(k.intent_rad, 0.5);
        // ... and after 3 s the handle is near it (hand spring vs. the
        // motor's own damping).
        let angle = k.sim().truth().angle_rad;
        assert!((angle - 0.5).abs() < 0.05, "handle at {angle} rad");
        let s = hand.read(3.0);
        assert!((s.angle_rad - 0.5).abs() < 0.05, "encoder {}", s.angle_rad);
    }
}
