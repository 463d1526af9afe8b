//! Percentiles without allocating per sample: a log-spaced histogram (for
//! long runs) and an exact window of the last samples (for the probes).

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

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{RngExt, SeedableRng};
    use rand_chacha::ChaCha8Rng;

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
}
