//! Llewellyn's absolute stability of the two-port over ALL omega > 0 (paper
//! eqs. 32-34 in the corrected form of DESIGN §5), and the largest round-trip
//! delay that passes.
//!
//! With s = j omega, T = T1 + T2, Re h11 = b̄m/Lm^2, Re h22 = b̄s w^2/D(w),
//! D(w) = (k̄s - m̄s w^2)^2 + b̄s^2 w^2, the stability parameter is
//!
//! ```text
//! eta(w) = cos(psi(w)) + term2(w),   psi(w) = lag_f(w) + lag_p(w) + w T
//! term2(w) = 2 Re h11 Re h22 / |h12 h21| = K Q(w) w^2 / D(w)
//! K = 2 b̄m b̄s / (Lm kp kf),          Q(w) = 1 / (|Ff(jw)| |Fp(jw)|)
//! ```
//!
//! (`lag` = -arg of the filter, so cos(psi) = cos(angle(Ff Fp) - w T).)
//! Pass: eta >= 1 - [`ETA_TOLERANCE`] on (0, inf).
//!
//! Every delay up to T (DESIGN §5, eq. 5.15): passing at T does not imply
//! passing at a shorter delay (term2 can dip below 2 in a band where the
//! delay at T puts psi near 2 pi and a shorter one puts it near pi). T enters
//! eta only through the phase w T, so at each w the worst delay in [0, T] is
//! known in closed form:
//!
//! ```text
//! eta_[0,T](w) = min over T' in [0, T] of eta(w; T')
//!              = min of cos over [lag_f + lag_p, lag_f + lag_p + w T] + term2(w)
//! ```
//!
//! and every delay in [0, T] passes iff eta_[0,T] >= 1 on (0, inf). The same
//! search below decides it: a sample takes the min of cos over its phase
//! range, an interval [a, b] over [psi_0(a), psi_T(b)] (lags increase with
//! w); where psi_T <= pi, cos decreases over the range, so eta_[0,T] = eta at
//! T and the ratio form applies unchanged; the tail and the w -> 0 side are
//! those of T (for T > 0 the phase range covers a whole period as w -> inf;
//! a2 is smallest at the largest delay).
//!
//! How "all omega" is covered, without missing a failure anywhere:
//! - w -> 0: eta = 1 + term2(0+) + a2 w^2 + O(w^4) with, when term2(0+) = 0,
//!   a2 = K/k̄s^2 - (T + tau)^2/2 (tau = DC lag of the filters). a2 < 0 means
//!   eta < 1 just above 0 however shallow the dip, so it fails on its own:
//!   this is DESIGN §5's (T + lag)^2 <= 4 b̄m b̄s / (Lm kp kf k̄s^2).
//! - w >= w_far: proven bound. For w >= sqrt(k̄s/m̄s), D/w^2 <= m̄s^2 w^2 + b̄s^2
//!   and Q >= prod (w/wc_i)^n_i, so term2 >= B2(w) = K w^n / (prod wc_i^n_i
//!   (m̄s^2 w^2 + b̄s^2)), n = total filter order; B2 increases for n >= 2, so
//!   eta >= -1 + B2(w_far) on [w_far, inf). w_far is chosen so this bound is at
//!   least 1 (tail safe) or within 1e-9 L of the limit L - 1 (tail fails: for T > 0
//!   cos reaches -1 infinitely often while term2 -> L, so inf eta = L - 1,
//!   approached as w -> inf; L = 0 for n < 2, K/(m̄s^2 prod wc_i^n_i) for
//!   n = 2, infinite for n > 2).
//! - [0, w_far]: branch and bound. Every interval [a, b] gets a rigorous
//!   lower bound of eta from monotone pieces (psi increasing, Q increasing,
//!   w^2/D unimodal, D convex in w^2, and near 0 the ratio form
//!   (eta - 1)/w^2 >= term2/w^2 - (1 - cos psi)/w^2 with
//!   1 - cos psi = psi^2 sinc^2(psi/2) / 2); intervals whose bound is below
//!   1 - tolerance (or below the best value found, for the report) are split,
//!   and local minima are polished by golden-section search. So the sampled
//!   minimum resolves the delay's oscillation (period 2 pi/T in w) exactly
//!   where it matters, and elsewhere it is skipped with proof.

use super::two_port::{
    filter_dc_lag_s, filter_lag_rad, validate_delay, StabilityError, TwoPortParams,
};
use crate::control::filter::FilterSpec;
use serde::{Deserialize, Serialize};
use std::cmp::Ordering;
use std::collections::BinaryHeap;
use std::f64::consts::{PI, SQRT_2, TAU};
use std::fmt;

