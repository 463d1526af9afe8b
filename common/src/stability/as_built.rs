//! The two-port of the loops as they run (DESIGN §12), and Llewellyn's
//! conditions on it.
//!
//! [`super::llewellyn`] proves absolute stability of the *ideal* two-port
//! (desired impedances realised exactly, analog filters, every hold counted
//! as delay) over all frequencies. The loops are not ideal: the master
//! realises its impedance through a velocity estimate, a load cell read one
//! torque late and a held torque; the slave through its estimator filter,
//! a one-sample-old force in the perturbation estimate, a held command and
//! the identified plant. This module builds H(j omega) from the sites' own
//! linearisations ([`MasterSite::linear_response`],
//! [`Smcpe::linearised`]), which evaluate the loops' own filter objects at
//! z = e^{j omega Ts}, and checks on it:
//!
//! 1. the poles: the master's load-cell loop (|1 - r| < 1) and the slave's
//!    closed loop (argument principle on f(z), [`SlaveLinearisation::characteristic`]);
//! 2. Re h11 >= 0 and Re h22 >= 0;
//! 3. eta >= 1 at every delay in [0, T] (the closed form of eq. 5.15 per
//!    frequency), and at the low end the curvature (eta - 1)/w^2 >= 0.
//!
//! Conditions 2 and 3 are checked on a dense grid (log-spaced, polished at
//! the local minima by golden-section search) from [`LOW_OMEGA_RAD_S`] to
//! the slower loop's Nyquist frequency: a sampled check, not a proof. The
//! ideal check's proof covers w -> 0 and w -> inf; the certificate needs
//! both. [`LEFT_OUT`] lists what this model does not contain.
//!
//! [`SlaveLinearisation::characteristic`]: crate::control::smcpe::SlaveLinearisation::characteristic

use super::llewellyn::{min_cos, ETA_TOLERANCE, MAX_DELAY_CAP_S};
use super::two_port::{validate_delay, StabilityError};
use crate::control::smcpe::{SlaveParams, Smcpe};
use crate::hysteresis::LinearCompensator;
use crate::site::master::{MasterSite, MasterSiteParams};
use nalgebra::Complex;
use serde::{Deserialize, Serialize};
use std::f64::consts::PI;

/// Low end of the grid [rad/s]; below it the loops are the ideal model to
/// O(w Ts) and [`super::llewellyn`]'s low-frequency proof applies.
pub const LOW_OMEGA_RAD_S: f64 = 0.1;
/// Grid points, log-spaced from [`LOW_OMEGA_RAD_S`] to Nyquist (5.5 decades
/// at 10 kHz: 0.1 % between neighbours).
const GRID_POINTS: usize = 12_000;
/// Local minima polished per quantity.
const POLISHED_MINIMA: usize = 8;
/// Radius of the detour around z = 1 (the two integrators) in the pole count.
const DETOUR_RADIUS: f64 = 1e-7;

/// Dynamics of the running system that the as-built two-port leaves out;
/// the termination lab (`teleop-sim terminations`) runs them.
pub const LEFT_OUT: [&str; 7] = [
    "the SMCPE's switching outside its boundary layer (|S| > phi): linearised as the gain gamma/phi + lambda",
    "clipping: the torque limit, the amplifier's range and slew limit",
    "hysteresis not cancelled by the compensator, and a stage or motor off its identified model",
    "the drivers' own sensor and actuator dynamics (bandwidth, latency, quantisation)",
    "aliasing: inputs above the Nyquist frequency, and the frequencies above it (the ideal check's tail covers them)",
    "the exchange's sample-and-hold as a time-varying delay: counted as its worst case, a constant delay inside T",
    "the exchange hold's magnitude roll-off (sinc), which only helps",
];

/// Which as-built condition failed first.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum AsBuiltFailure {
    /// |1 - r| >= 1: the load-cell term's loop at the master is unstable.
    MasterForceLoop,
    /// The slave's closed loop has poles outside the unit circle.
    SlaveLoopUnstable,
    /// Re h11 < 0 somewhere: the handle is active (released, it oscillates).
    ReH11Negative,
    /// Re h22 < 0 somewhere: the stage is active against a passive cell.
    ReH22Negative,
    /// eta < 1 at some frequency and some delay in [0, T].
    EtaBelowOne,
}

