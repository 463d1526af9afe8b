//! The teleoperated loop on virtual time: SimMaster + MasterSite at
//! `master.rate_hz`, SimStage + SlaveSite at `slave.rate_hz`, and the link
//! exchange at `link.rate_hz` in each direction through delay lines T1
//! (master -> slave) and T2 (slave -> master). No sleeping, and one
//! order of events whether the loop runs on one thread or, the master's
//! half apart, on two ([`Teleop::run_split`]):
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

use super::clock;
use super::cores;
use super::impaired::{Channel, LinkCounts, LinkImpairment};
use super::open_loop as conditioning;
use super::session_record::PassivityColumns;
use super::RunError;
use crate::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};
use crate::relay::impair::Dir;
use teleop_common::config::Config;
use teleop_common::control::passivity::PortEnergy;
use teleop_common::device::{StageDriver, StageSensors};
use teleop_common::hysteresis::{HysteresisModel, PiCompensator};
use teleop_common::protocol::messages::{HoldCause, ServerState};
use teleop_common::safety::{RoundTrip, SupervisorParams};
use teleop_common::site::master::{master_sample, MasterCycleOutputs, MasterSite};
use teleop_common::site::slave::{MasterSample, SlaveCycleInputs, SlavePhase, SlaveSite};
use teleop_world::stage::StageParams;
use teleop_world::{SimMaster, SimStage, WorldParams};

use rtrb::{Consumer, Producer, PushError, RingBuffer};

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
    /// Jitter, delay steps and loss beyond T1 and T2 (`run.link.*`),
    /// seeded by the world's seed.
    pub link: &'a LinkImpairment,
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

/// What the link carries master -> slave: the state, the handle port's
/// energies (DESIGN §13) and the send time [s] (the header's `sent_at_s`,
/// which the playout plays it by, eq. 13.16).
type MasterSent = (MasterSample, PortEnergy, f64);
/// Slave -> master: the cell force, the needle port's energies and the
/// send time [s].
type SlaveSent = (f64, PortEnergy, f64);

fn ns(seconds: f64) -> u64 {
    (seconds * 1e9).round() as u64
}

/// The master's half of the loop: the handle and its site. All it takes
/// from the slave is the force the link delivers.
struct MasterHalf {
    device: SimMaster,
    site: MasterSite,
    dt_s: f64,
    /// Latest master state, as the link would send it (None before the
    /// master's first accepted sample).
    sample: Option<MasterSample>,
    out: MasterCycleOutputs,
    /// What the slave's record row takes from the latest master sample.
    latest: MasterRecord,
}

/// What a slave sample's record takes from the master's latest sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
struct MasterRecord {
    angle_rad: f64,
    operator_force_n: f64,
    reflected_force_n: f64,
    rendered_force_n: f64,
    saturated: bool,
    /// The handle's true angle at the sample, before its torque acts [rad].
    true_angle_rad: f64,
}

impl MasterHalf {
    /// What the link sends at `t_ns`, if anything.
    #[inline]
    fn outgoing(&self, t_ns: u64) -> Option<MasterSent> {
        self.sample
            .map(|m| (m, self.site.port_energy(), t_ns as f64 * 1e-9))
    }

    /// What the link delivered by `t_ns`, the newest held; every force taken
    /// in on the way goes to the site's playout (a burst included, as a
    /// live loop drains its queue).
    #[inline]
    fn take(&mut self, link: &mut Channel<SlaveSent>, t_ns: u64) -> Option<SlaveSent> {
        let t = t_ns as f64 * 1e-9;
        let site = &mut self.site;
        link.receive_each(t_ns, |(fe, _, sent_s), _| site.receive_force(sent_s, t, fe))
    }

    /// One master sample at `t_ns` with what the link delivered.
    #[inline]
    fn step(&mut self, t_ns: u64, rx: Option<SlaveSent>) {
        let t = t_ns as f64 * 1e-9;
        // The playout has every force already (`take`).
        if let Some((_, e, _)) = rx {
            self.site.receive_energy(e);
        }
        let fe_rx = self.site.played_force(t, rx.map(|(fe, _, _)| fe));
        // The true angle at the sample (before the torque advances it). Not
        // truth(): it copies the whole state, on the 10 kHz path.
        let true_angle_rad = self.device.motor().state().angle_rad;
        let (sensors, out, _) =
            master_sample(&mut self.site, &mut self.device, t, fe_rx, self.dt_s);
        if !out.refused {
            self.sample = Some(MasterSample {
                theta_rad: out.theta_rad,
                theta_dot_rad_s: out.theta_dot_rad_s,
                theta_ddot_rad_s2: out.theta_ddot_rad_s2,
            });
        }
        self.latest = MasterRecord {
            angle_rad: sensors.angle_rad,
            operator_force_n: sensors.operator_force_n,
            reflected_force_n: out.reflected_force_n,
            rendered_force_n: out.rendered_force_n,
            saturated: out.saturated,
            true_angle_rad,
        };
        self.out = out;
    }
}

