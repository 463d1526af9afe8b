//! The server process: the Zenoh side (async) around the slave loop thread.
//!
//! Threads and handoffs:
//! - the slave loop thread ([`crate::slave_loop`]) at slave.rate_hz;
//! - Zenoh's callback threads: the master-state subscriber decodes,
//!   validates, filters by session token and sequence number, and writes the
//!   newest message into a handoff the loop reads; liveliness changes set the
//!   loop's `peer_alive` flag;
//! - tokio tasks: the publisher pump (the loop's SlaveState handoff ->
//!   Zenoh), the handshake and probe queryables, the monitor (snapshots ->
//!   logs, status JSON).
//!
//! Handshake: version; busy (another live client holds the rig); scaling;
//! the client's liveliness token; `--probes` round-trip probes to the
//! client's probe queryable; the Llewellyn check in
//! [`crate::handshake::evaluate`] at T = certified_delay_s(max(client p99,
//! server p99)); on Accept the subscriber switches to the new token, the
//! loop gets an [`EngageCommand`], and only then is the Accept sent.

use crate::cli::Args;
use crate::handshake::{self, Decision};
use crate::model::ModelOrigin;
use crate::slave_loop::{
    EngageCommand, FinalReport, HoldEvent, LoopFlags, LoopIo, OperatorHold, SlaveLoop,
    SlaveLoopParams, Snapshot,
};
use crate::status_view::{format_view, StatusView, ViewInputs};
use anyhow::{anyhow, Context};
use serde::Serialize;
use std::collections::HashSet;
use std::path::PathBuf;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::hysteresis::HysteresisModel;
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::{
    HandshakeReply, HandshakeRequest, HoldCause, Keys, MasterState, OperatorAction,
    OperatorCommand, OperatorCommandReply, PeerState, Probe, ProbeReply, Refusal, ServerState,
    Side, Status, PROTOCOL_VERSION,
};
use teleop_common::site::slave::SlaveSite;
use teleop_net::handoff::{latest, queue, LatestWriter};
use teleop_net::pubsub::{
    declare_alive_token, declare_state_subscriber, declare_status_publisher, publish_status,
    watch_liveliness, Liveness, StatePublisher, StateSubscriber, STATE_QUEUE_DEPTH,
};
use teleop_net::query::{declare_typed_queryable, measure_rtt, Incoming};
use teleop_net::record::Recorder;
use teleop_net::rt_loop::{spawn_loop, LoopConfig};
use teleop_net::summary_text::{link_line, loop_line, opt};
use teleop_net::{open_session, MonotonicClock};
use teleop_common::record::Row;
use crate::drivers::ServerStage;
use teleop_common::device::StageDriver;
use tracing::{error, info, warn};

/// Key of a client's probe queryable (the server measures the round trip
/// to it at the handshake). The client declares the same key.
pub fn client_probe_key(keys: &Keys, client_id: &str) -> String {
    format!("{}/probe/client/{client_id}", keys.prefix())
}

/// Everything the server was started with, resolved.
pub struct ServerSetup {
    pub args: Args,
    pub cfg: Config,
    pub cfg_name: String,
    pub model: HysteresisModel,
    pub model_origin: ModelOrigin,
    /// The stage driver `--driver` opened.
    pub stage: Box<dyn ServerStage>,
    /// The status view on stderr (also the log writer).
    pub view: StatusView,
}

/// One accepted session, for the summary.
#[derive(Debug, Clone, Serialize)]
pub struct SessionRecord {
    pub client_id: String,
    pub token: u64,
    pub certified_delay_s: f64,
    pub eta_min: f64,
    pub client_rtt_p99_s: Option<f64>,
    pub server_rtt_p99_s: Option<f64>,
    pub unstable_override: bool,
}

/// Handshake counters.
#[derive(Debug, Clone, Default, Serialize)]
pub struct HandshakeCounts {
    pub accepted: u64,
    pub refused: u64,
    /// Requests that did not decode or validate (also counted as refused).
    pub bad_requests: u64,
    /// The last refusal, in words.
    pub last_refusal: Option<String>,
}

