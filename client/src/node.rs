//! The client process: the Zenoh side (async) around the master loop thread.
//!
//! Sequence: open the session; declare the liveliness token, the probe
//! queryable (the server measures the round trip to it), the slave-state
//! subscriber and the master-state publisher; wait for the server's session
//! queryable; measure the round trip with `--probes` probes; send the
//! handshake. Refused: print the reason, exit 3. Accepted: filter the slave
//! stream by the token, wait until the server's subscriber matches the
//! master-state publisher (puts before that are dropped at the writer), then
//! start the master loop and the pump.
//!
//! Then, until --duration, a signal, or the quit key: the dashboard (on a
//! terminal, [`crate::dashboard`]) or the status line, and the status JSON.
//! The dashboard's hold key sends an [`OperatorCommand`] to the server's
//! command queryable; its engage key runs a new handshake (a new session,
//! which engages a held server again); the loop thread learns the new
//! token through an atomic. Requests run as tasks: the main loop never waits
//! for the network, and the master loop never sees any of it.

use crate::cli::Args;
use crate::dashboard::view::{DashInfo, LiveFrame, SessionInfo};
use crate::dashboard::{Dashboard, UiCommand, UiUpdate, FRAME_PERIOD};
use crate::drivers::ClientDevice;
use teleop_common::device::MasterDevice;
use crate::logs::LogRouter;
use crate::master_loop::{ClientSnapshot, MasterIo, MasterLoop, MasterLoopParams};
use crate::status_line::StatusLine;
use anyhow::{anyhow, Context};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::{
    HandshakeAccept, HandshakeReply, HandshakeRequest, HoldCause, Keys, MasterImpedance,
    OperatorAction, OperatorCommand, OperatorCommandReply, PeerState, Side, SlaveState, Status,
    PROTOCOL_VERSION,
};
use teleop_common::site::master::MasterSite;
use teleop_common::stability::check_stability;
use teleop_net::handoff::{latest, queue};
use teleop_net::pubsub::{
    declare_alive_token, declare_state_subscriber, declare_status_publisher, publish_status,
    wait_for_subscribers, watch_liveliness, Liveness, StatePublisher, STATE_QUEUE_DEPTH,
};
use teleop_net::query::{measure_rtt, request, serve_probes, wait_for_queryable, RttMeasurement};
use teleop_net::record::Recorder;
use teleop_net::rt_loop::{spawn_loop, LoopConfig};
use teleop_net::summary_text::{link_line, loop_line, opt};
use teleop_net::{open_session, MonotonicClock};
use teleop_common::record::Row;
use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};
use tracing::{info, warn};

/// Key of this client's probe queryable; the server's `node::client_probe_key`
/// builds the same.
pub fn client_probe_key(keys: &Keys, client_id: &str) -> String {
    format!("{}/probe/client/{client_id}", keys.prefix())
}

/// Everything the client was started with, resolved.
pub struct ClientSetup {
    pub args: Args,
    pub cfg: Config,
    pub cfg_name: String,
    /// The master device `--driver` opened.
    pub device: Box<dyn ClientDevice>,
    /// Run the dashboard (from --ui and whether stdout is a terminal).
    pub dashboard: bool,
    /// Where log lines go; the dashboard captures them while it runs.
    pub logs: LogRouter,
}

/// How the handshake went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HandshakeOutcome {
    Accepted,
    Refused,
    /// No server answered.
    NoServer,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordInfo {
    pub path: PathBuf,
    pub rows_written: u64,
    pub rows_dropped: u64,
}

