//! The receiver's playout of a peer's stream (DESIGN §13, eq. 13.16):
//! each value is used a fixed time J after the fastest transit seen, not
//! when it happens to arrive, and linearly interpolated in the sender's
//! time between the samples the receiver has. Jitter, bursts and loss then
//! reach the controllers as a constant delay of (fastest transit + J),
//! which the passivity layer covers like any other delay, instead of as
//! steps of the reference and of the rendered force, which it does not:
//! passivity bounds the channel's energy, not the force a step of the
//! reference makes against a stiff wall (DESIGN §13, "Over an impaired
//! link").
//!
//! The clock is the receiver's; the sender's `sent_at_s` is on the
//! sender's. `received - sent` is their offset plus the transit, and its
//! minimum over a short sliding window (as [`super::OneWayJitter`] keeps
//! it, so that drift between the clocks does not build up) is the offset
//! plus the fastest transit. A value sent at s is played at s + that
//! minimum + J. The played time never goes back; it goes forward at most
//! [`Playout::CATCH_UP`] times as fast as the receiver's clock, so a new
//! minimum (a faster message) speeds the stream up for a moment instead of
//! making it jump.
//!
//! With J = 0 the playout is off: the newest value as it arrives, held
//! between arrivals (the zero-order hold the loops have without it).
//!
//! Pure, and allocation-free after [`Playout::new`]: the queue is sized
//! once for the values a loop can take in (one per tick) within J.

use super::link_stats::SlidingMin;
use std::collections::VecDeque;

/// A value the playout can interpolate: `lerp(a, b, w)` is a at w = 0 and
/// b at w = 1.
pub trait Interpolate: Copy {
    fn lerp(a: Self, b: Self, w: f64) -> Self;
}

impl Interpolate for f64 {
    #[inline]
    fn lerp(a: f64, b: f64, w: f64) -> f64 {
        a + (b - a) * w
    }
}

/// What the playout did with the values offered to it (cumulative since
/// [`Playout::new`], saturating).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct PlayoutCounts {
    /// Values taken into the queue.
    pub played: u64,
    /// Values that arrived after their play time (later than the fastest
    /// transit + J): the newest is used at once, a step as without the
    /// playout; one older than a value already queued is dropped.
    pub late: u64,
    /// Values pushed out of a full queue before being played.
    pub overflow: u64,
}

/// A playout as a status, a snapshot or a summary shows it: J and what it
/// did with the values it was offered.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct PlayoutState {
    /// J [s].
    pub delay_s: f64,
    #[serde(flatten)]
    pub counts: PlayoutCounts,
    /// Values the loop's tap dropped, full, before the playout saw them
    /// (live only: `StateSubscriber::tap`).
    pub tap_dropped: u64,
}

/// One incoming stream's playout (see the module).
#[derive(Debug, Clone)]
pub struct Playout<T: Interpolate> {
    delay_s: f64,
    capacity: usize,
    queue: VecDeque<(f64, T)>,
    /// Offset + fastest transit, `received - sent` [s].
    transit: SlidingMin,
    /// The sender's time being played [s]; None before the first `at`.
    played_s: Option<f64>,
    last_now_s: f64,
    counts: PlayoutCounts,
}

impl<T: Interpolate> Playout<T> {
    /// Fastest the played time may run, against the receiver's clock [-].
    pub const CATCH_UP: f64 = 2.0;
    /// One block of the sliding minimum of the transit [s] (four blocks).
    const TRANSIT_BLOCK_S: f64 = 0.5;

    /// A playout J = `delay_s` behind the fastest transit, for a receiver
    /// that takes in at most one value per period of `max_rate_hz` (its
    /// loop). `delay_s` <= 0 (or not finite) is off.
    pub fn new(delay_s: f64, max_rate_hz: f64) -> Playout<T> {
        let delay_s = if delay_s.is_finite() && delay_s > 0.0 {
            delay_s
        } else {
            0.0
        };
        // Values within J of the played time, twice over for the catch-up
        // after a stall, and the segment being played.
        let capacity = if delay_s > 0.0 {
            (2.0 * delay_s * max_rate_hz.max(1.0)).ceil() as usize + 16
        } else {
            1
        };
        Playout {
            delay_s,
            capacity,
            queue: VecDeque::with_capacity(capacity),
            transit: SlidingMin::new(Self::TRANSIT_BLOCK_S),
            played_s: None,
            last_now_s: f64::NEG_INFINITY,
            counts: PlayoutCounts::default(),
        }
    }

