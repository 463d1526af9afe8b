//! The client process: the Zenoh side (async) around the master loop thread.
//! This file only wires; the jobs live in their own modules.
//!
//! Sequence: open the session ([`crate::join`]); declare the liveliness token, the probe
//! queryable (the server measures the round trip to it), the slave-state
//! subscriber and the master-state publisher; wait for the server's session
//! queryable; measure the round trip with `--probes` probes and send the
//! handshake ([`crate::handshake`]). Refused: print the reason, exit 3.
//! Accepted: filter the slave stream by the token, wait until the server's
//! subscriber matches the master-state publisher (puts before that are
//! dropped at the writer), then start the master loop and the pump, and run
//! the session ([`crate::session`]: dashboard or status line, status JSON,
//! operator commands) until it ends; then [`crate::summary`].

use crate::cli::Args;
use crate::drivers::ClientDevice;
use crate::handshake::{find_server, handshake, Outcome, DEFAULT_WAIT_SERVER_S};
use crate::join::{join, Joined, REJOIN_ROUNDS};
use crate::logs::LogRouter;
use crate::master_loop::{ClientSnapshot, MasterIo, MasterLoop, MasterLoopParams, SessionCell};
use crate::session::{self, SessionEnd, SessionIo};
use crate::summary::{self, ClientSummary, HandshakeOutcome};
use anyhow::{anyhow, Context};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::device::MasterDevice;
use teleop_common::protocol::{Keys, Refusal};
use teleop_common::record::Row;
use teleop_common::site::master::MasterSite;
use teleop_net::handoff::{latest, queue};
use teleop_net::pubsub::{wait_for_subscribers, watch_liveliness, Liveness, STATE_QUEUE_DEPTH};
use teleop_net::record::{Recorder, RowSink};
use teleop_net::rt_loop::{spawn_guarded_loop, LoopConfig, LoopHandle};
use teleop_net::session_keys::SessionKeys;
use teleop_net::MonotonicClock;
use tracing::{info, warn};

/// How long the client waits for the server's master-state subscriber to
/// match its publisher before it joins anew.
const SUBSCRIBER_WAIT: Duration = Duration::from_secs(3);

