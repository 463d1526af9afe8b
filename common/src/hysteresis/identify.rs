//! Identification of a (modified) PI model from recorded (voltage,
//! displacement) sweeps by constrained least squares (DESIGN §3).
//!
//! Thresholds: the input is centred on the middle of the recorded voltage
//! range (half-span A) and r_i = i A / n, i = 0..n-1, all below A, so no play
//! is stuck on its first loading. The unknown initial state is dealt with by
//! fitting only after the warm-up: once the input has covered 2 r_max, every
//! play's output is independent of where it started.
//!
//! Plain PI: y = c + sum w_i z_i is linear in (w, c). It is reparameterised
//! in the partial sums S_i (w_i = S_i - S_{i-1}, so sum w_i z_i =
//! sum S_i (z_i - z_{i+1})), and the invertibility constraint S_i >= eps > 0
//! becomes a bound.
//!
//! Modified PI (Kuhnen): y = c + S[Gamma[u]] is not linear in the dead-zone
//! parameters, but its inverse form Gamma[u] + b = S'[y - c] is, with S'
//! normalised to slope 1 at the centre (this fixes the scale shared by Gamma
//! and S) and S' thresholds placed in the measured displacement range. The
//! slopes of S' (partial sums again) are bounded to [eps, 1/eps]. S is then
//! S' inverted analytically.
//!
//! The bound-constrained problem is solved with QR (exact when no bound is
//! active) and otherwise with the Clarabel QP solver, followed by an
//! active-set polish so the result is the exact constrained optimum.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
};
use nalgebra::{DMatrix, DVector};

use super::error::HysteresisError;
use super::model::{DeadZoneParams, FitReport, HysteresisModel};
use super::modified::{DeadZones, MAX_DEAD_ZONES_PER_SIDE};
use super::pi::{play, PiModel, MAX_OPERATORS};

/// How the play weights are constrained (DESIGN §3, eq. 3.13).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum WeightConstraint {
    /// Every partial sum S_i >= eps (3.13): the weakest bound that keeps the
    /// model invertible; single weights may be negative.
    PartialSums,
    /// w_0 >= eps and every other w_i >= 0 (the classical PI, 3.15): a
    /// stronger bound, and a regulariser: no weights of alternating sign.
    NonNegative,
}

impl WeightConstraint {
    pub fn name(self) -> &'static str {
        match self {
            WeightConstraint::PartialSums => "partial_sums",
            WeightConstraint::NonNegative => "non_negative",
        }
    }
}

/// Choices for [`identify`].
#[derive(Debug, Clone, PartialEq)]
pub struct IdentifyOptions {
    /// Play operators, including r_0 = 0 (1..=MAX_OPERATORS).
    pub n_operators: usize,
    /// Fit Kuhnen's modified PI (dead zones after Gamma) for asymmetric loops.
    pub modified: bool,
    /// Dead zones on each side of the centre (1..=MAX_DEAD_ZONES_PER_SIDE),
    /// used when `modified`.
    pub dead_zones_per_side: usize,
    /// Dead zones below the centre as well as above (when `modified`).
    pub two_sided: bool,
    /// Smallest allowed slope, as a fraction of the data's mean slope
    /// (range of displacement / range of voltage): every partial sum
    /// S_i >= this * mean slope, so the inverse gain stays bounded. For
    /// dead zones, slopes relative to the centre slope lie in
    /// [this, 1/this]. In (0, 1).
    pub min_slope_fraction: f64,
    /// The bound on the play weights.
    pub constraint: WeightConstraint,
    /// Ridge weight lambda >= 0 of the penalty lambda N sum_{i>=1} w_i^2
    /// (3.16), in normalised units (N fitted samples, mean slope 1): it
    /// shrinks the weights that the data barely determine.
    pub ridge: f64,
}

impl Default for IdentifyOptions {
    fn default() -> Self {
        IdentifyOptions {
            n_operators: 10,
            modified: false,
            dead_zones_per_side: 3,
            two_sided: true,
            min_slope_fraction: 0.02,
            constraint: WeightConstraint::PartialSums,
            ridge: 0.0,
        }
    }
}