impl AsBuiltFailure {
    /// A sentence for a refusal.
    pub fn describe(&self) -> &'static str {
        match self {
            AsBuiltFailure::MasterForceLoop => "the master's load-cell loop is unstable (|1 - jm/j̄m| >= 1): choose j̄m > jm/2",
            AsBuiltFailure::SlaveLoopUnstable => "the slave's closed loop as built (estimator filter, sample-and-hold) is unstable",
            AsBuiltFailure::ReH11Negative => "the handle as built is active (Re h11 < 0): its velocity filter and hold undo the damping b̄m; a released handle oscillates",
            AsBuiltFailure::ReH22Negative => "the stage as built is active (Re h22 < 0) against a passive environment",
            AsBuiltFailure::EtaBelowOne => "eta < 1 in the loops as built (filters, rates and holds included)",
        }
    }
}

/// The as-built check at every delay in [0, T].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct AsBuiltCheck {
    pub passes: bool,
    pub delay_s: f64,
    pub failed: Option<AsBuiltFailure>,
    /// min of eta over the grid and every delay in [0, T].
    pub eta_min: f64,
    pub omega_at_eta_min_rad_s: f64,
    /// min of Re h11 [N s/m] and where.
    pub re_h11_min_ns_per_m: f64,
    pub omega_at_re_h11_min_rad_s: f64,
    /// min of Re h22 [m/(N s)] and where.
    pub re_h22_min_m_per_ns: f64,
    pub omega_at_re_h22_min_rad_s: f64,
    /// (eta - 1)/w^2 at the grid's low end [s^2] (must be >= 0).
    pub low_frequency_curvature_s2: f64,
    /// 1 - jm/j̄m.
    pub master_force_loop_pole: f64,
    /// Poles of the slave's closed loop outside the unit circle.
    pub slave_unstable_poles: i64,
    /// The grid's top: the slower loop's Nyquist frequency [rad/s].
    pub checked_to_rad_s: f64,
}

/// H of the loops as built, from the sites' linearisations.
pub struct AsBuiltTwoPort {
    master: MasterSite,
    slave: Smcpe<LinearCompensator>,
    lever_arm_m: f64,
    nyquist_rad_s: f64,
}

/// Hybrid parameters at one frequency, without the link's delay.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Hybrid {
    pub h11: Complex<f64>,
    pub h12: Complex<f64>,
    pub h21: Complex<f64>,
    pub h22: Complex<f64>,
}

/// One sampling of H: the grid and what does not depend on the delay.
struct Sampled {
    grid: Vec<Point>,
    /// (min of Re h11, where), (min of Re h22, where).
    re11: (f64, f64),
    re22: (f64, f64),
    pole: f64,
    unstable: i64,
    /// The first delay-independent condition that fails, if any.
    structural: Option<AsBuiltFailure>,
}

/// What the grid keeps per frequency: everything eta needs, delay apart.
#[derive(Debug, Clone, Copy)]
struct Point {
    w: f64,
    re11: f64,
    re22: f64,
    /// arg(-h12 h21) [rad].
    phase: f64,
    /// 2 Re h11 Re h22 / |h12 h21|.
    term2: f64,
}

impl AsBuiltTwoPort {
    /// The sites as the loops build them.
    pub fn new(master: MasterSiteParams, slave: SlaveParams) -> Result<Self, StabilityError> {
        let bad = |e: crate::control::ControlError| StabilityError::Loops(e.to_string());
        let lever_arm_m = master.controller.lever_arm_m;
        let nyquist_rad_s = PI * master.controller.sample_rate_hz.min(slave.sample_rate_hz);
        Ok(AsBuiltTwoPort {
            master: MasterSite::new(master).map_err(bad)?,
            slave: Smcpe::new(slave, LinearCompensator { gain_m_per_v: 1.0 }).map_err(bad)?,
            lever_arm_m,
            nyquist_rad_s,
        })
    }

    /// H(j omega) without the link (eqs. 12.3-12.7).
    pub fn hybrid(&self, omega_rad_s: f64) -> Hybrid {
        let m = self.master.linear_response(omega_rad_s);
        let lin = self.slave.linearised();
        let zero = Complex::new(0.0, 0.0);
        let s = Complex::new(0.0, omega_rad_s);
        // Per unit imposed theta, the slave gets what the master sends.
        let xs_theta = lin.stage_position(omega_rad_s, m.sent, zero);
        let xs_fe = lin.stage_position(omega_rad_s, [zero; 3], Complex::new(1.0, 0.0));
        Hybrid {
            h11: m.h11,
            h12: m.h12,
            h21: xs_theta / self.lever_arm_m,
            h22: -(s * xs_fe),
        }
    }

    fn point(&self, w: f64) -> Point {
        let h = self.hybrid(w);
        let p = h.h12 * h.h21;
        let mag = p.norm();
        Point {
            w,
            re11: h.h11.re,
            re22: h.h22.re,
            phase: (-p).arg(),
            term2: if mag > 0.0 {
                2.0 * h.h11.re * h.h22.re / mag
            } else {
                f64::INFINITY
            },
        }
    }

