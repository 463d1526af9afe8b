//! The server's queryables: handshakes, round-trip probes and operator
//! commands, and the clients' liveliness (who may hold the rig).
//!
//! Handshake: version; busy (another live client holds the rig); scaling;
//! the client's liveliness token; `--probes` round-trip probes to the
//! client's probe queryable; the handshake model
//! ([`teleop_common::protocol::handshake::evaluate`], DESIGN §9: Llewellyn at
//! T = certified_delay_s(max(client p99, server p99))); on Accept a fresh
//! session key is installed (the subscriber then takes only master states
//! tagged with it), the loop gets an [`EngageCommand`], and only then is
//! the Accept sent. The key is agreed (eq. 8.6), not sent: the Accept
//! carries the server's key share, so a repeat of the accepted request
//! (its Accept lost on a lossy link) is answered with the same Accept,
//! and a party that replays the request learns nothing it can use.
//! A declaration of the client's that the server does not see (its token,
//! its probe queryable: Zenoh does not resend one lost on UDP) is refused
//! as [`Refusal::NotSeen`], which the client answers by joining anew.
//!
//! Ownership (DESIGN §8.4): while a session is engaged or its holder's
//! liveliness token is alive, a handshake must prove that session's key,
//! whatever client id it claims. Handshakes are served concurrently, at
//! most [`MAX_CONCURRENT_HANDSHAKES`] at once, each within
//! [`handshake_deadline`]: one slow or hostile client cannot starve another.

use crate::shared::{lock, Accepted, Shared};
use crate::slave_loop::{EngageCommand, OperatorHold};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use teleop_common::protocol::auth::Domain;
use teleop_common::protocol::handshake::{self, Decision};
use teleop_common::protocol::{
    HandshakeAccept, HandshakeReply, HandshakeRequest, OperatorAction, OperatorCommand,
    OperatorCommandReply, Probe, ProbeReply, Refusal, PROTOCOL_VERSION,
};
use teleop_common::report::SessionRecord;
use teleop_net::handoff::LatestWriter;
use teleop_net::pubsub::{watch_liveliness, Liveness};
use teleop_net::query::NOT_AUTHENTIC;
use teleop_net::query::{declare_typed_queryable, measure_rtt, Incoming};
use teleop_net::session_keys::{fresh_key_secret, fresh_token};
use tracing::{error, info, warn};

/// Handshakes served at once; one more is refused at once (counted).
pub const MAX_CONCURRENT_HANDSHAKES: usize = 4;