/// Result of [`identify`]: the model (its `fit` filled in), the fit on the
/// identification data, and how many leading samples were warm-up only.
#[derive(Debug, Clone, PartialEq)]
pub struct Identified {
    pub model: HysteresisModel,
    pub report: FitReport,
    pub warmup_samples: usize,
}

pub(crate) fn check_samples(
    voltages_v: &[f64],
    displacements_m: &[f64],
) -> Result<(), HysteresisError> {
    if voltages_v.len() != displacements_m.len() {
        return Err(HysteresisError::Data(format!(
            "{} voltages but {} displacements",
            voltages_v.len(),
            displacements_m.len()
        )));
    }
    if voltages_v.len() < 2 {
        return Err(HysteresisError::Data(format!(
            "{} samples (need at least 2)",
            voltages_v.len()
        )));
    }
    for (name, xs) in [("voltage", voltages_v), ("displacement", displacements_m)] {
        if let Some(i) = xs.iter().position(|x| !x.is_finite()) {
            return Err(HysteresisError::Data(format!(
                "{name} sample {i} is {} (must be finite)",
                xs[i]
            )));
        }
    }
    Ok(())
}

pub(crate) fn min_max(xs: &[f64]) -> (f64, f64) {
    xs.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), &x| {
            (lo.min(x), hi.max(x))
        })
}

/// Index of the first sample at which every play with threshold <=
/// `largest_threshold_v` no longer depends on its initial state: the running
/// range of the input has reached 2 * largest_threshold_v. `None` if it never
/// does.
pub fn warmup_samples(voltages_v: &[f64], largest_threshold_v: f64) -> Option<usize> {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (k, &v) in voltages_v.iter().enumerate() {
        lo = lo.min(v);
        hi = hi.max(v);
        if hi - lo >= 2.0 * largest_threshold_v {
            return Some(k);
        }
    }
    None
}

/// How well `model` reproduces measured displacements: the model is reset,
/// run over all voltages, and compared after the warm-up (see
/// [`warmup_samples`]); errors as % of the data set's displacement range.
pub fn evaluate(
    model: &HysteresisModel,
    voltages_v: &[f64],
    displacements_m: &[f64],
) -> Result<FitReport, HysteresisError> {
    check_samples(voltages_v, displacements_m)?;
    let mut m = model.build()?;
    let r_max = *model.thresholds_v.last().unwrap_or(&0.0);
    let k0 = warmup_samples(voltages_v, r_max).ok_or_else(|| {
        HysteresisError::Data(format!(
            "the voltage never covers 2 x the largest threshold ({:.4} V), so the model's \
             initial state never washes out",
            2.0 * r_max
        ))
    })?;
    let (y_lo, y_hi) = min_max(displacements_m);
    let range = y_hi - y_lo;
    if range <= 0.0 {
        return Err(HysteresisError::Data("displacement range is zero".into()));
    }
    let (mut sum_sq, mut max_abs) = (0.0f64, 0.0f64);
    for (k, (&v, &y)) in voltages_v.iter().zip(displacements_m).enumerate() {
        let e = m.step(v) - y;
        if k >= k0 {
            sum_sq += e * e;
            max_abs = max_abs.max(e.abs());
        }
    }
    let n = voltages_v.len() - k0;
    Ok(FitReport {
        rms_pct: 100.0 * (sum_sq / n as f64).sqrt() / range,
        max_pct: 100.0 * max_abs / range,
        samples: n,
    })
}

/// Check the options' numbers; returns the dead zones per side (0 for a
/// plain PI).
pub(crate) fn check_options(options: &IdentifyOptions) -> Result<usize, HysteresisError> {
    let n = options.n_operators;
    if n == 0 || n > MAX_OPERATORS {
        return Err(HysteresisError::invalid(
            "n_operators",
            format!("is {n} (need 1..={MAX_OPERATORS})"),
        ));
    }
    let eps = options.min_slope_fraction;
    if !(eps > 0.0 && eps < 1.0) {
        return Err(HysteresisError::invalid(
            "min_slope_fraction",
            format!("is {eps} (need 0 < x < 1)"),
        ));
    }
    if !(options.ridge.is_finite() && options.ridge >= 0.0) {
        return Err(HysteresisError::invalid(
            "ridge",
            format!("is {} (need a finite value >= 0)", options.ridge),
        ));
    }
    if !options.modified {
        return Ok(0);
    }
    let m = options.dead_zones_per_side;
    if m == 0 || m > MAX_DEAD_ZONES_PER_SIDE {
        return Err(HysteresisError::invalid(
            "dead_zones_per_side",
            format!("is {m} (need 1..={MAX_DEAD_ZONES_PER_SIDE})"),
        ));
    }
    Ok(m)
}