/// How long the client waits for the accepting server's liveliness token.
const SERVER_TOKEN_WAIT: Duration = Duration::from_secs(3);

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
    /// `--record`'s recorder, already open, and the loop's end of it.
    pub record: Option<(Recorder<Row>, RowSink<Row>)>,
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
        record,
    } = setup;
    let (recorder, record) = match record {
        Some((r, sink)) => (Some(r), Some(sink)),
        None => (None, None),
    };
    let mut summary = ClientSummary::new(&args.client_id, &args.rig, &cfg_name, device.name());
    let keys = Keys::new(&args.rig).map_err(|e| anyhow!("--rig: {e}"))?;
    let clock = MonotonicClock::new();
    let zargs = args.zenoh_args();
    let session_keys = Arc::new(SessionKeys::new());

    // Join, find the server, measure, handshake; join anew while the
    // server does not see a declaration of ours (crate::join).
    let wait = Duration::from_secs_f64(args.wait_server.unwrap_or(DEFAULT_WAIT_SERVER_S));
    let explicit_wait = args.wait_server.is_some();
    let mut rounds = 0;
    let (joined, outcome, rtt) = loop {
        let j = join(&zargs, &keys, &args.client_id, &cfg, clock, &session_keys).await?;
        if let Some(why) =
            find_server(&j.session, &keys, &zargs.connect, wait, explicit_wait).await?
        {
            summary.refusal = Some(why);
            summary.stop_reason = "no server".into();
            summary.record = teleop_net::record::finish_optional(recorder);
            j.leave().await;
            return Ok(summary);
        }
        // The server's master-state subscriber must match ours, or no
        // master state reaches it (a declaration lost on the way).
        if !wait_for_subscribers(j.publisher.publisher(), SUBSCRIBER_WAIT).await?
            && rounds < REJOIN_ROUNDS
        {
            rounds += 1;
            warn!(
                "the server's master-state subscriber is not seen within {:.0} s: joining the \
                 Zenoh network anew ({rounds} of {REJOIN_ROUNDS})",
                SUBSCRIBER_WAIT.as_secs_f64()
            );
            j.leave().await;
            tokio::time::sleep(Duration::from_millis(200)).await;
            continue;
        }
        let (outcome, rtt) = handshake(
            &j.session,
            &keys,
            &cfg,
            &args.client_id,
            args.probes,
            clock,
            None,
        )
        .await?;
        match &outcome {
            Outcome::Refused(Refusal::NotSeen { what }) if rounds < REJOIN_ROUNDS => {
                rounds += 1;
                warn!(
                    "the server does not see {what}: joining the Zenoh network anew (a new \
                     session, all its declarations anew) and asking again ({rounds} of \
                     {REJOIN_ROUNDS})"
                );
                j.leave().await;
                // The server sees the old session go before the new one comes.
                let settle_s = 0.2 + 2.0 * rtt.p99_s.unwrap_or(0.0);
                tokio::time::sleep(Duration::from_secs_f64(settle_s.min(5.0))).await;
            }
            _ => break (j, outcome, rtt),
        }
    };
    let Joined {
        session,
        mut presence,
        subscriber,
        slave_rx,
        slave_all,
        publisher,
        sent,
        status_pub,
    } = joined;
    summary.probe_rtt_p50_s = rtt.p50_s;
    summary.probe_rtt_p99_s = rtt.p99_s;
    let refusal = match outcome {
        Outcome::Accepted { accept, key } => Ok((*accept, key)),
        Outcome::Refused(r) => {
            if let Refusal::ConfigMismatch { differences } = &r {
                summary.config_differences = differences.clone();
            }
            Err(r.to_string())
        }
        Outcome::Ambiguous(why) => Err(why),
    };
    let (accept, key) = match refusal {
        Err(why) => {
            summary.handshake = HandshakeOutcome::Refused;
            summary.refusal = Some(why);
            summary.stop_reason = "refused".into();
            summary.record = teleop_net::record::finish_optional(recorder);
            presence.end();
            let _ = session.close().await;
            return Ok(summary);
        }
        Ok(a) => a,
    };
    summary.handshake = HandshakeOutcome::Accepted;
    summary.accept = Some(accept.public());
    summary.sessions_accepted = 1;
    info!(
        "handshake accepted: T = {:.3} ms certified, eta_min = {:.4}, slave at {} Hz, link at {} Hz; \
         guarantee: {}",
        accept.certified_delay_s * 1e3,
        accept.eta_min,
        accept.slave_rate_hz,
        accept.link_rate_hz,
        accept.public().guarantee_text()
    );
    // Slave states tagged with the session's key are taken from now on:
    // the server proves itself through them.
    session_keys.install(accept.session_token, &key, accept.link_rate_hz);
    let server_alive = Arc::new(AtomicBool::new(false));
    let server_key = keys
        .alive_server(&accept.server_id)
        .map_err(|e| anyhow!("the Accept's server id: {e}"))?;
    // The accepting server must be a live server of this rig: its token
    // arrives with the watch's history, a liveliness query that a lossy
    // link can lose (Zenoh resends nothing on UDP), so the watch is
    // declared again each round until the token is seen.
    let round = Duration::from_secs_f64(1.0f64.max(3.0 * rtt.p99_s.unwrap_or(0.0)));
    let waited = SERVER_TOKEN_WAIT.max(3 * round);
    let deadline = tokio::time::Instant::now() + waited;
    let mut watch = watch_server(&session, &server_key, &server_alive).await?;
    let mut next_round = tokio::time::Instant::now() + round;
    while !server_alive.load(Ordering::Relaxed) {
        let now = tokio::time::Instant::now();
        if now >= deadline {
            summary.handshake = HandshakeOutcome::Refused;
            summary.refusal = Some(format!(
                "refused: the Accept names server {}, but no liveliness token {server_key} is up \
                 within {:.0} s: not a live server of rig {:?}",
                accept.server_id,
                waited.as_secs_f64(),
                keys.rig()
            ));
            summary.stop_reason = "refused".into();
            summary.record = teleop_net::record::finish_optional(recorder);
            presence.end();
            let _ = session.close().await;
            return Ok(summary);
        }
        if now >= next_round {
            info!("the server's liveliness token {server_key} is not seen yet: watching again");
            drop(watch);
            watch = watch_server(&session, &server_key, &server_alive).await?;
            next_round = now + round;
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
    // Kept for the session: the flag follows the server's token.
    let _watch = watch;
    if !wait_for_subscribers(publisher.publisher(), Duration::from_secs(5)).await? {
        warn!(
            "the server's master-state subscriber did not match within 5 s (after {rounds} \
             joins anew); sending anyway"
        );
    }

    // The loop.
    let (master_tx, master_rx) = queue(STATE_QUEUE_DEPTH);
    let (snapshot_tx, snapshot_rx) = latest::<ClientSnapshot>();
    let stop = Arc::new(AtomicBool::new(false));
    let session_cell = Arc::new(SessionCell::new(accept.session_token, accept.watchdog_s));
    let keyboard = device.keyboard_target();
    let io = MasterIo {
        slave_rx,
        slave_all,
        master_tx,
        snapshot_tx,
        stop: stop.clone(),
        session: session_cell.clone(),
        record,
    };
    let mut handle = spawn_master_loop(&args, &cfg, device, io, clock)?;
    let timing_rx = std::mem::replace(&mut handle.timing, latest().1);
    let pump = publisher
        .spawn_pump_queue(master_rx, teleop_net::pubsub::pump_poll_s(cfg.link.rate_hz))
        .context("cannot start the master-state publisher")?;

    let SessionEnd {
        stop_reason,
        mut snap,
        mut snapshots,
    } = session::run(
        SessionIo {
            args: args.clone(),
            cfg: cfg.clone(),
            cfg_name: cfg_name.clone(),
            keys: keys.clone(),
            session: session.clone(),
            clock,
            status_pub,
            snapshots: snapshot_rx,
            timing: timing_rx,
            server_alive,
            session_keys: session_keys.clone(),
            session_cell,
            stop: stop.clone(),
            keyboard,
            dashboard,
            logs,
            record: recorder.as_ref().map(|r| r.health()),
        },
        &subscriber,
        &handle,
        accept,
        &mut summary,
    )
    .await?;
    info!("stopping ({stop_reason})");
    stop.store(true, Ordering::Relaxed);
    tokio::spawn(impatient_ctrl_c());
    let report = tokio::task::spawn_blocking(move || handle.join())
        .await
        .map_err(|e| anyhow!("joining the master loop: {e}"))?
        .map_err(|e| anyhow!("{e}"))?;
    // The session is over: say so at once (the server holds on the lost
    // token within milliseconds instead of waiting for its watchdog).
    presence.end();
    if let Some(s) = snapshots.take_new() {
        snap = *s;
    }
    if pump.finish(Duration::from_secs(2)).await.is_none() {
        warn!("the master-state publisher did not finish within 2 s");
    }
    // Whatever became of the record, the summary is written.
    summary.record = teleop_net::record::finish_optional(recorder);
    let link = subscriber.summary(clock.now_s());
    drop(subscriber);
    summary.loop_panic = report.panic.clone();
    summary::ended(
        &mut summary,
        stop_reason,
        &snap,
        report.timing,
        link,
        sent.sent.load(Ordering::Relaxed),
    );
    if let Err(e) = session.close().await {
        warn!("closing the zenoh session: {e}");
    }
    Ok(summary)
}

/// Follow the server's liveliness token into `alive`.
async fn watch_server(
    session: &zenoh::Session,
    key: &str,
    alive: &Arc<AtomicBool>,
) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let a = alive.clone();
    watch_liveliness(session, key, move |c| {
        a.store(matches!(c, Liveness::Alive(_)), Ordering::Relaxed);
    })
    .await
}

