//! Typed request/reply over zenoh queries: the handshake on the session
//! queryable and the round-trip probes, both encoded by the one codec.

use crate::clock::MonotonicClock;
use anyhow::{anyhow, bail};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::marker::PhantomData;
use std::time::Duration;
use teleop_common::protocol::auth::{Authenticator, Domain};
use teleop_common::protocol::codec::MAX_FRAME_BYTES;
use teleop_common::protocol::codec::{decode, encode_to_vec, peek_protocol_version, CodecError};
use teleop_common::protocol::link::SampleWindow;
use teleop_common::protocol::{Probe, ProbeReply, Validate};
use zenoh::handlers::FifoChannelHandler;
use zenoh::query::{ConsolidationMode, QueryTarget};
use zenoh::query::{Query, Queryable};
use zenoh::Session;

/// Send `req` to the queryable on `key` and decode the first reply.
/// Errors say whether nobody answered, the server sent an error, or the
/// reply did not decode.
pub async fn request<Req, Rep>(
    session: &Session,
    key: &str,
    req: &Req,
    timeout: Duration,
) -> anyhow::Result<Rep>
where
    Req: Serialize + Validate,
    Rep: DeserializeOwned + Validate,
{
    match request_once(session, key, req, timeout).await? {
        Some(rep) => Ok(rep),
        None => bail!("{}", no_reply(key, timeout)),
    }
}

/// [`request`] for a request the server may safely see more than once (the
/// handshake: a repeat from the same client replaces its pending session):
/// on a lossy transport (Zenoh over UDP) the query or its reply can be
/// lost, and a lost datagram must not cost the whole wait. Up to `attempts`
/// queries, each given `attempt_timeout`; only silence is retried, an
/// error reply or an undecodable one is returned at once.
pub async fn request_retrying<Req, Rep>(
    session: &Session,
    key: &str,
    req: &Req,
    attempt_timeout: Duration,
    attempts: usize,
) -> anyhow::Result<Rep>
where
    Req: Serialize + Validate,
    Rep: DeserializeOwned + Validate,
{
    let attempts = attempts.max(1);
    for attempt in 1..=attempts {
        if let Some(rep) = request_once(session, key, req, attempt_timeout).await? {
            return Ok(rep);
        }
        if attempt < attempts {
            tracing::warn!(
                "no reply on {key} within {:.1} s (attempt {attempt} of {attempts}): asking again",
                attempt_timeout.as_secs_f64()
            );
        }
    }
    bail!("{} ({attempts} attempts)", no_reply(key, attempt_timeout))
}

/// Every answer to one query on `key`: each queryable that matches is
/// asked (`QueryTarget::All`) and no answer is merged into another
/// (`ConsolidationMode::None`), so a second server or a rogue queryable on
/// the key shows as a second answer instead of hiding behind the first.
/// Waits until every queryable has answered or `timeout`. Each answer is
/// decoded on its own; an empty list means nobody answered.
pub async fn request_all<Req, Rep>(
    session: &Session,
    key: &str,
    req: &Req,
    timeout: Duration,
) -> anyhow::Result<Vec<anyhow::Result<Rep>>>
where
    Req: Serialize + Validate,
    Rep: DeserializeOwned + Validate,
{
    let payload = encode_to_vec(req).map_err(|e| anyhow!("cannot encode the request: {e}"))?;
    let replies = session
        .get(key.to_string())
        .payload(payload)
        .target(QueryTarget::All)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(|e| anyhow!("query on {key} failed: {e}"))?;
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if is_local_timeout(&reply) {
            // Zenoh's own end of the wait, not an answer.
            continue;
        }
        out.push(decode_reply::<Rep>(key, &reply));
        // A flood of answers is itself an answer: no more are read.
        if out.len() >= 16 {
            break;
        }
    }
    Ok(out)
}