/// The thresholds of (3.11) for `n` plays over half-span `half_v`.
pub(crate) fn thresholds_for(n: usize, half_v: f64) -> Vec<f64> {
    (0..n).map(|i| i as f64 * half_v / n as f64).collect()
}

/// The normalisation shared by every fit on one data set: centred input
/// (3.11), u_n = u / span (range 1), y_n = (y - c) / Y (range 1), so that
/// the mean slope is 1 and `min_slope_fraction` applies as is.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Scaling {
    pub offset_v: f64,
    pub half_v: f64,
    pub span_v: f64,
    pub c_m: f64,
    pub range_m: f64,
}

impl Scaling {
    /// From the voltages and the displacements from sample `k0` on.
    pub fn of(
        voltages_v: &[f64],
        displacements_m: &[f64],
        k0: usize,
    ) -> Result<Scaling, HysteresisError> {
        let (v_lo, v_hi) = min_max(voltages_v);
        let span_v = v_hi - v_lo;
        if span_v <= 1e-12 * v_lo.abs().max(v_hi.abs()) || span_v <= 0.0 {
            return Err(HysteresisError::Data("voltage range is zero".into()));
        }
        let ys = &displacements_m[k0.min(displacements_m.len())..];
        let (y_lo, y_hi) = min_max(ys);
        let range_m = y_hi - y_lo;
        if !(range_m > 1e-12 * y_lo.abs().max(y_hi.abs()) && range_m > 0.0) {
            return Err(HysteresisError::Data(
                "displacement range is zero after the warm-up".into(),
            ));
        }
        if covariance(&voltages_v[k0..], ys) <= 0.0 {
            return Err(HysteresisError::Data(
                "displacement does not increase with voltage (a PI model with positive \
                 partial sums cannot fit it)"
                    .into(),
            ));
        }
        Ok(Scaling {
            offset_v: 0.5 * (v_lo + v_hi),
            half_v: 0.5 * span_v,
            span_v,
            c_m: 0.5 * (y_lo + y_hi),
            range_m,
        })
    }
}

/// Which samples a [`Design`] keeps: every `stride`-th from `k0` on.
#[derive(Debug, Clone, Copy)]
pub(crate) struct KeptRows {
    pub k0: usize,
    pub stride: usize,
}

/// The regressors of one model structure (plays, dead zones) on the
/// samples kept for fitting: every `stride`-th sample from `k0` on. The
/// plays run over every sample from the start (their state is the input's
/// history, whatever the parameters), so any subset of the kept rows is a
/// fair fit or a fair test of the model on those samples.
#[derive(Debug, Clone)]
pub(crate) struct Design {
    pub scaling: Scaling,
    pub thresholds_v: Vec<f64>,
    /// Dead-zone thresholds of S' in normalised displacement, upper side
    /// (ascending) and lower side (descending); empty for a plain PI.
    pub e_upper: Vec<f64>,
    pub e_lower: Vec<f64>,
    /// Play outputs z_i [V, centred input], one row per kept sample.
    pub z: DMatrix<f64>,
    /// y_n of each kept sample.
    pub y_n: Vec<f64>,
}

