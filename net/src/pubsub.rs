//! Publishers, subscribers and liveliness for the control link, configured
//! as DESIGN §8 requires:
//! - state streams: `express(true)`, `Priority::RealTime`,
//!   `CongestionControl::Drop`; every message tagged with its session's key
//!   (DESIGN §8.4); received by a callback that checks the size and the tag,
//!   then decodes and keeps only the latest value in a [`crate::handoff`] (never zenoh's default
//!   256-sample FIFO, which blocks zenoh's receive thread when full);
//! - status: JSON at `Priority::DataLow`, so bulk traffic never competes
//!   with the state streams;
//! - puts made before a remote subscriber is matched are dropped at the
//!   writer, so [`wait_for_subscribers`] must succeed before engaging.

use crate::handoff::{latest, queue, LatestReader, LatestWriter, QueueReader, QueueWriter};
use crate::rt_loop::sleep_until_monotonic_ns;
use crate::session_keys::{Keyed, SessionKeys};
use anyhow::{anyhow, Context};
use serde::de::DeserializeOwned;
use serde::Serialize;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Duration;
use teleop_common::clock::Clock;
use teleop_common::protocol::auth::Authenticator;
use teleop_common::protocol::codec::{decode_sealed, Encoder, FrameError, MAX_FRAME_BYTES};
use teleop_common::protocol::link::{LinkStats, LinkSummary, SeqVerdict};
use teleop_common::protocol::{StateMessage, Status, Validate};
use zenoh::liveliness::LivelinessToken;
use zenoh::pubsub::{Publisher, Subscriber};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

/// A state message as the loop gets it from the handoff.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Received<T> {
    pub msg: T,
    /// When the callback got it [s, the shared loop clock].
    pub received_at_s: f64,
    /// Round trip from its header echo [s], if it carried one.
    pub rtt_s: Option<f64>,
}

// ---------------------------------------------------------------------------
// Publishing

/// Publisher for a state stream: express, real-time priority, drop on
/// congestion.
pub async fn declare_state_publisher(
    session: &Session,
    key: &str,
) -> anyhow::Result<Publisher<'static>> {
    declare_state_publisher_with(session, key, CongestionControl::Drop).await
}

/// A state publisher (express, real-time priority) with the given
/// congestion control. `Block` makes the *sender* wait for a free batch
/// instead of zenoh dropping the message: only for a stream sent by
/// [`StatePublisher::spawn_pump_queue`], whose queue absorbs the wait so that the
/// loop never waits (docs/PERFORMANCE.md, sustained).
pub async fn declare_state_publisher_with(
    session: &Session,
    key: &str,
    congestion: CongestionControl,
) -> anyhow::Result<Publisher<'static>> {
    session
        .declare_publisher(key.to_string())
        .express(true)
        .priority(Priority::RealTime)
        .congestion_control(congestion)
        .await
        .map_err(|e| anyhow!("cannot declare the state publisher on {key}: {e}"))
}

/// Publisher for status and other bulk traffic: low priority, drop on
/// congestion (a status is superseded by the next one anyway).
pub async fn declare_status_publisher(
    session: &Session,
    key: &str,
) -> anyhow::Result<Publisher<'static>> {
    session
        .declare_publisher(key.to_string())
        .priority(Priority::DataLow)
        .congestion_control(CongestionControl::Drop)
        .await
        .map_err(|e| anyhow!("cannot declare the status publisher on {key}: {e}"))
}

/// Wait until `publisher` has at least one matching subscriber, up to
/// `timeout`. `Ok(false)` on timeout.
///
/// `Publisher::matching_status` and `matching_listener` are stable API in
/// zenoh 1.10 (no `unstable` feature needed).
pub async fn wait_for_subscribers(
    publisher: &Publisher<'_>,
    timeout: Duration,
) -> anyhow::Result<bool> {
    let listener = publisher
        .matching_listener()
        .await
        .map_err(|e| anyhow!("cannot declare a matching listener: {e}"))?;
    // After the listener exists, so a match in between is not missed.
    if publisher
        .matching_status()
        .await
        .map_err(|e| anyhow!("cannot read the matching status: {e}"))?
        .matching()
    {
        return Ok(true);
    }
    Ok(wait_matching(&listener, timeout).await)
}

