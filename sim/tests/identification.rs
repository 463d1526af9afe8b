//! Identification on hysteresis it was not fitted to (issue 16): open-loop
//! data from the simulator's own Bouc-Wen stage (not a PI model), a
//! training and a held-out excitation of different shape, and the model
//! `teleop-sim identify` chooses by cross-validation on the training file
//! alone ([`select`]) against a plain fit: non-negative least squares of a
//! classical PI with 5 thresholds spaced as (3.11), solved here with
//! Clarabel directly, independently of `identify`.
//!
//! Two stages: the world's default (creep included) and a rate-independent
//! one (no creep) with larger, more asymmetric loops. Three training shapes
//! (a decaying sine about mid-range, a two-tone sweep with a drifting
//! centre, random ramps between random reversal points) and four held-out
//! shapes (those three, another random draw of ramps, full-stroke
//! triangles), every pair of different shapes.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, NonnegativeConeT, SolverStatus, SupportedConeT,
};
use teleop_common::hysteresis::{
    identify, play, select, warmup_samples, CvScore, HysteresisModel, IdentifyOptions,
    SelectOptions, Selection,
};
use teleop_sim::runner::identification::{record_sweep, SweepRecord};
use teleop_world::{StageParams, Sweep, WorldParams};

const DT: f64 = 1e-4;

fn min_max(xs: &[f64]) -> (f64, f64) {
    xs.iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
            (a.min(x), b.max(x))
        })
}

/// The plain fit: x = c + sum_i w_i F_{r_i}[v - v_0], w_i >= 0, r_i = i A / n
/// (v_0, A the centre and half-span of the training voltage), least squares
/// over the samples after the warm-up of r_max, as `evaluate` judges.
fn nnls_pi(train: &SweepRecord, n: usize) -> HysteresisModel {
    let (v, y) = (&train.voltage_v, &train.position_m);
    let (lo, hi) = min_max(v);
    let (off, half) = (0.5 * (lo + hi), 0.5 * (hi - lo));
    let thr: Vec<f64> = (0..n).map(|i| i as f64 * half / n as f64).collect();
    let k0 = warmup_samples(v, thr[n - 1]).unwrap();
    // Normal equations in um and V: H = A'A, g = -A'y (y centred on its mean).
    let p = n + 1;
    let ym = y[k0..].iter().sum::<f64>() / (y.len() - k0) as f64;
    let (mut z, mut row) = (vec![0.0; n], vec![0.0; p]);
    let (mut h, mut g) = (vec![vec![0.0; p]; p], vec![0.0; p]);
    for (k, &vk) in v.iter().enumerate() {
        for (zi, &r) in z.iter_mut().zip(&thr) {
            *zi = play(*zi, vk - off, r);
        }
        if k < k0 {
            continue;
        }
        row[..n].copy_from_slice(&z);
        row[n] = 1.0;
        let t = (y[k] - ym) * 1e6;
        for a in 0..p {
            g[a] -= row[a] * t;
            for b in 0..p {
                h[a][b] += row[a] * row[b];
            }
        }
    }
    // The upper triangle (Clarabel takes P upper triangular).
    let (mut pi, mut pj, mut pv) = (vec![], vec![], vec![]);
    for (i, h_row) in h.iter().enumerate() {
        for (j, &hij) in h_row.iter().enumerate().skip(i) {
            pi.push(i);
            pj.push(j);
            pv.push(hij);
        }
    }
    let pm = CscMatrix::new_from_triplets(p, p, pi, pj, pv);
    // -w_i + s = 0, s >= 0: w_i >= 0; the offset is free.
    let am = CscMatrix::new_from_triplets(n, p, (0..n).collect(), (0..n).collect(), vec![-1.0; n]);
    let cones: [SupportedConeT<f64>; 1] = [NonnegativeConeT(n)];
    let settings = DefaultSettings {
        verbose: false,
        ..DefaultSettings::default()
    };
    let mut s = DefaultSolver::new(&pm, &g, &am, &vec![0.0; n], &cones, settings).unwrap();
    s.solve();
    assert!(
        matches!(
            s.solution.status,
            SolverStatus::Solved | SolverStatus::AlmostSolved
        ),
        "{:?}",
        s.solution.status
    );
    let x = &s.solution.x;
    let w: Vec<f64> = x[..n].iter().map(|w| w.max(0.0) * 1e-6).collect();
    HysteresisModel::plain(off, ym + x[n] * 1e-6, thr, w).unwrap()
}

