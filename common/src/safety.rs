//! The slave's safety supervisor: Idle -> Engaged -> Hold, with each cause
//! recorded. Back to Engaged only through a new handshake ([`Supervisor::engage`]).
//! While the site parks the stage on its own reference (no session, no
//! link) the supervisor is Idle but armed with [`ParkedLimits`]: force,
//! travel and non-finite input hold; there is no watchdog and no delay
//! check, because there is no link to watch.
//!
//! Pure and clock-injected: every input carries its time, so the watchdog and
//! the delay-excess window are tested without sleeping. The supervisor only
//! decides; what Hold does to the stage (a bounded ramp to the safe position)
//! is the slave site's business.
//!
//! The delay check (DESIGN §10, eqs. 10.6, 10.9, 10.10) compares with T
//! what the certificate compares with T: the measured network round trip
//! plus the exchange's sample-and-hold ([`loop_delay_s`]). A round trip that has not
//! been measured afresh for the watchdog time counts as above T. It holds
//! when the time above T over a sliding window exceeds a fraction of the
//! window ([`ExcessWindow`]), so neither one good sample nor a link above T
//! only most of the time escapes it.

use crate::protocol::handshake::loop_delay_s;
use crate::protocol::messages::{Header, HoldCause, ServerState};

/// Limits the supervisor enforces while engaged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupervisorParams {
    /// No master message for this long holds [s]; also how long a round
    /// trip counts as measured after its measurement.
    pub watchdog_s: f64,
    /// The delay-excess window W [s] (eq. 10.10).
    pub delay_excess_window_s: f64,
    /// Hold when the time above T within W exceeds this fraction of W [-].
    pub delay_excess_fraction: f64,
    /// The round trip the handshake certified, T [s].
    pub certified_delay_s: f64,
    /// The exchange's sample-and-hold the certificate counts in T [s]
    /// (`Pair::exchange_hold_delay_s`).
    pub exchange_hold_delay_s: f64,
    /// |Fe| above this holds [N].
    pub force_limit_n: f64,
    /// Position or reference outside this range holds [m].
    pub travel_min_m: f64,
    pub travel_max_m: f64,
}

/// Limits the supervisor enforces while the site parks the stage (Idle,
/// no link): the checks that do not need a session.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ParkedLimits {
    /// |Fe| above this holds [N].
    pub force_limit_n: f64,
    /// Position or reference outside this range holds [m]. Below the
    /// engaged travel: a fresh stage rests at 0 V, 0 m.
    pub travel_min_m: f64,
    pub travel_max_m: f64,
}

/// A measurement of the network round trip (eq. 8.1) and when it was made.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RoundTrip {
    /// Measured round trip, without the peer's hold [s].
    pub rtt_s: f64,
    /// When the message that measured it arrived [s].
    pub measured_at_s: f64,
    /// When the slave sent the message it echoes [s, the slave's clock]:
    /// the newest slave message the master has heard.
    pub echo_sent_at_s: f64,
}

/// The latest fresh round trip from the master's headers. A header counts
/// only when it echoes a slave message newer than the last one counted: a
/// master that no longer hears the slave keeps echoing the same old message,
/// and its round trip (eq. 8.1 subtracts the growing hold) would look fine
/// while the force it renders grows old.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct RoundTripTracker {
    latest: Option<RoundTrip>,
    last_echo_s: Option<f64>,
}

impl RoundTripTracker {
    /// A master message with `header` arrived at `received_at_s`.
    pub fn on_message(&mut self, header: &Header, received_at_s: f64) {
        let (Some(echo), Some(rtt_s)) = (header.echo_peer_sent_at_s, header.rtt_s(received_at_s))
        else {
            return;
        };
        if self.last_echo_s.is_none_or(|last| echo > last) {
            self.last_echo_s = Some(echo);
            self.latest = Some(RoundTrip {
                rtt_s,
                measured_at_s: received_at_s,
                echo_sent_at_s: echo,
            });
        }
    }

    pub fn latest(&self) -> Option<RoundTrip> {
        self.latest
    }
}

/// What the supervisor looks at, once per slave sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupervisorInputs {
    pub now_s: f64,
    /// When the last accepted master message arrived [s], if any.
    pub last_master_rx_s: Option<f64>,
    /// The client's liveliness token is present.
    pub peer_alive: bool,
    /// The latest fresh round-trip measurement, if any
    /// ([`RoundTripTracker`]).
    pub round_trip: Option<RoundTrip>,
    /// Measured needle force [N].
    pub force_n: f64,
    /// Measured stage position [m].
    pub position_m: f64,
    /// The reference the slave would follow [m].
    pub reference_m: f64,
}

