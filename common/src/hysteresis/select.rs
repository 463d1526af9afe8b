//! Choosing the model's structure by cross-validation inside the training
//! data (DESIGN §3, eq. 3.17): the number of plays, the dead zones, the
//! weight constraint and the ridge weight are each picked by how well a
//! model fitted without a part of the training sweep predicts that part.
//! The held-out sweep plays no part in the choice.
//!
//! The samples after the warm-up (of the largest threshold any candidate
//! has, so that every candidate is judged on the same samples) are cut into
//! `folds * blocks_per_fold` contiguous blocks, block b in fold b mod
//! `folds`. For each candidate and fold, the model is fitted on the other
//! folds and its error on the fold is the model's own output there (the
//! plays' states follow the input, whatever the parameters). Blocks, not
//! random samples: neighbouring samples share their noise and their loop,
//! so a random split would let the fit see what it is tested on. Several
//! blocks per fold, not one: on a decaying sweep a single first block holds
//! all the largest loops, and predicting it from the rest rewarded ridges
//! that then did worse on full-stroke loops.
//!
//! The choice (3.18) prefers the classical 5-play PI (the reference) unless
//! a candidate beats it on every fold by `min_fold_gain`; the chosen one is
//! refitted on the whole sweep by [`identify`].

use serde::Serialize;

use super::error::HysteresisError;
use super::identify::{
    check_options, check_samples, identify, min_max, thresholds_for, warmup_samples, Design,
    Identified, IdentifyOptions, KeptRows, Scaling, WeightConstraint,
};
use super::modified::MAX_DEAD_ZONES_PER_SIDE;
use super::pi::MAX_OPERATORS;

/// The candidates and how they are judged.
#[derive(Debug, Clone, PartialEq)]
pub struct SelectOptions {
    /// Numbers of plays to try (each 1..=MAX_OPERATORS).
    pub operators: Vec<usize>,
    /// Dead zones per side to try; 0 is a plain PI.
    pub dead_zones_per_side: Vec<usize>,
    pub constraints: Vec<WeightConstraint>,
    /// Ridge weights lambda of (3.16) to try.
    pub ridges: Vec<f64>,
    /// Folds of the training samples (>= 2).
    pub folds: usize,
    /// Contiguous blocks per fold (>= 1): the kept rows are cut into
    /// `folds * blocks_per_fold` blocks, block b in fold b mod `folds`.
    pub blocks_per_fold: usize,
    /// Dead zones on both sides of the centre.
    pub two_sided: bool,
    /// As in [`IdentifyOptions::min_slope_fraction`].
    pub min_slope_fraction: f64,
    /// The simple model preferred unless the folds show a clear gain (eq.
    /// 3.18): the classical PI of `reference_operators` plays, w_i >= 0,
    /// no ridge, no dead zones.
    pub reference_operators: usize,
    /// A candidate replaces the reference only if its RMS is below
    /// (1 - this) x the reference's on every fold; in [0, 1).
    pub min_fold_gain: f64,
    /// Most samples one cross-validation fit uses: every k-th sample after
    /// the warm-up (the plays still see every sample). At 10 kHz a 1 Hz
    /// sweep has a hundred samples per volt; a few thousand rows determine
    /// twenty parameters as well, at a fraction of the cost.
    pub max_rows: usize,
}

impl Default for SelectOptions {
    fn default() -> Self {
        SelectOptions {
            operators: vec![2, 3, 4, 5, 6, 8, 10, 12, 15],
            dead_zones_per_side: vec![0, 1, 2],
            constraints: vec![WeightConstraint::PartialSums, WeightConstraint::NonNegative],
            ridges: vec![0.0, 1e-4, 1e-3],
            folds: 5,
            blocks_per_fold: 4,
            two_sided: true,
            min_slope_fraction: IdentifyOptions::default().min_slope_fraction,
            reference_operators: 5,
            min_fold_gain: 0.05,
            max_rows: 5000,
        }
    }
}

/// One structure to try.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Candidate {
    pub operators: usize,
    /// 0: plain PI.
    pub dead_zones_per_side: usize,
    #[serde(serialize_with = "constraint_name")]
    pub constraint: WeightConstraint,
    pub ridge: f64,
}

