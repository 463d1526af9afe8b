//! Sequence numbers: keep only what is newer than the newest accepted
//! message of a latest-value stream, and count the rest. A message may be
//! only so far ahead of the newest: as far as the sender can have counted
//! since then at the rate it may send, plus [`SeqFilter::WINDOW`]. One
//! packet claiming u64::MAX (or 10^6 ahead) is refused, not followed by a
//! session in which every real message looks stale.
//!
//! "Since then" is the time since the newest arrived, unless the newest
//! arrived late: a sender whose sending stalled while it went on counting
//! (its queue holds the first states, drops the later ones) sends the
//! held ones late, then its newest at once. Its own clock, the
//! `sent_at_s` of the two messages (in the authenticated header), says
//! how late, up to [`SeqFilter::MAX_LATENESS_S`].

use super::super::validate::MAX_RATE_HZ;

/// What [`SeqFilter::check`] decided about one sequence number.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SeqVerdict {
    /// Newer than anything before; `gap` messages were skipped (counted lost).
    Accept { gap: u64 },
    /// Older than the newest, never seen: it arrived out of order. Dropped
    /// (a latest-value stream never goes back), no longer counted as lost.
    Late,
    /// Seen before (a replay, or a duplicate of the network). Dropped.
    Duplicate,
    /// Too old to tell (more than [`SeqFilter::WINDOW`] behind). Dropped.
    Stale,
    /// Further ahead than the sender can have counted since the newest
    /// (see [`SeqFilter::allowed_ahead`]). Dropped.
    TooFarAhead,
}

impl SeqVerdict {
    pub fn accepted(self) -> bool {
        matches!(self, SeqVerdict::Accept { .. })
    }
}

/// Keeps only messages newer than the newest accepted one, no further
/// ahead than the sender can have got, and counts the rest (saturating).
/// Remembers the last [`SeqFilter::WINDOW`] sequence numbers in a bitmap to
/// tell late arrivals from duplicates. Call [`SeqFilter::reset`] when a new
/// session starts (sequence numbers restart at 0).
#[derive(Debug, Clone)]
pub struct SeqFilter {
    newest: Option<u64>,
    /// When the newest was accepted (or the session started) [s].
    newest_at_s: f64,
    /// The newest's `sent_at_s`, on the sender's clock; NaN: not known.
    newest_sent_at_s: f64,
    /// Fastest the sender may count [messages/s].
    max_rate_hz: f64,
    /// Bit i set: `newest - i` was received.
    seen: u64,
    pub accepted: u64,
    pub lost: u64,
    pub late: u64,
    pub duplicate: u64,
    pub stale: u64,
    pub too_far_ahead: u64,
}

impl Default for SeqFilter {
    fn default() -> Self {
        Self::new()
    }
}

impl SeqFilter {
    pub const WINDOW: u64 = 64;
    /// How late the newest may have arrived, as far as the sender's clock
    /// can widen the bound [s]: a stall of the sender's sending this long
    /// is followed at once, a longer one after the rest of it has passed
    /// on the receiver's clock (the watchdog holds the session long
    /// before); a sender whose seq and clock both leap is still bounded.
    pub const MAX_LATENESS_S: f64 = 1.0;

    /// A filter for a sender of unknown rate (the wire's highest, so the
    /// bound is loose) whose stream starts at time 0.
    pub fn new() -> Self {
        Self {
            newest: None,
            newest_at_s: 0.0,
            newest_sent_at_s: f64::NAN,
            max_rate_hz: MAX_RATE_HZ,
            seen: 0,
            accepted: 0,
            lost: 0,
            late: 0,
            duplicate: 0,
            stale: 0,
            too_far_ahead: 0,
        }
    }

    /// Forget the stream: a new session starts at `now_s`, its sender
    /// counting at most `max_rate_hz` (counters are kept).
    pub fn reset(&mut self, now_s: f64, max_rate_hz: f64) {
        self.newest = None;
        self.newest_at_s = now_s;
        self.newest_sent_at_s = f64::NAN;
        self.max_rate_hz = if max_rate_hz.is_finite() && max_rate_hz > 0.0 {
            max_rate_hz.min(MAX_RATE_HZ)
        } else {
            MAX_RATE_HZ
        };
        self.seen = 0;
    }

