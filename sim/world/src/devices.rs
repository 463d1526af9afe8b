//! The simulated devices behind the hardware traits of
//! `teleop_common::device`: [`SimStage`] (stage truth + cell + sensors) and
//! [`SimMaster`] (motor + hand + encoder + load cell). Physics advance inside
//! `write_*` over the `dt_s` the caller holds the command; `read` returns
//! the sensor sample taken at the end of the last step (after the sensor
//! delays), so reading twice gives the same values. Noise comes from ChaCha8
//! seeded with the world seed (stage stream 0, master stream 1): the same
//! seed and the same commands give bit-identical runs.

use super::cell::{Cell, CellInputs, CellParams, CellState};
use super::master::{MasterParams, MasterSensorModel, Motor, MotorInputs};
use super::operator::{
    FeltForce, InjectionPhase, Intent, Operator, OperatorInputs, OperatorParams,
};
use super::stage::{StageParams, StagePlant, StagePlantInputs, StagePlantState, StageSensorModel};
use super::WorldError;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use teleop_common::device::{MasterDevice, MasterSensors, StageDriver, StageSensors};

const STAGE_STREAM: u64 = 0;
const MASTER_STREAM: u64 = 1;

fn rng_for(seed: u64, stream: u64) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(stream);
    rng
}

/// Everything true about the slave site, for records and plots.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageTruth {
    /// Simulated time at the end of the last step [s].
    pub t_s: f64,
    /// True needle position [m].
    pub position_m: f64,
    /// True needle velocity [m/s].
    pub velocity_m_s: f64,
    /// True Fe of the last step [N].
    pub force_n: f64,
    /// The membrane has broken.
    pub punctured: bool,
    /// Full plant state (voltages, hysteresis, creep).
    pub plant: StagePlantState,
    /// Full cell state.
    pub cell: CellState,
}

/// Simulated piezo stage with its amplifier, strain gauge, needle, load cell
/// and the cell in front of the needle.
#[derive(Debug, Clone)]
pub struct SimStage {
    plant: StagePlant,
    cell: Cell,
    sensors: StageSensorModel,
    rng: ChaCha8Rng,
    t_s: f64,
    force_n: f64,
    /// Farthest tip position any cell has been shown so far [m].
    farthest_tip_m: f64,
}

impl SimStage {
    /// Validates both parameter sets; the error names the bad key.
    pub fn new(stage: &StageParams, cell: &CellParams, seed: u64) -> Result<Self, WorldError> {
        stage.validate()?;
        cell.validate()?;
        let plant = StagePlant::new(stage);
        let sensors = StageSensorModel::new(stage, plant.state().position_m);
        Ok(Self {
            plant,
            cell: Cell::new(cell),
            sensors,
            rng: rng_for(seed, STAGE_STREAM),
            t_s: 0.0,
            force_n: 0.0,
            farthest_tip_m: f64::NEG_INFINITY,
        })
    }

    /// Put a fresh cell of `params` in front of the needle as if it had been
    /// there from the start, when that changes nothing so far: the needle
    /// never reached where the new cell's surface is, and the cell there
    /// now is as it was made. Otherwise nothing changes and this returns
    /// false. (A termination lab parks one stage and gives each case its
    /// own cell.)
    pub fn replace_unreached_cell(&mut self, params: &CellParams) -> Result<bool, WorldError> {
        params.validate()?;
        if !self.could_have_had(params) {
            return Ok(false);
        }
        self.cell = Cell::new(params);
        Ok(true)
    }

    /// Whether this stage would be where it is had a cell of `params` been
    /// there from the start ([`Self::replace_unreached_cell`]).
    pub fn could_have_had(&self, params: &CellParams) -> bool {
        // The cell pushes only at a tip beyond its surface (Cell::step).
        let unreached = !params.enabled || self.farthest_tip_m <= params.surface_position_m;
        unreached && *self.cell.state() == CellState::default() && self.force_n == 0.0
    }

