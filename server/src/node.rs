//! The server process: the Zenoh side (async) around the slave loop thread.
//! This file only wires; the jobs live in their own modules.
//!
//! Threads and handoffs:
//! - the slave loop thread ([`crate::slave_loop`]) at slave.rate_hz;
//! - Zenoh's callback threads: the master-state subscriber decodes,
//!   validates, filters by session token and sequence number, and writes the
//!   newest message into a handoff the loop reads; liveliness changes set the
//!   loop's `peer_alive` flag ([`crate::handshake_task::watch_clients`]);
//! - the publisher pump's thread (the loop's SlaveState queue -> Zenoh,
//!   polled at the link rate) and the record's writer thread;
//! - tokio tasks: the handshake, probe and command queryables
//!   ([`crate::handshake_task`]), the monitor (snapshots -> logs, status
//!   view, status JSON: [`crate::monitor`]).
//!
//! At the end the loop ramps the stage down and [`crate::summary`] builds
//! the exit summary.

use crate::cli::Args;
use crate::drivers::ServerStage;
use crate::handshake_task::{
    serve_counted_probes, serve_handshakes, serve_operator_commands, watch_clients,
};
use crate::model::ModelOrigin;
use crate::monitor::{build_status, monitor, wait_until_parked, MonitorIo};
use crate::shared::{lock, Shared};
use crate::slave_loop::{FinalReport, LoopFlags, LoopIo, SlaveLoop, SlaveLoopParams};
use crate::status_view::StatusView;
use crate::summary::{self, Ending, ServerSummary};
use anyhow::{anyhow, Context};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::device::StageDriver;
use teleop_common::hysteresis::HysteresisModel;
use teleop_common::protocol::{Keys, MasterState, PeerState};
use teleop_common::record::Row;
use teleop_common::site::slave::SlaveSite;
use teleop_net::handoff::{latest, queue};
use teleop_net::pubsub::{
    declare_alive_token, declare_state_subscriber, declare_status_publisher, follow_matching,
    publish_status, StatePublisher, STATE_QUEUE_DEPTH,
};
use teleop_net::record::{Recorder, RowSink};
use teleop_net::rt_loop::{spawn_guarded_loop, LoopConfig, LoopHandle};
use teleop_net::session_keys::SessionKeys;
use teleop_net::{open_session, MonotonicClock};
use tracing::{info, warn};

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
    /// `--record`'s recorder, already open, and the loop's end of it.
    pub record: Option<(Recorder<Row>, RowSink<Row>)>,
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
        record,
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
    // A rig has one server: refuse to be the second.
    let server_id = session.zid().to_string();
    if let Some(other) = other_server(&session, &keys, &server_id).await? {
        anyhow::bail!(
            "rig {:?} already has a live server ({other}: its liveliness token {} is up); \
             refusing to serve the same rig twice. Stop it first, or choose another --rig",
            keys.rig(),
            keys.alive_server(&other).unwrap_or_default()
        );
    }
    let alive_token = declare_alive_token(
        &session,
        &keys
            .alive_server(&server_id)
            .map_err(|e| anyhow!("server id: {e}"))?,
    )
    .await?;
    let session_keys = Arc::new(SessionKeys::new());
    let (subscriber, master_rx) = declare_state_subscriber::<MasterState, _>(
        &session,
        &keys.master_state,
        clock,
        session_keys.clone(),
    )
    .await?;
    // The playout needs every master state, a burst included (eq. 13.16).
    let master_all = (cfg.passivity.playout_s > 0.0)
        .then(|| subscriber.tap(teleop_net::pubsub::PLAYOUT_TAP_DEPTH));
    let publisher =
        StatePublisher::declare(&session, &keys.slave_state, session_keys.clone()).await?;
    let sent = publisher.counters();
    let slave_subscribed = follow_matching(publisher.publisher()).await?;
    let status_pub = declare_status_publisher(&session, &keys.status_server).await?;

    let flags = Arc::new(LoopFlags::default());
    let shared = Arc::new(Shared::new(
        keys.clone(),
        driver.clone(),
        cfg.clone(),
        args.clone(),
        clock,
        session.clone(),
        flags.clone(),
        subscriber,
        session_keys,
        slave_subscribed,
    ));
    let _live = watch_clients(shared.clone()).await?;

    // The loop and its handoffs.
    let (slave_tx, slave_rx) = queue(STATE_QUEUE_DEPTH);
    let (cmd_tx, commands) = latest();
    let (hold_tx, operator) = latest();
    let (snapshot_tx, mut snapshot_rx) = latest();
    let (final_tx, mut final_rx) = latest::<FinalReport>();
    let (recorder, record) = match record {
        Some((r, sink)) => {
            let _ = shared.record.set(r.health());
            (Some(r), Some(sink))
        }
        None => (None, None),
    };
    let io = LoopIo {
        master_rx,
        master_all,
        commands,
        operator,
        slave_tx,
        snapshot_tx,
        final_tx,
        flags: flags.clone(),
        record,
    };
    let mut handle = spawn_slave_loop(&args, &cfg, &model, stage, io, clock)?;
    let timing_rx = std::mem::replace(&mut handle.timing, latest().1);
    let pump = publisher
        .spawn_pump_queue(slave_rx, teleop_net::pubsub::pump_poll_s(cfg.link.rate_hz))
        .context("cannot start the slave-state publisher")?;
    wait_until_parked(&shared, &mut snapshot_rx, &handle).await?;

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

    // Monitor until the stop signal.
    let monitor = monitor(
        shared.clone(),
        MonitorIo {
            snapshots: snapshot_rx,
            timing: timing_rx,
            status_pub,
            view: view.clone(),
            every: Duration::from_secs_f64(args.status_every),
        },
    );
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
    tokio::spawn(impatient_ctrl_c());
    let report = tokio::task::spawn_blocking(move || handle.join())
        .await
        .map_err(|e| anyhow!("joining the slave loop: {e}"))?
        .map_err(|e| anyhow!("{e}"))?;
    hs_task.abort();
    probe_task.abort();
    command_task.abort();
    if pump.finish(Duration::from_secs(2)).await.is_none() {
        warn!("the slave-state publisher did not finish within 2 s");
    }
    // Whatever became of the record, the summary is written.
    let record = teleop_net::record::finish_optional(recorder);
    let fin = final_rx.latest().cloned();
    if let Some(f) = &fin {
        *lock(&shared.latest) = Some(f.last);
    }
    let status = build_status(&shared, &report.timing, Some(PeerState::Stopped));
    if let Ok(p) = declare_status_publisher(&session, &keys.status_server).await {
        let _ = publish_status(&p, &status).await;
    }
    drop(alive_token);
    let summary = summary::build(
        &shared,
        Ending {
            cfg_name,
            model_origin,
            stop_reason,
            fin,
            timing: report.timing,
            slave_states_sent: sent.sent.load(Ordering::Relaxed),
            record,
            loop_panic: report.panic.clone(),
        },
    );
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    view.finish();
    Ok(summary)
}