/// [`request_all`], asking again (up to `attempts`) only while nobody
/// answers: on a lossy transport the query or its reply can be lost.
pub async fn request_all_retrying<Req, Rep>(
    session: &Session,
    key: &str,
    req: &Req,
    attempt_timeout: Duration,
    attempts: usize,
) -> anyhow::Result<Vec<anyhow::Result<Rep>>>
where
    Req: Serialize + Validate,
    Rep: DeserializeOwned + Validate,
{
    let attempts = attempts.max(1);
    for attempt in 1..=attempts {
        let answers = request_all(session, key, req, attempt_timeout).await?;
        if !answers.is_empty() {
            return Ok(answers);
        }
        if attempt < attempts {
            tracing::warn!(
                "no reply on {key} within {:.1} s (attempt {attempt} of {attempts}): asking again",
                attempt_timeout.as_secs_f64()
            );
        }
    }
    bail!("{} ({attempts} attempts)", no_reply(key, attempt_timeout))
}

/// Zenoh's own reply when a query's final message has not come within its
/// timeout: an error reply with the text `Timeout`. Over UDP the final can
/// be lost while the answer came, and then this follows the answer; it is
/// silence, not an answer (a queryable that sends it itself only gets
/// asked again, within the attempts).
fn is_local_timeout(reply: &zenoh::query::Reply) -> bool {
    matches!(reply.result(), Err(e) if e.payload().try_to_string().is_ok_and(|s| s == "Timeout"))
}

fn decode_reply<Rep: DeserializeOwned + Validate>(
    key: &str,
    reply: &zenoh::query::Reply,
) -> anyhow::Result<Rep> {
    match reply.result() {
        Ok(sample) => decode::<Rep>(&sample.payload().to_bytes())
            .map_err(|e| anyhow!("the reply from {key} is unusable: {e}")),
        Err(err) => {
            let text = err.payload().try_to_string().map(|s| s.into_owned());
            bail!(
                "{key} answered with an error: {}",
                text.unwrap_or_else(|_| "<not text>".into())
            )
        }
    }
}

/// [`request`] with the request tagged as a `domain` frame under `auth`
/// (an operator command): the server checks the tag before decoding.
pub async fn request_sealed<Req, Rep>(
    session: &Session,
    key: &str,
    req: &Req,
    auth: &Authenticator,
    domain: Domain,
    timeout: Duration,
) -> anyhow::Result<Rep>
where
    Req: Serialize + Validate,
    Rep: DeserializeOwned + Validate,
{
    let bytes = encode_to_vec(req).map_err(|e| anyhow!("cannot encode the request: {e}"))?;
    let payload = auth.seal_to_vec(domain, &bytes);
    // No consolidation: the answer is used when it comes, not when the
    // query's final message does (which UDP can lose).
    let replies = session
        .get(key.to_string())
        .payload(payload)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(|e| anyhow!("query on {key} failed: {e}"))?;
    match replies.recv_async().await {
        Ok(reply) if !is_local_timeout(&reply) => decode_reply::<Rep>(key, &reply),
        _ => bail!("{}", no_reply(key, timeout)),
    }
}

fn no_reply(key: &str, timeout: Duration) -> String {
    format!(
        "no reply on {key} within {:.1} s: is the server running and reachable \
         (same rig name, connected endpoints)?",
        timeout.as_secs_f64()
    )
}

