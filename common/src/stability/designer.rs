//! Gain designer: what to change so a round-trip delay passes Llewellyn's
//! check (DESIGN §5), one parameter at a time, and whole gain sets for a
//! target delay.
//!
//! The trade-off it navigates (DESIGN §5, and the check's module doc): with
//! K = 2 b̄m b̄s / (Lm kp kf),
//! - low frequencies need (T + filter lag)^2 <= 2 K / k̄s^2: delay costs slave
//!   stiffness, bought back by master damping or slave damping or a smaller
//!   force scale;
//! - mid frequencies (where the delay makes cos reach -1) need
//!   term2 ~ K / b̄s^2 = 2 R >= 2 with R = b̄m / (Lm kp kf b̄s): slave damping
//!   may not exceed the master damping seen through the scalings;
//! - high frequencies need the filters' orders to add to 2 or more and
//!   K / (m̄s^2 prod wc_i) >= 2: the filters must cut off below about b̄s/m̄s,
//!   and their lag adds to T at low frequency.

use super::llewellyn::{check_up_to_delay, is_stable_up_to_delay, max_delay_s, DelayCheck};
use super::two_port::{filter_dc_lag_s, validate_delay, StabilityError, TwoPortParams};
use crate::control::filter::FilterSpec;
use serde::{Deserialize, Serialize};

/// One parameter set by config key (see `two_port::PARAMETER_KEYS`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Setting {
    pub key: String,
    pub value: f64,
}

/// What one parameter, changed alone, must become for the delay to pass.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Suggestion {
    /// Config key, e.g. "master.desired.damping".
    pub parameter: String,
    /// Its current value (SI units of the key).
    pub current: f64,
    /// The boundary value that passes (see `note`); None when no value in
    /// the searched range passes.
    pub required: Option<f64>,
    /// Human-readable: what the value means and the range searched.
    pub note: String,
    /// Other settings that go with `required` (e.g. the filter order when the
    /// filter was off). Applied by [`apply_suggestion`].
    pub requires_also: Vec<Setting>,
}

/// Geometric step of the coarse scans.
const SCAN_RATIO: f64 = 1.1;
/// Bisection stops at this relative bracket width.
const BISECT_REL: f64 = 1e-6;
/// Force-filter cutoffs searched [Hz] (a tenth of the 10 kHz loop rate at most).
const CUTOFF_RANGE_HZ: (f64, f64) = (0.01, 1000.0);

#[derive(Clone, Copy, PartialEq, Eq)]
enum Dir {
    Up,
    Down,
}

/// Last value with the same outcome as `start`, and first with the other,
/// walking geometrically from `start` toward `dir` inside [lo, hi].
fn walk(
    pass: &dyn Fn(f64) -> Result<bool, StabilityError>,
    start: f64,
    start_passes: bool,
    dir: Dir,
    lo: f64,
    hi: f64,
) -> Result<Option<(f64, f64)>, StabilityError> {
    let mut prev = start;
    loop {
        let next = match dir {
            Dir::Up => (prev * SCAN_RATIO).min(hi),
            Dir::Down => (prev / SCAN_RATIO).max(lo),
        };
        if next == prev {
            return Ok(None);
        }
        if pass(next)? != start_passes {
            return Ok(Some((prev, next)));
        }
        prev = next;
    }
}

/// Bisect (geometrically) between a passing and a failing value; returns a
/// value that was checked and passes.
fn bisect(
    pass: &dyn Fn(f64) -> Result<bool, StabilityError>,
    mut good: f64,
    mut bad: f64,
) -> Result<f64, StabilityError> {
    for _ in 0..100 {
        if (good - bad).abs() <= BISECT_REL * good.abs().max(bad.abs()) {
            break;
        }
        let mid = (good * bad).sqrt();
        if pass(mid)? {
            good = mid;
        } else {
            bad = mid;
        }
    }
    Ok(good)
}

/// Boundary search for one parameter (module doc of `suggest`).
struct Search<'a> {
    safe: Dir,
    lo: f64,
    hi: f64,
    pass: &'a dyn Fn(f64) -> Result<bool, StabilityError>,
}

enum Found {
    /// Current passes; the extreme passing value toward the unsafe side
    /// (Some) or the search limit still passes (None: value = limit).
    Headroom(f64, bool),
    /// Current fails; nearest passing value toward `dir`.
    Needed(f64, Dir),
    Nothing,
}

