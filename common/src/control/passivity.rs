//! Time-domain passivity of the channel (DESIGN §13): energy observers at
//! the two ports, in master units, and a passivity controller at each: a
//! bounded variable damper on the handle ([`MasterPassivity`]) and a bounded
//! admittance on the slave's position reference with energy-tested drift
//! compensation ([`SlavePassivity`]).
//!
//! Pure and allocation-free: each `step` takes this sample's port force and
//! flow and returns the modification to apply; the energies the peer
//! reported are handed in with `receive` (the largest value kept, so loss,
//! jitter and reordering only delay the information, eq. 13.5).

use super::{non_negative, positive, ControlError};

/// Whether the channel runs the time-domain passivity layer (DESIGN §13).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PassivityMode {
    /// No layer: the certificate covers the whole round trip (DESIGN §9).
    #[default]
    Off,
    /// Energy observers and passivity controllers at both ports; the
    /// certificate covers only the loops' own sample-and-hold (eq. 13.12).
    Tdpa,
}

impl std::fmt::Display for PassivityMode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            PassivityMode::Off => "off",
            PassivityMode::Tdpa => "tdpa",
        })
    }
}

/// The layer's parameters, validated once ([`PassivityParams::validate`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PassivityParams {
    /// N = kf Lm / kp: slave-side work times N is master-side work (eq. 13.2) [-].
    pub power_scale: f64,
    /// Largest damping the handle's controller may add [N s/m at the load cell].
    pub damping_max_n_s_per_m: f64,
    /// Largest admittance on the slave's reference [m/(N s)].
    pub admittance_max_m_per_n_s: f64,
    /// Largest |drift| of the slave reference from kp (theta + offset) [m].
    pub drift_max_m: f64,
    /// Fastest drift return [m/s].
    pub drift_return_m_per_s: f64,
    /// |Fe| at or below this is no contact: the slave port's force is
    /// Fe shrunk by it (eq. 13.3) [N].
    pub force_deadband_n: f64,
    /// J of the playout of the peer's stream at each site (eq. 13.16) [s];
    /// 0: off.
    pub playout_s: f64,
}

impl PassivityParams {
    pub fn validate(&self) -> Result<(), ControlError> {
        positive("power_scale", self.power_scale)?;
        positive("damping_max_n_s_per_m", self.damping_max_n_s_per_m)?;
        positive("admittance_max_m_per_n_s", self.admittance_max_m_per_n_s)?;
        positive("drift_max_m", self.drift_max_m)?;
        non_negative("drift_return_m_per_s", self.drift_return_m_per_s)?;
        non_negative("force_deadband_n", self.force_deadband_n)?;
        non_negative("playout_s", self.playout_s)?;
        Ok(())
    }
}

/// Cumulative energies of one port, in master units [J]: what flowed into
/// the channel there (`in_j`) and out of it (`out_j`). Both only grow
/// (eq. 13.4).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct PortEnergy {
    pub in_j: f64,
    pub out_j: f64,
}

impl PortEnergy {
    /// Keep the larger of each (eq. 13.5); a non-finite value is ignored.
    #[inline]
    pub fn merge_max(&mut self, other: PortEnergy) {
        if other.in_j.is_finite() {
            self.in_j = self.in_j.max(other.in_j);
        }
        if other.out_j.is_finite() {
            self.out_j = self.out_j.max(other.out_j);
        }
    }

    /// Book one sample's work into the port [J]: positive in, negative out.
    #[inline]
    fn book(&mut self, work_j: f64) {
        if work_j >= 0.0 {
            self.in_j += work_j;
        } else {
            self.out_j -= work_j;
        }
    }
}

/// What one side's controller did, for records and summaries.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct PassivityFigures {
    /// This port's cumulative energies [J, master units].
    pub own: PortEnergy,
    /// The largest the peer has reported [J].
    pub peer: PortEnergy,
    /// Dissipated by this side's passivity controller [J].
    pub dissipated_j: f64,
    /// What the bounded controller could not dissipate (eqs. 13.7, 13.9) [J].
    pub deficit_j: f64,
    /// Samples at which the controller acted.
    pub active_samples: u64,
    /// Samples at which its bound stopped it short.
    pub bounded_samples: u64,
}