/// Payloads that were counted and ignored.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Rejected {
    /// Master-state payloads that did not decode or validate.
    pub master_state: u64,
    /// Valid master states of another session.
    pub master_state_foreign: u64,
    /// Handshake queries that did not decode or validate.
    pub session_queries: u64,
    /// Probe queries that did not decode.
    pub probe_queries: u64,
    /// Loop samples whose inputs the controller refused (NaN, inf).
    pub refused_samples: u64,
}

/// The record file's fate.
#[derive(Debug, Clone, Serialize)]
pub struct RecordInfo {
    pub path: PathBuf,
    pub rows_written: u64,
    pub rows_dropped: u64,
}

/// The exit summary (printed as text, or as JSON with --json). Times are
/// loop time: seconds since the loop's first tick.
#[derive(Debug, Clone, Serialize)]
pub struct ServerSummary {
    pub rig: String,
    pub config: String,
    /// The stage driver's name (`StageDriver::name`).
    pub driver: String,
    pub model: ModelOrigin,
    /// Why the server stopped: "SIGINT", "SIGTERM", "duration", "loop ended".
    pub stop_reason: String,
    pub state_final: String,
    pub hold_cause_final: Option<HoldCause>,
    pub handshakes: HandshakeCounts,
    pub sessions: Vec<SessionRecord>,
    pub holds: Vec<HoldEvent>,
    /// Achieved loop rate: ticks / elapsed [Hz].
    pub slave_rate_hz: Option<f64>,
    pub slave_loop: LoopTimingSummary,
    /// Master states the loop took per second over the last session [Hz].
    pub link_rate_to_slave_hz: Option<f64>,
    /// The master-state stream, as the subscriber saw it.
    pub link_to_slave: LinkSummary,
    pub slave_states_sent: u64,
    pub rejected: Rejected,
    /// Last session: when it engaged [s, loop time].
    pub engaged_at_s: Option<f64>,
    /// Last session: RMS of xs - xr while engaged [nm].
    pub tracking_rms_nm: Option<f64>,
    /// Last session: largest |Fe| while engaged [N].
    pub peak_force_n: Option<f64>,
    /// Last session: the simulated membrane broke this long after engagement [s].
    pub puncture_time_s: Option<f64>,
    /// The stage reached the safe position and 0 V before the loop ended.
    pub ramped_down: bool,
    pub record: Option<RecordInfo>,
}

/// Who holds the rig, shared by the handshake task and the liveliness callback.
#[derive(Debug, Default)]
struct Holder {
    client_id: Option<String>,
    token: Option<u64>,
}

/// State shared by the tasks of the server.
struct Shared {
    keys: Keys,
    /// The stage driver's name, for status and summary.
    driver: String,
    cfg: Config,
    args: Args,
    clock: MonotonicClock,
    session: zenoh::Session,
    flags: Arc<LoopFlags>,
    holder: Mutex<Holder>,
    alive: Mutex<HashSet<String>>,
    latest: Mutex<Option<Snapshot>>,
    certified_delay_s: Mutex<Option<f64>>,
    counts: Mutex<HandshakeCounts>,
    sessions: Mutex<Vec<SessionRecord>>,
    bad_probes: AtomicU64,
    subscriber: StateSubscriber<MasterState>,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// A fresh, non-zero session token.
fn new_token() -> u64 {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    h.write_u32(std::process::id());
    h.finish().max(1)
}

/// Waits for Ctrl-C, SIGTERM or the duration; returns which.
async fn stop_signal(duration_s: Option<f64>) -> String {
    let mut term = match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
        Ok(s) => Some(s),
        Err(e) => {
            warn!("cannot watch SIGTERM: {e}");
            None
        }
    };
    let term = async {
        match term.as_mut() {
            Some(t) => {
                t.recv().await;
            }
            None => std::future::pending::<()>().await,
        }
    };
    let duration = async {
        match duration_s {
            Some(d) => tokio::time::sleep(Duration::from_secs_f64(d)).await,
            None => std::future::pending::<()>().await,
        }
    };
    tokio::select! {
        _ = tokio::signal::ctrl_c() => "SIGINT".into(),
        _ = term => "SIGTERM".into(),
        _ = duration => "duration".into(),
    }
}