impl Design {
    pub fn new(
        voltages_v: &[f64],
        displacements_m: &[f64],
        scaling: Scaling,
        n: usize,
        m_side: usize,
        two_sided: bool,
        kept: KeptRows,
    ) -> Design {
        let thresholds_v = thresholds_for(n, scaling.half_v);
        let e_upper: Vec<f64> = (1..=m_side)
            .map(|k| 0.5 * k as f64 / (m_side + 1) as f64)
            .collect();
        let e_lower: Vec<f64> = if m_side > 0 && two_sided {
            e_upper.iter().map(|e| -e).collect()
        } else {
            Vec::new()
        };
        let (k0, stride) = (kept.k0, kept.stride.max(1));
        let rows = (voltages_v.len().saturating_sub(k0)).div_ceil(stride);
        let mut z_rows = DMatrix::<f64>::zeros(rows, n);
        let mut y_n = Vec::with_capacity(rows);
        let mut z = vec![0.0; n];
        let mut row = 0;
        for (k, &v) in voltages_v.iter().enumerate() {
            let u = v - scaling.offset_v;
            for (zi, &r) in z.iter_mut().zip(&thresholds_v) {
                *zi = play(*zi, u, r);
            }
            if k < k0 || !(k - k0).is_multiple_of(stride) {
                continue;
            }
            for i in 0..n {
                z_rows[(row, i)] = z[i];
            }
            y_n.push((displacements_m[k] - scaling.c_m) / scaling.range_m);
            row += 1;
        }
        Design {
            scaling,
            thresholds_v,
            e_upper,
            e_lower,
            z: z_rows,
            y_n,
        }
    }

    pub fn rows(&self) -> usize {
        self.y_n.len()
    }

    fn n(&self) -> usize {
        self.thresholds_v.len()
    }

    fn modified(&self) -> bool {
        !self.e_upper.is_empty()
    }

    /// Parameters: the plays' (partial sums or weights), the offset or the
    /// dead-zone centre, the dead-zone slopes.
    pub fn n_par(&self) -> usize {
        self.n() + 1 + self.e_upper.len() + self.e_lower.len()
    }

    /// Fit on the kept rows `rows` (indices into the design): the
    /// bound-constrained least squares of (3.12)-(3.16).
    pub fn fit(
        &self,
        rows: &[usize],
        constraint: WeightConstraint,
        ridge: f64,
        eps: f64,
    ) -> Result<DVector<f64>, HysteresisError> {
        let (n, m_up, m_lo) = (self.n(), self.e_upper.len(), self.e_lower.len());
        let n_par = self.n_par();
        let ridge_rows = if ridge > 0.0 { n - 1 } else { 0 };
        let mut a = DMatrix::<f64>::zeros(rows.len() + ridge_rows, n_par);
        let mut t = DVector::<f64>::zeros(rows.len() + ridge_rows);
        let span = self.scaling.span_v;
        let mut s_up = vec![0.0; m_up + 1];
        let mut s_lo = vec![0.0; m_lo + 1];
        for (row, &k) in rows.iter().enumerate() {
            for i in 0..n {
                a[(row, i)] = match constraint {
                    // (3.12): sum_i w_i z_i = sum_i S_i (z_i - z_{i+1}).
                    WeightConstraint::PartialSums => {
                        let next = if i + 1 < n { self.z[(k, i + 1)] } else { 0.0 };
                        (self.z[(k, i)] - next) / span
                    }
                    WeightConstraint::NonNegative => self.z[(k, i)] / span,
                };
            }
            a[(row, n)] = 1.0;
            let y_n = self.y_n[k];
            let mut target = y_n;
            if self.modified() {
                for (j, &e) in self.e_upper.iter().enumerate() {
                    s_up[j] = (y_n - e).max(0.0);
                }
                for (j, &e) in self.e_lower.iter().enumerate() {
                    s_lo[j] = (y_n - e).min(0.0);
                }
                // sum_k g'_k s_k = sum_k P_k (s_k - s_{k+1}) - P_0 s_1, P_0 = 1.
                for j in 0..m_up {
                    a[(row, n + 1 + j)] = -(s_up[j] - s_up[j + 1]);
                }
                for j in 0..m_lo {
                    a[(row, n + 1 + m_up + j)] = -(s_lo[j] - s_lo[j + 1]);
                }
                target -= s_up[0] + s_lo[0];
            }
            t[row] = target;
        }
        // (3.16) as extra rows: sqrt(lambda N) w_i = 0 for i >= 1, with
        // w_i = S_i - S_{i-1} in the partial-sum parameters.
        if ridge_rows > 0 {
            let g = (ridge * rows.len() as f64).sqrt();
            for i in 1..n {
                let r = rows.len() + i - 1;
                a[(r, i)] = g;
                if constraint == WeightConstraint::PartialSums {
                    a[(r, i - 1)] = -g;
                }
            }
        }
        let mut bounds = match constraint {
            WeightConstraint::PartialSums => vec![(eps, f64::INFINITY); n],
            WeightConstraint::NonNegative => {
                let mut b = vec![(0.0, f64::INFINITY); n];
                b[0] = (eps, f64::INFINITY);
                b
            }
        };
        bounds.push((f64::NEG_INFINITY, f64::INFINITY));
        bounds.extend(std::iter::repeat_n((eps, 1.0 / eps), m_up + m_lo));
        let mut names: Vec<String> = (0..n).map(|i| format!("play operator {i}")).collect();
        names.push(if self.modified() {
            "dead-zone centre".into()
        } else {
            "output offset".into()
        });
        names.extend((0..m_up + m_lo).map(|j| format!("dead zone {j}")));
        bounded_least_squares(a, t, &bounds, &names)
    }

