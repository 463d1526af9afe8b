//! The client's side of the Zenoh network before a handshake: the session
//! and everything the server must see of it (liveliness token, probe
//! queryable) or the session needs (slave-state subscriber, master-state
//! publisher, status publisher).
//!
//! Joined anew when the server does not see a declaration (`Refusal::
//! NotSeen`): Zenoh resends nothing on a lossy transport (UDP), and it
//! declares a key expression to a peer once per transport, so a lost
//! declaration stays lost for every later declaration on that key (seen:
//! "Unknown wire expr" at the server, three re-declarations in vain). A
//! new Zenoh session is a new transport, whose declarations all go anew.

use crate::handshake::Presence;
use anyhow::anyhow;
use std::sync::Arc;
use teleop_common::config::Config;
use teleop_common::protocol::{Keys, SlaveState};
use teleop_net::handoff::{LatestReader, QueueReader};
use teleop_net::pubsub::{
    declare_state_subscriber, declare_status_publisher, PublishCounters, Received, StatePublisher,
    StateSubscriber,
};
use teleop_net::session_keys::SessionKeys;
use teleop_net::{open_session, MonotonicClock, ZenohArgs};
use tracing::info;

/// Times the client joins anew on [`teleop_common::protocol::Refusal::NotSeen`]
/// before the refusal stands.
pub const REJOIN_ROUNDS: usize = 3;

/// One Zenoh session of the client and its declarations.
pub struct Joined {
    pub session: zenoh::Session,
    pub presence: Presence,
    pub subscriber: StateSubscriber<SlaveState>,
    pub slave_rx: LatestReader<Received<SlaveState>>,
    /// Every slave state, for the playout (eq. 13.16), if it runs.
    pub slave_all: Option<QueueReader<Received<SlaveState>>>,
    pub publisher: StatePublisher,
    pub sent: Arc<PublishCounters>,
    pub status_pub: zenoh::pubsub::Publisher<'static>,
}

/// Open a session and declare what the client declares before it looks
/// for the server; `session_keys` are the client's, kept across joins.
pub async fn join(
    zargs: &ZenohArgs,
    keys: &Keys,
    client_id: &str,
    cfg: &Config,
    clock: MonotonicClock,
    session_keys: &Arc<SessionKeys>,
) -> anyhow::Result<Joined> {
    let alive_key = keys
        .alive_client(client_id)
        .map_err(|e| anyhow!("--client-id: {e}"))?;
    let probe_key = keys
        .probe_client(client_id)
        .map_err(|e| anyhow!("--client-id: {e}"))?;
    let session = open_session(zargs).await?;
    info!(
        "zenoh session open ({}), rig {}, client {client_id}",
        teleop_net::zenoh_opts::describe(zargs),
        keys.rig(),
    );
    let presence = Presence::declare(&session, &alive_key, &probe_key).await?;
    let (subscriber, slave_rx) = declare_state_subscriber::<SlaveState, _>(
        &session,
        &keys.slave_state,
        clock,
        session_keys.clone(),
    )
    .await?;
    let slave_all = (cfg.passivity.playout_s > 0.0)
        .then(|| subscriber.tap(teleop_net::pubsub::PLAYOUT_TAP_DEPTH));
    let publisher =
        StatePublisher::declare(&session, &keys.master_state, session_keys.clone()).await?;
    let sent = publisher.counters();
    let status_pub = declare_status_publisher(&session, &keys.status_client).await?;
    Ok(Joined {
        session,
        presence,
        subscriber,
        slave_rx,
        slave_all,
        publisher,
        sent,
        status_pub,
    })
}

impl Joined {
    /// Undeclare everything and close the session (a refused or failed
    /// round, or the end).
    pub async fn leave(mut self) {
        self.presence.end();
        drop(self.subscriber);
        drop(self.publisher);
        drop(self.status_pub);
        if let Err(e) = self.session.close().await {
            tracing::warn!("closing the zenoh session: {e}");
        }
    }
}
