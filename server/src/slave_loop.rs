//! The slave loop: one tick per stage sample on its own thread, talking to
//! the async side only through lock-free handoffs and atomics, never waiting
//! on the network.
//!
//! Per tick: read the stage; take the handoffs (an accepted handshake, an
//! operator hold, the shutdown flag, the newest master state); step the
//! slave site (`teleop_common::site::slave`: its lifecycle, SMCPE under the
//! supervisor); write the voltage; every link period hand a `SlaveState` to
//! the publisher; push a record row; publish a snapshot for status and
//! summary.
//!
//! The lifecycle is the site's ([`SlavePhase`]): parking at the safe
//! position (reported Idle) until the first session, a session (Engaged,
//! or Hold with its cause) that engages on the first master message of an
//! accepted handshake once parked, and the shutdown ramp (Ctrl-C, SIGTERM,
//! --duration: Hold with cause Shutdown, the safe position, then 0 V at the
//! slew limit, bounded in time), after which the loop ends. Only a new
//! handshake engages again.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use teleop_common::config::Config;
use teleop_common::control::passivity::PassivityState;
use teleop_common::device::StageSensors;
use teleop_common::hysteresis::PiCompensator;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{HoldCause, MasterState, ServerState, SlaveState};
use teleop_common::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};
use teleop_common::safety::{RoundTripTracker, SupervisorParams};
use teleop_common::site::figures::HoldLog;
use teleop_common::site::ramp::Conditioning;
use teleop_common::site::slave::{MasterSample, SlaveCycleInputs, SlavePhase, SlaveSite};
use teleop_net::handoff::{LatestReader, LatestWriter, QueueReader, QueueWriter};
use teleop_net::pubsub::Received;
use teleop_net::record::RowSink;
use teleop_net::rt_loop::{Flow, Tick};

pub use teleop_common::site::figures::{HoldEvent, SessionFigures, MAX_HOLD_EVENTS};
pub use teleop_common::site::ramp::{SETTLE_TIME_S, SETTLE_TOLERANCE_M};

/// The stage driver trait the loop runs on (it lives with the registry).
pub use crate::drivers::ServerStage;

/// Set by the async side, read by the loop every tick.
#[derive(Debug)]
pub struct LoopFlags {
    /// Stop: hold (Shutdown), ramp down, end the loop.
    pub shutdown: AtomicBool,
    /// The session holder's liveliness token is present.
    pub peer_alive: AtomicBool,
}

impl Default for LoopFlags {
    fn default() -> Self {
        Self {
            shutdown: AtomicBool::new(false),
            peer_alive: AtomicBool::new(false),
        }
    }
}

/// A handshake was accepted: engage on the first master message that carries
/// `token`, with the limits the handshake certified.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct EngageCommand {
    pub token: u64,
    pub limits: SupervisorParams,
    /// When it was accepted [s, loop clock]; it expires after
    /// [`SlaveLoopParams::first_message_timeout_s`].
    pub accepted_at_s: f64,
}

/// The operator asked for a hold (an `OperatorCommand` that the async side
/// checked against the current session): applied on the next tick if the
/// loop is still in session `token`; ignored otherwise.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OperatorHold {
    pub token: u64,
}

/// What the loop shows the async side (status, summary), every link period.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Snapshot {
    /// Loop time [s since the first tick].
    pub t_s: f64,
    pub state: ServerState,
    pub cause: Option<HoldCause>,
    /// Token of the current session, if any.
    pub token: Option<u64>,
    pub stopping: bool,
    /// Parked and settled, or past parking: handshakes can engage.
    pub ready: bool,
    pub position_m: f64,
    pub reference_m: f64,
    pub force_n: f64,
    pub voltage_v: f64,
    /// Figures of the current (or last) session, in loop time.
    pub session: SessionFigures,
    pub sessions: u64,
    pub hold_events: u64,
    /// Checks that started to trip while holding (DESIGN eq. 10.13).
    pub hold_alarms: u64,
    /// Samples whose inputs the controller refused (NaN, inf).
    pub refused_samples: u64,
    /// Accepted handshakes whose first master message never came.
    pub expired_engagements: u64,
    /// Master messages of another token that reached the loop (sent before
    /// a session switch).
    pub stale_messages: u64,
    /// The passivity layer of the current (or last) session (DESIGN §13);
    /// None with `passivity.mode = off`.
    pub passivity: Option<PassivityState>,
}

/// What the loop hands over when it ends.
#[derive(Debug, Clone, PartialEq)]
pub struct FinalReport {
    pub last: Snapshot,
    pub holds: Vec<HoldEvent>,
    /// The stage reached the safe position and 0 V before the time bound.
    pub ramped_down: bool,
    /// Loop ticks run.
    pub ticks: u64,
    /// Loop time of the last tick [s].
    pub elapsed_s: f64,
}