impl Search<'_> {
    fn run(&self, current: f64) -> Result<Found, StabilityError> {
        let unsafe_dir = if self.safe == Dir::Up {
            Dir::Down
        } else {
            Dir::Up
        };
        if (self.pass)(current)? {
            return Ok(
                match walk(self.pass, current, true, unsafe_dir, self.lo, self.hi)? {
                    Some((good, bad)) => Found::Headroom(bisect(self.pass, good, bad)?, true),
                    None => Found::Headroom(
                        if unsafe_dir == Dir::Up {
                            self.hi
                        } else {
                            self.lo
                        },
                        false,
                    ),
                },
            );
        }
        Ok(
            match walk(self.pass, current, false, self.safe, self.lo, self.hi)? {
                Some((bad, good)) => Found::Needed(bisect(self.pass, good, bad)?, self.safe),
                None => Found::Nothing,
            },
        )
    }
}

/// Where to start when the current value is 0 (SI units of the key).
fn zero_start(key: &str) -> f64 {
    match key {
        "master.desired.damping" => 1e-9,
        _ => 1.0,
    }
}

fn passes_with(
    p: &TwoPortParams,
    delay_s: f64,
    key: &str,
    value: f64,
) -> Result<bool, StabilityError> {
    let q = p.with(key, value)?;
    if q.validate().is_err() {
        return Ok(false);
    }
    // What a certificate for delay_s needs: every delay up to it (eq. 5.15).
    is_stable_up_to_delay(&q, delay_s)
}

/// For every round-trip delay up to `delay_s` [s] (what a certificate for
/// `delay_s` needs, eq. 5.15), each of these changed alone, the rest fixed: the smallest desired master damping b̄m, the largest desired slave
/// stiffness k̄s, the largest force scale kf, and the force-filter cutoff.
///
/// `required` is a value that was checked and passes, at a boundary found by
/// a coarse geometric scan (10 % steps, so the pass set need not be an
/// interval) from the current value, then bisection to 1e-6:
/// - current fails: the nearest passing value in the safe direction (b̄m up,
///   k̄s down, kf down);
/// - current passes: the extreme passing value before the first failure in
///   the unsafe direction (headroom: b̄m down, k̄s up, kf up).
///
/// Cutoffs pass in a window (too high: the tail fails; too low: the lag
/// fails). Passing now: `required` is the lowest passing cutoff, the note
/// gives the window. Failing: the highest passing cutoff below the current
/// one (least lag), else the lowest passing one above it.
/// When the force filter is off (order 0) the cutoff suggestion tries orders
/// 1 and 2, keeps the one with the smaller DC lag at its highest passing
/// cutoff, and carries the order in `requires_also`.
pub fn suggest(p: &TwoPortParams, delay_s: f64) -> Result<Vec<Suggestion>, StabilityError> {
    p.validate()?;
    validate_delay(delay_s)?;
    let mut out = Vec::with_capacity(4);
    let scalar = |key: &'static str, safe: Dir, span: (f64, f64), what: &str, unit: &str| {
        let current = p.get(key)?;
        let pass = |v: f64| passes_with(p, delay_s, key, v);
        // A zero current value (no damping, no stiffness) has no scale of its
        // own: search around a small absolute value instead.
        let start = if current > 0.0 {
            current
        } else {
            zero_start(key)
        };
        let s = Search {
            safe,
            lo: start * span.0,
            hi: start * span.1,
            pass: &pass,
        };
        let found = s.run(start)?;
        Ok::<Suggestion, StabilityError>(describe(
            key, current, found, what, unit, delay_s, s.lo, s.hi,
        ))
    };
    out.push(scalar(
        "master.desired.damping",
        Dir::Up,
        (1e-6, 1e6),
        "smallest desired master damping b̄m",
        "N m s/rad",
    )?);
    out.push(scalar(
        "slave.desired.stiffness",
        Dir::Down,
        (1e-8, 1e4),
        "largest desired slave stiffness k̄s",
        "N/m",
    )?);
    out.push(scalar(
        "scaling.force",
        Dir::Down,
        (1e-8, 1e4),
        "largest force scale kf",
        "",
    )?);
    out.push(force_cutoff(p, delay_s)?);
    Ok(out)
}