/// The exit summary (text, or JSON with --json). Times are loop time.
#[derive(Debug, Clone, Serialize)]
pub struct ClientSummary {
    pub client_id: String,
    pub rig: String,
    pub config: String,
    /// The master device's name (`MasterDevice::name`).
    pub driver: String,
    pub handshake: HandshakeOutcome,
    /// The refusal (or why no server answered), in words.
    pub refusal: Option<String>,
    pub accept: Option<HandshakeAccept>,
    /// Round trip the client's probes measured before the handshake [s].
    pub probe_rtt_p50_s: Option<f64>,
    pub probe_rtt_p99_s: Option<f64>,
    /// Sessions the server accepted: the first handshake and every new one
    /// (engage key). `accept` is the last.
    pub sessions_accepted: u64,
    /// Hold commands sent (hold key), and those the server applied.
    pub hold_commands: u64,
    pub hold_commands_applied: u64,
    pub stop_reason: String,
    /// Achieved master loop rate: ticks / elapsed [Hz].
    pub master_rate_hz: Option<f64>,
    pub master_loop: Option<LoopTimingSummary>,
    /// Slave states the loop took per second [Hz].
    pub link_rate_to_master_hz: Option<f64>,
    /// The slave-state stream, as the subscriber saw it.
    pub link_to_master: LinkSummary,
    pub master_states_sent: u64,
    /// Round trip from the state headers' echoes [us].
    pub rtt_p50_us: Option<f64>,
    pub rtt_p99_us: Option<f64>,
    pub server_state_final: Option<String>,
    pub server_hold_cause_final: Option<HoldCause>,
    /// When the simulated operator felt the puncture [s after engagement].
    pub puncture_felt_s: Option<f64>,
    pub task_done: bool,
    pub refused_samples: u64,
    pub record: Option<RecordInfo>,
}

impl ClientSummary {
    /// The process exit status this summary calls for.
    pub fn exit_code(&self) -> i32 {
        match self.handshake {
            HandshakeOutcome::Accepted if self.stop_reason == "server lost" => 4,
            HandshakeOutcome::Accepted => 0,
            HandshakeOutcome::Refused => 3,
            HandshakeOutcome::NoServer => 4,
        }
    }

    fn empty(args: &Args, cfg_name: &str, driver: &str) -> Self {
        ClientSummary {
            client_id: args.client_id.clone(),
            rig: args.rig.clone(),
            config: cfg_name.to_string(),
            driver: driver.to_string(),
            handshake: HandshakeOutcome::NoServer,
            refusal: None,
            accept: None,
            probe_rtt_p50_s: None,
            probe_rtt_p99_s: None,
            sessions_accepted: 0,
            hold_commands: 0,
            hold_commands_applied: 0,
            stop_reason: String::new(),
            master_rate_hz: None,
            master_loop: None,
            link_rate_to_master_hz: None,
            link_to_master: LinkSummary::default(),
            master_states_sent: 0,
            rtt_p50_us: None,
            rtt_p99_us: None,
            server_state_final: None,
            server_hold_cause_final: None,
            puncture_felt_s: None,
            task_done: false,
            refused_samples: 0,
            record: None,
        }
    }
}