/// The slave's half: the stage, its site and the session's lifecycle. All
/// it takes from the master is the state the link delivers (and, for the
/// record only, the master's latest sample).
#[derive(Clone)]
struct SlaveHalf {
    stage: SimStage,
    site: SlaveSite<PiCompensator>,
    dt_s: f64,
    period_ns: u64,
    /// Site clock of run time 0 [ns].
    session_start_ns: u64,
    /// The limits the handshake certified for T1 + T2.
    limits: SupervisorParams,
    /// Latest cell force for the link, the port force of DESIGN eq. 13.3
    /// with the passivity layer [N].
    fe_latest_n: f64,
    /// The slave has engaged the session: its states carry the session's
    /// token, so the master takes their force.
    in_session: bool,
    /// Arrival of the last master state the slave took [ns].
    seen_arrival_ns: Option<u64>,
    rtt_s: f64,
    kp_m_per_rad: f64,
    offset_m: f64,
    punctured_at_s: Option<f64>,
    hold: Option<(f64, HoldCause)>,
    /// How parking ended, before the session.
    parking: Parked,
}

/// When each event comes next [ns]. Events are taken in time order; at
/// equal times the master first, then the link's sends, then the slave.
#[derive(Debug, Clone, Copy)]
struct Schedule {
    slave_period_ns: u64,
    master_period_ns: u64,
    link_period_ns: u64,
    next_slave_ns: u64,
    next_master_ns: u64,
    next_link_ns: u64,
}

/// The whole teleoperator, advanced one slave sample at a time
/// ([`Teleop::step`]), or a session's worth at once with the master's half
/// on a second core ([`Teleop::run_split`]): the same events in the same
/// order either way.
pub struct Teleop {
    master: MasterHalf,
    slave: SlaveHalf,
    m2s: Channel<MasterSent>,
    s2m: Channel<SlaveSent>,
    sched: Schedule,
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

/// Everything a slave's conditioning and parking depend on: two setups
/// with equal inputs park the same stage the same way, bit for bit.
#[derive(Debug, Clone, PartialEq)]
struct ParkInputs {
    /// The config without its `[world]` (the stage and the seed below are
    /// what parking takes of the world; the cell must be unreached).
    config: Config,
    stage: StageParams,
    seed: u64,
    model: HysteresisModel,
    /// T1 + T2 [s].
    rtt_s: f64,
    /// The largest round trip the link can take, which the site's limits
    /// are certified for (`run.link.*`) [s].
    certified_rtt_s: f64,
    start_position_m: f64,
    park_s: f64,
    conditioning_peak_v: f64,
}

impl ParkInputs {
    fn of(s: &TeleopSetup) -> Result<ParkInputs, RunError> {
        for (name, d) in [("--t1", s.t1_s), ("--t2", s.t2_s)] {
            if !(d.is_finite() && (0.0..=10.0).contains(&d)) {
                return Err(RunError::Setting {
                    key: name.into(),
                    why: format!("{d} s: must be a delay in [0, 10] s"),
                });
            }
        }
        s.world.validate().map_err(|e| RunError::World {
            context: "world".into(),
            error: e,
        })?;
        let safety = &s.config.slave.safety;
        if !(safety.travel_min_m..=safety.travel_max_m).contains(&s.start_position_m) {
            return Err(RunError::Setting {
                key: "run.start_position_m".into(),
                why: format!(
                    "{} m is outside the allowed travel {}..{} m (slave.safety)",
                    s.start_position_m, safety.travel_min_m, safety.travel_max_m
                ),
            });
        }
        // The world's keys are compared as the parts parking uses.
        let config = Config {
            world: Default::default(),
            ..s.config.clone()
        };
        Ok(ParkInputs {
            config,
            stage: s.world.stage.clone(),
            seed: s.world.seed,
            model: s.model.clone(),
            rtt_s: s.t1_s + s.t2_s,
            // An impaired link is certified for the largest round trip it
            // can take, as a handshake for the bound the link declares.
            certified_rtt_s: s.link.worst_round_trip_s(s.t1_s, s.t2_s),
            start_position_m: s.start_position_m,
            park_s: s.park_s,
            // The cycle stops short of the cell (open_loop::conditioning_peak_v).
            conditioning_peak_v: conditioning::conditioning_peak_v(s.model, s.world)?,
        })
    }
}

/// A slave half conditioned and parked, ready for its session, with what
/// it was parked from.
#[derive(Clone)]
struct ParkedSlave {
    slave: SlaveHalf,
    /// Site clock at which the session starts [ns].
    start_ns: u64,
    from: ParkInputs,
}

impl ParkedSlave {
    /// Build the stage and the slave site, condition the fresh stage and
    /// park it at the start position through the site's lifecycle.
    fn park(s: &TeleopSetup, from: ParkInputs) -> Result<ParkedSlave, RunError> {
        let cfg = s.config;
        let stage = SimStage::new(&s.world.stage, &s.world.cell, s.world.seed).map_err(|e| {
            RunError::World {
                context: "world".into(),
                error: e,
            }
        })?;
        let rtt_s = from.rtt_s;
        let certified = cfg.certified_delay_s(Some(from.certified_rtt_s));
        let slave_site =
            SlaveSite::new(cfg.slave_site_params(certified), s.model.compensator(0.0)?)?;
        let slave_period_ns = ns(1.0 / cfg.slave.rate_hz);
        let mut slave = SlaveHalf {
            stage,
            site: slave_site,
            dt_s: slave_period_ns as f64 * 1e-9,
            period_ns: slave_period_ns,
            session_start_ns: 0,
            limits: cfg.supervisor_params(certified),
            fe_latest_n: 0.0,
            in_session: false,
            seen_arrival_ns: None,
            rtt_s,
            kp_m_per_rad: cfg.scaling.position,
            offset_m: 0.0,
            punctured_at_s: None,
            hold: None,
            parking: Parked::Settled,
        };
        let start_ns = slave.park(
            s.start_position_m,
            conditioning::conditioning(from.conditioning_peak_v),
            s.park_s,
        )?;
        Ok(ParkedSlave {
            slave,
            start_ns,
            from,
        })
    }
}

/// Parked slaves kept to start later sessions from (the termination lab's
/// cases differ only in the hand and the cell, so a handful of parkings
/// serve a hundred sessions). A session started from here is the session
/// [`Teleop::new`] would build, bit for bit: a parked slave is reused only
/// for equal [`ParkInputs`] and only where its needle never reached the new
/// cell (`sim/tests/lab_batch.rs` checks both ways).
#[derive(Default)]
pub struct ParkCache {
    parked: std::sync::Mutex<Vec<ParkedSlave>>,
}

impl ParkCache {
    /// Parkings made so far (each kept).
    pub fn parkings(&self) -> usize {
        self.parked
            .lock()
            .unwrap_or_else(|poisoned| poisoned.into_inner())
            .len()
    }

