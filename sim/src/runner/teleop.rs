//! The teleoperated loop on virtual time: SimMaster + MasterSite at
//! `master.rate_hz`, SimStage + SlaveSite at `slave.rate_hz`, and the link
//! exchange at `link.rate_hz` in each direction through delay lines T1
//! (master -> slave) and T2 (slave -> master). No sleeping, no threads:
//! events are taken in time order (integer nanoseconds), at equal times
//! the master first, then the link sends, then the slave: the order of the
//! live loops, where the client publishes the state its tick just made and
//! the server's link tick carries the force of its previous sample. Same
//! seed, same run.
//!
//! The site code is the live server's and client's (`teleop_common::site`),
//! the lifecycle included: the slave site conditions the fresh stage, parks
//! it at `run.start_position_m` in closed loop, and engages on the first
//! master state that arrives, as the live server does after an accepted
//! handshake; after the run it shuts down through the same ramp. Only the
//! devices (simulated) and the link (a delay line) differ. Run time 0 is
//! the moment the session starts (the handshake is accepted, the master
//! starts sending); the sites' clock runs on from the stage's first sample.

use super::link::DelayChannel;
use super::open_loop as conditioning;
use super::RunError;
use crate::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};
use teleop_common::config::Config;
use teleop_common::control::passivity::PortEnergy;
use teleop_common::device::{MasterSensors, StageDriver, StageSensors};
use teleop_common::hysteresis::{HysteresisModel, PiCompensator};
use teleop_common::protocol::messages::{HoldCause, ServerState};
use teleop_common::safety::{RoundTrip, SupervisorParams};
use teleop_common::site::master::{master_sample, MasterCycleOutputs, MasterSite};
use teleop_common::site::slave::{MasterSample, SlaveCycleInputs, SlavePhase, SlaveSite};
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
    /// Needle position to park at before the session [m].
    pub start_position_m: f64,
    /// Longest the parking may take after conditioning [s].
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
    /// The master's state and its port's energies (DESIGN §13).
    m2s: DelayChannel<(MasterSample, PortEnergy)>,
    /// The cell force and the slave port's energies.
    s2m: DelayChannel<(f64, PortEnergy)>,
    slave_period_ns: u64,
    master_period_ns: u64,
    link_period_ns: u64,
    dt_slave_s: f64,
    dt_master_s: f64,
    /// Site clock of run time 0 [ns].
    session_start_ns: u64,
    next_slave_ns: u64,
    next_master_ns: u64,
    next_link_ns: u64,
    /// The limits the handshake certified for T1 + T2.
    limits: SupervisorParams,
    /// Latest master state, as the link would send it (None before the
    /// master's first sample).
    master_sample: Option<MasterSample>,
    master_sensors: MasterSensors,
    master_out: MasterCycleOutputs,
    master_true_angle_rad: f64,
    /// Latest measured Fe at the slave, as the link would send it [N].
    fe_latest_n: f64,
    /// The slave has engaged the session: its states carry the session's
    /// token, so the master takes their force.
    in_session: bool,
    /// Arrival of the last master state the slave took [ns].
    seen_arrival_ns: Option<u64>,
    rtt_s: f64,
    kp_m_per_rad: f64,
    kf: f64,
    offset_m: f64,
    punctured_at_s: Option<f64>,
    hold: Option<(f64, HoldCause)>,
    /// How parking ended, before the session.
    parking: Parked,
}

/// How the stage's parking ended before the session started.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Parked {
    /// At rest at the start position: what a live server waits for.
    Settled,
    /// Still moving at its time bound (gains whose slave rings, like the
    /// paper's): a live server refuses every handshake then; offline the
    /// session engages from where the stage is, so that the run shows what
    /// those gains do, and the run's summary says so.
    TimedOut {
        /// Where the stage was at the session's start [m].
        position_m: f64,
        /// The bound it did not settle within [s].
        bound_s: f64,
    },
}

impl Teleop {
    /// Build both sites and the world; condition the fresh stage and park
    /// it at `start_position_m` through the slave site's lifecycle; then
    /// start the session at run time 0 as an accepted handshake would, with
    /// the supervisor limits certified for T1 + T2. The slave engages on
    /// the first master state that arrives.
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
        let safety = &cfg.slave.safety;
        if !(safety.travel_min_m..=safety.travel_max_m).contains(&s.start_position_m) {
            return Err(RunError::Setting {
                key: "run.start_position_m".into(),
                why: format!(
                    "{} m is outside the allowed travel {}..{} m (slave.safety)",
                    s.start_position_m, safety.travel_min_m, safety.travel_max_m
                ),
            });
        }
        let (stage, master) = s.world.build().map_err(|e| RunError::World {
            context: "world".into(),
            error: e,
        })?;
        let rtt_s = s.t1_s + s.t2_s;
        let certified = cfg.certified_delay_s(Some(rtt_s));
        let slave_site =
            SlaveSite::new(cfg.slave_site_params(certified), s.model.compensator(0.0)?)?;
        let master_site = MasterSite::new(cfg.master_site_params())?;