fn constraint_name<S: serde::Serializer>(c: &WeightConstraint, s: S) -> Result<S::Ok, S::Error> {
    s.serialize_str(c.name())
}

impl Candidate {
    /// The options [`identify`] fits this candidate with.
    pub fn options(&self, two_sided: bool, min_slope_fraction: f64) -> IdentifyOptions {
        IdentifyOptions {
            n_operators: self.operators,
            modified: self.dead_zones_per_side > 0,
            dead_zones_per_side: self.dead_zones_per_side.max(1),
            two_sided,
            min_slope_fraction,
            constraint: self.constraint,
            ridge: self.ridge,
        }
    }

    fn parameters(&self, two_sided: bool) -> usize {
        let sides = if two_sided { 2 } else { 1 };
        self.operators + 1 + sides * self.dead_zones_per_side
    }
}

/// A candidate's cross-validated error, % of the training displacement
/// range after the warm-up; None if a fold could not be fitted (too few
/// samples, or a fold left a parameter unexcited).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct CvScore {
    pub candidate: Candidate,
    pub cv_rms_pct: Option<f64>,
    pub cv_max_pct: Option<f64>,
    /// Standard error of the folds' RMS [% of range]: how much of a
    /// difference between two scores the folds can tell.
    pub cv_se_pct: Option<f64>,
    /// Each fold's RMS [% of range], in block order (empty if not fitted).
    pub fold_rms_pct: Vec<f64>,
}

fn standard_error(xs: &[f64]) -> f64 {
    let n = xs.len() as f64;
    if xs.len() < 2 {
        return f64::INFINITY;
    }
    let mean = xs.iter().sum::<f64>() / n;
    let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0);
    (var / n).sqrt()
}

/// The choice, every score, and the chosen model refitted on all samples.
#[derive(Debug, Clone, PartialEq)]
pub struct Selection {
    pub chosen: CvScore,
    pub scores: Vec<CvScore>,
    pub folds: usize,
    /// Samples before the common warm-up, left out of every score.
    pub warmup_samples: usize,
    /// Every `stride`-th sample after the warm-up entered the scores.
    pub stride: usize,
    pub blocks_per_fold: usize,
    /// The reference of (3.18) and its score, if it was among the
    /// candidates and could be fitted on every fold.
    pub reference: Option<CvScore>,
    pub min_fold_gain: f64,
    /// How the choice was made: "reference" (no candidate beat it by
    /// `min_fold_gain` on every fold), "beats_reference" (the lowest CV
    /// among those that did), or "lowest_cv" (no reference to compare
    /// with: the lowest CV).
    pub rule: &'static str,
    pub identified: Identified,
}

fn check(options: &SelectOptions) -> Result<(), HysteresisError> {
    let bad = |field: &str, why: String| Err(HysteresisError::invalid(field, why));
    if options.operators.is_empty()
        || options.dead_zones_per_side.is_empty()
        || options.constraints.is_empty()
        || options.ridges.is_empty()
    {
        return bad("candidates", "every list of choices needs an entry".into());
    }
    if let Some(&n) = options
        .operators
        .iter()
        .find(|&&n| n == 0 || n > MAX_OPERATORS)
    {
        return bad("operators", format!("has {n} (need 1..={MAX_OPERATORS})"));
    }
    if let Some(&m) = options
        .dead_zones_per_side
        .iter()
        .find(|&&m| m > MAX_DEAD_ZONES_PER_SIDE)
    {
        return bad(
            "dead_zones_per_side",
            format!("has {m} (need 0..={MAX_DEAD_ZONES_PER_SIDE})"),
        );
    }
    if let Some(&r) = options
        .ridges
        .iter()
        .find(|r| !(r.is_finite() && **r >= 0.0))
    {
        return bad("ridges", format!("has {r} (need finite values >= 0)"));
    }
    if options.folds < 2 {
        return bad("folds", format!("is {} (need >= 2)", options.folds));
    }
    if options.blocks_per_fold == 0 {
        return bad("blocks_per_fold", "is 0 (need >= 1)".into());
    }
    if !(options.min_fold_gain >= 0.0 && options.min_fold_gain < 1.0) {
        return bad(
            "min_fold_gain",
            format!("is {} (need 0 <= x < 1)", options.min_fold_gain),
        );
    }
    if options.reference_operators == 0 || options.reference_operators > MAX_OPERATORS {
        return bad(
            "reference_operators",
            format!(
                "is {} (need 1..={MAX_OPERATORS})",
                options.reference_operators
            ),
        );
    }
    if options.max_rows < 100 {
        return bad("max_rows", format!("is {} (need >= 100)", options.max_rows));
    }
    // The remaining numbers as identify checks them.
    check_options(&IdentifyOptions {
        min_slope_fraction: options.min_slope_fraction,
        ..IdentifyOptions::default()
    })?;
    Ok(())
}

