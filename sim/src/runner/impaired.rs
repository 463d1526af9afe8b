//! The offline link with the live relay's impairments (`teleop-sim link`,
//! `sim/src/relay`): per-message jitter, delay steps during the session and
//! Bernoulli loss, on virtual time, seeded (same seed, same run).
//!
//! Each message's fate is the relay's own decision ([`Impairer`], the same
//! draws for the same seed and message count): dropped (UDP only), or
//! released at send + the direction's delay at the send + a uniform jitter
//! draw, never before it was sent. Order is the relay's too: TCP keeps it
//! (a release is never before the previous one's); UDP keeps it unless
//! `run.link.reorder` (the relay's `--reorder`), and then a message may
//! overtake another. The receiver keeps the newest message by send order
//! and drops one older than it (late), as the sites' sequence filter does
//! (`protocol::link::seq`): a latest-value stream never goes back.
//!
//! With no impairment the runner keeps its constant delay line
//! ([`super::link::DelayChannel`]): the same run bit for bit as before.

use super::link::DelayChannel;
use super::RunError;
use crate::relay::impair::{Decision, DelayStep, Dir, DirParams, Impairer};
use crate::relay::Proto;
use std::cmp::Reverse;
use std::collections::BinaryHeap;
use teleop_common::safety::RoundTrip;

/// What the offline link does beyond a constant delay (`run.link.*`).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct LinkImpairment {
    /// Half-width of the uniform jitter added to each direction's delay [s]
    /// (`run.link.jitter_s`), as the relay's `--jitter`.
    pub jitter_s: f64,
    /// Probability that a message is lost, each direction
    /// (`run.link.loss`, UDP only), as the relay's `--loss`.
    pub loss: f64,
    /// `run.link.proto`: `tcp` (order kept, nothing lost) or `udp`.
    pub proto: Proto,
    /// `run.link.reorder` (UDP only): jitter may reorder messages; the
    /// receiver then drops the ones older than the newest it has.
    pub reorder: bool,
    /// `run.link.delay_steps`: `AT_S:T1_S:T2_S[,...]`, run time strictly
    /// increasing; from AT on, messages sent take the new delays.
    pub delay_steps: Vec<DelayStep>,
}

impl Default for LinkImpairment {
    fn default() -> Self {
        LinkImpairment {
            jitter_s: 0.0,
            loss: 0.0,
            proto: Proto::Tcp,
            reorder: false,
            delay_steps: Vec::new(),
        }
    }
}

/// The `run.link.*` keys, for messages.
pub const LINK_KEYS: [&str; 5] = [
    "run.link.jitter_s",
    "run.link.loss",
    "run.link.proto",
    "run.link.reorder",
    "run.link.delay_steps",
];

/// The largest delay the link takes one way [s] (the runner's bound too).
const MAX_DELAY_S: f64 = 10.0;

impl LinkImpairment {
    /// Anything beyond a constant delay.
    pub fn is_impaired(&self) -> bool {
        *self != LinkImpairment::default()
    }