/// Fixed parameters of the loop.
#[derive(Debug, Clone)]
pub struct SlaveLoopParams {
    pub cfg: Config,
    /// Ticks per SlaveState message: slave.rate_hz / link.rate_hz, rounded.
    pub link_every: u64,
    /// An accepted handshake expires if no master message with its token
    /// arrives within this [s].
    pub first_message_timeout_s: f64,
    /// Where the stage parks before the first session [m]: the safe
    /// position.
    pub park_position_m: f64,
    /// An open-loop conditioning cycle before parking, if any (none live:
    /// the server does not know what is in front of the needle).
    pub conditioning: Option<Conditioning>,
}

impl SlaveLoopParams {
    pub fn new(cfg: Config) -> Self {
        let link_every = (cfg.slave.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64;
        Self {
            link_every,
            first_message_timeout_s: 3.0,
            park_position_m: cfg.slave.safety.hold_position_m,
            conditioning: None,
            cfg,
        }
    }
}

/// What the slave site follows of a master state.
fn sample_of(m: &MasterState) -> MasterSample {
    MasterSample {
        theta_rad: m.theta_rad,
        theta_dot_rad_s: m.theta_dot_rad_s,
        theta_ddot_rad_s2: m.theta_ddot_rad_s2,
    }
}

/// The loop's ends of the handoffs.
pub struct LoopIo {
    pub master_rx: LatestReader<Received<MasterState>>,
    /// Every master state the subscriber took, in arrival order and those
    /// that came out of order included, when the playout is on
    /// (`StateSubscriber::tap`): a burst between two ticks reaches it
    /// whole. None: the playout plays the newest of each tick.
    pub master_all: Option<QueueReader<Received<MasterState>>>,
    pub commands: LatestReader<EngageCommand>,
    /// Operator hold requests (from the command queryable).
    pub operator: LatestReader<OperatorHold>,
    /// Outgoing slave states, in order, to the publisher's pump.
    pub slave_tx: QueueWriter<SlaveState>,
    pub snapshot_tx: LatestWriter<Snapshot>,
    pub final_tx: LatestWriter<FinalReport>,
    pub flags: Arc<LoopFlags>,
    pub record: Option<RowSink<Row>>,
}

/// The loop body. Built on the async side, moved into the loop thread.
pub struct SlaveLoop<D: ServerStage> {
    p: SlaveLoopParams,
    site: SlaveSite<PiCompensator>,
    stage: D,
    io: LoopIo,
    started: bool,
    /// Token of the current session (None before the first; kept through
    /// its Hold until a new one engages).
    session_token: Option<u64>,
    pending: Option<EngageCommand>,
    headers: HeaderBuilder,
    /// UNIX time minus the loop clock [s], for the records' `unix_s`.
    unix_offset_s: Option<f64>,
    t0_s: Option<f64>,
    last_master_rx_s: Option<f64>,
    /// `sent_at_s` of the state the session engaged on: the tap's older
    /// states are not played.
    engaged_sent_at_s: f64,
    /// The latest fresh round trip of the master's echoes.
    round_trip: RoundTripTracker,
    last_theta_rad: f64,
    last_fh_n: f64,
    voltage_v: f64,
    reference_m: f64,
    s_m_per_s: f64,
    pest_n: f64,
    session: SessionFigures,
    sessions: u64,
    holds: HoldLog,
    expired: u64,
    stale: u64,
    last_reported: ServerState,
    ticks: u64,
    last_snapshot: Option<Snapshot>,
}

impl<D: ServerStage> SlaveLoop<D> {
    pub fn new(p: SlaveLoopParams, site: SlaveSite<PiCompensator>, stage: D, io: LoopIo) -> Self {
        Self {
            p,
            voltage_v: site.voltage_v(),
            site,
            stage,
            io,
            started: false,
            session_token: None,
            pending: None,
            headers: HeaderBuilder::new(),
            unix_offset_s: None,
            t0_s: None,
            last_master_rx_s: None,
            engaged_sent_at_s: f64::INFINITY,
            round_trip: RoundTripTracker::default(),
            last_theta_rad: 0.0,
            last_fh_n: 0.0,
            reference_m: 0.0,
            s_m_per_s: 0.0,
            pest_n: 0.0,
            session: SessionFigures::default(),
            sessions: 0,
            holds: HoldLog::default(),
            expired: 0,
            stale: 0,
            last_reported: ServerState::Idle,
            ticks: 0,
            last_snapshot: None,
        }
    }

    /// Stamp outgoing slave states with wall-clock send times
    /// (`Clock::unix_offset_s` of the loop clock) so the client measures T2.
    pub fn with_unix_offset(mut self, unix_offset_s: Option<f64>) -> Self {
        self.headers = HeaderBuilder::new().with_unix_offset(unix_offset_s);
        self.unix_offset_s = unix_offset_s;
        self
    }

