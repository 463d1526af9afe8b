//! The client's session, once the first handshake is accepted and the loop
//! runs: until --duration, a signal, or the quit key, the dashboard (on a
//! terminal, [`crate::dashboard`]) or the status line, and the status JSON.
//! The dashboard's hold key sends an [`OperatorCommand`] to the server's
//! command queryable; its engage key runs a new handshake (a new session,
//! which engages a held server again); the loop thread learns the new
//! token through an atomic. Requests run as tasks: this loop never waits
//! for the network, and the master loop never sees any of it.

use crate::cli::Args;
use crate::dashboard::view::{DashInfo, LiveFrame, SessionInfo};
use crate::dashboard::{Dashboard, UiCommand, UiUpdate, FRAME_PERIOD};
use crate::hand::KeyboardTarget;
use crate::handshake::{handshake, Outcome, Proof};
use crate::logs::LogRouter;
use crate::master_loop::{ClientSnapshot, SessionCell};
use crate::status_line::StatusLine;
use crate::summary::ClientSummary;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::protocol::auth::Domain;
use teleop_common::protocol::handshake::tolerated_delay_s;
use teleop_common::protocol::link::LoopTimingSummary;
use teleop_common::protocol::{
    HandshakeAccept, Keys, OperatorAction, OperatorCommand, OperatorCommandReply, PeerState,
    ServerState, Side, SlaveState, Status, PROTOCOL_VERSION,
};
use teleop_net::handoff::LatestReader;
use teleop_net::pubsub::{publish_status, StateSubscriber};
use teleop_net::query::{request_sealed, RttMeasurement};
use teleop_net::rt_loop::LoopHandle;
use teleop_net::session_keys::SessionKeys;
use teleop_net::MonotonicClock;
use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};
use tracing::{info, warn};
use zenoh::pubsub::Publisher;

/// What the session reads, where it writes, and what it was started with.
pub struct SessionIo {
    pub args: Args,
    pub cfg: Config,
    pub cfg_name: String,
    pub keys: Keys,
    pub session: zenoh::Session,
    pub clock: MonotonicClock,
    pub status_pub: Publisher<'static>,
    pub snapshots: LatestReader<ClientSnapshot>,
    pub timing: LatestReader<LoopTimingSummary>,
    /// The server's liveliness token is visible.
    pub server_alive: Arc<AtomicBool>,
    /// The sessions' keys (the subscriber and the publisher use them).
    pub session_keys: Arc<SessionKeys>,
    /// The loop thread's session (a new handshake changes it).
    pub session_cell: Arc<SessionCell>,
    /// The loop thread's stop flag (set if the dashboard cannot start).
    pub stop: Arc<AtomicBool>,
    pub keyboard: Option<KeyboardTarget>,
    /// Run the dashboard (else the status line).
    pub dashboard: bool,
    pub logs: LogRouter,
    /// The record's writer (`--record`), for the status.
    pub record: Option<teleop_net::record::RecordHealth>,
}

/// How the session ended.
pub struct SessionEnd {
    pub stop_reason: String,
    /// The loop's last snapshot seen.
    pub snap: ClientSnapshot,
    /// The loop's snapshots, for the last one after the join.
    pub snapshots: LatestReader<ClientSnapshot>,
}

/// Results of the work the session hands to tasks (it never waits on them).
enum Background {
    Handshake(Box<anyhow::Result<(Outcome, RttMeasurement)>>),
    Hold {
        seq: u64,
        reply: anyhow::Result<OperatorCommandReply>,
    },
    MaxDelay {
        token: u64,
        max_delay_s: Option<f64>,
    },
}

/// What woke the session up.
enum Wake {
    Stop(String),
    Command(Option<UiCommand>),
    Background(Background),
    Tick,
}

fn spawn_tolerated_delay(cfg: &Config, a: &HandshakeAccept, tx: &UnboundedSender<Background>) {
    let (cfg, a, tx) = (cfg.clone(), a.clone(), tx.clone());
    tokio::task::spawn_blocking(move || {
        // The handshake model's figure for this pair: the server's largest
        // tolerated T, from the client's own side (DESIGN §9).
        let max_delay_s = tolerated_delay_s(&cfg.master_side(), &a);
        let _ = tx.send(Background::MaxDelay {
            token: a.session_token,
            max_delay_s,
        });
    });
}