/// How long the server works on one handshake at most: its probes (23 in
/// turn, 2 s for each lost one) at the largest round trip it lets a client
/// claim, the check, and margin. Past it the request is refused.
pub fn handshake_deadline(max_client_delay_s: f64) -> Duration {
    Duration::from_secs_f64(10.0 + 25.0 * max_client_delay_s.clamp(0.0, 10.0))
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
        let mut h = lock(&sh.holder);
        if h.client_id.as_deref() == Some(id) && !h.gone {
            sh.flags.peer_alive.store(alive, Ordering::Relaxed);
            if !alive {
                h.gone = true;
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
        loop {
            // The tag is checked under the current session's key first.
            let keys = sh.session_keys.clone();
            let Some(incoming) = q
                .recv_sealed(
                    move || keys.current().map(|k| k.auth),
                    Domain::OperatorCommand,
                )
                .await
            else {
                break;
            };
            let reply = match &incoming.request {
                Ok(c) => decide_command(&sh, c, &mut hold_tx),
                Err((teleop_common::protocol::CodecError::Malformed(m), _))
                    if m == NOT_AUTHENTIC =>
                {
                    sh.commands_forged.fetch_add(1, Ordering::Relaxed);
                    warn!("operator command refused: {NOT_AUTHENTIC}");
                    OperatorCommandReply::Refused {
                        seq: 0,
                        reason: format!("{NOT_AUTHENTIC}: handshake first"),
                    }
                }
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
    {
        // The tag proved the current key; the token and the seq must match
        // it too, and a seq is taken once.
        let mut h = lock(&sh.holder);
        if h.client_id.as_deref() != Some(c.client_id.as_str()) || h.token != Some(c.session_token)
        {
            return refuse(format!(
                "not the current session (the rig is held by {}; handshake first)",
                h.client_id.as_deref().unwrap_or("nobody")
            ));
        }
        if h.last_command_seq.is_some_and(|last| c.seq <= last) {
            sh.commands_replayed.fetch_add(1, Ordering::Relaxed);
            return refuse(format!(
                "command #{} was already applied (a replay?): the seq must increase",
                c.seq
            ));
        }
        h.last_command_seq = Some(c.seq);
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

/// Answer handshakes, counting the refusals: each in its own task, at
/// most [`MAX_CONCURRENT_HANDSHAKES`] at once, each within
/// [`handshake_deadline`].
pub async fn serve_handshakes(
    sh: Arc<Shared>,
    cmd_tx: LatestWriter<EngageCommand>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    *lock(&sh.engage_tx) = Some(cmd_tx);
    let q = declare_typed_queryable::<HandshakeRequest>(&sh.session, &sh.keys.session).await?;
    let slots = Arc::new(tokio::sync::Semaphore::new(MAX_CONCURRENT_HANDSHAKES));
    let deadline = handshake_deadline(sh.cfg.link.max_client_delay_s);
    Ok(tokio::spawn(async move {
        while let Some(incoming) = q.recv().await {
            let Ok(permit) = slots.clone().try_acquire_owned() else {
                lock(&sh.counts).overloaded += 1;
                let r = Refusal::BadRequest(format!(
                    "the server is answering {MAX_CONCURRENT_HANDSHAKES} handshakes already; \
                     try again in a few seconds"
                ));
                send_reply(&sh, &incoming, HandshakeReply::Refuse(r)).await;
                continue;
            };
            let sh = sh.clone();
            tokio::spawn(async move {
                let reply =
                    match tokio::time::timeout(deadline, handle_handshake(&sh, &incoming)).await {
                        Ok(r) => r,
                        Err(_) => {
                            lock(&sh.counts).timed_out += 1;
                            HandshakeReply::Refuse(Refusal::BadRequest(format!(
                                "the handshake took longer than the server's {:.0} s deadline \
                             (is the client's probe queryable answering?)",
                                deadline.as_secs_f64()
                            )))
                        }
                    };
                send_reply(&sh, &incoming, reply).await;
                drop(permit);
            });
        }
    }))
}

async fn send_reply(sh: &Shared, incoming: &Incoming<HandshakeRequest>, reply: HandshakeReply) {
    if let HandshakeReply::Refuse(r) = &reply {
        let mut c = lock(&sh.counts);
        c.refused += 1;
        c.last_refusal = Some(r.to_string());
    }
    if let Err(e) = incoming.reply(&reply).await {
        warn!("handshake reply: {e:#}");
    }
}

/// The session a handshake must prove, if one is in force: engaged or
/// held, as long as its holder's liveliness token has stayed up since the
/// Accept (a session whose client's token went ended with it, and a new
/// token under the same id does not revive it). `(holder, token)`.
fn session_in_force(sh: &Shared) -> Option<(String, u64)> {
    in_force_locked(&lock(&sh.holder))
}

/// [`session_in_force`] with the holder already locked.
fn in_force_locked(h: &crate::shared::Holder) -> Option<(String, u64)> {
    let (id, token) = (h.client_id.clone()?, h.token?);
    // Gone means the loop holds on PeerLost: the session cannot go on.
    (!h.gone).then_some((id, token))
}

/// How long the server looks for the client's liveliness token. The
/// client declared it before it found the server and probed it, so the
/// token has had at least a round trip to arrive.
const TOKEN_WAIT: Duration = Duration::from_secs(1);

/// The Accept of the session in force if `req` is the very request it was
/// accepted for (same key share, same proof): its Accept was lost, and the
/// client asks again. See [`answer_repeat`].
fn repeat_of_accepted(sh: &Shared, req: &HandshakeRequest) -> Option<HandshakeAccept> {
    let (accept, engage) = same_request_accepted(&lock(&sh.holder), req)?;
    Some(answer_repeat(sh, req, accept, engage))
}

/// Answer a repeat of the accepted request with the same Accept: it holds
/// no secret, so a replay by anyone else gains nothing. The loop is told
/// the engagement again (its wait for the first master state may have run
/// out); it ignores it if the session is engaged already.
fn answer_repeat(
    sh: &Shared,
    req: &HandshakeRequest,
    accept: HandshakeAccept,
    engage: EngageCommand,
) -> HandshakeAccept {
    if let Some(tx) = lock(&sh.engage_tx).as_mut() {
        tx.write(EngageCommand {
            accepted_at_s: sh.clock.now_s(),
            ..engage
        });
    }
    lock(&sh.counts).repeated += 1;
    info!(
        "handshake from {}: a repeat of the request session {:016x} was accepted for (its \
         Accept lost on the way?): the same Accept again",
        req.client_id, accept.session_token
    );
    accept
}

/// Whether `seen()` holds by `deadline`, looking every 10 ms.
async fn seen_by(deadline: tokio::time::Instant, seen: impl Fn() -> bool) -> bool {
    while !seen() {
        if tokio::time::Instant::now() >= deadline {
            return false;
        }
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    true
}

/// The Accept and engagement of the session in force if it was accepted
/// for `req`, with the holder already locked.
fn same_request_accepted(
    h: &crate::shared::Holder,
    req: &HandshakeRequest,
) -> Option<(HandshakeAccept, EngageCommand)> {
    in_force_locked(h)?;
    let a = h.accepted.as_deref()?;
    (a.request == *req).then(|| (a.accept.clone(), a.engage))
}

/// Whether `req` proves the key of session `token` with a counter not
/// used before; takes the counter if so (a proof is good once).
fn take_proof(sh: &Shared, req: &HandshakeRequest, token: u64) -> Result<(), String> {
    let Some(proof) = req.session_proof else {
        return Err("it carries no proof of the current session's key".into());
    };
    if proof.token != token {
        return Err("its proof names another session".into());
    }
    let Some(auth) = sh.session_keys.for_token(token) else {
        return Err("the current session has no key".into());
    };
    if !handshake::proof_checks(req, &auth) {
        return Err("its proof does not check under the current session's key".into());
    }
    let mut h = lock(&sh.holder);
    if h.token != Some(token) {
        return Err("the session it proves has just ended".into());
    }
    if h.last_proof_counter.is_some_and(|c| proof.counter <= c) {
        return Err(format!(
            "its proof's counter {} was used before (a replay?)",
            proof.counter
        ));
    }
    h.last_proof_counter = Some(proof.counter);
    Ok(())
}

async fn handle_handshake(sh: &Shared, incoming: &Incoming<HandshakeRequest>) -> HandshakeReply {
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
    if let Some(accept) = repeat_of_accepted(sh, req) {
        return HandshakeReply::Accept(accept);
    }
    // The session this handshake must prove (and may replace), if any.
    let in_force = session_in_force(sh);
    if let Some((holder, token)) = &in_force {
        if let Err(why) = take_proof(sh, req, *token) {
            lock(&sh.counts).unproven += 1;
            info!("handshake from {id} refused: the rig is held by {holder} and {why}");
            return refuse(Refusal::Busy {
                holder: holder.clone(),
            });
        }
        if *holder != id {
            return refuse(Refusal::BadRequest(format!(
                "a session is proven by client {holder:?} only; this request claims {id:?}"
            )));
        }
    }
    let slave = sh.cfg.slave_side();
    // The channel first: with the passivity layer on one side only, no
    // certificate covers the pair (DESIGN §13).
    if let Err(r) = handshake::check_same_passivity(&slave, req) {
        info!("handshake from {id} refused: {r}");
        return refuse(r);
    }
    if let Err(r) = handshake::check_same_config(&sh.cfg.master_side(), req) {
        return refuse(r);
    }
    if let Err(r) = handshake::check_scaling(&slave, req) {
        return refuse(r);
    }
    // The client's liveliness token must be visible: losing it is how a
    // crashed client is noticed within milliseconds. The client declared
    // it before it found the server and probed it, so a token not seen
    // within TOKEN_WAIT was lost on the way, or never declared.
    let (alive_key, probe_key) = match (sh.keys.alive_client(&id), sh.keys.probe_client(&id)) {
        (Ok(a), Ok(p)) => (a, p),
        (Err(e), _) | (_, Err(e)) => return refuse(Refusal::BadRequest(format!("client id: {e}"))),
    };
    let deadline = tokio::time::Instant::now() + TOKEN_WAIT;
    if !seen_by(deadline, || lock(&sh.alive).contains(&id)).await {
        info!("handshake from {id} refused: no liveliness token at {alive_key}");
        return refuse(Refusal::NotSeen {
            what: format!("the client's liveliness token at {alive_key}"),
        });
    }
    // And its slave-state subscriber: without it no slave state reaches
    // the client (seen: its declaration lost, the session held on
    // EchoStale at once).
    if !seen_by(deadline, || sh.slave_subscribed.load(Ordering::Relaxed)).await {
        let key = &sh.keys.slave_state;
        info!("handshake from {id} refused: no subscriber of {key}");
        return refuse(Refusal::NotSeen {
            what: format!("a subscriber of the slave states at {key}"),
        });
    }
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
        // Not one probe answered: the client's probe queryable is not
        // seen here (a lost declaration), or it does not answer.
        Err(e) => {
            info!("handshake from {id} refused: no round trip to {probe_key}: {e:#}");
            return refuse(Refusal::NotSeen {
                what: format!("an answering probe queryable at {probe_key} ({e:#})"),
            });
        }
    };
    let measured = handshake::larger_p99(server_p99, req.measured_rtt_p99_s);
    let (r, allow) = (req.clone(), sh.args.allow_unstable);
    let decision =
        match tokio::task::spawn_blocking(move || handshake::evaluate(&slave, &r, measured, allow))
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
            cert.eta_min(),
            cert.certified_delay_s() * 1e3,
            cert.max_delay_s()
                .map_or("no delay at all".into(), |t| format!("{:.4} ms", t * 1e3))
        );
    }
    // The session's key, agreed with the client's share (eq. 8.6).
    let drawn = fresh_token().and_then(|t| Ok((t, fresh_key_secret()?)));
    let (token, secret) = match drawn {
        Ok(d) => d,
        Err(e) => {
            error!("{e:#}");
            return refuse(Refusal::BadRequest(
                "the server cannot draw a session key".into(),
            ));
        }
    };
    let share = secret.share();
    let engage = EngageCommand {
        token,
        limits: sh.cfg.session_supervisor_params(&cert),
        accepted_at_s: sh.clock.now_s(),
    };
    let key = match secret.session_key(&req.key_share, &req.key_share, &share, token) {
        Ok(k) => k,
        Err(e) => {
            warn!("handshake from {id} refused: its key share: {e}");
            return refuse(Refusal::BadRequest(format!("key_share: {e}")));
        }
    };
    drop(secret);
    let accept = cert.accept(token, share, &sh.server_id);
    {
        // Claim the rig: only if the session this request saw (none, or
        // the one it proved) is still the one in force; a concurrent
        // handshake may have taken it meanwhile.
        let mut h = lock(&sh.holder);
        let seen = in_force.as_ref().map(|(_, t)| *t);
        let now_in_force = in_force_locked(&h).map(|(_, t)| t);
        if now_in_force.is_some() && now_in_force != seen {
            // A repeat of this very request that was answered meanwhile
            // (the client asked again while this one was probing).
            if let Some((accept, engage)) = same_request_accepted(&h, req) {
                drop(h);
                return HandshakeReply::Accept(answer_repeat(sh, req, accept, engage));
            }
            let holder = h.client_id.clone().unwrap_or_default();
            info!("handshake from {id} refused: {holder} took the rig meanwhile");
            return refuse(Refusal::Busy { holder });
        }
        h.client_id = Some(id.clone());
        h.token = Some(token);
        h.last_proof_counter = req.session_proof.map(|p| p.counter);
        h.last_command_seq = None;
        h.gone = false;
        h.accepted = Some(Box::new(Accepted {
            request: req.clone(),
            accept: accept.clone(),
            engage,
        }));
        // Master states tagged with this key are taken from now on.
        sh.session_keys.install(token, &key, req.link_rate_hz);
    }
    sh.flags.peer_alive.store(true, Ordering::Relaxed);
    let t = cert.certified_delay_s();
    if let Some(tx) = lock(&sh.engage_tx).as_mut() {
        tx.write(engage);
    }
    *lock(&sh.certified_delay_s) = Some(t);
    lock(&sh.counts).accepted += 1;
    lock(&sh.sessions).push(SessionRecord {
        client_id: id.clone(),
        token,
        certified_delay_s: t,
        eta_min: cert.eta_min(),
        client_rtt_p99_s: req.measured_rtt_p99_s,
        server_rtt_p99_s: server_p99,
        unstable_override: cert.unstable_override,
    });
    info!(
        "handshake from {id} accepted: T = {:.3} ms, eta_min = {:.4}, watchdog {:.1} ms; \
         guarantee: {}",
        t * 1e3,
        cert.eta_min(),
        cert.watchdog_s() * 1e3,
        accept.public().guarantee_text()
    );
    HandshakeReply::Accept(accept)
}