    /// [`Teleop::new`], from a kept parking where one fits.
    pub fn teleop(&self, s: &TeleopSetup) -> Result<Teleop, RunError> {
        let from = ParkInputs::of(s)?;
        let lock = || {
            self.parked
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner())
        };
        let kept = lock()
            .iter()
            .find(|p| p.from == from && p.slave.stage.could_have_had(&s.world.cell))
            .cloned();
        if let Some(mut p) = kept {
            let replaced = p.slave.stage.replace_unreached_cell(&s.world.cell);
            if let Ok(true) = replaced {
                return Teleop::from_parked(p, s);
            }
            // Not reusable after all: park anew (which reports a bad cell).
        }
        let p = ParkedSlave::park(s, from)?;
        lock().push(p.clone());
        Teleop::from_parked(p, s)
    }
}

impl Teleop {
    /// Build both sites and the world; condition the fresh stage and park
    /// it at `start_position_m` through the slave site's lifecycle; then
    /// start the session at run time 0 as an accepted handshake would, with
    /// the supervisor limits certified for T1 + T2. The slave engages on
    /// the first master state that arrives.
    pub fn new(s: &TeleopSetup) -> Result<Teleop, RunError> {
        let from = ParkInputs::of(s)?;
        Teleop::from_parked(ParkedSlave::park(s, from)?, s)
    }

    /// The session of `s` from a slave already parked by the same inputs,
    /// its stage given `s`'s cell (which parking never reached).
    fn from_parked(p: ParkedSlave, s: &TeleopSetup) -> Result<Teleop, RunError> {
        let cfg = s.config;
        let master =
            SimMaster::new(&s.world.master, &s.world.operator, s.world.seed).map_err(|e| {
                RunError::World {
                    context: "world".into(),
                    error: e,
                }
            })?;
        let master_site = MasterSite::new(cfg.master_site_params())?;
        let master_period_ns = ns(1.0 / cfg.master.rate_hz);
        let link_period_ns = ns(1.0 / cfg.link.rate_hz);
        let start_ns = p.start_ns;
        Ok(Teleop {
            master: MasterHalf {
                latest: MasterRecord {
                    true_angle_rad: master.truth().angle_rad,
                    ..MasterRecord::default()
                },
                device: master,
                site: master_site,
                dt_s: master_period_ns as f64 * 1e-9,
                sample: None,
                out: MasterCycleOutputs::default(),
            },
            m2s: Channel::new(
                s.link,
                s.world.seed,
                Dir::C2s,
                s.t1_s,
                start_ns,
                link_period_ns,
            ),
            s2m: Channel::new(
                s.link,
                s.world.seed,
                Dir::S2c,
                s.t2_s,
                start_ns,
                link_period_ns,
            ),
            sched: Schedule {
                slave_period_ns: p.slave.period_ns,
                master_period_ns,
                link_period_ns,
                next_slave_ns: start_ns,
                next_master_ns: start_ns,
                next_link_ns: start_ns,
            },
            slave: p.slave,
        })
    }

    /// How parking ended before the session.
    pub fn parking(&self) -> Parked {
        self.slave.parking
    }

    /// After the run: shut the slave down through the site's ramp (Hold
    /// Shutdown, the safe position, then 0 V), not recorded. Returns
    /// whether it ramped down within the site's bound.
    pub fn shut_down(&mut self) -> bool {
        self.slave.shut_down(self.sched.next_slave_ns)
    }