    /// Set one `run.link.*` key; a bad value is named with its key.
    pub fn set(&mut self, key: &str, value: &str) -> Result<(), RunError> {
        let bad = |why: String| RunError::Setting {
            key: key.to_string(),
            why,
        };
        let v = value.trim();
        let num = |lo: f64, hi: f64, unit: &str| -> Result<f64, RunError> {
            v.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite() && (lo..=hi).contains(x))
                .ok_or_else(|| bad(format!("`{v}`: must be a number in [{lo}, {hi}]{unit}")))
        };
        match key {
            "run.link.jitter_s" => self.jitter_s = num(0.0, MAX_DELAY_S, " s")?,
            "run.link.loss" => self.loss = num(0.0, 1.0, "")?,
            "run.link.proto" => {
                self.proto = match v {
                    "tcp" => Proto::Tcp,
                    "udp" => Proto::Udp,
                    _ => return Err(bad(format!("`{v}` is not tcp or udp"))),
                }
            }
            "run.link.reorder" => {
                self.reorder = v
                    .parse::<bool>()
                    .map_err(|_| bad(format!("`{v}` is not true or false")))?
            }
            "run.link.delay_steps" => {
                let mut steps = Vec::new();
                for part in v.split(',').map(str::trim).filter(|p| !p.is_empty()) {
                    let st: DelayStep = part.parse().map_err(bad)?;
                    if st.loss.is_some() {
                        return Err(bad(format!(
                            "{part:?}: a step's LOSS is the live relay's (demo --delay-step); \
                             offline the loss is run.link.loss, for the whole run"
                        )));
                    }
                    if st.t1_s > MAX_DELAY_S || st.t2_s > MAX_DELAY_S {
                        return Err(bad(format!("{part:?}: a delay above {MAX_DELAY_S} s")));
                    }
                    if steps.last().is_some_and(|p: &DelayStep| p.at_s >= st.at_s) {
                        return Err(bad(format!("{part:?}: the steps' times must increase")));
                    }
                    steps.push(st);
                }
                self.delay_steps = steps;
            }
            _ => {
                return Err(bad(format!(
                    "unknown link setting (known: {})",
                    LINK_KEYS.join(", ")
                )))
            }
        }
        Ok(())
    }

    /// What no single key can check: loss and reordering are UDP's (the
    /// relay refuses them on TCP too).
    pub fn check(&self) -> Result<(), RunError> {
        if self.proto == Proto::Tcp && self.loss > 0.0 {
            return Err(RunError::Setting {
                key: "run.link.loss".into(),
                why: "TCP loses nothing (a lost segment is resent): set run.link.proto=udp".into(),
            });
        }
        if self.proto == Proto::Tcp && self.reorder {
            return Err(RunError::Setting {
                key: "run.link.reorder".into(),
                why: "a TCP byte stream is never reordered: set run.link.proto=udp".into(),
            });
        }
        Ok(())
    }

    /// The largest round trip the link can take [s]: the longest pair of
    /// delays of the session plus the jitter each way. What the runner
    /// certifies the session for, as a handshake does for the bound a
    /// link declares; t1_s + t2_s without impairment.
    pub fn worst_round_trip_s(&self, t1_s: f64, t2_s: f64) -> f64 {
        let pairs =
            std::iter::once(t1_s + t2_s).chain(self.delay_steps.iter().map(|s| s.t1_s + s.t2_s));
        pairs.fold(0.0, f64::max) + 2.0 * self.jitter_s
    }
}

/// The delays of one direction over the session: from `at_ns` on, `delay_s`.
#[derive(Debug, Clone)]
struct DelaySchedule {
    /// (site clock [ns], delay [s]), from the session's start, increasing.
    steps: Vec<(u64, f64)>,
}

impl DelaySchedule {
    #[inline]
    fn at(&self, t_ns: u64) -> f64 {
        let k = self.steps.partition_point(|&(at, _)| at <= t_ns);
        self.steps[k.saturating_sub(1)].1
    }
}

/// What one direction did with its messages.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize)]
pub struct LinkCounts {
    pub sent: u64,
    /// Lost on the way (UDP loss).
    pub lost: u64,
    /// Arrived after a newer one, dropped by the receiver.
    pub late: u64,
    /// Released later than its own delay so as not to overtake (TCP, UDP
    /// without reordering).
    pub order_held: u64,
}

/// A message on the impaired line: ordered by release, then send order.
#[derive(Debug, Clone, Copy)]
struct InFlight<T> {
    at_ns: u64,
    seq: u64,
    sent_ns: u64,
    echo: Option<Echo>,
    value: T,
}

/// The newest message of the other direction the sender had received when
/// it sent: its send and arrival times [ns]. What the live header's echo
/// carries, so that the receiver measures the round trip (DESIGN eq. 8.1).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Echo {
    pub sent_ns: u64,
    pub arrival_ns: u64,
}

/// One direction of the impaired link on virtual time.
#[derive(Debug, Clone)]
pub struct ImpairedChannel<T: Copy> {
    impairer: Impairer<u64>,
    schedule: DelaySchedule,
    jitter_s: f64,
    loss: f64,
    /// Release instants by index into `slots`.
    heap: BinaryHeap<Reverse<(u64, u64, usize)>>,
    slots: Vec<Option<InFlight<T>>>,
    free: Vec<usize>,
    next_seq: u64,
    /// The newest message taken (by send order).
    latest: Option<InFlight<T>>,
    counts: LinkCounts,
}