#[allow(clippy::too_many_arguments)]
fn describe(
    key: &str,
    current: f64,
    found: Found,
    what: &str,
    unit: &str,
    delay_s: f64,
    lo: f64,
    hi: f64,
) -> Suggestion {
    // T as a person reads it (0.2022, not 0.20220000000000002).
    let t_s = crate::fmt::num(delay_s);
    let unit = if unit.is_empty() {
        String::new()
    } else {
        format!(" {unit}")
    };
    let (required, note) = match found {
        Found::Headroom(v, true) => (
            Some(v),
            format!(
                "passes now at every T up to {t_s} s; {what} that still passes (the rest fixed): \
                 {v:.6e}{unit}"
            ),
        ),
        Found::Headroom(v, false) => (
            Some(v),
            format!(
                "passes now at every T up to {t_s} s and still passes at the search limit \
                 {v:.6e}{unit}"
            ),
        ),
        Found::Needed(v, dir) => (
            Some(v),
            format!(
                "fails at some T up to {t_s} s; {what} that passes: {} to {v:.6e}{unit} \
                 (the rest fixed)",
                if dir == Dir::Up { "raise" } else { "lower" }
            ),
        ),
        Found::Nothing => (
            None,
            format!(
                "fails at some T up to {t_s} s and no value in [{lo:.3e}, {hi:.3e}]{unit} \
                 passes with the rest fixed: change another parameter"
            ),
        ),
    };
    Suggestion {
        parameter: key.to_string(),
        current,
        required,
        note,
        requires_also: Vec::new(),
    }
}

/// The passing window [low, high] of cutoffs around a passing cutoff `at`.
fn cutoff_window(
    pass: &dyn Fn(f64) -> Result<bool, StabilityError>,
    at: f64,
    lo: f64,
    hi: f64,
) -> Result<(f64, f64), StabilityError> {
    let low = match walk(pass, at, true, Dir::Down, lo, hi)? {
        Some((good, bad)) => bisect(pass, good, bad)?,
        None => lo,
    };
    let high = match walk(pass, at, true, Dir::Up, lo, hi)? {
        Some((good, bad)) => bisect(pass, good, bad)?,
        None => hi,
    };
    Ok((low, high))
}

/// Force-filter cutoff with the order kept. Cutoffs pass in a window: too
/// high and the high-frequency tail fails, too low and the lag fails at low
/// frequency.
fn kept_order_cutoff(p: &TwoPortParams, delay_s: f64) -> Result<Suggestion, StabilityError> {
    let t_s = crate::fmt::num(delay_s);
    let key = "filters.force.cutoff_hz";
    let order = p.force_filter.order;
    let current = p.force_filter.cutoff_hz;
    let (lo, hi) = (
        CUTOFF_RANGE_HZ.0.min(current),
        CUTOFF_RANGE_HZ.1.max(current),
    );
    let pass = |v: f64| passes_with(p, delay_s, key, v);
    let (required, note) = if pass(current)? {
        let (low, high) = cutoff_window(&pass, current, lo, hi)?;
        (
            Some(low),
            format!(
                "passes now at every T up to {t_s} s; lowest force-filter cutoff that still passes \
                 (order {order} kept, the rest fixed): {low:.6e} Hz; cutoffs from {low:.6e} \
                 to {high:.6e} Hz pass"
            ),
        )
    } else if let Some((bad, good)) = walk(&pass, current, false, Dir::Down, lo, hi)? {
        let at = bisect(&pass, good, bad)?;
        let (low, _) = cutoff_window(&pass, at, lo, hi)?;
        (
            Some(at),
            format!(
                "fails at some T up to {t_s} s; lower the force-filter cutoff (order {order} kept, \
                 the rest fixed) to at most {at:.6e} Hz, the highest that passes (least \
                 lag); it passes down to {low:.6e} Hz"
            ),
        )
    } else if let Some((bad, good)) = walk(&pass, current, false, Dir::Up, lo, hi)? {
        let at = bisect(&pass, good, bad)?;
        (
            Some(at),
            format!(
                "fails at some T up to {t_s} s; the filter lags too much: raise the force-filter \
                 cutoff (order {order} kept, the rest fixed) to at least {at:.6e} Hz"
            ),
        )
    } else {
        (
            None,
            format!(
                "fails at some T up to {t_s} s and no force-filter cutoff in [{lo:.3e}, {hi:.3e}] \
                 Hz passes (order {order} kept, the rest fixed): change another parameter"
            ),
        )
    };
    Ok(Suggestion {
        parameter: key.to_string(),
        current,
        required,
        note,
        requires_also: Vec::new(),
    })
}

