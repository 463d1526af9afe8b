//! Statistics of one incoming state stream: sequence, round trip from the
//! header echo, one-way variation and wall-clock delay, message rate, age.

use super::super::validate::{finite, optional, Validate, ValidationError};
use super::header::Header;
use super::percentiles::LogHistogram;
use super::seq::{SeqFilter, SeqVerdict};
use serde::{Deserialize, Serialize};

/// Messages per second, over consecutive windows of `window_s`.
#[derive(Debug, Clone)]
pub struct RateEstimator {
    window_s: f64,
    start_s: Option<f64>,
    count: u64,
    rate_hz: Option<f64>,
}

impl RateEstimator {
    pub fn new(window_s: f64) -> Self {
        Self {
            window_s,
            start_s: None,
            count: 0,
            rate_hz: None,
        }
    }

    /// One event at `now_s`.
    pub fn record(&mut self, now_s: f64) {
        self.poll(now_s);
        if self.start_s.is_none() {
            self.start_s = Some(now_s);
        }
        self.count += 1;
    }

    /// Close the window if it has elapsed (also without events, so a dead
    /// stream reads 0 Hz rather than its last rate).
    pub fn poll(&mut self, now_s: f64) {
        if let Some(start) = self.start_s {
            let elapsed = now_s - start;
            if elapsed >= self.window_s {
                self.rate_hz = Some(self.count as f64 / elapsed);
                self.start_s = Some(now_s);
                self.count = 0;
            }
        }
    }

    /// Rate over the last complete window [Hz].
    pub fn rate_hz(&self) -> Option<f64> {
        self.rate_hz
    }
}

/// The minimum of a value over a sliding window of [`SlidingMin::BLOCKS`]
/// blocks of `block_s` (the current block and the three before it): a
/// minimum that forgets, so that a slowly drifting value (a clock offset)
/// is followed, not held at its oldest.
#[derive(Debug, Clone)]
pub struct SlidingMin {
    block_s: f64,
    block_start_s: Option<f64>,
    block_min: [f64; Self::BLOCKS],
    current: usize,
}

impl SlidingMin {
    pub const BLOCKS: usize = 4;

    pub fn new(block_s: f64) -> Self {
        Self {
            block_s,
            block_start_s: None,
            block_min: [f64::INFINITY; Self::BLOCKS],
            current: 0,
        }
    }

    /// Record `value` at `at_s`; a non-finite value is ignored.
    pub fn record(&mut self, at_s: f64, value: f64) {
        if !value.is_finite() {
            return;
        }
        match self.block_start_s {
            None => self.block_start_s = Some(at_s),
            Some(start) if at_s - start >= self.block_s => {
                self.current = (self.current + 1) % Self::BLOCKS;
                self.block_min[self.current] = f64::INFINITY;
                self.block_start_s = Some(at_s);
            }
            Some(_) => {}
        }
        let slot = &mut self.block_min[self.current];
        *slot = slot.min(value);
    }

    /// The minimum over the window; +inf before any value.
    pub fn min(&self) -> f64 {
        self.block_min.iter().copied().fold(f64::INFINITY, f64::min)
    }
}

/// One-way delay above its recent minimum, for one direction.
///
/// `d = received_at - peer_sent_at` is clock offset + one-way delay. The
/// offset is unknown but nearly constant, so `d - min(d over the recent
/// window)` is the one-way delay above its recent minimum. Clock drift
/// between the sites (tens of ppm for crystals) biases it by up to
/// drift x window, which is why the minimum is taken over a short sliding
/// window ([`SlidingMin`]), not since the start.
#[derive(Debug, Clone)]
pub struct OneWayJitter {
    min: SlidingMin,
    excess: LogHistogram,
    last_excess_s: Option<f64>,
}

impl OneWayJitter {
    pub const BLOCKS: usize = SlidingMin::BLOCKS;

    pub fn new(block_s: f64) -> Self {
        Self {
            min: SlidingMin::new(block_s),
            excess: LogHistogram::for_times(),
            last_excess_s: None,
        }
    }

    pub fn record(&mut self, peer_sent_at_s: f64, received_at_s: f64) {
        let d = received_at_s - peer_sent_at_s;
        if !d.is_finite() {
            return;
        }
        self.min.record(received_at_s, d);
        let excess = d - self.min.min();
        self.excess.record(excess);
        self.last_excess_s = Some(excess);
    }

    pub fn histogram(&self) -> &LogHistogram {
        &self.excess
    }
    pub fn last_excess_s(&self) -> Option<f64> {
        self.last_excess_s
    }
    pub fn reset_histogram(&mut self) {
        self.excess.reset();
    }
}