    pub fn truth(&self) -> StageTruth {
        let s = self.plant.state();
        StageTruth {
            t_s: self.t_s,
            position_m: s.position_m,
            velocity_m_s: s.velocity_m_s,
            force_n: self.force_n,
            punctured: self.cell.state().punctured,
            plant: *s,
            cell: *self.cell.state(),
        }
    }

    pub fn plant(&self) -> &StagePlant {
        &self.plant
    }

    pub fn cell(&self) -> &Cell {
        &self.cell
    }

    /// Strain-gauge ADC code size [m].
    pub fn position_lsb_m(&self) -> f64 {
        self.sensors.position_lsb_m()
    }

    /// Simulated time [s].
    pub fn time_s(&self) -> f64 {
        self.t_s
    }
}

impl StageDriver for SimStage {
    fn name(&self) -> &str {
        "sim"
    }

    #[inline]
    fn read(&mut self, _t_s: f64) -> StageSensors {
        let s = self.sensors.output();
        StageSensors {
            position_m: s.position_m,
            force_n: s.force_n,
        }
    }

    #[inline]
    fn write_voltage(&mut self, voltage_v: f64, dt_s: f64) -> f64 {
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            let p = self.plant.params();
            return if voltage_v.is_nan() {
                self.plant.state().input_voltage_v
            } else {
                voltage_v.clamp(p.input_min_v, p.input_max_v)
            };
        }
        let s = *self.plant.state();
        self.farthest_tip_m = self.farthest_tip_m.max(s.position_m);
        // Fe from the state at the start of the step, held over it: the
        // cell (~100 N/m) is 3000x softer than the stage, so this is stable;
        // a wall is stiffer than the stage, and its damping pays for the
        // half-step lag (`CellParams::wall_damping_n_s_per_m`).
        let fe = self.cell.step(
            CellInputs {
                t_s: self.t_s,
                tip_position_m: s.position_m,
                tip_velocity_m_s: s.velocity_m_s,
            },
            dt_s,
        );
        let out = self.plant.step(
            StagePlantInputs {
                input_voltage_v: voltage_v,
                external_force_n: fe,
            },
            dt_s,
        );
        self.t_s += dt_s;
        self.force_n = fe;
        self.sensors.sample(out.position_m, fe, dt_s, &mut self.rng);
        out.input_voltage_v
    }

    fn travel_m(&self) -> f64 {
        self.plant.params().travel_m
    }
}

/// Everything true about the master site, for records and plots.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterTruth {
    /// Simulated time at the end of the last step [s].
    pub t_s: f64,
    /// True handle angle [rad].
    pub angle_rad: f64,
    /// True handle velocity [rad/s].
    pub velocity_rad_s: f64,
    /// Torque applied over the last step, after the limit [N m].
    pub torque_nm: f64,
    /// True force of the hand on the handle, Fh [N].
    pub hand_force_n: f64,
    /// Where the hand wants the handle.
    pub intent: Intent,
    /// Injection phase of the intent.
    pub phase: InjectionPhase,
    /// When the hand felt the puncture [s].
    pub puncture_felt_s: Option<f64>,
    /// Last `reflected_force_hint` [N].
    pub reflected_force_hint_n: f64,
}

/// Simulated motorised handle held by a simulated operator.
#[derive(Debug, Clone)]
pub struct SimMaster {
    motor: Motor,
    operator: Operator,
    sensors: MasterSensorModel,
    rng: ChaCha8Rng,
    lever_arm_m: f64,
    torque_limit_nm: f64,
    coupling: (f64, f64),
    t_s: f64,
    torque_nm: f64,
    hand_force_n: f64,
    hint_n: f64,
}