    /// kp [m/rad].
    pub fn kp_m_per_rad(&self) -> f64 {
        self.slave.kp_m_per_rad
    }
    /// xr = kp theta + offset_m: the offset fixed at engagement [m].
    pub fn offset_m(&self) -> f64 {
        self.slave.offset_m
    }
    /// Run time of the next slave sample [s].
    pub fn time_s(&self) -> f64 {
        (self.sched.next_slave_ns - self.slave.session_start_ns) as f64 * 1e-9
    }
    /// The sites' clock at run time 0 [s]: the stage's conditioning and
    /// parking before it.
    pub fn session_start_s(&self) -> f64 {
        self.slave.session_start_ns as f64 * 1e-9
    }
    /// Sample periods of the slave and the master [s].
    pub fn periods_s(&self) -> (f64, f64) {
        (self.slave.dt_s, self.master.dt_s)
    }
    /// When the membrane broke (run time) [s].
    pub fn punctured_at_s(&self) -> Option<f64> {
        self.slave.punctured_at_s
    }
    /// When and why the slave first went to Hold.
    pub fn hold(&self) -> Option<(f64, HoldCause)> {
        self.slave.hold
    }
    pub fn slave_site(&self) -> &SlaveSite<PiCompensator> {
        &self.slave.site
    }
    pub fn master_site(&self) -> &MasterSite {
        &self.master.site
    }
    pub fn stage(&self) -> &SimStage {
        &self.slave.stage
    }
    pub fn master(&self) -> &SimMaster {
        &self.master.device
    }
    /// The master's latest outputs.
    pub fn master_out(&self) -> &MasterCycleOutputs {
        &self.master.out
    }
    /// What the impaired link did with its messages, master -> slave and
    /// back (None on the constant delay line).
    pub fn link_counts(&self) -> Option<(LinkCounts, LinkCounts)> {
        self.m2s.counts().zip(self.s2m.counts())
    }

    /// Run every event up to and including the next slave sample.
    #[inline]
    pub fn step(&mut self) -> TeleopSample {
        let s = &mut self.sched;
        loop {
            let t = s.next_slave_ns.min(s.next_master_ns).min(s.next_link_ns);
            if s.next_master_ns == t {
                let fe_rx = self.master.take(&mut self.s2m, t);
                self.master.step(t, fe_rx);
                s.next_master_ns += s.master_period_ns;
            } else if s.next_link_ns == t {
                if let Some(m) = self.master.outgoing(t) {
                    // Echoing the newest slave state it holds (impaired
                    // link: the slave measures the round trip from it).
                    self.m2s.send(t, m, self.s2m.echo());
                }
                if let Some(fe) = self.slave.outgoing(t) {
                    self.s2m.send(t, fe, None);
                }
                s.next_link_ns += s.link_period_ns;
            } else {
                let master = self.slave.take(&mut self.m2s, t);
                let arrival = self.m2s.latest_arrival_ns();
                let rtt = self.m2s.round_trip(self.slave.rtt_s);
                let part = self.slave.step(t, master, arrival, rtt);
                s.next_slave_ns += s.slave_period_ns;
                return part.with_master(&self.master.latest, self.slave.kp_m_per_rad);
            }
        }
    }

