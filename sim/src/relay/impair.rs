//! What the relay does to each item: the delay, jitter and loss settings
//! (changeable while it runs) and the per-direction decision "drop it, or
//! release it at this instant". The decision ([`Impairer`]) and the delay
//! steps ([`DelayStep`]) are pure: the live relay decides on wall-clock
//! [`Instant`]s, the offline runner (`runner::impaired`) on virtual
//! nanoseconds, with the same draws for the same seed.

use super::RelayError;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// The impairment settings.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct LinkParams {
    /// Delay client -> server (listen side -> target; master -> slave) [s].
    pub t1_s: f64,
    /// Delay server -> client (target -> listen side; slave -> master) [s].
    pub t2_s: f64,
    /// Half-width of the uniform jitter added to both delays [s].
    pub jitter_s: f64,
    /// Probability that a UDP datagram is dropped, each direction, 0..=1.
    pub loss: f64,
    /// The loss client -> server instead of `loss`, if set (a one-way
    /// outage is `loss_c2s 1`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_c2s: Option<f64>,
    /// The loss server -> client instead of `loss`, if set.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub loss_s2c: Option<f64>,
}

impl LinkParams {
    /// The message names the CLI flag of the bad value.
    pub fn validate(&self) -> Result<(), RelayError> {
        for (flag, value) in [
            ("--t1", self.t1_s),
            ("--t2", self.t2_s),
            ("--jitter", self.jitter_s),
        ] {
            if !(value.is_finite() && value >= 0.0) {
                return Err(RelayError::BadDelay { flag, value });
            }
        }
        for loss in [Some(self.loss), self.loss_c2s, self.loss_s2c]
            .into_iter()
            .flatten()
        {
            if !(loss.is_finite() && (0.0..=1.0).contains(&loss)) {
                return Err(RelayError::BadLoss(loss));
            }
        }
        Ok(())
    }

    /// The loss that applies to `dir`.
    pub fn loss_for(&self, dir: Dir) -> f64 {
        match dir {
            Dir::C2s => self.loss_c2s,
            Dir::S2c => self.loss_s2c,
        }
        .unwrap_or(self.loss)
    }

    /// Some direction may drop.
    pub fn any_loss(&self) -> bool {
        self.loss_for(Dir::C2s) > 0.0 || self.loss_for(Dir::S2c) > 0.0
    }
}

/// [`LinkParams`] readable and writable from any thread without a lock.
#[derive(Debug)]
pub struct LiveParams {
    t1_s: AtomicU64,
    t2_s: AtomicU64,
    jitter_s: AtomicU64,
    loss: AtomicU64,
    /// NaN bits: not set (the direction takes `loss`).
    loss_c2s: AtomicU64,
    loss_s2c: AtomicU64,
}

fn load_opt(a: &AtomicU64) -> Option<f64> {
    Some(load(a)).filter(|v| !v.is_nan())
}

fn store_opt(a: &AtomicU64, v: Option<f64>) {
    store(a, v.unwrap_or(f64::NAN));
}

fn load(a: &AtomicU64) -> f64 {
    f64::from_bits(a.load(Ordering::Relaxed))
}

fn store(a: &AtomicU64, v: f64) {
    a.store(v.to_bits(), Ordering::Relaxed);
}

impl LiveParams {
    pub fn new(p: LinkParams) -> Self {
        LiveParams {
            t1_s: AtomicU64::new(p.t1_s.to_bits()),
            t2_s: AtomicU64::new(p.t2_s.to_bits()),
            jitter_s: AtomicU64::new(p.jitter_s.to_bits()),
            loss: AtomicU64::new(p.loss.to_bits()),
            loss_c2s: AtomicU64::new(p.loss_c2s.unwrap_or(f64::NAN).to_bits()),
            loss_s2c: AtomicU64::new(p.loss_s2c.unwrap_or(f64::NAN).to_bits()),
        }
    }

