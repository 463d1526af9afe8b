//! The slave site's sample: stage sensors and the latest master state in,
//! the amplifier voltage out, under the safety supervisor.
//!
//! - Idle: the voltage is held where it is; nothing follows the master.
//! - Engaged: SMCPE (DESIGN §4) follows xr = kp (theta + offset), where the
//!   offset, fixed at engagement, makes the reference start at the stage's
//!   position (a bumpless start whatever the handle's angle).
//! - Hold: SMCPE follows a ramp from where the stage is to the safe position
//!   at `hold_ramp_m_per_s`. The voltage stays slew-limited, so no state
//!   change is ever a voltage step.

use crate::control::smcpe::{SlaveInputs, SlaveParams, Smcpe};
use crate::control::ControlError;
use crate::device::StageSensors;
use crate::hysteresis::Compensator;
use crate::protocol::messages::{HoldCause, ServerState};
use crate::safety::{Supervisor, SupervisorInputs, SupervisorParams};

/// Slave-site parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveSiteParams {
    pub controller: SlaveParams,
    /// Where Hold takes the needle [m].
    pub hold_position_m: f64,
    /// Speed of that ramp [m/s].
    pub hold_ramp_m_per_s: f64,
    /// Limits before the first handshake certifies a delay.
    pub supervisor: SupervisorParams,
}

/// The master's state as last received (held between arrivals).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSample {
    pub theta_rad: f64,
    pub theta_dot_rad_s: f64,
    pub theta_ddot_desired_rad_s2: f64,
}

/// Everything one slave sample looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveCycleInputs {
    pub now_s: f64,
    pub sensors: StageSensors,
    /// Latest master state received, if any.
    pub master: Option<MasterSample>,
    /// When it arrived [s].
    pub last_master_rx_s: Option<f64>,
    /// The client's liveliness token is present.
    pub peer_alive: bool,
    /// Latest round-trip measurement [s].
    pub rtt_s: Option<f64>,
}

/// What one slave sample produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveCycleOutputs {
    /// Amplifier input voltage to apply [V], within range and slew.
    pub voltage_v: f64,
    /// Reference followed this sample [m].
    pub reference_m: f64,
    /// Measured position minus reference [m].
    pub error_m: f64,
    pub s_m_per_s: f64,
    pub pest_n: f64,
    pub uf_n: f64,
    pub saturated: bool,
    pub state: ServerState,
    pub cause: Option<HoldCause>,
}

pub struct SlaveSite<C: Compensator> {
    p: SlaveSiteParams,
    smcpe: Smcpe<C>,
    supervisor: Supervisor,
    /// theta offset that aligns the reference with the stage at engagement [rad].
    offset_rad: f64,
    /// Current point of the Hold ramp [m].
    hold_ref_m: f64,
    last_master: MasterSample,
    refused: u64,
}

impl<C: Compensator> SlaveSite<C> {
    pub fn new(p: SlaveSiteParams, compensator: C) -> Result<SlaveSite<C>, ControlError> {
        if !(p.hold_ramp_m_per_s.is_finite() && p.hold_ramp_m_per_s > 0.0) {
            return Err(ControlError::BadParameter {
                name: "hold_ramp_m_per_s",
                value: p.hold_ramp_m_per_s,
                why: "must be finite and > 0",
            });
        }
        Ok(SlaveSite {
            smcpe: Smcpe::new(p.controller, compensator)?,
            supervisor: Supervisor::new(p.supervisor),
            p,
            offset_rad: 0.0,
            hold_ref_m: p.hold_position_m,
            last_master: MasterSample::default(),
            refused: 0,
        })
    }