impl PassivityFigures {
    /// Every figure finite and >= 0 (what a status or summary may carry).
    pub fn is_valid(&self) -> bool {
        [
            self.own.in_j,
            self.own.out_j,
            self.peer.in_j,
            self.peer.out_j,
            self.dissipated_j,
            self.deficit_j,
        ]
        .iter()
        .all(|v| v.is_finite() && *v >= 0.0)
    }
}

/// One site's layer as a status, a snapshot or a summary shows it: its
/// figures and, at the slave, the reference's drift (DESIGN §13).
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct PassivityState {
    pub figures: PassivityFigures,
    /// The slave reference's drift now [m]; None at the master.
    pub drift_m: Option<f64>,
    /// Its largest |value| in the session [m]; None at the master.
    pub drift_peak_m: Option<f64>,
    /// The playout of the peer's stream at this site (DESIGN eq. 13.16);
    /// None when off. Added like the status's `passivity` (JSON: a reader
    /// that does not know it ignores it).
    #[serde(default)]
    pub playout: Option<crate::protocol::link::PlayoutState>,
}

impl PassivityState {
    /// With what a live loop's tap dropped (full) before its playout saw
    /// it (`None`: no tap), counted in the playout's state.
    pub fn with_tap_dropped(mut self, dropped: Option<u64>) -> PassivityState {
        if let (Some(po), Some(d)) = (self.playout.as_mut(), dropped) {
            po.tap_dropped = d;
        }
        self
    }

    /// Finite figures, non-negative energies (see [`PassivityFigures::is_valid`]).
    pub fn is_valid(&self) -> bool {
        self.figures.is_valid()
            && self.drift_m.is_none_or(f64::is_finite)
            && self.drift_peak_m.is_none_or(|d| d.is_finite() && d >= 0.0)
    }
}

/// The handle's side: observer and bounded variable damper (eqs. 13.6-13.7).
#[derive(Debug, Clone)]
pub struct MasterPassivity {
    p: PassivityParams,
    f: PassivityFigures,
}

impl MasterPassivity {
    pub fn new(p: PassivityParams) -> Result<MasterPassivity, ControlError> {
        p.validate()?;
        Ok(MasterPassivity {
            p,
            f: PassivityFigures::default(),
        })
    }

    pub fn figures(&self) -> &PassivityFigures {
        &self.f
    }

    /// A new session: its energies count from zero on both sides (the
    /// slave's from its engagement), so no energy of an earlier session
    /// pays for this one's output (DESIGN §13, per session).
    pub fn begin_session(&mut self) {
        self.f = PassivityFigures::default();
    }

    /// The slave port's energies as a message reports them.
    #[inline]
    pub fn receive(&mut self, peer: PortEnergy) {
        self.f.peer.merge_max(peer);
    }

    /// One sample: `force_n` is the channel's force on the handle at the
    /// load cell (what the handle renders, positive resisting a positive
    /// `velocity_m_s` = Lm theta'). Returns the damping force to add to it
    /// [N], beta vm with beta in [0, damping_max].
    #[inline]
    pub fn step(&mut self, force_n: f64, velocity_m_s: f64, dt_s: f64) -> f64 {
        if !(force_n.is_finite() && velocity_m_s.is_finite() && dt_s > 0.0) {
            return 0.0;
        }
        // eq. 13.1: power into the channel at the handle.
        let work_j = force_n * velocity_m_s * dt_s;
        if work_j >= 0.0 {
            self.f.own.book(work_j);
            return 0.0;
        }
        // eq. 13.6: the handle may take out of the channel only what the
        // slave port has put in (R2L).
        let out_j = -work_j;
        let excess_j = (self.f.own.out_j + out_j - self.f.peer.in_j).min(out_j);
        if excess_j <= 0.0 {
            self.f.own.book(work_j);
            return 0.0;
        }
        // eq. 13.7: beta = excess / (vm^2 dt), bounded; never more than
        // stops the outflow.
        let v2dt = velocity_m_s * velocity_m_s * dt_s;
        let wanted = excess_j / v2dt;
        let beta = wanted.min(self.p.damping_max_n_s_per_m);
        let dissipated_j = beta * v2dt;
        self.f.active_samples += 1;
        if beta < wanted {
            self.f.bounded_samples += 1;
            self.f.deficit_j += excess_j - dissipated_j;
        }
        self.f.dissipated_j += dissipated_j;
        self.f.own.book(work_j + dissipated_j);
        beta * velocity_m_s
    }
}