    /// The model of fitted parameters `x`, in physical units.
    pub fn model(
        &self,
        x: &DVector<f64>,
        constraint: WeightConstraint,
    ) -> Result<HysteresisModel, HysteresisError> {
        let n = self.n();
        let sc = &self.scaling;
        let to_phys = sc.range_m / sc.span_v;
        let weights: Vec<f64> = (0..n)
            .map(|i| match constraint {
                WeightConstraint::PartialSums => {
                    let prev = if i == 0 { 0.0 } else { x[i - 1] };
                    (x[i] - prev) * to_phys
                }
                WeightConstraint::NonNegative => x[i] * to_phys,
            })
            .collect();
        if !self.modified() {
            return HysteresisModel::plain(
                sc.offset_v,
                sc.c_m + x[n] * sc.range_m,
                self.thresholds_v.clone(),
                weights,
            );
        }
        let m_side = self.e_upper.len();
        let b_m = x[n] * sc.range_m;
        let n_dz = m_side + self.e_lower.len();
        let mut thr = Vec::with_capacity(n_dz);
        let mut w = Vec::with_capacity(n_dz);
        // Lower side, outermost first, then upper side: ascending thresholds.
        for j in (0..self.e_lower.len()).rev() {
            let p_prev = if j == 0 {
                1.0
            } else {
                x[n + 1 + m_side + j - 1]
            };
            thr.push(self.e_lower[j] * sc.range_m);
            w.push(x[n + 1 + m_side + j] - p_prev);
        }
        for j in 0..m_side {
            let p_prev = if j == 0 { 1.0 } else { x[n + 1 + j - 1] };
            thr.push(self.e_upper[j] * sc.range_m);
            w.push(x[n + 1 + j] - p_prev);
        }
        // S' maps y - c to Gamma output: Gamma = S'(y - c), centre value -b.
        let s_inv = DeadZones::new(0.0, -b_m, 1.0, &thr, &w)?;
        let s = s_inv.inverse()?;
        HysteresisModel::modified(
            sc.offset_v,
            sc.c_m,
            self.thresholds_v.clone(),
            weights,
            DeadZoneParams {
                centre_m: s.input_centre_m(),
                linear_weight: s.linear_weight(),
                thresholds_m: s.thresholds_m(),
                weights: s.weights(),
            },
        )
    }

    /// Squared errors [m^2] of `model` (built from this design) on the
    /// kept rows `rows`, and the largest |error| [m]: the model's output
    /// from the plays' states, what running it over the input gives.
    pub fn errors(&self, model: &PiModel, rows: &[usize]) -> (f64, f64) {
        let w = model.gamma().weights();
        let sc = &self.scaling;
        let (mut sum_sq, mut max_abs) = (0.0f64, 0.0f64);
        for &k in rows {
            let gamma: f64 = (0..w.len()).map(|i| w[i] * self.z[(k, i)]).sum();
            let x = model.output_for_gamma(gamma);
            let e = x - (sc.c_m + self.y_n[k] * sc.range_m);
            sum_sq += e * e;
            max_abs = max_abs.max(e.abs());
        }
        (sum_sq, max_abs)
    }
}