/// Run the server until a stop signal; returns its summary.
pub async fn run(setup: ServerSetup) -> anyhow::Result<ServerSummary> {
    let ServerSetup {
        args,
        cfg,
        cfg_name,
        model,
        model_origin,
        stage,
        view,
    } = setup;
    let keys = Keys::new(&args.rig).map_err(|e| anyhow!("--rig: {e}"))?;
    let driver = stage.name().to_string();
    let clock = MonotonicClock::new();
    let zargs = args.zenoh_args();
    let session = open_session(&zargs).await?;
    info!(
        "zenoh session open ({}), rig {}",
        teleop_net::zenoh_opts::describe(&zargs),
        keys.rig()
    );
    let alive_token = declare_alive_token(&session, &keys.alive_server).await?;
    let (subscriber, master_rx) =
        declare_state_subscriber::<MasterState, _>(&session, &keys.master_state, clock).await?;
    let publisher = StatePublisher::declare(&session, &keys.slave_state).await?;
    let sent = publisher.counters();
    let status_pub = declare_status_publisher(&session, &keys.status_server).await?;

    let flags = Arc::new(LoopFlags::default());
    let shared = Arc::new(Shared {
        keys: keys.clone(),
        driver: driver.clone(),
        cfg: cfg.clone(),
        args: args.clone(),
        clock,
        session: session.clone(),
        flags: flags.clone(),
        holder: Mutex::default(),
        alive: Mutex::default(),
        latest: Mutex::new(None),
        certified_delay_s: Mutex::new(None),
        counts: Mutex::default(),
        sessions: Mutex::default(),
        bad_probes: AtomicU64::new(0),
        subscriber,
    });

    // Liveliness of the clients: the holder's flag for the loop.
    let sh = shared.clone();
    let _live = watch_liveliness(&session, &keys.alive_client_any, move |change| {
        let (key, alive) = match &change {
            Liveness::Alive(k) => (k, true),
            Liveness::Gone(k) => (k, false),
        };
        let Some(id) = sh.keys.client_id_of(key) else {
            return;
        };
        if alive {
            lock(&sh.alive).insert(id.to_string());
        } else {
            lock(&sh.alive).remove(id);
        }
        if lock(&sh.holder).client_id.as_deref() == Some(id) {
            sh.flags.peer_alive.store(alive, Ordering::Relaxed);
            if !alive {
                warn!("client {id}: liveliness token gone");
            }
        }
    })
    .await?;

    // The loop and its handoffs.
    let (slave_tx, slave_rx) = queue(STATE_QUEUE_DEPTH);
    let (cmd_tx, commands) = latest();
    let (hold_tx, operator) = latest();
    let (snapshot_tx, mut snapshot_rx) = latest();
    let (final_tx, mut final_rx) = latest::<FinalReport>();
    let recorder = match &args.record {
        Some(p) => Some(Recorder::<Row>::create(p, 30_000)?),
        None => None,
    };
    let io = LoopIo {
        master_rx,
        commands,
        operator,
        slave_tx,
        snapshot_tx,
        final_tx,
        flags: flags.clone(),
        record: recorder.as_ref().map(|r| r.sink()),
    };
    let params = SlaveLoopParams::new(cfg.clone());
    let site = SlaveSite::new(
        cfg.slave_site_params(cfg.certified_delay_s(None)),
        model
            .compensator(0.0)
            .map_err(|e| anyhow!("hysteresis model: {e}"))?,
    )
    .map_err(|e| anyhow!("slave controller: {e}"))?;
    let mut body = SlaveLoop::new(params, site, stage, io).with_unix_offset(clock.unix_offset_s());
    let period_s = 1.0 / cfg.slave.rate_hz;
    let mut handle = spawn_loop(
        loop_config(
            LoopConfig::new("slave-loop", period_s).with_spin_margin_s(args.spin_us * 1e-6),
            args.rt_priority,
        ),
        clock,
        move |t| body.tick(t),
    )
    .context("cannot start the slave loop thread")?;
    let mut timing_rx = std::mem::replace(&mut handle.timing, latest().1);
    let pump = tokio::spawn(publisher.pump_queue(slave_rx));
    // Park first: no handshake is answered before the stage rests at the
    // safe position.
    let parking = tokio::time::Instant::now();
    loop {
        if let Some(s) = snapshot_rx.take_new().copied() {
            *lock(&shared.latest) = Some(s);
            if s.ready {
                break;
            }
        }
        if handle.is_finished() {
            anyhow::bail!("the slave loop ended while parking");
        }
        if parking.elapsed() > Duration::from_secs(3) {
            // Serve anyway: the handshake says why it cannot engage (and a
            // refusal for unstable gains is the more useful answer).
            warn!(
                "the stage has not settled within {:.0} nm of the safe position ({:.2} um) \
                 after 3 s: the slave controller may not be stable with these gains; \
                 no session can engage until it settles",
                crate::slave_loop::SETTLE_TOLERANCE_M * 1e9,
                cfg.slave.safety.hold_position_m * 1e6
            );
            break;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }

    // Queryables.
    let probe_task = serve_counted_probes(shared.clone()).await?;
    let hs_task = serve_handshakes(shared.clone(), cmd_tx).await?;
    let command_task = serve_operator_commands(shared.clone(), hold_tx).await?;
    info!(
        "ready: rig {}, driver {driver}, slave loop at {} Hz, link at {} Hz, model {}",
        keys.rig(),
        cfg.slave.rate_hz,
        cfg.link.rate_hz,
        match &model_origin {
            ModelOrigin::File { path } => format!("from {path}"),
            ModelOrigin::Identified { .. } => format!("identified from the {driver} stage"),
        }
    );

    // Monitor: snapshots -> logs and status, until the stop signal.
    let monitor = {
        let sh = shared.clone();
        let every = Duration::from_secs_f64(args.status_every);
        let view = view.clone();
        async move {
            let mut last_state: Option<(ServerState, Option<HoldCause>, Option<u64>)> = None;
            let mut next_status = tokio::time::Instant::now();
            let mut timing = LoopTimingSummary::default();
            loop {
                tokio::time::sleep(Duration::from_millis(5)).await;
                if let Some(s) = snapshot_rx.take_new().copied() {
                    let key = (s.state, s.cause, s.token);
                    if last_state != Some(key) {
                        log_state(&sh, &s);
                        last_state = Some(key);
                    }
                    *lock(&sh.latest) = Some(s);
                }
                if let Some(t) = timing_rx.take_new() {
                    timing = t.clone();
                }
                if tokio::time::Instant::now() >= next_status {
                    next_status += every;
                    let link = sh.subscriber.summary(sh.clock.now_s());
                    let snap = *lock(&sh.latest);
                    let holder = lock(&sh.holder).client_id.clone();
                    view.show(format_view(&ViewInputs {
                        rig: sh.keys.rig(),
                        snap: snap.as_ref(),
                        timing: &timing,
                        link: &link,
                        holder: holder.as_deref(),
                        certified_delay_s: *lock(&sh.certified_delay_s),
                    }));
                    let status = build_status(&sh, &timing, None);
                    if let Err(e) = publish_status(&status_pub, &status).await {
                        warn!("status: {e:#}");
                    }
                }
            }
        }
    };
    let loop_done = async {
        while !handle.is_finished() {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    };
    let stop_reason = tokio::select! {
        r = stop_signal(args.duration) => r,
        _ = loop_done => "loop ended".to_string(),
        _ = monitor => unreachable!("the monitor never ends"),
    };
    info!("stopping ({stop_reason}): holding, ramping the stage down");
    flags.shutdown.store(true, Ordering::Relaxed);
    // A second Ctrl-C during the ramp aborts at once.
    tokio::spawn(async {
        if tokio::signal::ctrl_c().await.is_ok() {
            eprintln!("teleop-server: second Ctrl-C, exiting without ramping down");
            std::process::exit(130);
        }
    });
    let report = tokio::task::spawn_blocking(move || handle.join())
        .await
        .map_err(|e| anyhow!("joining the slave loop: {e}"))?
        .map_err(|e| anyhow!("{e}"))?;
    hs_task.abort();
    probe_task.abort();
    command_task.abort();
    let pumped = tokio::time::timeout(Duration::from_secs(2), pump).await;
    if pumped.is_err() {
        warn!("the slave-state publisher did not finish within 2 s");
    }
    let record = match recorder {
        Some(r) => {
            let s = r.finish()?;
            Some(RecordInfo {
                path: s.path,
                rows_written: s.rows_written,
                rows_dropped: s.rows_dropped,
            })
        }
        None => None,
    };
    let fin = final_rx.latest().cloned();
    let last = fin
        .as_ref()
        .map(|f| f.last)
        .or_else(|| *lock(&shared.latest));
    if let Some(s) = &last {
        *lock(&shared.latest) = Some(*s);
    }
    let status = build_status(&shared, &report.timing, Some(PeerState::Stopped));
    if let Ok(p) = declare_status_publisher(&session, &keys.status_server).await {
        let _ = publish_status(&p, &status).await;
    }
    drop(alive_token);
    let now = clock.now_s();
    let link = shared.subscriber.summary(now);
    let counts = lock(&shared.counts).clone();
    let sessions = lock(&shared.sessions).clone();
    let summary = ServerSummary {
        rig: keys.rig().to_string(),
        config: cfg_name,
        driver,
        model: model_origin,
        stop_reason,
        state_final: last.map_or("idle".into(), |s| s.state.to_string()),
        hold_cause_final: last.and_then(|s| s.cause),
        handshakes: counts,
        sessions,
        holds: fin.as_ref().map(|f| f.holds.clone()).unwrap_or_default(),
        slave_rate_hz: fin
            .as_ref()
            .filter(|f| f.elapsed_s > 0.0)
            .map(|f| (f.ticks - 1) as f64 / f.elapsed_s),
        slave_loop: report.timing.clone(),
        link_rate_to_slave_hz: last.and_then(|s| s.session.master_rate_hz()),
        link_to_slave: link.clone(),
        slave_states_sent: sent.sent.load(Ordering::Relaxed),
        rejected: Rejected {
            master_state: link.rejected,
            master_state_foreign: link.foreign,
            session_queries: lock(&shared.counts).bad_requests,
            probe_queries: shared.bad_probes.load(Ordering::Relaxed),
            refused_samples: last.map_or(0, |s| s.refused_samples),
        },
        engaged_at_s: last.and_then(|s| s.session.engaged_at_s),
        tracking_rms_nm: last
            .and_then(|s| s.session.tracking_rms_m())
            .map(|m| m * 1e9),
        peak_force_n: last
            .filter(|s| s.session.engaged_samples > 0)
            .map(|s| s.session.peak_force_n),
        puncture_time_s: last
            .and_then(|s| Some(s.session.puncture_at_s? - s.session.engaged_at_s?)),
        ramped_down: fin.as_ref().is_some_and(|f| f.ramped_down),
        record,
    };
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    view.finish();
    Ok(summary)
}

fn log_state(sh: &Shared, s: &Snapshot) {
    let holder = lock(&sh.holder).client_id.clone().unwrap_or_default();
    match (s.state, s.cause) {
        (ServerState::Idle, _) => info!("state: idle (stage parked at the safe position)"),
        (ServerState::Engaged, _) => info!("state: ENGAGED with client {holder}"),
        (ServerState::Hold, Some(c)) => {
            warn!("state: HOLD ({c}); the stage ramps to the safe position")
        }
        (ServerState::Hold, None) => warn!("state: HOLD"),
    }
}

fn peer_state(s: ServerState) -> PeerState {
    match s {
        ServerState::Idle => PeerState::Idle,
        ServerState::Engaged => PeerState::Engaged,
        ServerState::Hold => PeerState::Hold,
    }
}

fn build_status(sh: &Shared, timing: &LoopTimingSummary, over: Option<PeerState>) -> Status {
    let snap = *lock(&sh.latest);
    let holder = lock(&sh.holder).client_id.clone();
    let counts = lock(&sh.counts).clone();
    let message = format!(
        "handshakes accepted {} refused {}; rejected: master_state {}, session {}, probe {}{}",
        counts.accepted,
        counts.refused,
        sh.subscriber.summary(sh.clock.now_s()).rejected,
        counts.bad_requests,
        sh.bad_probes.load(Ordering::Relaxed),
        snap.map_or(String::new(), |s| format!(
            "; xs {:.3} um, xr {:.3} um, Fe {:.3} mN, v {:.3} V",
            s.position_m * 1e6,
            s.reference_m * 1e6,
            s.force_n * 1e3,
            s.voltage_v
        ))
    );
    Status {
        side: Side::Server,
        id: sh.keys.rig().to_string(),
        time_s: sh.clock.now_s(),
        state: over.unwrap_or_else(|| snap.map_or(PeerState::Idle, |s| peer_state(s.state))),
        hold_cause: snap.and_then(|s| s.cause),
        session_token: snap.and_then(|s| s.token),
        peer: holder,
        loop_timing: timing.clone(),
        link: sh.subscriber.summary(sh.clock.now_s()),
        certified_delay_s: *lock(&sh.certified_delay_s),
        driver: Some(sh.driver.clone()),
        message: Some(message),
    }
}

/// Answer probes (round-trip measurement by the client), counting the
/// payloads that do not decode.
async fn serve_counted_probes(sh: Arc<Shared>) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let q = declare_typed_queryable::<Probe>(&sh.session, &sh.keys.probe).await?;
    Ok(tokio::spawn(async move {
        while let Some(incoming) = q.recv().await {
            let r = match &incoming.request {
                Ok(p) => {
                    incoming
                        .reply(&ProbeReply {
                            id: p.id,
                            echo_sent_at_s: p.sent_at_s,
                        })
                        .await
                }
                Err((e, _)) => {
                    sh.bad_probes.fetch_add(1, Ordering::Relaxed);
                    incoming.reply_error(&format!("bad probe: {e}")).await
                }
            };
            if let Err(e) = r {
                tracing::debug!("probe reply: {e:#}");
            }
        }
    }))
}

/// Answer operator commands (hold): only the current session's holder may
/// command it; the loop gets the request through a handoff (it never waits).
async fn serve_operator_commands(
    sh: Arc<Shared>,
    mut hold_tx: LatestWriter<OperatorHold>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let q = declare_typed_queryable::<OperatorCommand>(&sh.session, &sh.keys.command).await?;
    Ok(tokio::spawn(async move {
        while let Some(incoming) = q.recv().await {
            let reply = match &incoming.request {
                Ok(c) => decide_command(&sh, c, &mut hold_tx),
                Err((e, version)) => {
                    warn!("operator command: unusable request: {e}");
                    OperatorCommandReply::Refused {
                        seq: 0,
                        reason: match version {
                            Some(v) if *v != PROTOCOL_VERSION => format!(
                                "protocol version {v}, the server speaks {PROTOCOL_VERSION}"
                            ),
                            _ => format!("the command does not decode: {e}"),
                        },
                    }
                }
            };
            if let Err(e) = incoming.reply(&reply).await {
                warn!("operator command reply: {e:#}");
            }
        }
    }))
}

fn decide_command(
    sh: &Shared,
    c: &OperatorCommand,
    hold_tx: &mut LatestWriter<OperatorHold>,
) -> OperatorCommandReply {
    let refuse = |reason: String| {
        warn!(
            "operator command {} #{} from {} refused: {reason}",
            c.action, c.seq, c.client_id
        );
        OperatorCommandReply::Refused { seq: c.seq, reason }
    };
    if c.protocol_version != PROTOCOL_VERSION {
        return refuse(format!(
            "protocol version {}, the server speaks {PROTOCOL_VERSION}",
            c.protocol_version
        ));
    }
    if sh.flags.shutdown.load(Ordering::Relaxed) {
        return refuse("the server is shutting down (already holding)".into());
    }
    let (holder, token) = {
        let h = lock(&sh.holder);
        (h.client_id.clone(), h.token)
    };
    if holder.as_deref() != Some(c.client_id.as_str()) || token != Some(c.session_token) {
        return refuse(format!(
            "not the current session (the rig is held by {}; handshake first)",
            holder.as_deref().unwrap_or("nobody")
        ));
    }
    match c.action {
        OperatorAction::Hold => hold_tx.write(OperatorHold {
            token: c.session_token,
        }),
    }
    info!(
        "operator command {} #{} from {}: applied",
        c.action, c.seq, c.client_id
    );
    OperatorCommandReply::Applied { seq: c.seq }
}

async fn serve_handshakes(
    sh: Arc<Shared>,
    mut cmd_tx: LatestWriter<EngageCommand>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let q = declare_typed_queryable::<HandshakeRequest>(&sh.session, &sh.keys.session).await?;
    Ok(tokio::spawn(async move {
        while let Some(incoming) = q.recv().await {
            let reply = handle_handshake(&sh, &incoming, &mut cmd_tx).await;
            if let HandshakeReply::Refuse(r) = &reply {
                let mut c = lock(&sh.counts);
                c.refused += 1;
                c.last_refusal = Some(r.to_string());
            }
            if let Err(e) = incoming.reply(&reply).await {
                warn!("handshake reply: {e:#}");
            }
        }
    }))
}

async fn handle_handshake(
    sh: &Shared,
    incoming: &Incoming<HandshakeRequest>,
    cmd_tx: &mut LatestWriter<EngageCommand>,
) -> HandshakeReply {
    let refuse = HandshakeReply::Refuse;
    let req = match &incoming.request {
        Ok(r) => r,
        Err((e, version)) => {
            lock(&sh.counts).bad_requests += 1;
            warn!("handshake: unusable request: {e}");
            return match version {
                Some(v) if *v != PROTOCOL_VERSION => refuse(Refusal::VersionMismatch {
                    server: PROTOCOL_VERSION,
                    client: *v,
                }),
                _ => refuse(Refusal::BadRequest(format!(
                    "the request does not decode: {e}"
                ))),
            };
        }
    };
    let id = req.client_id.clone();
    info!("handshake from client {id}");
    if let Err(r) = handshake::check_version(req.protocol_version) {
        return refuse(r);
    }
    if sh.flags.shutdown.load(Ordering::Relaxed) {
        return refuse(Refusal::BadRequest("the server is shutting down".into()));
    }
    let busy_with = {
        let holder = lock(&sh.holder);
        holder
            .client_id
            .clone()
            .filter(|h| *h != id && lock(&sh.alive).contains(h))
    };
    if let Some(holder) = busy_with {
        info!("handshake from {id} refused: the rig is held by {holder}");
        return refuse(Refusal::Busy { holder });
    }
    if let Err(r) = handshake::check_scaling(&sh.cfg, req) {
        return refuse(r);
    }
    // The client's liveliness token must be visible: losing it is how a
    // crashed client is noticed within milliseconds.
    let mut waited = 0;
    while !lock(&sh.alive).contains(&id) {
        if waited >= 100 {
            return refuse(Refusal::BadRequest(format!(
                "no liveliness token at {}: declare it before the handshake",
                sh.keys.alive_client(&id).unwrap_or_default()
            )));
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
        waited += 1;
    }
    let probe_key = client_probe_key(&sh.keys, &id);
    // Warm-up, as on the client: a fresh route's first queries are slow.
    let _ = measure_rtt(
        &sh.session,
        &probe_key,
        sh.clock,
        3,
        Duration::from_millis(1),
        Duration::from_secs(2),
    )
    .await;
    let server_p99 = match measure_rtt(
        &sh.session,
        &probe_key,
        sh.clock,
        sh.args.probes,
        Duration::from_millis(2),
        Duration::from_secs(2),
    )
    .await
    {
        Ok(m) => {
            info!(
                "round trip to {id}: {} of {} probes, p50 {:.1} us, p99 {:.1} us",
                m.answered,
                m.sent,
                m.p50_s.unwrap_or(f64::NAN) * 1e6,
                m.p99_s.unwrap_or(f64::NAN) * 1e6
            );
            m.p99_s
        }
        Err(e) => {
            return refuse(Refusal::BadRequest(format!(
                "the server cannot measure the round trip to {probe_key}: {e:#}"
            )))
        }
    };
    let measured = match (server_p99, req.measured_rtt_p99_s) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    };
    let (cfg, r, allow) = (sh.cfg.clone(), req.clone(), sh.args.allow_unstable);
    let decision =
        match tokio::task::spawn_blocking(move || handshake::evaluate(&cfg, &r, measured, allow))
            .await
        {
            Ok(d) => d,
            Err(e) => {
                error!("stability check failed: {e}");
                return refuse(Refusal::BadRequest("the stability check failed".into()));
            }
        };
    let cert = match decision {
        Decision::Refuse(r) => {
            warn!("handshake from {id} refused: {r}");
            return refuse(r);
        }
        Decision::Accept(c) => c,
    };
    let ready = lock(&sh.latest).is_some_and(|s| s.ready);
    if !ready {
        let r = Refusal::BadRequest(format!(
            "the stage is not at rest at the safe position ({:.2} um): the slave controller has \
             not settled, so no session can engage",
            sh.cfg.slave.safety.hold_position_m * 1e6
        ));
        warn!("handshake from {id} refused: {r}");
        return refuse(r);
    }
    if cert.unstable_override {
        warn!(
            "!!! ACCEPTING GAINS THAT ARE NOT ABSOLUTELY STABLE (--allow-unstable): eta_min = {:.4} \
             at T = {:.3} ms; they tolerate at most {} !!!",
            cert.report.eta_min,
            cert.certified_delay_s * 1e3,
            cert.report
                .max_delay_s
                .map_or("no delay at all".into(), |t| format!("{:.4} ms", t * 1e3))
        );
    }
    let token = new_token();
    {
        let mut h = lock(&sh.holder);
        h.client_id = Some(id.clone());
        h.token = Some(token);
    }
    sh.flags.peer_alive.store(true, Ordering::Relaxed);
    sh.subscriber.set_session_token(Some(token));
    let t = cert.certified_delay_s;
    cmd_tx.write(EngageCommand {
        token,
        limits: cert.combined.supervisor_params(t),
        accepted_at_s: sh.clock.now_s(),
    });
    *lock(&sh.certified_delay_s) = Some(t);
    lock(&sh.counts).accepted += 1;
    lock(&sh.sessions).push(SessionRecord {
        client_id: id.clone(),
        token,
        certified_delay_s: t,
        eta_min: cert.report.eta_min,
        client_rtt_p99_s: req.measured_rtt_p99_s,
        server_rtt_p99_s: server_p99,
        unstable_override: cert.unstable_override,
    });
    info!(
        "handshake from {id} accepted: T = {:.3} ms, eta_min = {:.4}, watchdog {:.1} ms",
        t * 1e3,
        cert.report.eta_min,
        cert.combined.watchdog_s(t) * 1e3
    );
    HandshakeReply::Accept(cert.accept(token))
}

/// The summary as text, for a person.
pub fn print_text(s: &ServerSummary) {
    println!(
        "teleop-server summary (rig {}, {}, driver {})",
        s.rig, s.config, s.driver
    );
    println!(
        "  stopped by: {}; final state: {}{}",
        s.stop_reason,
        s.state_final,
        s.hold_cause_final
            .map_or(String::new(), |c| format!(" ({c})"))
    );
    println!(
        "  handshakes: {} accepted, {} refused ({} unusable requests)",
        s.handshakes.accepted, s.handshakes.refused, s.handshakes.bad_requests
    );
    if let Some(r) = &s.handshakes.last_refusal {
        println!("  last refusal: {r}");
    }
    for h in &s.holds {
        println!(
            "  hold at {:.3} s: {}{}",
            h.at_s,
            h.cause.map_or("?".to_string(), |c| c.to_string()),
            h.since_last_master_s.map_or(String::new(), |d| format!(
                " ({:.1} ms after the last master message)",
                d * 1e3
            ))
        );
    }
    println!("{}", loop_line("slave", s.slave_rate_hz, &s.slave_loop));
    println!(
        "{}",
        link_line("master->slave", s.link_rate_to_slave_hz, &s.link_to_slave)
    );
    println!(
        "  session: tracking rms {}, peak |Fe| {}, puncture {}",
        opt(s.tracking_rms_nm, 1.0, "nm"),
        opt(s.peak_force_n, 1e3, "mN"),
        opt(s.puncture_time_s, 1.0, "s after engagement")
    );
    println!(
        "  rejected payloads: master_state {}, session {}, probe {}; refused samples {}",
        s.rejected.master_state,
        s.rejected.session_queries,
        s.rejected.probe_queries,
        s.rejected.refused_samples
    );
    if let Some(r) = &s.record {
        println!(
            "  record: {} ({} rows, {} dropped)",
            r.path.display(),
            r.rows_written,
            r.rows_dropped
        );
    }
    println!(
        "  stage ramped down: {}",
        if s.ramped_down { "yes" } else { "NO" }
    );
}

/// The loop thread's scheduling: SCHED_FIFO when asked for.
fn loop_config(c: LoopConfig, rt_priority: Option<i32>) -> LoopConfig {
    match rt_priority {
        Some(p) => c.with_realtime_priority(p),
        None => c,
    }
}