/// A flag that follows whether `publisher` has a matching subscriber, for
/// as long as the publisher lives (a background matching listener). The
/// server's handshake reads it: a client whose slave-state subscriber it
/// does not see would get no slave state (a lost declaration on UDP).
pub async fn follow_matching(publisher: &Publisher<'_>) -> anyhow::Result<Arc<AtomicBool>> {
    let flag = Arc::new(AtomicBool::new(false));
    let f = flag.clone();
    publisher
        .matching_listener()
        .callback(move |status| f.store(status.matching(), Ordering::Relaxed))
        .background()
        .await
        .map_err(|e| anyhow!("cannot declare a matching listener: {e}"))?;
    // After the listener exists, so a match in between is not missed.
    if has_subscribers(publisher).await? {
        flag.store(true, Ordering::Relaxed);
    }
    Ok(flag)
}

/// Wait on a matching listener (publisher's or querier's) until it reports
/// a match; `false` on timeout.
pub(crate) async fn wait_matching(
    listener: &zenoh::matching::MatchingListener<
        zenoh::handlers::FifoChannelHandler<zenoh::matching::MatchingStatus>,
    >,
    timeout: Duration,
) -> bool {
    let wait = async {
        while let Ok(status) = listener.recv_async().await {
            if status.matching() {
                return true;
            }
        }
        false
    };
    tokio::time::timeout(timeout, wait).await.unwrap_or(false)
}

/// Whether `publisher` has a matching subscriber right now.
pub async fn has_subscribers(publisher: &Publisher<'_>) -> anyhow::Result<bool> {
    Ok(publisher
        .matching_status()
        .await
        .map_err(|e| anyhow!("cannot read the matching status: {e}"))?
        .matching())
}

/// Counters of a [`StatePublisher`].
#[derive(Debug, Default)]
pub struct PublishCounters {
    pub sent: AtomicU64,
    /// Messages the codec refused (invalid values): a bug upstream.
    pub invalid: AtomicU64,
    pub put_errors: AtomicU64,
    /// Messages of a session that is not the current one (before the first
    /// session, or one that a new handshake replaced): not sent.
    pub unkeyed: AtomicU64,
}

/// Encodes with one reusable buffer, tags with the key of the message's
/// session (DESIGN §8.4), and puts on a state publisher.
pub struct StatePublisher {
    publisher: Publisher<'static>,
    encoder: Encoder,
    counters: Arc<PublishCounters>,
    keys: Arc<SessionKeys>,
    /// The current session's token and key as of a generation of `keys`:
    /// looked up again only when a session is installed.
    cached: Option<(u64, u64, Authenticator)>,
}

impl StatePublisher {
    pub async fn declare(
        session: &Session,
        key: &str,
        keys: Arc<SessionKeys>,
    ) -> anyhow::Result<Self> {
        Self::declare_with(session, key, CongestionControl::Drop, keys).await
    }