/// Identify a model from one recorded sweep (ideally decaying minor loops
/// over the whole range; judge it with [`evaluate`] on a different sweep,
/// or let [`select`](super::select::select) choose the options by
/// cross-validation). Displacement must increase with voltage.
pub fn identify(
    voltages_v: &[f64],
    displacements_m: &[f64],
    options: &IdentifyOptions,
) -> Result<Identified, HysteresisError> {
    check_samples(voltages_v, displacements_m)?;
    let m_side = check_options(options)?;
    let n = options.n_operators;
    let (v_lo, v_hi) = min_max(voltages_v);
    let thresholds_v = thresholds_for(n, 0.5 * (v_hi - v_lo));
    let k0 = warmup_samples(voltages_v, thresholds_v[n - 1])
        .ok_or_else(|| HysteresisError::Data("input never covers the thresholds".into()))?;
    let scaling = Scaling::of(voltages_v, displacements_m, k0)?;
    let design = Design::new(
        voltages_v,
        displacements_m,
        scaling,
        n,
        m_side,
        options.two_sided,
        KeptRows { k0, stride: 1 },
    );
    let n_par = design.n_par();
    let min_rows = (4 * n_par).max(20);
    if design.rows() < min_rows {
        return Err(HysteresisError::Data(format!(
            "{} samples after the {k0}-sample warm-up (need at least {min_rows} for {n_par} \
             parameters)",
            design.rows()
        )));
    }
    let all: Vec<usize> = (0..design.rows()).collect();
    let x = design.fit(
        &all,
        options.constraint,
        options.ridge,
        options.min_slope_fraction,
    )?;
    let mut model = design.model(&x, options.constraint)?;
    let report = evaluate(&model, voltages_v, displacements_m)?;
    model.fit = Some(report);
    Ok(Identified {
        model,
        report,
        warmup_samples: k0,
    })
}

fn covariance(a: &[f64], b: &[f64]) -> f64 {
    let n = a.len() as f64;
    let ma = a.iter().sum::<f64>() / n;
    let mb = b.iter().sum::<f64>() / n;
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - ma) * (y - mb))
        .sum::<f64>()
        / n
}

/// min ||A x - t||^2 subject to lo_j <= x_j <= hi_j (infinite bounds allowed).
fn bounded_least_squares(
    mut a: DMatrix<f64>,
    t: DVector<f64>,
    bounds: &[(f64, f64)],
    names: &[String],
) -> Result<DVector<f64>, HysteresisError> {
    let p = a.ncols();
    // Unit-norm columns for conditioning; bounds scale with them.
    let mut scale = vec![0.0; p];
    for j in 0..p {
        let nrm = a.column(j).norm();
        if nrm == 0.0 {
            return Err(HysteresisError::Data(format!(
                "{} is not excited by the data (its regressor is identically zero)",
                names[j]
            )));
        }
        a.column_mut(j).unscale_mut(nrm);
        scale[j] = nrm;
    }
    let sb: Vec<(f64, f64)> = bounds
        .iter()
        .zip(&scale)
        .map(|(&(lo, hi), &s)| (lo * s, hi * s))
        .collect();

    let qr = a.qr();
    let r = qr.r();
    let mut qt = t;
    qr.q_tr_mul(&mut qt);
    let c = qt.rows(0, p).into_owned();

    let feasible = |x: &DVector<f64>, slack: f64| {
        x.iter().zip(&sb).all(|(&xj, &(lo, hi))| {
            let tol = slack * (1.0 + xj.abs());
            xj >= lo - tol && xj <= hi + tol
        })
    };
    let diag_max = r.diagonal().iter().fold(0.0f64, |m, d| m.max(d.abs()));
    let diag_min = r
        .diagonal()
        .iter()
        .fold(f64::INFINITY, |m, d| m.min(d.abs()));
    let well_posed = diag_min > 1e-12 * diag_max;

    let mut x = None;
    if well_posed {
        if let Some(xu) = r.solve_upper_triangular(&c) {
            if feasible(&xu, 0.0) {
                x = Some(xu);
            }
        }
    }
    let x = match x {
        Some(x) => x,
        None => {
            let xq = clarabel_qp(&r, &c, &sb)?;
            polish(&r, &c, &sb, xq)
        }
    };
    Ok(DVector::from_iterator(
        p,
        x.iter().zip(&scale).map(|(xj, s)| xj / s),
    ))
}