/// Choose the model's structure on `voltages_v`, `displacements_m` by
/// blocked cross-validation (3.17), then identify it on all of them.
pub fn select(
    voltages_v: &[f64],
    displacements_m: &[f64],
    options: &SelectOptions,
) -> Result<Selection, HysteresisError> {
    check_samples(voltages_v, displacements_m)?;
    check(options)?;
    let (v_lo, v_hi) = min_max(voltages_v);
    let n_max = *options.operators.iter().max().unwrap_or(&1);
    let r_max = *thresholds_for(n_max, 0.5 * (v_hi - v_lo))
        .last()
        .unwrap_or(&0.0);
    let k0 = warmup_samples(voltages_v, r_max).ok_or_else(|| {
        HysteresisError::Data(format!(
            "the voltage never covers 2 x the largest threshold of {n_max} plays ({:.4} V)",
            2.0 * r_max
        ))
    })?;
    let scaling = Scaling::of(voltages_v, displacements_m, k0)?;
    let stride = (voltages_v.len() - k0).div_ceil(options.max_rows).max(1);
    let folds = options.folds;
    let eps = options.min_slope_fraction;

    let mut scores = Vec::new();
    for &n in &options.operators {
        for &m in &options.dead_zones_per_side {
            let design = Design::new(
                voltages_v,
                displacements_m,
                scaling,
                n,
                m,
                options.two_sided,
                KeptRows { k0, stride },
            );
            let rows = design.rows();
            // Block b holds rows b rows / nb .. (b + 1) rows / nb.
            let nb = folds * options.blocks_per_fold;
            let mut fold_of_row = vec![0; rows];
            for b in 0..nb {
                fold_of_row[b * rows / nb..(b + 1) * rows / nb].fill(b % folds);
            }
            let fold_of = |k: usize| fold_of_row[k];
            let block = |j: usize| (0..rows).filter(move |&k| fold_of(k) == j);
            for &constraint in &options.constraints {
                for &ridge in &options.ridges {
                    let candidate = Candidate {
                        operators: n,
                        dead_zones_per_side: m,
                        constraint,
                        ridge,
                    };
                    let mut fold_rms = Vec::with_capacity(folds);
                    let judged = (0..folds).try_fold((0.0, 0.0), |(sum_sq, max_abs), j| {
                        let test: Vec<usize> = block(j).collect();
                        let train: Vec<usize> = (0..rows).filter(|&k| fold_of(k) != j).collect();
                        if train.len() < (4 * design.n_par()).max(20) || test.is_empty() {
                            return None;
                        }
                        let x = design.fit(&train, constraint, ridge, eps).ok()?;
                        let model = design.model(&x, constraint).ok()?.build().ok()?;
                        let (s, mx) = design.errors(&model, &test);
                        fold_rms.push((s / test.len() as f64).sqrt());
                        Some((sum_sq + s, f64::max(max_abs, mx)))
                    });
                    let pct = |x: f64| 100.0 * x / scaling.range_m;
                    let se = standard_error(&fold_rms);
                    scores.push(CvScore {
                        candidate,
                        cv_rms_pct: judged.map(|(s, _)| pct((s / rows as f64).sqrt())),
                        cv_max_pct: judged.map(|(_, mx)| pct(mx)),
                        cv_se_pct: judged.map(|_| pct(se)),
                        fold_rms_pct: if judged.is_some() {
                            fold_rms.iter().map(|&r| pct(r)).collect()
                        } else {
                            Vec::new()
                        },
                    });
                }
            }
        }
    }
    let (chosen, reference, rule) = choose(&scores, options)?;
    let identified = identify(
        voltages_v,
        displacements_m,
        &chosen.candidate.options(options.two_sided, eps),
    )?;
    Ok(Selection {
        chosen,
        scores,
        folds,
        warmup_samples: k0,
        stride,
        blocks_per_fold: options.blocks_per_fold,
        reference,
        min_fold_gain: options.min_fold_gain,
        rule,
        identified,
    })
}

