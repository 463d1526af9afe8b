//! The teleoperated loop on virtual time: SimMaster + MasterSite at
//! `master.rate_hz`, SimStage + SlaveSite at `slave.rate_hz`, and the link
//! exchange at `link.rate_hz` in each direction through delay lines T1
//! (master -> slave) and T2 (slave -> master). No sleeping, no threads:
//! events are taken in time order (integer nanoseconds), at equal times
//! link sends first, then the master, then the slave. Same seed, same run.
//!
//! The site code is the live server's and client's (`teleop_common::site`);
//! only the devices (simulated) and the link (a delay line) differ.

use super::link::DelayChannel;
use super::open_loop as conditioning;
use super::RunError;
use crate::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};
use teleop_common::config::Config;
use teleop_common::device::{MasterDevice, MasterSensors, StageDriver, StageSensors};
use teleop_common::hysteresis::{Compensator, HysteresisModel, PiCompensator};
use teleop_common::protocol::messages::{HoldCause, ServerState};
use teleop_common::site::master::{MasterCycleOutputs, MasterSite};
use teleop_common::site::slave::{MasterSample, SlaveCycleInputs, SlaveSite};
use teleop_world::{SimMaster, SimStage, WorldParams};

/// What the loop is built from.
#[derive(Debug, Clone, Copy)]
pub struct TeleopSetup<'a> {
    pub config: &'a Config,
    pub world: &'a WorldParams,
    pub model: &'a HysteresisModel,
    /// Master -> slave delay [s].
    pub t1_s: f64,
    /// Slave -> master delay [s].
    pub t2_s: f64,
    /// Needle position to park at before engaging [m].
    pub start_position_m: f64,
    /// Parking ramp length [s].
    pub park_s: f64,
}

/// One slave sample and what the figures need beside the record row.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TeleopSample {
    pub row: Row,
    /// The slave was engaged (following the master) this sample.
    pub engaged: bool,
    /// The command was clipped by the amplifier range or the slew limit.
    pub saturated: bool,
    /// The master's torque was clipped by its limit at its latest sample:
    /// the handle did not feel the desired impedance, and theta''_d sent to
    /// the slave is not the handle's real acceleration.
    pub master_saturated: bool,
    /// kp theta + offset with the handle's true angle now: where the master
    /// puts the needle before any delay [m].
    pub master_scaled_m: f64,
    /// True cell force now [N].
    pub cell_force_n: f64,
}

fn ns(seconds: f64) -> u64 {
    (seconds * 1e9).round() as u64
}

/// The whole teleoperator, advanced one slave sample at a time.
pub struct Teleop {
    stage: SimStage,
    master: SimMaster,
    slave_site: SlaveSite<PiCompensator>,
    master_site: MasterSite,
    m2s: DelayChannel<MasterSample>,
    s2m: DelayChannel<f64>,
    slave_period_ns: u64,
    master_period_ns: u64,
    link_period_ns: u64,
    dt_slave_s: f64,
    dt_master_s: f64,
    next_slave_ns: u64,
    next_master_ns: u64,
    next_link_ns: u64,
    /// Latest master state, as the link would send it.
    master_sample: MasterSample,
    master_sensors: MasterSensors,
    master_out: MasterCycleOutputs,
    master_true_angle_rad: f64,
    /// Latest measured Fe at the slave, as the link would send it [N].
    fe_latest_n: f64,
    rtt_s: f64,
    kp_m_per_rad: f64,
    kf: f64,
    offset_m: f64,
    punctured_at_s: Option<f64>,
    hold: Option<(f64, HoldCause)>,
}