/// min 1/2 x'R'R x - (R'c)'x s.t. bounds, with Clarabel.
fn clarabel_qp(
    r: &DMatrix<f64>,
    c: &DVector<f64>,
    bounds: &[(f64, f64)],
) -> Result<DVector<f64>, HysteresisError> {
    let p = r.ncols();
    let h = r.transpose() * r;
    let q: Vec<f64> = (-(r.transpose() * c)).iter().copied().collect();
    // Upper triangle of H, column by column.
    let (mut pi, mut pj, mut pv) = (Vec::new(), Vec::new(), Vec::new());
    for j in 0..p {
        for i in 0..=j {
            pi.push(i);
            pj.push(j);
            pv.push(h[(i, j)]);
        }
    }
    let p_mat = CscMatrix::new_from_triplets(p, p, pi, pj, pv);
    // A x + s = b, s >= 0:  -x_j + s = -lo  (x_j >= lo),  x_j + s = hi.
    let (mut ai, mut aj, mut av, mut b) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    for (j, &(lo, hi)) in bounds.iter().enumerate() {
        if lo.is_finite() {
            ai.push(b.len());
            aj.push(j);
            av.push(-1.0);
            b.push(-lo);
        }
        if hi.is_finite() {
            ai.push(b.len());
            aj.push(j);
            av.push(1.0);
            b.push(hi);
        }
    }
    let m = b.len();
    let a_mat = CscMatrix::new_from_triplets(m, p, ai, aj, av);
    let cones: [SupportedConeT<f64>; 1] = [NonnegativeConeT(m)];
    let settings = DefaultSettings {
        verbose: false,
        max_iter: 500,
        tol_gap_abs: 1e-12,
        tol_gap_rel: 1e-12,
        tol_feas: 1e-12,
        ..DefaultSettings::default()
    };
    let mut solver = DefaultSolver::new(&p_mat, &q, &a_mat, &b, &cones, settings)
        .map_err(|e| HysteresisError::Solver(e.to_string()))?;
    solver.solve();
    match solver.solution.status {
        // InsufficientProgress: the tolerances above are tighter than an
        // ill-conditioned problem allows (a cross-validation fold that barely
        // excites a play); the iterate is still near the optimum, and the
        // active-set polish that follows makes it exact or keeps it.
        SolverStatus::Solved | SolverStatus::AlmostSolved | SolverStatus::InsufficientProgress => {}
        s => return Err(HysteresisError::Solver(format!("Clarabel stopped: {s:?}"))),
    }
    let x = DVector::from_vec(solver.solution.x.clone());
    if x.iter().any(|v| !v.is_finite()) {
        return Err(HysteresisError::Solver("non-finite solution".into()));
    }
    Ok(x)
}