impl<T: Copy> ImpairedChannel<T> {
    fn new(
        seed: u64,
        dir: Dir,
        link: &LinkImpairment,
        delay_s: f64,
        session_start_ns: u64,
        send_period_ns: u64,
    ) -> Self {
        let mut steps = vec![(0, delay_s)];
        for st in &link.delay_steps {
            let d = match dir {
                Dir::C2s => st.t1_s,
                Dir::S2c => st.t2_s,
            };
            steps.push((session_start_ns + (st.at_s * 1e9).round() as u64, d));
        }
        let longest = steps.iter().map(|s| s.1).fold(0.0, f64::max) + link.jitter_s;
        let in_flight = (longest * 1e9 / send_period_ns.max(1) as f64) as usize + 2;
        let fifo = link.proto == Proto::Tcp || !link.reorder;
        ImpairedChannel {
            impairer: Impairer::new(seed, dir, fifo),
            schedule: DelaySchedule { steps },
            jitter_s: link.jitter_s,
            loss: if link.proto == Proto::Udp {
                link.loss
            } else {
                0.0
            },
            heap: BinaryHeap::with_capacity(in_flight),
            slots: Vec::with_capacity(in_flight),
            free: Vec::with_capacity(in_flight),
            next_seq: 0,
            latest: None,
            counts: LinkCounts::default(),
        }
    }

    fn send(&mut self, now_ns: u64, value: T, echo: Option<Echo>) {
        self.counts.sent += 1;
        let p = DirParams {
            delay_s: self.schedule.at(now_ns),
            jitter_s: self.jitter_s,
            loss: self.loss,
        };
        let (at_ns, order_held) = match self.impairer.decide(now_ns, p, self.loss > 0.0) {
            Decision::Drop => {
                self.counts.lost += 1;
                return;
            }
            Decision::Release { at, order_held } => (at, order_held),
        };
        self.counts.order_held += u64::from(order_held);
        let m = InFlight {
            at_ns,
            seq: self.next_seq,
            sent_ns: now_ns,
            echo,
            value,
        };
        self.next_seq += 1;
        let slot = match self.free.pop() {
            Some(i) => {
                self.slots[i] = Some(m);
                i
            }
            None => {
                self.slots.push(Some(m));
                self.slots.len() - 1
            }
        };
        self.heap.push(Reverse((at_ns, m.seq, slot)));
    }

    fn receive(&mut self, now_ns: u64, mut each: impl FnMut(T, u64)) -> Option<T> {
        while let Some(&Reverse((at, _, slot))) = self.heap.peek() {
            if at > now_ns {
                break;
            }
            self.heap.pop();
            let Some(m) = self.slots[slot].take() else {
                continue;
            };
            self.free.push(slot);
            if self.latest.is_some_and(|l| l.seq > m.seq) {
                // Out of order: not the held value, but the playout takes
                // it by its send time (the live tap hands it on too).
                self.counts.late += 1;
            } else {
                self.latest = Some(m);
            }
            each(m.value, m.at_ns);
        }
        self.latest.map(|m| m.value)
    }
}

/// One direction of the offline link: the constant delay line, or the
/// impaired one.
#[derive(Debug, Clone)]
pub enum Channel<T: Copy> {
    Constant(DelayChannel<T>),
    /// Boxed: the constant line, the default, stays small and inline.
    Impaired(Box<ImpairedChannel<T>>),
}

impl<T: Copy> Channel<T> {
    /// The constant line when `link` is not impaired, else the impaired
    /// one starting its delay steps at the session's start (site clock).
    pub fn new(
        link: &LinkImpairment,
        seed: u64,
        dir: Dir,
        delay_s: f64,
        session_start_ns: u64,
        send_period_ns: u64,
    ) -> Self {
        if link.is_impaired() {
            Channel::Impaired(Box::new(ImpairedChannel::new(
                seed,
                dir,
                link,
                delay_s,
                session_start_ns,
                send_period_ns,
            )))
        } else {
            Channel::Constant(DelayChannel::new(
                (delay_s * 1e9).round() as u64,
                send_period_ns,
            ))
        }
    }

    /// Put `value` on the line at `now_ns`, echoing `echo` (impaired only:
    /// the constant line's round trip is T1 + T2).
    #[inline]
    pub fn send(&mut self, now_ns: u64, value: T, echo: Option<Echo>) {
        match self {
            Channel::Constant(c) => c.send(now_ns, value),
            Channel::Impaired(c) => c.send(now_ns, value, echo),
        }
    }

    /// Take what has arrived by `now_ns`; the newest value (held).
    #[inline]
    pub fn receive(&mut self, now_ns: u64) -> Option<T> {
        self.receive_each(now_ns, |_, _| {})
    }

