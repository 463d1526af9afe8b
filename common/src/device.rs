//! Hardware interfaces, kept apart from the controllers (as ros2_control keeps
//! hardware interfaces apart from controllers). A simulated device is just
//! another implementation; the server and the client only see these traits.
//!
//! A loop cycle is: `read` the sensors, run the controller's `step`, `write`
//! the command. `write` also tells the device how long the command will be
//! held (`dt_s`), which a simulated device uses to integrate its physics and a
//! real one may ignore.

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
    /// Human-readable name for logs ("sim", "pi-e501", ...).
    fn name(&self) -> &str;
    /// Sample the sensors at time `t_s`.
    fn read(&mut self, t_s: f64) -> StageSensors;
    /// Apply the amplifier input voltage for the next `dt_s` seconds. The
    /// caller has already bounded it; a driver clamps again to its own
    /// hardware range and returns the voltage actually applied [V].
    fn write_voltage(&mut self, voltage_v: f64, dt_s: f64) -> f64;
    /// Travel of the stage [m], for limits and for % of travel figures.
    fn travel_m(&self) -> f64;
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
    fn name(&self) -> &str;
    fn read(&mut self, t_s: f64) -> MasterSensors;
    /// Apply the motor torque for the next `dt_s` seconds; returns the torque
    /// actually applied after the device's own limit [N m].
    fn write_torque(&mut self, torque_nm: f64, dt_s: f64) -> f64;
    /// Feed the force felt by the operator (kf * Fe as received) to a
    /// simulated operator, so the hand can react to it. Real devices ignore
    /// it: a real hand feels the motor.
    fn reflected_force_hint(&mut self, _force_n: f64) {}
}