/// Everything known about one incoming state stream. Feed it every
/// authenticated, decoded message ([`LinkStats::on_message`]) and count
/// every other payload by cause: [`LinkStats::on_rejected`] (does not
/// decode), [`LinkStats::on_forged`] (tag does not check), and
/// [`LinkStats::on_foreign`] (another session's). Only the first enter the
/// round-trip and rate statistics. Every counter saturates.
#[derive(Debug, Clone)]
pub struct LinkStats {
    pub seq: SeqFilter,
    /// Payloads that failed decoding or validation (oversize ones too).
    pub rejected: u64,
    /// Authentic messages of another (the previous) session.
    pub foreign: u64,
    /// Payloads whose tag is not this session's (or that came when no
    /// session was keyed): forgeries, bit flips, strangers.
    pub forged: u64,
    /// Every payload that arrived, valid or not.
    pub received: u64,
    rtt: LogHistogram,
    rtt_last_s: Option<f64>,
    one_way: OneWayJitter,
    /// Wall-clock one-way delay, `received_unix - sent_at_unix_s` [s].
    one_way_wall: LogHistogram,
    one_way_wall_last_s: Option<f64>,
    /// UNIX time minus the receiver's clock [s]; `None`: no wall clock.
    unix_offset_s: Option<f64>,
    rate: RateEstimator,
    last_accepted_at_s: Option<f64>,
}

impl Default for LinkStats {
    fn default() -> Self {
        Self::new()
    }
}

impl LinkStats {
    pub fn new() -> Self {
        Self {
            seq: SeqFilter::new(),
            rejected: 0,
            foreign: 0,
            forged: 0,
            received: 0,
            rtt: LogHistogram::for_times(),
            rtt_last_s: None,
            one_way: OneWayJitter::new(0.5),
            // 1000 per decade (0.12 %): the one-way figures are compared
            // with configured delays to 5 %, and both directions must not
            // land in one bucket.
            one_way_wall: LogHistogram::new(1e-6, 7, 1000),
            one_way_wall_last_s: None,
            unix_offset_s: None,
            rate: RateEstimator::new(1.0),
            last_accepted_at_s: None,
        }
    }

    /// Measure wall-clock one-way delays: `unix_offset_s` is UNIX time minus
    /// the clock that stamps arrivals (`Clock::unix_offset_s`).
    pub fn set_unix_offset(&mut self, unix_offset_s: Option<f64>) {
        self.unix_offset_s = unix_offset_s;
    }

    /// A decoded message of the current session arrived at `received_at_s`
    /// (own clock). Returns whether to use it.
    pub fn on_message(&mut self, header: &Header, received_at_s: f64) -> SeqVerdict {
        self.received = self.received.saturating_add(1);
        let verdict = self
            .seq
            .check_sent(header.seq, header.sent_at_s, received_at_s);
        if verdict.accepted() {
            if let Some(rtt) = header.rtt_s(received_at_s) {
                self.rtt.record(rtt);
                self.rtt_last_s = Some(rtt);
            }
            self.one_way.record(header.sent_at_s, received_at_s);
            if let (Some(sent), Some(offset)) = (header.sent_at_unix_s, self.unix_offset_s) {
                // Negative values (clocks apart) count as underflow in the
                // histogram and stay visible in the last value.
                let d = received_at_s + offset - sent;
                self.one_way_wall.record(d);
                self.one_way_wall_last_s = Some(d);
            }
            self.rate.record(received_at_s);
            self.last_accepted_at_s = Some(received_at_s);
        }
        verdict
    }

    /// A payload that did not decode or validate.
    pub fn on_rejected(&mut self) {
        self.received = self.received.saturating_add(1);
        self.rejected = self.rejected.saturating_add(1);
    }

    /// An authentic message of another session.
    pub fn on_foreign(&mut self) {
        self.received = self.received.saturating_add(1);
        self.foreign = self.foreign.saturating_add(1);
    }

    /// A payload whose tag does not check under the session's key.
    pub fn on_forged(&mut self) {
        self.received = self.received.saturating_add(1);
        self.forged = self.forged.saturating_add(1);
    }

    /// New session at `now_s`, its peer sending at most `max_rate_hz`: the
    /// sequence restarts; counters and histograms are kept.
    pub fn new_session(&mut self, now_s: f64, max_rate_hz: f64) {
        self.seq.reset(now_s, max_rate_hz);
    }

    /// Start a new reporting interval for the percentiles (counters go on).
    pub fn reset_interval(&mut self) {
        self.rtt.reset();
        self.one_way.reset_histogram();
        self.one_way_wall.reset();
    }