    pub fn get(&self) -> LinkParams {
        LinkParams {
            t1_s: load(&self.t1_s),
            t2_s: load(&self.t2_s),
            jitter_s: load(&self.jitter_s),
            loss: load(&self.loss),
            loss_c2s: load_opt(&self.loss_c2s),
            loss_s2c: load_opt(&self.loss_s2c),
        }
    }

    /// Replace all settings after checking them; items already queued keep
    /// the release instant they were given.
    pub fn set(&self, p: LinkParams) -> Result<(), RelayError> {
        p.validate()?;
        store(&self.t1_s, p.t1_s);
        store(&self.t2_s, p.t2_s);
        store(&self.jitter_s, p.jitter_s);
        store(&self.loss, p.loss);
        store_opt(&self.loss_c2s, p.loss_c2s);
        store_opt(&self.loss_s2c, p.loss_s2c);
        Ok(())
    }

    /// The delay, jitter and loss that apply to one direction now.
    pub fn for_dir(&self, dir: Dir) -> DirParams {
        DirParams {
            delay_s: match dir {
                Dir::C2s => load(&self.t1_s),
                Dir::S2c => load(&self.t2_s),
            },
            jitter_s: load(&self.jitter_s),
            loss: self.get().loss_for(dir),
        }
    }
}

/// A direction through the relay.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dir {
    /// Listen side -> target (client -> server), delay T1.
    C2s,
    /// Target -> listen side (server -> client), delay T2.
    S2c,
}

impl Dir {
    /// RNG streams: loss and jitter have their own, so the drop pattern does
    /// not depend on whether jitter is on.
    fn streams(self) -> (u64, u64) {
        match self {
            Dir::C2s => (10, 11),
            Dir::S2c => (20, 21),
        }
    }
}

/// The settings of one direction, as read for one item.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DirParams {
    pub delay_s: f64,
    pub jitter_s: f64,
    pub loss: f64,
}

/// A point in time an item can be released at: the relay's wall clock
/// ([`Instant`]) or the offline runner's virtual time (integer ns).
pub trait Stamp: Copy + Ord {
    /// `self` plus `s` seconds (s >= 0).
    fn after_s(self, s: f64) -> Self;
}

impl Stamp for Instant {
    fn after_s(self, s: f64) -> Self {
        self + Duration::from_secs_f64(s)
    }
}

/// Virtual time in integer nanoseconds (`runner::teleop`'s clock).
impl Stamp for u64 {
    fn after_s(self, s: f64) -> Self {
        self + (s * 1e9).round() as u64
    }
}

/// A change of the relay's delays during the run: `AT_S:T1_S:T2_S[:LOSS]`
/// (the loss, UDP only, replaces the relay's in both directions; without
/// it the loss stays as it was).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct DelayStep {
    /// When the new delays apply [s]: after the client starts (the live
    /// relay), or run time (the offline link, `run.link.delay_steps`).
    pub at_s: f64,
    pub t1_s: f64,
    pub t2_s: f64,
    /// The new drop probability per datagram, each direction.
    pub loss: Option<f64>,
}

impl std::str::FromStr for DelayStep {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        let parts: Vec<&str> = text.split(':').collect();
        let (at, t1, t2, loss) = match parts.as_slice() {
            [at, t1, t2] => (*at, *t1, *t2, None),
            [at, t1, t2, l] => (*at, *t1, *t2, Some(*l)),
            _ => {
                return Err(format!(
                    "{text:?}: expected AT_S:T1_S:T2_S[:LOSS] (seconds after the client starts, \
                     then the new one-way delays, and the new loss)"
                ))
            }
        };
        let num = |what: &str, v: &str| -> Result<f64, String> {
            let x: f64 = v
                .trim()
                .parse()
                .map_err(|_| format!("{text:?}: {what} {v:?} is not a number"))?;
            if x.is_finite() && (0.0..=60.0).contains(&x) {
                Ok(x)
            } else {
                Err(format!(
                    "{text:?}: {what} {}: must be within 0..=60 s",
                    v.trim()
                ))
            }
        };
        let loss = match loss {
            None => None,
            Some(v) => {
                let x: f64 = v
                    .trim()
                    .parse()
                    .map_err(|_| format!("{text:?}: LOSS {v:?} is not a number"))?;
                if !(x.is_finite() && (0.0..1.0).contains(&x)) {
                    return Err(format!(
                        "{text:?}: LOSS {}: a fraction of the datagrams, 0 <= loss < 1",
                        v.trim()
                    ));
                }
                Some(x)
            }
        };
        Ok(DelayStep {
            at_s: num("AT_S", at)?,
            t1_s: num("T1_S", t1)?,
            t2_s: num("T2_S", t2)?,
            loss,
        })
    }
}