    /// As [`StatePublisher::declare`], with the given congestion control
    /// (see [`declare_state_publisher_with`]).
    pub async fn declare_with(
        session: &Session,
        key: &str,
        congestion: CongestionControl,
        keys: Arc<SessionKeys>,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            publisher: declare_state_publisher_with(session, key, congestion).await?,
            encoder: Encoder::new(),
            counters: Arc::default(),
            keys,
            cached: None,
        })
    }

    pub fn publisher(&self) -> &Publisher<'static> {
        &self.publisher
    }

    pub fn counters(&self) -> Arc<PublishCounters> {
        self.counters.clone()
    }

    /// Encode, tag and put one message. A message of any session but the
    /// current one is counted (`unkeyed`) and not sent.
    pub async fn send<T: Serialize + Validate + StateMessage>(
        &mut self,
        msg: &T,
    ) -> anyhow::Result<()> {
        // Zenoh's put is synchronous (its future is a ready one).
        self.send_now(msg)
    }

    /// [`StatePublisher::send`] from a plain thread (a pump's).
    pub fn send_now<T: Serialize + Validate + StateMessage>(
        &mut self,
        msg: &T,
    ) -> anyhow::Result<()> {
        // Only the current session's messages go out: once a new session
        // is keyed, the old one's would reach its new peer as strangers.
        let generation = self.keys.generation();
        if self
            .cached
            .as_ref()
            .is_none_or(|(g, _, _)| *g != generation)
        {
            self.cached = self.keys.current().map(|k| (generation, k.token, k.auth));
        }
        let auth = match &self.cached {
            Some((_, t, auth)) if *t == msg.session_token() => auth,
            _ => {
                self.counters.unkeyed.fetch_add(1, Ordering::Relaxed);
                return Ok(());
            }
        };
        let bytes = match self.encoder.encode_sealed(msg, auth, T::DOMAIN) {
            Ok(b) => b,
            Err(e) => {
                self.counters.invalid.fetch_add(1, Ordering::Relaxed);
                return Err(anyhow!("refusing to send an invalid message: {e}"));
            }
        };
        match self.publisher.put(bytes).wait() {
            Ok(()) => {
                self.counters.sent.fetch_add(1, Ordering::Relaxed);
                Ok(())
            }
            Err(e) => {
                self.counters.put_errors.fetch_add(1, Ordering::Relaxed);
                Err(anyhow!("put on {} failed: {e}", self.publisher.key_expr()))
            }
        }
    }

    /// Send every new value the loop writes into `reader` from a thread
    /// of its own that looks every `poll_s` (the link period), until the
    /// loop's writer is dropped. Values the loop writes faster than that
    /// are superseded, never queued (`superseded`).
    pub fn spawn_pump<T>(self, reader: LatestReader<T>, poll_s: f64) -> std::io::Result<Pump>
    where
        T: Serialize + Validate + StateMessage + Clone + Send + 'static,
    {
        self.spawn(Latest(reader), poll_s)
    }

    fn spawn<S: PumpSource + Send + 'static>(
        mut self,
        mut source: S,
        poll_s: f64,
    ) -> std::io::Result<Pump> {
        let name = format!("pump {}", self.publisher.key_expr());
        let thread = std::thread::Builder::new()
            .name("state-pump".into())
            .spawn(move || {
                let period_ns = (poll_s.max(1e-6) * 1e9) as i128;
                let mut next_ns = crate::clock::monotonic_ns();
                let mut last_log = std::time::Instant::now() - Duration::from_secs(2);
                loop {
                    // Gone first: what was written before the drop is sent.
                    let gone = source.writer_gone();
                    if let Some(e) = source.drain(&mut self) {
                        if last_log.elapsed() >= Duration::from_secs(1) {
                            tracing::warn!("{name}: {e:#}");
                            last_log = std::time::Instant::now();
                        }
                    }
                    if gone {
                        break;
                    }
                    // Absolute deadlines at the link rate; a late wake-up
                    // skips the periods it missed rather than polling in a
                    // burst.
                    next_ns += period_ns;
                    let now_ns = crate::clock::monotonic_ns();
                    if next_ns <= now_ns {
                        next_ns = now_ns + period_ns;
                    }
                    sleep_until_monotonic_ns(next_ns);
                }
                let (written, superseded) = source.counts();
                PumpReport {
                    written,
                    superseded,
                    sent: self.counters.sent.load(Ordering::Relaxed),
                }
            })?;
        Ok(Pump { thread })
    }
}

