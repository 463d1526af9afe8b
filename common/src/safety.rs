//! The slave's safety supervisor: Idle -> Engaged -> Hold, with each cause
//! recorded. Back to Engaged only through a new handshake ([`Supervisor::engage`]).
//! While the site parks the stage on its own reference (no session, no
//! link) the supervisor is Idle but armed with [`ParkedLimits`]: force,
//! travel and non-finite input hold; there is no watchdog and no delay
//! check, because there is no link to watch.
//!
//! Pure and clock-injected: every input carries its time, so the watchdog and
//! the delay-excess timer are tested without sleeping. The supervisor only
//! decides; what Hold does to the stage (a bounded ramp to the safe position)
//! is the slave site's business.

use crate::protocol::messages::{HoldCause, ServerState};

/// Limits the supervisor enforces while engaged.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupervisorParams {
    /// No master message for this long holds [s].
    pub watchdog_s: f64,
    /// Round trip above `certified_delay_s` for this long holds [s].
    pub delay_excess_hold_s: f64,
    /// The round trip the handshake certified [s].
    pub certified_delay_s: f64,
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

/// What the supervisor looks at, once per slave sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SupervisorInputs {
    pub now_s: f64,
    /// When the last accepted master message arrived [s], if any.
    pub last_master_rx_s: Option<f64>,
    /// The client's liveliness token is present.
    pub peer_alive: bool,
    /// The latest round-trip measurement [s], if any.
    pub rtt_s: Option<f64>,
    /// Measured needle force [N].
    pub force_n: f64,
    /// Measured stage position [m].
    pub position_m: f64,
    /// The reference the slave would follow [m].
    pub reference_m: f64,
}

#[derive(Debug, Clone)]
pub struct Supervisor {
    params: SupervisorParams,
    state: ServerState,
    cause: Option<HoldCause>,
    engaged_at_s: f64,
    delay_excess_since_s: Option<f64>,
    /// Idle and parking: the limits that apply.
    parked: Option<ParkedLimits>,
    /// Every transition: (time [s], new state, cause).
    transitions: Vec<(f64, ServerState, Option<HoldCause>)>,
}

impl Supervisor {
    pub fn new(params: SupervisorParams) -> Self {
        Supervisor {
            params,
            state: ServerState::Idle,
            cause: None,
            engaged_at_s: 0.0,
            delay_excess_since_s: None,
            parked: None,
            transitions: Vec::with_capacity(16),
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
    pub fn transitions(&self) -> &[(f64, ServerState, Option<HoldCause>)] {
        &self.transitions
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
        self.delay_excess_since_s = None;
        self.parked = None;
        self.set(now_s, ServerState::Engaged, None);
    }

    /// Hold now for an outside reason (operator request, shutdown, bad input,
    /// a lost liveliness token seen by the async side). Engaged or parked
    /// holds; plain Idle (nothing drives the stage) has nothing to hold.
    pub fn hold(&mut self, now_s: f64, cause: HoldCause) {
        if self.state == ServerState::Engaged || self.is_parked() {
            self.parked = None;
            self.set(now_s, ServerState::Hold, Some(cause));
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
                self.parked = None;
                self.set(i.now_s, ServerState::Hold, Some(c));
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
        } else {
            self.delay_excess(i)
        };
        if let Some(c) = cause {
            self.set(i.now_s, ServerState::Hold, Some(c));
        }
        self.state
    }

    fn delay_excess(&mut self, i: &SupervisorInputs) -> Option<HoldCause> {
        match i.rtt_s {
            Some(rtt) if rtt > self.params.certified_delay_s => {
                let since = *self.delay_excess_since_s.get_or_insert(i.now_s);
                (i.now_s - since >= self.params.delay_excess_hold_s)
                    .then_some(HoldCause::DelayAboveCertified)
            }
            _ => {
                self.delay_excess_since_s = None;
                None
            }
        }
    }

    fn set(&mut self, now_s: f64, state: ServerState, cause: Option<HoldCause>) {
        self.state = state;
        self.cause = cause;
        // Bounded: a session that flaps forever keeps only its first transitions
        // here; the record on disk keeps them all.
        if self.transitions.len() < 1024 {
            self.transitions.push((now_s, state, cause));
        }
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
            delay_excess_hold_s: 0.5,
            certified_delay_s: 0.01,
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
            rtt_s: Some(0.001),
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

    #[test]
    fn delay_above_certified_must_last_before_it_holds() {
        let mut s = engaged();
        let mut t = 0.0;
        // A short excursion above T, then back: no hold.
        for _ in 0..400 {
            t += 1e-3;
            let mut i = ok_inputs(t);
            i.rtt_s = Some(0.05);
            assert_eq!(s.step(&i), ServerState::Engaged);
        }
        s.step(&ok_inputs(t + 1e-3));
        // A sustained one holds after delay_excess_hold_s.
        let start = t + 2e-3;
        t = start;
        while s.state() == ServerState::Engaged {
            t += 1e-3;
            let mut i = ok_inputs(t);
            i.rtt_s = Some(0.05);
            s.step(&i);
            assert!(t - start < 0.6, "never held");
        }
        assert_eq!(s.cause(), Some(HoldCause::DelayAboveCertified));
        assert!(t - start >= 0.5 - 1e-9);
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
        assert_eq!(s.transitions().len(), 3);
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
            rtt_s: Some(10.0),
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