/// Time bins of [`ExcessWindow`]: W is covered in W/EXCESS_BINS steps.
pub const EXCESS_BINS: usize = 32;

/// The time the delay was above T within the last W seconds (DESIGN §10,
/// eq. 10.10), kept in a fixed ring of time bins of width W/EXCESS_BINS: no
/// allocation, O(1) per sample (a sample after a stall clears at most the
/// whole ring). Each sample's interval since the previous one counts as
/// above T when the sample is, split exactly across bin boundaries.
///
/// Exactly what [`ExcessWindow::above_s`] is: the time above T since the
/// start of the bin that began EXCESS_BINS bins before the current one, so
/// over the last W plus the current bin's elapsed part (between W and
/// W + W/EXCESS_BINS): never less than the time above T over the last W,
/// at most one bin more. Time before [`ExcessWindow::reset`] counts as
/// below T.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ExcessWindow {
    bin_s: f64,
    /// Time above T in each bin [s]; `current` is the bin holding now.
    bins: [f64; EXCESS_BINS + 1],
    current: usize,
    current_start_s: f64,
    last_s: f64,
    /// Sum of `bins` [s] (summed afresh at each new bin: no drift).
    above_s: f64,
}

impl ExcessWindow {
    pub fn new(window_s: f64, now_s: f64) -> Self {
        ExcessWindow {
            bin_s: window_s / EXCESS_BINS as f64,
            bins: [0.0; EXCESS_BINS + 1],
            current: 0,
            current_start_s: now_s,
            last_s: now_s,
            above_s: 0.0,
        }
    }

    /// Empty, starting at `now_s`.
    pub fn reset(&mut self, window_s: f64, now_s: f64) {
        *self = ExcessWindow::new(window_s, now_s);
    }

    /// The window's length W [s].
    pub fn window_s(&self) -> f64 {
        self.bin_s * EXCESS_BINS as f64
    }

    /// Time above T within the window (see the type's doc) [s].
    pub fn above_s(&self) -> f64 {
        self.above_s
    }

    /// A sample at `now_s`: the time since the previous one was above T or
    /// not. A sample earlier than the previous one adds nothing.
    pub fn step(&mut self, now_s: f64, above: bool) {
        // Also refuses a NaN time.
        if now_s.partial_cmp(&self.last_s) != Some(std::cmp::Ordering::Greater) {
            return;
        }
        if !(self.bin_s > 0.0 && self.bin_s.is_finite()) {
            // No window (the config refuses one; this only keeps the loop
            // below finite): any time above T is too much.
            self.above_s = if above { f64::INFINITY } else { 0.0 };
            self.last_s = now_s;
            return;
        }
        // After a stall longer than the ring, every bin but the last few
        // lies inside it: skip to those.
        let ring_s = self.bin_s * (EXCESS_BINS + 1) as f64;
        if now_s - self.current_start_s > 2.0 * ring_s {
            let skip =
                ((now_s - self.current_start_s) / self.bin_s).floor() - (EXCESS_BINS + 1) as f64;
            self.current_start_s += skip * self.bin_s;
            self.last_s = self.last_s.max(self.current_start_s);
            self.bins = [0.0; EXCESS_BINS + 1];
            self.above_s = 0.0;
        }
        let mut from = self.last_s;
        while now_s > self.current_start_s + self.bin_s {
            let end = self.current_start_s + self.bin_s;
            if above {
                self.bins[self.current] += end - from;
            }
            from = end;
            self.current = (self.current + 1) % (EXCESS_BINS + 1);
            self.bins[self.current] = 0.0;
            self.current_start_s = end;
            self.above_s = self.bins.iter().sum();
        }
        if above {
            self.bins[self.current] += now_s - from;
            self.above_s += now_s - from;
        }
        self.last_s = now_s;
    }
}

#[derive(Debug, Clone)]
pub struct Supervisor {
    params: SupervisorParams,
    state: ServerState,
    cause: Option<HoldCause>,
    engaged_at_s: f64,
    excess: ExcessWindow,
    /// Idle and parking: the limits that apply.
    parked: Option<ParkedLimits>,
    /// The limits that still apply in this Hold (eq. 10.13): those of the
    /// state it came from.
    hold_limits: ParkedLimits,
    /// The check tripping at the last Hold sample (eq. 10.13).
    hold_tripping: Option<HoldCause>,
    /// Alarms in Hold so far (eq. 10.13).
    hold_alarms: u64,
    transitions: TransitionLog,
}

/// One change of the supervisor's state: (time [s], new state, cause).
pub type Transition = (f64, ServerState, Option<HoldCause>);