/// The candidate with the lowest cross-validated RMS among `scores`;
/// between equal scores, fewer parameters, then the earlier candidate.
fn lowest<'a>(scores: impl Iterator<Item = &'a CvScore>, two_sided: bool) -> Option<&'a CvScore> {
    scores
        .enumerate()
        .filter_map(|(i, s)| s.cv_rms_pct.map(|r| (i, r, s)))
        .min_by(|a, b| {
            a.1.total_cmp(&b.1)
                .then(
                    a.2.candidate
                        .parameters(two_sided)
                        .cmp(&b.2.candidate.parameters(two_sided)),
                )
                .then(a.0.cmp(&b.0))
        })
        .map(|(_, _, s)| s)
}

/// The reference of (3.18) unless a candidate beats it clearly: on every
/// fold, by `min_fold_gain`; among those, the lowest pooled CV. A lower
/// pooled CV alone is not enough: on a decaying sweep one fold (the
/// largest loops) dominates it, and candidates within a few % of each
/// other there did up to 20% worse than the plain fit on other shapes
/// (docs/SIMULATION.md). Without the reference among the candidates (a
/// restricted search), the lowest CV. (Tried and dropped, worse on the
/// held-out shapes: the simplest candidate within one standard error of
/// the best, the worst fold's RMS as the score, the median fold, a t-test
/// on the folds, averaging the top candidates or mixing the lowest-CV
/// one with the reference; sim/tests/identification.rs.)
fn choose(
    scores: &[CvScore],
    options: &SelectOptions,
) -> Result<(CvScore, Option<CvScore>, &'static str), HysteresisError> {
    let two_sided = options.two_sided;
    let none = || {
        HysteresisError::Data(
            "no candidate could be fitted on every fold (too few samples after the \
             warm-up?)"
                .into(),
        )
    };
    let reference = scores.iter().find(|s| {
        s.cv_rms_pct.is_some()
            && s.candidate
                == Candidate {
                    operators: options.reference_operators,
                    dead_zones_per_side: 0,
                    constraint: WeightConstraint::NonNegative,
                    ridge: 0.0,
                }
    });
    let Some(reference) = reference else {
        let best = lowest(scores.iter(), two_sided).ok_or_else(none)?;
        return Ok((best.clone(), None, "lowest_cv"));
    };
    let keep = 1.0 - options.min_fold_gain;
    let beats = |s: &&CvScore| {
        s.fold_rms_pct.len() == reference.fold_rms_pct.len()
            && s.fold_rms_pct
                .iter()
                .zip(&reference.fold_rms_pct)
                .all(|(a, r)| *a < keep * r)
    };
    Ok(match lowest(scores.iter().filter(beats), two_sided) {
        Some(best) => (best.clone(), Some(reference.clone()), "beats_reference"),
        None => (reference.clone(), Some(reference.clone()), "reference"),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bad_options_are_named() {
        let v: Vec<f64> = (0..2000).map(|k| (k as f64 * 0.01).sin()).collect();
        let y: Vec<f64> = v.iter().map(|x| 1e-6 * x).collect();
        for (options, field) in [
            (
                SelectOptions {
                    min_fold_gain: 1.0,
                    ..SelectOptions::default()
                },
                "min_fold_gain",
            ),
            (
                SelectOptions {
                    blocks_per_fold: 0,
                    ..SelectOptions::default()
                },
                "blocks_per_fold",
            ),
            (
                SelectOptions {
                    reference_operators: 0,
                    ..SelectOptions::default()
                },
                "reference_operators",
            ),
        ] {
            let e = select(&v, &y, &options).unwrap_err().to_string();
            assert!(e.contains(field), "{field}: {e}");
        }
    }
}