/// eta >= 1 - ETA_TOLERANCE counts as passing (T = 0 without filters gives
/// exactly 1 as w -> 0). The w -> 0 curvature a2 gets the same relative slack.
pub const ETA_TOLERANCE: f64 = 1e-9;

/// [`max_delay_s`] searches delays up to this [s]; a result equal to it means
/// "at least this much".
pub const MAX_DELAY_CAP_S: f64 = 10.0;

/// Absolute accuracy of the reported eta_min.
const ETA_REPORT_ACCURACY: f64 = 1e-7;
/// Branch-and-bound budget (intervals split) for one delay; never reached by
/// the cases tested. If reached the check fails conservatively.
const MAX_SPLITS: usize = 4_000_000;
/// argmax and max of atan2(sqrt2 x, 1 - x^2)/x (second-order lag per unit
/// normalised frequency): lag/w rises to this then falls.
const X2_STAR: f64 = 0.868_476_530_549_788_6;
const R2_MAX: f64 = 1.581_294_983_644_129_5;

/// The first Llewellyn condition that fails.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FailedCondition {
    /// h11 has a right-half-plane pole or an imaginary-axis pole with a
    /// non-positive residue (k̄m < 0: pole at s = 0 with residue k̄m/Lm^2).
    H11Poles,
    /// h22 has a right-half-plane pole (b̄s < 0 or k̄s < 0).
    H22Poles,
    /// Re h11 = b̄m/Lm^2 < 0.
    ReH11Negative,
    /// Re h22 = b̄s w^2/D < 0.
    ReH22Negative,
    /// eta(w) < 1 somewhere (including "a2 < 0": just above w = 0).
    EtaBelowOne,
    /// eta(w) >= 1 holds at the delay checked but not at some shorter
    /// delay ([`check_up_to_delay`]).
    EtaBelowOneAtShorterDelay,
}

impl fmt::Display for FailedCondition {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            FailedCondition::H11Poles => "h11_poles",
            FailedCondition::H22Poles => "h22_poles",
            FailedCondition::ReH11Negative => "re_h11_negative",
            FailedCondition::ReH22Negative => "re_h22_negative",
            FailedCondition::EtaBelowOne => "eta_below_one",
            FailedCondition::EtaBelowOneAtShorterDelay => "eta_below_one_at_shorter_delay",
        })
    }
}

/// Result of the check at one round-trip delay ([`check_at_delay`]) or at
/// every delay up to it ([`check_up_to_delay`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DelayCheck {
    pub absolutely_stable: bool,
    /// Round-trip delay T = T1 + T2 checked (the largest, for a range) [s].
    pub delay_s: f64,
    /// inf over w > 0 (and over the delays checked) of eta (to ~1e-7). For a
    /// passing two-port with k̄s > 0 this is 1, the w -> 0 limit.
    pub eta_min: f64,
    /// Where eta_min is reached [rad/s]: Some(0.0) = the w -> 0 limit,
    /// None = approached as w -> infinity.
    pub omega_at_min_rad_s: Option<f64>,
    /// The delay at which eta_min is reached [s]: `delay_s` for one delay;
    /// for a range, the worst delay in [0, delay_s] at `omega_at_min_rad_s`
    /// (`delay_s` at the w -> 0 limit and as w -> infinity).
    pub delay_at_min_s: f64,
    pub failed_condition: Option<FailedCondition>,
    /// First-order low-frequency delay bound sqrt(4 b̄m b̄s/(Lm kp kf k̄s^2))
    /// minus the filters' DC lag [s] (DESIGN §5): a necessary condition
    /// T <= this. None when term2(0+) > 0 (k̄s = 0): no such bound.
    pub low_frequency_delay_bound_s: Option<f64>,
}

/// Full report: the check at every delay up to one ([`check_up_to_delay`],
/// what a certificate needs) plus the largest delay that passes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StabilityReport {
    /// Every round trip in [0, delay_s] passes.
    pub absolutely_stable: bool,
    pub delay_s: f64,
    /// inf of eta over w > 0 and the delays in [0, delay_s].
    pub eta_min: f64,
    pub omega_at_min_rad_s: Option<f64>,
    /// The delay in [0, delay_s] where eta_min is reached [s].
    pub delay_at_min_s: f64,
    pub failed_condition: Option<FailedCondition>,
    /// Largest T such that every delay in [0, T] passes, capped at
    /// [`MAX_DELAY_CAP_S`]; None when it fails even at T = 0.
    pub max_delay_s: Option<f64>,
    pub low_frequency_delay_bound_s: Option<f64>,
}