/// A loop's outgoing handoff, as a pump drains it.
trait PumpSource {
    /// Send every value waiting, in order; the last error, if any.
    fn drain(&mut self, p: &mut StatePublisher) -> Option<anyhow::Error>;
    fn writer_gone(&self) -> bool;
    /// (written, superseded or dropped)
    fn counts(&self) -> (u64, u64);
}

struct Latest<T>(LatestReader<T>);

impl<T: Serialize + Validate + StateMessage + Clone + Send> PumpSource for Latest<T> {
    fn drain(&mut self, p: &mut StatePublisher) -> Option<anyhow::Error> {
        let msg = self.0.take_new()?.clone();
        p.send_now(&msg).err()
    }
    fn writer_gone(&self) -> bool {
        self.0.writer_gone()
    }
    fn counts(&self) -> (u64, u64) {
        (self.0.writes(), self.0.overwritten())
    }
}

struct Queued<T>(QueueReader<T>);

impl<T: Serialize + Validate + StateMessage + Send> PumpSource for Queued<T> {
    fn drain(&mut self, p: &mut StatePublisher) -> Option<anyhow::Error> {
        let mut last = None;
        while let Some(msg) = self.0.pop() {
            if let Err(e) = p.send_now(&msg) {
                last = Some(e);
            }
        }
        last
    }
    fn writer_gone(&self) -> bool {
        self.0.writer_gone()
    }
    fn counts(&self) -> (u64, u64) {
        (self.0.pushed(), self.0.dropped())
    }
}

/// A running pump thread ([`StatePublisher::spawn_pump_queue`]).
pub struct Pump {
    thread: std::thread::JoinHandle<PumpReport>,
}

