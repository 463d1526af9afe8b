//! Link bookkeeping, pure and allocation-free per sample: sequence filtering,
//! round-trip statistics from the header echo, message rates, loop timing.
//! Time is always passed in.
//!
//! What can be measured without synchronised clocks: only the round trip
//! T1 + T2 (header echo, [`crate::protocol::messages::Header::rtt_s`]). A
//! client -> relay -> server path with T1 != T2 cannot be split: shifting
//! delay from one direction to the other changes no observable timestamp
//! difference, because every one-way difference contains the unknown clock
//! offset. `rtt / 2` is therefore only an estimate of either one-way delay.
//! Two things are observable per direction, and both are kept here: the
//! *variation* of the one-way delay (receive time minus peer send time is
//! offset + delay; its excess over a recent minimum is the delay above its
//! recent minimum, up to clock drift over the window, see [`OneWayJitter`]),
//! and loss. The stability condition of DESIGN §5 depends only on T1 + T2,
//! so the round trip is exactly the quantity the certificate needs.

use super::messages::Header;
use super::validate::{finite, optional, Validate, ValidationError};
use serde::{Deserialize, Serialize};

// ---------------------------------------------------------------------------
// Sequence numbers

/// What [`SeqFilter::check`] decided about one sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Newer than anything before; `gap` messages were skipped (counted lost).
    Accept { gap: u64 },
    /// Older than the newest, never seen: it arrived out of order. Dropped
    /// (a latest-value stream never goes back), no longer counted as lost.
    Late,
    /// Seen before. Dropped.
    Duplicate,
    /// Too old to tell (more than [`SeqFilter::WINDOW`] behind). Dropped.
    Stale,
}

impl SeqVerdict {
    pub fn accepted(self) -> bool {
        matches!(self, SeqVerdict::Accept { .. })
    }
}

/// Keeps only messages newer than the newest accepted one, and counts the
/// rest. Remembers the last [`SeqFilter::WINDOW`] sequence numbers in a
/// bitmap to tell late arrivals from duplicates. Call [`SeqFilter::reset`]
/// when a new session starts (sequence numbers restart at 0).
#[derive(Debug, Clone, Default)]
pub struct SeqFilter {
    newest: Option<u64>,
    /// Bit i set: `newest - i` was received.
    seen: u64,
    pub accepted: u64,
    pub lost: u64,
    pub late: u64,
    pub duplicate: u64,
    pub stale: u64,
}

impl SeqFilter {
    pub const WINDOW: u64 = 64;

    pub fn new() -> Self {
        Self::default()
    }

    /// Forget the stream (new session); counters are kept.
    pub fn reset(&mut self) {
        self.newest = None;
        self.seen = 0;
    }

    pub fn newest(&self) -> Option<u64> {
        self.newest
    }

    pub fn check(&mut self, seq: u64) -> SeqVerdict {
        let Some(newest) = self.newest else {
            self.newest = Some(seq);
            self.seen = 1;
            self.accepted += 1;
            return SeqVerdict::Accept { gap: 0 };
        };
        if seq > newest {
            let ahead = seq - newest;
            self.seen = if ahead >= Self::WINDOW {
                1
            } else {
                (self.seen << ahead) | 1
            };
            self.newest = Some(seq);
            self.accepted += 1;
            self.lost += ahead - 1;
            return SeqVerdict::Accept { gap: ahead - 1 };
        }
        let behind = newest - seq;
        if behind >= Self::WINDOW {
            self.stale += 1;
            return SeqVerdict::Stale;
        }
        let bit = 1u64 << behind;
        if self.seen & bit != 0 {
            self.duplicate += 1;
            SeqVerdict::Duplicate
        } else {
            self.seen |= bit;
            self.late += 1;
            self.lost = self.lost.saturating_sub(1);
            SeqVerdict::Late
        }
    }
}

// ---------------------------------------------------------------------------
// Histograms and windows