/// The outcome for one item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Decision<T = Instant> {
    Drop,
    Release {
        at: T,
        /// The release was pushed later than arrival + delay + jitter so the
        /// item does not overtake the previous one.
        order_held: bool,
    },
}

/// The per-direction decision state: seeded draws and the last release.
#[derive(Debug, Clone)]
pub struct Impairer<T = Instant> {
    loss_rng: ChaCha8Rng,
    jitter_rng: ChaCha8Rng,
    /// Keep arrival order (release times never decrease).
    fifo: bool,
    last_release: Option<T>,
}

impl<T: Stamp> Impairer<T> {
    pub fn new(seed: u64, dir: Dir, fifo: bool) -> Self {
        let (ls, js) = dir.streams();
        let rng = |stream| {
            let mut r = ChaCha8Rng::seed_from_u64(seed);
            r.set_stream(stream);
            r
        };
        Impairer {
            loss_rng: rng(ls),
            jitter_rng: rng(js),
            fifo,
            last_release: None,
        }
    }

    /// Decide for an item that arrived at `arrival`. `may_drop` is false for
    /// TCP (and for the end-of-stream mark), where loss never applies. One
    /// loss draw per item whenever loss > 0, so the k-th item's fate depends
    /// only on the seed and k.
    pub fn decide(&mut self, arrival: T, p: DirParams, may_drop: bool) -> Decision<T> {
        if may_drop && p.loss > 0.0 && self.loss_rng.random_bool(p.loss) {
            return Decision::Drop;
        }
        let jitter_s = if p.jitter_s > 0.0 {
            self.jitter_rng.random_range(-p.jitter_s..=p.jitter_s)
        } else {
            0.0
        };
        let hold_s = (p.delay_s + jitter_s).max(0.0);
        let mut at = arrival.after_s(hold_s);
        let mut order_held = false;
        if self.fifo {
            if let Some(last) = self.last_release {
                if last > at {
                    at = last;
                    order_held = true;
                }
            }
        }
        self.last_release = Some(self.last_release.map_or(at, |l| l.max(at)));
        Decision::Release { at, order_held }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(delay_s: f64, jitter_s: f64, loss: f64) -> DirParams {
        DirParams {
            delay_s,
            jitter_s,
            loss,
        }
    }

    #[test]
    fn fifo_never_releases_before_the_previous_item() {
        let t0 = Instant::now();
        let mut imp = Impairer::new(3, Dir::C2s, true);
        let mut last = t0;
        let mut held = 0;
        for k in 0..2000 {
            let arrival = t0 + Duration::from_micros(100 * k);
            match imp.decide(arrival, p(0.01, 0.005, 0.0), false) {
                Decision::Release { at, order_held } => {
                    assert!(at >= last, "item {k} overtakes");
                    assert!(at >= arrival + Duration::from_millis(5));
                    // Never later than the largest possible hold of any earlier item.
                    assert!(at <= arrival + Duration::from_millis(15));
                    held += order_held as usize;
                    last = at;
                }
                Decision::Drop => panic!("loss is 0"),
            }
        }
        // Arrivals 0.1 ms apart with +-5 ms of jitter: most items are held.
        assert!(held > 1000, "held {held}");
    }

    #[test]
    fn without_fifo_jitter_reorders_and_stays_within_bounds() {
        let t0 = Instant::now();
        let mut imp = Impairer::new(3, Dir::S2c, false);
        let mut overtakes = 0;
        let mut last = t0;
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for k in 0..2000 {
            let arrival = t0 + Duration::from_micros(100 * k);
            let Decision::Release { at, order_held } =
                imp.decide(arrival, p(0.01, 0.002, 0.0), true)
            else {
                panic!("loss is 0");
            };
            assert!(!order_held);
            overtakes += (at < last) as usize;
            last = at;
            let hold = (at - arrival).as_secs_f64();
            lo = lo.min(hold);
            hi = hi.max(hold);
        }
        assert!(overtakes > 100, "overtakes {overtakes}");
        assert!((0.008 - 1e-9..0.0081).contains(&lo), "min hold {lo}");
        assert!((0.0119..=0.012 + 1e-9).contains(&hi), "max hold {hi}");
    }

    #[test]
    fn jitter_larger_than_the_delay_never_gives_a_negative_hold() {
        let t0 = Instant::now();
        let mut imp = Impairer::new(1, Dir::C2s, false);
        let mut zero = 0;
        for _ in 0..1000 {
            let Decision::Release { at, .. } = imp.decide(t0, p(0.001, 0.003, 0.0), false) else {
                panic!()
            };
            assert!(at >= t0);
            zero += (at == t0) as usize;
        }
        // P(delay + jitter < 0) = 1/3.
        assert!((250..420).contains(&zero), "{zero}");
    }

    fn drops(seed: u64, n: usize, loss: f64, jitter_s: f64) -> Vec<bool> {
        let mut imp = Impairer::new(seed, Dir::C2s, true);
        let t0 = Instant::now();
        (0..n)
            .map(|_| imp.decide(t0, p(0.0, jitter_s, loss), true) == Decision::Drop)
            .collect()
    }

    #[test]
    fn loss_is_seeded_and_independent_of_jitter() {
        let a = drops(42, 10_000, 0.2, 0.0);
        assert_eq!(a, drops(42, 10_000, 0.2, 0.0));
        assert_eq!(a, drops(42, 10_000, 0.2, 0.003));
        assert_ne!(a, drops(43, 10_000, 0.2, 0.0));
        let n = a.iter().filter(|&&d| d).count();
        // Binomial(10000, 0.2): sd = 40; 5 sd.
        assert!((1800..2200).contains(&n), "{n}");
        assert!(drops(1, 1000, 1.0, 0.0).iter().all(|&d| d));
    }

    #[test]
    fn tcp_items_are_never_dropped() {
        let mut imp = Impairer::new(5, Dir::C2s, true);
        let t0 = Instant::now();
        for _ in 0..100 {
            assert_ne!(imp.decide(t0, p(0.0, 0.0, 1.0), false), Decision::Drop);
        }
    }

    #[test]
    fn bad_settings_name_their_flag() {
        let ok = LinkParams::default();
        let e = LinkParams { t1_s: -0.1, ..ok }.validate().unwrap_err();
        assert!(e.to_string().contains("--t1"), "{e}");
        let e = LinkParams {
            t2_s: f64::NAN,
            ..ok
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("--t2"), "{e}");
        let e = LinkParams {
            jitter_s: -1e-3,
            ..ok
        }
        .validate()
        .unwrap_err();
        assert!(e.to_string().contains("--jitter"), "{e}");
        let e = LinkParams { loss: 1.5, ..ok }.validate().unwrap_err();
        assert!(e.to_string().contains("--loss"), "{e}");
        let live = LiveParams::new(ok);
        assert!(live.set(LinkParams { loss: -0.1, ..ok }).is_err());
        assert_eq!(live.get(), ok);
        live.set(LinkParams { t1_s: 0.2, ..ok }).unwrap();
        assert_eq!(live.for_dir(Dir::C2s).delay_s, 0.2);
        assert_eq!(live.for_dir(Dir::S2c).delay_s, 0.0);
    }
}