impl Pump {
    /// Wait (asynchronously) up to `timeout` for the pump to end, which it
    /// does once the loop's writer is gone and what it wrote is sent.
    /// `None` if it did not end in time or panicked.
    pub async fn finish(self, timeout: Duration) -> Option<PumpReport> {
        let deadline = tokio::time::Instant::now() + timeout;
        while !self.thread.is_finished() {
            if tokio::time::Instant::now() >= deadline {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
        self.thread.join().ok()
    }
}

/// Depth of the queue between a loop and its state publisher
/// ([`StatePublisher::spawn_pump_queue`]): 64 states, 64 ms at the presets' 1 kHz
/// link. A pump task that the machine stalls for up to that long sends the
/// states written meanwhile instead of losing them (the latest-value
/// handoff lost one per late wake-up: 0.6-2.6 % at 10 kHz, PERFORMANCE.md
/// section 2); a longer stall is far beyond the watchdog, and the queue then
/// drops new states (counted) rather than sending seconds-old ones.
pub const STATE_QUEUE_DEPTH: usize = 64;

impl StatePublisher {
    /// Send every value the loop pushes into `reader`, in order, from a
    /// thread of its own that looks every `poll_s` (the link period), until
    /// the loop's writer is dropped. Unlike [`StatePublisher::spawn_pump`],
    /// a look that comes a few loop periods late sends the values written
    /// in the meantime instead of superseding them: use it for a stream sent
    /// at the loop rate (10 kHz), where every late look would otherwise be a
    /// sequence gap. `superseded` counts the values dropped because the
    /// queue was full.
    ///
    /// The pump polls rather than being woken: a wake-up would cost the
    /// loop thread a lock and a system call per message (DESIGN, handoffs).
    pub fn spawn_pump_queue<T>(self, reader: QueueReader<T>, poll_s: f64) -> std::io::Result<Pump>
    where
        T: Serialize + Validate + StateMessage + Send + 'static,
    {
        self.spawn(Queued(reader), poll_s)
    }
}

/// How often a pump looks at its queue [s]: a tenth of a link period, at
/// least 100 us. The pump is not phase-locked to the loop that fills the
/// queue, so it adds up to this to each direction's one-way delay (the
/// round trip the certificate measures includes it); polling at the link
/// period itself would add up to a whole period (40 ms at a 25 Hz link).
pub fn pump_poll_s(link_rate_hz: f64) -> f64 {
    (0.1 / link_rate_hz).max(100e-6)
}

/// What a [`StatePublisher::spawn_pump`] (or [`StatePublisher::spawn_pump_queue`]) did: of the `written` values, `superseded`
/// were replaced by a newer one before the pump got to them (a sequence gap
/// the receiver counts as lost without any network loss), `sent` were put.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PumpReport {
    pub written: u64,
    pub superseded: u64,
    pub sent: u64,
}

/// Publish `status` as JSON (validated first).
pub async fn publish_status(publisher: &Publisher<'_>, status: &Status) -> anyhow::Result<()> {
    status
        .validate()
        .map_err(|e| anyhow!("refusing to publish an invalid status: {e}"))?;
    let json = serde_json::to_vec(status).context("cannot encode the status as JSON")?;
    publisher
        .put(json)
        .await
        .map_err(|e| anyhow!("status put failed: {e}"))
}

/// Decode and validate a JSON status payload.
pub fn decode_status(bytes: &[u8]) -> anyhow::Result<Status> {
    let status: Status = serde_json::from_slice(bytes).context("status is not valid JSON")?;
    status
        .validate()
        .map_err(|e| anyhow!("invalid status: {e}"))?;
    Ok(status)
}

/// Subscribe to status messages on `key_expr` (may contain wildcards);
/// undecodable ones are logged at debug level and skipped.
pub async fn declare_status_subscriber<F>(
    session: &Session,
    key_expr: &str,
    on_status: F,
) -> anyhow::Result<Subscriber<()>>
where
    F: Fn(String, Status) + Send + Sync + 'static,
{
    session
        .declare_subscriber(key_expr.to_string())
        .callback(
            move |sample| match decode_status(&sample.payload().to_bytes()) {
                Ok(s) => on_status(sample.key_expr().to_string(), s),
                Err(e) => tracing::debug!("status on {}: {e:#}", sample.key_expr()),
            },
        )
        .await
        .map_err(|e| anyhow!("cannot subscribe to {key_expr}: {e}"))
}

// ---------------------------------------------------------------------------
// Subscribing to a state stream

struct SubInner<T> {
    writer: LatestWriter<Received<T>>,
    /// Every message the loop gets, and those of the session that came out
    /// of order, for a playout that needs the whole stream, not only its
    /// newest ([`StateSubscriber::tap`]).
    tap: Option<QueueWriter<Received<T>>>,
    stats: LinkStats,
    /// The keys as of `keys_generation` (refreshed when it changes).
    keys_generation: Option<u64>,
    current: Option<Keyed>,
    previous: Option<Keyed>,
    last_error: Option<FrameError>,
}

/// Shared between the zenoh callback and the async side; the loop never
/// takes this lock (it reads the handoff).
struct SubShared<T> {
    inner: Mutex<SubInner<T>>,
}

impl<T> SubShared<T> {
    fn lock(&self) -> MutexGuard<'_, SubInner<T>> {
        // A panic elsewhere while holding it leaves plain counters: keep going.
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl<T: DeserializeOwned + Validate + StateMessage + Send + Copy> SubInner<T> {
    /// Follow a new session of `keys`: its key, and a sequence that
    /// restarts (bounded by the peer's rate).
    fn refresh_keys(&mut self, keys: &SessionKeys, now_s: f64) {
        if self.keys_generation == Some(keys.generation()) {
            return;
        }
        let (generation, current, previous) = keys.snapshot();
        let new_session =
            current.as_ref().map(|k| k.token) != self.current.as_ref().map(|k| k.token);
        if let (true, Some(c)) = (new_session, &current) {
            self.stats.new_session(now_s, 2.0 * c.peer_rate_hz);
        }
        self.keys_generation = Some(generation);
        self.current = current;
        self.previous = previous;
    }

    /// One payload: size, tag, decoding, session, sequence, in that order.
    /// Only an authentic message of the current session in sequence
    /// reaches the loop and the link statistics.
    fn on_payload(&mut self, bytes: &[u8], now_s: f64) {
        let Some(cur) = &self.current else {
            // No session keyed yet: nothing can be checked, nothing is used.
            self.stats.on_forged();
            return;
        };
        match decode_sealed::<T>(bytes, &cur.auth, T::DOMAIN) {
            Ok(msg) if msg.session_token() != cur.token => {
                // Authentic but naming another session: the sender's bug.
                self.stats.on_rejected();
            }
            Ok(msg) => {
                let verdict = self.stats.on_message(msg.header(), now_s);
                let late = verdict == SeqVerdict::Late;
                if verdict.accepted() || (late && self.tap.is_some()) {
                    let rtt_s = msg.header().rtt_s(now_s);
                    let r = Received {
                        msg,
                        received_at_s: now_s,
                        rtt_s,
                    };
                    if let Some(tap) = &mut self.tap {
                        // A full queue drops it and counts it (the loop
                        // still gets the newest through the handoff). One
                        // that came out of order goes only here: the
                        // playout takes it by its send time.
                        tap.push(r);
                    }
                    if !late {
                        self.writer.write(r);
                    }
                }
            }
            Err(FrameError::Auth(e)) => {
                let old = self
                    .previous
                    .as_ref()
                    .is_some_and(|p| decode_sealed::<T>(bytes, &p.auth, T::DOMAIN).is_ok());
                if old {
                    self.stats.on_foreign();
                } else {
                    self.stats.on_forged();
                    self.last_error = Some(FrameError::Auth(e));
                }
            }
            Err(e) => {
                self.stats.on_rejected();
                self.last_error = Some(e);
            }
        }
    }
}

/// A state-stream subscription: checks size and tag, decodes, validates,
/// filters by session and sequence number, stamps arrival time, and hands
/// the newest message to the loop. Dropping it undeclares the subscriber.
pub struct StateSubscriber<T> {
    _subscriber: Subscriber<()>,
    shared: Arc<SubShared<T>>,
    key: String,
}

/// Declare a state subscriber on `key` whose messages are checked with
/// the site's `keys`. Arrival times come from `clock`, which must be the
/// loop's time base. Returns the subscriber and the loop's end of the
/// handoff.
pub async fn declare_state_subscriber<T, C>(
    session: &Session,
    key: &str,
    clock: C,
    keys: Arc<SessionKeys>,
) -> anyhow::Result<(StateSubscriber<T>, LatestReader<Received<T>>)>
where
    T: DeserializeOwned + Validate + StateMessage + Send + Copy + 'static,
    C: Clock + Send + Sync + 'static,
{
    let (writer, reader) = latest::<Received<T>>();
    let mut stats = LinkStats::new();
    stats.set_unix_offset(clock.unix_offset_s());
    let shared = Arc::new(SubShared {
        inner: Mutex::new(SubInner {
            writer,
            tap: None,
            stats,
            keys_generation: None,
            current: None,
            previous: None,
            last_error: None,
        }),
    });
    let cb_shared = shared.clone();
    let subscriber = session
        .declare_subscriber(key.to_string())
        .callback(move |sample| {
            let now = clock.now_s();
            if sample.kind() != SampleKind::Put {
                return;
            }
            let payload = sample.payload();
            let mut g = cb_shared.lock();
            g.refresh_keys(&keys, now);
            // The size before anything is copied.
            if payload.len() > MAX_FRAME_BYTES {
                g.stats.on_rejected();
                g.last_error = Some(FrameError::TooLarge {
                    len: payload.len(),
                    max: MAX_FRAME_BYTES,
                });
                return;
            }
            g.on_payload(&payload.to_bytes(), now);
        })
        .await
        .map_err(|e| anyhow!("cannot subscribe to {key}: {e}"))?;
    Ok((
        StateSubscriber {
            _subscriber: subscriber,
            shared,
            key: key.to_string(),
        },
        reader,
    ))
}

/// Depth of a playout's tap [messages]: a stall of 1 s at 1 kHz, or 0.1 s
/// at 10 kHz, released at once.
pub const PLAYOUT_TAP_DEPTH: usize = 1024;

impl<T> StateSubscriber<T> {
    pub fn key(&self) -> &str {
        &self.key
    }

