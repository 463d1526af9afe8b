//! The master devices this build knows, chosen at start with `--driver NAME`.
//!
//! A driver is an implementation of [`ClientDevice`] (the hardware interface
//! [`MasterDevice`] of `teleop_common::device`, plus the optional extras a
//! simulated operator can answer) and one [`MasterDriverEntry`] in
//! [`MASTER_DRIVERS`]. Adding a hardware driver is a module here and one line
//! in that table; the contract it must keep (units, rates, timing, faults,
//! what happens to its outputs when it is dropped or the process dies) is in
//! `docs/DRIVERS.md`.

pub mod sim;

use crate::hand::KeyboardTarget;
use teleop_common::config::Config;
use teleop_common::device::{find_driver, MasterDevice, UnknownDriver};

/// A master device as the master loop uses it. The extras have defaults, so
/// a hardware driver implements none of them: they are what only a
/// simulated operator can know or take, for the summary and the dashboard
/// (never for control).
pub trait ClientDevice: MasterDevice {
    /// When the (simulated) operator felt the puncture [s of device time].
    /// Optional: default `None`.
    fn puncture_felt_s(&self) -> Option<f64> {
        None
    }
    /// The (simulated) operator's task is finished. Optional: default `false`.
    fn task_done(&self) -> bool {
        false
    }
    /// The target the dashboard's keys move, when they drive this device
    /// (the simulated hand under `--keyboard`). Optional: default `None`.
    fn keyboard_target(&self) -> Option<KeyboardTarget> {
        None
    }
}

/// The boxed device the registry opens is a device (every method forwarded).
impl<T: ClientDevice + ?Sized> ClientDevice for Box<T> {
    fn puncture_felt_s(&self) -> Option<f64> {
        (**self).puncture_felt_s()
    }
    fn task_done(&self) -> bool {
        (**self).task_done()
    }
    fn keyboard_target(&self) -> Option<KeyboardTarget> {
        (**self).keyboard_target()
    }
}

/// What a device is opened with: the validated config (rates, limits; the
/// simulated world's `[world]` table) and the operator inputs of the
/// command line, which only a device with a simulated hand takes.
#[derive(Debug, Clone, Copy)]
pub struct DriverContext<'a> {
    pub cfg: &'a Config,
    /// `--script`: the points (`[time_s, angle_rad]`) the hand follows.
    pub script: Option<&'a [[f64; 2]]>,
    /// `--keyboard`: the hand follows the dashboard's keys.
    pub keyboard: bool,
}

/// Why no device was opened. All are bad input (exit status 2).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error(transparent)]
    Unknown(#[from] UnknownDriver),
    #[error("--driver {driver}: {flag} moves a simulated hand, and this device has a real one")]
    NoSimulatedHand {
        driver: &'static str,
        flag: &'static str,
    },
    #[error("master device {driver}: {message}")]
    Open {
        driver: &'static str,
        message: String,
    },
}

/// Opens a device: builds it from the context, or says why it cannot.
pub type OpenMaster = fn(&DriverContext) -> Result<Box<dyn ClientDevice>, DriverError>;

/// One line of the registry.
#[derive(Debug, Clone, Copy)]
pub struct MasterDriverEntry {
    /// The `--driver` value (and the start of what `MasterDevice::name` reports).
    pub name: &'static str,
    /// One line for the list of known devices.
    pub description: &'static str,
    /// The device simulates the operator's hand, so `--script` and
    /// `--keyboard` mean something to it; they are refused otherwise.
    pub simulated_hand: bool,
    pub open: OpenMaster,
}

impl MasterDriverEntry {
    /// Open the device, refusing operator inputs it cannot take.
    pub fn open(&self, ctx: &DriverContext) -> Result<Box<dyn ClientDevice>, DriverError> {
        if !self.simulated_hand {
            let flag = if ctx.script.is_some() {
                Some("--script")
            } else if ctx.keyboard {
                Some("--keyboard")
            } else {
                None
            };
            if let Some(flag) = flag {
                return Err(DriverError::NoSimulatedHand {
                    driver: self.name,
                    flag,
                });
            }
        }
        (self.open)(ctx)
    }
}