    /// [`Channel::receive`], handing `each` every value taken in (with its
    /// arrival [ns]) in the order the receiver takes them: what a live
    /// loop's tap sees, a burst included, and those that came out of order
    /// (not the held value: the playout places them by their send time).
    #[inline]
    pub fn receive_each(&mut self, now_ns: u64, each: impl FnMut(T, u64)) -> Option<T> {
        match self {
            Channel::Constant(c) => c.receive_each(now_ns, each),
            Channel::Impaired(c) => c.receive(now_ns, each),
        }
    }

    /// When the newest value held arrived [ns].
    #[inline]
    pub fn latest_arrival_ns(&self) -> Option<u64> {
        match self {
            Channel::Constant(c) => c.latest_arrival_ns(),
            Channel::Impaired(c) => c.latest.map(|m| m.at_ns),
        }
    }

    /// The newest value's send and arrival, for the other direction's echo
    /// (None on the constant line, which needs none).
    #[inline]
    pub fn echo(&self) -> Option<Echo> {
        match self {
            Channel::Constant(_) => None,
            Channel::Impaired(c) => c.latest.map(|m| Echo {
                sent_ns: m.sent_ns,
                arrival_ns: m.at_ns,
            }),
        }
    }

    /// The round trip the newest value measures at its receiver: on the
    /// constant line T1 + T2 (`constant_rtt_s`) at each arrival; on the
    /// impaired one its own delay plus that of the message it echoes,
    /// without the peer's hold between the two (DESIGN eq. 8.1), None
    /// until it echoes one.
    #[inline]
    pub fn round_trip(&self, constant_rtt_s: f64) -> Option<RoundTrip> {
        match self {
            Channel::Constant(c) => c.latest_arrival_ns().map(|a| RoundTrip {
                rtt_s: constant_rtt_s,
                measured_at_s: a as f64 * 1e-9,
                echo_sent_at_s: a as f64 * 1e-9 - constant_rtt_s,
            }),
            Channel::Impaired(c) => {
                let m = c.latest?;
                let e = m.echo?;
                Some(RoundTrip {
                    rtt_s: ((m.at_ns - m.sent_ns) + (e.arrival_ns - e.sent_ns)) as f64 * 1e-9,
                    measured_at_s: m.at_ns as f64 * 1e-9,
                    echo_sent_at_s: e.sent_ns as f64 * 1e-9,
                })
            }
        }
    }

    /// The constant line's delay; None on the impaired one.
    pub fn constant_delay_ns(&self) -> Option<u64> {
        match self {
            Channel::Constant(c) => Some(c.delay_ns()),
            Channel::Impaired(_) => None,
        }
    }