/// The last [`TransitionLog::CAPACITY`] transitions in a fixed ring, and
/// how many there were: the supervisor runs on the loop thread, which
/// never allocates, however many sessions come and go. The record on disk
/// keeps every transition.
#[derive(Debug, Clone)]
pub struct TransitionLog {
    ring: [Transition; TransitionLog::CAPACITY],
    total: u64,
}

impl TransitionLog {
    pub const CAPACITY: usize = 64;

    fn new() -> Self {
        Self {
            ring: [(0.0, ServerState::Idle, None); Self::CAPACITY],
            total: 0,
        }
    }

    fn push(&mut self, t: Transition) {
        self.ring[(self.total % Self::CAPACITY as u64) as usize] = t;
        self.total = self.total.saturating_add(1);
    }

    /// Transitions since the start.
    pub fn total(&self) -> u64 {
        self.total
    }

    /// The kept transitions, oldest first.
    pub fn iter(&self) -> impl Iterator<Item = &Transition> + '_ {
        let n = self.total.min(Self::CAPACITY as u64) as usize;
        let first = (self.total - n as u64) as usize;
        (first..first + n).map(move |k| &self.ring[k % Self::CAPACITY])
    }
}

impl Supervisor {
    pub fn new(params: SupervisorParams) -> Self {
        Supervisor {
            params,
            state: ServerState::Idle,
            cause: None,
            engaged_at_s: 0.0,
            excess: ExcessWindow::new(params.delay_excess_window_s, 0.0),
            parked: None,
            hold_limits: ParkedLimits {
                force_limit_n: params.force_limit_n,
                travel_min_m: params.travel_min_m,
                travel_max_m: params.travel_max_m,
            },
            hold_tripping: None,
            hold_alarms: 0,
            transitions: TransitionLog::new(),
        }
    }

    pub fn state(&self) -> ServerState {
        self.state
    }
    pub fn cause(&self) -> Option<HoldCause> {
        self.cause
    }
    pub fn params(&self) -> &SupervisorParams {
        &self.params
    }
    pub fn transitions(&self) -> &TransitionLog {
        &self.transitions
    }
    /// Checks that started to trip in Hold so far (eq. 10.13).
    pub fn hold_alarms(&self) -> u64 {
        self.hold_alarms
    }
    /// The delay-excess window of the session (eq. 10.10).
    pub fn excess(&self) -> &ExcessWindow {
        &self.excess
    }
    /// Idle and armed with the parked limits.
    pub fn is_parked(&self) -> bool {
        self.state == ServerState::Idle && self.parked.is_some()
    }
    /// The travel the current checks allow [m]: the parked limits while
    /// parked, the session's otherwise.
    pub fn travel_m(&self) -> (f64, f64) {
        match self.parked {
            Some(p) if self.state == ServerState::Idle => (p.travel_min_m, p.travel_max_m),
            _ => (self.params.travel_min_m, self.params.travel_max_m),
        }
    }

    /// The site drives the stage on its own reference (no session): stay
    /// Idle, checking `limits`. Ignored outside Idle (a Hold is left only
    /// through a new handshake).
    pub fn park(&mut self, limits: ParkedLimits) {
        if self.state == ServerState::Idle {
            self.parked = Some(limits);
        }
    }

    /// A handshake was accepted: engage with the limits it certified.
    pub fn engage(&mut self, now_s: f64, params: SupervisorParams) {
        self.params = params;
        self.engaged_at_s = now_s;
        self.excess.reset(params.delay_excess_window_s, now_s);
        self.parked = None;
        self.set(now_s, ServerState::Engaged, None);
    }

    /// Hold now for an outside reason (operator request, shutdown, bad input,
    /// a lost liveliness token seen by the async side). Engaged or parked
    /// holds; plain Idle (nothing drives the stage) has nothing to hold.
    pub fn hold(&mut self, now_s: f64, cause: HoldCause) {
        if self.state == ServerState::Engaged || self.is_parked() {
            // `set` reads the parked limits, for the Hold's own checks.
            self.set(now_s, ServerState::Hold, Some(cause));
            self.parked = None;
        }
    }

    /// Back to Idle (the session ended while holding).
    pub fn release(&mut self, now_s: f64) {
        self.parked = None;
        if self.state != ServerState::Idle {
            self.set(now_s, ServerState::Idle, None);
        }
    }