/// Every master device of this build. A new driver: its module above and
/// one line here.
pub const MASTER_DRIVERS: &[MasterDriverEntry] = &[sim::ENTRY];

/// The entry called `name` in [`MASTER_DRIVERS`], or an error listing the known ones.
pub fn find(name: &str) -> Result<&'static MasterDriverEntry, DriverError> {
    Ok(find_driver(MASTER_DRIVERS, "master device", name, |e| {
        (e.name, e.description)
    })?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::device::MasterSensors;

    fn ctx(cfg: &Config) -> DriverContext<'_> {
        DriverContext {
            cfg,
            script: None,
            keyboard: false,
        }
    }

    #[test]
    fn an_unknown_device_is_refused_with_the_list_of_known_ones() {
        let e = find("nosuch").unwrap_err();
        let text = e.to_string();
        assert!(text.contains("--driver nosuch"), "{text}");
        for entry in MASTER_DRIVERS {
            assert!(text.contains(entry.name), "{text}");
            assert!(text.contains(entry.description), "{text}");
        }
        assert!(matches!(e, DriverError::Unknown(_)));
    }

    #[test]
    fn names_are_unique_and_each_device_reports_its_own() {
        for (i, e) in MASTER_DRIVERS.iter().enumerate() {
            assert!(
                MASTER_DRIVERS[i + 1..].iter().all(|o| o.name != e.name),
                "{} twice",
                e.name
            );
            assert!(!e.description.is_empty() && !e.description.contains('\n'));
        }
        let cfg = Config::preset("loopback").unwrap();
        let sim = find("sim").unwrap().open(&ctx(&cfg)).unwrap();
        assert_eq!(sim.name(), "sim");
        assert!(sim.keyboard_target().is_none());
        let kb = find("sim")
            .unwrap()
            .open(&DriverContext {
                keyboard: true,
                ..ctx(&cfg)
            })
            .unwrap();
        assert_eq!(kb.name(), "sim+keyboard");
        assert!(kb.keyboard_target().is_some());
    }

    /// A device with a real hand: no extras, no operator inputs.
    struct Bare;
    impl MasterDevice for Bare {
        fn name(&self) -> &str {
            "bare"
        }
        fn read(&mut self, _t_s: f64) -> MasterSensors {
            MasterSensors::default()
        }
        fn write_torque(&mut self, torque_nm: f64, _dt_s: f64) -> f64 {
            torque_nm
        }
    }
    impl ClientDevice for Bare {}

    fn open_bare(_: &DriverContext) -> Result<Box<dyn ClientDevice>, DriverError> {
        Ok(Box::new(Bare))
    }

    #[test]
    fn a_device_with_a_real_hand_refuses_script_and_keyboard() {
        const BARE: MasterDriverEntry = MasterDriverEntry {
            name: "bare",
            description: "a device without a simulated hand",
            simulated_hand: false,
            open: open_bare,
        };
        let cfg = Config::preset("loopback").unwrap();
        let d = BARE.open(&ctx(&cfg)).unwrap();
        // The extras' defaults.
        assert_eq!(d.puncture_felt_s(), None);
        assert!(!d.task_done() && d.keyboard_target().is_none());
        let points = [[0.0, 0.0], [1.0, 0.5]];
        let e = BARE
            .open(&DriverContext {
                script: Some(&points),
                ..ctx(&cfg)
            })
            .err()
            .unwrap();
        assert!(e.to_string().contains("--script"), "{e}");
        let e = BARE
            .open(&DriverContext {
                keyboard: true,
                ..ctx(&cfg)
            })
            .err()
            .unwrap();
        assert!(e.to_string().contains("--keyboard"), "{e}");
    }
}
