//! The slave site's sample: stage sensors and the latest master state in,
//! the amplifier voltage out, under the safety supervisor. One lifecycle,
//! the same for the live server and the offline runner ([`SlavePhase`]):
//!
//! - Idle: nothing drives the stage; the voltage is held where it is.
//! - Conditioning (optional, [`SlaveSite::start`]): an open-loop voltage
//!   cycle 0 -> peak -> 0 V that puts a fresh stage on its major loop; the
//!   compensator hears every voltage.
//! - Parking: SMCPE follows the site's own [`Ramp`] from where the stage
//!   rests to a park position, then holds it there in closed loop; the
//!   supervisor checks force, travel and NaN ([`ParkedLimits`]: no link, so
//!   no watchdog and no delay check). A fresh stage rests at 0 V, 0 m,
//!   below the engaged travel: engaging from there would hold at once.
//!   Ready for a session once settled ([`SlaveSite::is_ready`]).
//! - Engaged: SMCPE (DESIGN §4) follows xr = kp (theta + offset), where the
//!   offset, fixed at engagement, makes the reference start at the stage's
//!   position (a bumpless start whatever the handle's angle).
//! - Hold: SMCPE follows the ramp from where the stage is to the safe
//!   position at `hold_ramp_m_per_s`.
//! - ShuttingDown: Hold with cause Shutdown, the ramp to the safe position,
//!   settle, then the voltage to 0 V at the slew limit (open loop), bounded
//!   by `shutdown_timeout_s`; then Off.
//!
//! The voltage stays slew-limited in every phase, so no phase change is
//! ever a voltage step.

use super::ramp::{settled_since, Conditioning, Ramp};
use crate::control::passivity::{
    PassivityFigures, PassivityParams, PassivityState, PortEnergy, SlavePassivity,
};
use crate::control::smcpe::{SlaveInputs, SlaveOutputs, SlaveParams, Smcpe};
use crate::control::ControlError;
use crate::device::StageSensors;
use crate::hysteresis::Compensator;
use crate::protocol::link::{Interpolate, Playout};
use crate::protocol::messages::{HoldCause, ServerState};
use crate::safety::{ParkedLimits, RoundTrip, Supervisor, SupervisorInputs, SupervisorParams};

pub use super::ramp::{SETTLE_TIME_S, SETTLE_TOLERANCE_M};

/// Slave-site parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveSiteParams {
    pub controller: SlaveParams,
    /// Where Hold and shutdown take the needle [m].
    pub hold_position_m: f64,
    /// Speed of the ramp (parking, Hold, shutdown) [m/s].
    pub hold_ramp_m_per_s: f64,
    /// Limits before the first handshake certifies a delay.
    pub supervisor: SupervisorParams,
    /// Limits while parking.
    pub parked: ParkedLimits,
    /// Longest shutdown before the site stops driving the stage anyway [s].
    pub shutdown_timeout_s: f64,
    /// The time-domain passivity layer (DESIGN §13); None: off.
    pub passivity: Option<PassivityParams>,
}

/// The master's state as last received (held between arrivals).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSample {
    pub theta_rad: f64,
    pub theta_dot_rad_s: f64,
    pub theta_ddot_rad_s2: f64,
}

impl Interpolate for MasterSample {
    #[inline]
    fn lerp(a: MasterSample, b: MasterSample, w: f64) -> MasterSample {
        MasterSample {
            theta_rad: f64::lerp(a.theta_rad, b.theta_rad, w),
            theta_dot_rad_s: f64::lerp(a.theta_dot_rad_s, b.theta_dot_rad_s, w),
            theta_ddot_rad_s2: f64::lerp(a.theta_ddot_rad_s2, b.theta_ddot_rad_s2, w),
        }
    }
}

/// Everything one slave sample looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveCycleInputs {
    pub now_s: f64,
    pub sensors: StageSensors,
    /// Latest master state received, if any.
    pub master: Option<MasterSample>,
    /// When the master sent it, on the master's clock (its header's
    /// `sent_at_s`) [s]: what the playout (DESIGN eq. 13.16) plays it by.
    /// None: the sample is used as it is.
    pub master_sent_at_s: Option<f64>,
    /// When it arrived [s].
    pub last_master_rx_s: Option<f64>,
    /// The client's liveliness token is present.
    pub peer_alive: bool,
    /// Latest fresh round-trip measurement
    /// ([`crate::safety::RoundTripTracker`]).
    pub round_trip: Option<RoundTrip>,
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
    /// What the world sees: Idle while parking, Hold (Shutdown) while
    /// shutting down.
    pub state: ServerState,
    pub cause: Option<HoldCause>,
    /// The cell force the state message carries [N]: Fe as measured, or
    /// with the passivity layer the port force of DESIGN eq. 13.3.
    pub channel_force_n: f64,
    /// The passivity layer's drift in the reference [m] (0 when off).
    pub drift_m: f64,
}

/// Where the shutdown is.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ShutdownStage {
    /// The ramp takes the stage to the safe position; settled there since.
    ToSafePosition { settled_since_s: Option<f64> },
    /// Open loop: the voltage ramps to 0 V at the slew limit.
    VoltageToZero,
}

/// The slave's lifecycle (see the module documentation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SlavePhase {
    Idle,
    Conditioning {
        cycle: Conditioning,
        /// Samples applied so far.
        sample: u64,
        /// Then park here [m].
        park_at_m: f64,
    },
    Parking {
        settled_since_s: Option<f64>,
    },
    Engaged,
    Hold,
    ShuttingDown {
        since_s: f64,
        stage: ShutdownStage,
    },
    /// Done: the voltage is held where the shutdown left it.
    Off {
        /// The stage reached the safe position and 0 V within the bound.
        ramped_down: bool,
    },
}