    /// `n` slave samples, each handed to `sink` in order, with the master's
    /// half on a second thread: the same events in the same order as `n`
    /// calls of [`Teleop::step`], so the same samples bit for bit, and the
    /// loop left in the same state.
    ///
    /// The halves meet where the live loops do, at the link: each link
    /// instant the master puts its state on one ring and the slave its
    /// force on another. A half waits only for what the order of events
    /// says it must have: the slave at t for the states sent by t - T1, the
    /// master at t for the forces sent by t - T2 (before t). The record
    /// does not make the slave wait: it puts its part of each sample on a
    /// third ring, and the master's thread adds its own part (the master's
    /// sample at that time, kept in a short history) and hands the sample
    /// to `sink`. So at T1 = T2 = 0 the master waits once a link period
    /// for the slave's force, and the slave, the heavier half, never waits.
    ///
    /// Returns the CPU time the master's thread took [s], for
    /// `realtime_factor_cpu`.
    ///
    /// The halves meet on the constant delay line's schedule: with an
    /// impaired link (`run.link.*`, which `run.threads = 2` refuses) the
    /// samples are stepped on this thread instead, and 0 is returned.
    pub fn run_split<F: FnMut(&TeleopSample) + Send>(&mut self, n: usize, mut sink: F) -> f64 {
        if n == 0 {
            return 0.0;
        }
        let (Some(t1_ns), Some(t2_ns)) =
            (self.m2s.constant_delay_ns(), self.s2m.constant_delay_ns())
        else {
            for _ in 0..n {
                sink(&self.step());
            }
            return 0.0;
        };
        let Teleop {
            master,
            slave,
            m2s,
            s2m,
            sched,
        } = self;
        let sch = *sched;
        let end_ns = sch.next_slave_ns + (n as u64 - 1) * sch.slave_period_ns;
        // Sized so that no link send ever waits on a full ring: in flight
        // is at most the link's delay plus how far the master may run ahead
        // of the samples it has completed (its history) or behind them (the
        // sample ring), and a stalled send at the end would never be taken.
        let apart_ns =
            (HISTORY + SAMPLE_RING) as u64 * sch.master_period_ns.max(sch.slave_period_ns);
        let link_ring = ((t1_ns.max(t2_ns) + apart_ns) / sch.link_period_ns.max(1)) as usize + 4;
        let (mut m2s_tx, mut m2s_rx) = RingBuffer::<(u64, Option<MasterSent>)>::new(link_ring);
        let (mut s2m_tx, s2m_rx) = RingBuffer::<(u64, Option<SlaveSent>)>::new(link_ring);
        let (mut part_tx, part_rx) = RingBuffer::<SlavePart>::new(SAMPLE_RING);
        // The master at t has every force sent at L with L + T2 <= t, and at
        // T2 = 0 not the one sent at t itself (the master goes first).
        let t2_wait_ns = t2_ns.max(1);
        let kp = slave.kp_m_per_rad;

        // The slave's half stays where it is, the master's goes elsewhere
        // (`cores`).
        let placement = cores::split();
        let _stay = placement
            .as_ref()
            .map(|(here, _, allowed)| cores::Stay::on(here, *allowed));
        let elsewhere = placement.as_ref().map(|(_, elsewhere, _)| *elsewhere);
        let (next_master_ns, next_link_ns, master_cpu_s) = std::thread::scope(|scope| {
            let master_half = scope.spawn(move || {
                if let Some(cores) = elsewhere {
                    cores.enter();
                }
                let cpu_start_s = clock::thread_cpu_s();
                let mut rec = Completion {
                    parts: part_rx,
                    history: vec![master.latest; HISTORY],
                    before: master.latest,
                    first_master_ns: sch.next_master_ns,
                    master_period_ns: sch.master_period_ns,
                    done_ns: None,
                    first_slave_ns: sch.next_slave_ns,
                    slave_period_ns: sch.slave_period_ns,
                    total: n,
                    left: n,
                    kp,
                };
                let mut s2m_rx = s2m_rx;
                let (mut next_m, mut next_l, mut pulled_l) =
                    (sch.next_master_ns, sch.next_link_ns, sch.next_link_ns);
                let mut j = 0usize;
                loop {
                    if next_m <= next_l {
                        if next_m > end_ns {
                            break;
                        }
                        while pulled_l + t2_wait_ns <= next_m {
                            // Completing samples while it waits: the slave may
                            // wait for room on their ring.
                            let (at, fe) = rec.pop_completing(&mut s2m_rx, &mut sink);
                            if let Some(fe) = fe {
                                s2m.send(at, fe, None);
                            }
                            pulled_l += sch.link_period_ns;
                        }
                        // Sample j overwrites j - HISTORY: the samples that
                        // need it first.
                        rec.make_room(j, &mut sink);
                        let fe_rx = master.take(&mut *s2m, next_m);
                        master.step(next_m, fe_rx);
                        rec.history[j % HISTORY] = master.latest;
                        rec.done_ns = Some(next_m);
                        j += 1;
                        next_m += sch.master_period_ns;
                    } else {
                        if next_l > end_ns {
                            break;
                        }
                        push_waiting(&mut m2s_tx, (next_l, master.outgoing(next_l)));
                        next_l += sch.link_period_ns;
                        rec.complete_ready(&mut sink);
                    }
                }
                rec.complete_all(&mut sink);
                // The forces sent and not yet due: on the line, as after
                // `step`.
                while let Ok((at, fe)) = s2m_rx.pop() {
                    if let Some(fe) = fe {
                        s2m.send(at, fe, None);
                    }
                }
                (next_m, next_l, clock::thread_cpu_s() - cpu_start_s)
            });

            let (mut next_s, mut next_l, mut pulled_l) =
                (sch.next_slave_ns, sch.next_link_ns, sch.next_link_ns);
            for _ in 0..n {
                while next_l <= next_s {
                    push_waiting(&mut s2m_tx, (next_l, slave.outgoing(next_l)));
                    next_l += sch.link_period_ns;
                }
                while pulled_l + t1_ns <= next_s {
                    let (at, m) = pop_waiting(&mut m2s_rx);
                    if let Some(m) = m {
                        m2s.send(at, m, None);
                    }
                    pulled_l += sch.link_period_ns;
                }
                let state = slave.take(&mut *m2s, next_s);
                let arrival = m2s.latest_arrival_ns();
                let rtt = m2s.round_trip(slave.rtt_s);
                let part = slave.step(next_s, state, arrival, rtt);
                push_waiting(&mut part_tx, part);
                next_s += sch.slave_period_ns;
            }
            // Drop this half's ends, so that a master half that waits on
            // them (it never should) ends instead of hanging the join.
            drop((s2m_tx, part_tx));
            let out = match master_half.join() {
                Ok(out) => out,
                Err(panic) => std::panic::resume_unwind(panic),
            };
            while let Ok((at, m)) = m2s_rx.pop() {
                if let Some(m) = m {
                    m2s.send(at, m, None);
                }
            }
            debug_assert_eq!(out.1, next_l, "both halves took the same link instants");
            out
        });
        sched.next_slave_ns = end_ns + sch.slave_period_ns;
        sched.next_master_ns = next_master_ns;
        sched.next_link_ns = next_link_ns;
        master_cpu_s
    }
}

