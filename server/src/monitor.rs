//! The server's monitor: the loop's snapshots become state log lines, the
//! status view on stderr and the status JSON on Zenoh. Before the first
//! handshake it also waits for the stage to park.

use crate::shared::{lock, Shared};
use crate::slave_loop::Snapshot;
use crate::status_view::{format_view, StatusView, ViewInputs};
use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Duration;
use teleop_common::protocol::link::LoopTimingSummary;
use teleop_common::protocol::{HoldCause, PeerState, ServerState, Side, Status};
use teleop_net::handoff::LatestReader;
use teleop_net::pubsub::publish_status;
use teleop_net::rt_loop::LoopHandle;
use tracing::{info, warn};
use zenoh::pubsub::Publisher;

/// Park first: no handshake is answered before the stage rests at the safe
/// position. Returns after 3 s anyway (the handshake then says why it cannot
/// engage, and a refusal for unstable gains is the more useful answer).
pub async fn wait_until_parked(
    sh: &Shared,
    snapshots: &mut LatestReader<Snapshot>,
    handle: &LoopHandle,
) -> anyhow::Result<()> {
    let parking = tokio::time::Instant::now();
    loop {
        if let Some(s) = snapshots.take_new().copied() {
            *lock(&sh.latest) = Some(s);
            if s.ready {
                return Ok(());
            }
        }
        if handle.is_finished() {
            anyhow::bail!("the slave loop ended while parking");
        }
        if parking.elapsed() > Duration::from_secs(3) {
            warn!(
                "the stage has not settled within {:.0} nm of the safe position ({:.2} um) \
                 after 3 s: the slave controller may not be stable with these gains; \
                 no session can engage until it settles",
                crate::slave_loop::SETTLE_TOLERANCE_M * 1e9,
                sh.cfg.slave.safety.hold_position_m * 1e6
            );
            return Ok(());
        }
        tokio::time::sleep(Duration::from_millis(5)).await;
    }
}

/// What the monitor reads and where it writes.
pub struct MonitorIo {
    pub snapshots: LatestReader<Snapshot>,
    pub timing: LatestReader<LoopTimingSummary>,
    pub status_pub: Publisher<'static>,
    pub view: StatusView,
    /// Period of the status view and the status JSON.
    pub every: Duration,
}

/// Snapshots -> logs and status, until dropped (it never ends by itself).
pub async fn monitor(sh: Arc<Shared>, io: MonitorIo) {
    let MonitorIo {
        mut snapshots,
        timing: mut timing_rx,
        status_pub,
        view,
        every,
    } = io;
    let mut last_state: Option<(ServerState, Option<HoldCause>, Option<u64>)> = None;
    let mut next_status = tokio::time::Instant::now();
    let mut timing = LoopTimingSummary::default();
    loop {
        tokio::time::sleep(Duration::from_millis(5)).await;
        if let Some(s) = snapshots.take_new().copied() {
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

/// The status message; `over` replaces the loop's state (Stopped at the end).
pub fn build_status(sh: &Shared, timing: &LoopTimingSummary, over: Option<PeerState>) -> Status {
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
        peer: holder,
        loop_timing: timing.clone(),
        link: sh.subscriber.summary(sh.clock.now_s()),
        certified_delay_s: *lock(&sh.certified_delay_s),
        driver: Some(sh.driver.clone()),
        message: Some(message),
        recording: sh.record.get().and_then(|r| r.status_text()),
        passivity: snap.and_then(|s| s.passivity),
    }
}