    /// One tick of the loop (the `spawn_loop` body): read, handoffs, site,
    /// write, publish.
    pub fn tick(&mut self, tick: &Tick) -> Flow {
        let now = tick.now_s;
        let t0 = *self.t0_s.get_or_insert(now);
        let t = now - t0;
        // The controllers' sample time is the nominal period: filters run at
        // slave.rate_hz and every voltage step stays within slew x period,
        // even after a late tick. A simulated stage advances the same.
        let dt = tick.period_s;
        self.ticks += 1;
        let sensors = self.stage.read(now);
        if !self.started {
            self.started = true;
            // The park position is the config's safe position (validated
            // with the config) unless a caller set another: one the site
            // refuses leaves it Idle, holding its voltage and never ready,
            // so every handshake expires; say so once.
            if let Err(e) = self
                .site
                .start(self.p.park_position_m, self.p.conditioning, &sensors)
            {
                tracing::error!("the stage cannot park: {e}");
            }
        }
        let master = self.take_handoffs(now, &sensors);
        self.drain_master_tap();
        let out = self.site.step(
            &SlaveCycleInputs {
                now_s: now,
                sensors,
                master: master.map(|(m, _)| m),
                master_sent_at_s: master.map(|(_, sent_s)| sent_s),
                last_master_rx_s: self.last_master_rx_s,
                peer_alive: self.io.flags.peer_alive.load(Ordering::Relaxed),
                round_trip: self.round_trip.latest(),
            },
            dt,
        );
        let applied = self.stage.write_voltage(out.voltage_v, dt);
        self.voltage_v = applied;
        self.reference_m = out.reference_m;
        self.s_m_per_s = out.s_m_per_s;
        self.pest_n = out.pest_n;
        let (state, cause) = (out.state, out.cause);
        self.account(t, now, &sensors, state, cause);
        let flow = if matches!(self.site.phase(), SlavePhase::Off { .. }) {
            Flow::Stop
        } else {
            Flow::Continue
        };

        if tick.index.is_multiple_of(self.p.link_every) {
            self.publish(now, &sensors, state, cause);
        }
        if let Some(sink) = &mut self.io.record {
            sink.push(
                Row {
                    t_s: t,
                    unix_s: self.unix_offset_s.map(|o| now + o),
                    master_angle_rad: self.last_master_rx_s.map(|_| self.last_theta_rad),
                    slave_reference_m: Some(self.reference_m),
                    slave_position_m: Some(sensors.position_m),
                    voltage_v: Some(applied),
                    fe_n: Some(sensors.force_n),
                    fh_n: self.last_master_rx_s.map(|_| self.last_fh_n),
                    kf_fe_received_n: None,
                    rendered_force_n: None,
                    s_m_per_s: Some(self.s_m_per_s),
                    pest_n: Some(self.pest_n),
                    state: Some(state_code(state)),
                    true_position_m: self.stage.true_position_m(),
                    ..Row::default()
                }
                .with_passivity(self.site.passivity_state().as_ref()),
            );
        }
        let snap = self.snapshot(now, t, &sensors, state, cause);
        if tick.index.is_multiple_of(self.p.link_every) || flow == Flow::Stop {
            self.io.snapshot_tx.write(snap);
        }
        self.last_snapshot = Some(snap);
        if flow == Flow::Stop {
            self.io.final_tx.write(FinalReport {
                last: snap,
                holds: self.holds.events().to_vec(),
                ramped_down: self.site.phase() == SlavePhase::Off { ramped_down: true },
                ticks: self.ticks,
                elapsed_s: t,
            });
        }
        flow
    }