/// Master samples the master's thread keeps for the record: how far it may
/// run ahead of the slave samples it has completed.
const HISTORY: usize = 4096;
/// Slave samples in flight to the master's thread.
const SAMPLE_RING: usize = 2048;

/// The master's thread's side of the record in [`Teleop::run_split`]: the
/// slave's parts of the samples, completed with the master's sample at
/// each one's time, in order.
struct Completion {
    parts: Consumer<SlavePart>,
    /// Master sample j's record at `j % HISTORY`.
    history: Vec<MasterRecord>,
    /// The latest master sample before the first of this run.
    before: MasterRecord,
    first_master_ns: u64,
    master_period_ns: u64,
    /// Time of the latest master sample taken.
    done_ns: Option<u64>,
    first_slave_ns: u64,
    slave_period_ns: u64,
    /// Samples to complete, and still to complete.
    total: usize,
    left: usize,
    kp: f64,
}

impl Completion {
    /// The master's latest sample at `t_ns` (the master goes first at equal
    /// times).
    #[inline]
    fn master_at(&self, t_ns: u64) -> &MasterRecord {
        match t_ns.checked_sub(self.first_master_ns) {
            Some(d) => &self.history[(d / self.master_period_ns) as usize % HISTORY],
            None => &self.before,
        }
    }

    /// Whether the master has taken its sample for a slave sample at `t_ns`.
    #[inline]
    fn ready(&self, t_ns: u64) -> bool {
        t_ns < self.first_master_ns
            || self
                .done_ns
                .is_some_and(|d| t_ns < d + self.master_period_ns)
    }

    #[inline]
    fn complete<F: FnMut(&TeleopSample)>(&mut self, part: &SlavePart, sink: &mut F) {
        sink(&part.with_master(self.master_at(part.t_ns), self.kp));
        self.left -= 1;
    }

    /// Complete every sample on the ring whose master sample is taken.
    fn complete_ready<F: FnMut(&TeleopSample)>(&mut self, sink: &mut F) {
        while let Ok(part) = self.parts.peek() {
            if !self.ready(part.t_ns) {
                return;
            }
            let part = *part;
            let _ = self.parts.pop();
            self.complete(&part, sink);
        }
    }

    /// Before master sample `j` is taken: complete the samples that need
    /// sample `j - HISTORY`, whose slot it takes, waiting for them.
    fn make_room<F: FnMut(&TeleopSample)>(&mut self, j: usize, sink: &mut F) {
        let Some(oldest) = j.checked_sub(HISTORY) else {
            return;
        };
        // The samples before master sample `oldest + 1` need a slot that is
        // about to go. The next sample's time is known before it comes (the
        // slave's clock), so a master behind the slave never waits here for
        // a sample that needs no room: that sample may be the one the slave
        // can make only once this master sample is sent.
        let keep_from_ns = self.first_master_ns + (oldest as u64 + 1) * self.master_period_ns;
        while self.left > 0 && self.next_slave_ns() < keep_from_ns {
            let part = pop_waiting(&mut self.parts);
            self.complete(&part, sink);
        }
    }

    /// Time of the next sample to complete [ns].
    #[inline]
    fn next_slave_ns(&self) -> u64 {
        self.first_slave_ns + (self.total - self.left) as u64 * self.slave_period_ns
    }

    /// Take the next value of `rx`, completing samples while waiting for it.
    fn pop_completing<T, F: FnMut(&TeleopSample)>(
        &mut self,
        rx: &mut Consumer<T>,
        sink: &mut F,
    ) -> T {
        pop_waiting_doing(rx, || self.complete_ready(sink))
    }

    /// After the master's last sample: complete the rest, waiting for them.
    fn complete_all<F: FnMut(&TeleopSample)>(&mut self, sink: &mut F) {
        while self.left > 0 {
            let part = pop_waiting(&mut self.parts);
            self.complete(&part, sink);
        }
    }
}

/// Polls of a ring a half spins before it yields its core. A link period
/// of the other half takes a few microseconds, so a half that waits
/// usually waits that long; spinning about ten times longer (one poll is
/// tens of nanoseconds) before yielding keeps a quiet machine's handoffs
/// at cache speed, while a half whose peer lost its core (a busy machine)
/// gives its own up instead of burning it.
const SPINS_BEFORE_YIELD: u32 = 2048;

/// Wait for the other half: spin, then yield the core between polls.
#[inline]
fn wait(polls: &mut u32) {
    if *polls < SPINS_BEFORE_YIELD {
        *polls += 1;
        std::hint::spin_loop();
    } else {
        std::thread::yield_now();
    }
}

