//! Hardware interfaces, kept apart from the controllers (as ros2_control keeps
//! hardware interfaces apart from controllers). A simulated device is just
//! another implementation; the server and the client only see these traits,
//! and pick an implementation by name at start (`--driver NAME`, from the
//! registries in `server/src/drivers/` and `client/src/drivers/`).
//!
//! A loop cycle is: `read` the sensors, run the controller's `step`, `write`
//! the command. `write` also tells the device how long the command will be
//! held (`dt_s`), which a simulated device uses to integrate its physics and a
//! real one may ignore.
//!
//! The contract every implementation keeps (in full, with the reasons, in
//! `docs/DRIVERS.md`):
//! - SI units, as the field names say (`_m`, `_n`, `_v`, `_rad`, `_nm`);
//! - `read` then one `write` per loop tick, at `slave.rate_hz` /
//!   `master.rate_hz`; `dt_s` is the nominal period, even after a late tick;
//! - both return within a bounded time well inside one period, never block
//!   and never allocate: they run on the loop thread (SCHED_FIFO with
//!   `--rt-priority`), which waits on nothing;
//! - a reading that failed is reported as NaN in the affected field (the
//!   site refuses the sample, counts it, and holds); there is no other fault
//!   path;
//! - after a panic in the loop, `safe_stop_step` runs every period until it
//!   says the output is safe (the default ramps the voltage to 0 V at the
//!   slew limit, or writes 0 N m);
//! - dropping the driver leaves its outputs in a safe state (0 V, 0 N m);
//!   since Drop does not run on `kill -9`, hardware also needs a watchdog or
//!   enable line that does the same when the process dies.

/// What the slave site measures each sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageSensors {
    /// Stage position from the strain-gauge sensor [m].
    pub position_m: f64,
    /// Needle/cell force from the load cell, positive when the cell pushes
    /// back against the needle [N] (Fe).
    pub force_n: f64,
}

/// The piezo nano-stage with its amplifier and load cell.
pub trait StageDriver: Send {
    /// The driver's name, as reported in status and summaries ("sim",
    /// "pi-e501", ...).
    fn name(&self) -> &str;
    /// Sample the sensors at loop time `t_s` [s, monotonic]. A sensor that
    /// could not be read is NaN: never a stale or made-up value.
    fn read(&mut self, t_s: f64) -> StageSensors;
    /// Apply the amplifier input voltage for the next `dt_s` seconds. The
    /// caller has already bounded it; a driver clamps again to its own
    /// hardware range and returns the voltage actually applied [V].
    fn write_voltage(&mut self, voltage_v: f64, dt_s: f64) -> f64;
    /// Travel of the stage [m], for limits and for % of travel figures.
    fn travel_m(&self) -> f64;
    /// One period of the safe stop after the loop failed (a panic in a
    /// tick): the controller's state is not trusted, so the output goes to
    /// its safe state open loop. `last_voltage_v` is the voltage last
    /// applied; returns the voltage applied now and whether the output is
    /// safe. The default ramps to 0 V at `slew_v_per_s` through
    /// [`StageDriver::write_voltage`]; a driver with an amplifier enable
    /// line should drop it once there (docs/DRIVERS.md).
    fn safe_stop_step(&mut self, last_voltage_v: f64, slew_v_per_s: f64, dt_s: f64) -> (f64, bool) {
        let v = if last_voltage_v.is_finite() {
            let step = slew_v_per_s * dt_s;
            last_voltage_v - last_voltage_v.clamp(-step, step)
        } else {
            0.0
        };
        let applied = self.write_voltage(v, dt_s);
        (applied, v == 0.0)
    }
}

/// What the master site measures each sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MasterSensors {
    /// Handle angle from the encoder [rad].
    pub angle_rad: f64,
    /// Operator force on the handle from its load cell [N] (Fh), acting at
    /// the lever arm Lm.
    pub operator_force_n: f64,
}

/// The motorised handle (1-DOF DC servo with encoder and load cell).
pub trait MasterDevice: Send {
    /// The device's name, as reported in status and summaries.
    fn name(&self) -> &str;
    /// Sample the sensors at loop time `t_s` [s, monotonic]. A sensor that
    /// could not be read is NaN: never a stale or made-up value.
    fn read(&mut self, t_s: f64) -> MasterSensors;
    /// Apply the motor torque for the next `dt_s` seconds; returns the torque
    /// actually applied after the device's own limit [N m].
    fn write_torque(&mut self, torque_nm: f64, dt_s: f64) -> f64;
    /// Feed the force felt by the operator (kf * Fe as received) to a
    /// simulated operator, so the hand can react to it. Real devices ignore
    /// it: a real hand feels the motor.
    fn reflected_force_hint(&mut self, _force_n: f64) {}
    /// The safe stop after the loop failed (a panic in a tick): an
    /// unpowered motor. Returns whether the output is safe; the default
    /// writes 0 N m once.
    fn safe_stop_step(&mut self, dt_s: f64) -> bool {
        self.write_torque(0.0, dt_s);
        true
    }
}