impl Teleop {
    /// Build both sites and the world, park the needle open loop at
    /// `start_position_m`, and engage at t = 0 as an accepted handshake
    /// would, with the supervisor limits certified for T1 + T2.
    pub fn new(s: &TeleopSetup) -> Result<Teleop, RunError> {
        let cfg = s.config;
        for (name, d) in [("--t1", s.t1_s), ("--t2", s.t2_s)] {
            if !(d.is_finite() && (0.0..=10.0).contains(&d)) {
                return Err(RunError::Setting {
                    key: name.into(),
                    why: format!("{d} s: must be a delay in [0, 10] s"),
                });
            }
        }
        let (mut stage, mut master) = s.world.build().map_err(|e| RunError::World {
            context: "world".into(),
            error: e,
        })?;
        let rtt_s = s.t1_s + s.t2_s;
        let certified = cfg.certified_delay_s(Some(rtt_s));
        let mut slave_site =
            SlaveSite::new(cfg.slave_site_params(certified), s.model.compensator(0.0)?)?;
        let master_site = MasterSite::new(cfg.master_site_params())?;

        let slave_period_ns = ns(1.0 / cfg.slave.rate_hz);
        let master_period_ns = ns(1.0 / cfg.master.rate_hz);
        let link_period_ns = ns(1.0 / cfg.link.rate_hz);
        let dt_slave_s = slave_period_ns as f64 * 1e-9;
        let dt_master_s = master_period_ns as f64 * 1e-9;

        park(
            s.world,
            &mut stage,
            &mut slave_site,
            s.model,
            cfg,
            s.start_position_m,
            s.park_s,
            dt_slave_s,
        )?;

        // The handshake: the master at rest where it is.
        let sensors = stage.read(0.0);
        let m0 = master.read(0.0);
        let sample0 = MasterSample {
            theta_rad: m0.angle_rad,
            theta_dot_rad_s: 0.0,
            theta_ddot_desired_rad_s2: 0.0,
        };
        slave_site.engage(0.0, cfg.supervisor_params(certified), &sensors, sample0);
        let kp = cfg.scaling.position;
        Ok(Teleop {
            master_true_angle_rad: master.truth().angle_rad,
            stage,
            master,
            slave_site,
            master_site,
            m2s: DelayChannel::new(ns(s.t1_s), link_period_ns),
            s2m: DelayChannel::new(ns(s.t2_s), link_period_ns),
            slave_period_ns,
            master_period_ns,
            link_period_ns,
            dt_slave_s,
            dt_master_s,
            next_slave_ns: 0,
            next_master_ns: 0,
            next_link_ns: 0,
            master_sample: sample0,
            master_sensors: m0,
            master_out: MasterCycleOutputs::default(),
            fe_latest_n: sensors.force_n,
            rtt_s,
            kp_m_per_rad: kp,
            kf: cfg.scaling.force,
            offset_m: sensors.position_m - kp * m0.angle_rad,
            punctured_at_s: None,
            hold: None,
        })
    }

    /// kp [m/rad].
    pub fn kp_m_per_rad(&self) -> f64 {
        self.kp_m_per_rad
    }
    /// kf [-].
    pub fn kf(&self) -> f64 {
        self.kf
    }
    /// xr = kp theta + offset_m: the offset fixed at engagement [m].
    pub fn offset_m(&self) -> f64 {
        self.offset_m
    }
    /// Time of the next slave sample [s].
    pub fn time_s(&self) -> f64 {
        self.next_slave_ns as f64 * 1e-9
    }
    /// When the membrane broke (run time) [s].
    pub fn punctured_at_s(&self) -> Option<f64> {
        self.punctured_at_s
    }
    /// When and why the slave first went to Hold.
    pub fn hold(&self) -> Option<(f64, HoldCause)> {
        self.hold
    }
    pub fn slave_site(&self) -> &SlaveSite<PiCompensator> {
        &self.slave_site
    }
    pub fn master_site(&self) -> &MasterSite {
        &self.master_site
    }
    pub fn stage(&self) -> &SimStage {
        &self.stage
    }
    pub fn master(&self) -> &SimMaster {
        &self.master
    }

    /// Run every event up to and including the next slave sample.
    #[inline]
    pub fn step(&mut self) -> TeleopSample {
        loop {
            let t = self
                .next_slave_ns
                .min(self.next_master_ns)
                .min(self.next_link_ns);
            if self.next_link_ns == t {
                self.m2s.send(t, self.master_sample);
                self.s2m.send(t, self.fe_latest_n);
                self.next_link_ns += self.link_period_ns;
            } else if self.next_master_ns == t {
                self.master_step(t);
                self.next_master_ns += self.master_period_ns;
            } else {
                let s = self.slave_step(t);
                self.next_slave_ns += self.slave_period_ns;
                return s;
            }
        }
    }

    fn master_step(&mut self, t_ns: u64) {
        let t = t_ns as f64 * 1e-9;
        let fe_rx = self.s2m.receive(t_ns);
        let sensors = self.master.read(t);
        // Not truth(): it copies the whole state, on the 10 kHz path.
        self.master_true_angle_rad = self.master.motor().state().angle_rad;
        let out = self.master_site.step(&sensors, fe_rx, self.dt_master_s);
        // The simulated hand may watch the rendered force (felt_force = hint).
        self.master.reflected_force_hint(out.reflected_force_n);
        self.master.write_torque(out.torque_nm, self.dt_master_s);
        if !out.refused {
            self.master_sample = MasterSample {
                theta_rad: out.theta_rad,
                theta_dot_rad_s: out.theta_dot_rad_s,
                theta_ddot_desired_rad_s2: out.theta_ddot_desired_rad_s2,
            };
        }
        self.master_sensors = sensors;
        self.master_out = out;
    }