/// Log-spaced histogram of positive values (times in seconds, say) with a
/// fixed number of buckets, allocated once: `record` never allocates.
/// Percentiles are exact to the bucket width: relative error at most
/// [`LogHistogram::relative_error`] = 10^(1/(2 * buckets_per_decade)) - 1
/// (0.58 % at 200 per decade), and never outside the observed min..max.
#[derive(Debug, Clone)]
pub struct LogHistogram {
    lowest: f64,
    buckets_per_decade: f64,
    counts: Box<[u64]>,
    /// Values below `lowest` (and zeros).
    underflow: u64,
    /// Values at or above the top edge.
    overflow: u64,
    count: u64,
    sum: f64,
    min: f64,
    max: f64,
}

impl LogHistogram {
    /// Buckets from `lowest` to `lowest * 10^decades`.
    pub fn new(lowest: f64, decades: u32, buckets_per_decade: u32) -> Self {
        let n = (decades * buckets_per_decade).max(1) as usize;
        Self {
            lowest,
            buckets_per_decade: buckets_per_decade as f64,
            counts: vec![0; n].into_boxed_slice(),
            underflow: 0,
            overflow: 0,
            count: 0,
            sum: 0.0,
            min: f64::INFINITY,
            max: f64::NEG_INFINITY,
        }
    }

    /// 1 us .. 10 s at 200 buckets per decade (11 KiB): loop periods and
    /// link delays, to 0.6 %.
    pub fn for_times() -> Self {
        Self::new(1e-6, 7, 200)
    }

    /// Largest relative error of a reported quantile (half a bucket).
    pub fn relative_error(&self) -> f64 {
        10f64.powf(0.5 / self.buckets_per_decade) - 1.0
    }

    /// Record `x`; NaN is ignored, negative values count as underflow.
    pub fn record(&mut self, x: f64) {
        if x.is_nan() {
            return;
        }
        self.count += 1;
        self.sum += x;
        self.min = self.min.min(x);
        self.max = self.max.max(x);
        if x < self.lowest {
            self.underflow += 1;
            return;
        }
        let idx = ((x / self.lowest).log10() * self.buckets_per_decade) as usize;
        match self.counts.get_mut(idx) {
            Some(c) => *c += 1,
            None => self.overflow += 1,
        }
    }

    pub fn count(&self) -> u64 {
        self.count
    }
    pub fn min(&self) -> Option<f64> {
        (self.count > 0).then_some(self.min)
    }
    pub fn max(&self) -> Option<f64> {
        (self.count > 0).then_some(self.max)
    }
    pub fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }

    /// The value at quantile `q` in [0, 1] (nearest rank, ceil(q n)), to the
    /// bucket width; `None` when empty.
    pub fn quantile(&self, q: f64) -> Option<f64> {
        if self.count == 0 {
            return None;
        }
        let rank = ((q.clamp(0.0, 1.0) * self.count as f64).ceil() as u64).max(1);
        let mut seen = self.underflow;
        if seen >= rank {
            return Some(self.min);
        }
        for (i, &c) in self.counts.iter().enumerate() {
            seen += c;
            if seen >= rank {
                // Geometric centre of bucket i.
                let centre = self.lowest * 10f64.powf((i as f64 + 0.5) / self.buckets_per_decade);
                return Some(centre.clamp(self.min, self.max));
            }
        }
        Some(self.max)
    }

    pub fn reset(&mut self) {
        self.counts.iter_mut().for_each(|c| *c = 0);
        self.underflow = 0;
        self.overflow = 0;
        self.count = 0;
        self.sum = 0.0;
        self.min = f64::INFINITY;
        self.max = f64::NEG_INFINITY;
    }
}