    /// A second handoff with every message the loop's handoff gets, and
    /// every authentic one of the session that arrived out of order (the
    /// loop's handoff drops those: `late`), in arrival order, up to
    /// `capacity` not yet taken (more are dropped and counted): what a
    /// playout (DESIGN eq. 13.16) needs when a burst brings several
    /// messages between two ticks, or a reordering link most of them after
    /// a newer one. Replaces an earlier tap.
    pub fn tap(&self, capacity: usize) -> QueueReader<Received<T>>
    where
        T: Send,
    {
        let (writer, reader) = queue(capacity);
        self.shared.lock().tap = Some(writer);
        reader
    }

    /// Link statistics at `now_s` (same clock as the subscriber's).
    pub fn summary(&self, now_s: f64) -> LinkSummary {
        self.shared.lock().stats.summary(now_s)
    }

    /// Run `f` on the statistics (e.g. to reset a reporting interval).
    pub fn with_stats<R>(&self, f: impl FnOnce(&mut LinkStats) -> R) -> R {
        f(&mut self.shared.lock().stats)
    }

    /// Why the last rejected (or forged) payload was refused.
    pub fn last_error(&self) -> Option<FrameError> {
        self.shared.lock().last_error.clone()
    }
}

// ---------------------------------------------------------------------------
// Liveliness

/// Declare a liveliness token on `key`; it lives until dropped (or the
/// session ends: remote peers see it go within milliseconds after a crash,
/// but only after the link lease, 10 s by default, if the process freezes).
pub async fn declare_alive_token(session: &Session, key: &str) -> anyhow::Result<LivelinessToken> {
    session
        .liveliness()
        .declare_token(key.to_string())
        .await
        .map_err(|e| anyhow!("cannot declare the liveliness token {key}: {e}"))
}

/// A liveliness change.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Liveness {
    Alive(String),
    Gone(String),
}

/// Call `on_change` for every token appearing or disappearing under
/// `key_expr` (wildcards allowed), starting with those alive now.
pub async fn watch_liveliness<F>(
    session: &Session,
    key_expr: &str,
    on_change: F,
) -> anyhow::Result<Subscriber<()>>
where
    F: Fn(Liveness) + Send + Sync + 'static,
{
    session
        .liveliness()
        .declare_subscriber(key_expr.to_string())
        .history(true)
        .callback(move |sample| {
            let key = sample.key_expr().to_string();
            on_change(match sample.kind() {
                SampleKind::Put => Liveness::Alive(key),
                SampleKind::Delete => Liveness::Gone(key),
            })
        })
        .await
        .map_err(|e| anyhow!("cannot watch liveliness on {key_expr}: {e}"))
}

/// Whether a token matching `key_expr` is alive now (asks the network,
/// waits at most `timeout`).
pub async fn is_alive(
    session: &Session,
    key_expr: &str,
    timeout: Duration,
) -> anyhow::Result<bool> {
    let replies = session
        .liveliness()
        .get(key_expr.to_string())
        .timeout(timeout)
        .await
        .map_err(|e| anyhow!("liveliness query on {key_expr} failed: {e}"))?;
    while let Ok(reply) = replies.recv_async().await {
        if reply.result().is_ok() {
            return Ok(true);
        }
    }
    Ok(false)
}