    /// What the impaired line did with its messages (None: constant).
    pub fn counts(&self) -> Option<LinkCounts> {
        match self {
            Channel::Constant(_) => None,
            Channel::Impaired(c) => Some(c.counts),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn link(jitter_s: f64, loss: f64, proto: Proto, reorder: bool) -> LinkImpairment {
        LinkImpairment {
            jitter_s,
            loss,
            proto,
            reorder,
            delay_steps: Vec::new(),
        }
    }

    /// Send k at k * 100 us for `n` messages; what arrives by each send.
    fn run(c: &mut Channel<u64>, n: u64) -> Vec<Option<u64>> {
        (0..n)
            .map(|k| {
                c.send(k * 100_000, k, None);
                c.receive(k * 100_000)
            })
            .collect()
    }

    #[test]
    fn an_unimpaired_link_is_the_constant_delay_line() {
        let l = LinkImpairment::default();
        assert!(!l.is_impaired());
        let c: Channel<u64> = Channel::new(&l, 1, Dir::C2s, 0.0003, 0, 100_000);
        assert_eq!(c.constant_delay_ns(), Some(300_000));
        assert_eq!(l.worst_round_trip_s(0.1, 0.2), 0.1 + 0.2);
    }

    #[test]
    fn same_seed_same_fate_and_the_receiver_never_goes_back() {
        let l = link(0.002, 0.1, Proto::Udp, true);
        let mut a: Channel<u64> = Channel::new(&l, 7, Dir::S2c, 0.005, 0, 100_000);
        let mut b: Channel<u64> = Channel::new(&l, 7, Dir::S2c, 0.005, 0, 100_000);
        let (ra, rb) = (run(&mut a, 20_000), run(&mut b, 20_000));
        assert_eq!(ra, rb);
        let mut c: Channel<u64> = Channel::new(&l, 8, Dir::S2c, 0.005, 0, 100_000);
        assert_ne!(ra, run(&mut c, 20_000));
        // Held values never decrease (late ones dropped), and are at least
        // 3 ms old (5 ms - 2 ms of jitter).
        let mut last = 0;
        for (k, v) in ra.iter().enumerate() {
            if let Some(v) = *v {
                assert!(v >= last, "went back at {k}");
                assert!((k as u64).saturating_sub(v) >= 30, "{v} at {k}: too fresh");
                last = v;
            }
        }
        let n = a.counts().unwrap();
        assert_eq!(n.sent, 20_000);
        // Binomial(20000, 0.1): sd 42; 6 sd.
        assert!((1750..2250).contains(&n.lost), "{n:?}");
        // +-2 ms of jitter on messages 0.1 ms apart: most overtake.
        assert!(n.late > 5000, "{n:?}");
        assert_eq!(n.order_held, 0);
    }

    #[test]
    fn tcp_keeps_order_and_loses_nothing() {
        let l = link(0.002, 0.0, Proto::Tcp, false);
        let mut a: Channel<u64> = Channel::new(&l, 3, Dir::C2s, 0.005, 0, 100_000);
        run(&mut a, 10_000);
        let n = a.counts().unwrap();
        assert_eq!((n.sent, n.lost, n.late), (10_000, 0, 0));
        assert!(n.order_held > 1000, "{n:?}");
    }

    #[test]
    fn a_delay_step_applies_to_what_is_sent_after_it() {
        let mut l = LinkImpairment::default();
        l.set("run.link.delay_steps", "0.01:0.05:0.002").unwrap();
        let mut m2s: Channel<u64> = Channel::new(&l, 1, Dir::C2s, 0.001, 0, 100_000);
        let got = run(&mut m2s, 1000);
        // Before the step, 1 ms old (10 sends); after 10 ms + 1 ms the
        // last message before the step is held until those after it arrive
        // at 10 ms + 50 ms.
        assert_eq!(got[50], Some(40));
        assert_eq!(got[150], Some(99));
        assert_eq!(got[599], Some(99));
        assert_eq!(got[600], Some(100));
        assert_eq!(got[999], Some(499));
        assert!((l.worst_round_trip_s(0.001, 0.001) - 0.052).abs() < 1e-12);
    }

    #[test]
    fn the_round_trip_is_the_two_delays_without_the_peers_hold() {
        let l = link(0.0, 0.0, Proto::Udp, false);
        let mut s2m: Channel<u64> = Channel::new(&l, 1, Dir::S2c, 0.003, 0, 100_000);
        let mut m2s: Channel<u64> = Channel::new(&l, 1, Dir::C2s, 0.002, 0, 100_000);
        s2m.send(0, 0, None);
        s2m.receive(3_000_000);
        // The master sends 1 ms after it heard the slave.
        m2s.send(4_000_000, 0, s2m.echo());
        assert!(m2s.round_trip(9.0).is_none());
        m2s.receive(6_000_000);
        let r = m2s.round_trip(9.0).unwrap();
        assert!((r.rtt_s - 0.005).abs() < 1e-12, "{r:?}");
        assert_eq!(r.echo_sent_at_s, 0.0);
        assert!((r.measured_at_s - 0.006).abs() < 1e-12);
    }

    #[test]
    fn bad_settings_name_their_key() {
        let mut l = LinkImpairment::default();
        for (k, v) in [
            ("run.link.jitter_s", "-1"),
            ("run.link.loss", "1.5"),
            ("run.link.proto", "sctp"),
            ("run.link.reorder", "yes"),
            ("run.link.delay_steps", "1:0.1"),
            ("run.link.delay_steps", "2:0.1:0.1,1:0.2:0.2"),
            ("run.link.nope", "1"),
        ] {
            let e = l.set(k, v).unwrap_err().to_string();
            assert!(e.contains(k), "{e}");
        }
        l.set("run.link.loss", "0.02").unwrap();
        let e = l.check().unwrap_err().to_string();
        assert!(e.contains("run.link.loss") && e.contains("udp"), "{e}");
        l.set("run.link.proto", "udp").unwrap();
        l.check().unwrap();
    }
}