fn force_cutoff(p: &TwoPortParams, delay_s: f64) -> Result<Suggestion, StabilityError> {
    let t_s = crate::fmt::num(delay_s);
    let key = "filters.force.cutoff_hz";
    let (lo, hi) = CUTOFF_RANGE_HZ;
    if p.force_filter.order > 0 {
        return kept_order_cutoff(p, delay_s);
    }
    // Filter off: try each order, highest passing cutoff (least lag).
    let mut options = Vec::new();
    for order in [1u8, 2] {
        let q = TwoPortParams {
            force_filter: FilterSpec {
                order,
                cutoff_hz: hi,
            },
            ..*p
        };
        let pass = |v: f64| passes_with(&q, delay_s, key, v);
        let found = if pass(hi)? {
            Some(hi)
        } else {
            match walk(&pass, hi, false, Dir::Down, lo, hi)? {
                Some((bad, good)) => Some(bisect(&pass, good, bad)?),
                None => None,
            }
        };
        if let Some(c) = found {
            let lag = filter_dc_lag_s(&FilterSpec {
                order,
                cutoff_hz: c,
            });
            options.push((order, c, lag));
        }
    }
    let tried = options
        .iter()
        .map(|(o, c, l)| format!("order {o}: <= {c:.4e} Hz (DC lag {:.3e} s)", l))
        .collect::<Vec<_>>()
        .join("; ");
    let best = options.iter().cloned().min_by(|a, b| a.2.total_cmp(&b.2));
    Ok(match best {
        Some((order, c, _)) => Suggestion {
            parameter: key.to_string(),
            current: p.force_filter.cutoff_hz,
            required: Some(c),
            note: format!(
                "force filter is off; at every T up to {t_s} s a filter of order {order} with \
                 cutoff {c:.6e} Hz passes (highest passing cutoff, least lag); tried {tried}"
            ),
            requires_also: vec![Setting {
                key: "filters.force.order".to_string(),
                value: order as f64,
            }],
        },
        None => Suggestion {
            parameter: key.to_string(),
            current: p.force_filter.cutoff_hz,
            required: None,
            note: format!(
                "force filter is off; no order-1 or order-2 force filter with cutoff in \
                 [{lo}, {hi}] Hz passes at every T up to {t_s} s with the rest fixed"
            ),
            requires_also: Vec::new(),
        },
    })
}

/// The parameters with one suggestion applied (`required` and `requires_also`).
pub fn apply_suggestion(
    p: &TwoPortParams,
    s: &Suggestion,
) -> Result<TwoPortParams, StabilityError> {
    let v = s
        .required
        .ok_or_else(|| StabilityError::NoPassingValue(s.parameter.clone()))?;
    let mut q = p.with(&s.parameter, v)?;
    for extra in &s.requires_also {
        q = q.with(&extra.key, extra.value)?;
    }
    Ok(q)
}

// ---------------------------------------------------------------------------
// Whole gain sets.

/// What a gain set must achieve, and the operator-feel choices it keeps.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DesignGoal {
    /// Round-trip delay to certify [s].
    pub delay_s: f64,
    /// The design is accepted only if max_delay_s >= margin * delay_s (>= 1).
    pub delay_margin: f64,
    /// Damping the operator feels at the handle, b̄m/Lm^2 [N s/m].
    pub handle_damping_ns_per_m: f64,
    /// kf [-]: handle newtons per needle newton.
    pub force_scale: f64,
}

/// A designed gain set, its check at the goal delay and its delay margin.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct GainDesign {
    pub params: TwoPortParams,
    pub check: DelayCheck,
    pub max_delay_s: Option<f64>,
    /// Trade-off and what was chosen, in words.
    pub notes: Vec<String>,
}

/// Filter structures tried: (force order, position order).
const STRUCTURES: [(u8, u8); 3] = [(1, 1), (2, 0), (0, 2)];