/// One query: `Ok(None)` when nobody answered within `timeout`.
async fn request_once<Req, Rep>(
    session: &Session,
    key: &str,
    req: &Req,
    timeout: Duration,
) -> anyhow::Result<Option<Rep>>
where
    Req: Serialize + Validate,
    Rep: DeserializeOwned + Validate,
{
    let payload = encode_to_vec(req).map_err(|e| anyhow!("cannot encode the request: {e}"))?;
    // No consolidation: the first answer is used when it comes. Zenoh's
    // default holds answers back until the query's final message, and over
    // UDP a lost final then cost the whole timeout though the answer came.
    let replies = session
        .get(key.to_string())
        .payload(payload)
        .consolidation(ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(|e| anyhow!("query on {key} failed: {e}"))?;
    match replies.recv_async().await {
        Ok(reply) if !is_local_timeout(&reply) => decode_reply::<Rep>(key, &reply).map(Some),
        _ => Ok(None),
    }
}

/// Wait until a queryable matching `key` is reachable, up to `timeout`
/// (`Ok(false)` on timeout). A query sent before that gets no reply at all,
/// so call this before the first probe or handshake. Querier matching is
/// stable API in zenoh 1.10.
pub async fn wait_for_queryable(
    session: &Session,
    key: &str,
    timeout: Duration,
) -> anyhow::Result<bool> {
    let querier = session
        .declare_querier(key.to_string())
        .await
        .map_err(|e| anyhow!("cannot declare a querier on {key}: {e}"))?;
    let listener = querier
        .matching_listener()
        .await
        .map_err(|e| anyhow!("cannot declare a matching listener: {e}"))?;
    if querier
        .matching_status()
        .await
        .map_err(|e| anyhow!("cannot read the matching status: {e}"))?
        .matching()
    {
        return Ok(true);
    }
    Ok(crate::pubsub::wait_matching(&listener, timeout).await)
}

/// A queryable whose requests are decoded as `Req`.
pub struct TypedQueryable<Req> {
    queryable: Queryable<FifoChannelHandler<Query>>,
    _req: PhantomData<fn() -> Req>,
}

/// One incoming request.
pub struct Incoming<Req> {
    /// The request, or why it did not decode (with the protocol version
    /// read from its first bytes, if any, to answer a version mismatch).
    pub request: Result<Req, (CodecError, Option<u16>)>,
    query: Query,
}

/// Declare a typed queryable on `key`.
pub async fn declare_typed_queryable<Req>(
    session: &Session,
    key: &str,
) -> anyhow::Result<TypedQueryable<Req>> {
    let queryable = session
        .declare_queryable(key.to_string())
        .await
        .map_err(|e| anyhow!("cannot declare the queryable {key}: {e}"))?;
    Ok(TypedQueryable {
        queryable,
        _req: PhantomData,
    })
}

impl<Req: DeserializeOwned + Validate> TypedQueryable<Req> {
    /// Next request; `None` when the queryable is closed. A payload above
    /// [`MAX_FRAME_BYTES`] is refused before it is copied.
    pub async fn recv(&self) -> Option<Incoming<Req>> {
        let query = self.queryable.recv_async().await.ok()?;
        let request = match query.payload() {
            None => Err((CodecError::Empty, None)),
            Some(p) if p.len() > MAX_FRAME_BYTES => Err((
                CodecError::TooLarge {
                    len: p.len(),
                    max: MAX_FRAME_BYTES,
                },
                None,
            )),
            Some(p) => {
                let bytes = p.to_bytes();
                decode::<Req>(&bytes).map_err(|e| (e, peek_protocol_version(&bytes)))
            }
        };
        Some(Incoming { request, query })
    }

    /// Next request as a tagged `domain` frame (an operator command): the
    /// tag is checked under `auth` (`None`: no session, nothing can be
    /// checked) before the bytes are decoded. A frame that fails reads as
    /// `Err((CodecError::Malformed("not tagged with the session's key")))`.
    pub async fn recv_sealed(
        &self,
        auth: impl FnOnce() -> Option<Authenticator>,
        domain: Domain,
    ) -> Option<Incoming<Req>> {
        let query = self.queryable.recv_async().await.ok()?;
        let request = match query.payload() {
            None => Err((CodecError::Empty, None)),
            Some(p) if p.len() > MAX_FRAME_BYTES => Err((
                CodecError::TooLarge {
                    len: p.len(),
                    max: MAX_FRAME_BYTES,
                },
                None,
            )),
            Some(p) => {
                let frame = p.to_bytes();
                match auth() {
                    None => Err((CodecError::Malformed(NOT_AUTHENTIC.into()), None)),
                    Some(a) => match a.open(domain, &frame) {
                        Ok(bytes) => {
                            decode::<Req>(bytes).map_err(|e| (e, peek_protocol_version(bytes)))
                        }
                        Err(_) => Err((CodecError::Malformed(NOT_AUTHENTIC.into()), None)),
                    },
                }
            }
        };
        Some(Incoming { request, query })
    }
}

/// Why [`TypedQueryable::recv_sealed`] refused a frame.
pub const NOT_AUTHENTIC: &str = "not tagged with the current session's key";

impl<Req> Incoming<Req> {
    /// Answer with `reply` (encoded by the codec).
    pub async fn reply<Rep: Serialize + Validate>(&self, reply: &Rep) -> anyhow::Result<()> {
        let payload = encode_to_vec(reply).map_err(|e| anyhow!("cannot encode the reply: {e}"))?;
        self.query
            .reply(self.query.key_expr().clone(), payload)
            .await
            .map_err(|e| anyhow!("reply failed: {e}"))
    }

    /// Answer with an error text (for requests that do not decode at all).
    pub async fn reply_error(&self, text: &str) -> anyhow::Result<()> {
        self.query
            .reply_err(text.to_string())
            .await
            .map_err(|e| anyhow!("error reply failed: {e}"))
    }
}

/// Answer probes on `key` until the session closes: each [`Probe`] is
/// echoed as a [`ProbeReply`]. Runs as a tokio task.
pub async fn serve_probes(
    session: &Session,
    key: &str,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let q = declare_typed_queryable::<Probe>(session, key).await?;
    Ok(tokio::spawn(async move {
        while let Some(incoming) = q.recv().await {
            let result = match &incoming.request {
                Ok(p) => {
                    incoming
                        .reply(&ProbeReply {
                            id: p.id,
                            echo_sent_at_s: p.sent_at_s,
                        })
                        .await
                }
                Err((e, _)) => incoming.reply_error(&format!("bad probe: {e}")).await,
            };
            if let Err(e) = result {
                tracing::debug!("probe reply: {e:#}");
            }
        }
    }))
}

/// Round trips measured by [`measure_rtt`].
#[derive(Debug, Clone, PartialEq)]
pub struct RttMeasurement {
    pub sent: usize,
    pub answered: usize,
    pub p50_s: Option<f64>,
    pub p99_s: Option<f64>,
    pub max_s: Option<f64>,
}

/// Probes always sent (when `count` asks for that many), whatever the time.
pub const MIN_PROBES: usize = 20;
/// Past [`MIN_PROBES`], probing stops once this long has passed: on a long
/// link the handshake does not wait for `count` round trips one by one.
pub const PROBE_BUDGET: Duration = Duration::from_secs(1);

/// Wait for the probe queryable on `key` (up to `timeout`), then send up to
/// `count` probes, one at a time, `interval` apart, each waiting at most
/// `timeout`, and report the round trips (on `clock`). The first
/// [`MIN_PROBES`] are always sent; the rest only within [`PROBE_BUDGET`].
///
/// One at a time, so that a stall of this machine delays one probe, not
/// all those in flight; and many where the link is short, so that the p99
/// (nearest rank) is not simply the largest: with 100 probes it is the
/// second largest, and one scheduling stall of a few ms does not enter the
/// certificate, while a link that is slow more often than once in 100 does.
pub async fn measure_rtt(
    session: &Session,
    key: &str,
    clock: MonotonicClock,
    count: usize,
    interval: Duration,
    timeout: Duration,
) -> anyhow::Result<RttMeasurement> {
    if !wait_for_queryable(session, key, timeout).await? {
        bail!(
            "no probe queryable on {key} within {:.1} s: is the server running and reachable?",
            timeout.as_secs_f64()
        );
    }
    let mut window = SampleWindow::new(count.max(1));
    let mut answered = 0;
    let mut sent = 0;
    let mut last_err = None;
    let start = std::time::Instant::now();
    for id in 0..count as u64 {
        if id as usize >= MIN_PROBES && start.elapsed() >= PROBE_BUDGET {
            break;
        }
        let probe = Probe {
            id,
            sent_at_s: clock.now_s(),
        };
        sent += 1;
        match request::<Probe, ProbeReply>(session, key, &probe, timeout).await {
            Ok(r) if r.id == id => {
                window.record(clock.now_s() - r.echo_sent_at_s);
                answered += 1;
            }
            Ok(r) => last_err = Some(anyhow!("probe {id} answered with id {}", r.id)),
            Err(e) => last_err = Some(e),
        }
        tokio::time::sleep(interval).await;
    }
    if answered == 0 {
        return Err(last_err.unwrap_or_else(|| anyhow!("no probes sent")));
    }
    Ok(RttMeasurement {
        sent,
        answered,
        p50_s: window.quantile(0.5),
        p99_s: window.quantile(0.99),
        max_s: window.max(),
    })
}