    pub fn state(&self) -> ServerState {
        self.supervisor.state()
    }
    pub fn cause(&self) -> Option<HoldCause> {
        self.supervisor.cause()
    }
    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }
    pub fn smcpe(&self) -> &Smcpe<C> {
        &self.smcpe
    }
    /// Samples whose inputs the controller refused (NaN, inf).
    pub fn refused(&self) -> u64 {
        self.refused
    }
    /// The applied voltage of the last sample [V].
    pub fn voltage_v(&self) -> f64 {
        self.smcpe.last_voltage_v()
    }

    /// A handshake was accepted: follow the master from here, with the
    /// limits it certified.
    pub fn engage(
        &mut self,
        now_s: f64,
        limits: SupervisorParams,
        sensors: &StageSensors,
        master: MasterSample,
    ) {
        let kp = self.p.controller.position_scale_m_per_rad;
        let xs = if sensors.position_m.is_finite() {
            sensors.position_m
        } else {
            self.hold_ref_m
        };
        self.offset_rad = xs / kp - master.theta_rad;
        self.last_master = master;
        let inputs = self.inputs(sensors, master, self.offset_rad);
        if self.supervisor.state() == ServerState::Idle {
            // Not running: start every filter at rest here.
            let v = self.smcpe.last_voltage_v();
            self.smcpe.reset(&inputs, v);
        } else {
            // Running (a new session after Hold, or a server's own parking
            // reference): keep what Pest has learned, or the command would
            // step toward the bare model inverse and the stage dip.
            self.smcpe.retarget(&inputs);
        }
        self.supervisor.engage(now_s, limits);
    }

    /// Hold for an outside reason (operator request, lost token, shutdown).
    pub fn hold(&mut self, now_s: f64, cause: HoldCause, sensors: &StageSensors) {
        if self.supervisor.state() == ServerState::Engaged {
            self.start_hold_ramp(sensors);
        }
        self.supervisor.hold(now_s, cause);
    }

    /// One sample.
    pub fn step(&mut self, i: &SlaveCycleInputs, dt_s: f64) -> SlaveCycleOutputs {
        if let Some(m) = i.master {
            self.last_master = m;
        }
        match self.supervisor.state() {
            ServerState::Idle => self.idle(i),
            ServerState::Engaged => {
                let inputs = self.inputs(&i.sensors, self.last_master, self.offset_rad);
                let out = self.control(&inputs, i, dt_s);
                let sup = SupervisorInputs {
                    now_s: i.now_s,
                    last_master_rx_s: i.last_master_rx_s,
                    peer_alive: i.peer_alive,
                    rtt_s: i.rtt_s,
                    force_n: i.sensors.force_n,
                    position_m: i.sensors.position_m,
                    reference_m: out.reference_m,
                };
                if self.supervisor.step(&sup) == ServerState::Hold {
                    self.start_hold_ramp(&i.sensors);
                }
                SlaveCycleOutputs {
                    state: self.supervisor.state(),
                    cause: self.supervisor.cause(),
                    ..out
                }
            }
            ServerState::Hold => {
                // The ramp toward the safe position, at a bounded speed.
                let kp = self.p.controller.position_scale_m_per_rad;
                let to_go = self.p.hold_position_m - self.hold_ref_m;
                let step = self.p.hold_ramp_m_per_s * dt_s;
                let v_ref = if to_go.abs() <= step {
                    self.hold_ref_m = self.p.hold_position_m;
                    0.0
                } else {
                    self.hold_ref_m += step.copysign(to_go);
                    self.p.hold_ramp_m_per_s.copysign(to_go)
                };
                let ramp = MasterSample {
                    theta_rad: self.hold_ref_m / kp,
                    theta_dot_rad_s: v_ref / kp,
                    theta_ddot_desired_rad_s2: 0.0,
                };
                let inputs = self.inputs(&i.sensors, ramp, 0.0);
                self.control(&inputs, i, dt_s)
            }
        }
    }

    fn inputs(&self, s: &StageSensors, m: MasterSample, offset_rad: f64) -> SlaveInputs {
        SlaveInputs {
            xs_m: s.position_m,
            fe_n: s.force_n,
            theta_rad: m.theta_rad + offset_rad,
            theta_dot_rad_s: m.theta_dot_rad_s,
            theta_ddot_desired_rad_s2: m.theta_ddot_desired_rad_s2,
        }
    }

    fn start_hold_ramp(&mut self, s: &StageSensors) {
        // From where the stage is (clamped into the allowed travel), not from
        // the reference, which may be what tripped the limit.
        let lim = self.supervisor.params();
        self.hold_ref_m = if s.position_m.is_finite() {
            s.position_m.clamp(lim.travel_min_m, lim.travel_max_m)
        } else {
            self.p.hold_position_m
        };
    }

    fn idle(&self, i: &SlaveCycleInputs) -> SlaveCycleOutputs {
        SlaveCycleOutputs {
            voltage_v: self.smcpe.last_voltage_v(),
            reference_m: i.sensors.position_m,
            error_m: 0.0,
            s_m_per_s: 0.0,
            pest_n: 0.0,
            uf_n: 0.0,
            saturated: false,
            state: ServerState::Idle,
            cause: self.supervisor.cause(),
        }
    }

    fn control(
        &mut self,
        inputs: &SlaveInputs,
        i: &SlaveCycleInputs,
        dt_s: f64,
    ) -> SlaveCycleOutputs {
        match self.smcpe.step(inputs, dt_s) {
            Ok(o) => SlaveCycleOutputs {
                voltage_v: o.voltage_v,
                reference_m: o.reference_m,
                error_m: o.error_m,
                s_m_per_s: o.s_m_per_s,
                pest_n: o.pest_n,
                uf_n: o.uf_n,
                saturated: o.saturated,
                state: self.supervisor.state(),
                cause: self.supervisor.cause(),
            },
            Err(_) => {
                // A NaN from a sensor or the wire: keep the last voltage, count
                // it, and hold (the supervisor ignores this in Hold already).
                self.refused += 1;
                if self.supervisor.state() == ServerState::Engaged {
                    self.start_hold_ramp(&i.sensors);
                    self.supervisor.hold(i.now_s, HoldCause::BadInput);
                }
                SlaveCycleOutputs {
                    voltage_v: self.smcpe.last_voltage_v(),
                    reference_m: self.hold_ref_m,
                    error_m: 0.0,
                    s_m_per_s: 0.0,
                    pest_n: 0.0,
                    uf_n: 0.0,
                    saturated: false,
                    state: self.supervisor.state(),
                    cause: self.supervisor.cause(),
                }
            }
        }
    }
}