    /// One period of the safe stop after a panic in [`SlaveLoop::tick`]:
    /// the driver ramps the voltage to 0 V at the slew limit, open loop
    /// (the site's state is what the panic may have broken); each step is
    /// recorded.
    pub fn safe_stop(&mut self, tick: &Tick) -> Flow {
        let slew = self.p.cfg.slave.amplifier.slew_v_per_s;
        let (applied, done) = self
            .stage
            .safe_stop_step(self.voltage_v, slew, tick.period_s);
        self.voltage_v = applied;
        if let Some(sink) = &mut self.io.record {
            let t = tick.now_s - self.t0_s.unwrap_or(tick.now_s);
            sink.push(Row {
                t_s: t,
                unix_s: self.unix_offset_s.map(|o| tick.now_s + o),
                voltage_v: Some(applied),
                state: Some(state_code(ServerState::Hold)),
                ..Row::default()
            });
        }
        if done {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }

    /// The handoffs, in this order: an accepted handshake (and the expiry
    /// of one whose first message never came), the shutdown flag, an
    /// operator hold, the newest master state. Returns the master sample to
    /// hand the site, with its header's `sent_at_s`, when it belongs to the
    /// current session.
    fn take_handoffs(&mut self, now: f64, sensors: &StageSensors) -> Option<(MasterSample, f64)> {
        // The same session told again (a repeated handshake whose Accept
        // was lost) engages only if it has not yet.
        if let Some(cmd) = self.io.commands.take_new() {
            if Some(cmd.token) != self.session_token {
                self.pending = Some(*cmd);
            }
        }
        if self
            .pending
            .is_some_and(|c| now - c.accepted_at_s > self.p.first_message_timeout_s)
        {
            self.pending = None;
            self.expired += 1;
        }
        if self.io.flags.shutdown.load(Ordering::Relaxed) && !self.site.is_stopping() {
            self.site.shutdown(now, sensors);
            self.pending = None;
        }
        if let Some(h) = self.io.operator.take_new().copied() {
            self.operator_hold(now, h, sensors);
        }
        self.take_master(now, sensors)
    }

    /// Hand the playout every master state of the session in force the tap
    /// took since the last tick, from the one it engaged on (DESIGN eq.
    /// 13.16). The newest also comes through `take_master`; the playout
    /// takes each once.
    fn drain_master_tap(&mut self) {
        let Some(tap) = &mut self.io.master_all else {
            return;
        };
        while let Some(r) = tap.pop() {
            let m = &r.msg;
            if Some(m.session_token) == self.session_token
                && m.header.sent_at_s >= self.engaged_sent_at_s
            {
                self.site
                    .receive_master(m.header.sent_at_s, r.received_at_s, sample_of(m));
            }
        }
    }

    /// An operator hold for session `h.token`: hold it now if it is the
    /// current one (Engaged or already held: a hold of a hold keeps the
    /// first cause), and forget an accepted engagement of that token that
    /// has not started yet.
    fn operator_hold(&mut self, now: f64, h: OperatorHold, sensors: &StageSensors) {
        if self.pending.is_some_and(|c| c.token == h.token) {
            self.pending = None;
        }
        if self.session_token == Some(h.token) && self.site.phase() == SlavePhase::Engaged {
            self.site.hold(now, HoldCause::OperatorRequest, sensors);
        }
    }

    /// Take the newest master message: engage a pending session on its first
    /// message, follow the current one, count the rest. Returns the sample
    /// to hand the site (and when the master sent it) when it belongs to
    /// the current session.
    fn take_master(&mut self, now: f64, sensors: &StageSensors) -> Option<(MasterSample, f64)> {
        let r = *self.io.master_rx.take_new()?;
        if self.site.is_stopping() {
            return None;
        }
        let m = &r.msg;
        let sample = sample_of(m);
        let t = now - self.t0_s.unwrap_or(now);
        let rx_t = r.received_at_s - self.t0_s.unwrap_or(now);
        let pending = self.pending.filter(|c| c.token == m.session_token);
        let parking = matches!(
            self.site.phase(),
            SlavePhase::Idle | SlavePhase::Conditioning { .. } | SlavePhase::Parking { .. }
        );
        if pending.is_some() && parking && !self.site.is_ready(now) {
            // Still on the way to the safe position: engage on a later message.
            return None;
        }
        if let Some(cmd) = pending {
            self.pending = None;
            self.site.engage(now, cmd.limits, sensors, sample);
            self.session_token = Some(cmd.token);
            self.engaged_sent_at_s = m.header.sent_at_s;
            self.headers.reset();
            self.sessions += 1;
            self.session = SessionFigures::engaged(cmd.token, t);
        } else if self.session_token != Some(m.session_token) {
            self.stale += 1;
            return None;
        }
        // Only the session in force reaches here: authentic under its key
        // (the subscriber), its token (above), in sequence, and validated
        // by the codec (finite energies in [0, 1e12] J; a failing message
        // is dropped and counted `rejected`). Its energies are the master
        // port's of this session (DESIGN eq. 13.5).
        self.site.receive_energy(m.energy);
        self.headers.on_peer_message(&m.header, r.received_at_s);
        self.last_master_rx_s = Some(r.received_at_s);
        self.round_trip.on_message(&m.header, r.received_at_s);
        self.last_theta_rad = m.theta_rad;
        self.last_fh_n = m.operator_force_n;
        self.session.master.on_message(rx_t);
        Some((sample, m.header.sent_at_s))
    }

    /// Session figures and hold events.
    fn account(
        &mut self,
        t: f64,
        now: f64,
        sensors: &StageSensors,
        state: ServerState,
        cause: Option<HoldCause>,
    ) {
        let in_session = self.session.engaged_at_s.is_some();
        if in_session && state == ServerState::Engaged {
            self.session
                .on_engaged_sample(sensors.position_m, self.reference_m, sensors.force_n);
        }
        if in_session && self.stage.punctured() == Some(true) {
            self.session.on_punctured(t);
        }
        if in_session && state == ServerState::Hold && self.last_reported == ServerState::Engaged {
            self.holds.push(HoldEvent {
                at_s: t,
                cause,
                since_last_master_s: self.last_master_rx_s.map(|r| (now - r).max(0.0)),
            });
        }
        self.last_reported = state;
    }

    fn publish(
        &mut self,
        now: f64,
        sensors: &StageSensors,
        state: ServerState,
        cause: Option<HoldCause>,
    ) {
        let token = if self.site.is_stopping() {
            self.session.token
        } else {
            self.session_token.unwrap_or(0)
        };
        let header = self.headers.next(now);
        // A full queue drops this state and counts it (PumpReport).
        self.io.slave_tx.push(SlaveState {
            header,
            session_token: token,
            energy: self.site.port_energy(),
            position_m: sensors.position_m,
            reference_m: self.reference_m,
            force_n: sensors.force_n,
            voltage_v: self.voltage_v,
            sliding_s: self.s_m_per_s,
            pest_n: self.pest_n,
            server_state: state,
            hold_cause: if state == ServerState::Hold {
                cause
            } else {
                None
            },
        });
    }

    fn snapshot(
        &self,
        now: f64,
        t: f64,
        sensors: &StageSensors,
        state: ServerState,
        cause: Option<HoldCause>,
    ) -> Snapshot {
        let stopping = self.site.is_stopping();
        Snapshot {
            t_s: t,
            state,
            cause,
            token: self.session_token.filter(|_| !stopping),
            stopping,
            ready: self.session_token.is_some() || stopping || self.site.is_ready(now),
            position_m: sensors.position_m,
            reference_m: self.reference_m,
            force_n: sensors.force_n,
            voltage_v: self.voltage_v,
            session: self.session,
            sessions: self.sessions,
            hold_events: self.holds.count(),
            hold_alarms: self.site.supervisor().hold_alarms(),
            refused_samples: self.site.refused(),
            expired_engagements: self.expired,
            stale_messages: self.stale,
            passivity: self.passivity_state(),
        }
    }

    /// The site's layer, with what the playout's tap dropped (full) before
    /// the playout saw it.
    fn passivity_state(&self) -> Option<PassivityState> {
        let dropped = self.io.master_all.as_ref().map(|t| t.dropped());
        self.site
            .passivity_state()
            .map(|p| p.with_tap_dropped(dropped))
    }

    /// The last snapshot taken (for tests).
    pub fn last_snapshot(&self) -> Option<&Snapshot> {
        self.last_snapshot.as_ref()
    }

    pub fn stage(&self) -> &D {
        &self.stage
    }

    pub fn site(&self) -> &SlaveSite<PiCompensator> {
        &self.site
    }

    /// The voltage applied at the last tick [V].
    pub fn voltage_v(&self) -> f64 {
        self.voltage_v
    }
}

impl<D: ServerStage + 'static> teleop_net::rt_loop::LoopBody for SlaveLoop<D> {
    fn tick(&mut self, tick: &Tick) -> Flow {
        SlaveLoop::tick(self, tick)
    }
    fn safe_stop(&mut self, tick: &Tick) -> Flow {
        SlaveLoop::safe_stop(self, tick)
    }
}

fn state_code(s: ServerState) -> u8 {
    match s {
        ServerState::Idle => STATE_IDLE,
        ServerState::Engaged => STATE_ENGAGED,
        ServerState::Hold => STATE_HOLD,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::protocol::{Header, PortEnergy};
    use teleop_net::handoff::{latest, queue, QueueReader};
    use teleop_net::pubsub::STATE_QUEUE_DEPTH;
    use teleop_world::{SimStage, WorldParams};

    struct Rig {
        lp: SlaveLoop<SimStage>,
        master_tx: LatestWriter<Received<MasterState>>,
        cmd_tx: LatestWriter<EngageCommand>,
        hold_tx: LatestWriter<OperatorHold>,
        flags: Arc<LoopFlags>,
        final_rx: LatestReader<FinalReport>,
        _slave_rx: QueueReader<SlaveState>,
        _snap_rx: LatestReader<Snapshot>,
        cfg: Config,
        k: u64,
        voltages: Vec<f64>,
        last_sent: Option<Received<MasterState>>,
    }

    impl Rig {
        fn new() -> Rig {
            Rig::with(Config::preset("loopback").unwrap())
        }

        fn with(cfg: Config) -> Rig {
            let world = WorldParams::default();
            let (model, _) = crate::model::identify_sim_stage(&world, 1e-4).unwrap();
            let (stage, _) = world.build().unwrap();
            let site = SlaveSite::new(
                cfg.slave_site_params(cfg.certified_delay_s(None)),
                model.compensator(0.0).unwrap(),
            )
            .unwrap();
            let (master_tx, master_rx) = latest();
            let (cmd_tx, commands) = latest();
            let (hold_tx, operator) = latest();
            let (slave_tx, _slave_rx) = queue(STATE_QUEUE_DEPTH);
            let (snapshot_tx, _snap_rx) = latest();
            let (final_tx, final_rx) = latest();
            let flags = Arc::new(LoopFlags::default());
            let io = LoopIo {
                master_rx,
                master_all: None,
                commands,
                operator,
                slave_tx,
                snapshot_tx,
                final_tx,
                flags: flags.clone(),
                record: None,
            };
            let lp = SlaveLoop::new(SlaveLoopParams::new(cfg.clone()), site, stage, io);
            Rig {
                lp,
                master_tx,
                cmd_tx,
                hold_tx,
                flags,
                final_rx,
                _slave_rx,
                _snap_rx,
                cfg,
                k: 0,
                voltages: Vec::new(),
                last_sent: None,
            }
        }

        fn now(&self) -> f64 {
            self.k as f64 * 1e-4
        }

        fn tick(&mut self) -> Flow {
            let t = self.now();
            let flow = self.lp.tick(&Tick {
                index: self.k,
                deadline_s: t,
                now_s: t,
                period_s: 1e-4,
                dt_s: 1e-4,
            });
            self.voltages.push(self.lp.voltage_v);
            self.k += 1;
            flow
        }

        /// A handshake accepted session `token` at certified round trip
        /// `t_s`, now: the loop engages on its first master message.
        fn accept(&mut self, token: u64, t_s: f64) {
            let limits = self.cfg.supervisor_params(t_s);
            let accepted_at_s = self.now();
            self.cmd_tx.write(EngageCommand {
                token,
                limits,
                accepted_at_s,
            });
        }

        /// The message `send` would write now (for tests that alter it).
        fn master_rx_peek(&mut self) -> &Received<MasterState> {
            self.last_sent.as_ref().unwrap()
        }

        fn send(&mut self, token: u64, seq: u64, theta: f64, theta_dot: f64) {
            self.send_energy(token, seq, theta, theta_dot, PortEnergy::default());
        }

        /// [`Rig::send`] with the master port's energies.
        fn send_energy(
            &mut self,
            token: u64,
            seq: u64,
            theta: f64,
            theta_dot: f64,
            energy: PortEnergy,
        ) {
            let t = self.now();
            let r = Received {
                msg: MasterState {
                    // Echoes a slave message sent 200 us ago, held 0 s:
                    // a fresh round trip of 200 us.
                    header: Header {
                        seq,
                        sent_at_s: t,
                        sent_at_unix_s: None,
                        echo_peer_sent_at_s: Some(t - 200e-6),
                        echo_hold_s: 0.0,
                    },
                    session_token: token,
                    energy,
                    theta_rad: theta,
                    theta_dot_rad_s: theta_dot,
                    theta_ddot_rad_s2: 0.0,
                    operator_force_n: 0.0,
                },
                received_at_s: t,
                rtt_s: Some(200e-6),
            };
            self.last_sent = Some(r);
            self.master_tx.write(r);
        }

        fn snap(&self) -> Snapshot {
            *self.lp.last_snapshot().unwrap()
        }
    }

    /// DESIGN §13 live: the master's energies reach the layer only from
    /// the session in force, and a new session counts from zero.
    #[test]
    fn the_layer_takes_the_energies_of_the_session_in_force_only() {
        let cfg = Config::preset("loopback")
            .unwrap()
            .with_overrides(&["passivity.mode=tdpa".into()])
            .unwrap();
        let mut rig = Rig::with(cfg);
        for _ in 0..5000 {
            rig.tick();
        }
        let t = rig.cfg.certified_delay_s(None);
        rig.flags.peer_alive.store(true, Ordering::Relaxed);
        let peer = |rig: &Rig| rig.snap().passivity.unwrap().figures.peer;
        let e = |in_j: f64| PortEnergy {
            in_j,
            out_j: in_j / 2.0,
        };
        let mut seq = 0;
        for (token, sent) in [(31u64, 1e-3), (32, 2e-4)] {
            rig.accept(token, t);
            for k in 0..200u64 {
                if k % 10 == 0 {
                    rig.send_energy(token, seq, 0.0, 0.0, e(sent));
                    seq += 1;
                }
                rig.tick();
            }
            assert_eq!(rig.snap().token, Some(token));
            // The new session's own, not the larger one of the last.
            assert_eq!(peer(&rig), e(sent), "session {token}");
            // A message of another session (it reached the loop: sent
            // before a switch) changes nothing, however large it claims.
            rig.send_energy(token - 1, seq, 0.0, 0.0, e(1.0));
            seq += 1;
            rig.tick();
            assert_eq!(peer(&rig), e(sent), "session {token}");
        }
        assert_eq!(rig.snap().stale_messages, 2);
        // The record's figures are the layer's (it is on): drift at 0 here.
        assert_eq!(rig.snap().passivity.unwrap().drift_m, Some(0.0));
    }

    #[test]
    fn engaging_from_the_parked_stage_is_bumpless() {
        // Parked, SMCPE has learned the PI model's offset in Pest; the new
        // session must not forget it (the stage would dip by ~1 um, toward
        // the travel limit 1 um below the safe position).
        let mut rig = Rig::new();
        for _ in 0..5000 {
            rig.tick();
        }
        let x_park = rig.snap().position_m;
        let v_park = rig.lp.voltage_v;
        let t = rig.cfg.certified_delay_s(None);
        rig.flags.peer_alive.store(true, Ordering::Relaxed);
        rig.accept(9, t);
        let (mut dx, mut dv) = (0.0f64, 0.0f64);
        for k in 0..500u64 {
            if k % 10 == 0 {
                rig.send(9, k / 10, 0.0, 0.0);
            }
            rig.tick();
            let s = rig.snap();
            assert_eq!(s.state, ServerState::Engaged);
            dx = dx.max((s.position_m - x_park).abs());
            dv = dv.max((s.voltage_v - v_park).abs());
        }
        println!("engage: dx {dx:e} m, dv {dv} V");
        assert!(dx < 200e-9, "the stage moved {dx:e} m at engagement");
        assert!(dv < 0.6, "the voltage moved {dv} V at engagement");
    }

    #[test]
    fn parks_engages_tracks_holds_on_the_watchdog_and_ramps_down() {
        let mut rig = Rig::new();
        let hold_pos = rig.cfg.slave.safety.hold_position_m;
        // Parked: Idle, at the safe position in closed loop.
        for _ in 0..5000 {
            assert_eq!(rig.tick(), Flow::Continue);
        }
        let s = rig.snap();
        assert_eq!(s.state, ServerState::Idle);
        assert!(
            (s.position_m - hold_pos).abs() < 100e-9,
            "parked at {}",
            s.position_m
        );

        // A handshake was accepted; the first master message engages.
        let token = 0xABCD;
        let t = rig.cfg.certified_delay_s(None);
        rig.flags.peer_alive.store(true, Ordering::Relaxed);
        rig.accept(token, t);
        // A message of another session is ignored.
        rig.send(77, 0, 1.0, 0.0);
        rig.tick();
        assert_eq!(rig.snap().state, ServerState::Idle);
        assert_eq!(rig.snap().stale_messages, 1);
        // 1 s of a 0.6 rad/s ramp (19 um), master messages at 1 kHz.
        let w = 0.6;
        for k in 0..10_000u64 {
            if k % 10 == 0 {
                rig.send(token, k / 10, w * k as f64 * 1e-4, w);
            }
            rig.tick();
        }
        let s = rig.snap();
        assert_eq!(s.state, ServerState::Engaged);
        assert_eq!(s.token, Some(token));
        let kp = rig.cfg.scaling.position;
        assert!(
            (s.reference_m - (hold_pos + kp * w * 0.9999)).abs() < 0.2e-6,
            "reference {}",
            s.reference_m
        );
        let rms = s.session.tracking_rms_m().unwrap();
        println!(
            "parked at {:e} m; engaged tracking rms {rms:e} m, reference {:e} m",
            hold_pos, s.reference_m
        );
        assert!(rms < 100e-9, "tracking rms {rms:e} m");
        assert!((s.session.master_rate_hz().unwrap() - 1000.0).abs() < 1.0);

        // The master goes silent: Hold on the watchdog, within its time.
        let watchdog = rig.cfg.watchdog_s(t);
        while rig.snap().state == ServerState::Engaged {
            rig.tick();
            assert!(rig.k < 60_000, "never held");
        }
        assert_eq!(rig.snap().cause, Some(HoldCause::Watchdog));
        let ev = rig.lp.holds.events()[0];
        let late = ev.since_last_master_s.unwrap();
        assert!(
            late > watchdog && late <= watchdog + 2e-4,
            "{late} vs {watchdog}"
        );

        // The same engagement told again (a repeated handshake) does not
        // engage the held session anew: only a new handshake does.
        rig.accept(token, t);
        for k in 0..100u64 {
            if k % 10 == 0 {
                rig.send(token, 10_000 + k / 10, w, 0.0);
            }
            rig.tick();
        }
        assert_eq!(rig.snap().state, ServerState::Hold);
        assert_eq!(rig.snap().cause, Some(HoldCause::Watchdog));

        // Shutdown: safe position, then 0 V, then the loop ends.
        rig.flags.shutdown.store(true, Ordering::Relaxed);
        while rig.tick() == Flow::Continue {
            assert!(rig.k < 200_000, "never stopped");
        }
        let fin = rig.final_rx.latest().unwrap().clone();
        assert!(fin.ramped_down);
        assert_eq!(fin.last.voltage_v, 0.0);
        assert_eq!(fin.holds[0].cause, Some(HoldCause::Watchdog));
        // Never a voltage step beyond the slew limit.
        let max_step = rig.cfg.slave.amplifier.slew_v_per_s * 1e-4 * (1.0 + 1e-9);
        let worst = rig
            .voltages
            .windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max);
        assert!(worst <= max_step, "voltage step {worst} V > {max_step} V");
    }

    #[test]
    fn a_session_accepted_while_parking_engages_only_once_settled() {
        let mut rig = Rig::new();
        let hold_pos = rig.cfg.slave.safety.hold_position_m;
        let t = rig.cfg.certified_delay_s(None);
        rig.flags.peer_alive.store(true, Ordering::Relaxed);
        rig.cmd_tx.write(EngageCommand {
            token: 5,
            limits: rig.cfg.supervisor_params(t),
            accepted_at_s: 0.0,
        });
        let mut engaged_at = None;
        for k in 0..5000u64 {
            if k % 10 == 0 {
                rig.send(5, k / 10, 0.0, 0.0);
            }
            rig.tick();
            let s = rig.snap();
            if k == 0 {
                assert!(!s.ready);
            }
            if s.state == ServerState::Engaged && engaged_at.is_none() {
                engaged_at = Some(k);
                assert!(s.ready);
                assert!(
                    (s.position_m - hold_pos).abs() < SETTLE_TOLERANCE_M,
                    "{}",
                    s.position_m
                );
            }
        }
        let k = engaged_at.expect("never engaged");
        // 2 um at 20 um/s, then the settling time.
        assert!(
            k as f64 * 1e-4 >= 0.1 + SETTLE_TIME_S - 1e-9,
            "engaged at tick {k}"
        );
        assert_eq!(rig.snap().state, ServerState::Engaged);
        assert_eq!(rig.snap().hold_events, 0);
    }

    #[test]
    fn a_round_trip_above_the_certified_delay_holds_after_the_set_time() {
        let mut rig = Rig::new();
        for _ in 0..3000 {
            rig.tick();
        }
        let t = rig.cfg.certified_delay_s(None);
        rig.flags.peer_alive.store(true, Ordering::Relaxed);
        rig.accept(3, t);
        // Messages keep coming, but their echoes say the round trip is 1.5 T:
        // above T (with the exchange's hold), below the watchdog, so the
        // echo stays fresh enough (eq. 10.11) and the window decides.
        let mut seq = 0;
        let mut held_after = None;
        for k in 0..20_000u64 {
            if k % 10 == 0 {
                rig.send(3, seq, 0.0, 0.0);
                seq += 1;
                if k > 1000 {
                    let t0 = rig.now();
                    let mut m = *rig.master_rx_peek();
                    m.msg.header.echo_peer_sent_at_s = Some(t0 - 1.5 * t);
                    m.rtt_s = Some(1.5 * t);
                    m.received_at_s = t0;
                    rig.master_tx.write(m);
                }
            }
            rig.tick();
            if rig.snap().state == ServerState::Hold {
                held_after = Some(k);
                break;
            }
        }
        let k = held_after.expect("never held");
        assert_eq!(rig.snap().cause, Some(HoldCause::DelayAboveCertified));
        // The first echoes of the longer round trip echo slave messages older
        // than the last one counted: no fresh measurement until they catch
        // up (1.5 T later), and the last one, below T, stands till then. So
        // above T from 1.5 T after the change: held f W after that.
        let excess_s = (k - 1000) as f64 * 1e-4;
        let need =
            rig.cfg.link.delay_excess_fraction * rig.cfg.link.delay_excess_window_s + 1.5 * t;
        assert!(
            excess_s >= need && excess_s < need + 0.002,
            "held after {excess_s} s, expected {need} s"
        );
    }

    #[test]
    fn a_lost_peer_holds_at_once_and_a_new_handshake_engages_again() {
        let mut rig = Rig::new();
        for _ in 0..3000 {
            rig.tick();
        }
        let t = rig.cfg.certified_delay_s(None);
        for (n, token) in [(1u64, 11u64), (2, 12)] {
            rig.flags.peer_alive.store(true, Ordering::Relaxed);
            rig.accept(token, t);
            for k in 0..2000u64 {
                if k % 10 == 0 {
                    rig.send(token, k / 10, 0.1, 0.0);
                }
                rig.tick();
            }
            assert_eq!(rig.snap().state, ServerState::Engaged);
            assert_eq!(rig.snap().sessions, n);
            rig.flags.peer_alive.store(false, Ordering::Relaxed);
            rig.send(token, 999, 0.1, 0.0);
            rig.tick();
            assert_eq!(rig.snap().state, ServerState::Hold);
            assert_eq!(rig.snap().cause, Some(HoldCause::PeerLost));
            for _ in 0..1000 {
                rig.tick();
            }
        }
        // An accepted handshake whose client never sends expires.
        rig.accept(13, t);
        for _ in 0..31_000 {
            rig.tick();
        }
        assert_eq!(rig.snap().expired_engagements, 1);
        assert_eq!(rig.snap().state, ServerState::Hold);
    }

    #[test]
    fn an_operator_hold_holds_its_session_only_and_a_new_handshake_engages_again() {
        let mut rig = Rig::new();
        for _ in 0..3000 {
            rig.tick();
        }
        let t = rig.cfg.certified_delay_s(None);
        rig.flags.peer_alive.store(true, Ordering::Relaxed);
        rig.accept(21, t);
        let mut seq = 0;
        let mut run = |rig: &mut Rig, token: u64, ticks: u64| {
            for k in 0..ticks {
                if k % 10 == 0 {
                    rig.send(token, seq, 0.1, 0.0);
                    seq += 1;
                }
                rig.tick();
            }
        };
        run(&mut rig, 21, 2000);
        assert_eq!(rig.snap().state, ServerState::Engaged);
        // A hold for another (stale) session is ignored.
        rig.hold_tx.write(OperatorHold { token: 20 });
        run(&mut rig, 21, 100);
        assert_eq!(rig.snap().state, ServerState::Engaged);
        // The current session's hold holds, with its cause.
        rig.hold_tx.write(OperatorHold { token: 21 });
        run(&mut rig, 21, 100);
        assert_eq!(rig.snap().state, ServerState::Hold);
        assert_eq!(rig.snap().cause, Some(HoldCause::OperatorRequest));
        // Master messages of the held session do not engage it again.
        run(&mut rig, 21, 2000);
        assert_eq!(rig.snap().state, ServerState::Hold);
        assert_eq!(rig.snap().cause, Some(HoldCause::OperatorRequest));
        // A new handshake (new token) from the same client engages again.
        rig.accept(22, t);
        seq = 0;
        let mut run2 = |rig: &mut Rig, token: u64, ticks: u64| {
            for k in 0..ticks {
                if k % 10 == 0 {
                    rig.send(token, seq, 0.1, 0.0);
                    seq += 1;
                }
                rig.tick();
            }
        };
        run2(&mut rig, 22, 2000);
        assert_eq!(rig.snap().state, ServerState::Engaged);
        assert_eq!(rig.snap().sessions, 2);
        assert_eq!(rig.snap().token, Some(22));
    }
}