    /// Poles of the slave's closed loop outside the unit circle, by the
    /// argument principle: f has all its poles inside a contour that is
    /// the unit circle with a detour of radius 1e-7 around z = 1, and
    /// f(inf) = 1, so its zeros outside number minus its winding number.
    pub fn slave_unstable_poles(&self) -> i64 {
        let lin = self.slave.linearised();
        let f = |z: Complex<f64>| lin.characteristic(z);
        // Upper half of the contour; the lower half is its mirror image.
        let arc = |t: f64| Complex::new(1.0, 0.0) + Complex::from_polar(DETOUR_RADIUS, t);
        let mut turn = unwrapped_change(&f, &arc, 0.0, 0.5 * PI, 64);
        let (lo, hi) = (DETOUR_RADIUS.ln(), PI.ln());
        let circle = |u: f64| Complex::from_polar(1.0, u.exp());
        turn += unwrapped_change(&f, &circle, lo, hi, 4096);
        let winding = (turn / PI).round() as i64;
        (-winding).max(0)
    }

    /// Every condition at every delay in [0, `delay_s`] (DESIGN eq. 12.8).
    pub fn check(&self, delay_s: f64) -> Result<AsBuiltCheck, StabilityError> {
        validate_delay(delay_s)?;
        Ok(self.check_on(&self.sample(), delay_s))
    }

    /// Largest T such that the as-built conditions hold at every delay in
    /// [0, T], capped at [`MAX_DELAY_CAP_S`]; None if they fail at 0.
    pub fn max_delay_s(&self) -> Option<f64> {
        self.max_delay_on(&self.sample())
    }

    /// [`AsBuiltTwoPort::check`] and [`AsBuiltTwoPort::max_delay_s`] on one
    /// sampling of H: what a certificate needs.
    pub fn check_and_max_delay(
        &self,
        delay_s: f64,
    ) -> Result<(AsBuiltCheck, Option<f64>), StabilityError> {
        validate_delay(delay_s)?;
        let sampled = self.sample();
        Ok((
            self.check_on(&sampled, delay_s),
            self.max_delay_on(&sampled),
        ))
    }

    fn max_delay_on(&self, sampled: &Sampled) -> Option<f64> {
        if !self.check_on(sampled, 0.0).passes {
            return None;
        }
        if self.check_on(sampled, MAX_DELAY_CAP_S).passes {
            return Some(MAX_DELAY_CAP_S);
        }
        let (mut lo, mut hi) = (0.0, MAX_DELAY_CAP_S);
        for _ in 0..200 {
            if hi - lo <= 1e-6 * hi {
                break;
            }
            let mid = if lo > 0.0 { (lo * hi).sqrt() } else { 0.5 * hi };
            if self.check_on(sampled, mid).passes {
                lo = mid;
            } else {
                hi = mid;
            }
        }
        Some(lo)
    }

    /// H on the grid and every delay-independent condition, once: only eta
    /// depends on the delay.
    fn sample(&self) -> Sampled {
        let (a, b) = (
            LOW_OMEGA_RAD_S.ln(),
            (self.nyquist_rad_s * (1.0 - 1e-9)).ln(),
        );
        let grid: Vec<Point> = (0..GRID_POINTS)
            .map(|i| self.point((a + (b - a) * i as f64 / (GRID_POINTS - 1) as f64).exp()))
            .collect();
        let re11 = self.polished_min(&grid, &|p: &Point| p.re11);
        let re22 = self.polished_min(&grid, &|p: &Point| p.re22);
        let scale11 = grid[0].re11.abs().max(f64::MIN_POSITIVE);
        let scale22 = grid.iter().map(|p| p.re22.abs()).fold(0.0, f64::max);
        let pole = self.master.force_loop_pole();
        let unstable = self.slave_unstable_poles();
        let structural = if pole.abs() >= 1.0 {
            Some(AsBuiltFailure::MasterForceLoop)
        } else if unstable > 0 {
            Some(AsBuiltFailure::SlaveLoopUnstable)
        } else if re11.0 < -1e-9 * scale11 {
            Some(AsBuiltFailure::ReH11Negative)
        } else if re22.0 < 0.0 && re22.0.abs() > 1e-9 * scale22 {
            Some(AsBuiltFailure::ReH22Negative)
        } else {
            None
        };
        Sampled {
            grid,
            re11,
            re22,
            pole,
            unstable,
            structural,
        }
    }