        let slave_period_ns = ns(1.0 / cfg.slave.rate_hz);
        let master_period_ns = ns(1.0 / cfg.master.rate_hz);
        let link_period_ns = ns(1.0 / cfg.link.rate_hz);
        let kp = cfg.scaling.position;
        let mut lp = Teleop {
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
            dt_slave_s: slave_period_ns as f64 * 1e-9,
            dt_master_s: master_period_ns as f64 * 1e-9,
            session_start_ns: 0,
            next_slave_ns: 0,
            next_master_ns: 0,
            next_link_ns: 0,
            limits: cfg.supervisor_params(certified),
            master_sample: None,
            master_sensors: MasterSensors::default(),
            master_out: MasterCycleOutputs::default(),
            fe_latest_n: 0.0,
            in_session: false,
            seen_arrival_ns: None,
            rtt_s,
            kp_m_per_rad: kp,
            kf: cfg.scaling.force,
            offset_m: 0.0,
            punctured_at_s: None,
            hold: None,
            parking: Parked::Settled,
        };
        let peak = conditioning::conditioning_peak_v(s.model, s.world)?;
        lp.park(
            s.start_position_m,
            conditioning::conditioning(peak),
            s.park_s,
        )?;
        Ok(lp)
    }

    /// How parking ended before the session.
    pub fn parking(&self) -> Parked {
        self.parking
    }

    /// The slave alone (no session, no link) from its first sample: the
    /// conditioning cycle, then parking until the site is ready, within
    /// `park_s` beyond the cycle and the ramp's own travel time (the ramp
    /// runs at the Hold speed, so a far target takes longer by design).
    fn park(
        &mut self,
        target_m: f64,
        cycle: teleop_common::site::ramp::Conditioning,
        park_s: f64,
    ) -> Result<(), RunError> {
        let sensors = self.stage.read(0.0);
        self.slave_site.start(target_m, Some(cycle), &sensors)?;
        let ramp_s =
            (target_m - sensors.position_m).abs() / self.slave_site.params().hold_ramp_m_per_s;
        let limit_ns = ns(cycle.duration_s + ramp_s + park_s);
        let mut t_ns = 0u64;
        while !self.slave_site.is_ready(t_ns as f64 * 1e-9) {
            if t_ns > limit_ns && matches!(self.slave_site.phase(), SlavePhase::Parking { .. }) {
                // Moving but never settled: the controller rings.
                self.parking = Parked::TimedOut {
                    position_m: self.stage.plant().state().position_m,
                    bound_s: limit_ns as f64 * 1e-9,
                };
                break;
            }
            if t_ns > limit_ns || self.slave_site.phase() == SlavePhase::Hold {
                return Err(RunError::NotParked {
                    why: format!(
                        "the stage did not park at {target_m} m within {park_s} s after its \
                         {ramp_s:.3} s ramp (site {:?}, cause {:?})",
                        self.slave_site.phase(),
                        self.slave_site.cause()
                    ),
                    cause: self.slave_site.cause(),
                });
            }
            self.slave_alone(t_ns);
            t_ns += self.slave_period_ns;
        }
        self.session_start_ns = t_ns;
        self.next_slave_ns = t_ns;
        self.next_master_ns = t_ns;
        self.next_link_ns = t_ns;
        Ok(())
    }

    /// One slave sample without a session: nothing from the master.
    fn slave_alone(&mut self, t_ns: u64) -> f64 {
        let t = t_ns as f64 * 1e-9;
        let sensors = self.stage.read(t);
        let out = self.slave_site.step(
            &SlaveCycleInputs {
                now_s: t,
                sensors,
                master: None,
                last_master_rx_s: None,
                peer_alive: true,
                round_trip: None,
            },
            self.dt_slave_s,
        );
        self.stage.write_voltage(out.voltage_v, self.dt_slave_s)
    }

    /// After the run: shut the slave down through the site's ramp (Hold
    /// Shutdown, the safe position, then 0 V), not recorded. Returns
    /// whether it ramped down within the site's bound.
    pub fn shut_down(&mut self) -> bool {
        let t_ns = self.next_slave_ns;
        let sensors = self.stage.read(t_ns as f64 * 1e-9);
        self.slave_site.shutdown(t_ns as f64 * 1e-9, &sensors);
        let mut t_ns = t_ns;
        loop {
            if let SlavePhase::Off { ramped_down } = self.slave_site.phase() {
                return ramped_down;
            }
            self.slave_alone(t_ns);
            t_ns += self.slave_period_ns;
        }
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
    /// Run time of the next slave sample [s].
    pub fn time_s(&self) -> f64 {
        (self.next_slave_ns - self.session_start_ns) as f64 * 1e-9
    }
    /// The sites' clock at run time 0 [s]: the stage's conditioning and
    /// parking before it.
    pub fn session_start_s(&self) -> f64 {
        self.session_start_ns as f64 * 1e-9
    }
    /// Sample periods of the slave and the master [s].
    pub fn periods_s(&self) -> (f64, f64) {
        (self.dt_slave_s, self.dt_master_s)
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
    /// The master's latest outputs.
    pub fn master_out(&self) -> &MasterCycleOutputs {
        &self.master_out
    }

    /// Run every event up to and including the next slave sample.
    #[inline]
    pub fn step(&mut self) -> TeleopSample {
        loop {
            let t = self
                .next_slave_ns
                .min(self.next_master_ns)
                .min(self.next_link_ns);
            if self.next_master_ns == t {
                self.master_step(t);
                self.next_master_ns += self.master_period_ns;
            } else if self.next_link_ns == t {
                if let Some(m) = self.master_sample {
                    self.m2s.send(t, (m, self.master_site.port_energy()));
                }
                if self.in_session {
                    let e = self.slave_site.port_energy();
                    self.s2m.send(t, (self.fe_latest_n, e));
                }
                self.next_link_ns += self.link_period_ns;
            } else {
                let s = self.slave_step(t);
                self.next_slave_ns += self.slave_period_ns;
                return s;
            }
        }
    }

    fn master_step(&mut self, t_ns: u64) {
        let t = t_ns as f64 * 1e-9;
        let rx = self.s2m.receive(t_ns);
        if let Some((_, e)) = rx {
            self.master_site.receive_energy(e);
        }
        let fe_rx = rx.map(|(fe, _)| fe);
        // The true angle at the sample (before the torque advances it). Not
        // truth(): it copies the whole state, on the 10 kHz path.
        self.master_true_angle_rad = self.master.motor().state().angle_rad;
        let (sensors, out, _) = master_sample(
            &mut self.master_site,
            &mut self.master,
            t,
            fe_rx,
            self.dt_master_s,
        );
        if !out.refused {
            self.master_sample = Some(MasterSample {
                theta_rad: out.theta_rad,
                theta_dot_rad_s: out.theta_dot_rad_s,
                theta_ddot_rad_s2: out.theta_ddot_rad_s2,
            });
        }
        self.master_sensors = sensors;
        self.master_out = out;
    }

    fn slave_step(&mut self, t_ns: u64) -> TeleopSample {
        let t = t_ns as f64 * 1e-9;
        let run_t = (t_ns - self.session_start_ns) as f64 * 1e-9;
        let rx = self.m2s.receive(t_ns);
        if let Some((_, e)) = rx {
            self.slave_site.receive_energy(e);
        }
        let master = rx.map(|(m, _)| m);
        let arrival = self.m2s.latest_arrival_ns();
        let sensors: StageSensors = self.stage.read(t);
        if let (Some(m), true) = (master, arrival != self.seen_arrival_ns) {
            self.seen_arrival_ns = arrival;
            // The first master state of the session engages, once parked
            // (as the live server's loop does).
            let parking = matches!(
                self.slave_site.phase(),
                SlavePhase::Idle | SlavePhase::Conditioning { .. } | SlavePhase::Parking { .. }
            );
            if !self.in_session
                && (!parking || self.parking != Parked::Settled || self.slave_site.is_ready(t))
            {
                self.slave_site.engage(t, self.limits, &sensors, m);
                self.in_session = true;
                self.offset_m = sensors.position_m - self.kp_m_per_rad * m.theta_rad;
            }
        }
        let true_position_m = self.stage.plant().state().position_m;
        let cell_force_n = self.stage.cell().state().force_n;
        let inputs = SlaveCycleInputs {
            now_s: t,
            sensors,
            master: master.filter(|_| self.in_session),
            last_master_rx_s: arrival.filter(|_| self.in_session).map(|a| a as f64 * 1e-9),
            peer_alive: true,
            // Every master state the link delivers echoes a newer slave
            // state: a fresh round trip of T1 + T2 at each arrival.
            round_trip: arrival.filter(|_| self.in_session).map(|a| RoundTrip {
                rtt_s: self.rtt_s,
                measured_at_s: a as f64 * 1e-9,
                echo_sent_at_s: a as f64 * 1e-9 - self.rtt_s,
            }),
        };
        let out = self.slave_site.step(&inputs, self.dt_slave_s);
        let applied = self.stage.write_voltage(out.voltage_v, self.dt_slave_s);
        self.fe_latest_n = out.channel_force_n;
        if self.punctured_at_s.is_none() && self.stage.cell().state().punctured {
            self.punctured_at_s = Some(run_t);
        }
        if self.hold.is_none() && out.state == ServerState::Hold {
            self.hold = out.cause.map(|c| (run_t, c));
        }
        let state = match out.state {
            ServerState::Idle => STATE_IDLE,
            ServerState::Engaged => STATE_ENGAGED,
            ServerState::Hold => STATE_HOLD,
        };
        TeleopSample {
            row: Row {
                t_s: run_t,
                unix_s: None,
                master_angle_rad: Some(self.master_sensors.angle_rad),
                slave_reference_m: Some(out.reference_m),
                slave_position_m: Some(sensors.position_m),
                voltage_v: Some(applied),
                fe_n: Some(sensors.force_n),
                fh_n: Some(self.master_sensors.operator_force_n),
                kf_fe_received_n: Some(self.master_out.reflected_force_n),
                rendered_force_n: Some(self.master_out.rendered_force_n),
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
