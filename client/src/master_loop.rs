//! The master loop: one tick per handle sample on its own thread, talking to
//! the async side only through lock-free handoffs and atomics.
//!
//! Per tick: read the encoder and the handle's load cell, take the newest
//! slave state (if any) and hold its force between arrivals, run the master
//! site (impedance control with the velocity estimate,
//! `teleop_common::site::master`), tell a simulated hand what it feels and
//! write the torque (`site::master::master_sample`, the offline runner's
//! order too), every link period hand a `MasterState` to the publisher,
//! push a record row, publish a snapshot for the status line and summary.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use teleop_common::control::passivity::PassivityState;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{HoldCause, MasterState, ServerState, SlaveState};
use teleop_common::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};
use teleop_common::site::figures::MessageRate;
use teleop_common::site::master::{master_sample_linked, MasterSite};
use teleop_common::site::stream_watch::{StreamHealth, StreamWatch, StreamWatchParams};
use teleop_net::handoff::{LatestReader, LatestWriter, QueueReader, QueueWriter};
use teleop_net::pubsub::Received;
use teleop_net::record::RowSink;
use teleop_net::rt_loop::{Flow, Tick};

/// The master device trait the loop runs on (it lives with the registry).
pub use crate::drivers::ClientDevice;

/// What the loop shows the async side, every link period and at its end.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ClientSnapshot {
    /// Loop time [s since the first tick].
    pub t_s: f64,
    pub ticks: u64,
    /// Token of the session the loop sends for (changes with a new handshake).
    pub session_token: u64,
    pub theta_rad: f64,
    pub operator_force_n: f64,
    /// The received force as the link delivers it, kf Ff(Fe received) [N].
    pub reflected_force_n: f64,
    /// The force the handle is commanded to render: the reflected force
    /// times the link gain (DESIGN eq. 10.12) [N].
    pub rendered_force_n: f64,
    /// The slave stream of this session is lost (no fresh slave state
    /// within the watchdog): the force fades out, the handle is only damped.
    pub link_lost: Option<LinkLost>,
    pub torque_nm: f64,
    /// The last slave state received, if any.
    pub server_state: Option<ServerState>,
    pub hold_cause: Option<HoldCause>,
    pub slave_position_m: Option<f64>,
    pub slave_reference_m: Option<f64>,
    pub slave_force_n: Option<f64>,
    /// Slave states the loop took (fresh values), in loop time.
    pub slave: MessageRate,
    /// Last round trip from a header echo [s].
    pub rtt_s: Option<f64>,
    /// Samples whose inputs the controller refused (torque 0).
    pub refused_samples: u64,
    /// When the simulated operator felt the puncture [s, loop time].
    pub puncture_felt_s: Option<f64>,
    pub task_done: bool,
    /// The loop ended.
    pub finished: bool,
    /// The passivity layer of the session (DESIGN §13); None with
    /// `passivity.mode = off`.
    pub passivity: Option<PassivityState>,
}

/// When and why the loop declared the slave stream lost.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LinkLost {
    /// When [s, loop time].
    pub at_s: f64,
    /// Time without a fresh slave state by then [s].
    pub silent_s: f64,
    /// The session's watchdog [s].
    pub watchdog_s: f64,
}

impl LinkLost {
    /// What the status and the dashboard say.
    pub fn why(&self) -> String {
        format!(
            "LINK LOST: no slave state for {:.1} ms (watchdog {:.1} ms); force faded out, \
             handle damped only; press engage for a new session",
            self.silent_s * 1e3,
            self.watchdog_s * 1e3
        )
    }
}

/// The session in force, as the async side hands it to the loop thread:
/// the watchdog is written before the token (Release), read after it
/// (Acquire), so a new token never comes with an older session's watchdog.
#[derive(Debug, Default)]
pub struct SessionCell {
    token: AtomicU64,
    watchdog_bits: AtomicU64,
}

impl SessionCell {
    pub fn new(token: u64, watchdog_s: f64) -> Self {
        let c = Self::default();
        c.set(token, watchdog_s);
        c
    }

    /// A new session (from its Accept).
    pub fn set(&self, token: u64, watchdog_s: f64) {
        self.watchdog_bits
            .store(watchdog_s.to_bits(), Ordering::Relaxed);
        self.token.store(token, Ordering::Release);
    }

    pub fn token(&self) -> u64 {
        self.token.load(Ordering::Acquire)
    }

    pub fn watchdog_s(&self) -> f64 {
        f64::from_bits(self.watchdog_bits.load(Ordering::Relaxed))
    }
}

impl ClientSnapshot {
    /// Average rate of the slave states taken [Hz].
    pub fn slave_rate_hz(&self) -> Option<f64> {
        self.slave.rate_hz()
    }
}