/// Take the next value from the other half, waiting for it.
fn pop_waiting<T>(rx: &mut Consumer<T>) -> T {
    pop_waiting_doing(rx, || {})
}

/// Take the next value from the other half, doing `meanwhile` between
/// polls while it is not there.
#[inline]
fn pop_waiting_doing<T>(rx: &mut Consumer<T>, mut meanwhile: impl FnMut()) -> T {
    let mut polls = 0;
    loop {
        if let Ok(v) = rx.pop() {
            return v;
        }
        if rx.is_abandoned() {
            // It may have put the value just before it ended.
            if let Ok(v) = rx.pop() {
                return v;
            }
            panic!("the other half of the loop ended before sending what this half needs");
        }
        meanwhile();
        wait(&mut polls);
    }
}

/// Put a value for the other half, waiting for room.
fn push_waiting<T>(tx: &mut Producer<T>, mut v: T) {
    let mut polls = 0;
    loop {
        match tx.push(v) {
            Ok(()) => return,
            Err(PushError::Full(back)) => v = back,
        }
        if tx.is_abandoned() {
            panic!("the other half of the loop ended while this half waited to send");
        }
        wait(&mut polls);
    }
}

impl SlaveHalf {
    /// What the link delivered by `t_ns`, the newest held; every master
    /// state taken in on the way goes to the site's playout.
    #[inline]
    fn take(&mut self, link: &mut Channel<MasterSent>, t_ns: u64) -> Option<MasterSent> {
        let site = &mut self.site;
        link.receive_each(t_ns, |(m, _, sent_s), at_ns| {
            site.receive_master(sent_s, at_ns as f64 * 1e-9, m)
        })
    }

    /// What the slave puts on the link at `t_ns`: its latest measured
    /// force, once the session is engaged.
    #[inline]
    fn outgoing(&self, t_ns: u64) -> Option<SlaveSent> {
        self.in_session.then(|| {
            (
                self.fe_latest_n,
                self.site.port_energy(),
                t_ns as f64 * 1e-9,
            )
        })
    }

    /// The slave alone (no session, no link) from its first sample: the
    /// conditioning cycle, then parking until the site is ready, within
    /// `park_s` beyond the cycle and the ramp's own travel time (the ramp
    /// runs at the Hold speed, so a far target takes longer by design).
    /// Returns the site clock at which the session starts [ns].
    fn park(
        &mut self,
        target_m: f64,
        cycle: teleop_common::site::ramp::Conditioning,
        park_s: f64,
    ) -> Result<u64, RunError> {
        let sensors = self.stage.read(0.0);
        self.site.start(target_m, Some(cycle), &sensors)?;
        let ramp_s = (target_m - sensors.position_m).abs() / self.site.params().hold_ramp_m_per_s;
        let limit_ns = ns(cycle.duration_s + ramp_s + park_s);
        let mut t_ns = 0u64;
        while !self.site.is_ready(t_ns as f64 * 1e-9) {
            if t_ns > limit_ns && matches!(self.site.phase(), SlavePhase::Parking { .. }) {
                // Moving but never settled: the controller rings.
                self.parking = Parked::TimedOut {
                    position_m: self.stage.plant().state().position_m,
                    bound_s: limit_ns as f64 * 1e-9,
                };
                break;
            }
            if t_ns > limit_ns || self.site.phase() == SlavePhase::Hold {
                return Err(RunError::NotParked {
                    why: format!(
                        "the stage did not park at {target_m} m within {park_s} s after its \
                         {ramp_s:.3} s ramp (site {:?}, cause {:?})",
                        self.site.phase(),
                        self.site.cause()
                    ),
                    cause: self.site.cause(),
                });
            }
            self.alone(t_ns);
            t_ns += self.period_ns;
        }
        self.session_start_ns = t_ns;
        Ok(t_ns)
    }

    /// One slave sample without a session: nothing from the master.
    fn alone(&mut self, t_ns: u64) -> f64 {
        let t = t_ns as f64 * 1e-9;
        let sensors = self.stage.read(t);
        let out = self.site.step(
            &SlaveCycleInputs {
                now_s: t,
                sensors,
                master: None,
                master_sent_at_s: None,
                last_master_rx_s: None,
                peer_alive: true,
                round_trip: None,
            },
            self.dt_s,
        );
        self.stage.write_voltage(out.voltage_v, self.dt_s)
    }

    /// Shut down from `t_ns` through the site's ramp; whether it ramped
    /// down within the site's bound.
    fn shut_down(&mut self, t_ns: u64) -> bool {
        let sensors = self.stage.read(t_ns as f64 * 1e-9);
        self.site.shutdown(t_ns as f64 * 1e-9, &sensors);
        let mut t_ns = t_ns;
        loop {
            if let SlavePhase::Off { ramped_down } = self.site.phase() {
                return ramped_down;
            }
            self.alone(t_ns);
            t_ns += self.period_ns;
        }
    }