/// RMS error [% of the file's displacement range] of each model on `rec`,
/// over the same samples: after both models' warm-ups (the input has
/// covered twice each one's largest threshold), each model run from its
/// reset state over the whole file.
fn held_out_rms(models: [&HysteresisModel; 2], rec: &SweepRecord) -> [f64; 2] {
    let (v, y) = (&rec.voltage_v, &rec.position_m);
    let k0 = models
        .iter()
        .map(|m| warmup_samples(v, *m.thresholds_v.last().unwrap()).unwrap())
        .max()
        .unwrap();
    let (ylo, yhi) = min_max(y);
    models.map(|m| {
        let mut b = m.build().unwrap();
        let mut ss = 0.0;
        for k in 0..v.len() {
            let e = b.step(v[k]) - y[k];
            if k >= k0 {
                ss += e * e;
            }
        }
        100.0 * (ss / (v.len() - k0) as f64).sqrt() / (yhi - ylo)
    })
}

fn ramps(seed: u64) -> Sweep {
    Sweep::random_ramps(0.0, 10.0, 10.0, 40, seed).unwrap()
}

fn shapes() -> Vec<(&'static str, Sweep)> {
    vec![
        ("decaying sine", Sweep::training()),
        ("two-tone drift", Sweep::held_out()),
        ("random ramps", ramps(3)),
        ("random ramps (other draw)", ramps(4)),
        (
            "full-stroke triangles",
            Sweep::Triangle {
                low_v: 0.0,
                high_v: 10.0,
                period_s: 2.0,
                cycles: 4,
                lead_in_s: 0.0,
            },
        ),
    ]
}

/// Training shapes: those with minor loops of many sizes (a triangle
/// repeats one loop, from which no fit can learn the others).
const TRAINING: [usize; 3] = [0, 1, 2];

struct Pair {
    train: &'static str,
    test: &'static str,
    chosen: Selection,
    identify_pct: f64,
    plain_pct: f64,
    /// `identify`'s fixed choice before the cross-validation (5 plays,
    /// partial-sum bound), printed for comparison only.
    fixed_pct: f64,
    /// The choice before (3.18): one block per fold, the lowest CV;
    /// printed for comparison only.
    before_pct: f64,
}

fn pairs(stage: StageParams) -> Vec<Pair> {
    let world = WorldParams {
        stage,
        ..WorldParams::default()
    };
    let shapes = shapes();
    let recs: Vec<SweepRecord> = shapes
        .iter()
        .enumerate()
        .map(|(i, (_, s))| record_sweep(&world, s, DT, 11 + i as u64).unwrap())
        .collect();
    let mut out = Vec::new();
    for &i in &TRAINING {
        let train = &recs[i];
        let chosen = select(
            &train.voltage_v,
            &train.position_m,
            &SelectOptions::default(),
        )
        .unwrap();
        let before = select(
            &train.voltage_v,
            &train.position_m,
            &SelectOptions {
                blocks_per_fold: 1,
                // Not a candidate: no reference, the lowest CV.
                reference_operators: 7,
                ..SelectOptions::default()
            },
        )
        .unwrap();
        assert_eq!(before.rule, "lowest_cv");
        let plain = nnls_pi(train, 5);
        let fixed = identify(
            &train.voltage_v,
            &train.position_m,
            &IdentifyOptions {
                n_operators: 5,
                ..IdentifyOptions::default()
            },
        )
        .unwrap()
        .model;
        for (j, test) in recs.iter().enumerate() {
            // A different shape: the other draw of ramps is the same shape.
            if j == i || (i == 2 && j == 3) {
                continue;
            }
            let [identify_pct, plain_pct] = held_out_rms([&chosen.identified.model, &plain], test);
            let [fixed_pct, _] = held_out_rms([&fixed, &plain], test);
            let [before_pct, _] = held_out_rms([&before.identified.model, &plain], test);
            out.push(Pair {
                train: shapes[i].0,
                test: shapes[j].0,
                chosen: chosen.clone(),
                identify_pct,
                plain_pct,
                fixed_pct,
                before_pct,
            });
        }
    }
    for p in &out {
        let c = p.chosen.chosen.candidate;
        eprintln!(
            "{:>15} -> {:<26} identify {:.3}% ({} plays, {} dead zones/side, {}, ridge {:e}; \
             CV {:.3}%, {}), plain NNLS 5 {:.3}%, before {:.3}%, fixed 5 plays {:.3}%",
            p.train,
            p.test,
            p.identify_pct,
            c.operators,
            c.dead_zones_per_side,
            c.constraint.name(),
            c.ridge,
            p.chosen.chosen.cv_rms_pct.unwrap(),
            p.chosen.rule,
            p.plain_pct,
            p.before_pct,
            p.fixed_pct
        );
    }
    out
}