/// The last `capacity` samples, with exact percentiles. Storage is allocated
/// once in `new`; `record` is O(1) and never allocates; `quantile` sorts a
/// preallocated scratch copy (O(n log n), for reporting, not per sample).
#[derive(Debug, Clone)]
pub struct SampleWindow {
    ring: Vec<f64>,
    next: usize,
    len: usize,
    scratch: Vec<f64>,
}

impl SampleWindow {
    pub fn new(capacity: usize) -> Self {
        let capacity = capacity.max(1);
        Self {
            ring: vec![0.0; capacity],
            next: 0,
            len: 0,
            scratch: Vec::with_capacity(capacity),
        }
    }

    /// Record `x`; NaN is ignored.
    pub fn record(&mut self, x: f64) {
        if x.is_nan() {
            return;
        }
        self.ring[self.next] = x;
        self.next = (self.next + 1) % self.ring.len();
        self.len = (self.len + 1).min(self.ring.len());
    }

    pub fn len(&self) -> usize {
        self.len
    }
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Nearest-rank quantile (ceil(q n)-th smallest) of the samples held.
    pub fn quantile(&mut self, q: f64) -> Option<f64> {
        if self.len == 0 {
            return None;
        }
        self.scratch.clear();
        self.scratch.extend_from_slice(&self.ring[..self.len]);
        let rank = ((q.clamp(0.0, 1.0) * self.len as f64).ceil() as usize).clamp(1, self.len);
        let (_, v, _) = self
            .scratch
            .select_nth_unstable_by(rank - 1, |a, b| a.total_cmp(b));
        Some(*v)
    }

    pub fn max(&self) -> Option<f64> {
        self.ring[..self.len].iter().copied().reduce(f64::max)
    }

    pub fn clear(&mut self) {
        self.len = 0;
        self.next = 0;
    }
}

// ---------------------------------------------------------------------------
// Rates, echo, one-way variation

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

/// Builds outgoing headers: counts `seq` and echoes the last peer message.
/// Keep one per outgoing stream, on the thread that sends.
#[derive(Debug, Clone, Default)]
pub struct HeaderBuilder {
    next_seq: u64,
    echo_peer_sent_at_s: Option<f64>,
    echo_received_at_s: f64,
    /// UNIX time minus the sender's clock [s] (`Clock::unix_offset_s`).
    unix_offset_s: Option<f64>,
}

impl HeaderBuilder {
    pub fn new() -> Self {
        Self::default()
    }

    /// Stamp `sent_at_unix_s = now_s + unix_offset_s` on every header, for
    /// one-way delay measurement at the receiver; `None` leaves it out.
    pub fn with_unix_offset(mut self, unix_offset_s: Option<f64>) -> Self {
        self.unix_offset_s = unix_offset_s;
        self
    }

    /// A peer message with header `peer` arrived at `received_at_s` (own clock).
    pub fn on_peer_message(&mut self, peer: &Header, received_at_s: f64) {
        self.echo_peer_sent_at_s = Some(peer.sent_at_s);
        self.echo_received_at_s = received_at_s;
    }

    /// Header of the next outgoing message, sent at `now_s` (own clock).
    pub fn next(&mut self, now_s: f64) -> Header {
        let seq = self.next_seq;
        self.next_seq += 1;
        let (echo, hold) = match self.echo_peer_sent_at_s {
            Some(e) => (Some(e), (now_s - self.echo_received_at_s).max(0.0)),
            None => (None, 0.0),
        };
        Header {
            seq,
            sent_at_s: now_s,
            sent_at_unix_s: self.unix_offset_s.map(|o| now_s + o),
            echo_peer_sent_at_s: echo,
            echo_hold_s: hold,
        }
    }

    /// New session: sequence restarts at 0 and the echo is forgotten (the
    /// wall-clock offset is a property of the clock and is kept).
    pub fn reset(&mut self) {
        *self = Self {
            unix_offset_s: self.unix_offset_s,
            ..Self::default()
        };
    }
}

