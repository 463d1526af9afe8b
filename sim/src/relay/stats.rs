//! Counters of the relay, per direction, and their JSON form.

use super::{LinkParams, Proto};
use std::net::SocketAddr;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};

/// Resolution and range of the added-delay histogram: 1 us bins up to 5 ms,
/// later releases land in the last bin (the max is kept exactly).
const BIN_S: f64 = 1e-6;
const BINS: usize = 5000;

/// Histogram of "actual release minus scheduled release" [s].
#[derive(Debug, Clone)]
pub struct LatenessHistogram {
    bins: Vec<u64>,
    count: u64,
    max_s: f64,
}

impl Default for LatenessHistogram {
    fn default() -> Self {
        LatenessHistogram {
            bins: vec![0; BINS],
            count: 0,
            max_s: 0.0,
        }
    }
}

impl LatenessHistogram {
    pub fn add(&mut self, late_s: f64) {
        let late_s = late_s.max(0.0);
        let i = ((late_s / BIN_S) as usize).min(BINS - 1);
        self.bins[i] += 1;
        self.count += 1;
        self.max_s = self.max_s.max(late_s);
    }

    /// Upper edge of the bin holding quantile `q` (0..=1) [s]; None if empty.
    pub fn quantile_s(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q * self.count as f64).ceil() as u64).clamp(1, self.count);
        let mut seen = 0;
        for (i, &n) in self.bins.iter().enumerate() {
            seen += n;
            if seen >= rank {
                if i == BINS - 1 {
                    return Some(self.max_s);
                }
                return Some(((i + 1) as f64 * BIN_S).min(self.max_s));
            }
        }
        Some(self.max_s)
    }
}

/// Counters of one direction, shared by every queue of that direction.
#[derive(Debug, Default)]
pub struct DirCounters {
    /// Datagrams or chunks received (TCP: the end of stream counts as one
    /// item of 0 bytes, so `forwarded` shows it was delivered).
    pub items: AtomicU64,
    pub bytes: AtomicU64,
    /// Sent on (after their hold).
    pub forwarded: AtomicU64,
    pub forwarded_bytes: AtomicU64,
    /// Dropped by the loss draw (UDP).
    pub dropped_loss: AtomicU64,
    /// Dropped because the queue held `max_queue_bytes` (UDP).
    pub dropped_overflow: AtomicU64,
    /// Send failures (the item is lost; TCP: the connection is closed).
    pub send_errors: AtomicU64,
    /// Held for a positive time before release.
    pub delayed: AtomicU64,
    /// Held longer than delay + jitter so as not to overtake the previous item.
    pub order_held: AtomicU64,
    pub queue_depth: AtomicU64,
    pub max_queue_depth: AtomicU64,
    pub lateness: Mutex<LatenessHistogram>,
}

impl DirCounters {
    pub(crate) fn queued(&self, depth: usize) {
        self.queue_depth.fetch_add(1, Ordering::Relaxed);
        self.max_queue_depth
            .fetch_max(depth as u64, Ordering::Relaxed);
    }

    pub(crate) fn released(&self, bytes: usize, late_s: f64) {
        self.queue_depth.fetch_sub(1, Ordering::Relaxed);
        self.forwarded.fetch_add(1, Ordering::Relaxed);
        self.forwarded_bytes
            .fetch_add(bytes as u64, Ordering::Relaxed);
        if let Ok(mut h) = self.lateness.lock() {
            h.add(late_s);
        }
    }

    pub fn snapshot(&self) -> DirStatsSnapshot {
        let l = |a: &AtomicU64| a.load(Ordering::Relaxed);
        let h = self.lateness.lock().map(|h| h.clone()).unwrap_or_default();
        DirStatsSnapshot {
            items: l(&self.items),
            bytes: l(&self.bytes),
            forwarded: l(&self.forwarded),
            forwarded_bytes: l(&self.forwarded_bytes),
            dropped_loss: l(&self.dropped_loss),
            dropped_overflow: l(&self.dropped_overflow),
            send_errors: l(&self.send_errors),
            delayed: l(&self.delayed),
            order_held: l(&self.order_held),
            queue_depth: l(&self.queue_depth),
            max_queue_depth: l(&self.max_queue_depth),
            added_delay_p50_s: h.quantile_s(0.5),
            added_delay_p99_s: h.quantile_s(0.99),
            added_delay_max_s: (h.count > 0).then_some(h.max_s),
        }
    }
}

/// One direction's counters at one instant.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DirStatsSnapshot {
    pub items: u64,
    pub bytes: u64,
    pub forwarded: u64,
    pub forwarded_bytes: u64,
    pub dropped_loss: u64,
    pub dropped_overflow: u64,
    pub send_errors: u64,
    pub delayed: u64,
    pub order_held: u64,
    pub queue_depth: u64,
    pub max_queue_depth: u64,
    /// Measured inside the relay: time the send returned minus the scheduled
    /// release (arrival + delay + jitter, or the previous release when order
    /// holds it) [s], 1 us resolution. None before the first release.
    pub added_delay_p50_s: Option<f64>,
    pub added_delay_p99_s: Option<f64>,
    pub added_delay_max_s: Option<f64>,
}

/// Counters of the whole relay.
#[derive(Debug, Default)]
pub struct RelayCounters {
    pub c2s: Arc<DirCounters>,
    pub s2c: Arc<DirCounters>,
    /// UDP: client addresses seen; TCP: connections accepted.
    pub sessions_opened: AtomicU64,
    pub sessions_active: AtomicU64,
    /// TCP: connections to the target that failed (the client is closed).
    pub connect_failures: AtomicU64,
}

/// Everything the relay reports (the `--json` output of `teleop-sim link`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RelayStats {
    pub proto: Proto,
    pub listen: SocketAddr,
    pub target: SocketAddr,
    pub elapsed_s: f64,
    /// Settings in force at the snapshot.
    pub params: LinkParams,
    /// Listen side -> target (delay t1).
    pub c2s: DirStatsSnapshot,
    /// Target -> listen side (delay t2).
    pub s2c: DirStatsSnapshot,
    pub sessions_opened: u64,
    pub sessions_active: u64,
    pub connect_failures: u64,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quantiles_of_a_known_sample() {
        let mut h = LatenessHistogram::default();
        assert_eq!(h.quantile_s(0.5), None);
        // 1..=100 us, each once (in the middle of its bin).
        for k in 1..=100 {
            h.add((k as f64 - 0.5) * 1e-6);
        }
        let p50 = h.quantile_s(0.5).unwrap();
        assert!((p50 - 50e-6).abs() < 1e-9, "{p50}");
        let p99 = h.quantile_s(0.99).unwrap();
        assert!((p99 - 99e-6).abs() < 1e-9, "{p99}");
        h.add(0.02);
        assert_eq!(h.quantile_s(1.0), Some(0.02));
    }
}