/// eta(w) straight from the h-parameters (eq. 33, DESIGN §5): the
/// definition, for cross-checking the fast form used by the checker.
pub fn eta_from_h(p: &TwoPortParams, delay_s: f64, omega_rad_s: f64) -> f64 {
    let h12h21 = p.h12(omega_rad_s, 0.0) * p.h21(omega_rad_s, delay_s);
    let mag = h12h21.norm();
    -h12h21.re / mag + 2.0 * p.h11(omega_rad_s).re * p.h22(omega_rad_s).re / mag
}

/// eta(w) in the fast form of the module doc (what the checker evaluates).
pub fn eta_at(p: &TwoPortParams, delay_s: f64, omega_rad_s: f64) -> f64 {
    EtaModel::new(p, delay_s).sample(omega_rad_s).eta
}

/// Conditions 1, 2 and the first part of 3 (poles, Re h11, Re h22); they do
/// not depend on the delay.
pub fn structural_failure(p: &TwoPortParams) -> Option<FailedCondition> {
    if p.master_stiffness_nm_per_rad < 0.0 {
        return Some(FailedCondition::H11Poles);
    }
    // m̄s > 0: roots of m̄s s^2 + b̄s s + k̄s are in the open LHP iff b̄s, k̄s > 0;
    // b̄s = 0 gives simple poles at +-j sqrt(k̄s/m̄s) (residue 1/(2 m̄s) > 0) or
    // at 0 (k̄s = 0, residue 1/m̄s); k̄s = 0 < b̄s cancels the zero at s = 0.
    if p.slave_damping_ns_per_m < 0.0 || p.slave_stiffness_n_per_m < 0.0 {
        return Some(FailedCondition::H22Poles);
    }
    if p.master_damping_nms_per_rad < 0.0 {
        return Some(FailedCondition::ReH11Negative);
    }
    if p.slave_damping_ns_per_m < 0.0 {
        return Some(FailedCondition::ReH22Negative);
    }
    None
}

/// Fast yes/no: absolutely stable at round-trip delay `delay_s` [s]?
pub fn is_absolutely_stable(p: &TwoPortParams, delay_s: f64) -> Result<bool, StabilityError> {
    decide(p, EtaModel::new(p, delay_s), delay_s)
}

/// Fast yes/no: absolutely stable at every round-trip delay in
/// [0, `delay_s`] (eq. 5.15)? What a certificate for `delay_s` needs.
pub fn is_stable_up_to_delay(p: &TwoPortParams, delay_s: f64) -> Result<bool, StabilityError> {
    decide(p, EtaModel::up_to(p, delay_s), delay_s)
}

fn decide(p: &TwoPortParams, model: EtaModel, delay_s: f64) -> Result<bool, StabilityError> {
    p.validate()?;
    validate_delay(delay_s)?;
    if structural_failure(p).is_some() {
        return Ok(false);
    }
    Ok(analyse(&model, Mode::Decide).passes)
}

/// Llewellyn's check at one round-trip delay [s], with eta_min and where.
pub fn check_at_delay(p: &TwoPortParams, delay_s: f64) -> Result<DelayCheck, StabilityError> {
    check(p, EtaModel::new(p, delay_s), delay_s)
}

/// Llewellyn's check at every round-trip delay in [0, `delay_s`] (eq.
/// 5.15), with eta_min, the frequency and the delay where it is reached.
/// A two-port that passes at `delay_s` itself but not below fails with
/// [`FailedCondition::EtaBelowOneAtShorterDelay`].
pub fn check_up_to_delay(p: &TwoPortParams, delay_s: f64) -> Result<DelayCheck, StabilityError> {
    let mut c = check(p, EtaModel::up_to(p, delay_s), delay_s)?;
    if c.failed_condition == Some(FailedCondition::EtaBelowOne) && is_absolutely_stable(p, delay_s)?
    {
        c.failed_condition = Some(FailedCondition::EtaBelowOneAtShorterDelay);
    }
    Ok(c)
}