/// One-way delay above its recent minimum, for one direction.
///
/// `d = received_at - peer_sent_at` is clock offset + one-way delay. The
/// offset is unknown but nearly constant, so `d - min(d over the recent
/// window)` is the one-way delay above its recent minimum. Clock drift
/// between the sites (tens of ppm for crystals) biases it by up to
/// drift x window, which is why the minimum is taken over a short sliding
/// window of `BLOCKS` blocks of `block_s`, not since the start.
#[derive(Debug, Clone)]
pub struct OneWayJitter {
    block_s: f64,
    block_start_s: Option<f64>,
    block_min: [f64; Self::BLOCKS],
    current: usize,
    excess: LogHistogram,
    last_excess_s: Option<f64>,
}

impl OneWayJitter {
    pub const BLOCKS: usize = 4;

    pub fn new(block_s: f64) -> Self {
        Self {
            block_s,
            block_start_s: None,
            block_min: [f64::INFINITY; Self::BLOCKS],
            current: 0,
            excess: LogHistogram::for_times(),
            last_excess_s: None,
        }
    }

    pub fn record(&mut self, peer_sent_at_s: f64, received_at_s: f64) {
        let d = received_at_s - peer_sent_at_s;
        if !d.is_finite() {
            return;
        }
        match self.block_start_s {
            None => self.block_start_s = Some(received_at_s),
            Some(start) if received_at_s - start >= self.block_s => {
                self.current = (self.current + 1) % Self::BLOCKS;
                self.block_min[self.current] = f64::INFINITY;
                self.block_start_s = Some(received_at_s);
            }
            Some(_) => {}
        }
        let slot = &mut self.block_min[self.current];
        *slot = slot.min(d);
        let min = self.block_min.iter().copied().fold(f64::INFINITY, f64::min);
        let excess = d - min;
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

// ---------------------------------------------------------------------------
// Link statistics

/// Everything known about one incoming state stream. Feed it every decoded
/// message ([`LinkStats::on_message`]) and every payload that failed to
/// decode ([`LinkStats::on_rejected`]).
#[derive(Debug, Clone)]
pub struct LinkStats {
    pub seq: SeqFilter,
    /// Payloads that failed decoding or validation.
    pub rejected: u64,
    /// Valid messages of another session (wrong session token).
    pub foreign: u64,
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
        self.received += 1;
        let verdict = self.seq.check(header.seq);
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
        self.received += 1;
        self.rejected += 1;
    }

    /// A valid message carrying another session's token.
    pub fn on_foreign(&mut self) {
        self.received += 1;
        self.foreign += 1;
    }

    /// New session: the sequence restarts; counters and histograms are kept.
    pub fn new_session(&mut self) {
        self.seq.reset();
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
            rejected: self.rejected,
            foreign: self.foreign,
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
    pub rejected: u64,
    pub foreign: u64,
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

// ---------------------------------------------------------------------------
// Loop timing

/// Timing of a periodic loop: start-to-start period, work time per tick,
/// wake-up lateness behind the deadline, overruns. Histograms are allocated
/// in `new`; `record_tick` never allocates.
#[derive(Debug, Clone)]
pub struct LoopTiming {
    pub nominal_period_s: f64,
    period: LogHistogram,
    work: LogHistogram,
    lateness: LogHistogram,
    last_start_s: Option<f64>,
    pub ticks: u64,
    /// Ticks whose work ended after the next deadline.
    pub overruns: u64,
    /// Deadlines skipped entirely after overruns.
    pub missed_ticks: u64,
}

impl LoopTiming {
    pub fn new(nominal_period_s: f64) -> Self {
        Self {
            nominal_period_s,
            period: LogHistogram::for_times(),
            work: LogHistogram::for_times(),
            lateness: LogHistogram::for_times(),
            last_start_s: None,
            ticks: 0,
            overruns: 0,
            missed_ticks: 0,
        }
    }

    /// One tick that was due at `deadline_s`, started at `start_s` and
    /// finished its work at `end_s` (same clock, seconds).
    pub fn record_tick(&mut self, deadline_s: f64, start_s: f64, end_s: f64) {
        self.ticks += 1;
        if let Some(prev) = self.last_start_s {
            self.period.record(start_s - prev);
        }
        self.last_start_s = Some(start_s);
        self.work.record(end_s - start_s);
        self.lateness.record((start_s - deadline_s).max(0.0));
    }

    /// The tick's work ran past the next deadline and `missed` later
    /// deadlines were skipped.
    pub fn record_overrun(&mut self, missed: u64) {
        self.overruns += 1;
        self.missed_ticks += missed;
    }

    pub fn period(&self) -> &LogHistogram {
        &self.period
    }
    pub fn work(&self) -> &LogHistogram {
        &self.work
    }
    pub fn lateness(&self) -> &LogHistogram {
        &self.lateness
    }

    /// Start a new reporting interval for the histograms (counters go on).
    pub fn reset_interval(&mut self) {
        self.period.reset();
        self.work.reset();
        self.lateness.reset();
    }

    pub fn summary(&self) -> LoopTimingSummary {
        LoopTimingSummary {
            nominal_period_s: self.nominal_period_s,
            ticks: self.ticks,
            overruns: self.overruns,
            missed_ticks: self.missed_ticks,
            period_p50_s: self.period.quantile(0.5),
            period_p99_s: self.period.quantile(0.99),
            period_p999_s: self.period.quantile(0.999),
            period_max_s: self.period.max(),
            work_p99_s: self.work.quantile(0.99),
            work_max_s: self.work.max(),
            lateness_p99_s: self.lateness.quantile(0.99),
            lateness_max_s: self.lateness.max(),
        }
    }
}

/// Snapshot of [`LoopTiming`] for the status message.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct LoopTimingSummary {
    pub nominal_period_s: f64,
    pub ticks: u64,
    pub overruns: u64,
    pub missed_ticks: u64,
    pub period_p50_s: Option<f64>,
    pub period_p99_s: Option<f64>,
    pub period_p999_s: Option<f64>,
    pub period_max_s: Option<f64>,
    pub work_p99_s: Option<f64>,
    pub work_max_s: Option<f64>,
    pub lateness_p99_s: Option<f64>,
    pub lateness_max_s: Option<f64>,
}

impl Validate for LoopTimingSummary {
    fn validate(&self) -> Result<(), ValidationError> {
        finite("nominal_period_s", self.nominal_period_s)?;
        for (name, v) in [
            ("period_p50_s", self.period_p50_s),
            ("period_p99_s", self.period_p99_s),
            ("period_p999_s", self.period_p999_s),
            ("period_max_s", self.period_max_s),
            ("work_p99_s", self.work_p99_s),
            ("work_max_s", self.work_max_s),
            ("lateness_p99_s", self.lateness_p99_s),
            ("lateness_max_s", self.lateness_max_s),
        ] {
            optional(name, v, finite)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

    #[test]
    fn seq_filter_drops_duplicates_and_stale_and_counts_gaps() {
        let mut f = SeqFilter::new();
        assert_eq!(f.check(10), SeqVerdict::Accept { gap: 0 });
        assert_eq!(f.check(11), SeqVerdict::Accept { gap: 0 });
        assert_eq!(f.check(11), SeqVerdict::Duplicate);
        assert_eq!(f.check(15), SeqVerdict::Accept { gap: 3 });
        assert_eq!(f.lost, 3);
        // 13 was counted lost; it arrives late: dropped, no longer lost.
        assert_eq!(f.check(13), SeqVerdict::Late);
        assert_eq!(f.lost, 2);
        assert_eq!(f.check(13), SeqVerdict::Duplicate);
        assert_eq!(f.check(10), SeqVerdict::Duplicate);
        // Far ahead, then far behind the window.
        assert_eq!(f.check(200), SeqVerdict::Accept { gap: 184 });
        assert_eq!(f.check(200 - SeqFilter::WINDOW), SeqVerdict::Stale);
        assert_eq!(f.check(200 - SeqFilter::WINDOW + 1), SeqVerdict::Late);
        assert_eq!((f.accepted, f.duplicate, f.late, f.stale), (4, 3, 2, 1));
        assert_eq!(f.newest(), Some(200));
        // New session: sequence numbers restart.
        f.reset();
        assert_eq!(f.check(0), SeqVerdict::Accept { gap: 0 });
    }

    #[test]
    fn seq_filter_counts_match_a_shuffled_stream() {
        // Send 0..1000, drop every 7th, duplicate every 11th, swap pairs.
        let mut stream: Vec<u64> = Vec::new();
        for s in 0..1000u64 {
            if s % 7 == 3 {
                continue;
            }
            stream.push(s);
            if s % 11 == 0 {
                stream.push(s);
            }
        }
        for k in (0..stream.len() - 1).step_by(50) {
            stream.swap(k, k + 1);
        }
        let mut f = SeqFilter::new();
        let mut last = None;
        for &s in &stream {
            if f.check(s).accepted() {
                assert!(last.is_none_or(|l| s > l), "accepted {s} after {last:?}");
                last = Some(s);
            }
        }
        let dropped = (0..1000u64).filter(|s| s % 7 == 3).count() as u64;
        assert_eq!(f.lost, dropped);
        assert_eq!(f.accepted + f.late + f.lost, 1000);
        assert_eq!(
            f.duplicate,
            (0..1000u64).filter(|s| s % 11 == 0 && s % 7 != 3).count() as u64
        );
    }

    fn reference_quantile(sorted: &[f64], q: f64) -> f64 {
        let rank = ((q * sorted.len() as f64).ceil() as usize).clamp(1, sorted.len());
        sorted[rank - 1]
    }

    #[test]
    fn histogram_percentiles_match_sorted_reference_within_bucket_width() {
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let mut h = LogHistogram::for_times();
        let mut xs = Vec::new();
        for _ in 0..50_000 {
            // Heavy-tailed, like loop periods: mostly ~100 us, some ms spikes.
            let base = 100e-6 * (1.0 + 0.05 * rng.random::<f64>());
            let x = if rng.random::<f64>() < 0.01 {
                base * (1.0 + 50.0 * rng.random::<f64>())
            } else {
                base
            };
            h.record(x);
            xs.push(x);
        }
        xs.sort_by(f64::total_cmp);
        let tol = h.relative_error() + 1e-12;
        assert!(tol < 0.006);
        for q in [0.0, 0.1, 0.5, 0.9, 0.99, 0.999, 1.0] {
            let want = reference_quantile(&xs, q);
            let got = h.quantile(q).unwrap();
            assert!(
                ((got - want) / want).abs() <= tol,
                "q={q}: histogram {got}, reference {want}"
            );
        }
        assert_eq!(h.max(), Some(*xs.last().unwrap()));
        assert_eq!(h.min(), Some(xs[0]));
        assert_eq!(h.count(), 50_000);
        h.reset();
        assert_eq!(h.quantile(0.5), None);
    }

    #[test]
    fn histogram_handles_out_of_range_values() {
        let mut h = LogHistogram::new(1e-3, 2, 10); // 1 ms .. 100 ms
        h.record(0.0);
        h.record(5e-3);
        h.record(10.0);
        h.record(f64::NAN);
        assert_eq!(h.count(), 3);
        assert_eq!(h.quantile(0.0), Some(0.0));
        assert_eq!(h.quantile(1.0), Some(10.0));
        let mid = h.quantile(0.5).unwrap();
        assert!((mid / 5e-3 - 1.0).abs() < 0.13, "{mid}");
    }

    #[test]
    fn p99_of_100_round_trips_ignores_one_stall_but_not_two() {
        // The handshake's certificate uses the p99 of its probes: one
        // scheduling stall among 100 must not become the certified delay,
        // a link slow twice in 100 must.
        let mut w = SampleWindow::new(100);
        (0..99).for_each(|_| w.record(0.5e-3));
        w.record(10e-3);
        assert_eq!(w.quantile(0.99), Some(0.5e-3));
        let mut w2 = SampleWindow::new(100);
        (0..98).for_each(|_| w2.record(0.5e-3));
        w2.record(10e-3);
        w2.record(9e-3);
        assert_eq!(w2.quantile(0.99), Some(9e-3));
        // With 20 probes the p99 is the largest.
        let mut w3 = SampleWindow::new(20);
        (0..19).for_each(|_| w3.record(0.5e-3));
        w3.record(10e-3);
        assert_eq!(w3.quantile(0.99), Some(10e-3));
    }

    #[test]
    fn sample_window_is_exact_over_the_last_samples() {
        let mut w = SampleWindow::new(100);
        assert_eq!(w.quantile(0.5), None);
        for i in 0..250 {
            w.record(i as f64);
        }
        // Holds 150..250.
        assert_eq!(w.len(), 100);
        assert_eq!(w.quantile(0.0), Some(150.0));
        assert_eq!(w.quantile(0.5), Some(199.0));
        assert_eq!(w.quantile(0.99), Some(248.0));
        assert_eq!(w.quantile(1.0), Some(249.0));
        assert_eq!(w.max(), Some(249.0));
    }

    #[test]
    fn header_echo_gives_round_trip_on_own_clock() {
        // Client clock = server clock + 1000 s (unsynchronised).
        // T1 = 3 ms client -> server, T2 = 1 ms back, server holds 0.25 ms.
        let offset = 1000.0;
        let mut client = HeaderBuilder::new();
        let mut server = HeaderBuilder::new();
        let c_sent = client.next(5.0 + offset);
        assert_eq!(c_sent.echo_peer_sent_at_s, None);
        let s_recv = 5.003;
        server.on_peer_message(&c_sent, s_recv);
        let s_sent = server.next(s_recv + 0.25e-3);
        assert!((s_sent.echo_hold_s - 0.25e-3).abs() < 1e-12);
        let c_recv = s_recv + 0.25e-3 + 1e-3 + offset;
        let rtt = s_sent.rtt_s(c_recv).unwrap();
        assert!((rtt - 4e-3).abs() < 1e-9, "{rtt}");
        assert_eq!(client.next(6.0).seq, 1);
        client.reset();
        assert_eq!(client.next(6.0).seq, 0);
    }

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

    #[test]
    fn loop_timing_reports_periods_and_overruns() {
        let mut lt = LoopTiming::new(1e-4);
        let mut t = 0.0;
        for k in 0..10_000u64 {
            let deadline = k as f64 * 1e-4;
            let late = if k % 1000 == 999 { 40e-6 } else { 2e-6 };
            let start = deadline + late;
            t = start + 10e-6;
            lt.record_tick(deadline, start, t);
        }
        lt.record_overrun(2);
        let s = lt.summary();
        assert_eq!(s.ticks, 10_000);
        assert_eq!((s.overruns, s.missed_ticks), (1, 2));
        assert!((s.period_p50_s.unwrap() / 1e-4 - 1.0).abs() < 0.012);
        // Late ticks stretch one period to 138 us and shrink the next to 62 us.
        assert!((s.period_max_s.unwrap() - 138e-6).abs() < 1e-9);
        assert!((s.lateness_max_s.unwrap() - 40e-6).abs() < 1e-9);
        assert!((s.work_p99_s.unwrap() / 10e-6 - 1.0).abs() < 0.012);
        assert!(t > 0.99);
        assert!(s.validate().is_ok());
    }
}