/// Designs a gain set for `goal` starting from `base` (e.g. Table 1): keeps
/// j̄m, k̄m, Lm, m̄s and kp, sets b̄m from the handle damping and kf from the
/// goal, and chooses the slave damping b̄s, the filters (structure and a
/// common cutoff) and the largest slave stiffness k̄s that pass at
/// `delay_margin * delay_s` with max_delay_s at least that. The objective is
/// the stiffest slave (smallest position error under cell force), because
/// the operator-feel parameters are the caller's choice.
pub fn design_gain_set(
    base: &TwoPortParams,
    goal: &DesignGoal,
) -> Result<GainDesign, StabilityError> {
    base.validate()?;
    validate_delay(goal.delay_s)?;
    if !(goal.delay_margin.is_finite() && goal.delay_margin >= 1.0) {
        return Err(StabilityError::InvalidGoal(
            "delay_margin must be finite and >= 1",
        ));
    }
    if !(goal.handle_damping_ns_per_m.is_finite() && goal.handle_damping_ns_per_m > 0.0) {
        return Err(StabilityError::InvalidGoal(
            "handle_damping_ns_per_m must be finite and > 0",
        ));
    }
    if crate::config::ScalingConfig::check_force_scale(goal.force_scale).is_err() {
        return Err(StabilityError::InvalidGoal(
            "force_scale (scaling.force) must be a finite number > 0",
        ));
    }
    let t_design = goal.delay_s * goal.delay_margin;
    let mut p = *base;
    p.master_damping_nms_per_rad = goal.handle_damping_ns_per_m * p.lever_arm_m * p.lever_arm_m;
    p.force_scale = goal.force_scale;
    // Plateau ratio R = b̄m/(Lm kp kf b̄s) = 1 at this b̄s (module doc).
    let bs_r1 =
        p.master_damping_nms_per_rad / (p.lever_arm_m * p.position_scale_m_per_rad * p.force_scale);

    let mut best: Option<(f64, TwoPortParams)> = None;
    let consider =
        |best: &mut Option<(f64, TwoPortParams)>, q: TwoPortParams| -> Result<(), StabilityError> {
            if let Some(k) = max_stiffness(&q, t_design)? {
                if best.as_ref().is_none_or(|(bk, _)| k > *bk) {
                    *best = Some((k, q.with("slave.desired.stiffness", k)?));
                }
            }
            Ok(())
        };
    // Coarse: b̄s from R = 4 down to R = 1/2, cutoff from 4x to 1/16x the corner
    // b̄s/m̄s, for each structure.
    for &(of, op) in &STRUCTURES {
        for i in 0..=6 {
            let bs = bs_r1 * 2f64.powf(-2.0 + 0.5 * i as f64);
            let corner_hz = bs / p.slave_mass_kg / (2.0 * std::f64::consts::PI);
            for j in 0..=12 {
                let fc = (corner_hz * 2f64.powf(2.0 - 0.5 * j as f64))
                    .clamp(CUTOFF_RANGE_HZ.0, CUTOFF_RANGE_HZ.1);
                consider(&mut best, with_design(&p, bs, of, op, fc))?;
            }
        }
    }
    let Some((_, mut coarse)) = best else {
        return Err(StabilityError::NoPassingValue(format!(
            "no gain set found for T = {} s with handle damping {} N s/m and kf {}",
            crate::fmt::num(t_design),
            crate::fmt::num(goal.handle_damping_ns_per_m),
            crate::fmt::num(goal.force_scale)
        )));
    };
    // Fine: +-1/4 octave around the coarse optimum in b̄s and cutoff.
    let (of, op) = (coarse.force_filter.order, coarse.position_filter.order);
    let fc0 = if of > 0 {
        coarse.force_filter.cutoff_hz
    } else {
        coarse.position_filter.cutoff_hz
    };
    let bs0 = coarse.slave_damping_ns_per_m;
    for i in -4..=4 {
        for j in -4..=4 {
            let bs = bs0 * 2f64.powf(0.0625 * i as f64);
            let fc =
                (fc0 * 2f64.powf(0.0625 * j as f64)).clamp(CUTOFF_RANGE_HZ.0, CUTOFF_RANGE_HZ.1);
            consider(&mut best, with_design(&p, bs, of, op, fc))?;
        }
    }
    if let Some((_, q)) = best {
        coarse = q;
    }
    // max_stiffness already checked every delay up to t_design (eq. 5.15);
    // max_delay_s, bisected to 1e-7, may land just below it: back off k̄s
    // until it covers t_design, so the reported margin says so too.
    let mut q = coarse;
    let mut backed_off = 0;
    loop {
        let md = max_delay_s(&q)?;
        if md.is_some_and(|m| m >= t_design) {
            break;
        }
        backed_off += 1;
        if backed_off > 60 {
            return Err(StabilityError::NoPassingValue(format!(
                "could not certify [0, {t_design}] s"
            )));
        }
        q.slave_stiffness_n_per_m *= 0.95;
    }
    let check = check_up_to_delay(&q, goal.delay_s)?;
    let max_delay = max_delay_s(&q)?;
    let notes = design_notes(&q, goal, t_design, bs_r1, max_delay);
    Ok(GainDesign {
        params: q,
        check,
        max_delay_s: max_delay,
        notes,
    })
}