    pub fn rtt_histogram(&self) -> &LogHistogram {
        &self.rtt
    }
    pub fn rtt_last_s(&self) -> Option<f64> {
        self.rtt_last_s
    }
    pub fn last_accepted_at_s(&self) -> Option<f64> {
        self.last_accepted_at_s
    }

    pub fn summary(&mut self, now_s: f64) -> LinkSummary {
        self.rate.poll(now_s);
        let rtt_p50_s = self.rtt.quantile(0.5);
        LinkSummary {
            received: self.received,
            accepted: self.seq.accepted,
            lost: self.seq.lost,
            late: self.seq.late,
            duplicate: self.seq.duplicate,
            stale: self.seq.stale,
            too_far_ahead: self.seq.too_far_ahead,
            rejected: self.rejected,
            foreign: self.foreign,
            forged: self.forged,
            rtt_last_s: self.rtt_last_s,
            rtt_p50_s,
            rtt_p99_s: self.rtt.quantile(0.99),
            rtt_max_s: self.rtt.max(),
            one_way_estimate_s: rtt_p50_s.map(|r| 0.5 * r),
            one_way_last_s: self.one_way_wall_last_s,
            one_way_p50_s: self.one_way_wall.quantile(0.5),
            one_way_p99_s: self.one_way_wall.quantile(0.99),
            one_way_excess_p99_s: self.one_way.histogram().quantile(0.99),
            rate_hz: self.rate.rate_hz(),
            age_s: self.last_accepted_at_s.map(|t| (now_s - t).max(0.0)),
        }
    }
}

/// Snapshot of [`LinkStats`] for the status message (JSON-friendly: no NaN).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LinkSummary {
    pub received: u64,
    pub accepted: u64,
    pub lost: u64,
    pub late: u64,
    pub duplicate: u64,
    pub stale: u64,
    /// Sequence numbers further ahead than the peer can have counted.
    #[serde(default)]
    pub too_far_ahead: u64,
    pub rejected: u64,
    pub foreign: u64,
    /// Payloads whose tag does not check (see [`LinkStats::forged`]).
    #[serde(default)]
    pub forged: u64,
    /// Last round trip T1 + T2 [s].
    pub rtt_last_s: Option<f64>,
    pub rtt_p50_s: Option<f64>,
    pub rtt_p99_s: Option<f64>,
    pub rtt_max_s: Option<f64>,
    /// rtt_p50 / 2: only an estimate; T1 and T2 cannot be separated (module doc).
    pub one_way_estimate_s: Option<f64>,
    /// This direction's one-way delay from wall-clock stamps [s]: last,
    /// median, p99. Exact when both sites share a clock (one host) or are
    /// synchronised (PTP ~1 us, NTP ~1 ms); `None` without stamps.
    pub one_way_last_s: Option<f64>,
    pub one_way_p50_s: Option<f64>,
    pub one_way_p99_s: Option<f64>,
    /// p99 of this direction's one-way delay above its recent minimum [s].
    pub one_way_excess_p99_s: Option<f64>,
    /// Accepted messages per second.
    pub rate_hz: Option<f64>,
    /// Time since the last accepted message [s].
    pub age_s: Option<f64>,
}