    pub fn newest(&self) -> Option<u64> {
        self.newest
    }

    /// How far past the newest (or past -1 at the session's start) a
    /// sequence number may be at `now_s`: [`SeqFilter::WINDOW`] plus what
    /// the sender can have counted since, at its fastest.
    pub fn allowed_ahead(&self, now_s: f64) -> u64 {
        self.allowed_ahead_sent(now_s, f64::NAN)
    }

    /// [`SeqFilter::allowed_ahead`] for a message the sender stamped
    /// `sent_at_s` (its clock; NaN: not known): the sender's time since
    /// the newest counts where it is the longer, by at most
    /// [`SeqFilter::MAX_LATENESS_S`] more.
    pub fn allowed_ahead_sent(&self, now_s: f64, sent_at_s: f64) -> u64 {
        let rx = (now_s - self.newest_at_s).max(0.0);
        let late = sent_at_s - self.newest_sent_at_s - rx;
        // NaN (no clock on either side) adds nothing.
        let late = if late > 0.0 {
            late.min(Self::MAX_LATENESS_S)
        } else {
            0.0
        };
        let dt = rx + late;
        // Bounded far below u64::MAX; NaN (no clock) allows only the window.
        let counted = (self.max_rate_hz * dt).min(1e15);
        Self::WINDOW
            + if counted.is_finite() {
                counted as u64
            } else {
                0
            }
    }

    pub fn check(&mut self, seq: u64, now_s: f64) -> SeqVerdict {
        self.check_sent(seq, f64::NAN, now_s)
    }