/// The slave's side: observer, bounded admittance on the reference, drift
/// and its energy-tested return (eqs. 13.8-13.11).
#[derive(Debug, Clone)]
pub struct SlavePassivity {
    p: PassivityParams,
    f: PassivityFigures,
    /// Reference minus its unmodified value kp (theta + offset) through Fp [m].
    drift_m: f64,
    /// Largest |drift| seen [m].
    drift_peak_m: f64,
    /// The unmodified reference of the last sample [m]; None: not engaged.
    last_reference_m: Option<f64>,
    /// The master's motion the way the return would move the reference,
    /// since the drift was last built, not yet undone by a motion against
    /// it (eq. 13.10's backlash) [m].
    along_m: f64,
}

impl SlavePassivity {
    pub fn new(p: PassivityParams) -> Result<SlavePassivity, ControlError> {
        p.validate()?;
        Ok(SlavePassivity {
            p,
            f: PassivityFigures::default(),
            drift_m: 0.0,
            drift_peak_m: 0.0,
            last_reference_m: None,
            along_m: 0.0,
        })
    }

    pub fn figures(&self) -> &PassivityFigures {
        &self.f
    }
    /// The reference's drift now [m].
    pub fn drift_m(&self) -> f64 {
        self.drift_m
    }
    /// The largest |drift| so far [m].
    pub fn drift_peak_m(&self) -> f64 {
        self.drift_peak_m
    }

    /// The master port's energies as a message reports them.
    #[inline]
    pub fn receive(&mut self, peer: PortEnergy) {
        self.f.peer.merge_max(peer);
    }

    /// A session starts: no drift; the next sample's reference is the
    /// first (no increment); its energies and figures count from zero, as
    /// the master's do from its Accept (DESIGN §13, per session).
    pub fn engage(&mut self) {
        self.f = PassivityFigures::default();
        self.drift_m = 0.0;
        self.drift_peak_m = 0.0;
        self.last_reference_m = None;
        self.along_m = 0.0;
    }

    /// eq. 13.3: the slave port's force, the measured Fe shrunk by the
    /// deadband (0 inside it): what the observer counts and the channel
    /// carries, so that neither sees the load cell's noise as work.
    #[inline]
    pub fn port_force_n(&self, fe_n: f64) -> f64 {
        let db = self.p.force_deadband_n;
        if fe_n > db {
            fe_n - db
        } else if fe_n < -db {
            fe_n + db
        } else {
            0.0
        }
    }

