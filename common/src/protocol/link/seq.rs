//! Sequence numbers: keep only what is newer than the newest accepted
//! message of a latest-value stream, and count the rest.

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

#[cfg(test)]
mod tests {
    use super::*;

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
}
