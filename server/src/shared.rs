//! The state the server's tasks share: who holds the rig, which clients are
//! alive, the loop's latest snapshot, the handshake bookkeeping. The loop
//! thread never touches it (it talks through handoffs and atomics only).

use crate::cli::Args;
use crate::slave_loop::{LoopFlags, Snapshot};
use std::collections::HashSet;
use std::sync::atomic::AtomicU64;
use std::sync::{Arc, Mutex, MutexGuard};
use teleop_common::config::Config;
use teleop_common::protocol::{Keys, MasterState};
use teleop_common::report::{HandshakeCounts, SessionRecord};
use teleop_net::pubsub::StateSubscriber;
use teleop_net::MonotonicClock;

/// Who holds the rig, shared by the handshake task and the liveliness callback.
#[derive(Debug, Default)]
pub struct Holder {
    pub client_id: Option<String>,
    pub token: Option<u64>,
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
    pub subscriber: StateSubscriber<MasterState>,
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
    ) -> Self {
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
            subscriber,
        }
    }
}

/// A poisoned lock still holds usable bookkeeping: take it.
pub fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}