    fn slave_step(&mut self, t_ns: u64) -> TeleopSample {
        let t = t_ns as f64 * 1e-9;
        let master = self.m2s.receive(t_ns);
        let sensors: StageSensors = self.stage.read(t);
        let true_position_m = self.stage.plant().state().position_m;
        let cell_force_n = self.stage.cell().state().force_n;
        let inputs = SlaveCycleInputs {
            now_s: t,
            sensors,
            master,
            last_master_rx_s: self.m2s.latest_arrival_ns().map(|a| a as f64 * 1e-9),
            peer_alive: true,
            rtt_s: Some(self.rtt_s),
        };
        let out = self.slave_site.step(&inputs, self.dt_slave_s);
        let applied = self.stage.write_voltage(out.voltage_v, self.dt_slave_s);
        self.fe_latest_n = sensors.force_n;
        if self.punctured_at_s.is_none() && self.stage.cell().state().punctured {
            self.punctured_at_s = Some(t);
        }
        if self.hold.is_none() && out.state == ServerState::Hold {
            self.hold = out.cause.map(|c| (t, c));
        }
        let state = match out.state {
            ServerState::Idle => STATE_IDLE,
            ServerState::Engaged => STATE_ENGAGED,
            ServerState::Hold => STATE_HOLD,
        };
        TeleopSample {
            row: Row {
                t_s: t,
                unix_s: None,
                master_angle_rad: Some(self.master_sensors.angle_rad),
                slave_reference_m: Some(out.reference_m),
                slave_position_m: Some(sensors.position_m),
                voltage_v: Some(applied),
                fe_n: Some(sensors.force_n),
                fh_n: Some(self.master_sensors.operator_force_n),
                kf_fe_received_n: Some(self.master_out.reflected_force_n),
                s_m_per_s: Some(out.s_m_per_s),
                pest_n: Some(out.pest_n),
                state: Some(state),
                true_position_m: Some(true_position_m),
            },
            engaged: out.state == ServerState::Engaged,
            saturated: out.saturated,
            master_saturated: self.master_out.saturated,
            master_scaled_m: self.kp_m_per_rad * self.master_true_angle_rad + self.offset_m,
            cell_force_n,
        }
    }
}

/// Condition the idle stage (one 0 -> 10 V -> 0 V cycle, lower with a cell
/// in the way, see [`conditioning::conditioning_voltage_v`]), then drive it open loop
/// through the PI inverse to `target_m` (raised-cosine ramp over the first
/// half of `park_s`, then settle with a slow correction on the sensor),
/// telling the slave site every voltage so that engagement is bumpless and
/// its compensator has the stage's history.
#[allow(clippy::too_many_arguments)]
fn park(
    world: &WorldParams,
    stage: &mut SimStage,
    site: &mut SlaveSite<PiCompensator>,
    model: &HysteresisModel,
    cfg: &Config,
    target_m: f64,
    park_s: f64,
    dt_s: f64,
) -> Result<(), RunError> {
    let amp = &cfg.slave.amplifier;
    let safety = &cfg.slave.safety;
    if !(safety.travel_min_m..=safety.travel_max_m).contains(&target_m) {
        return Err(RunError::Setting {
            key: "run.start_position_m".into(),
            why: format!(
                "{target_m} m is outside the allowed travel {}..{} m (slave.safety)",
                safety.travel_min_m, safety.travel_max_m
            ),
        });
    }
    let mut comp = model.compensator(0.0)?;
    let peak = conditioning::conditioning_peak_v(model, world)?;
    let nc = (conditioning::CONDITIONING_S / dt_s).round() as usize;
    for k in 0..=nc {
        let sensors = stage.read(0.0);
        let v = conditioning::conditioning_voltage_v(k as f64 * dt_s, peak);
        let applied = stage.write_voltage(v, dt_s);
        comp.applied(applied);
        site.adopt_voltage(&sensors, applied);
    }
    let x0 = comp.predicted_displacement_m();
    let n = ((park_s / dt_s).round() as usize).max(2);
    let n_move = n / 2;
    // Over the settling half, a slow integral on the strain gauge (20 /s,
    // far below the stage's 60 Hz) takes out the model's error, so the
    // needle really starts at `target_m`.
    const PARK_GAIN_PER_S: f64 = 20.0;
    let mut bias_m = 0.0;
    let mut v_last = stage.truth().plant.input_voltage_v;
    for k in 0..n {
        let sensors = stage.read(0.0);
        let frac = ((k + 1) as f64 / n_move as f64).min(1.0);
        let w = 0.5 - 0.5 * (std::f64::consts::PI * frac).cos();
        if k >= n_move && sensors.position_m.is_finite() {
            bias_m += PARK_GAIN_PER_S * (target_m - sensors.position_m) * dt_s;
        }
        let v_raw = comp.invert(x0 + (target_m - x0) * w + bias_m);
        let step = amp.slew_v_per_s * dt_s;
        let v = v_raw
            .clamp(v_last - step, v_last + step)
            .clamp(amp.min_v, amp.max_v);
        let applied = stage.write_voltage(v, dt_s);
        comp.applied(applied);
        site.adopt_voltage(&sensors, applied);
        v_last = applied;
    }
    Ok(())
}