/// The default stage, but rate independent (no creep) with larger and
/// more asymmetric loops: a stronger share of the hysteresis state, a
/// gamma closer to beta.
fn asymmetric_stage() -> StageParams {
    StageParams {
        bouc_wen_alpha: 0.45,
        bouc_wen_beta_per_v: 0.010,
        bouc_wen_gamma_per_v: 0.009,
        creep_gains: vec![],
        creep_time_constants_s: vec![],
        ..StageParams::default()
    }
}

/// Rounding-level tolerance of "at least as good as the plain fit": the
/// plain fit and identify's own classical 5-play candidate solve the same
/// problem with different solvers and warm-ups, and differ by ~0.1%.
const TOLERANCE: f64 = 1.02;

fn check(pairs: &[Pair]) {
    // Over every pair, at least as good on average, and on every pair.
    let mean = |f: fn(&Pair) -> f64| pairs.iter().map(f).sum::<f64>() / pairs.len() as f64;
    let (mi, mp) = (mean(|p| p.identify_pct), mean(|p| p.plain_pct));
    let mb = mean(|p| p.before_pct);
    eprintln!("mean held-out RMS: identify {mi:.3}%, plain NNLS 5 {mp:.3}%, before {mb:.3}%");
    assert!(
        mi <= mp,
        "mean held-out RMS: identify {mi:.3}% vs plain {mp:.3}%"
    );
    for p in pairs {
        assert!(
            p.identify_pct <= TOLERANCE * p.plain_pct,
            "{} -> {}: identify {:.3}% vs plain {:.3}%",
            p.train,
            p.test,
            p.identify_pct,
            p.plain_pct
        );
    }
    // The choice is the training file's (3.18): every candidate was
    // scored; the chosen one is the reference, or beats it by the margin
    // on every fold and has the lowest CV of those that do.
    for p in pairs {
        let s = &p.chosen;
        assert!(s.scores.len() >= 100);
        let r = s.reference.as_ref().expect("the reference is a candidate");
        let keep = 1.0 - s.min_fold_gain;
        let beats = |c: &&CvScore| {
            c.fold_rms_pct.len() == r.fold_rms_pct.len()
                && c.fold_rms_pct
                    .iter()
                    .zip(&r.fold_rms_pct)
                    .all(|(a, b)| *a < keep * b)
        };
        let best = s
            .scores
            .iter()
            .filter(beats)
            .filter_map(|c| c.cv_rms_pct)
            .fold(f64::INFINITY, f64::min);
        if best.is_finite() {
            assert_eq!(s.rule, "beats_reference");
            assert_eq!(s.chosen.cv_rms_pct, Some(best));
        } else {
            assert_eq!(s.rule, "reference");
            assert_eq!(s.chosen.candidate, r.candidate);
        }
    }
}

#[test]
fn identify_holds_up_on_excitations_it_was_not_fitted_to_default_stage() {
    check(&pairs(StageParams::default()));
}

#[test]
fn identify_holds_up_on_excitations_it_was_not_fitted_to_asymmetric_stage() {
    check(&pairs(asymmetric_stage()));
}

/// The issue's own case: a Bouc-Wen stage with asymmetric loops, trained
/// on a decaying sine about mid-range, judged on random ramps between
/// random reversal points (both draws).
#[test]
fn issue_case_decaying_sine_to_random_ramps_asymmetric_loops() {
    let world = WorldParams {
        stage: asymmetric_stage(),
        ..WorldParams::default()
    };
    let train = record_sweep(&world, &Sweep::training(), DT, 11).unwrap();
    let chosen = select(
        &train.voltage_v,
        &train.position_m,
        &SelectOptions::default(),
    )
    .unwrap();
    let plain = nnls_pi(&train, 5);
    for seed in [3, 4] {
        let test = record_sweep(&world, &ramps(seed), DT, 20 + seed).unwrap();
        let [id, pl] = held_out_rms([&chosen.identified.model, &plain], &test);
        eprintln!("issue case, ramps seed {seed}: identify {id:.3}%, plain NNLS 5 {pl:.3}%");
        assert!(
            id <= TOLERANCE * pl,
            "ramps {seed}: identify {id:.3}% vs plain {pl:.3}%"
        );
    }
}