/// The handshake request for this config.
pub fn request_from_config(
    cfg: &Config,
    client_id: &str,
    measured_rtt_p99_s: Option<f64>,
) -> HandshakeRequest {
    HandshakeRequest {
        protocol_version: PROTOCOL_VERSION,
        client_id: client_id.to_string(),
        master: MasterImpedance {
            inertia_kg_m2: cfg.master.desired.inertia,
            damping_n_m_s_per_rad: cfg.master.desired.damping,
            stiffness_n_m_per_rad: cfg.master.desired.stiffness,
            lever_arm_m: cfg.master.lever_arm,
        },
        position_scale_m_per_rad: cfg.scaling.position,
        force_scale: cfg.scaling.force,
        force_filter: cfg.filters.force,
        link_rate_hz: cfg.link.rate_hz,
        master_rate_hz: cfg.master.rate_hz,
        declared_delay_bound_s: cfg.link.delay_bound_s,
        measured_rtt_p99_s,
        allow_unstable: false,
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

/// Probe the round trip to the server (after a short warm-up), then send
/// the handshake; the reply and the probes' figures. Used for the first
/// session and for every new handshake the operator asks for.
pub async fn handshake(
    session: &zenoh::Session,
    keys: &Keys,
    cfg: &Config,
    client_id: &str,
    probes: usize,
    clock: MonotonicClock,
) -> anyhow::Result<(HandshakeReply, RttMeasurement)> {
    // Warm-up: the first queries on a fresh route are slower (ms) than the
    // link is; they would inflate the p99 that enters the certificate.
    measure_rtt(
        session,
        &keys.probe,
        clock,
        3,
        Duration::from_millis(1),
        Duration::from_secs(2),
    )
    .await
    .context("probing the server")?;
    let rtt = measure_rtt(
        session,
        &keys.probe,
        clock,
        probes,
        Duration::from_millis(2),
        Duration::from_secs(2),
    )
    .await
    .context("measuring the round trip to the server")?;
    info!(
        "round trip to the server: {} of {} probes, p50 {:.1} us, p99 {:.1} us",
        rtt.answered,
        rtt.sent,
        rtt.p50_s.unwrap_or(f64::NAN) * 1e6,
        rtt.p99_s.unwrap_or(f64::NAN) * 1e6
    );
    let req = request_from_config(cfg, client_id, rtt.p99_s);
    let reply: HandshakeReply = request(session, &keys.session, &req, Duration::from_secs(20))
        .await
        .context("handshake")?;
    Ok((reply, rtt))
}

/// Largest round trip the accepted pair tolerates [s]: the client's master
/// side with the Accept's slave impedance and position filter, checked as the
/// server did (DESIGN §5). `None` if it fails even at T = 0 or cannot be checked.
pub fn tolerated_delay_s(cfg: &Config, a: &HandshakeAccept) -> Option<f64> {
    let mut c = cfg.clone();
    c.slave.desired.mass = a.slave.mass_kg;
    c.slave.desired.damping = a.slave.damping_n_s_per_m;
    c.slave.desired.stiffness = a.slave.stiffness_n_per_m;
    c.filters.position = a.position_filter;
    check_stability(&c.two_port(), a.certified_delay_s)
        .ok()?
        .max_delay_s
}

/// Results of the work the main loop hands to tasks (it never waits on them).
enum Background {
    Handshake(anyhow::Result<(HandshakeReply, RttMeasurement)>),
    Hold {
        seq: u64,
        reply: anyhow::Result<OperatorCommandReply>,
    },
    MaxDelay {
        token: u64,
        max_delay_s: Option<f64>,
    },
}

fn spawn_tolerated_delay(cfg: &Config, a: &HandshakeAccept, tx: &UnboundedSender<Background>) {
    let (cfg, a, tx) = (cfg.clone(), a.clone(), tx.clone());
    tokio::task::spawn_blocking(move || {
        let max_delay_s = tolerated_delay_s(&cfg, &a);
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

/// Run the client: handshake, session, summary.
pub async fn run(setup: ClientSetup) -> anyhow::Result<ClientSummary> {
    let ClientSetup {
        args,
        cfg,
        cfg_name,
        device,
        dashboard,
        logs,
    } = setup;
    let mut summary = ClientSummary::empty(&args, &cfg_name, device.name());
    let keys = Keys::new(&args.rig).map_err(|e| anyhow!("--rig: {e}"))?;
    let clock = MonotonicClock::new();
    let zargs = args.zenoh_args();
    let session = open_session(&zargs).await?;
    info!(
        "zenoh session open ({}), rig {}, client {}",
        teleop_net::zenoh_opts::describe(&zargs),
        keys.rig(),
        args.client_id
    );
    let alive_key = keys
        .alive_client(&args.client_id)
        .map_err(|e| anyhow!("--client-id: {e}"))?;
    let alive_token = declare_alive_token(&session, &alive_key).await?;
    let probes = serve_probes(&session, &client_probe_key(&keys, &args.client_id)).await?;
    let (subscriber, slave_rx) =
        declare_state_subscriber::<SlaveState, _>(&session, &keys.slave_state, clock).await?;
    let publisher = StatePublisher::declare(&session, &keys.master_state).await?;
    let sent = publisher.counters();
    let status_pub = declare_status_publisher(&session, &keys.status_client).await?;
    let server_alive = Arc::new(AtomicBool::new(false));
    let sa = server_alive.clone();
    let _watch = watch_liveliness(&session, &keys.alive_server, move |c| {
        sa.store(matches!(c, Liveness::Alive(_)), Ordering::Relaxed);
    })
    .await?;

    // Find the server, measure, handshake.
    let wait = Duration::from_secs_f64(args.wait_server);
    if !wait_for_queryable(&session, &keys.session, wait).await? {
        summary.refusal = Some(format!(
            "no server answered on {} within {:.1} s: is teleop-server running for rig {:?}, \
             and does --connect reach it (with a secured Zenoh config: does the CA accept the \
             server's certificate, and the server this user and password)?",
            keys.session,
            wait.as_secs_f64(),
            keys.rig()
        ));
        summary.stop_reason = "no server".into();
        let _ = session.close().await;
        return Ok(summary);
    }
    let (reply, rtt) =
        handshake(&session, &keys, &cfg, &args.client_id, args.probes, clock).await?;
    summary.probe_rtt_p50_s = rtt.p50_s;
    summary.probe_rtt_p99_s = rtt.p99_s;
    let accept = match reply {
        HandshakeReply::Refuse(r) => {
            summary.handshake = HandshakeOutcome::Refused;
            summary.refusal = Some(r.to_string());
            summary.stop_reason = "refused".into();
            drop(alive_token);
            let _ = session.close().await;
            return Ok(summary);
        }
        HandshakeReply::Accept(a) => a,
    };
    summary.handshake = HandshakeOutcome::Accepted;
    summary.accept = Some(accept.clone());
    summary.sessions_accepted = 1;
    info!(
        "handshake accepted: T = {:.3} ms certified, eta_min = {:.4}, slave at {} Hz, link at {} Hz",
        accept.certified_delay_s * 1e3,
        accept.eta_min,
        accept.slave_rate_hz,
        accept.link_rate_hz
    );
    subscriber.set_session_token(Some(accept.session_token));
    if !wait_for_subscribers(publisher.publisher(), Duration::from_secs(5)).await? {
        warn!("the server's master-state subscriber did not match within 5 s; sending anyway");
    }

    // The loop.
    let (master_tx, master_rx) = queue(STATE_QUEUE_DEPTH);
    let (snapshot_tx, mut snapshot_rx) = latest::<ClientSnapshot>();
    let stop = Arc::new(AtomicBool::new(false));
    let token = Arc::new(AtomicU64::new(accept.session_token));
    let recorder = match &args.record {
        Some(p) => Some(Recorder::<Row>::create(p, 30_000)?),
        None => None,
    };
    let site =
        MasterSite::new(cfg.master_site_params()).map_err(|e| anyhow!("master controller: {e}"))?;
    let period_s = 1.0 / cfg.master.rate_hz;
    let params = MasterLoopParams {
        link_every: (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64,
        max_ticks: args.duration.map(|d| (d / period_s).round() as u64),
    };
    let keyboard = device.keyboard_target();
    let io = MasterIo {
        slave_rx,
        master_tx,
        snapshot_tx,
        stop: stop.clone(),
        token: token.clone(),
        record: recorder.as_ref().map(|r| r.sink()),
    };
    let mut body =
        MasterLoop::new(params, site, device, io).with_unix_offset(clock.unix_offset_s());
    let mut handle = spawn_loop(
        loop_config(
            LoopConfig::new("master-loop", period_s).with_spin_margin_s(args.spin_us * 1e-6),
            args.rt_priority,
        ),
        clock,
        move |t| body.tick(t),
    )
    .context("cannot start the master loop thread")?;
    let mut timing_rx = std::mem::replace(&mut handle.timing, latest().1);
    let pump = tokio::spawn(publisher.pump_queue(master_rx));

    // The dashboard, or the status line; status JSON either way.
    let (bg_tx, mut bg_rx) = unbounded_channel::<Background>();
    let (mut dash, mut ui_commands) = if dashboard {
        let info = DashInfo {
            client_id: args.client_id.clone(),
            rig: keys.rig().to_string(),
            config: cfg_name.clone(),
            kp_m_per_rad: cfg.scaling.position,
            kf: cfg.scaling.force,
            keyboard: keyboard.is_some(),
        };
        match Dashboard::start(info, keyboard, logs.clone()) {
            Ok((d, rx)) => (Some(d), Some(rx)),
            Err(e) => {
                // Do not leave the loop running without a way to stop it.
                stop.store(true, Ordering::Relaxed);
                return Err(e.context("cannot start the dashboard (try --ui lines)"));
            }
        }
    } else {
        (None, None)
    };
    let mut current = accept.clone();
    if let Some(d) = &dash {
        d.send(UiUpdate::Session(Box::new(SessionInfo {
            accept: current.clone(),
            max_delay_s: None,
        })));
        spawn_tolerated_delay(&cfg, &current, &bg_tx);
    }
    let mut line = dash.is_none().then(|| StatusLine::new(args.json));
    let every = Duration::from_secs_f64(args.status_every);
    let mut snap = ClientSnapshot::default();
    let mut timing = LoopTimingSummary::default();
    let mut next_status = tokio::time::Instant::now() + every;
    let mut next_frame = tokio::time::Instant::now();
    let mut handshaking = false;
    let mut hold_seq = 0u64;
    let signal = stop_signal();
    tokio::pin!(signal);
    let stop_reason = loop {
        tokio::select! {
            r = &mut signal => break r,
            c = next_command(&mut ui_commands) => match c {
                None => break "dashboard ended".to_string(),
                Some(UiCommand::Quit) => break "quit".to_string(),
                Some(UiCommand::Hold) => {
                    hold_seq += 1;
                    summary.hold_commands += 1;
                    let cmd = OperatorCommand {
                        protocol_version: PROTOCOL_VERSION,
                        client_id: args.client_id.clone(),
                        session_token: current.session_token,
                        seq: hold_seq,
                        action: OperatorAction::Hold,
                    };
                    info!("hold #{hold_seq}: asking the server to hold");
                    let (s, k, tx) = (session.clone(), keys.command.clone(), bg_tx.clone());
                    tokio::spawn(async move {
                        let reply = request(&s, &k, &cmd, Duration::from_secs(3)).await;
                        let _ = tx.send(Background::Hold { seq: cmd.seq, reply });
                    });
                }
                Some(UiCommand::Engage) => {
                    if handshaking {
                        info!("a handshake is already under way");
                    } else {
                        handshaking = true;
                        if let Some(d) = &dash {
                            d.send(UiUpdate::Handshaking(true));
                        }
                        info!("new handshake (engage)");
                        let (s, k, c, id, tx) = (
                            session.clone(),
                            keys.clone(),
                            cfg.clone(),
                            args.client_id.clone(),
                            bg_tx.clone(),
                        );
                        let n = args.probes;
                        tokio::spawn(async move {
                            let r = handshake(&s, &k, &c, &id, n, clock).await;
                            let _ = tx.send(Background::Handshake(r));
                        });
                    }
                }
            },
            Some(b) = bg_rx.recv() => match b {
                Background::Handshake(r) => {
                    handshaking = false;
                    if let Some(d) = &dash {
                        d.send(UiUpdate::Handshaking(false));
                    }
                    match r {
                        Ok((HandshakeReply::Accept(a), _)) => {
                            info!(
                                "new session accepted: T = {:.3} ms certified, eta_min = {:.4}",
                                a.certified_delay_s * 1e3,
                                a.eta_min
                            );
                            subscriber.set_session_token(Some(a.session_token));
                            token.store(a.session_token, Ordering::Relaxed);
                            summary.sessions_accepted += 1;
                            summary.accept = Some(a.clone());
                            current = a;
                            if let Some(d) = &dash {
                                d.send(UiUpdate::Session(Box::new(SessionInfo {
                                    accept: current.clone(),
                                    max_delay_s: None,
                                })));
                                spawn_tolerated_delay(&cfg, &current, &bg_tx);
                            }
                        }
                        Ok((HandshakeReply::Refuse(r), _)) => {
                            warn!("new handshake refused: {r}");
                            if let Some(d) = &dash {
                                d.send(UiUpdate::Refused(r.to_string()));
                            }
                        }
                        Err(e) => {
                            warn!("new handshake failed: {e:#}");
                            if let Some(d) = &dash {
                                d.send(UiUpdate::Refused(format!("{e:#}")));
                            }
                        }
                    }
                }
                Background::Hold { seq, reply } => match reply {
                    Ok(OperatorCommandReply::Applied { .. }) => {
                        summary.hold_commands_applied += 1;
                        info!("hold #{seq}: applied by the server");
                    }
                    Ok(OperatorCommandReply::Refused { reason, .. }) => {
                        warn!("hold #{seq}: refused by the server: {reason}")
                    }
                    Err(e) => warn!("hold #{seq}: no answer: {e:#}"),
                },
                Background::MaxDelay { token, max_delay_s } => {
                    if let Some(d) = &dash {
                        d.send(UiUpdate::MaxDelay { token, max_delay_s });
                    }
                }
            },
            _ = tokio::time::sleep(Duration::from_millis(10)) => {}
        }
        if let Some(s) = snapshot_rx.take_new() {
            snap = *s;
        }
        if let Some(t) = timing_rx.take_new() {
            timing = t.clone();
        }
        if handle.is_finished() {
            break "duration".to_string();
        }
        if !server_alive.load(Ordering::Relaxed) {
            warn!("the server's liveliness token is gone");
            break "server lost".to_string();
        }
        let now = tokio::time::Instant::now();
        if let (Some(d), true) = (&dash, now >= next_frame) {
            next_frame = now + FRAME_PERIOD;
            d.send(UiUpdate::Frame(Box::new(LiveFrame {
                snap,
                timing: timing.clone(),
                link: subscriber.summary(clock.now_s()),
            })));
        }
        if now >= next_status {
            next_status += every;
            let link = subscriber.summary(clock.now_s());
            if let Some(l) = &mut line {
                l.show(&snap, &timing, &link);
            }
            let status = Status {
                side: Side::Client,
                id: args.client_id.clone(),
                time_s: clock.now_s(),
                state: match snap.server_state {
                    Some(teleop_common::protocol::ServerState::Engaged) => PeerState::Engaged,
                    Some(teleop_common::protocol::ServerState::Hold) => PeerState::Hold,
                    _ => PeerState::Connecting,
                },
                hold_cause: snap.hold_cause,
                session_token: Some(current.session_token),
                peer: Some(keys.rig().to_string()),
                loop_timing: timing.clone(),
                link,
                certified_delay_s: Some(current.certified_delay_s),
                driver: Some(summary.driver.clone()),
                message: None,
            };
            if let Err(e) = publish_status(&status_pub, &status).await {
                warn!("status: {e:#}");
            }
        }
    };
    // Give the terminal back first: what follows may print.
    if let Some(d) = dash.take() {
        if let Err(e) = d.finish() {
            warn!("dashboard: {e:#}");
        }
    }
    if let Some(l) = &mut line {
        l.finish();
    }
    info!("stopping ({stop_reason})");
    stop.store(true, Ordering::Relaxed);
    let report = tokio::task::spawn_blocking(move || handle.join())
        .await
        .map_err(|e| anyhow!("joining the master loop: {e}"))?
        .map_err(|e| anyhow!("{e}"))?;
    // The session is over: say so at once (the server holds on the lost
    // token within milliseconds instead of waiting for its watchdog).
    drop(alive_token);
    if let Some(s) = snapshot_rx.take_new() {
        snap = *s;
    }
    if tokio::time::timeout(Duration::from_secs(2), pump)
        .await
        .is_err()
    {
        warn!("the master-state publisher did not finish within 2 s");
    }
    probes.abort();
    if let Some(r) = recorder {
        let s = r.finish()?;
        summary.record = Some(RecordInfo {
            path: s.path,
            rows_written: s.rows_written,
            rows_dropped: s.rows_dropped,
        });
    }
    let link = subscriber.summary(clock.now_s());
    drop(subscriber);
    summary.stop_reason = stop_reason;
    summary.master_rate_hz = (snap.t_s > 0.0).then(|| (snap.ticks - 1) as f64 / snap.t_s);
    summary.master_loop = Some(report.timing);
    summary.link_rate_to_master_hz = snap.slave_rate_hz();
    summary.rtt_p50_us = link.rtt_p50_s.map(|r| r * 1e6);
    summary.rtt_p99_us = link.rtt_p99_s.map(|r| r * 1e6);
    summary.link_to_master = link;
    summary.master_states_sent = sent.sent.load(Ordering::Relaxed);
    summary.server_state_final = snap.server_state.map(|s| s.to_string());
    summary.server_hold_cause_final = snap.hold_cause;
    summary.puncture_felt_s = snap.puncture_felt_s;
    summary.task_done = snap.task_done;
    summary.refused_samples = snap.refused_samples;
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    Ok(summary)
}

/// The summary as text, for a person.
pub fn print_text(s: &ClientSummary) {
    println!(
        "teleop-client summary (client {}, rig {}, {}, driver {})",
        s.client_id, s.rig, s.config, s.driver
    );
    match (&s.handshake, &s.accept) {
        (HandshakeOutcome::Accepted, Some(a)) => println!(
            "  handshake: accepted, T = {:.3} ms certified, eta_min = {:.4} (probes: rtt p50 {} p99 {})",
            a.certified_delay_s * 1e3,
            a.eta_min,
            opt(s.probe_rtt_p50_s, 1e6, "us"),
            opt(s.probe_rtt_p99_s, 1e6, "us")
        ),
        (HandshakeOutcome::Refused, _) => println!(
            "  handshake: REFUSED: {}",
            s.refusal.as_deref().unwrap_or("?")
        ),
        _ => println!(
            "  handshake: no server: {}",
            s.refusal.as_deref().unwrap_or("?")
        ),
    }
    if s.handshake != HandshakeOutcome::Accepted {
        return;
    }
    println!(
        "  stopped by: {}; server state at the end: {}{}",
        s.stop_reason,
        s.server_state_final.as_deref().unwrap_or("-"),
        s.server_hold_cause_final
            .map_or(String::new(), |c| format!(" ({c})"))
    );
    println!(
        "  sessions accepted: {}; hold commands: {} sent, {} applied",
        s.sessions_accepted, s.hold_commands, s.hold_commands_applied
    );
    if let Some(t) = &s.master_loop {
        println!("{}", loop_line("master", s.master_rate_hz, t));
    }
    println!(
        "{}",
        link_line("slave->master", s.link_rate_to_master_hz, &s.link_to_master)
    );
    println!(
        "  master states sent: {}; operator felt the puncture: {}",
        s.master_states_sent,
        opt(s.puncture_felt_s, 1.0, "s")
    );
    if let Some(r) = &s.record {
        println!(
            "  record: {} ({} rows, {} dropped)",
            r.path.display(),
            r.rows_written,
            r.rows_dropped
        );
    }
}

/// The loop thread's scheduling: SCHED_FIFO when asked for.
fn loop_config(c: LoopConfig, rt_priority: Option<i32>) -> LoopConfig {
    match rt_priority {
        Some(p) => c.with_realtime_priority(p),
        None => c,
    }
}