impl Validate for LinkSummary {
    fn validate(&self) -> Result<(), ValidationError> {
        optional("rtt_last_s", self.rtt_last_s, finite)?;
        optional("rtt_p50_s", self.rtt_p50_s, finite)?;
        optional("rtt_p99_s", self.rtt_p99_s, finite)?;
        optional("rtt_max_s", self.rtt_max_s, finite)?;
        optional("one_way_estimate_s", self.one_way_estimate_s, finite)?;
        optional("one_way_last_s", self.one_way_last_s, finite)?;
        optional("one_way_p50_s", self.one_way_p50_s, finite)?;
        optional("one_way_p99_s", self.one_way_p99_s, finite)?;
        optional("one_way_excess_p99_s", self.one_way_excess_p99_s, finite)?;
        optional("rate_hz", self.rate_hz, finite)?;
        optional("age_s", self.age_s, finite)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn link_stats_track_rtt_loss_rate_and_age() {
        let mut stats = LinkStats::new();
        let mut t = 0.0;
        for seq in 0..2000u64 {
            if seq % 100 == 50 {
                continue; // lost
            }
            t = seq as f64 * 1e-3;
            let h = Header {
                seq,
                sent_at_s: t - 2e-3 + 500.0, // peer clock, 2 ms one way
                sent_at_unix_s: None,
                echo_peer_sent_at_s: Some(t - 5e-3),
                echo_hold_s: 1e-3, // rtt = 4 ms
            };
            assert!(stats.on_message(&h, t).accepted());
        }
        stats.on_rejected();
        let s = stats.summary(t + 1e-3);
        assert_eq!(s.lost, 20);
        assert_eq!(s.accepted, 1980);
        assert_eq!(s.rejected, 1);
        assert_eq!(s.received, 1981);
        let p50 = s.rtt_p50_s.unwrap();
        assert!((p50 / 4e-3 - 1.0).abs() < 0.012, "{p50}");
        assert!((s.one_way_estimate_s.unwrap() / 2e-3 - 1.0).abs() < 0.012);
        // Constant one-way delay: no excess.
        assert!(s.one_way_excess_p99_s.unwrap() < 1e-9);
        let rate = s.rate_hz.unwrap();
        assert!((rate - 990.0).abs() < 15.0, "{rate}");
        assert!((s.age_s.unwrap() - 1e-3).abs() < 1e-9);
        assert!(s.validate().is_ok());
    }

    #[test]
    fn one_way_jitter_sees_a_delay_step_in_one_direction() {
        let mut j = OneWayJitter::new(0.5);
        let offset = -37.0;
        for k in 0..1000 {
            let sent = k as f64 * 1e-3;
            let delay = if k % 10 == 0 { 3e-3 } else { 1e-3 };
            j.record(sent + offset, sent + delay);
        }
        let h = j.histogram();
        // 10% of the samples are 2 ms above the minimum one-way delay.
        let p95 = h.quantile(0.95).unwrap();
        assert!((p95 / 2e-3 - 1.0).abs() < 0.012, "{p95}");
        assert!(h.quantile(0.5).unwrap() < 1e-9);
    }

    /// A 1 kHz sender whose sending stalls while its loop goes on (seen
    /// on a loaded 2-core machine: the client's pump or Zenoh's transmit
    /// thread descheduled for 100-200 ms): the states written first wait
    /// in its queue, the later ones are dropped (the pump's full queue,
    /// Zenoh's congestion drop), and on waking it sends the waiting ones,
    /// late, then the newest at once. What follows is the real master's
    /// stream after a gap, and must be taken at once: the newest arrived
    /// late, so the time since it arrived says nothing of how far the
    /// sender has counted; its own clock, in the tagged header, does.
    #[test]
    fn states_after_the_senders_own_stall_are_taken_at_once() {
        let header = |seq: u64| Header {
            seq,
            sent_at_s: 100.0 + seq as f64 * 1e-3, // stamped when counted
            sent_at_unix_s: None,
            echo_peer_sent_at_s: None,
            echo_hold_s: 0.0,
        };
        let mut stats = LinkStats::new();
        stats.new_session(0.0, 2.0 * 1000.0);
        for seq in 0..100u64 {
            let t = seq as f64 * 1e-3 + 2e-4;
            assert!(stats.on_message(&header(seq), t).accepted());
        }
        // Stalled from 0.1 s to 0.3 s: 100..164 waited, 164..300 dropped.
        let wake = 0.3;
        for seq in 100..164u64 {
            assert!(stats.on_message(&header(seq), wake).accepted());
        }
        for seq in 300..320u64 {
            let t = wake + (seq - 300) as f64 * 1e-5;
            let v = stats.on_message(&header(seq), t);
            assert!(v.accepted(), "{seq}: {v:?}");
        }
        let s = stats.summary(wake + 1e-3);
        assert_eq!((s.too_far_ahead, s.lost, s.accepted), (0, 136, 184));
        // A sender that claims to have counted far more than its clock
        // moved, or whose clock leaps too, is still refused.
        let mut far = header(320 + 1_000_000);
        assert_eq!(stats.on_message(&far, wake + 2e-3), SeqVerdict::TooFarAhead);
        far.sent_at_s += 1e6;
        assert_eq!(stats.on_message(&far, wake + 2e-3), SeqVerdict::TooFarAhead);
        let mut max = header(u64::MAX);
        max.sent_at_s = 1e15;
        assert_eq!(stats.on_message(&max, wake + 2e-3), SeqVerdict::TooFarAhead);
        assert!(stats.on_message(&header(320), wake + 3e-3).accepted());
    }

    #[test]
    fn rate_estimator_falls_to_zero_when_the_stream_stops() {
        let mut r = RateEstimator::new(1.0);
        for k in 0..=3000 {
            r.record(k as f64 * 1e-3);
        }
        assert!((r.rate_hz().unwrap() - 1000.0).abs() < 2.0);
        r.poll(3.0 + 2.0);
        r.poll(3.0 + 3.5);
        assert_eq!(r.rate_hz(), Some(0.0));
    }
}