/// The loop's ends of the handoffs.
pub struct MasterIo {
    pub slave_rx: LatestReader<Received<SlaveState>>,
    /// Every slave state the subscriber took, in arrival order and those
    /// that came out of order included, when the playout is on
    /// (`StateSubscriber::tap`). None: the newest of each tick.
    pub slave_all: Option<QueueReader<Received<SlaveState>>>,
    /// Outgoing master states, in order, to the publisher's pump.
    pub master_tx: QueueWriter<MasterState>,
    pub snapshot_tx: LatestWriter<ClientSnapshot>,
    /// Set by the async side: end the loop after this tick.
    pub stop: Arc<AtomicBool>,
    /// Session token and watchdog from the newest Accept, set by the async
    /// side; a new token starts a new session (headers from seq 0, no force
    /// of the old session rendered, the stream watch afresh).
    pub session: Arc<SessionCell>,
    pub record: Option<RowSink<Row>>,
}

/// Fixed parameters of the loop.
#[derive(Debug, Clone, Copy)]
pub struct MasterLoopParams {
    /// Ticks per MasterState message: master.rate_hz / link.rate_hz, rounded.
    pub link_every: u64,
    /// End after this many ticks (--duration), if set.
    pub max_ticks: Option<u64>,
    /// A lost slave stream fades the force out over this [s]
    /// (`master.link_lost_fade_s`).
    pub link_lost_fade_s: f64,
}

pub struct MasterLoop<D: ClientDevice> {
    p: MasterLoopParams,
    site: MasterSite,
    device: D,
    io: MasterIo,
    headers: HeaderBuilder,
    /// UNIX time minus the loop clock [s], for the records' `unix_s`.
    unix_offset_s: Option<f64>,
    token: u64,
    fe_received_n: Option<f64>,
    watch: StreamWatch,
    t0_s: Option<f64>,
    snap: ClientSnapshot,
}

impl<D: ClientDevice> MasterLoop<D> {
    pub fn new(p: MasterLoopParams, site: MasterSite, device: D, io: MasterIo) -> Self {
        Self {
            p,
            site,
            device,
            io,
            headers: HeaderBuilder::new(),
            unix_offset_s: None,
            token: 0,
            fe_received_n: None,
            watch: StreamWatch::default(),
            t0_s: None,
            snap: ClientSnapshot::default(),
        }
    }

    /// Stamp outgoing master states with wall-clock send times
    /// (`Clock::unix_offset_s` of the loop clock) so the server measures T1.
    pub fn with_unix_offset(mut self, unix_offset_s: Option<f64>) -> Self {
        self.headers = HeaderBuilder::new().with_unix_offset(unix_offset_s);
        self.unix_offset_s = unix_offset_s;
        self
    }

    pub fn snapshot(&self) -> &ClientSnapshot {
        &self.snap
    }