    /// One sample: check every limit; the first that trips decides the cause.
    pub fn step(&mut self, i: &SupervisorInputs) -> ServerState {
        if let (ServerState::Idle, Some(p)) = (self.state, self.parked) {
            if let Some(c) = local_cause(i, p.force_limit_n, p.travel_min_m, p.travel_max_m) {
                self.set(i.now_s, ServerState::Hold, Some(c));
                self.parked = None;
            }
            return self.state;
        }
        if self.state != ServerState::Engaged {
            return self.state;
        }
        let p = &self.params;
        // Engagement starts the watchdog even before the first message.
        let last_rx = i
            .last_master_rx_s
            .unwrap_or(self.engaged_at_s)
            .max(self.engaged_at_s);
        let cause = if let Some(c) = local_cause(i, p.force_limit_n, p.travel_min_m, p.travel_max_m)
        {
            Some(c)
        } else if !i.peer_alive {
            Some(HoldCause::PeerLost)
        } else if i.now_s - last_rx > p.watchdog_s {
            Some(HoldCause::Watchdog)
        } else if self.echo_stale(i) {
            Some(HoldCause::EchoStale)
        } else {
            self.delay_excess(i)
        };
        if let Some(c) = cause {
            self.set(i.now_s, ServerState::Hold, Some(c));
        }
        self.state
    }

    /// In Hold, the checks on what the slave measures and follows still run
    /// (eq. 10.13), with the limits of the state the Hold came from. The
    /// retraction goes on (moving toward the safe position is what the
    /// checks ask for; a non-finite input already keeps the voltage where
    /// it is), but a check that starts to trip is an alarm: recorded as a
    /// transition Hold -> Hold with its cause, which becomes the Hold's
    /// cause, counted, and returned. Edge-triggered: the check that caused
    /// the Hold, still tripping, is no new alarm; the same check tripping
    /// again after it cleared is. Outside Hold: None.
    pub fn check_in_hold(&mut self, i: &SupervisorInputs) -> Option<HoldCause> {
        if self.state != ServerState::Hold {
            return None;
        }
        let l = self.hold_limits;
        let c = local_cause(i, l.force_limit_n, l.travel_min_m, l.travel_max_m);
        let new = c.filter(|c| self.hold_tripping != Some(*c));
        self.hold_tripping = c;
        if let Some(c) = new {
            self.hold_alarms = self.hold_alarms.saturating_add(1);
            self.set(i.now_s, ServerState::Hold, Some(c));
        }
        new
    }

    /// Eq. 10.11 at the slave: the newest master message echoes no slave
    /// message sent within the watchdog time before it arrived (counted
    /// from engagement while the session has none): the master still
    /// talks but hears nothing. A master that went silent is the
    /// watchdog's (10.5), not this.
    fn echo_stale(&self, i: &SupervisorInputs) -> bool {
        let Some(rx_s) = i.last_master_rx_s.filter(|&r| r >= self.engaged_at_s) else {
            return false;
        };
        let heard_s = i
            .round_trip
            .filter(|m| m.measured_at_s >= self.engaged_at_s)
            .map_or(self.engaged_at_s, |m| {
                m.echo_sent_at_s.max(self.engaged_at_s)
            });
        rx_s - heard_s > self.params.watchdog_s
    }

    /// Eq. 10.6: the window's time above T against the fraction of W.
    fn delay_excess(&mut self, i: &SupervisorInputs) -> Option<HoldCause> {
        let above = self.delay_above(i);
        self.excess.step(i.now_s, above);
        let p = &self.params;
        (self.excess.above_s() > p.delay_excess_fraction * p.delay_excess_window_s)
            .then_some(HoldCause::DelayAboveCertified)
    }

    /// The delay compared with T is above it (eq. 10.9): the latest fresh
    /// measurement of this session through the certificate's formula. A
    /// session without one for longer than the watchdog holds on its stale
    /// echo (10.11) or on the watchdog (10.5): a measurement is never older
    /// than the echo it measured.
    fn delay_above(&self, i: &SupervisorInputs) -> bool {
        let p = &self.params;
        i.round_trip
            .filter(|m| m.measured_at_s >= self.engaged_at_s)
            .is_some_and(|m| loop_delay_s(m.rtt_s, p.exchange_hold_delay_s) > p.certified_delay_s)
    }

    fn set(&mut self, now_s: f64, state: ServerState, cause: Option<HoldCause>) {
        if state == ServerState::Hold && self.state != ServerState::Hold {
            // The limits of the state this Hold comes from go on applying.
            self.hold_limits = match self.parked {
                Some(p) if self.state == ServerState::Idle => p,
                _ => ParkedLimits {
                    force_limit_n: self.params.force_limit_n,
                    travel_min_m: self.params.travel_min_m,
                    travel_max_m: self.params.travel_max_m,
                },
            };
            // The check that caused this Hold is no new alarm in it.
            self.hold_tripping = cause;
        }
        self.state = state;
        self.cause = cause;
        self.transitions.push((now_s, state, cause));
    }
}