    /// [`SeqFilter::check`] of a message its sender stamped `sent_at_s`
    /// (its clock, `Header::sent_at_s`; NaN: not known).
    pub fn check_sent(&mut self, seq: u64, sent_at_s: f64, now_s: f64) -> SeqVerdict {
        let Some(newest) = self.newest else {
            // The first of the session: from its start, on this clock.
            if seq >= self.allowed_ahead(now_s) {
                self.too_far_ahead = self.too_far_ahead.saturating_add(1);
                return SeqVerdict::TooFarAhead;
            }
            self.newest = Some(seq);
            self.newest_at_s = now_s;
            self.newest_sent_at_s = sent_at_s;
            self.seen = 1;
            self.accepted = self.accepted.saturating_add(1);
            return SeqVerdict::Accept { gap: 0 };
        };
        if seq > newest {
            let ahead = seq - newest;
            if ahead > self.allowed_ahead_sent(now_s, sent_at_s) {
                self.too_far_ahead = self.too_far_ahead.saturating_add(1);
                return SeqVerdict::TooFarAhead;
            }
            self.seen = if ahead >= Self::WINDOW {
                1
            } else {
                (self.seen << ahead) | 1
            };
            self.newest = Some(seq);
            self.newest_at_s = now_s;
            self.newest_sent_at_s = sent_at_s;
            self.accepted = self.accepted.saturating_add(1);
            self.lost = self.lost.saturating_add(ahead - 1);
            return SeqVerdict::Accept { gap: ahead - 1 };
        }
        let behind = newest - seq;
        if behind >= Self::WINDOW {
            self.stale = self.stale.saturating_add(1);
            return SeqVerdict::Stale;
        }
        let bit = 1u64 << behind;
        if self.seen & bit != 0 {
            self.duplicate = self.duplicate.saturating_add(1);
            SeqVerdict::Duplicate
        } else {
            self.seen |= bit;
            self.late = self.late.saturating_add(1);
            self.lost = self.lost.saturating_sub(1);
            SeqVerdict::Late
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    impl SeqFilter {
        /// A second after the newest: the rate bound is far away.
        fn check_at(&mut self, seq: u64) -> SeqVerdict {
            self.check(seq, self.newest_at_s + 1.0)
        }
    }

    #[test]
    fn seq_filter_drops_duplicates_and_stale_and_counts_gaps() {
        let mut f = SeqFilter::new();
        assert_eq!(f.check_at(10), SeqVerdict::Accept { gap: 0 });
        assert_eq!(f.check_at(11), SeqVerdict::Accept { gap: 0 });
        assert_eq!(f.check_at(11), SeqVerdict::Duplicate);
        assert_eq!(f.check_at(15), SeqVerdict::Accept { gap: 3 });
        assert_eq!(f.lost, 3);
        // 13 was counted lost; it arrives late: dropped, no longer lost.
        assert_eq!(f.check_at(13), SeqVerdict::Late);
        assert_eq!(f.lost, 2);
        assert_eq!(f.check_at(13), SeqVerdict::Duplicate);
        assert_eq!(f.check_at(10), SeqVerdict::Duplicate);
        // Far ahead, then far behind the window.
        assert_eq!(f.check_at(200), SeqVerdict::Accept { gap: 184 });
        assert_eq!(f.check_at(200 - SeqFilter::WINDOW), SeqVerdict::Stale);
        assert_eq!(f.check_at(200 - SeqFilter::WINDOW + 1), SeqVerdict::Late);
        assert_eq!((f.accepted, f.duplicate, f.late, f.stale), (4, 3, 2, 1));
        assert_eq!(f.newest(), Some(200));
        // New session: sequence numbers restart.
        f.reset(0.0, 1000.0);
        assert_eq!(f.check_at(0), SeqVerdict::Accept { gap: 0 });
    }

    #[test]
    fn a_sequence_far_ahead_is_refused_and_does_not_stall_the_stream() {
        // A 1 kHz sender, session started at t = 10 s.
        let mut f = SeqFilter::new();
        f.reset(10.0, 1000.0);
        // Its first message may be at most WINDOW + what it counted since.
        assert_eq!(f.check(u64::MAX, 10.0), SeqVerdict::TooFarAhead);
        assert_eq!(f.check(0, 10.001), SeqVerdict::Accept { gap: 0 });
        // One packet 10^6 ahead, and one of u64::MAX: refused ...
        assert_eq!(f.check(1_000_000, 10.002), SeqVerdict::TooFarAhead);
        assert_eq!(f.check(u64::MAX, 10.002), SeqVerdict::TooFarAhead);
        // ... and the real stream goes on as if they had never come.
        assert_eq!(f.check(1, 10.002), SeqVerdict::Accept { gap: 0 });
        assert_eq!(f.check(2, 10.003), SeqVerdict::Accept { gap: 0 });
        assert_eq!((f.too_far_ahead, f.lost, f.newest()), (3, 0, Some(2)));
        // A real outage: 2 s of silence, then the sender 2000 further on.
        assert_eq!(f.check(2002, 12.003), SeqVerdict::Accept { gap: 1999 });
        // Within the window at once: the loss of 64 in a burst is kept.
        assert_eq!(f.check(2002 + 64, 12.003), SeqVerdict::Accept { gap: 63 });
        assert_eq!(f.check(2002 + 64 + 65, 12.003), SeqVerdict::TooFarAhead);
    }

    #[test]
    fn counters_saturate_instead_of_wrapping() {
        let mut f = SeqFilter::new();
        f.lost = u64::MAX - 1;
        f.too_far_ahead = u64::MAX;
        assert!(f.check(0, 1.0).accepted());
        assert!(f.check(1_000_000, 100.0).accepted());
        assert_eq!(f.lost, u64::MAX);
        assert_eq!(f.check(u64::MAX, 100.0), SeqVerdict::TooFarAhead);
        assert_eq!(f.too_far_ahead, u64::MAX);
        // No clock: only the window.
        let mut g = SeqFilter::new();
        assert_eq!(g.allowed_ahead(f64::NAN), SeqFilter::WINDOW);
        assert_eq!(g.check(64, f64::NAN), SeqVerdict::TooFarAhead);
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
            if f.check_at(s).accepted() {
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
}