// A boxed driver is a driver: the loops stay generic (`SlaveLoop<D>`,
// `MasterLoop<D>`) and the binaries run them on the `Box<dyn ..>` their
// registry opened. Every method is forwarded, the defaulted one included.
impl<T: StageDriver + ?Sized> StageDriver for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn read(&mut self, t_s: f64) -> StageSensors {
        (**self).read(t_s)
    }
    fn write_voltage(&mut self, voltage_v: f64, dt_s: f64) -> f64 {
        (**self).write_voltage(voltage_v, dt_s)
    }
    fn travel_m(&self) -> f64 {
        (**self).travel_m()
    }
    fn safe_stop_step(&mut self, last_voltage_v: f64, slew_v_per_s: f64, dt_s: f64) -> (f64, bool) {
        (**self).safe_stop_step(last_voltage_v, slew_v_per_s, dt_s)
    }
}

impl<T: MasterDevice + ?Sized> MasterDevice for Box<T> {
    fn name(&self) -> &str {
        (**self).name()
    }
    fn read(&mut self, t_s: f64) -> MasterSensors {
        (**self).read(t_s)
    }
    fn write_torque(&mut self, torque_nm: f64, dt_s: f64) -> f64 {
        (**self).write_torque(torque_nm, dt_s)
    }
    fn reflected_force_hint(&mut self, force_n: f64) {
        (**self).reflected_force_hint(force_n)
    }
    fn safe_stop_step(&mut self, dt_s: f64) -> bool {
        (**self).safe_stop_step(dt_s)
    }
}

/// `--driver NAME` named no line of a driver registry (`server/src/drivers/`,
/// `client/src/drivers/`); `known` lists the lines, one a driver.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--driver {name}: unknown {kind}; this build knows:\n{known}")]
pub struct UnknownDriver {
    /// What the registry holds: "stage driver", "master device".
    pub kind: &'static str,
    pub name: String,
    pub known: String,
}

/// The line called `name` in a registry of `kind`s, found by the
/// `(name, description)` that `label` reads from a line; or the error that
/// lists every line as `  NAME  DESCRIPTION`, names aligned.
pub fn find_driver<'t, E>(
    table: &'t [E],
    kind: &'static str,
    name: &str,
    label: impl Fn(&E) -> (&'static str, &'static str),
) -> Result<&'t E, UnknownDriver> {
    if let Some(e) = table.iter().find(|e| label(e).0 == name) {
        return Ok(e);
    }
    let width = table.iter().map(|e| label(e).0.len()).max().unwrap_or(0);
    let known = table
        .iter()
        .map(|e| {
            let (n, d) = label(e);
            format!("  {n:width$}  {d}")
        })
        .collect::<Vec<_>>()
        .join("\n");
    Err(UnknownDriver {
        kind,
        name: name.to_string(),
        known,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Remembers what it was given.
    #[derive(Default)]
    struct Probe {
        hint_n: f64,
        dt_s: f64,
    }

    impl MasterDevice for Probe {
        fn name(&self) -> &str {
            "probe"
        }
        fn read(&mut self, t_s: f64) -> MasterSensors {
            MasterSensors {
                angle_rad: t_s,
                operator_force_n: self.hint_n,
            }
        }
        fn write_torque(&mut self, torque_nm: f64, dt_s: f64) -> f64 {
            self.dt_s = dt_s;
            torque_nm.clamp(-1.0, 1.0)
        }
        fn reflected_force_hint(&mut self, force_n: f64) {
            self.hint_n = force_n;
        }
    }

    impl StageDriver for Probe {
        fn name(&self) -> &str {
            "probe"
        }
        fn read(&mut self, t_s: f64) -> StageSensors {
            StageSensors {
                position_m: t_s,
                force_n: self.dt_s,
            }
        }
        fn write_voltage(&mut self, voltage_v: f64, dt_s: f64) -> f64 {
            self.dt_s = dt_s;
            voltage_v.clamp(0.0, 10.0)
        }
        fn travel_m(&self) -> f64 {
            1e-4
        }
    }

    #[test]
    fn a_boxed_device_forwards_every_call_the_hint_included() {
        let mut m: Box<dyn MasterDevice> = Box::new(Probe::default());
        assert_eq!(m.name(), "probe");
        assert_eq!(m.write_torque(5.0, 1e-4), 1.0);
        // The defaulted method reaches the device, not the default.
        m.reflected_force_hint(0.25);
        let s = m.read(2.0);
        assert_eq!((s.angle_rad, s.operator_force_n), (2.0, 0.25));

        let mut d: Box<dyn StageDriver> = Box::new(Probe::default());
        assert_eq!(StageDriver::name(&d), "probe");
        assert_eq!(d.write_voltage(12.0, 5e-5), 10.0);
        assert_eq!(d.travel_m(), 1e-4);
        let s = StageDriver::read(&mut d, 3.0);
        assert_eq!((s.position_m, s.force_n), (3.0, 5e-5));
    }

    #[test]
    fn a_registry_finds_by_name_and_lists_what_it_knows() {
        let table = [("sim", "simulated"), ("pi-e517", "a real stage")];
        let label = |e: &(&'static str, &'static str)| *e;
        let found = find_driver(&table, "stage driver", "pi-e517", label).unwrap();
        assert_eq!(found.1, "a real stage");
        let e = find_driver(&table, "stage driver", "nosuch", label).unwrap_err();
        assert_eq!(e.known, "  sim      simulated\n  pi-e517  a real stage");
        assert_eq!(
            e.to_string(),
            format!(
                "--driver nosuch: unknown stage driver; this build knows:\n{}",
                e.known
            )
        );
        let none: [(&'static str, &'static str); 0] = [];
        assert!(find_driver(&none, "x", "sim", label)
            .unwrap_err()
            .known
            .is_empty());
    }
}