/// Clone: a parked site can be copied to start several sessions from.
#[derive(Clone)]
pub struct SlaveSite<C: Compensator> {
    p: SlaveSiteParams,
    smcpe: Smcpe<C>,
    supervisor: Supervisor,
    phase: SlavePhase,
    /// theta offset that aligns the reference with the stage at engagement [rad].
    offset_rad: f64,
    /// The site's own reference (parking, Hold, shutdown).
    ramp: Ramp,
    last_master: MasterSample,
    /// The master's stream played at a constant delay (DESIGN eq. 13.16;
    /// off unless `passivity.playout_s` > 0).
    playout: Playout<MasterSample>,
    /// The voltage of the last sample [V].
    voltage_v: f64,
    refused: u64,
    passivity: Option<SlavePassivity>,
}

impl<C: Compensator> SlaveSite<C> {
    pub fn new(p: SlaveSiteParams, compensator: C) -> Result<SlaveSite<C>, ControlError> {
        let positive = |name: &'static str, value: f64| {
            if value.is_finite() && value > 0.0 {
                Ok(())
            } else {
                Err(ControlError::BadParameter {
                    name,
                    value,
                    why: "must be finite and > 0",
                })
            }
        };
        positive("hold_ramp_m_per_s", p.hold_ramp_m_per_s)?;
        positive("shutdown_timeout_s", p.shutdown_timeout_s)?;
        let smcpe = Smcpe::new(p.controller, compensator)?;
        Ok(SlaveSite {
            voltage_v: smcpe.last_voltage_v(),
            smcpe,
            supervisor: Supervisor::new(p.supervisor),
            phase: SlavePhase::Idle,
            p,
            offset_rad: 0.0,
            ramp: Ramp {
                at_m: p.hold_position_m,
                target_m: p.hold_position_m,
                speed_m_per_s: p.hold_ramp_m_per_s,
            },
            last_master: MasterSample::default(),
            playout: Playout::new(
                p.passivity.map_or(0.0, |pv| pv.playout_s),
                p.controller.sample_rate_hz,
            ),
            refused: 0,
            passivity: p.passivity.map(SlavePassivity::new).transpose()?,
        })
    }

    pub fn params(&self) -> &SlaveSiteParams {
        &self.p
    }
    pub fn phase(&self) -> SlavePhase {
        self.phase
    }
    /// The supervisor's state (Idle while parking).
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

    /// A master state taken in between samples (the loop drained several),
    /// for the playout (DESIGN eq. 13.16): `sent_at_s` on the master's
    /// clock, `received_at_s` on this site's. Ignored with the playout off
    /// (the sample's `master` is all that counts then).
    pub fn receive_master(&mut self, sent_at_s: f64, received_at_s: f64, m: MasterSample) {
        if self.playout.is_on() {
            self.playout.offer(sent_at_s, received_at_s, m);
        }
    }

    /// The voltage of the last sample [V].
    pub fn voltage_v(&self) -> f64 {
        self.voltage_v
    }
    /// The master port's energies a state message reported (DESIGN eq.
    /// 13.5); ignored with the passivity layer off.
    pub fn receive_energy(&mut self, master_port: PortEnergy) {
        if let Some(pc) = &mut self.passivity {
            pc.receive(master_port);
        }
    }
    /// The slave port's energies, for the state message (zero when off).
    pub fn port_energy(&self) -> PortEnergy {
        self.passivity
            .as_ref()
            .map_or_else(PortEnergy::default, |pc| pc.figures().own)
    }
    /// The passivity layer's figures; None when off.
    pub fn passivity(&self) -> Option<&PassivityFigures> {
        self.passivity.as_ref().map(|pc| pc.figures())
    }
    /// The layer's figures and drift as a status or summary shows them;
    /// None when off.
    pub fn passivity_state(&self) -> Option<PassivityState> {
        self.passivity.as_ref().map(|pc| PassivityState {
            figures: *pc.figures(),
            drift_m: Some(pc.drift_m()),
            drift_peak_m: Some(pc.drift_peak_m()),
            playout: self.playout.state(),
        })
    }
    /// The reference's drift now and its largest |value| [m]; None when off.
    pub fn drift_m(&self) -> Option<(f64, f64)> {
        self.passivity
            .as_ref()
            .map(|pc| (pc.drift_m(), pc.drift_peak_m()))
    }
    /// Parked at the park position and settled there for
    /// [`SETTLE_TIME_S`]: a session may engage.
    pub fn is_ready(&self, now_s: f64) -> bool {
        matches!(self.phase, SlavePhase::Parking { settled_since_s: Some(s) } if now_s - s >= SETTLE_TIME_S)
    }
    /// Shutting down or off.
    pub fn is_stopping(&self) -> bool {
        matches!(
            self.phase,
            SlavePhase::ShuttingDown { .. } | SlavePhase::Off { .. }
        )
    }

    /// Idle only (ignored otherwise): the amplifier was driven to
    /// `applied_voltage_v` by someone else. Idle then holds this voltage,
    /// engagement slews from it (bumpless), and the compensator hears it,
    /// so its history stays the stage's. Non-finite voltages are ignored.
    pub fn adopt_voltage(&mut self, sensors: &StageSensors, applied_voltage_v: f64) {
        if self.phase != SlavePhase::Idle || !applied_voltage_v.is_finite() {
            return;
        }
        self.adopt(sensors, applied_voltage_v);
    }

    fn adopt(&mut self, sensors: &StageSensors, applied_voltage_v: f64) {
        self.smcpe.compensator_mut().applied(applied_voltage_v);
        let inputs = self.inputs(sensors, self.last_master, self.offset_rad);
        self.smcpe.reset(&inputs, applied_voltage_v);
        self.voltage_v = self.smcpe.last_voltage_v();
    }

    /// Idle only: condition the stage (if `conditioning` is given), then
    /// park it at `park_at_m` from where it rests. The first sample is the
    /// next [`SlaveSite::step`]; `sensors` are the stage's now.
    pub fn start(
        &mut self,
        park_at_m: f64,
        conditioning: Option<Conditioning>,
        sensors: &StageSensors,
    ) -> Result<(), ControlError> {
        let lim = self.p.parked;
        if !(park_at_m.is_finite() && (lim.travel_min_m..=lim.travel_max_m).contains(&park_at_m)) {
            return Err(ControlError::BadParameter {
                name: "park position",
                value: park_at_m,
                why: "must be inside the parked travel",
            });
        }
        if let Some(c) = conditioning {
            if !(c.peak_v.is_finite()
                && c.duration_s.is_finite()
                && c.duration_s > 0.0
                && (self.p.controller.v_min_v..=self.p.controller.v_max_v).contains(&c.peak_v))
            {
                return Err(ControlError::BadParameter {
                    name: "conditioning",
                    value: c.peak_v,
                    why: "the peak must be inside the amplifier's range and the cycle > 0 s",
                });
            }
        }
        if self.phase != SlavePhase::Idle {
            return Ok(());
        }
        match conditioning {
            Some(cycle) => {
                self.phase = SlavePhase::Conditioning {
                    cycle,
                    sample: 0,
                    park_at_m,
                }
            }
            None => self.begin_parking(park_at_m, sensors),
        }
        Ok(())
    }

    fn begin_parking(&mut self, park_at_m: f64, sensors: &StageSensors) {
        self.supervisor.park(self.p.parked);
        let from = if sensors.position_m.is_finite() {
            let (lo, hi) = self.supervisor.travel_m();
            sensors.position_m.clamp(lo, hi)
        } else {
            park_at_m
        };
        self.ramp = Ramp {
            at_m: from,
            target_m: park_at_m,
            speed_m_per_s: self.p.hold_ramp_m_per_s,
        };
        // Not running: start every filter at rest at the stage, with the
        // voltage on the amplifier.
        self.offset_rad = 0.0;
        let inputs = self.inputs(sensors, self.ramp_sample(from, 0.0), 0.0);
        self.smcpe.reset(&inputs, self.voltage_v);
        self.phase = SlavePhase::Parking {
            settled_since_s: None,
        };
    }

    /// A handshake was accepted: follow the master from here, with the
    /// limits it certified. Ignored (returns false) while shutting down.
    pub fn engage(
        &mut self,
        now_s: f64,
        limits: SupervisorParams,
        sensors: &StageSensors,
        master: MasterSample,
    ) -> bool {
        if self.is_stopping() {
            return false;
        }
        let kp = self.p.controller.position_scale_m_per_rad;
        let xs = if sensors.position_m.is_finite() {
            sensors.position_m
        } else {
            self.ramp.at_m
        };
        self.offset_rad = xs / kp - master.theta_rad;
        self.last_master = master;
        self.playout.reset();
        if let Some(pc) = &mut self.passivity {
            pc.engage();
        }
        let inputs = self.inputs(sensors, master, self.offset_rad);
        match self.phase {
            SlavePhase::Idle | SlavePhase::Conditioning { .. } => {
                // Not running: start every filter at rest here.
                self.smcpe.reset(&inputs, self.voltage_v);
            }
            _ => {
                // Running (parking, or a new session after Hold): keep what
                // Pest has learned, or the command would step toward the
                // bare model inverse and the stage dip.
                self.smcpe.retarget(&inputs);
            }
        }
        self.supervisor.engage(now_s, limits);
        self.phase = SlavePhase::Engaged;
        true
    }

    /// Hold for an outside reason (operator request, lost token, bad
    /// input): from Engaged, or while parking.
    pub fn hold(&mut self, now_s: f64, cause: HoldCause, sensors: &StageSensors) {
        if matches!(self.phase, SlavePhase::Engaged | SlavePhase::Parking { .. }) {
            self.start_hold_ramp(sensors);
            self.supervisor.hold(now_s, cause);
            self.phase = SlavePhase::Hold;
        }
    }

    /// Stop: Hold (Shutdown), the ramp to the safe position, then the
    /// voltage to 0 V, within `shutdown_timeout_s` from now. A stage that
    /// was never driven in closed loop (Idle, conditioning) goes straight
    /// to the voltage ramp.
    pub fn shutdown(&mut self, now_s: f64, sensors: &StageSensors) {
        let stage = match self.phase {
            SlavePhase::ShuttingDown { .. } | SlavePhase::Off { .. } => return,
            SlavePhase::Idle | SlavePhase::Conditioning { .. } => ShutdownStage::VoltageToZero,
            SlavePhase::Parking { .. } | SlavePhase::Engaged | SlavePhase::Hold => {
                if self.phase != SlavePhase::Hold {
                    self.start_hold_ramp(sensors);
                }
                self.supervisor.hold(now_s, HoldCause::Shutdown);
                ShutdownStage::ToSafePosition {
                    settled_since_s: None,
                }
            }
        };
        self.ramp.target_m = self.p.hold_position_m;
        self.phase = SlavePhase::ShuttingDown {
            since_s: now_s,
            stage,
        };
    }

    /// One sample.
    pub fn step(&mut self, i: &SlaveCycleInputs, dt_s: f64) -> SlaveCycleOutputs {
        match (i.master, i.master_sent_at_s) {
            (Some(m), Some(sent_s)) => {
                let rx_s = i.last_master_rx_s.unwrap_or(i.now_s);
                self.playout.offer(sent_s, rx_s, m);
            }
            (Some(m), None) => {
                self.playout.reset();
                self.last_master = m;
            }
            (None, _) => {}
        }
        // Every sample, arrival or not: the played time goes on.
        if let Some(played) = self.playout.at(i.now_s) {
            self.last_master = played;
        }
        let out = match self.phase {
            SlavePhase::Idle | SlavePhase::Off { .. } => self.resting(i),
            SlavePhase::Conditioning {
                cycle,
                sample,
                park_at_m,
            } => {
                let n = (cycle.duration_s / dt_s).round() as u64;
                if sample > n {
                    // The cycle is done: park from here, this sample.
                    self.begin_parking(park_at_m, &i.sensors);
                    self.park_step(i, dt_s)
                } else {
                    let v = cycle.voltage_v(sample as f64 * dt_s);
                    self.adopt(&i.sensors, v);
                    self.phase = SlavePhase::Conditioning {
                        cycle,
                        sample: sample + 1,
                        park_at_m,
                    };
                    self.resting(i)
                }
            }
            SlavePhase::Parking { .. } => self.park_step(i, dt_s),
            SlavePhase::Engaged => {
                let inputs = self.inputs(&i.sensors, self.last_master, self.offset_rad);
                let out = self.control_passive(&inputs, i, dt_s);
                if self.phase == SlavePhase::Engaged && self.supervise(i, &out) == ServerState::Hold
                {
                    self.start_hold_ramp(&i.sensors);
                    self.phase = SlavePhase::Hold;
                }
                out
            }
            SlavePhase::Hold => {
                let out = self.ramp_step(i, dt_s);
                self.check_in_hold(i, &out);
                out
            }
            SlavePhase::ShuttingDown { since_s, stage } => {
                self.shutdown_step(i, dt_s, since_s, stage)
            }
        };
        let (state, cause) = self.reported();
        let (channel_force_n, drift_m) = match &self.passivity {
            Some(pc) => (pc.port_force_n(i.sensors.force_n), pc.drift_m()),
            None => (i.sensors.force_n, 0.0),
        };
        SlaveCycleOutputs {
            state,
            cause,
            channel_force_n,
            drift_m,
            ..out
        }
    }

    /// The state and cause the world sees.
    pub fn reported(&self) -> (ServerState, Option<HoldCause>) {
        match self.phase {
            SlavePhase::ShuttingDown { .. } | SlavePhase::Off { .. } => {
                (ServerState::Hold, Some(HoldCause::Shutdown))
            }
            _ => (self.supervisor.state(), self.supervisor.cause()),
        }
    }

    fn supervise(&mut self, i: &SlaveCycleInputs, out: &SlaveCycleOutputs) -> ServerState {
        self.supervisor.step(&supervisor_inputs(i, out))
    }

    /// Hold and the shutdown's ramp keep the checks (eq. 10.13): an alarm
    /// is recorded and counted; the ramp goes on.
    fn check_in_hold(&mut self, i: &SlaveCycleInputs, out: &SlaveCycleOutputs) {
        self.supervisor.check_in_hold(&supervisor_inputs(i, out));
    }

    fn park_step(&mut self, i: &SlaveCycleInputs, dt_s: f64) -> SlaveCycleOutputs {
        let out = self.ramp_step(i, dt_s);
        if !matches!(self.phase, SlavePhase::Parking { .. }) {
            return out; // refused input: held
        }
        if self.supervise(i, &out) == ServerState::Hold {
            self.start_hold_ramp(&i.sensors);
            self.phase = SlavePhase::Hold;
        } else if let SlavePhase::Parking { settled_since_s } = self.phase {
            self.phase = SlavePhase::Parking {
                settled_since_s: settled_since(
                    &self.ramp,
                    i.sensors.position_m,
                    i.now_s,
                    settled_since_s,
                ),
            };
        }
        out
    }

    fn shutdown_step(
        &mut self,
        i: &SlaveCycleInputs,
        dt_s: f64,
        since_s: f64,
        stage: ShutdownStage,
    ) -> SlaveCycleOutputs {
        let out = match stage {
            ShutdownStage::ToSafePosition { .. } => {
                let out = self.ramp_step(i, dt_s);
                self.check_in_hold(i, &out);
                out
            }
            ShutdownStage::VoltageToZero => {
                let step = self.p.controller.slew_v_per_s * dt_s;
                self.voltage_v -= self.voltage_v.clamp(-step, step);
                SlaveCycleOutputs {
                    voltage_v: self.voltage_v,
                    ..self.resting(i)
                }
            }
        };
        self.phase = if i.now_s - since_s > self.p.shutdown_timeout_s {
            SlavePhase::Off { ramped_down: false }
        } else {
            match stage {
                ShutdownStage::ToSafePosition { settled_since_s } => {
                    let s =
                        settled_since(&self.ramp, i.sensors.position_m, i.now_s, settled_since_s);
                    let stage = if s.is_some_and(|s| i.now_s - s >= SETTLE_TIME_S) {
                        ShutdownStage::VoltageToZero
                    } else {
                        ShutdownStage::ToSafePosition { settled_since_s: s }
                    };
                    SlavePhase::ShuttingDown { since_s, stage }
                }
                ShutdownStage::VoltageToZero if self.voltage_v == 0.0 => {
                    SlavePhase::Off { ramped_down: true }
                }
                ShutdownStage::VoltageToZero => SlavePhase::ShuttingDown { since_s, stage },
            }
        };
        out
    }

    /// SMCPE on the site's own ramp, at a bounded speed.
    fn ramp_step(&mut self, i: &SlaveCycleInputs, dt_s: f64) -> SlaveCycleOutputs {
        let (x, v) = self.ramp.step(dt_s);
        let inputs = self.inputs(&i.sensors, self.ramp_sample(x, v), 0.0);
        self.control(&inputs, i, dt_s)
    }

    /// A reference point of the ramp as a master sample (offset 0).
    fn ramp_sample(&self, x_m: f64, v_m_per_s: f64) -> MasterSample {
        let kp = self.p.controller.position_scale_m_per_rad;
        MasterSample {
            theta_rad: x_m / kp,
            theta_dot_rad_s: v_m_per_s / kp,
            theta_ddot_rad_s2: 0.0,
        }
    }

    fn inputs(&self, s: &StageSensors, m: MasterSample, offset_rad: f64) -> SlaveInputs {
        SlaveInputs {
            xs_m: s.position_m,
            fe_n: s.force_n,
            theta_rad: m.theta_rad + offset_rad,
            theta_dot_rad_s: m.theta_dot_rad_s,
            theta_ddot_rad_s2: m.theta_ddot_rad_s2,
        }
    }

    fn start_hold_ramp(&mut self, s: &StageSensors) {
        // From where the stage is (clamped into the allowed travel), not from
        // the reference, which may be what tripped the limit.
        let (lo, hi) = self.supervisor.travel_m();
        self.ramp = Ramp {
            at_m: if s.position_m.is_finite() {
                s.position_m.clamp(lo, hi)
            } else {
                self.p.hold_position_m
            },
            target_m: self.p.hold_position_m,
            speed_m_per_s: self.p.hold_ramp_m_per_s,
        };
    }

    /// Nothing follows anything: the voltage is held.
    fn resting(&self, i: &SlaveCycleInputs) -> SlaveCycleOutputs {
        SlaveCycleOutputs {
            voltage_v: self.voltage_v,
            reference_m: i.sensors.position_m,
            error_m: 0.0,
            s_m_per_s: 0.0,
            pest_n: 0.0,
            uf_n: 0.0,
            saturated: false,
            state: ServerState::Idle,
            cause: None,
            channel_force_n: 0.0,
            drift_m: 0.0,
        }
    }

    fn control(
        &mut self,
        inputs: &SlaveInputs,
        i: &SlaveCycleInputs,
        dt_s: f64,
    ) -> SlaveCycleOutputs {
        let stepped = self.smcpe.step(inputs, dt_s);
        self.controlled(stepped, i)
    }

    /// [`Self::control`] with the passivity layer on the reference (DESIGN
    /// eqs. 13.8-13.11), when it is on.
    fn control_passive(
        &mut self,
        inputs: &SlaveInputs,
        i: &SlaveCycleInputs,
        dt_s: f64,
    ) -> SlaveCycleOutputs {
        let Some(pc) = self.passivity.as_mut() else {
            return self.control(inputs, i, dt_s);
        };
        let force_n = pc.port_force_n(i.sensors.force_n);
        let before_m = pc.drift_m();
        let stepped = self.smcpe.step_shaped(inputs, dt_s, |xr| {
            let d = pc.step(xr, force_n, dt_s);
            (d, (d - before_m) / dt_s)
        });
        self.controlled(stepped, i)
    }

    fn controlled(
        &mut self,
        stepped: Result<SlaveOutputs, ControlError>,
        i: &SlaveCycleInputs,
    ) -> SlaveCycleOutputs {
        match stepped {
            Ok(o) => {
                self.voltage_v = o.voltage_v;
                SlaveCycleOutputs {
                    voltage_v: o.voltage_v,
                    reference_m: o.reference_m,
                    error_m: o.error_m,
                    s_m_per_s: o.s_m_per_s,
                    pest_n: o.pest_n,
                    uf_n: o.uf_n,
                    saturated: o.saturated,
                    state: ServerState::Idle,
                    cause: None,
                    channel_force_n: 0.0,
                    drift_m: 0.0,
                }
            }
            Err(_) => {
                // A NaN from a sensor or the wire: keep the last voltage, count
                // it, and hold (already holding or stopping: go on).
                self.refused += 1;
                self.hold(i.now_s, HoldCause::BadInput, &i.sensors);
                SlaveCycleOutputs {
                    voltage_v: self.voltage_v,
                    reference_m: self.ramp.at_m,
                    error_m: 0.0,
                    s_m_per_s: 0.0,
                    pest_n: 0.0,
                    uf_n: 0.0,
                    saturated: false,
                    state: ServerState::Idle,
                    cause: None,
                    channel_force_n: 0.0,
                    drift_m: 0.0,
                }
            }
        }
    }
}