/// Ctrl-C while the client stops (the loop's last ticks, the record, the
/// summary): the second says so, the third exits at once, without the
/// summary (the record is whole up to its writer's last poll).
async fn impatient_ctrl_c() {
    for presses in 2.. {
        if tokio::signal::ctrl_c().await.is_err() {
            return;
        }
        if presses == 2 {
            warn!("Ctrl-C again: still stopping; a third Ctrl-C exits at once");
        } else {
            eprintln!("teleop-client: third Ctrl-C, exiting at once");
            std::process::exit(teleop_common::report::exit::INTERRUPTED);
        }
    }
}

/// The master controller and its loop thread (which ends by itself after
/// --duration).
fn spawn_master_loop(
    args: &Args,
    cfg: &Config,
    device: Box<dyn ClientDevice>,
    io: MasterIo,
    clock: MonotonicClock,
) -> anyhow::Result<LoopHandle> {
    let site =
        MasterSite::new(cfg.master_site_params()).map_err(|e| anyhow!("master controller: {e}"))?;
    let period_s = 1.0 / cfg.master.rate_hz;
    let params = MasterLoopParams {
        link_every: (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64,
        max_ticks: args.duration.map(|d| (d / period_s).round() as u64),
        link_lost_fade_s: cfg.master.link_lost_fade_s,
    };
    let body = MasterLoop::new(params, site, device, io).with_unix_offset(clock.unix_offset_s());
    // A panic in a tick unpowers the motor through the driver.
    spawn_guarded_loop(
        LoopConfig::new("master-loop", period_s)
            .with_spin_margin_s(args.spin_us * 1e-6)
            .with_rt_priority_flag(args.rt_priority),
        clock,
        body,
    )
    .context("cannot start the master loop thread")
}