/// The checks on what the slave measures and follows, parked or engaged:
/// non-finite input, force, travel.
fn local_cause(
    i: &SupervisorInputs,
    force_limit_n: f64,
    travel_min_m: f64,
    travel_max_m: f64,
) -> Option<HoldCause> {
    if !i.force_n.is_finite() || !i.position_m.is_finite() || !i.reference_m.is_finite() {
        Some(HoldCause::BadInput)
    } else if i.force_n.abs() > force_limit_n {
        Some(HoldCause::ForceLimit)
    } else if !(travel_min_m..=travel_max_m).contains(&i.position_m)
        || !(travel_min_m..=travel_max_m).contains(&i.reference_m)
    {
        Some(HoldCause::PositionLimit)
    } else {
        None
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn params() -> SupervisorParams {
        SupervisorParams {
            watchdog_s: 0.02,
            delay_excess_window_s: 1.0,
            delay_excess_fraction: 0.25,
            certified_delay_s: 0.01,
            exchange_hold_delay_s: 0.0022,
            force_limit_n: 0.02,
            travel_min_m: 1e-6,
            travel_max_m: 99e-6,
        }
    }

    fn ok_inputs(now_s: f64) -> SupervisorInputs {
        SupervisorInputs {
            now_s,
            last_master_rx_s: Some(now_s),
            peer_alive: true,
            round_trip: Some(RoundTrip {
                rtt_s: 0.001,
                measured_at_s: now_s,
                echo_sent_at_s: now_s - 0.001,
            }),
            force_n: 0.001,
            position_m: 50e-6,
            reference_m: 50e-6,
        }
    }

    fn engaged() -> Supervisor {
        let mut s = Supervisor::new(params());
        s.engage(0.0, params());
        s
    }

    #[test]
    fn stays_engaged_while_all_is_well() {
        let mut s = engaged();
        for k in 0..1000 {
            assert_eq!(s.step(&ok_inputs(k as f64 * 1e-4)), ServerState::Engaged);
        }
    }

    #[test]
    fn watchdog_trips_after_its_time_and_not_before() {
        let mut s = engaged();
        let mut i = ok_inputs(0.0);
        i.last_master_rx_s = Some(0.0);
        i.now_s = 0.019;
        assert_eq!(s.step(&i), ServerState::Engaged);
        i.now_s = 0.0201;
        assert_eq!(s.step(&i), ServerState::Hold);
        assert_eq!(s.cause(), Some(HoldCause::Watchdog));
    }

    #[test]
    fn watchdog_counts_from_engagement_when_nothing_arrived() {
        let mut s = Supervisor::new(params());
        s.engage(5.0, params());
        let mut i = ok_inputs(5.01);
        i.last_master_rx_s = None;
        assert_eq!(s.step(&i), ServerState::Engaged);
        i.now_s = 5.03;
        assert_eq!(s.step(&i), ServerState::Hold);
    }

    #[test]
    fn each_limit_names_its_cause() {
        type Mutation = fn(&mut SupervisorInputs);
        let cases: [(Mutation, HoldCause); 5] = [
            (|i| i.force_n = -0.03, HoldCause::ForceLimit),
            (|i| i.position_m = 0.5e-6, HoldCause::PositionLimit),
            (|i| i.reference_m = 120e-6, HoldCause::PositionLimit),
            (|i| i.peer_alive = false, HoldCause::PeerLost),
            (|i| i.force_n = f64::NAN, HoldCause::BadInput),
        ];
        for (mutate, cause) in cases {
            let mut s = engaged();
            let mut i = ok_inputs(0.001);
            mutate(&mut i);
            assert_eq!(s.step(&i), ServerState::Hold);
            assert_eq!(s.cause(), Some(cause));
        }
    }

    /// Inputs at `now_s` with a fresh round trip of `rtt_s`.
    fn with_rtt(now_s: f64, rtt_s: f64) -> SupervisorInputs {
        SupervisorInputs {
            round_trip: Some(RoundTrip {
                rtt_s,
                measured_at_s: now_s,
                echo_sent_at_s: now_s - rtt_s,
            }),
            ..ok_inputs(now_s)
        }
    }

    /// Step a fresh engagement at 10 kHz for up to `span_s`, the round trip
    /// from `rtt_at(t)`; when it held (time since engagement), if it did.
    fn held_after(span_s: f64, rtt_at: impl Fn(f64) -> f64) -> Option<f64> {
        let mut s = engaged();
        for k in 1..=(span_s * 1e4).round() as u64 {
            let t = k as f64 * 1e-4;
            if s.step(&with_rtt(t, rtt_at(t))) == ServerState::Hold {
                assert_eq!(s.cause(), Some(HoldCause::DelayAboveCertified));
                return Some(t);
            }
        }
        None
    }

    // Above T (with the hold) but below the watchdog: the echo stays
    // fresh (10.11), so only the window decides.
    const ABOVE_S: f64 = 0.015;
    const BELOW_S: f64 = 0.001;

    #[test]
    fn a_link_above_t_throughout_holds_after_the_fraction_of_the_window() {
        let p = params();
        let at = held_after(2.0, |_| ABOVE_S).expect("never held");
        let need = p.delay_excess_fraction * p.delay_excess_window_s;
        assert!(
            (need..need + 2e-4).contains(&at),
            "held at {at} s, rule {need} s"
        );
    }

    #[test]
    fn a_link_above_t_99_percent_of_the_time_holds() {
        // One good sample in every hundred: the old rule reset its timer on
        // each and never held.
        let at = held_after(2.0, |t| {
            if ((t * 1e4).round() as u64).is_multiple_of(100) {
                BELOW_S
            } else {
                ABOVE_S
            }
        })
        .expect("never held");
        assert!(at < 0.26, "held at {at} s");
    }

    #[test]
    fn one_good_sample_does_not_reset() {
        // Above T throughout but for one sample every 10 ms: held within 2 %
        // of the all-above case (the good samples delay it by 1 %).
        let all = held_after(2.0, |_| ABOVE_S).unwrap();
        let gaps = held_after(2.0, |t| {
            if (t * 1e4).round() as u64 % 100 == 50 {
                BELOW_S
            } else {
                ABOVE_S
            }
        })
        .unwrap();
        assert!(gaps - all < 0.02 * all, "{gaps} vs {all}");
    }

    #[test]
    fn brief_excursions_above_t_do_not_hold() {
        // 0.1 s above T in every 0.5 s: at most 0.23 s of any window of
        // W + one bin, below 0.25 s, for 10 s.
        assert_eq!(
            held_after(10.0, |t| if t % 0.5 < 0.1 { ABOVE_S } else { BELOW_S }),
            None
        );
        // One excursion just below the fraction of the window.
        assert_eq!(
            held_after(3.0, |t| if (1.0..1.24).contains(&t) {
                ABOVE_S
            } else {
                BELOW_S
            }),
            None
        );
        // And the same excursion, 20 ms longer than f W, holds.
        assert!(held_after(3.0, |t| if (1.0..1.27).contains(&t) {
            ABOVE_S
        } else {
            BELOW_S
        })
        .is_some());
    }

    #[test]
    fn the_delay_compared_with_t_includes_the_exchange_hold() {
        let p = params();
        // Below T as measured, above it once the hold is added: holds.
        let in_band = p.certified_delay_s - 0.5 * p.exchange_hold_delay_s;
        assert!(held_after(1.0, |_| in_band).is_some());
        // Below T with the hold: never.
        let below = p.certified_delay_s - p.exchange_hold_delay_s - 1e-6;
        assert_eq!(held_after(3.0, |_| below), None);
    }

    #[test]
    fn a_stale_echo_holds_one_watchdog_after_the_slave_message_it_echoes() {
        let p = params();
        // Master messages keep arriving (no watchdog) with good round
        // trips, but from 0.1 s on they echo the same slave message: the
        // master hears nothing new (eq. 10.11).
        let mut s = engaged();
        let mut held = None;
        for k in 1..=20_000u64 {
            let t = k as f64 * 1e-4;
            let mut i = ok_inputs(t);
            i.round_trip = Some(RoundTrip {
                rtt_s: BELOW_S,
                measured_at_s: t.min(0.1),
                echo_sent_at_s: t.min(0.1) - BELOW_S,
            });
            if s.step(&i) == ServerState::Hold {
                held = Some(t);
                break;
            }
        }
        let at = held.expect("a stale echo never held");
        assert_eq!(s.cause(), Some(HoldCause::EchoStale));
        let expect = 0.1 - BELOW_S + p.watchdog_s;
        assert!(
            (expect..expect + 2e-4).contains(&at),
            "held at {at}, expected {expect}"
        );

        // No echo at all in this session (one from before it does not
        // count): held one watchdog after engagement.
        let mut s = Supervisor::new(params());
        s.engage(5.0, params());
        let mut held = None;
        for k in 1..=20_000u64 {
            let t = 5.0 + k as f64 * 1e-4;
            let mut i = ok_inputs(t);
            i.round_trip = Some(RoundTrip {
                rtt_s: BELOW_S,
                measured_at_s: 4.9,
                echo_sent_at_s: 4.899,
            });
            if s.step(&i) == ServerState::Hold {
                held = Some(t - 5.0);
                break;
            }
        }
        let at = held.expect("never held without an echo");
        assert_eq!(s.cause(), Some(HoldCause::EchoStale));
        assert!(
            (p.watchdog_s..p.watchdog_s + 2e-4).contains(&at),
            "held at {at}, expected {}",
            p.watchdog_s
        );
    }

    #[test]
    fn hold_keeps_its_checks_edge_triggered_and_records_each_alarm() {
        let mut s = engaged();
        // Held for the force: still above the limit while retracting is
        // the Hold's own cause, no alarm.
        let mut i = ok_inputs(1.0);
        i.force_n = 0.05;
        assert_eq!(s.step(&i), ServerState::Hold);
        assert_eq!(s.cause(), Some(HoldCause::ForceLimit));
        let n = s.transitions().total();
        for k in 1..100 {
            let mut j = ok_inputs(1.0 + k as f64 * 1e-4);
            j.force_n = 0.05;
            assert_eq!(s.check_in_hold(&j), None);
        }
        assert_eq!(s.hold_alarms(), 0);
        // It clears; then a NaN on the position sensor is an alarm, once.
        assert_eq!(s.check_in_hold(&ok_inputs(1.02)), None);
        let mut j = ok_inputs(1.03);
        j.position_m = f64::NAN;
        assert_eq!(s.check_in_hold(&j), Some(HoldCause::BadInput));
        assert_eq!(s.check_in_hold(&j), None);
        assert_eq!(s.cause(), Some(HoldCause::BadInput));
        assert_eq!(s.state(), ServerState::Hold);
        // The force again, after it had cleared: a second alarm.
        let mut j = ok_inputs(1.04);
        j.force_n = -0.05;
        assert_eq!(s.check_in_hold(&j), Some(HoldCause::ForceLimit));
        assert_eq!(s.hold_alarms(), 2);
        assert_eq!(s.transitions().total(), n + 2);
        let last = s.transitions().iter().last().copied().unwrap();
        assert_eq!(last, (1.04, ServerState::Hold, Some(HoldCause::ForceLimit)));
        // Engaged, the method checks nothing (step does).
        s.engage(2.0, params());
        let mut j = ok_inputs(2.0);
        j.force_n = 1.0;
        assert_eq!(s.check_in_hold(&j), None);
    }

    #[test]
    fn a_hold_from_parking_keeps_the_parked_travel() {
        let mut s = Supervisor::new(params());
        s.park(ParkedLimits {
            force_limit_n: 0.02,
            travel_min_m: -1e-6,
            travel_max_m: 99e-6,
        });
        // Parked at 0 m (below the session's 1 um), held by the operator.
        let mut i = ok_inputs(0.5);
        i.position_m = 0.0;
        i.reference_m = 0.0;
        s.hold(0.5, HoldCause::OperatorRequest);
        assert_eq!(s.check_in_hold(&i), None, "inside the parked travel");
        i.position_m = -2e-6;
        assert_eq!(s.check_in_hold(&i), Some(HoldCause::PositionLimit));
    }

    #[test]
    fn the_transition_log_keeps_the_last_ones_without_growing() {
        let mut s = Supervisor::new(params());
        for k in 0..1000 {
            let t = k as f64;
            s.engage(t, params());
            s.hold(t + 0.5, HoldCause::OperatorRequest);
        }
        let log = s.transitions();
        assert_eq!(log.total(), 2000);
        let kept: Vec<_> = log.iter().copied().collect();
        assert_eq!(kept.len(), TransitionLog::CAPACITY);
        assert_eq!(
            kept.last().copied(),
            Some((999.5, ServerState::Hold, Some(HoldCause::OperatorRequest)))
        );
        assert_eq!(kept[0].0, 1000.0 - TransitionLog::CAPACITY as f64 / 2.0);
        assert!(kept.windows(2).all(|w| w[0].0 <= w[1].0));
    }

    /// Time above T over [now - W, now] of a 0/1 signal sampled at `ts`
    /// (each interval (t_k-1, t_k] takes sample k's value), computed directly.
    fn exact_above_s(ts: &[f64], above: &[bool], now: f64, w: f64) -> f64 {
        (1..ts.len())
            .filter(|&k| ts[k] <= now && above[k])
            .map(|k| (ts[k].min(now) - ts[k - 1].max(now - w)).max(0.0))
            .sum()
    }

    #[test]
    fn the_window_is_between_the_exact_sliding_value_and_one_bin_more() {
        use rand::{RngExt, SeedableRng};
        let w = 1.0;
        let bin = w / EXCESS_BINS as f64;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(12);
        let mut win = ExcessWindow::new(w, 0.0);
        let (mut ts, mut above) = (vec![0.0], vec![false]);
        let mut t = 0.0;
        let mut state = false;
        for k in 0..60_000 {
            // Irregular samples (late ticks up to 3 ms, one 1.5 s stall) and
            // runs above and below T of random length.
            t += if k == 30_000 {
                1.5
            } else {
                rng.random_range(5e-5..3e-4)
            };
            if k % 7 == 0 && rng.random_range(0.0..1.0) < 0.1 {
                state = !state;
            }
            win.step(t, state);
            ts.push(t);
            above.push(state);
            if k % 997 == 0 {
                let exact = exact_above_s(&ts, &above, t, w);
                let got = win.above_s();
                assert!(
                    got >= exact - 1e-9 && got <= exact + bin + 1e-9,
                    "t {t}: window {got}, exact {exact}"
                );
            }
        }
        // Steps in time that go back add nothing.
        let before = win.above_s();
        win.step(t - 1.0, true);
        assert_eq!(win.above_s(), before);
    }

    #[test]
    fn a_round_trip_is_fresh_only_when_it_echoes_a_newer_slave_message() {
        let header = |echo_s: f64, hold_s: f64| Header {
            seq: 0,
            sent_at_s: 0.0,
            sent_at_unix_s: None,
            echo_peer_sent_at_s: Some(echo_s),
            echo_hold_s: hold_s,
        };
        let mut r = RoundTripTracker::default();
        r.on_message(&header(1.0, 0.0005), 1.002);
        let first = r.latest().unwrap();
        assert!((first.rtt_s - 0.0015).abs() < 1e-12);
        assert_eq!(first.measured_at_s, 1.002);
        // The master heard nothing new from the slave: the same echo, held
        // longer. No new measurement, however good it looks.
        r.on_message(&header(1.0, 0.0105), 1.012);
        assert_eq!(r.latest(), Some(first));
        // A newer slave message echoed: a new measurement.
        r.on_message(&header(1.011, 0.0005), 1.013);
        assert_eq!(r.latest().unwrap().measured_at_s, 1.013);
        // No echo: nothing.
        let mut h = header(2.0, 0.0);
        h.echo_peer_sent_at_s = None;
        r.on_message(&h, 2.1);
        assert_eq!(r.latest().unwrap().measured_at_s, 1.013);
    }

    #[test]
    fn hold_is_left_only_by_a_new_engagement() {
        let mut s = engaged();
        s.hold(0.1, HoldCause::OperatorRequest);
        assert_eq!(s.state(), ServerState::Hold);
        // All well again: still holding.
        assert_eq!(s.step(&ok_inputs(0.2)), ServerState::Hold);
        s.engage(0.3, params());
        assert_eq!(s.state(), ServerState::Engaged);
        assert_eq!(s.transitions().total(), 3);
    }

    #[test]
    fn parked_checks_force_travel_and_nan_but_no_watchdog_or_delay() {
        let parked = ParkedLimits {
            force_limit_n: 0.02,
            travel_min_m: -100e-6,
            travel_max_m: 99e-6,
        };
        let mut s = Supervisor::new(params());
        // Unarmed Idle checks nothing.
        let mut i = ok_inputs(0.0);
        i.force_n = 1.0;
        assert_eq!(s.step(&i), ServerState::Idle);
        s.park(parked);
        assert!(s.is_parked());
        assert_eq!(s.travel_m(), (-100e-6, 99e-6));
        // No master message for ever, no peer, a huge round trip, the stage
        // below the engaged travel: still parked.
        let quiet = SupervisorInputs {
            now_s: 1e3,
            last_master_rx_s: None,
            peer_alive: false,
            round_trip: Some(RoundTrip {
                rtt_s: 10.0,
                measured_at_s: 0.0,
                echo_sent_at_s: -10.0,
            }),
            force_n: 0.0,
            position_m: 0.0,
            reference_m: 0.0,
        };
        assert_eq!(s.step(&quiet), ServerState::Idle);
        type Mutation = fn(&mut SupervisorInputs);
        let cases: [(Mutation, HoldCause); 4] = [
            (|i| i.force_n = 0.03, HoldCause::ForceLimit),
            (|i| i.position_m = 100e-6, HoldCause::PositionLimit),
            (|i| i.reference_m = -101e-6, HoldCause::PositionLimit),
            (|i| i.position_m = f64::NAN, HoldCause::BadInput),
        ];
        for (mutate, cause) in cases {
            let mut s = Supervisor::new(params());
            s.park(parked);
            let mut i = quiet;
            mutate(&mut i);
            assert_eq!(s.step(&i), ServerState::Hold);
            assert_eq!(s.cause(), Some(cause));
            assert!(!s.is_parked());
        }
        // Engaging replaces the parked limits with the session's.
        s.engage(1e3, params());
        assert!(!s.is_parked());
        assert_eq!(s.travel_m(), (1e-6, 99e-6));
    }
}
