//! The state the server's tasks share: who holds the rig, which clients are
//! alive, the loop's latest snapshot, the handshake bookkeeping. The loop
//! thread never touches it (it talks through handoffs and atomics only).

use crate::cli::Args;
use crate::slave_loop::{EngageCommand, LoopFlags, Snapshot};
use std::collections::HashSet;
use std::sync::atomic::{AtomicBool, AtomicU64};
use std::sync::{Arc, Mutex, MutexGuard, OnceLock};
use teleop_common::config::Config;
use teleop_common::protocol::{HandshakeAccept, HandshakeRequest, Keys, MasterState};
use teleop_common::report::{HandshakeCounts, SessionRecord};
use teleop_net::handoff::LatestWriter;
use teleop_net::pubsub::StateSubscriber;
use teleop_net::record::RecordHealth;
use teleop_net::session_keys::SessionKeys;
use teleop_net::MonotonicClock;

/// Who holds the rig, shared by the handshake task and the liveliness callback.
#[derive(Debug, Default)]
pub struct Holder {
    pub client_id: Option<String>,
    pub token: Option<u64>,
    /// Highest session-proof counter taken in this session: a proof is
    /// good once (DESIGN §8.4).
    pub last_proof_counter: Option<u64>,
    /// Highest operator-command `seq` applied in this session.
    pub last_command_seq: Option<u64>,
    /// The holder's liveliness token went away: the session is over for
    /// good (a new token under the same client id is a new client, who
    /// must handshake; it revives nothing).
    pub gone: bool,
    /// What this session was accepted for and with: a repeat of the
    /// request (its Accept lost on the way) gets the same Accept.
    pub accepted: Option<Box<Accepted>>,
}

/// An accepted handshake, kept while its session is in force.
#[derive(Debug)]
pub struct Accepted {
    pub request: HandshakeRequest,
    /// It carries no secret (eq. 8.6): it may be sent again.
    pub accept: HandshakeAccept,
    /// What the loop was told; told again on a repeat, since the first
    /// may have expired while the client waited for its lost Accept.
    pub engage: EngageCommand,
}

/// State shared by the tasks of the server.
pub struct Shared {
    pub keys: Keys,
    /// The stage driver's name (`StageDriver::name`), for status and summary.
    pub driver: String,
    pub cfg: Config,
    pub args: Args,
    pub clock: MonotonicClock,
    pub session: zenoh::Session,
    pub flags: Arc<LoopFlags>,
    pub holder: Mutex<Holder>,
    /// Client ids whose liveliness token is visible.
    pub alive: Mutex<HashSet<String>>,
    pub latest: Mutex<Option<Snapshot>>,
    pub certified_delay_s: Mutex<Option<f64>>,
    pub counts: Mutex<HandshakeCounts>,
    pub sessions: Mutex<Vec<SessionRecord>>,
    pub bad_probes: AtomicU64,
    /// Operator commands refused: not tagged with the session's key; a
    /// `seq` already applied.
    pub commands_forged: AtomicU64,
    pub commands_replayed: AtomicU64,
    pub subscriber: StateSubscriber<MasterState>,
    /// The sessions' keys, for the state subscriber and publisher and the
    /// command queryable.
    pub session_keys: Arc<SessionKeys>,
    /// This server instance (its Zenoh id): the Accept and the liveliness
    /// token name it.
    pub server_id: String,
    /// The loop's engage handoff: the handshakes run concurrently, one at a
    /// time writes it.
    pub engage_tx: Mutex<Option<LatestWriter<EngageCommand>>>,
    /// The record's writer (`--record`), for the status.
    pub record: OnceLock<RecordHealth>,
    /// Whether a subscriber matches the slave-state publisher: a client
    /// whose subscriber the server does not see gets no slave state.
    pub slave_subscribed: Arc<AtomicBool>,
}

impl Shared {
    /// Nobody holds the rig yet; no client is known.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        keys: Keys,
        driver: String,
        cfg: Config,
        args: Args,
        clock: MonotonicClock,
        session: zenoh::Session,
        flags: Arc<LoopFlags>,
        subscriber: StateSubscriber<MasterState>,
        session_keys: Arc<SessionKeys>,
        slave_subscribed: Arc<AtomicBool>,
    ) -> Self {
        let server_id = session.zid().to_string();
        Shared {
            keys,
            driver,
            cfg,
            args,
            clock,
            session,
            flags,
            holder: Mutex::default(),
            alive: Mutex::default(),
            latest: Mutex::new(None),
            certified_delay_s: Mutex::new(None),
            counts: Mutex::default(),
            sessions: Mutex::default(),
            bad_probes: AtomicU64::new(0),
            commands_forged: AtomicU64::new(0),
            commands_replayed: AtomicU64::new(0),
            subscriber,
            session_keys,
            server_id,
            engage_tx: Mutex::new(None),
            record: OnceLock::new(),
            slave_subscribed,
        }
    }
}

/// A poisoned lock still holds usable bookkeeping: take it.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
