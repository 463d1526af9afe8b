//! The stage drivers this build knows, chosen at start with `--driver NAME`.
//!
//! A driver is an implementation of [`ServerStage`] (the hardware interface
//! [`StageDriver`] of `teleop_common::device`, plus the optional extras a
//! simulated stage can answer) and one [`StageDriverEntry`] in
//! [`STAGE_DRIVERS`]. Adding a hardware driver is a module here and one line
//! in that table; the contract it must keep (units, rates, timing, faults,
//! what happens to its outputs when it is dropped or the process dies) is in
//! `docs/DRIVERS.md`.

pub mod sim;

use crate::model::ModelOrigin;
use teleop_common::config::Config;
use teleop_common::device::{find_driver, StageDriver, UnknownDriver};
use teleop_common::hysteresis::HysteresisModel;

/// A stage driver as the slave loop uses it. The extras have defaults, so a
/// hardware driver implements none of them: they are what only a simulated
/// stage can know, for the records and the summary (never for control).
pub trait ServerStage: StageDriver {
    /// True needle position [m], when known (the simulated stage knows it;
    /// hardware only has its sensor). Optional: default `None`.
    fn true_position_m(&self) -> Option<f64> {
        None
    }
    /// Whether the cell's membrane has broken, when known (simulated cell
    /// only). Optional: default `None`.
    fn punctured(&self) -> Option<bool> {
        None
    }
}

/// The boxed driver the registry opens is a driver (every method forwarded).
impl<T: ServerStage + ?Sized> ServerStage for Box<T> {
    fn true_position_m(&self) -> Option<f64> {
        (**self).true_position_m()
    }
    fn punctured(&self) -> Option<bool> {
        (**self).punctured()
    }
}

/// What a driver is opened with: the validated config (rates, travel,
/// amplifier range; the simulated world's `[world]` table).
#[derive(Debug, Clone, Copy)]
pub struct DriverContext<'a> {
    pub cfg: &'a Config,
}

/// Why no driver was opened. Both are bad input (exit status 2).
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum DriverError {
    #[error(transparent)]
    Unknown(#[from] UnknownDriver),
    #[error("stage driver {driver}: {message}")]
    Open {
        driver: &'static str,
        message: String,
    },
}

/// Opens a driver: builds it from the context, or says why it cannot.
pub type OpenStage = fn(&DriverContext) -> Result<Box<dyn ServerStage>, DriverError>;

/// Identifies the hysteresis model of the driver's stage at start, when no
/// `--model` file is given.
pub type IdentifyStage = fn(&DriverContext) -> Result<(HysteresisModel, ModelOrigin), DriverError>;

/// One line of the registry.
#[derive(Debug, Clone, Copy)]
pub struct StageDriverEntry {
    /// The `--driver` value (and what `StageDriver::name` should report).
    pub name: &'static str,
    /// One line for the list of known drivers.
    pub description: &'static str,
    pub open: OpenStage,
    /// Identification of the stage at start; `None`: the driver needs a
    /// `--model` file (from `teleop-sim identify` on a recorded sweep).
    pub identify: Option<IdentifyStage>,
}

/// Every stage driver of this build. A new driver: its module above and
/// one line here.
pub const STAGE_DRIVERS: &[StageDriverEntry] = &[sim::ENTRY];

/// The entry called `name` in [`STAGE_DRIVERS`], or an error listing the known ones.
pub fn find(name: &str) -> Result<&'static StageDriverEntry, DriverError> {
    Ok(find_driver(STAGE_DRIVERS, "stage driver", name, |e| {
        (e.name, e.description)
    })?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::device::StageSensors;

    #[test]
    fn an_unknown_driver_is_refused_with_the_list_of_known_ones() {
        let e = find("nosuch").unwrap_err();
        let text = e.to_string();
        assert!(text.contains("--driver nosuch"), "{text}");
        for entry in STAGE_DRIVERS {
            assert!(text.contains(entry.name), "{text}");
            assert!(text.contains(entry.description), "{text}");
        }
        assert!(matches!(e, DriverError::Unknown(_)));
    }

    #[test]
    fn names_are_unique_and_each_driver_reports_its_own() {
        for (i, e) in STAGE_DRIVERS.iter().enumerate() {
            assert!(
                STAGE_DRIVERS[i + 1..].iter().all(|o| o.name != e.name),
                "{} twice",
                e.name
            );
            assert!(!e.description.is_empty() && !e.description.contains('\n'));
        }
        let cfg = Config::preset("loopback").unwrap();
        let ctx = DriverContext { cfg: &cfg };
        let sim = find("sim").unwrap();
        let stage = (sim.open)(&ctx).unwrap();
        assert_eq!(stage.name(), "sim");
        assert!(sim.identify.is_some());
    }

    /// A driver that knows no truth: the extras' defaults.
    struct Bare;
    impl StageDriver for Bare {
        fn name(&self) -> &str {
            "bare"
        }
        fn read(&mut self, _t_s: f64) -> StageSensors {
            StageSensors::default()
        }
        fn write_voltage(&mut self, voltage_v: f64, _dt_s: f64) -> f64 {
            voltage_v
        }
        fn travel_m(&self) -> f64 {
            1e-4
        }
    }
    impl ServerStage for Bare {}

    #[test]
    fn the_extras_are_optional_and_a_box_forwards_them() {
        let bare: Box<dyn ServerStage> = Box::new(Bare);
        assert_eq!(bare.true_position_m(), None);
        assert_eq!(bare.punctured(), None);
        let cfg = Config::preset("loopback").unwrap();
        let sim = (find("sim").unwrap().open)(&DriverContext { cfg: &cfg }).unwrap();
        // The boxed sim stage answers with its truth, not the defaults.
        assert_eq!(sim.punctured(), Some(false));
        assert!(sim.true_position_m().is_some());
    }
}
