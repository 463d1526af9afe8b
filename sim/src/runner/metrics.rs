//! The figures of a run: error statistics accumulated sample by sample
//! (no storage, no allocation: `teleop_common::site::figures`) and the
//! hysteresis-loop width.

/// RMS and largest magnitude of a stream of errors: the sites' own.
pub use teleop_common::site::figures::ErrorStats;

/// Largest vertical width of a hysteresis loop: `points` are (input,
/// output) in time order over whole cycles; samples are binned by input
/// (100 bins over its range) and split into rising and falling input; the
/// width is the largest |mean rising - mean falling| over bins that have
/// both. 0 if there are not two branches.
pub fn loop_width(points: &[(f64, f64)]) -> f64 {
    const BINS: usize = 100;
    let (lo, hi) = points
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), p| {
            (a.min(p.0), b.max(p.0))
        });
    if hi.partial_cmp(&lo) != Some(std::cmp::Ordering::Greater) {
        return 0.0;
    }
    let mut up = [(0.0f64, 0usize); BINS];
    let mut down = [(0.0f64, 0usize); BINS];
    for w in points.windows(2) {
        let (u0, _) = w[0];
        let (u1, y1) = w[1];
        if u1 == u0 {
            continue;
        }
        let bin = (((u1 - lo) / (hi - lo)) * BINS as f64).clamp(0.0, BINS as f64 - 1.0) as usize;
        let b = if u1 > u0 {
            &mut up[bin]
        } else {
            &mut down[bin]
        };
        b.0 += y1;
        b.1 += 1;
    }
    (0..BINS)
        .filter(|&i| up[i].1 > 0 && down[i].1 > 0)
        .map(|i| (up[i].0 / up[i].1 as f64 - down[i].0 / down[i].1 as f64).abs())
        .fold(0.0, f64::max)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn loop_width_of_a_parallelogram_and_a_line() {
        // Rising branch y = u, falling branch y = u + 2, u over 0..10.
        let mut pts = Vec::new();
        for k in 0..=1000 {
            let u = k as f64 * 0.01;
            pts.push((u, u));
        }
        for k in (0..=1000).rev() {
            let u = k as f64 * 0.01;
            pts.push((u, u + 2.0));
        }
        let w = loop_width(&pts);
        assert!((w - 2.0).abs() < 0.05, "{w}");
        let line: Vec<(f64, f64)> = (0..2000)
            .map(|k| {
                let u = (k as f64 * 0.01).sin();
                (u, 3.0 * u)
            })
            .collect();
        assert!(loop_width(&line) < 0.05);
    }
}
