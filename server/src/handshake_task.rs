//! The server's queryables: handshakes, round-trip probes and operator
//! commands, and the clients' liveliness (who may hold the rig).
//!
//! Handshake: version; busy (another live client holds the rig); scaling;
//! the client's liveliness token; `--probes` round-trip probes to the
//! client's probe queryable; the Llewellyn check in
//! [`crate::handshake::evaluate`] at T = certified_delay_s(max(client p99,
//! server p99)); on Accept the subscriber switches to the new token, the
//! loop gets an [`EngageCommand`], and only then is the Accept sent.

use crate::handshake::{self, Decision};
use crate::shared::{lock, Shared};
use crate::slave_loop::{EngageCommand, OperatorHold};
use crate::summary::SessionRecord;
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use teleop_common::protocol::{
    HandshakeReply, HandshakeRequest, Keys, OperatorAction, OperatorCommand, OperatorCommandReply,
    Probe, ProbeReply, Refusal, PROTOCOL_VERSION,
};
use teleop_net::handoff::LatestWriter;
use teleop_net::pubsub::{watch_liveliness, Liveness};
use teleop_net::query::{declare_typed_queryable, measure_rtt, Incoming};
use tracing::{error, info, warn};

/// Key of a client's probe queryable (the server measures the round trip
/// to it at the handshake). The client declares the same key.
pub fn client_probe_key(keys: &Keys, client_id: &str) -> String {
    format!("{}/probe/client/{client_id}", keys.prefix())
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

/// Follow the clients' liveliness tokens: the set of live clients (the
/// handshake's busy check) and the holder's flag for the loop (losing it is
/// how a crashed client is noticed within milliseconds).
pub async fn watch_clients(sh: Arc<Shared>) -> anyhow::Result<zenoh::pubsub::Subscriber<()>> {
    let session = sh.session.clone();
    let key = sh.keys.alive_client_any.clone();
    watch_liveliness(&session, &key, move |change| {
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
    .await
}

/// Answer probes (round-trip measurement by the client), counting the
/// payloads that do not decode.
pub async fn serve_counted_probes(sh: Arc<Shared>) -> anyhow::Result<tokio::task::JoinHandle<()>> {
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
pub async fn serve_operator_commands(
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

/// Answer handshakes, counting the refusals.
pub async fn serve_handshakes(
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