fn supervisor_inputs(i: &SlaveCycleInputs, out: &SlaveCycleOutputs) -> SupervisorInputs {
    SupervisorInputs {
        now_s: i.now_s,
        last_master_rx_s: i.last_master_rx_s,
        peer_alive: i.peer_alive,
        round_trip: i.round_trip,
        force_n: i.sensors.force_n,
        position_m: i.sensors.position_m,
        reference_m: out.reference_m,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::hysteresis::LinearCompensator;

    const DT: f64 = 1e-4;

    /// A linear compensator that also predicts its displacement, with a
    /// gain that may differ from the stage's (a model error).
    #[derive(Debug, Clone, Copy)]
    struct Predicting {
        gain_m_per_v: f64,
        applied_v: f64,
    }
    impl Compensator for Predicting {
        fn invert(&mut self, target_m: f64) -> f64 {
            target_m / self.gain_m_per_v
        }
        fn applied(&mut self, voltage_v: f64) {
            self.applied_v = voltage_v;
        }
        fn predicted_displacement_m(&self) -> Option<f64> {
            Some(self.gain_m_per_v * self.applied_v)
        }
    }

    /// The nominal stage, ms x'' + bs x' + ks x = ks g v (no hysteresis),
    /// integrated with 20 semi-implicit Euler substeps per sample.
    struct Stage {
        x: f64,
        v: f64,
        gain_m_per_v: f64,
    }
    impl Stage {
        fn at_rest(voltage_v: f64, gain_m_per_v: f64) -> Stage {
            Stage {
                x: gain_m_per_v * voltage_v,
                v: 0.0,
                gain_m_per_v,
            }
        }
        fn advance(&mut self, volt: f64) {
            let (ms, bs, ks) = (2.17, 1078.0, 3e5);
            let h = DT / 20.0;
            for _ in 0..20 {
                let a = (ks * self.gain_m_per_v * volt - bs * self.v - ks * self.x) / ms;
                self.v += a * h;
                self.x += self.v * h;
            }
        }
        fn sensors(&self) -> StageSensors {
            StageSensors {
                position_m: self.x,
                force_n: 0.0,
            }
        }
    }

    fn cfg() -> Config {
        Config::preset("loopback").unwrap()
    }

    fn site<C: Compensator>(comp: C) -> SlaveSite<C> {
        SlaveSite::new(cfg().slave_site_params(0.01), comp).unwrap()
    }

    fn inputs(now_s: f64, sensors: StageSensors, m: MasterSample) -> SlaveCycleInputs {
        SlaveCycleInputs {
            now_s,
            sensors,
            master: Some(m),
            master_sent_at_s: None,
            last_master_rx_s: Some(now_s),
            peer_alive: true,
            round_trip: Some(RoundTrip {
                rtt_s: 0.001,
                measured_at_s: now_s,
                echo_sent_at_s: now_s - 0.001,
            }),
        }
    }

    /// The master held at theta for the whole test.
    fn held(theta_rad: f64) -> MasterSample {
        MasterSample {
            theta_rad,
            theta_dot_rad_s: 0.0,
            theta_ddot_rad_s2: 0.0,
        }
    }

    /// Park at `v0` (adopted), engage, and return the first voltages.
    fn first_voltages<C: Compensator>(comp: C, stage_gain: f64, v0: f64) -> Vec<f64> {
        let c = cfg();
        let mut s = site(comp);
        let mut stage = Stage::at_rest(v0, stage_gain);
        for _ in 0..10 {
            s.adopt_voltage(&stage.sensors(), v0);
            stage.advance(v0);
        }
        assert_eq!(s.state(), ServerState::Idle);
        assert_eq!(s.voltage_v(), v0, "Idle holds the adopted voltage");
        // The handle is anywhere: the offset makes the reference start at xs.
        s.engage(0.0, c.supervisor_params(0.01), &stage.sensors(), held(1.3));
        (0..20)
            .map(|k| {
                let o = s.step(&inputs(k as f64 * DT, stage.sensors(), held(1.3)), DT);
                assert_eq!(o.state, ServerState::Engaged);
                stage.advance(o.voltage_v);
                o.voltage_v
            })
            .collect()
    }

    #[test]
    fn engagement_is_bumpless() {
        let v0 = 4.0;
        // Exact model: the first command is the voltage already applied.
        let v = first_voltages(LinearCompensator { gain_m_per_v: 1e-5 }, 1e-5, v0);
        assert!((v[0] - v0).abs() < 1e-9, "first command {} vs {v0}", v[0]);
        assert!(v.iter().all(|x| (x - v0).abs() < 1e-6), "{v:?}");
        // A model 10% off that predicts its displacement: still no jump.
        let comp = Predicting {
            gain_m_per_v: 1.1e-5,
            applied_v: 0.0,
        };
        let v = first_voltages(comp, 1e-5, v0);
        assert!((v[0] - v0).abs() < 1e-9, "first command {} vs {v0}", v[0]);
        assert!(v.iter().all(|x| (x - v0).abs() < 1e-3), "{v:?}");
        // The same model without prediction asks for Hx^-1(xs): 10% less
        // voltage, bounded only by the slew limit. This is the bump the
        // prediction removes.
        let v = first_voltages(
            LinearCompensator {
                gain_m_per_v: 1.1e-5,
            },
            1e-5,
            v0,
        );
        let slew_step = cfg().slave.amplifier.slew_v_per_s * DT;
        assert!((v[0] - (v0 - slew_step)).abs() < 1e-9, "{}", v[0]);
    }

    #[test]
    fn adopt_voltage_is_ignored_once_engaged() {
        let mut s = site(LinearCompensator { gain_m_per_v: 1e-5 });
        let stage = Stage::at_rest(2.0, 1e-5);
        s.adopt_voltage(&stage.sensors(), 2.0);
        s.engage(
            0.0,
            cfg().supervisor_params(0.01),
            &stage.sensors(),
            held(0.0),
        );
        s.adopt_voltage(&stage.sensors(), 9.0);
        assert_eq!(s.voltage_v(), 2.0);
        s.adopt_voltage(&stage.sensors(), f64::NAN);
        assert_eq!(s.voltage_v(), 2.0);
    }

    #[test]
    fn hold_ramps_to_the_safe_position_within_speed_and_slew() {
        let c = cfg();
        let sf = &c.slave.safety;
        let slew_step = c.slave.amplifier.slew_v_per_s * DT;
        let gain = 1e-5;
        let v0 = 6.0; // 60 um
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        let mut stage = Stage::at_rest(v0, gain);
        s.adopt_voltage(&stage.sensors(), v0);
        s.engage(0.0, c.supervisor_params(0.01), &stage.sensors(), held(0.0));
        let mut t = 0.0;
        for _ in 0..100 {
            let o = s.step(&inputs(t, stage.sensors(), held(0.0)), DT);
            stage.advance(o.voltage_v);
            t += DT;
        }
        s.hold(t, HoldCause::OperatorRequest, &stage.sensors());
        assert_eq!(s.state(), ServerState::Hold);
        assert_eq!(s.cause(), Some(HoldCause::OperatorRequest));
        let (mut last_ref, mut last_v) = (stage.x, s.voltage_v());
        // The ramp reaches the SMCPE through Fp: a second-order Butterworth
        // overshoots a velocity step by e^-pi = 4.3 % (analog; its
        // bilinear discretisation a little more, 4.33 % seen): 5 %.
        let overshoot = match c.filters.position.order {
            2 => 0.05,
            _ => 0.0,
        };
        // 58 um at 20 um/s: 2.9 s, then settle.
        for k in 0..40_000 {
            // The master keeps sending; Hold ignores it.
            let o = s.step(&inputs(t, stage.sensors(), held(2.0)), DT);
            assert_eq!(o.state, ServerState::Hold);
            assert!(
                (o.reference_m - last_ref).abs()
                    <= sf.hold_ramp_m_per_s * DT * (1.0 + overshoot + 1e-9) + 1e-15,
                "sample {k}: reference moved {} m",
                o.reference_m - last_ref
            );
            assert!(
                (o.voltage_v - last_v).abs() <= slew_step * (1.0 + 1e-12),
                "sample {k}: voltage step {}",
                o.voltage_v - last_v
            );
            stage.advance(o.voltage_v);
            last_ref = o.reference_m;
            last_v = o.voltage_v;
            t += DT;
        }
        // Through Fp the reference settles on the safe position (to 1 pm).
        assert!((last_ref - sf.hold_position_m).abs() < 1e-12, "{last_ref}");
        assert!(
            (stage.x - sf.hold_position_m).abs() < 0.05e-6,
            "stage at {} m, safe position {} m",
            stage.x,
            sf.hold_position_m
        );
    }

    #[test]
    fn nan_sensor_input_is_refused_counted_and_holds() {
        let c = cfg();
        let gain = 1e-5;
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        let mut stage = Stage::at_rest(3.0, gain);
        s.adopt_voltage(&stage.sensors(), 3.0);
        s.engage(0.0, c.supervisor_params(0.01), &stage.sensors(), held(0.0));
        for k in 0..10 {
            let o = s.step(&inputs(k as f64 * DT, stage.sensors(), held(0.0)), DT);
            stage.advance(o.voltage_v);
        }
        let before = s.voltage_v();
        let bad = StageSensors {
            position_m: f64::NAN,
            force_n: 0.0,
        };
        let o = s.step(&inputs(10.0 * DT, bad, held(0.0)), DT);
        assert_eq!(s.refused(), 1);
        assert_eq!(o.state, ServerState::Hold);
        assert_eq!(o.cause, Some(HoldCause::BadInput));
        assert_eq!(o.voltage_v, before, "the last voltage is held");
        assert!(o.voltage_v.is_finite() && o.reference_m.is_finite());
        // An infinite force too; the count goes on and nothing non-finite
        // comes out.
        let bad = StageSensors {
            position_m: stage.x,
            force_n: f64::INFINITY,
        };
        let o = s.step(&inputs(11.0 * DT, bad, held(0.0)), DT);
        assert_eq!(s.refused(), 2);
        assert_eq!(o.state, ServerState::Hold);
        assert!(o.voltage_v.is_finite());
    }

    #[test]
    fn idle_follows_nothing() {
        let mut s = site(LinearCompensator { gain_m_per_v: 1e-5 });
        let stage = Stage::at_rest(0.0, 1e-5);
        for k in 0..10 {
            let o = s.step(&inputs(k as f64 * DT, stage.sensors(), held(2.0)), DT);
            assert_eq!(o.state, ServerState::Idle);
            assert_eq!(o.voltage_v, 0.0);
        }
    }

    /// No master, no peer, no round trip: what a server has before its
    /// first session.
    fn alone(now_s: f64, sensors: StageSensors) -> SlaveCycleInputs {
        SlaveCycleInputs {
            now_s,
            sensors,
            master: None,
            master_sent_at_s: None,
            last_master_rx_s: None,
            peer_alive: false,
            round_trip: None,
        }
    }

    /// A site on the test stage, with the largest voltage step seen.
    struct Run {
        s: SlaveSite<LinearCompensator>,
        stage: Stage,
        t: f64,
        last_v: f64,
        worst_step_v: f64,
    }
    impl Run {
        fn step(&mut self, make: fn(f64, StageSensors) -> SlaveCycleInputs) -> SlaveCycleOutputs {
            let o = self.s.step(&make(self.t, self.stage.sensors()), DT);
            self.worst_step_v = self.worst_step_v.max((o.voltage_v - self.last_v).abs());
            self.last_v = o.voltage_v;
            self.stage.advance(o.voltage_v);
            self.t += DT;
            o
        }
    }

    #[test]
    fn parks_from_rest_engages_bumplessly_and_shuts_down_within_bounds() {
        let c = cfg();
        let sf = &c.slave.safety;
        let slew_step = c.slave.amplifier.slew_v_per_s * DT;
        let gain = 1e-5;
        let mut r = Run {
            s: site(LinearCompensator { gain_m_per_v: gain }),
            stage: Stage::at_rest(0.0, gain),
            t: 0.0,
            last_v: 0.0,
            worst_step_v: 0.0,
        };
        r.s.start(sf.hold_position_m, None, &r.stage.sensors())
            .unwrap();
        assert!(r.s.supervisor().is_parked());
        // 2 um at 20 um/s, then the settling time; no link, yet no hold.
        let mut ready_at = None;
        for _ in 0..5000 {
            let o = r.step(alone);
            assert_eq!(o.state, ServerState::Idle, "{:?}", r.s.phase());
            if ready_at.is_none() && r.s.is_ready(r.t) {
                ready_at = Some(r.t);
            }
        }
        let ready_at = ready_at.expect("never parked");
        assert!(
            ready_at >= 0.1 + SETTLE_TIME_S - 1e-9,
            "ready at {ready_at}"
        );
        assert!((r.stage.x - sf.hold_position_m).abs() < SETTLE_TOLERANCE_M);

        // A session from there: the stage does not move at engagement.
        let with_master = |t, s| inputs(t, s, held(0.7));
        let x_park = r.stage.x;
        let sensors = r.stage.sensors();
        assert!(r
            .s
            .engage(r.t, c.supervisor_params(0.01), &sensors, held(0.7)));
        assert_eq!(r.s.phase(), SlavePhase::Engaged);
        for _ in 0..500 {
            assert_eq!(r.step(with_master).state, ServerState::Engaged);
        }
        let moved = r.stage.x - x_park;
        assert!(moved.abs() < 20e-9, "moved {moved:e} m");

        // Shutdown: Hold (Shutdown), the safe position, 0 V, Off.
        let sensors = r.stage.sensors();
        r.s.shutdown(r.t, &sensors);
        assert!(r.s.is_stopping());
        assert!(!r
            .s
            .engage(r.t, c.supervisor_params(0.01), &sensors, held(0.7)));
        let since = r.t;
        let mut saw_zero_ramp = false;
        while !matches!(r.s.phase(), SlavePhase::Off { .. }) {
            let o = r.step(with_master);
            assert_eq!(
                (o.state, o.cause),
                (ServerState::Hold, Some(HoldCause::Shutdown))
            );
            saw_zero_ramp |= matches!(
                r.s.phase(),
                SlavePhase::ShuttingDown {
                    stage: ShutdownStage::VoltageToZero,
                    ..
                }
            );
            assert!(r.t - since <= r.s.params().shutdown_timeout_s + 2.0 * DT);
        }
        assert!(saw_zero_ramp);
        assert_eq!(r.s.phase(), SlavePhase::Off { ramped_down: true });
        assert_eq!(r.s.voltage_v(), 0.0);
        assert!(
            r.worst_step_v <= slew_step * (1.0 + 1e-12),
            "voltage step {} V",
            r.worst_step_v
        );
        // Off stays off and holds 0 V.
        assert_eq!(r.step(with_master).voltage_v, 0.0);
    }

    #[test]
    fn a_shutdown_that_cannot_settle_ends_at_its_time_bound() {
        let c = cfg();
        let gain = 1e-5;
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        let stuck = StageSensors {
            position_m: 50e-6,
            force_n: 0.0,
        };
        s.start(50e-6, None, &stuck).unwrap();
        s.shutdown(0.0, &stuck);
        let mut t = 0.0;
        // The stage never moves (a jammed stage, a dead amplifier).
        while !matches!(s.phase(), SlavePhase::Off { .. }) {
            s.step(&alone(t, stuck), DT);
            t += DT;
            assert!(t < c.shutdown_timeout_s() + 1.0, "never ended");
        }
        assert_eq!(s.phase(), SlavePhase::Off { ramped_down: false });
        assert!(t >= c.shutdown_timeout_s());
    }

    #[test]
    fn parking_holds_on_force_but_not_on_the_missing_link() {
        let mut s = site(LinearCompensator { gain_m_per_v: 1e-5 });
        let stage = Stage::at_rest(0.0, 1e-5);
        s.start(2e-6, None, &stage.sensors()).unwrap();
        // Seconds without any master message or peer: still parking.
        for k in 0..100 {
            let o = s.step(&alone(k as f64 * 0.1, stage.sensors()), DT);
            assert_eq!(o.state, ServerState::Idle);
        }
        let pushed = StageSensors {
            position_m: 0.0,
            force_n: 1.0,
        };
        let o = s.step(&alone(10.0, pushed), DT);
        assert_eq!(
            (o.state, o.cause),
            (ServerState::Hold, Some(HoldCause::ForceLimit))
        );
        assert_eq!(s.phase(), SlavePhase::Hold);
    }

    #[test]
    fn conditioning_cycles_the_voltage_then_parks() {
        let c = cfg();
        let gain = 1e-5;
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        let mut stage = Stage::at_rest(0.0, gain);
        let cycle = Conditioning {
            peak_v: 5.0,
            duration_s: 0.1,
        };
        s.start(2e-6, Some(cycle), &stage.sensors()).unwrap();
        let mut peak = 0.0f64;
        let mut t = 0.0;
        // 1001 samples of the cycle (both ends), then parking.
        for k in 0..=1001u64 {
            let o = s.step(&alone(t, stage.sensors()), DT);
            if k <= 1000 {
                assert_eq!(o.voltage_v, cycle.voltage_v(k as f64 * DT));
            }
            peak = peak.max(o.voltage_v);
            stage.advance(o.voltage_v);
            t += DT;
        }
        assert_eq!(peak, 5.0);
        assert!(
            matches!(s.phase(), SlavePhase::Parking { .. }),
            "{:?}",
            s.phase()
        );
        // A park position outside the parked travel, or a cycle beyond the
        // amplifier, is refused by name.
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        assert!(s.start(1.0, None, &stage.sensors()).is_err());
        let too_high = Conditioning {
            peak_v: c.slave.amplifier.max_v + 1.0,
            duration_s: 1.0,
        };
        assert!(s.start(2e-6, Some(too_high), &stage.sensors()).is_err());
        assert_eq!(s.phase(), SlavePhase::Idle);
    }
}