/// Refine an interior-point solution to the exact optimum: fix the
/// variables it put on a bound, solve the rest by least squares, and keep
/// that if it is feasible and the multipliers have the right sign (KKT).
fn polish(
    r: &DMatrix<f64>,
    c: &DVector<f64>,
    bounds: &[(f64, f64)],
    xq: DVector<f64>,
) -> DVector<f64> {
    let p = r.ncols();
    let clamp = |x: &DVector<f64>| {
        DVector::from_iterator(
            p,
            x.iter()
                .zip(bounds)
                .map(|(&xj, &(lo, hi))| xj.max(lo).min(hi)),
        )
    };
    let xq = clamp(&xq);
    let near = |xj: f64, b: f64| b.is_finite() && (xj - b).abs() <= 1e-7 * (1.0 + b.abs());
    let mut fixed: Vec<Option<f64>> = xq
        .iter()
        .zip(bounds)
        .map(|(&xj, &(lo, hi))| {
            if near(xj, lo) {
                Some(lo)
            } else if near(xj, hi) {
                Some(hi)
            } else {
                None
            }
        })
        .collect();
    // A few active-set corrections: drop bounds with wrong-signed multipliers.
    for _ in 0..p + 1 {
        let free: Vec<usize> = (0..p).filter(|&j| fixed[j].is_none()).collect();
        let mut rhs = c.clone();
        let mut x = DVector::zeros(p);
        for (j, fj) in fixed.iter().enumerate() {
            if let Some(v) = *fj {
                rhs -= r.column(j) * v;
                x[j] = v;
            }
        }
        if !free.is_empty() {
            let rf = r.select_columns(&free);
            let qr = rf.qr();
            let rr = qr.r();
            let mut qt = rhs.clone();
            qr.q_tr_mul(&mut qt);
            let Some(xf) = rr.solve_upper_triangular(&qt.rows(0, free.len()).into_owned()) else {
                return xq;
            };
            for (k, &j) in free.iter().enumerate() {
                x[j] = xf[k];
            }
        }
        let in_bounds = x.iter().zip(bounds).all(|(&xj, &(lo, hi))| {
            let tol = 1e-12 * (1.0 + xj.abs());
            xj >= lo - tol && xj <= hi + tol
        });
        if !in_bounds {
            return xq;
        }
        // Gradient of 1/2||Rx - c||^2; at a lower bound it must be >= 0,
        // at an upper bound <= 0.
        let g = r.transpose() * (r * &x - c);
        let gscale = 1e-9 * (1.0 + c.norm() * r.norm());
        let wrong = (0..p).find(|&j| match fixed[j] {
            Some(v) if v == bounds[j].0 => g[j] < -gscale,
            Some(_) => g[j] > gscale,
            None => false,
        });
        match wrong {
            None => {
                let obj = |x: &DVector<f64>| (r * x - c).norm_squared();
                return if obj(&x) <= obj(&xq) * (1.0 + 1e-12) + 1e-300 {
                    x
                } else {
                    xq
                };
            }
            Some(j) => fixed[j] = None,
        }
    }
    xq
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bounded_lsq_matches_hand_solution() {
        // min (x0 - 2)^2 + (x1 + 1)^2 + (x0 + x1 - 1)^2 with x1 >= 0:
        // unconstrained optimum has x1 < 0, so x1 = 0 and x0 = 1.5.
        let a = DMatrix::from_row_slice(3, 2, &[1.0, 0.0, 0.0, 1.0, 1.0, 1.0]);
        let t = DVector::from_vec(vec![2.0, -1.0, 1.0]);
        let names = vec!["a".to_string(), "b".to_string()];
        let x = bounded_least_squares(
            a,
            t,
            &[(f64::NEG_INFINITY, f64::INFINITY), (0.0, f64::INFINITY)],
            &names,
        )
        .unwrap();
        assert!((x[0] - 1.5).abs() < 1e-12, "{x}");
        assert!(x[1].abs() < 1e-12, "{x}");
    }

    #[test]
    fn bounded_lsq_upper_bound() {
        // min (x - 3)^2 with x <= 1 -> x = 1.
        let a = DMatrix::from_row_slice(2, 1, &[1.0, 1.0]);
        let t = DVector::from_vec(vec![3.0, 3.0]);
        let x = bounded_least_squares(a, t, &[(0.5, 1.0)], &["x".to_string()]).unwrap();
        assert!((x[0] - 1.0).abs() < 1e-12, "{x}");
    }

    #[test]
    fn warmup_waits_for_twice_the_threshold() {
        let v = [0.0, 1.0, 1.5, 0.5, -0.6, 2.0];
        assert_eq!(warmup_samples(&v, 1.1), Some(5));
        assert_eq!(warmup_samples(&v, 1.0), Some(4));
        assert_eq!(warmup_samples(&v, 0.7), Some(2));
        assert_eq!(warmup_samples(&v, 0.0), Some(0));
        assert_eq!(warmup_samples(&v, 5.0), None);
    }
}