impl SimMaster {
    /// Validates both parameter sets; the error names the bad key.
    pub fn new(
        master: &MasterParams,
        operator: &OperatorParams,
        seed: u64,
    ) -> Result<Self, WorldError> {
        master.validate()?;
        operator.validate()?;
        let motor = Motor::new(master);
        let operator = Operator::new(operator, master.initial_angle_rad);
        let coupling = operator.coupling(master.lever_arm_m);
        let hand_force_n = operator.hand_force_n(
            master.lever_arm_m,
            operator.intent(),
            master.initial_angle_rad,
            0.0,
        );
        Ok(Self {
            motor,
            operator,
            sensors: MasterSensorModel::new(master),
            rng: rng_for(seed, MASTER_STREAM),
            lever_arm_m: master.lever_arm_m,
            torque_limit_nm: master.torque_limit_nm,
            coupling,
            t_s: 0.0,
            torque_nm: 0.0,
            hand_force_n,
            hint_n: 0.0,
        })
    }

    pub fn truth(&self) -> MasterTruth {
        let s = self.motor.state();
        MasterTruth {
            t_s: self.t_s,
            angle_rad: s.angle_rad,
            velocity_rad_s: s.velocity_rad_s,
            torque_nm: self.torque_nm,
            hand_force_n: self.hand_force_n,
            intent: self.operator.intent(),
            phase: self.operator.phase(),
            puncture_felt_s: self.operator.puncture_felt_time_s(),
            reflected_force_hint_n: self.hint_n,
        }
    }

    pub fn motor(&self) -> &Motor {
        &self.motor
    }

    pub fn operator(&self) -> &Operator {
        &self.operator
    }

    /// The hand pulls toward `intent` instead of its task's (an input driver
    /// such as a keyboard sets it); `None` gives the task back. See
    /// [`Operator::set_external_intent`].
    pub fn set_external_intent(&mut self, intent: Option<Intent>) {
        self.operator.set_external_intent(intent);
    }

    /// Encoder resolution [rad per count] (0 when ideal).
    pub fn encoder_resolution_rad(&self) -> f64 {
        self.sensors.resolution_rad()
    }

    /// Simulated time [s].
    pub fn time_s(&self) -> f64 {
        self.t_s
    }
}

impl MasterDevice for SimMaster {
    fn name(&self) -> &str {
        "sim"
    }

    #[inline]
    fn read(&mut self, _t_s: f64) -> MasterSensors {
        let s = self.sensors.output();
        MasterSensors {
            angle_rad: s.angle_rad,
            operator_force_n: s.operator_force_n,
        }
    }

    #[inline]
    fn write_torque(&mut self, torque_nm: f64, dt_s: f64) -> f64 {
        // NaN means "no command": a motor without a command is unpowered.
        let torque = if torque_nm.is_nan() {
            0.0
        } else {
            torque_nm.clamp(-self.torque_limit_nm, self.torque_limit_nm)
        };
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return torque;
        }
        let felt = match self.operator.params().felt_force {
            FeltForce::Handle => self.hand_force_n,
            FeltForce::Hint => self.hint_n,
        };
        let i0 = self.operator.intent();
        let i1 = self.operator.step(
            OperatorInputs {
                t_s: self.t_s,
                felt_force_n: felt,
            },
            dt_s,
        );
        // Once the hand has let go, nothing couples it to the handle.
        let (kc, bc) = if self.operator.holds_handle(self.t_s) {
            self.coupling
        } else {
            (0.0, 0.0)
        };
        let s = self.motor.step(
            MotorInputs {
                torque_nm: torque,
                coupling_stiffness_nm_per_rad: kc,
                coupling_damping_nm_s_per_rad: bc,
                target_angle_rad: 0.5 * (i0.angle_rad + i1.angle_rad),
                target_velocity_rad_s: 0.5 * (i0.velocity_rad_s + i1.velocity_rad_s),
            },
            dt_s,
        );
        self.t_s += dt_s;
        self.torque_nm = torque;
        self.hand_force_n = if self.operator.holds_handle(self.t_s) {
            self.operator
                .hand_force_n(self.lever_arm_m, i1, s.angle_rad, s.velocity_rad_s)
        } else {
            0.0
        };
        self.sensors
            .sample(s.angle_rad, self.hand_force_n, dt_s, &mut self.rng);
        torque
    }

    #[inline]
    fn reflected_force_hint(&mut self, force_n: f64) {
        if force_n.is_finite() {
            self.hint_n = force_n;
        }
    }
}