/// Ctrl-C while the stage ramps down: the second only says what is going
/// on (the ramp protects the cell and the needle, and it ends within
/// `shutdown_timeout_s`); the third exits at once, without the ramp or the
/// summary (the record is whole up to its writer's last poll).
async fn impatient_ctrl_c() {
    for presses in 2.. {
        if tokio::signal::ctrl_c().await.is_err() {
            return;
        }
        if presses == 2 {
            warn!("Ctrl-C again: still ramping the stage down; a third Ctrl-C exits at once without ramping");
        } else {
            eprintln!("teleop-server: third Ctrl-C, exiting without ramping the stage down");
            std::process::exit(teleop_common::report::exit::INTERRUPTED);
        }
    }
}

/// How long the server asks the network for another server of its rig.
const OTHER_SERVER_WAIT: Duration = Duration::from_secs(1);

/// The id of another live server of this rig, if the network knows one.
async fn other_server(
    session: &zenoh::Session,
    keys: &Keys,
    own_id: &str,
) -> anyhow::Result<Option<String>> {
    let replies = session
        .liveliness()
        .get(keys.alive_server_any.clone())
        .timeout(OTHER_SERVER_WAIT)
        .await
        .map_err(|e| anyhow!("liveliness query on {} failed: {e}", keys.alive_server_any))?;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            if let Some(id) = keys.server_id_of(sample.key_expr().as_str()) {
                if id != own_id {
                    return Ok(Some(id.to_string()));
                }
            }
        }
    }
    Ok(None)
}

/// The slave controller (with the model's compensator) and its loop thread.
fn spawn_slave_loop(
    args: &Args,
    cfg: &Config,
    model: &HysteresisModel,
    stage: Box<dyn ServerStage>,
    io: LoopIo,
    clock: MonotonicClock,
) -> anyhow::Result<LoopHandle> {
    let params = SlaveLoopParams::new(cfg.clone());
    let site = SlaveSite::new(
        cfg.slave_site_params(cfg.certified_delay_s(None)),
        model
            .compensator(0.0)
            .map_err(|e| anyhow!("hysteresis model: {e}"))?,
    )
    .map_err(|e| anyhow!("slave controller: {e}"))?;
    let body = SlaveLoop::new(params, site, stage, io).with_unix_offset(clock.unix_offset_s());
    let period_s = 1.0 / cfg.slave.rate_hz;
    // A panic in a tick ramps the stage's voltage down through the driver.
    spawn_guarded_loop(
        LoopConfig::new("slave-loop", period_s)
            .with_spin_margin_s(args.spin_us * 1e-6)
            .with_rt_priority_flag(args.rt_priority),
        clock,
        body,
    )
    .context("cannot start the slave loop thread")
}