    fn check_on(&self, sampled: &Sampled, delay_s: f64) -> AsBuiltCheck {
        let grid = &sampled.grid;
        let eta = |p: &Point| min_cos(p.phase - p.w * delay_s, p.phase) + p.term2;
        let (eta_min, w_eta) = self.polished_min(grid, &eta);
        let low = &grid[0];
        let curvature = (eta(low) - 1.0) / (low.w * low.w);
        // Relative slack of the curvature: a delay change of 1e-4 of T.
        let curvature_ok = curvature >= -1e-4 * (delay_s * delay_s).max(1e-12);
        let failed = sampled
            .structural
            .or((eta_min < 1.0 - ETA_TOLERANCE || !curvature_ok)
                .then_some(AsBuiltFailure::EtaBelowOne));
        AsBuiltCheck {
            passes: failed.is_none(),
            delay_s,
            failed,
            eta_min,
            omega_at_eta_min_rad_s: w_eta,
            re_h11_min_ns_per_m: sampled.re11.0,
            omega_at_re_h11_min_rad_s: sampled.re11.1,
            re_h22_min_m_per_ns: sampled.re22.0,
            omega_at_re_h22_min_rad_s: sampled.re22.1,
            low_frequency_curvature_s2: curvature,
            master_force_loop_pole: sampled.pole,
            slave_unstable_poles: sampled.unstable,
            checked_to_rad_s: self.nyquist_rad_s,
        }
    }

    /// The smallest of `q` over the grid, its few lowest local minima
    /// polished by golden-section search between their neighbours.
    fn polished_min(&self, grid: &[Point], q: &dyn Fn(&Point) -> f64) -> (f64, f64) {
        let vals: Vec<f64> = grid.iter().map(q).collect();
        let mut minima: Vec<usize> = (0..vals.len())
            .filter(|&i| {
                (i == 0 || vals[i] <= vals[i - 1])
                    && (i + 1 == vals.len() || vals[i] <= vals[i + 1])
            })
            .collect();
        minima.sort_by(|&a, &b| vals[a].total_cmp(&vals[b]));
        minima.truncate(POLISHED_MINIMA);
        let (mut best, mut at) = (f64::INFINITY, grid[0].w);
        for i in minima {
            if vals[i] < best {
                best = vals[i];
                at = grid[i].w;
            }
            let lo = grid[i.saturating_sub(1)].w.ln();
            let hi = grid[(i + 1).min(grid.len() - 1)].w.ln();
            let (v, w) = golden_min(|u| q(&self.point(u.exp())), lo, hi);
            if v < best {
                best = v;
                at = w.exp();
            }
        }
        (best, at)
    }
}

/// Golden-section search for the minimum of `f` on [a, b]: (value, argument).
fn golden_min(f: impl Fn(f64) -> f64, mut a: f64, mut b: f64) -> (f64, f64) {
    let g = 0.5 * (5f64.sqrt() - 1.0);
    let mut c = b - g * (b - a);
    let mut d = a + g * (b - a);
    let (mut fc, mut fd) = (f(c), f(d));
    for _ in 0..60 {
        if fc < fd {
            b = d;
            d = c;
            fd = fc;
            c = b - g * (b - a);
            fc = f(c);
        } else {
            a = c;
            c = d;
            fc = fd;
            d = a + g * (b - a);
            fd = f(d);
        }
    }
    if fc < fd {
        (fc, c)
    } else {
        (fd, d)
    }
}

/// The change of arg f(path(t)) for t from `a` to `b` [rad], sampled at `n`
/// points and refined wherever one step turns by more than 0.5 rad.
fn unwrapped_change(
    f: &dyn Fn(Complex<f64>) -> Complex<f64>,
    path: &dyn Fn(f64) -> Complex<f64>,
    a: f64,
    b: f64,
    n: usize,
) -> f64 {
    fn step(
        f: &dyn Fn(Complex<f64>) -> Complex<f64>,
        path: &dyn Fn(f64) -> Complex<f64>,
        t0: f64,
        f0: Complex<f64>,
        t1: f64,
        f1: Complex<f64>,
        depth: u32,
    ) -> f64 {
        let d = (f1 / f0).arg();
        if d.abs() <= 0.5 || depth == 0 {
            return d;
        }
        let tm = 0.5 * (t0 + t1);
        let fm = f(path(tm));
        step(f, path, t0, f0, tm, fm, depth - 1) + step(f, path, tm, fm, t1, f1, depth - 1)
    }
    let mut total = 0.0;
    let mut t0 = a;
    let mut f0 = f(path(a));
    for i in 1..=n {
        let t1 = a + (b - a) * i as f64 / n as f64;
        let f1 = f(path(t1));
        total += step(f, path, t0, f0, t1, f1, 30);
        t0 = t1;
        f0 = f1;
    }
    total
}