    pub fn is_on(&self) -> bool {
        self.delay_s > 0.0
    }

    pub fn counts(&self) -> PlayoutCounts {
        self.counts
    }

    /// J and the counts; None when off.
    pub fn state(&self) -> Option<PlayoutState> {
        self.is_on().then_some(PlayoutState {
            delay_s: self.delay_s,
            counts: self.counts,
            tap_dropped: 0,
        })
    }

    /// A new session: forget the values and the transit (the counts stay).
    pub fn reset(&mut self) {
        self.queue.clear();
        self.transit = SlidingMin::new(Self::TRANSIT_BLOCK_S);
        self.played_s = None;
        self.last_now_s = f64::NEG_INFINITY;
    }

    /// A value the sender sent at `sent_at_s` (its clock) and the receiver
    /// took in at `received_at_s` (its own), in any order: one that arrived
    /// out of order takes its place by its send time while that is still
    /// to be played. A value already queued is ignored (the loops hand the
    /// held value again).
    pub fn offer(&mut self, sent_at_s: f64, received_at_s: f64, value: T) {
        if !self.is_on() {
            self.queue.clear();
            self.queue.push_back((sent_at_s, value));
            return;
        }
        if !(sent_at_s.is_finite() && received_at_s.is_finite()) {
            return;
        }
        // Where it goes: after every value sent before it (the queue is in
        // send order; an out-of-order one is a few places from the back).
        let at = self
            .queue
            .iter()
            .rposition(|&(s, _)| s <= sent_at_s)
            .map_or(0, |i| i + 1);
        if at > 0 && self.queue[at - 1].0 == sent_at_s {
            return;
        }
        self.transit
            .record(received_at_s, received_at_s - sent_at_s);
        if self.played_s.is_some_and(|p| sent_at_s < p) {
            self.counts.late = self.counts.late.saturating_add(1);
            if at < self.queue.len() {
                // Older than a value already here and past its play time:
                // playing it would take the stream back.
                return;
            }
        }
        let at = if self.queue.len() >= self.capacity {
            self.queue.pop_front();
            self.counts.overflow = self.counts.overflow.saturating_add(1);
            at.saturating_sub(1)
        } else {
            at
        };
        self.queue.insert(at, (sent_at_s, value));
        self.counts.played = self.counts.played.saturating_add(1);
    }