    /// One sample: `reference_m` is the unmodified reference (kp (theta +
    /// offset) through Fp), `force_n` the port force ([`Self::port_force_n`]).
    /// Returns the drift to add to the reference this sample [m]; its change
    /// since the last sample is the controller's displacement.
    #[inline]
    pub fn step(&mut self, reference_m: f64, force_n: f64, dt_s: f64) -> f64 {
        if !(reference_m.is_finite() && force_n.is_finite() && dt_s > 0.0) {
            return self.drift_m;
        }
        let Some(last) = self.last_reference_m.replace(reference_m) else {
            return self.drift_m;
        };
        let dx_m = reference_m - last;
        let n = self.p.power_scale;
        let d = self.drift_m;
        // eq. 13.10: the return the drift asks for, only while the master
        // moves against it and no faster than the master: the reference then
        // slows or stands, so the needle never goes further (into a cell, or
        // on after a puncture) than the handle puts it, nor moves on its own.
        let toward = -d.signum();
        let along_m = dx_m * toward;
        let room_m = if d == 0.0 {
            0.0
        } else if along_m < 0.0 {
            // A motion against the return first undoes the master's own
            // motion along it: a handle dithering by a count would
            // otherwise ratchet the reference on by a count each time.
            let undone_m = self.along_m.min(-along_m);
            self.along_m -= undone_m;
            (self.p.drift_return_m_per_s * dt_s).min(-along_m - undone_m)
        } else {
            self.along_m += along_m;
            0.0
        };
        let ret_m = toward * d.abs().min(room_m);
        // eq. 13.8: the budget, what the master port put in (L2R) minus
        // what this port has given out.
        let budget_j = self.f.peer.in_j - self.f.own.out_j;
        // eq. 13.9: work done on the slave's side, master units.
        let work = |step_m: f64| -n * force_n * step_m;
        let with_return = work(dx_m + ret_m);
        let (step_m, change_m) = if with_return >= 0.0 || -with_return <= budget_j {
            (dx_m + ret_m, ret_m)
        } else {
            let bare = work(dx_m);
            if bare >= 0.0 || -bare <= budget_j {
                // Part of the return fits: the work is linear in it.
                let part = if with_return < bare {
                    ((budget_j.max(0.0) + bare) / (bare - with_return)).clamp(0.0, 1.0)
                } else {
                    0.0
                };
                (dx_m + part * ret_m, part * ret_m)
            } else {
                // eq. 13.11: the admittance takes back what the budget
                // cannot pay, never more than the master's own step, within
                // alpha_max |F| dt and the drift bound.
                let excess_j = -bare - budget_j.max(0.0);
                let wanted_m = dx_m * (excess_j / -bare).min(1.0);
                let by_admittance = self.p.admittance_max_m_per_n_s * force_n.abs() * dt_s;
                let lo = -self.p.drift_max_m - d;
                let hi = self.p.drift_max_m - d;
                let c = (-wanted_m.signum() * wanted_m.abs().min(by_admittance)).clamp(lo, hi);
                let done_j = n * force_n * -c;
                self.f.active_samples += 1;
                if (c + wanted_m).abs() > 1e-15 {
                    self.f.bounded_samples += 1;
                    self.f.deficit_j += (excess_j - done_j).max(0.0);
                }
                self.f.dissipated_j += done_j.max(0.0);
                // The drift is built here: the return counts from here.
                self.along_m = 0.0;
                (dx_m + c, c)
            }
        };
        self.f.own.book(work(step_m));
        self.drift_m = d + change_m;
        self.drift_peak_m = self.drift_peak_m.max(self.drift_m.abs());
        self.drift_m
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const DT: f64 = 1e-4;

    fn params() -> PassivityParams {
        PassivityParams {
            power_scale: 1e5,
            damping_max_n_s_per_m: 5.0,
            admittance_max_m_per_n_s: 1.0,
            drift_max_m: 10e-6,
            drift_return_m_per_s: 10e-6,
            force_deadband_n: 50e-6,
            playout_s: 0.0,
        }
    }

    #[test]
    fn peer_energies_keep_the_largest_value_received() {
        let mut m = MasterPassivity::new(params()).unwrap();
        m.receive(PortEnergy {
            in_j: 2.0,
            out_j: 1.0,
        });
        // An older message arriving late changes nothing.
        m.receive(PortEnergy {
            in_j: 1.0,
            out_j: 0.5,
        });
        m.receive(PortEnergy {
            in_j: f64::NAN,
            out_j: 3.0,
        });
        assert_eq!(
            m.figures().peer,
            PortEnergy {
                in_j: 2.0,
                out_j: 3.0
            }
        );
    }

    #[test]
    fn the_damper_lets_out_only_what_the_slave_put_in() {
        let mut m = MasterPassivity::new(params()).unwrap();
        // Input at the handle: booked, no damping.
        assert_eq!(m.step(0.05, 0.01, DT), 0.0);
        assert!((m.figures().own.in_j - 0.05 * 0.01 * DT).abs() < 1e-18);
        // Output with no budget: the damper cancels it (beta = F / v here).
        let f = m.step(0.05, -0.02, DT);
        assert!((f - -0.05).abs() < 1e-12, "{f}");
        assert!(m.figures().own.out_j.abs() < 1e-18);
        // With budget the force passes until it is used up.
        m.receive(PortEnergy {
            in_j: 1.5 * 0.05 * 0.02 * DT,
            out_j: 0.0,
        });
        assert_eq!(m.step(0.05, -0.02, DT), 0.0);
        let f = m.step(0.05, -0.02, DT);
        assert!((f - -0.025).abs() < 1e-9, "half the budget left: {f}");
        let fig = *m.figures();
        assert!(fig.own.out_j <= fig.peer.in_j * (1.0 + 1e-12));
        assert_eq!(fig.deficit_j, 0.0);
    }

    #[test]
    fn a_bounded_damper_counts_what_it_could_not_dissipate() {
        let mut m = MasterPassivity::new(params()).unwrap();
        // Needs beta = 0.05 / 0.001 = 50 N s/m; bound 5.
        let f = m.step(0.05, -0.001, DT);
        assert!((f - -0.005).abs() < 1e-12);
        let fig = m.figures();
        let needed = 0.05 * 0.001 * DT;
        assert!((fig.dissipated_j + fig.deficit_j - needed).abs() < 1e-18);
        assert!((fig.own.out_j - fig.deficit_j).abs() < 1e-18);
        assert_eq!(fig.bounded_samples, 1);
    }

    #[test]
    fn the_deadband_shrinks_the_force_continuously() {
        let s = SlavePassivity::new(params()).unwrap();
        assert_eq!(s.port_force_n(20e-6), 0.0);
        assert_eq!(s.port_force_n(-50e-6), 0.0);
        assert!((s.port_force_n(1e-3) - 0.95e-3).abs() < 1e-15);
        assert!((s.port_force_n(-1e-3) + 0.95e-3).abs() < 1e-15);
    }

    /// Press a preloaded spring with no budget, then give the budget: the
    /// reference stops, then follows; off the spring the drift comes back.
    #[test]
    fn the_admittance_stops_the_reference_without_budget_and_the_drift_returns() {
        let mut s = SlavePassivity::new(params()).unwrap();
        s.engage();
        let force = |x: f64| 1e-3 + 100.0 * x; // N
        let step_m = 1e-9; // 10 um/s
        let mut x_cmd = 0.0;
        assert_eq!(s.step(0.0, force(0.0), DT), 0.0);
        let mut x = 0.0;
        for _ in 0..1000 {
            x_cmd += step_m;
            x = x_cmd + s.step(x_cmd, force(x), DT);
        }
        assert!(x.abs() < 1e-15, "x = {x}");
        assert!(s.figures().own.out_j <= 1e-18);
        assert!(s.drift_m() < -9e-7);
        // The master's energy arrives (2 um at 1 mN, master units): the
        // reference moves on, within it.
        s.receive(PortEnergy {
            in_j: 1e5 * 1e-3 * 2e-6,
            out_j: 0.0,
        });
        // Where the admittance last built drift: the reference has followed
        // the master from there.
        let mut built_at_m = x_cmd;
        for _ in 0..1000 {
            x_cmd += step_m;
            let d = s.drift_m();
            x = x_cmd + s.step(x_cmd, force(x), DT);
            if s.drift_m() != d {
                built_at_m = x_cmd;
            }
            let f = s.figures();
            assert!(f.own.out_j <= f.peer.in_j * (1.0 + 1e-12));
        }
        assert!(x > 0.9e-6, "x = {x}");
        // Held still off the spring (no force): the drift stays; the needle
        // does not move on its own.
        let before = s.drift_m();
        for _ in 0..100 {
            s.step(x_cmd, 0.0, DT);
        }
        assert_eq!(s.drift_m(), before);
        // Retracting at 20 um/s: first back over what it followed (the
        // reference with it, eq. 13.10's backlash), then the drift returns
        // at its 10 um/s.
        while x_cmd - 2e-9 >= built_at_m {
            x_cmd -= 2e-9;
            s.step(x_cmd, 0.0, DT);
            assert_eq!(s.drift_m(), before);
        }
        x_cmd = built_at_m;
        s.step(x_cmd, 0.0, DT);
        let before = s.drift_m();
        for _ in 0..100 {
            x_cmd -= 2e-9;
            s.step(x_cmd, 0.0, DT);
        }
        let returned = s.drift_m() - before;
        assert!((returned - 100.0 * DT * 10e-6).abs() < 1e-12, "{returned}");
        assert_eq!(s.figures().deficit_j, 0.0);
    }

    /// 1 um of drift built pressing with no budget, then plenty of budget:
    /// the slave's layer, the master's reference and the drift.
    fn pressed_then_paid() -> (SlavePassivity, f64, f64) {
        let mut s = SlavePassivity::new(params()).unwrap();
        s.engage();
        s.step(0.0, 0.0, DT);
        let mut x_cmd = 0.0;
        while s.drift_m() > -1e-6 {
            x_cmd += 1e-8;
            s.step(x_cmd, 1e-3, DT);
        }
        s.receive(PortEnergy {
            in_j: 1.0,
            out_j: 0.0,
        });
        let d0 = s.drift_m();
        (s, x_cmd, d0)
    }

    #[test]
    fn in_contact_the_drift_returns_only_against_the_masters_motion() {
        let (mut s, mut x_cmd, d0) = pressed_then_paid();
        // Master still, in contact, plenty of budget: no return.
        for _ in 0..100 {
            s.step(x_cmd, 1e-3, DT);
        }
        assert_eq!(s.drift_m(), d0);
        // Master retracting: the reference stands still while the drift
        // returns (never faster than the master moves back).
        for _ in 0..100 {
            x_cmd -= 0.5e-9;
            let before = s.drift_m();
            s.step(x_cmd, 1e-3, DT);
            assert!((s.drift_m() - before - 0.5e-9).abs() < 1e-15);
        }
    }

    /// A handle at rest on an encoder edge toggles by a count: its
    /// motion against the return only undoes its own motion along it, so
    /// the drift stays and the reference dithers with the handle instead
    /// of being ratcheted on by a count each toggle (which pushed a wall
    /// case 100 nm further in, 1.3 -> 3 mN, with the handle still).
    #[test]
    fn a_dithering_master_does_not_ratchet_the_drift_back() {
        let (mut s, mut x_cmd, d0) = pressed_then_paid();
        // One count is 12 nm: forward, back, forward, ... from the press.
        let count_m = 12e-9;
        let mut highest_m = f64::NEG_INFINITY;
        for k in 0..2000 {
            let x = x_cmd + if k % 2 == 0 { count_m } else { 0.0 };
            let applied = x + s.step(x, 1e-3, DT);
            highest_m = highest_m.max(applied);
        }
        assert_eq!(s.drift_m(), d0, "the dither returned the drift");
        assert!(
            highest_m <= x_cmd + count_m + d0 + 1e-15,
            "the reference crept past the handle's reach: {highest_m}"
        );
        // A real retraction beyond the dither returns it at once.
        let before = s.drift_m();
        for _ in 0..100 {
            x_cmd -= 0.5e-9;
            s.step(x_cmd, 1e-3, DT);
        }
        assert!(s.drift_m() - before > 0.0);
        assert!(s.drift_m() - before <= 100.0 * 0.5e-9 + 1e-15);
    }

    #[test]
    fn the_drift_bound_is_kept_and_what_it_stops_is_counted() {
        let mut p = params();
        p.drift_max_m = 0.5e-6;
        let mut s = SlavePassivity::new(p).unwrap();
        s.engage();
        s.step(0.0, 0.0, DT);
        let mut x_cmd = 0.0;
        for _ in 0..2000 {
            x_cmd += 1e-9;
            s.step(x_cmd, 1e-3, DT);
            assert!(s.drift_m().abs() <= 0.5e-6 * (1.0 + 1e-12));
        }
        let f = s.figures();
        assert!(f.deficit_j > 0.0 && f.bounded_samples > 0);
        // What went out is what the bound let through: the deficit.
        assert!((f.own.out_j - f.deficit_j).abs() <= 1e-9 * f.own.out_j.max(1e-30));
    }
}