fn with_design(p: &TwoPortParams, bs: f64, of: u8, op: u8, fc: f64) -> TwoPortParams {
    let spec = |order: u8| {
        if order == 0 {
            FilterSpec::NONE
        } else {
            FilterSpec {
                order,
                cutoff_hz: fc,
            }
        }
    };
    TwoPortParams {
        slave_damping_ns_per_m: bs,
        force_filter: spec(of),
        position_filter: spec(op),
        ..*p
    }
}

/// Largest k̄s passing at `t` (scan down from a stiff start, then bisect).
fn max_stiffness(p: &TwoPortParams, t: f64) -> Result<Option<f64>, StabilityError> {
    let key = "slave.desired.stiffness";
    let pass = |v: f64| passes_with(p, t, key, v);
    // The low-frequency bound gives a start just above the answer.
    let k_lf = {
        let k = 2.0 * p.master_damping_nms_per_rad * p.slave_damping_ns_per_m
            / (p.lever_arm_m * p.position_scale_m_per_rad * p.force_scale);
        let lag = t + filter_dc_lag_s(&p.force_filter) + filter_dc_lag_s(&p.position_filter);
        if lag > 0.0 {
            (2.0 * k).sqrt() / lag
        } else {
            1e9
        }
    };
    let start = (k_lf * 1.01).min(1e9);
    if pass(start)? {
        return Ok(Some(start));
    }
    Ok(
        match walk(&pass, start, false, Dir::Down, start * 1e-6, start)? {
            Some((bad, good)) => Some(bisect(&pass, good, bad)?),
            None => None,
        },
    )
}

fn design_notes(
    q: &TwoPortParams,
    goal: &DesignGoal,
    t_design: f64,
    bs_r1: f64,
    max_delay: Option<f64>,
) -> Vec<String> {
    let lag = filter_dc_lag_s(&q.force_filter) + filter_dc_lag_s(&q.position_filter);
    vec![
        format!(
            "operator feel: handle damping b̄m/Lm^2 = {:.3} N s/m (b̄m = {:.4e} N m s/rad); \
             force scale kf = {} (1 mN at the needle = {:.3} N at the handle)",
            q.handle_damping_ns_per_m(),
            q.master_damping_nms_per_rad,
            q.force_scale,
            q.force_scale * 1e-3
        ),
        format!(
            "slave: k̄s = {:.4e} N/m, i.e. {:.3} um of position error per mN of cell force; \
             b̄s = {:.4e} N s/m (plateau ratio R = b̄m/(Lm kp kf b̄s) = {:.3})",
            q.slave_stiffness_n_per_m,
            1e3 / q.slave_stiffness_n_per_m,
            q.slave_damping_ns_per_m,
            bs_r1 / q.slave_damping_ns_per_m
        ),
        format!(
            "filters: force order {} at {:.4} Hz, position order {} at {:.4} Hz; total DC \
             lag {:.3e} s, which adds to the network delay at low frequency",
            q.force_filter.order,
            q.force_filter.cutoff_hz,
            q.position_filter.order,
            q.position_filter.cutoff_hz,
            lag
        ),
        format!(
            "certified: every round trip in [0, {:.4e}] s passes (goal {} s x margin {}); \
             max_delay_s = {:?}",
            t_design, goal.delay_s, goal.delay_margin, max_delay
        ),
        "trade-off: (T + lag)^2 <= 4 b̄m b̄s/(Lm kp kf k̄s^2) at low frequency and \
         b̄s <~ b̄m/(Lm kp kf) in mid band: a stiffer slave needs more handle damping or a \
         smaller force scale; longer delay costs stiffness roughly as 1/T"
            .to_string(),
    ]
}