/// The next command of the dashboard; never resolves without one.
async fn next_command(rx: &mut Option<UnboundedReceiver<UiCommand>>) -> Option<UiCommand> {
    match rx.as_mut() {
        Some(r) => r.recv().await,
        None => std::future::pending().await,
    }
}

/// Waits for Ctrl-C or SIGTERM; returns which.
async fn stop_signal() -> String {
    let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
    let term = async {
        match term.as_mut() {
            Some(t) => {
                t.recv().await;
            }
            None => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => "SIGINT".into(),
        _ = term => "SIGTERM".into(),
    }
}

/// The session's state between wake-ups.
struct Session<'a> {
    io: SessionIo,
    subscriber: &'a StateSubscriber<SlaveState>,
    summary: &'a mut ClientSummary,
    dash: Option<Dashboard>,
    line: Option<StatusLine>,
    bg_tx: UnboundedSender<Background>,
    /// The session in force (the last accepted handshake).
    current: HandshakeAccept,
    handshaking: bool,
    hold_seq: u64,
    /// Counter of this client's session proofs (one per new handshake).
    proof_counter: u64,
    snap: ClientSnapshot,
    /// When the loop last declared the link lost (loop time), once logged.
    link_lost_seen: Option<f64>,
    timing: LoopTimingSummary,
    next_status: tokio::time::Instant,
    next_frame: tokio::time::Instant,
}

/// Run the session until it ends; the dashboard (if any) has given the
/// terminal back when this returns.
pub async fn run(
    io: SessionIo,
    subscriber: &StateSubscriber<SlaveState>,
    handle: &LoopHandle,
    accept: HandshakeAccept,
    summary: &mut ClientSummary,
) -> anyhow::Result<SessionEnd> {
    // The dashboard, or the status line; status JSON either way.
    let (bg_tx, mut bg_rx) = unbounded_channel::<Background>();
    let (dash, mut ui_commands) = if io.dashboard {
        let info = DashInfo {
            client_id: io.args.client_id.clone(),
            rig: io.keys.rig().to_string(),
            config: io.cfg_name.clone(),
            kp_m_per_rad: io.cfg.scaling.position,
            kf: io.cfg.scaling.force,
            keyboard: io.keyboard.is_some(),
        };
        match Dashboard::start(info, io.keyboard.clone(), io.logs.clone()) {
            Ok((d, rx)) => (Some(d), Some(rx)),
            Err(e) => {
                // Do not leave the loop running without a way to stop it.
                io.stop.store(true, Ordering::Relaxed);
                return Err(e.context("cannot start the dashboard (try --ui lines)"));
            }
        }
    } else {
        (None, None)
    };
    let line = dash.is_none().then(|| StatusLine::new(io.args.json));
    let every = Duration::from_secs_f64(io.args.status_every);
    let mut s = Session {
        subscriber,
        summary,
        dash,
        line,
        bg_tx,
        current: accept,
        handshaking: false,
        hold_seq: 0,
        proof_counter: 0,
        snap: ClientSnapshot::default(),
        link_lost_seen: None,
        timing: LoopTimingSummary::default(),
        next_status: tokio::time::Instant::now() + every,
        next_frame: tokio::time::Instant::now(),
        io,
    };
    s.show_session();
    let signal = stop_signal();
    tokio::pin!(signal);
    let stop_reason = loop {
        let wake = tokio::select! {
            r = &mut signal => Wake::Stop(r),
            c = next_command(&mut ui_commands) => Wake::Command(c),
            Some(b) = bg_rx.recv() => Wake::Background(b),
            _ = tokio::time::sleep(Duration::from_millis(10)) => Wake::Tick,
        };
        match wake {
            Wake::Stop(r) => break r,
            Wake::Command(None) => break "dashboard ended".to_string(),
            Wake::Command(Some(UiCommand::Quit)) => break "quit".to_string(),
            Wake::Command(Some(UiCommand::Hold)) => s.hold(),
            Wake::Command(Some(UiCommand::Engage)) => s.engage(),
            Wake::Background(b) => s.on_background(b),
            Wake::Tick => {}
        }
        if let Some(reason) = s.poll_loop(handle) {
            break reason;
        }
        s.show(every).await;
    };
    // Give the terminal back first: what follows may print.
    if let Some(d) = s.dash.take() {
        if let Err(e) = d.finish() {
            warn!("dashboard: {e:#}");
        }
    }
    if let Some(l) = &mut s.line {
        l.finish();
    }
    Ok(SessionEnd {
        stop_reason,
        snap: s.snap,
        snapshots: s.io.snapshots,
    })
}