fn check(p: &TwoPortParams, model: EtaModel, delay_s: f64) -> Result<DelayCheck, StabilityError> {
    p.validate()?;
    validate_delay(delay_s)?;
    let bound = model.low_frequency_bound();
    if let Some(failed) = structural_failure(p) {
        let (eta_min, omega) = model.sampled_min();
        return Ok(DelayCheck {
            absolutely_stable: false,
            delay_s,
            eta_min,
            omega_at_min_rad_s: omega,
            delay_at_min_s: model.worst_delay_s(omega),
            failed_condition: Some(failed),
            low_frequency_delay_bound_s: bound,
        });
    }
    let out = analyse(&model, Mode::Report);
    Ok(DelayCheck {
        absolutely_stable: out.passes,
        delay_s,
        eta_min: out.eta_min,
        omega_at_min_rad_s: out.omega,
        delay_at_min_s: model.worst_delay_s(out.omega),
        failed_condition: (!out.passes).then_some(FailedCondition::EtaBelowOne),
        low_frequency_delay_bound_s: bound,
    })
}

/// [`check_up_to_delay`] plus [`max_delay_s`]: what the handshake certifies.
pub fn check_stability(p: &TwoPortParams, delay_s: f64) -> Result<StabilityReport, StabilityError> {
    let c = check_up_to_delay(p, delay_s)?;
    let max_delay_s = max_delay_s(p)?;
    Ok(StabilityReport {
        absolutely_stable: c.absolutely_stable,
        delay_s: c.delay_s,
        eta_min: c.eta_min,
        omega_at_min_rad_s: c.omega_at_min_rad_s,
        delay_at_min_s: c.delay_at_min_s,
        failed_condition: c.failed_condition,
        max_delay_s,
        low_frequency_delay_bound_s: c.low_frequency_delay_bound_s,
    })
}