    /// The value to use at `now_s` (the receiver's clock); None before the
    /// first value.
    pub fn at(&mut self, now_s: f64) -> Option<T> {
        if !self.is_on() {
            return self.queue.back().map(|&(_, v)| v);
        }
        let &(first_s, first) = self.queue.front()?;
        // DESIGN eq. 13.16: play what was sent at now - (offset + fastest
        // transit) - J, never back, at most CATCH_UP times as fast.
        let target_s = now_s - self.transit.min() - self.delay_s;
        let played_s = match self.played_s {
            None => target_s,
            Some(p) => {
                let room_s = Self::CATCH_UP * (now_s - self.last_now_s).max(0.0);
                p.max(target_s.min(p + room_s))
            }
        };
        self.played_s = Some(played_s);
        self.last_now_s = now_s;
        while self.queue.len() >= 2 && self.queue[1].0 <= played_s {
            self.queue.pop_front();
        }
        let &(s0, v0) = self.queue.front().unwrap_or(&(first_s, first));
        match self.queue.get(1) {
            Some(&(s1, v1)) if played_s > s0 => Some(T::lerp(v0, v1, (played_s - s0) / (s1 - s0))),
            _ => Some(v0),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A ramp at 1 unit/s sent every `period` from 0, each with its delay.
    fn ramp_arrivals(period: f64, n: usize, delay: impl Fn(usize) -> f64) -> Vec<(f64, f64)> {
        (0..n)
            .map(|i| {
                let s = i as f64 * period;
                (s, s + delay(i))
            })
            .collect()
    }

    /// 3000 values at 1 kHz, each `offset` + 50..150 ms in transit (a
    /// deterministic spread), in the order they arrive: most after a newer
    /// one. (sent, received) [s].
    fn jittered_arrivals(offset: f64) -> Vec<(f64, f64)> {
        let spread = |i: usize| 0.05 + 0.1 * ((i * 7919) % 101) as f64 / 100.0;
        let mut arrivals = ramp_arrivals(1e-3, 3000, |i| offset + spread(i));
        arrivals.sort_by(|a, b| a.1.partial_cmp(&b.1).unwrap());
        arrivals
    }

    #[test]
    fn off_is_the_newest_value_held() {
        let mut p = Playout::<f64>::new(0.0, 10_000.0);
        assert!(!p.is_on());
        assert_eq!(p.at(0.0), None);
        p.offer(0.0, 5.0, 1.0);
        assert_eq!(p.at(5.0), Some(1.0));
        p.offer(1.0, 5.1, 2.0);
        assert_eq!(p.at(5.2), Some(2.0));
        // Off keeps whatever it is handed last, as the hold does.
        p.offer(0.5, 5.3, 3.0);
        assert_eq!(p.at(5.3), Some(3.0));
    }

    #[test]
    fn jitter_becomes_a_constant_delay_of_the_fastest_transit_plus_j() {
        // 1 kHz ramp, transit 50..150 ms, clock offset 1000 s; J = 0.1 s
        // covers the spread.
        let offset = 1000.0;
        let sorted = jittered_arrivals(offset);
        let mut p = Playout::<f64>::new(0.1, 10_000.0);
        let mut next = 0;
        let mut worst = 0.0f64;
        let mut last = f64::NEG_INFINITY;
        // The receiver's loop at 10 kHz, in arrival order: keep only newer
        // ones, as the sequence filter does.
        let mut newest = f64::NEG_INFINITY;
        for k in 0..40_000 {
            let now = offset + k as f64 * 1e-4;
            while next < sorted.len() && sorted[next].1 <= now {
                let (s, r) = sorted[next];
                if s > newest {
                    newest = s;
                    p.offer(s, r, s);
                }
                next += 1;
            }
            if let Some(v) = p.at(now) {
                assert!(v >= last, "the played stream went back at {now}");
                last = v;
                // After the first 2 s the transit minimum is known: the
                // value is the ramp 150 ms ago (50 ms fastest + J).
                if now - offset > 2.0 && now - offset < 3.0 {
                    worst = worst.max((v - (now - offset - 0.15)).abs());
                }
            }
        }
        assert!(
            worst < 2e-3,
            "the playout is not the ramp 150 ms late: {worst}"
        );
        assert_eq!(p.counts().overflow, 0);
    }

    /// Over a reordering link most messages arrive after a newer one. Taken
    /// by their send time (not dropped as older than the newest), they are
    /// played; the stream keeps its samples instead of a few in eight.
    #[test]
    fn values_arriving_out_of_order_are_played_in_send_order() {
        let wave = |s: f64| (2.0 * std::f64::consts::PI * 5.0 * s).sin();
        let arrivals = jittered_arrivals(0.0);
        // J = 0.12 s covers the 100 ms spread: every value is in time.
        let run = |every: bool| {
            let mut p = Playout::<f64>::new(0.12, 10_000.0);
            let (mut next, mut newest, mut worst) = (0, f64::NEG_INFINITY, 0.0f64);
            for k in 0..30_000 {
                let now = k as f64 * 1e-4;
                while next < arrivals.len() && arrivals[next].1 <= now {
                    let (s, r) = arrivals[next];
                    if every || s > newest {
                        p.offer(s, r, wave(s));
                    }
                    newest = newest.max(s);
                    next += 1;
                }
                let v = p.at(now);
                // Played 50 ms fastest transit + J behind, once known.
                if let (Some(v), true) = (v, (1.0..2.8).contains(&now)) {
                    worst = worst.max((v - wave(now - 0.17)).abs());
                }
            }
            (worst, p.counts())
        };
        let (all_err, all) = run(true);
        let (newer_err, newer) = run(false);
        assert_eq!((all.late, all.overflow), (0, 0));
        let arrived = arrivals.iter().filter(|a| a.1 <= 2.9999).count() as u64;
        assert_eq!(all.played, arrived, "{all:?}");
        assert!(newer.played < all.played / 4, "{newer:?}");
        assert!(all_err < 1e-3, "{all_err}");
        assert!(newer_err > 2.0 * all_err, "{newer_err} vs {all_err}");
        // One already played goes nowhere: the stream never goes back.
        let mut p = Playout::<f64>::new(0.01, 10_000.0);
        p.offer(0.0, 0.0, 0.0);
        p.offer(0.002, 0.002, 2.0);
        assert!(p.at(0.0111).is_some_and(|v| (v - 1.1).abs() < 1e-9));
        p.offer(0.001, 0.012, 5.0);
        assert_eq!(p.counts().late, 1);
        assert!(p.at(0.0112).is_some_and(|v| (v - 1.2).abs() < 1e-9));
    }

    #[test]
    fn a_burst_after_a_stall_is_played_at_the_senders_pace() {
        // In order, 50 ms transit, but messages 1000..1100 are held back
        // and released together with message 1100 (a 100 ms stall).
        let mut p = Playout::<f64>::new(0.12, 10_000.0);
        let mut played = Vec::new();
        for k in 0..30_000 {
            let now = k as f64 * 1e-4;
            if k % 10 == 0 {
                let i = k / 10;
                let deliver: Vec<usize> = if (1000..1100).contains(&i) {
                    vec![]
                } else if i == 1100 {
                    (1000..=1100).collect()
                } else {
                    vec![i]
                };
                for j in deliver {
                    // Sent at j ms, seen now (+50 ms transit for the others).
                    let s = j as f64 * 1e-3;
                    p.offer(s, now + 0.05, s);
                }
            }
            if let Some(v) = p.at(now + 0.05) {
                played.push((now, v));
            }
        }
        // Step of the played value between loop ticks: never more than
        // the sender's own 0.1 ms per tick (plus rounding).
        let biggest = played
            .windows(2)
            .map(|w| w[1].1 - w[0].1)
            .fold(0.0f64, f64::max);
        assert!(
            biggest < 1.01e-4,
            "the burst was played as a step: {biggest}"
        );
        assert_eq!(p.counts().late, 0);
    }

    #[test]
    fn a_value_later_than_j_is_counted_late_and_used() {
        let mut p = Playout::<f64>::new(0.01, 10_000.0);
        p.offer(0.0, 0.0, 0.0);
        assert_eq!(p.at(0.0), Some(0.0));
        p.offer(0.001, 0.001, 1.0);
        // Long after its play time the next value arrives.
        assert_eq!(p.at(0.5), Some(1.0));
        p.offer(0.002, 0.6, 2.0);
        assert_eq!(p.counts().late, 1);
        assert_eq!(p.at(0.6), Some(2.0));
    }

    #[test]
    fn a_full_queue_drops_the_oldest_and_counts_it() {
        let mut p = Playout::<f64>::new(0.001, 1000.0);
        // Capacity: 2 x 0.001 x 1000 + 16 = 18 values.
        for i in 0..40 {
            p.offer(i as f64, 0.0, i as f64);
        }
        assert_eq!(p.counts().overflow, 22);
        assert_eq!(p.counts().played, 40);
    }

    #[test]
    fn reset_forgets_the_values_and_the_transit() {
        let mut p = Playout::<f64>::new(0.05, 1000.0);
        p.offer(0.0, 10.0, 1.0);
        assert_eq!(p.at(10.0), Some(1.0));
        p.reset();
        assert_eq!(p.at(20.0), None);
        // A new session's clock starts again at 0: not "older".
        p.offer(0.0, 20.0, 5.0);
        assert_eq!(p.at(20.0), Some(5.0));
    }
}