impl Session<'_> {
    fn send(&self, u: UiUpdate) {
        if let Some(d) = &self.dash {
            d.send(u);
        }
    }

    /// The session in force, to the dashboard, with the delay it tolerates
    /// once computed (off this task: the check takes a while).
    fn show_session(&self) {
        if self.dash.is_some() {
            self.send(UiUpdate::Session(Box::new(SessionInfo {
                accept: self.current.public(),
                max_delay_s: None,
            })));
            spawn_tolerated_delay(&self.io.cfg, &self.current, &self.bg_tx);
        }
    }

    /// The hold key: ask the server to hold this session.
    fn hold(&mut self) {
        self.hold_seq += 1;
        self.summary.hold_commands += 1;
        let cmd = OperatorCommand {
            protocol_version: PROTOCOL_VERSION,
            client_id: self.io.args.client_id.clone(),
            session_token: self.current.session_token,
            seq: self.hold_seq,
            action: OperatorAction::Hold,
        };
        info!("hold #{}: asking the server to hold", self.hold_seq);
        let Some(auth) = self.io.session_keys.for_token(cmd.session_token) else {
            warn!("hold #{}: this session has no key", self.hold_seq);
            return;
        };
        let (s, k, tx) = (
            self.io.session.clone(),
            self.io.keys.command.clone(),
            self.bg_tx.clone(),
        );
        tokio::spawn(async move {
            let reply = request_sealed(
                &s,
                &k,
                &cmd,
                &auth,
                Domain::OperatorCommand,
                Duration::from_secs(3),
            )
            .await;
            let _ = tx.send(Background::Hold {
                seq: cmd.seq,
                reply,
            });
        });
    }

    /// The engage key: a new handshake, unless one is under way.
    fn engage(&mut self) {
        if self.handshaking {
            info!("a handshake is already under way");
            return;
        }
        self.handshaking = true;
        self.send(UiUpdate::Handshaking(true));
        info!("new handshake (engage)");
        let (s, k, c, id, tx) = (
            self.io.session.clone(),
            self.io.keys.clone(),
            self.io.cfg.clone(),
            self.io.args.client_id.clone(),
            self.bg_tx.clone(),
        );
        let (n, clock) = (self.io.args.probes, self.io.clock);
        // While the session lasts the server wants proof of its key.
        self.proof_counter += 1;
        let proof = self
            .io
            .session_keys
            .for_token(self.current.session_token)
            .map(|auth| Proof {
                token: self.current.session_token,
                counter: self.proof_counter,
                auth,
            });
        tokio::spawn(async move {
            let r = handshake(&s, &k, &c, &id, n, clock, proof).await;
            let _ = tx.send(Background::Handshake(Box::new(r)));
        });
    }

    fn on_background(&mut self, b: Background) {
        match b {
            Background::Handshake(r) => {
                let r = *r;
                self.handshaking = false;
                self.send(UiUpdate::Handshaking(false));
                match r {
                    Ok((Outcome::Accepted { accept: a, .. }, _))
                        if a.server_id != self.current.server_id =>
                    {
                        // Only the server of this session can continue it.
                        let why = format!(
                            "new handshake answered by server {}, not by this session's server {}: \
                             ignored",
                            a.server_id, self.current.server_id
                        );
                        warn!("{why}");
                        self.send(UiUpdate::Refused(why));
                    }
                    Ok((Outcome::Accepted { accept: a, key }, _)) => {
                        info!(
                            "new session accepted: T = {:.3} ms certified, eta_min = {:.4}; \
                             guarantee: {}",
                            a.certified_delay_s * 1e3,
                            a.eta_min,
                            a.public().guarantee_text()
                        );
                        self.io
                            .session_keys
                            .install(a.session_token, &key, a.link_rate_hz);
                        self.io.session_cell.set(a.session_token, a.watchdog_s);
                        self.summary.sessions_accepted += 1;
                        self.summary.accept = Some(a.public());
                        self.current = *a;
                        self.show_session();
                    }
                    Ok((Outcome::Refused(r), _)) => {
                        warn!("new handshake refused: {r}");
                        self.send(UiUpdate::Refused(r.to_string()));
                    }
                    Ok((Outcome::Ambiguous(why), _)) => {
                        warn!("new handshake: {why}");
                        self.send(UiUpdate::Refused(why));
                    }
                    Err(e) => {
                        warn!("new handshake failed: {e:#}");
                        self.send(UiUpdate::Refused(format!("{e:#}")));
                    }
                }
            }
            Background::Hold { seq, reply } => match reply {
                Ok(OperatorCommandReply::Applied { .. }) => {
                    self.summary.hold_commands_applied += 1;
                    info!("hold #{seq}: applied by the server");
                }
                Ok(OperatorCommandReply::Refused { reason, .. }) => {
                    warn!("hold #{seq}: refused by the server: {reason}")
                }
                Err(e) => warn!("hold #{seq}: no answer: {e:#}"),
            },
            Background::MaxDelay { token, max_delay_s } => {
                self.send(UiUpdate::MaxDelay { token, max_delay_s });
            }
        }
    }

    /// Take the loop's news; the reason to stop, if there is one.
    fn poll_loop(&mut self, handle: &LoopHandle) -> Option<String> {
        if let Some(s) = self.io.snapshots.take_new() {
            self.snap = *s;
        }
        if let Some(t) = self.io.timing.take_new() {
            self.timing = t.clone();
        }
        if let Some(l) = self.snap.link_lost {
            if self.link_lost_seen != Some(l.at_s) {
                self.link_lost_seen = Some(l.at_s);
                self.summary.link_losses += 1;
                self.summary.link_lost = Some(l.why());
                warn!("{}", l.why());
            }
        }
        if handle.is_finished() {
            return Some("duration".to_string());
        }
        if !self.io.server_alive.load(Ordering::Relaxed) {
            warn!("the server's liveliness token is gone");
            return Some("server lost".to_string());
        }
        None
    }

    /// A dashboard frame, the status line and the status JSON, when due.
    async fn show(&mut self, every: Duration) {
        let clock = self.io.clock;
        let now = tokio::time::Instant::now();
        if let (Some(d), true) = (&self.dash, now >= self.next_frame) {
            self.next_frame = now + FRAME_PERIOD;
            d.send(UiUpdate::Frame(Box::new(LiveFrame {
                snap: self.snap,
                timing: self.timing.clone(),
                link: self.subscriber.summary(clock.now_s()),
            })));
        }
        if now >= self.next_status {
            self.next_status += every;
            let link = self.subscriber.summary(clock.now_s());
            if let Some(l) = &mut self.line {
                l.show(&self.snap, &self.timing, &link);
            }
            let status = Status {
                side: Side::Client,
                id: self.io.args.client_id.clone(),
                time_s: clock.now_s(),
                state: match (self.snap.link_lost, self.snap.server_state) {
                    (Some(_), _) => PeerState::LinkLost,
                    (None, Some(ServerState::Engaged)) => PeerState::Engaged,
                    (None, Some(ServerState::Hold)) => PeerState::Hold,
                    _ => PeerState::Connecting,
                },
                hold_cause: self.snap.hold_cause,
                peer: Some(self.io.keys.rig().to_string()),
                loop_timing: self.timing.clone(),
                link,
                certified_delay_s: Some(self.current.certified_delay_s),
                driver: Some(self.summary.driver.clone()),
                message: self.snap.link_lost.map(|l| l.why()),
                recording: self.io.record.as_ref().and_then(|r| r.status_text()),
                passivity: self.snap.passivity,
            };
            if let Err(e) = publish_status(&self.io.status_pub, &status).await {
                warn!("status: {e:#}");
            }
        }
    }
}