    /// One tick (the `spawn_loop` body).
    pub fn tick(&mut self, tick: &Tick) -> Flow {
        let now = tick.now_s;
        let t0 = *self.t0_s.get_or_insert(now);
        let t = now - t0;
        // Nominal sample time, as on the slave: the simulated handle and hand
        // advance one period per tick.
        let dt = tick.period_s;
        let token = self.io.session.token();
        if token != self.token {
            // A new session: its streams start afresh.
            self.token = token;
            self.headers.reset();
            self.fe_received_n = None;
            // Its energies count from zero, as the slave's do from its
            // engagement (DESIGN §13, per session).
            self.site.begin_session();
            if token == 0 {
                self.watch.stop();
            } else {
                self.watch.start(
                    now,
                    StreamWatchParams {
                        watchdog_s: self.io.session.watchdog_s(),
                        fade_s: self.p.link_lost_fade_s,
                    },
                );
            }
            let s = &mut self.snap;
            s.session_token = token;
            s.slave = MessageRate::default();
            s.rtt_s = None;
            s.link_lost = None;
        }
        // Every force of the session in force for the playout (eq. 13.16),
        // before the newest (which the playout then takes once).
        if let Some(tap) = &mut self.io.slave_all {
            while let Some(r) = tap.pop() {
                let m = &r.msg;
                if m.session_token == self.token && token != 0 {
                    self.site
                        .receive_force(m.header.sent_at_s, r.received_at_s, m.force_n);
                }
            }
        }
        if let Some(r) = self.io.slave_rx.take_new() {
            let m = &r.msg;
            if m.session_token == self.token && token != 0 {
                // The session in force only: authentic under its key (the
                // subscriber), its token, in sequence, energies validated by
                // the codec (a failing message is dropped, `rejected`).
                self.site.receive_energy(m.energy);
                self.site
                    .receive_force(m.header.sent_at_s, r.received_at_s, m.force_n);
                self.headers.on_peer_message(&m.header, r.received_at_s);
                self.watch.on_fresh(r.received_at_s);
                self.fe_received_n = Some(m.force_n);
                let s = &mut self.snap;
                s.server_state = Some(m.server_state);
                s.hold_cause = m.hold_cause;
                s.slave_position_m = Some(m.position_m);
                s.slave_reference_m = Some(m.reference_m);
                s.slave_force_n = Some(m.force_n);
                s.slave.on_message(r.received_at_s - t0);
                if r.rtt_s.is_some() {
                    s.rtt_s = r.rtt_s;
                }
            }
        }
        let (health, link_gain) = self.watch.step(now);
        if let (StreamHealth::Lost { since_s, silent_s }, None) = (health, self.snap.link_lost) {
            self.snap.link_lost = Some(LinkLost {
                at_s: since_s - t0,
                silent_s,
                watchdog_s: self.watch.params().watchdog_s,
            });
        }
        // The force as the playout plays it (eq. 13.16), or as held.
        let fe_n = self.site.played_force(now, self.fe_received_n);
        let (_, out, mut torque) =
            master_sample_linked(&mut self.site, &mut self.device, now, fe_n, link_gain, dt);

        if tick.index.is_multiple_of(self.p.link_every) && !out.refused && token != 0 {
            let header = self.headers.next(now);
            // A full queue drops this state and counts it (PumpReport).
            self.io.master_tx.push(MasterState {
                header,
                session_token: token,
                energy: self.site.port_energy(),
                theta_rad: out.theta_rad,
                theta_dot_rad_s: out.theta_dot_rad_s,
                theta_ddot_rad_s2: out.theta_ddot_rad_s2,
                operator_force_n: out.operator_force_n,
            });
        }
        let s = &mut self.snap;
        s.t_s = t;
        s.ticks += 1;
        s.theta_rad = out.theta_rad;
        s.operator_force_n = out.operator_force_n;
        s.reflected_force_n = out.reflected_force_n;
        s.rendered_force_n = out.rendered_force_n;
        s.torque_nm = torque;
        s.refused_samples = self.site.refused();
        // What the tap dropped (full) never reached the playout: count it.
        let dropped = self.io.slave_all.as_ref().map(|t| t.dropped());
        s.passivity = self
            .site
            .passivity_state()
            .map(|p| p.with_tap_dropped(dropped));
        if s.puncture_felt_s.is_none() {
            // Device time starts with the loop: one period per tick.
            s.puncture_felt_s = self.device.puncture_felt_s();
        }
        s.task_done = self.device.task_done();
        let stop =
            self.io.stop.load(Ordering::Relaxed) || self.p.max_ticks.is_some_and(|m| s.ticks >= m);
        if stop {
            // The handle's safe state before the loop lets go of it; the
            // last row says so.
            torque = self.device.write_torque(0.0, dt);
            s.torque_nm = torque;
            s.rendered_force_n = 0.0;
            s.finished = true;
        }
        if let Some(sink) = &mut self.io.record {
            sink.push(
                Row {
                    t_s: t,
                    unix_s: self.unix_offset_s.map(|o| now + o),
                    master_angle_rad: Some(out.theta_rad),
                    slave_reference_m: s.slave_reference_m,
                    slave_position_m: s.slave_position_m,
                    voltage_v: None,
                    fe_n: s.slave_force_n,
                    fh_n: Some(out.operator_force_n),
                    kf_fe_received_n: Some(out.reflected_force_n),
                    rendered_force_n: Some(s.rendered_force_n),
                    s_m_per_s: None,
                    pest_n: None,
                    state: s.server_state.map(state_code),
                    true_position_m: None,
                    ..Row::default()
                }
                .with_passivity(s.passivity.as_ref()),
            );
        }
        if tick.index.is_multiple_of(self.p.link_every) || stop {
            self.io.snapshot_tx.write(*s);
        }
        if stop {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

impl<D: ClientDevice> MasterLoop<D> {
    /// The safe stop after a panic in [`MasterLoop::tick`]: the driver's
    /// (an unpowered motor), until it says the output is safe.
    pub fn safe_stop(&mut self, tick: &Tick) -> Flow {
        if self.device.safe_stop_step(tick.period_s) {
            Flow::Stop
        } else {
            Flow::Continue
        }
    }
}

impl<D: ClientDevice + 'static> teleop_net::rt_loop::LoopBody for MasterLoop<D> {
    fn tick(&mut self, tick: &Tick) -> Flow {
        MasterLoop::tick(self, tick)
    }
    fn safe_stop(&mut self, tick: &Tick) -> Flow {
        MasterLoop::safe_stop(self, tick)
    }
}

fn state_code(s: ServerState) -> u8 {
    match s {
        ServerState::Idle => STATE_IDLE,
        ServerState::Engaged => STATE_ENGAGED,
        ServerState::Hold => STATE_HOLD,
    }
}