/// Largest round-trip delay T [s] such that every delay in [0, T] passes;
/// None if it fails at T = 0. "Every delay in [0, T] passes" (eq. 5.15) is
/// monotone in T, so T is bisected on it to 1e-7 relative, with nothing
/// to miss between steps. The upper limit is [`MAX_DELAY_CAP_S`] or the
/// low-frequency bound (a necessary condition), whichever is smaller; a
/// result equal to the cap means "at least".
pub fn max_delay_s(p: &TwoPortParams) -> Result<Option<f64>, StabilityError> {
    p.validate()?;
    if structural_failure(p).is_some() || !is_absolutely_stable(p, 0.0)? {
        return Ok(None);
    }
    // Any T > 0 makes cos reach -1 at high frequency: the tail limit decides.
    if EtaModel::new(p, 1.0).tail().limit < 1.0 - ETA_TOLERANCE {
        return Ok(Some(0.0));
    }
    let mut t_up = MAX_DELAY_CAP_S;
    if let Some(b) = EtaModel::new(p, 0.0).low_frequency_bound() {
        t_up = t_up.min(b * (1.0 + 1e-12));
    }
    if t_up <= 0.0 {
        return Ok(Some(0.0));
    }
    let passes = |t: f64| analyse(&EtaModel::up_to(p, t), Mode::Decide).passes;
    if passes(t_up) {
        return Ok(Some(t_up));
    }
    let (mut lo, mut hi) = (0.0, t_up);
    for _ in 0..200 {
        if hi - lo <= 1e-7 * hi {
            break;
        }
        // Geometric once a passing delay is known: the answer may be many
        // decades below the upper limit.
        let mid = if lo > 0.0 { (lo * hi).sqrt() } else { 0.5 * hi };
        if passes(mid) {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(Some(lo))
}

// ---------------------------------------------------------------------------
// The model and the search.

#[derive(Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// Find eta_min to ETA_REPORT_ACCURACY and decide.
    Report,
    /// Only decide; stop at the first failure.
    Decide,
}

struct Outcome {
    passes: bool,
    eta_min: f64,
    omega: Option<f64>,
}

/// Behaviour beyond w_far (module doc).
struct Tail {
    /// liminf of eta as w -> infinity.
    limit: f64,
    /// Proven lower bound of eta on [w_far, inf).
    lower_bound: f64,
    w_far: f64,
}

/// eta and the pieces its interval bounds need, at one frequency.
#[derive(Clone, Copy)]
struct Sample {
    w: f64,
    lag_f: f64,
    lag_p: f64,
    /// lag_f + lag_p + w T >= 0, increasing in w (T: the largest delay).
    psi: f64,
    /// lag_f + lag_p + w T_lo <= psi, increasing in w (T_lo: the smallest
    /// delay; = psi for one delay).
    psi_lo: f64,
    /// 1/(|Ff| |Fp|), increasing.
    q: f64,
    /// D(w) = (k̄s - m̄s w^2)^2 + b̄s^2 w^2, convex in w^2.
    d: f64,
    /// w^2/D(w) (its w -> 0 limit at w = 0), unimodal.
    p: f64,
    /// min of eta over the delays in [T_lo, T].
    eta: f64,
}

struct EtaModel {
    /// The largest delay checked [s].
    t: f64,
    /// The smallest [s]: `t` for one delay, 0 for every delay up to `t`.
    t_lo: f64,
    k: f64,
    ms: f64,
    bs: f64,
    ks: f64,
    ff: FilterSpec,
    fp: FilterSpec,
}

fn wc_rad_s(f: &FilterSpec) -> f64 {
    2.0 * PI * f.cutoff_hz
}

/// sup of lag(w)/w over [a, b] for one filter [s].
fn lag_rate_sup(f: &FilterSpec, a: f64, lag_a: f64, b: f64, lag_b: f64) -> f64 {
    let wc = wc_rad_s(f);
    match f.order {
        0 => 0.0,
        // atan(x)/x decreases.
        1 => {
            if a > 0.0 {
                lag_a / a
            } else {
                1.0 / wc
            }
        }
        // Rises up to x* then falls.
        _ => {
            let xs = X2_STAR * wc;
            if b <= xs * (1.0 - 1e-6) {
                if b > 0.0 {
                    lag_b / b
                } else {
                    SQRT_2 / wc
                }
            } else if a >= xs * (1.0 + 1e-6) {
                lag_a / a
            } else {
                R2_MAX * (1.0 + 1e-9) / wc
            }
        }
    }
}

/// min of cos over [lo, hi] (lo <= hi).
pub(crate) fn min_cos(lo: f64, hi: f64) -> f64 {
    let k = ((lo - PI) / TAU).ceil();
    if PI + TAU * k <= hi {
        -1.0
    } else {
        lo.cos().min(hi.cos())
    }
}

impl EtaModel {
    /// eta at the one delay `t`.
    fn new(p: &TwoPortParams, t: f64) -> Self {
        EtaModel {
            t,
            t_lo: t,
            k: 2.0 * p.master_damping_nms_per_rad * p.slave_damping_ns_per_m
                / (p.lever_arm_m * p.position_scale_m_per_rad * p.force_scale),
            ms: p.slave_mass_kg,
            bs: p.slave_damping_ns_per_m,
            ks: p.slave_stiffness_n_per_m,
            ff: p.force_filter,
            fp: p.position_filter,
        }
    }

    /// The min of eta over every delay in [0, `t`] (eq. 5.15).
    fn up_to(p: &TwoPortParams, t: f64) -> Self {
        EtaModel {
            t_lo: 0.0,
            ..EtaModel::new(p, t)
        }
    }

    fn is_range(&self) -> bool {
        self.t_lo < self.t
    }

    /// min of cos over the phases the delays give at one w.
    fn cos_min(&self, psi_lo: f64, psi: f64) -> f64 {
        if self.is_range() {
            min_cos(psi_lo, psi)
        } else {
            psi.cos()
        }
    }

    /// The delay in [t_lo, t] where eta is smallest at `omega` (as reported:
    /// Some(0) the w -> 0 limit, None w -> infinity, both decided at `t`):
    /// the first where the phase reaches an odd multiple of pi, else the end
    /// of the range with the smaller cos.
    fn worst_delay_s(&self, omega: Option<f64>) -> f64 {
        let w = match omega {
            Some(w) if w > 0.0 && self.is_range() => w,
            _ => return self.t,
        };
        let lag = filter_lag_rad(&self.ff, w) + filter_lag_rad(&self.fp, w);
        let (lo, hi) = (lag + w * self.t_lo, lag + w * self.t);
        let first_odd = PI + TAU * ((lo - PI) / TAU).ceil();
        if first_odd <= hi {
            ((first_odd - lag) / w).clamp(self.t_lo, self.t)
        } else if lo.cos() < hi.cos() {
            self.t_lo
        } else {
            self.t
        }
    }

    fn order(&self) -> u8 {
        self.ff.order + self.fp.order
    }

    fn dc_lag_s(&self) -> f64 {
        filter_dc_lag_s(&self.ff) + filter_dc_lag_s(&self.fp)
    }

    /// w^2/D at w = 0 (limit).
    fn p_zero(&self) -> f64 {
        if self.ks == 0.0 && self.bs != 0.0 {
            1.0 / (self.bs * self.bs)
        } else {
            0.0
        }
    }

    fn term2_zero(&self) -> f64 {
        if self.k == 0.0 {
            0.0
        } else {
            self.k * self.p_zero()
        }
    }

    fn sample(&self, w: f64) -> Sample {
        if w == 0.0 {
            return Sample {
                w,
                lag_f: 0.0,
                lag_p: 0.0,
                psi: 0.0,
                psi_lo: 0.0,
                q: 1.0,
                d: self.ks * self.ks,
                p: self.p_zero(),
                eta: 1.0 + self.term2_zero(),
            };
        }
        let lag_f = filter_lag_rad(&self.ff, w);
        let lag_p = filter_lag_rad(&self.fp, w);
        let psi = lag_f + lag_p + w * self.t;
        let psi_lo = lag_f + lag_p + w * self.t_lo;
        let q = 1.0 / (self.ff.magnitude_sq(w) * self.fp.magnitude_sq(w)).sqrt();
        let r = self.ks - self.ms * w * w;
        let d = r * r + self.bs * self.bs * w * w;
        let p = if d > 0.0 { w * w / d } else { 0.0 };
        let term2 = if self.k == 0.0 { 0.0 } else { self.k * p * q };
        Sample {
            w,
            lag_f,
            lag_p,
            psi,
            psi_lo,
            q,
            d,
            p,
            eta: self.cos_min(psi_lo, psi) + term2,
        }
    }

    /// Rigorous lower bound of eta on [a.w, b.w] and the delays checked (K
    /// >= 0 assumed: only used once the structural conditions hold).
    fn lower_bound(&self, a: &Sample, b: &Sample) -> f64 {
        let term2_lb = if self.k == 0.0 {
            0.0
        } else {
            self.k * a.q * a.p.min(b.p)
        };
        // Every phase on [a, b] at every delay lies in [psi_lo(a), psi(b)].
        let plain = min_cos(a.psi_lo, b.psi) + term2_lb;
        // The ratio form bounds eta at the largest delay; over a range that
        // is the minimum only while cos decreases over the phases (psi <= pi).
        let ratio_valid_to = if self.is_range() { PI } else { TAU };
        if b.psi > ratio_valid_to {
            return plain;
        }
        // Ratio form: eta - 1 = w^2 (u - v), u = term2/w^2 = K Q/D,
        // v = (1 - cos psi)/w^2 = (psi/w)^2 sinc^2(psi/2)/2, psi <= 2 pi.
        let dmax = a.d.max(b.d);
        let u_lb = if self.k == 0.0 || dmax == 0.0 {
            0.0
        } else {
            self.k * a.q / dmax
        };
        let rate = self.t
            + lag_rate_sup(&self.ff, a.w, a.lag_f, b.w, b.lag_f)
            + lag_rate_sup(&self.fp, a.w, a.lag_p, b.w, b.lag_p);
        let half = 0.5 * a.psi;
        let sinc = if half < 1e-8 { 1.0 } else { half.sin() / half };
        let v_ub = 0.5 * rate * rate * sinc * sinc;
        let diff = u_lb - v_ub;
        let ratio = 1.0 + diff * if diff >= 0.0 { a.w * a.w } else { b.w * b.w };
        plain.max(ratio)
    }

    /// a2 >= -tolerance: the w -> 0 side (module doc). Also true when
    /// term2(0+) > 0.
    fn low_frequency_ok(&self) -> bool {
        if self.term2_zero() > 0.0 {
            return true;
        }
        let c = self.c_low();
        let lag = self.t + self.dc_lag_s();
        let half_sq = 0.5 * lag * lag;
        c - half_sq >= -ETA_TOLERANCE * c.max(half_sq)
    }

    /// term2 ~ c w^2 as w -> 0: c = K/k̄s^2 [s^2].
    fn c_low(&self) -> f64 {
        if self.k > 0.0 && self.ks > 0.0 {
            self.k / (self.ks * self.ks)
        } else {
            0.0
        }
    }

    fn low_frequency_bound(&self) -> Option<f64> {
        if self.term2_zero() > 0.0 {
            return None;
        }
        Some((2.0 * self.c_low()).sqrt() - self.dc_lag_s())
    }

    /// Smallest and largest characteristic frequency [rad/s].
    fn freq_span(&self) -> (f64, f64) {
        let mut f: Vec<f64> = Vec::with_capacity(9);
        if self.t > 0.0 {
            f.push(1.0 / self.t);
        }
        for spec in [&self.ff, &self.fp] {
            if spec.order > 0 {
                f.push(wc_rad_s(spec));
            }
        }
        let (ks, bs, k) = (self.ks.abs(), self.bs.abs(), self.k.abs());
        if ks > 0.0 {
            f.push((ks / self.ms).sqrt());
        }
        if bs > 0.0 {
            f.push(bs / self.ms);
            if ks > 0.0 {
                f.push(ks / bs);
            }
        }
        if k > 0.0 && ks > 0.0 {
            f.push(ks / k.sqrt());
        }
        let f: Vec<f64> = f
            .into_iter()
            .filter(|x| x.is_finite() && *x > 0.0)
            .collect();
        if f.is_empty() {
            return (1.0, 1.0);
        }
        let lo = f.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = f.iter().cloned().fold(0.0, f64::max);
        (lo, hi)
    }

    fn tail(&self) -> Tail {
        let n = self.order();
        let (_, f_hi) = self.freq_span();
        let mut w_far = 1e3 * f_hi;
        let cap = 1e15 * f_hi;
        if self.k > 0.0 && n >= 2 {
            let prod = [&self.ff, &self.fp]
                .iter()
                .map(|s| wc_rad_s(s).powi(s.order as i32))
                .product::<f64>();
            let ms2 = self.ms * self.ms;
            let b2 =
                |w: f64| self.k * w.powi(n as i32) / (prod * (ms2 * w * w + self.bs * self.bs));
            let l = if n == 2 {
                self.k / (ms2 * prod)
            } else {
                f64::INFINITY
            };
            let target = if l > 2.0 { 2.0 } else { l * (1.0 - 1e-9) };
            if b2(w_far) < target {
                if n == 2 {
                    let need = (self.bs / self.ms) * (target / (l - target)).sqrt();
                    w_far = w_far.max(need * (1.0 + 1e-6));
                } else {
                    while b2(w_far) < target && w_far < cap {
                        w_far *= 2.0;
                    }
                }
            }
            w_far = w_far.min(cap);
            let limit = if l.is_infinite() {
                f64::INFINITY
            } else if self.t > 0.0 {
                l - 1.0
            } else {
                -1.0 + l
            };
            return Tail {
                limit,
                lower_bound: -1.0 + b2(w_far),
                w_far,
            };
        }
        // term2 -> 0 (n < 2, or K = 0).
        let (limit, lower_bound) = if self.t > 0.0 {
            (-1.0, -1.0)
        } else {
            // psi -> n pi/2 monotonically.
            match n {
                0 => (1.0, 1.0),
                1 => (0.0, 0.0),
                _ => (-1.0, -1.0),
            }
        };
        Tail {
            limit,
            lower_bound,
            w_far,
        }
    }

    /// Plain sampled minimum, for reporting when the structural conditions
    /// already fail (the bounds above assume K >= 0).
    fn sampled_min(&self) -> (f64, Option<f64>) {
        let (f_lo, f_hi) = self.freq_span();
        let (w_lo, w_hi) = (1e-3 * f_lo, 1e3 * f_hi);
        let steps = 200_000usize;
        let ratio = (w_hi / w_lo).powf(1.0 / steps as f64);
        let mut best = (f64::INFINITY, None);
        let mut w = w_lo;
        for _ in 0..=steps {
            let e = self.sample(w).eta;
            if e < best.0 {
                best = (e, Some(w));
            }
            w *= ratio;
        }
        best
    }

    /// Golden-section minimum of eta on [a, b] (a local polish).
    fn golden(&self, mut a: f64, mut b: f64) -> (f64, f64) {
        let g = 0.5 * (5f64.sqrt() - 1.0);
        let mut c = b - g * (b - a);
        let mut d = a + g * (b - a);
        let (mut fc, mut fd) = (self.sample(c).eta, self.sample(d).eta);
        for _ in 0..60 {
            if b - a <= 1e-13 * b {
                break;
            }
            if fc < fd {
                b = d;
                d = c;
                fd = fc;
                c = b - g * (b - a);
                fc = self.sample(c).eta;
            } else {
                a = c;
                c = d;
                fc = fd;
                d = a + g * (b - a);
                fd = self.sample(d).eta;
            }
        }
        if fc < fd {
            (fc, c)
        } else {
            (fd, d)
        }
    }
}

struct Node {
    lb: f64,
    a: Sample,
    b: Sample,
    polished: bool,
}

impl PartialEq for Node {
    fn eq(&self, other: &Self) -> bool {
        self.lb.total_cmp(&other.lb) == Ordering::Equal
    }
}
impl Eq for Node {}
impl PartialOrd for Node {
    fn partial_cmp(&self, other: &Self) -> Option<Ordering> {
        Some(self.cmp(other))
    }
}
impl Ord for Node {
    // Min-heap on the lower bound: the most suspicious interval first.
    fn cmp(&self, other: &Self) -> Ordering {
        other.lb.total_cmp(&self.lb)
    }
}

struct Best {
    val: f64,
    omega: Option<f64>,
}

impl Best {
    fn offer(&mut self, val: f64, omega: Option<f64>) {
        if val < self.val {
            self.val = val;
            self.omega = omega;
        }
    }
}

/// The eta part of condition 3 (structural conditions assumed to hold).
fn analyse(m: &EtaModel, mode: Mode) -> Outcome {
    let pass_level = 1.0 - ETA_TOLERANCE;
    let low_ok = m.low_frequency_ok();
    let low_limit = 1.0 + m.term2_zero();
    let fail = |val: f64, omega: Option<f64>| Outcome {
        passes: false,
        eta_min: val,
        omega,
    };
    if mode == Mode::Decide && !low_ok {
        return fail(low_limit, Some(0.0));
    }
    // No delay, no filter: eta = 1 + term2 >= 1 everywhere.
    if m.t == 0.0 && m.order() == 0 {
        return Outcome {
            passes: low_ok,
            eta_min: 1.0,
            omega: if m.term2_zero() == 0.0 {
                Some(0.0)
            } else {
                None
            },
        };
    }
    let tail = m.tail();
    let tail_uncertified = tail.lower_bound < pass_level && tail.limit >= pass_level;
    let tail_ok = tail.lower_bound >= pass_level;
    if mode == Mode::Decide && !tail_ok {
        return fail(tail.limit.min(tail.lower_bound), None);
    }

    let mut best = Best {
        val: low_limit,
        omega: Some(0.0),
    };
    best.offer(
        if tail_uncertified {
            tail.lower_bound
        } else {
            tail.limit
        },
        None,
    );

    // Initial intervals: [0, w_lo], then geometric up to w_far.
    let (f_lo, _) = m.freq_span();
    let w_lo = 1e-3 * f_lo;
    let mut heap = BinaryHeap::new();
    let mut prev = m.sample(0.0);
    let mut w = w_lo;
    loop {
        let s = m.sample(w);
        best.offer(s.eta, Some(s.w));
        heap.push(Node {
            lb: m.lower_bound(&prev, &s),
            a: prev,
            b: s,
            polished: false,
        });
        if w >= tail.w_far {
            break;
        }
        prev = s;
        w = (w * 1.25).min(tail.w_far);
    }

    let needs_work = |lb: f64, best: &Best| {
        (mode == Mode::Report && lb < best.val - ETA_REPORT_ACCURACY)
            || (best.val >= pass_level && lb < pass_level)
    };
    let mut splits = 0usize;
    let mut unresolved = f64::INFINITY;
    while let Some(node) = heap.pop() {
        if !needs_work(node.lb, &best) {
            break;
        }
        if mode == Mode::Decide && best.val < pass_level {
            break;
        }
        let (a, b) = (node.a, node.b);
        if a.w == 0.0 && b.w < w_lo * 1e-9 {
            continue; // w -> 0 itself is decided by a2 (low_ok).
        }
        if b.w - a.w <= 1e-13 * b.w {
            continue; // bound is tight here; endpoints already offered.
        }
        splits += 1;
        if splits > MAX_SPLITS {
            unresolved = node.lb;
            break;
        }
        let mid = if a.w > 0.0 && b.w > 2.0 * a.w {
            (a.w * b.w).sqrt()
        } else {
            0.5 * (a.w + b.w)
        };
        let s = m.sample(mid);
        best.offer(s.eta, Some(mid));
        let mut polished = node.polished;
        if !polished
            && a.w > 0.0
            && b.w <= 1.01 * a.w
            && b.psi - a.psi <= 0.5 * PI
            && s.eta < a.eta
            && s.eta < b.eta
        {
            let (val, at) = m.golden(a.w, b.w);
            best.offer(val, Some(at));
            polished = true;
        }
        heap.push(Node {
            lb: m.lower_bound(&a, &s),
            a,
            b: s,
            polished,
        });
        heap.push(Node {
            lb: m.lower_bound(&s, &b),
            a: s,
            b,
            polished,
        });
    }

    let mut passes = low_ok && tail_ok && best.val >= pass_level;
    if passes && unresolved < pass_level {
        // Budget exhausted before certifying: refuse, report the bound.
        passes = false;
        best.val = unresolved;
        best.omega = None;
    }
    Outcome {
        passes,
        eta_min: best.val,
        omega: best.omega,
    }
}