    /// One slave sample at `t_ns` with the latest master state the link
    /// delivered, when it arrived and the round trip it measures: the
    /// slave's part of the sample.
    #[inline]
    fn step(
        &mut self,
        t_ns: u64,
        rx: Option<MasterSent>,
        arrival: Option<u64>,
        round_trip: Option<RoundTrip>,
    ) -> SlavePart {
        if let Some((_, e, _)) = rx {
            self.site.receive_energy(e);
        }
        let master = rx.map(|(m, _, _)| m);
        let t = t_ns as f64 * 1e-9;
        let run_t = (t_ns - self.session_start_ns) as f64 * 1e-9;
        let sensors: StageSensors = self.stage.read(t);
        if let (Some(state), true) = (master, arrival != self.seen_arrival_ns) {
            self.seen_arrival_ns = arrival;
            // The first master state of the session engages, once parked
            // (as the live server's loop does).
            let parking = matches!(
                self.site.phase(),
                SlavePhase::Idle | SlavePhase::Conditioning { .. } | SlavePhase::Parking { .. }
            );
            if !self.in_session
                && (!parking || self.parking != Parked::Settled || self.site.is_ready(t))
            {
                self.site.engage(t, self.limits, &sensors, state);
                self.in_session = true;
                self.offset_m = sensors.position_m - self.kp_m_per_rad * state.theta_rad;
            }
        }
        let true_position_m = self.stage.plant().state().position_m;
        let cell_force_n = self.stage.cell().state().force_n;
        let inputs = SlaveCycleInputs {
            now_s: t,
            sensors,
            master: master.filter(|_| self.in_session),
            master_sent_at_s: rx.map(|(_, _, sent_s)| sent_s).filter(|_| self.in_session),
            last_master_rx_s: arrival.filter(|_| self.in_session).map(|a| a as f64 * 1e-9),
            peer_alive: true,
            // On the constant line every master state echoes a newer slave
            // state: a fresh round trip of T1 + T2 at each arrival
            // (`Channel::round_trip`).
            round_trip: round_trip.filter(|_| self.in_session),
        };
        let out = self.site.step(&inputs, self.dt_s);
        let applied = self.stage.write_voltage(out.voltage_v, self.dt_s);
        self.fe_latest_n = out.channel_force_n;
        if self.punctured_at_s.is_none() && self.stage.cell().state().punctured {
            self.punctured_at_s = Some(run_t);
        }
        if self.hold.is_none() && out.state == ServerState::Hold {
            self.hold = out.cause.map(|c| (run_t, c));
        }
        SlavePart {
            t_ns,
            run_t_s: run_t,
            reference_m: out.reference_m,
            position_m: sensors.position_m,
            voltage_v: applied,
            fe_n: sensors.force_n,
            s_m_per_s: out.s_m_per_s,
            pest_n: out.pest_n,
            true_position_m,
            cell_force_n,
            offset_m: self.offset_m,
            state: match out.state {
                ServerState::Idle => STATE_IDLE,
                ServerState::Engaged => STATE_ENGAGED,
                ServerState::Hold => STATE_HOLD,
            },
            engaged: out.state == ServerState::Engaged,
            saturated: out.saturated,
            // The live loops' mapping (`Row::with_passivity`), kept compact.
            passivity: self
                .site
                .passivity_state()
                .and_then(|p| PassivityColumns::of_row(&Row::default().with_passivity(Some(&p)))),
        }
    }
}

/// A slave sample before the master's part of its record is added.
#[derive(Debug, Clone, Copy)]
struct SlavePart {
    t_ns: u64,
    run_t_s: f64,
    reference_m: f64,
    position_m: f64,
    voltage_v: f64,
    fe_n: f64,
    s_m_per_s: f64,
    pest_n: f64,
    true_position_m: f64,
    cell_force_n: f64,
    /// xr = kp theta + offset_m, fixed at engagement [m].
    offset_m: f64,
    state: u8,
    engaged: bool,
    saturated: bool,
    /// The slave site's passivity layer, when on.
    passivity: Option<PassivityColumns>,
}

impl SlavePart {
    /// The whole sample, with `m` the master's latest sample at its time.
    #[inline]
    fn with_master(&self, m: &MasterRecord, kp_m_per_rad: f64) -> TeleopSample {
        let row = Row {
            t_s: self.run_t_s,
            unix_s: None,
            master_angle_rad: Some(m.angle_rad),
            slave_reference_m: Some(self.reference_m),
            slave_position_m: Some(self.position_m),
            voltage_v: Some(self.voltage_v),
            fe_n: Some(self.fe_n),
            fh_n: Some(m.operator_force_n),
            kf_fe_received_n: Some(m.reflected_force_n),
            rendered_force_n: Some(m.rendered_force_n),
            s_m_per_s: Some(self.s_m_per_s),
            pest_n: Some(self.pest_n),
            state: Some(self.state),
            true_position_m: Some(self.true_position_m),
            ..Row::default()
        };
        TeleopSample {
            row: match self.passivity {
                Some(p) => p.fill(row),
                None => row,
            },
            engaged: self.engaged,
            saturated: self.saturated,
            master_saturated: m.saturated,
            master_scaled_m: kp_m_per_rad * m.true_angle_rad + self.offset_m,
            cell_force_n: self.cell_force_n,
        }
    }
}
