//! Hysteresis module, end to end: analytic-inverse round trips (also started
//! mid-history), invertibility checks, identification against a known PI,
//! noise, the modified PI on asymmetric loops, and the model file.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use teleop_common::hysteresis::{
    evaluate, identify, select, warmup_samples, Compensator, DeadZoneParams, HysteresisError,
    HysteresisModel, IdentifyOptions, PiModel, SelectOptions, WeightConstraint,
};

const V_LO: f64 = 0.0;
const V_HI: f64 = 10.0;

/// Random voltage: ramps of random length between turning points of random
/// amplitude (many small reversals, some full-range), plus jitter, slightly
/// beyond the identification range at times.
fn random_input(rng: &mut ChaCha8Rng, n: usize, lo: f64, hi: f64) -> Vec<f64> {
    let mut v = Vec::with_capacity(n);
    let mut cur = 0.5 * (lo + hi);
    while v.len() < n {
        let amp = (hi - lo) * rng.random::<f64>().powi(2);
        let dir = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
        let target = (cur + dir * amp).clamp(lo - 0.5, hi + 0.5);
        let steps: usize = rng.random_range(1..300);
        for k in 1..=steps {
            let jitter = if rng.random_bool(0.2) {
                rng.random_range(-0.02..0.02)
            } else {
                0.0
            };
            v.push(cur + (target - cur) * k as f64 / steps as f64 + jitter);
        }
        cur = target;
    }
    v.truncate(n);
    v
}

/// Ramps through the given turning points, `per_volt` samples per volt.
fn ramps(points: &[f64], per_volt: f64) -> Vec<f64> {
    let mut v = vec![points[0]];
    for w in points.windows(2) {
        let steps = (((w[1] - w[0]).abs() * per_volt).ceil() as usize).max(1);
        for k in 1..=steps {
            v.push(w[0] + (w[1] - w[0]) * k as f64 / steps as f64);
        }
    }
    v
}

/// Identification sweep: a full cycle, loops decaying about the centre, then
/// minor loops decaying onto the bottom and onto the top.
fn decaying_sweep(per_volt: f64) -> Vec<f64> {
    let (mid, half) = (0.5 * (V_LO + V_HI), 0.5 * (V_HI - V_LO));
    let mut pts = vec![V_LO, V_HI, V_LO];
    let mut a = 1.0;
    for _ in 0..12 {
        a *= 0.8;
        pts.push(mid + half * a);
        pts.push(mid - half * a);
    }
    let mut a = 1.0;
    for _ in 0..8 {
        a *= 0.7;
        pts.push(V_LO + 2.0 * half * a);
        pts.push(V_LO);
    }
    let mut a = 1.0;
    for _ in 0..8 {
        a *= 0.7;
        pts.push(V_HI);
        pts.push(V_HI - 2.0 * half * a);
    }
    ramps(&pts, per_volt)
}

fn thresholds(n: usize) -> Vec<f64> {
    let half = 0.5 * (V_HI - V_LO);
    (0..n).map(|i| i as f64 * half / n as f64).collect()
}

/// Piezo-like weights [m/V], one negative, every partial sum positive;
/// ~1e-5 m/V in all, so 10 V gives ~100 um.
fn piezo_weights() -> Vec<f64> {
    vec![
        3.0e-6, 2.2e-6, 1.6e-6, 1.2e-6, -0.3e-6, 0.9e-6, 0.6e-6, 0.4e-6, 0.3e-6, 0.2e-6,
    ]
}

fn plain_truth() -> HysteresisModel {
    HysteresisModel::plain(0.5 * (V_LO + V_HI), 5e-5, thresholds(10), piezo_weights()).unwrap()
}

/// Asymmetric truth: the loop steepens above the centre and flattens below.
fn modified_truth() -> HysteresisModel {
    HysteresisModel::modified(
        0.5 * (V_LO + V_HI),
        4.5e-5,
        thresholds(10),
        piezo_weights(),
        DeadZoneParams {
            centre_m: 2e-6,
            linear_weight: 1.0,
            thresholds_m: vec![-3e-5, -1.5e-5, 1e-5, 2.5e-5],
            weights: vec![-0.15, -0.2, 0.3, 0.35],
        },
    )
    .unwrap()
}

fn run(model: &HysteresisModel, v: &[f64]) -> Vec<f64> {
    let mut m = model.build().unwrap();
    v.iter().map(|&x| m.step(x)).collect()
}

/// Forward, then the inverse built from the forward's state after
/// `history` samples: the inverse must return the voltages.
fn check_inverse_of_model(truth: &HysteresisModel, seed: u64, history: usize) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let v_hist = random_input(&mut rng, history, V_LO, V_HI);
    let v = random_input(&mut rng, 100_000, V_LO, V_HI);
    let mut fwd = truth.build().unwrap();
    for &x in &v_hist {
        fwd.step(x);
    }
    let mut inv = fwd.inverse().unwrap();
    assert!((inv.voltage_v() - v_hist.last().map_or(5.0, |&x| x)).abs() < 1e-12 * 10.0);
    let mut worst: f64 = 0.0;
    for &x in &v {
        let y = fwd.step(x);
        let back = inv.step(y);
        worst = worst.max((back - x).abs() / (V_HI - V_LO));
    }
    worst
}

/// Inverse on random targets, then the forward built from the inverse's
/// state after `history` samples: the forward must return the targets.
fn check_model_of_inverse(truth: &HysteresisModel, seed: u64, history: usize) -> f64 {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let (y_lo, y_hi) = (-1e-5, 1.1e-4);
    let mut targets = random_input(&mut rng, history + 100_000, 0.0, 1.0);
    targets
        .iter_mut()
        .for_each(|t| *t = y_lo + (y_hi - y_lo) * *t);
    let mut inv = truth.build().unwrap().inverse().unwrap();
    for &t in &targets[..history] {
        inv.step(t);
    }
    let mut fwd: PiModel = inv.forward().unwrap();
    let mut worst: f64 = 0.0;
    for &t in &targets[history..] {
        let v = inv.step(t);
        let y = fwd.step(v);
        worst = worst.max((y - t).abs() / (y_hi - y_lo));
    }
    worst
}

#[test]
fn plain_pi_round_trips_are_exact_from_start_and_mid_history() {
    let truth = plain_truth();
    for (seed, history) in [(1, 0), (2, 7_000), (3, 31_337)] {
        let e1 = check_inverse_of_model(&truth, seed, history);
        let e2 = check_model_of_inverse(&truth, seed, history);
        eprintln!(
            "plain PI history {history}: inverse-of-model {e1:.2e}, model-of-inverse {e2:.2e}"
        );
        assert!(e1 < 1e-12, "inverse of model, history {history}: {e1:e}");
        assert!(e2 < 1e-12, "model of inverse, history {history}: {e2:e}");
    }
}

#[test]
fn modified_pi_round_trips_are_exact_from_start_and_mid_history() {
    let truth = modified_truth();
    for (seed, history) in [(4, 0), (5, 9_000), (6, 50_001)] {
        let e1 = check_inverse_of_model(&truth, seed, history);
        let e2 = check_model_of_inverse(&truth, seed, history);
        eprintln!(
            "modified PI history {history}: inverse-of-model {e1:.2e}, model-of-inverse {e2:.2e}"
        );
        assert!(e1 < 1e-12, "inverse of model, history {history}: {e1:e}");
        assert!(e2 < 1e-12, "model of inverse, history {history}: {e2:e}");
    }
}

#[test]
fn inverse_of_inverse_is_the_model() {
    for truth in [plain_truth(), modified_truth()] {
        let m = truth.build().unwrap();
        let back = m.inverse().unwrap().forward().unwrap();
        let again = HysteresisModel::from_pi_model(&back).unwrap();
        for (a, b) in truth.weights_m_per_v.iter().zip(&again.weights_m_per_v) {
            assert!((a - b).abs() < 1e-12 * 3e-6, "{a:e} vs {b:e}");
        }
        for (a, b) in truth.thresholds_v.iter().zip(&again.thresholds_v) {
            assert!((a - b).abs() < 1e-12 * 5.0, "{a:e} vs {b:e}");
        }
        if let (Some(a), Some(b)) = (&truth.dead_zones, &again.dead_zones) {
            assert!((a.linear_weight - b.linear_weight).abs() < 1e-14);
            assert!((a.centre_m - b.centre_m).abs() < 1e-20);
            for (x, y) in a.thresholds_m.iter().zip(&b.thresholds_m) {
                assert!((x - y).abs() < 1e-12 * 3e-5);
            }
            for (x, y) in a.weights.iter().zip(&b.weights) {
                assert!((x - y).abs() < 1e-12);
            }
        }
    }
}

#[test]
fn construction_refuses_non_positive_partial_sums() {
    // S = 3, 1, -0.5 at index 2.
    let e = HysteresisModel::plain(5.0, 0.0, vec![0.0, 1.0, 2.0], vec![3e-6, -2e-6, -1.5e-6])
        .unwrap_err();
    match &e {
        HysteresisError::NotInvertible { field, index, .. } => {
            assert_eq!(field, "weights_m_per_v");
            assert_eq!(*index, 2);
        }
        other => panic!("expected NotInvertible, got {other:?}"),
    }
    assert!(e.to_string().contains("S_2"), "{e}");
    // Exactly zero is refused as well.
    assert!(HysteresisModel::plain(5.0, 0.0, vec![0.0, 1.0], vec![1e-6, -1e-6]).is_err());
    // Dead-zone slope going negative above the centre.
    let mut dz = modified_truth().dead_zones.unwrap();
    dz.weights = vec![-0.15, -0.2, -0.7, -0.35];
    let e = HysteresisModel::modified(5.0, 0.0, thresholds(10), piezo_weights(), dz).unwrap_err();
    assert!(e.to_string().contains("dead_zones.weights"), "{e}");
    // The runtime inverse refuses too.
    let g = teleop_common::hysteresis::PiOperator::new(&[0.0, 1.0], &[1e-6, -2e-6]).unwrap();
    let m = PiModel::new(5.0, 0.0, g, None).unwrap();
    assert!(matches!(
        m.inverse(),
        Err(HysteresisError::NotInvertible { index: 1, .. })
    ));
}

#[test]
fn identification_recovers_known_pi() {
    let v = decaying_sweep(400.0);
    let truth = plain_truth();
    let y = run(&truth, &v);
    let id = identify(&v, &y, &IdentifyOptions::default()).unwrap();
    eprintln!(
        "{} samples, warm-up {}, fit {:?}",
        v.len(),
        id.warmup_samples,
        id.report
    );
    let m = &id.model;
    assert_eq!(m.thresholds_v, truth.thresholds_v);
    assert_eq!(m.input_offset_v, truth.input_offset_v);
    for (i, (a, b)) in m
        .weights_m_per_v
        .iter()
        .zip(&truth.weights_m_per_v)
        .enumerate()
    {
        assert!((a - b).abs() < 1e-9 * 3e-6, "w_{i}: {a:e} vs {b:e}");
    }
    assert!((m.output_offset_m - truth.output_offset_m).abs() < 1e-15);
    assert!(
        id.report.rms_pct < 1e-8 && id.report.max_pct < 1e-8,
        "{:?}",
        id.report
    );
    assert_eq!(m.fit, Some(id.report));
    // The warm-up ends on the first upward ramp, once 2 r_max = 9 V is covered.
    assert!(id.warmup_samples > 0 && id.warmup_samples < 4000);
}

#[test]
fn identification_enforces_the_slope_bound_at_the_constrained_optimum() {
    // Truth with w_0 at 1% of the mean slope; ask for at least 10%: the bound
    // is active, so the QP path (Clarabel + polish) decides.
    let v = decaying_sweep(200.0);
    let mut w = piezo_weights();
    w[1] += w[0] - 1e-7;
    w[0] = 1e-7;
    let truth = HysteresisModel::plain(5.0, 5e-5, thresholds(10), w.clone()).unwrap();
    let y = run(&truth, &v);
    let opts = IdentifyOptions {
        min_slope_fraction: 0.1,
        ..IdentifyOptions::default()
    };
    let id = identify(&v, &y, &opts).unwrap();
    let k0 = warmup_samples(&v, 4.5).unwrap();
    let (lo, hi) = y[k0..]
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    let bound = 0.1 * (hi - lo) / (V_HI - V_LO);
    let fit = &id.model.weights_m_per_v;
    let mut s = 0.0;
    for (i, wi) in fit.iter().enumerate() {
        s += wi;
        assert!(s >= bound * (1.0 - 1e-9), "S_{i} = {s:e} < bound {bound:e}");
    }
    assert!(
        (fit[0] - bound).abs() < 1e-9 * bound,
        "S_0 {:e} vs {bound:e}",
        fit[0]
    );

    // Optimal among feasible models: no worse than the truth with its first
    // partial sum raised to the bound, nor than random feasible perturbations.
    let score = |weights: &[f64]| {
        let m = HysteresisModel::plain(
            5.0,
            id.model.output_offset_m,
            thresholds(10),
            weights.to_vec(),
        )
        .unwrap();
        evaluate(&m, &v, &y).unwrap().rms_pct
    };
    let best = id.report.rms_pct;
    let mut projected = w.clone();
    projected[1] -= bound - projected[0];
    projected[0] = bound;
    assert!(
        best <= score(&projected) + 1e-12,
        "{best} vs {}",
        score(&projected)
    );
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for _ in 0..20 {
        let mut p = fit.clone();
        let i = rng.random_range(0..p.len());
        p[i] += rng.random_range(0.0..0.05) * bound; // raises S_i.. only: stays feasible
        assert!(best <= score(&p) + 1e-12);
    }
    assert!(best > 0.01, "the bound should cost some accuracy: {best}");
}

#[test]
fn identification_with_noise_gives_small_held_out_error() {
    let truth = plain_truth();
    let v = decaying_sweep(400.0);
    let y_clean = run(&truth, &v);
    let range = 1e-4;
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // Uniform noise of +-0.5% of the range (RMS 0.29%).
    let y: Vec<f64> = y_clean
        .iter()
        .map(|&x| x + rng.random_range(-0.005..0.005) * range)
        .collect();
    let id = identify(&v, &y, &IdentifyOptions::default()).unwrap();
    let held_v = random_input(&mut rng, 50_000, V_LO, V_HI);
    let held_y = run(&truth, &held_v);
    let held = evaluate(&id.model, &held_v, &held_y).unwrap();
    eprintln!("noisy fit {:?}, held-out (clean) {:?}", id.report, held);
    assert!(held.rms_pct < 0.03, "{held:?}");
    assert!(held.max_pct < 0.1, "{held:?}");
    // On the noisy data the residual is the noise itself.
    assert!(
        id.report.rms_pct > 0.2 && id.report.rms_pct < 0.4,
        "{:?}",
        id.report
    );
}

#[test]
fn modified_pi_fits_asymmetric_loops_that_plain_pi_cannot() {
    let truth = modified_truth();
    let v = decaying_sweep(400.0);
    let y = run(&truth, &v);
    let plain = identify(&v, &y, &IdentifyOptions::default()).unwrap();
    let fit_modified = |per_side: usize| {
        identify(
            &v,
            &y,
            &IdentifyOptions {
                modified: true,
                dead_zones_per_side: per_side,
                two_sided: true,
                ..IdentifyOptions::default()
            },
        )
        .unwrap()
    };
    let one_sided = identify(
        &v,
        &y,
        &IdentifyOptions {
            modified: true,
            two_sided: false,
            ..IdentifyOptions::default()
        },
    )
    .unwrap();
    let modified = fit_modified(3);
    let finer = fit_modified(8);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let held_v = random_input(&mut rng, 50_000, V_LO, V_HI);
    let held_y = run(&truth, &held_v);
    let hp = evaluate(&plain.model, &held_v, &held_y).unwrap();
    let hm = evaluate(&modified.model, &held_v, &held_y).unwrap();
    let hf = evaluate(&finer.model, &held_v, &held_y).unwrap();
    let ho = evaluate(&one_sided.model, &held_v, &held_y).unwrap();
    // Dead zones above the centre only: better than none, worse than both.
    assert_eq!(
        one_sided
            .model
            .dead_zones
            .as_ref()
            .unwrap()
            .thresholds_m
            .len(),
        3
    );
    assert!(one_sided
        .model
        .dead_zones
        .as_ref()
        .unwrap()
        .thresholds_m
        .iter()
        .all(|&d| d > 0.0));
    assert!(
        ho.rms_pct < 0.5 * hp.rms_pct && ho.rms_pct > hm.rms_pct,
        "{ho:?}"
    );
    eprintln!("asymmetric truth, held-out: plain {hp:?}, modified 3+3 {hm:?}, modified 8+8 {hf:?}");
    assert!(hp.rms_pct > 2.0, "plain PI cannot bend its loops: {hp:?}");
    assert!(
        hm.rms_pct < 0.1 * hp.rms_pct,
        "plain {hp:?} modified {hm:?}"
    );
    // The truth's kinks are not at the fitted thresholds; more dead zones
    // approximate them better.
    assert!(
        hf.rms_pct < 0.5 * hm.rms_pct && hf.rms_pct < 0.1,
        "{hm:?} {hf:?}"
    );
    // The modified model is a valid, invertible model file.
    let text = modified.model.to_toml_string().unwrap();
    assert_eq!(
        HysteresisModel::from_toml_str(&text).unwrap(),
        modified.model
    );
}

#[test]
fn compensator_from_identified_model_cancels_the_hysteresis() {
    let truth = modified_truth();
    let v = decaying_sweep(200.0);
    let y = run(&truth, &v);
    let id = identify(
        &v,
        &y,
        &IdentifyOptions {
            modified: true,
            ..IdentifyOptions::default()
        },
    )
    .unwrap();
    let mut comp = id.model.compensator(0.0).unwrap();
    let mut stage = truth.build().unwrap();
    stage.step(0.0);
    // Uncompensated reference: the straight line through the loop's ends.
    let (y_lo, y_hi) = y
        .iter()
        .fold((f64::MAX, f64::MIN), |(a, b), &x| (a.min(x), b.max(x)));
    let mut uncompensated = truth.build().unwrap();
    uncompensated.step(0.0);
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let mut targets = random_input(&mut rng, 20_000, 0.0, 1.0);
    targets
        .iter_mut()
        .for_each(|t| *t = 1.5e-5 + 7e-5 * t.clamp(0.0, 1.0));
    let (mut sq, mut open_loop_sq, mut n) = (0.0, 0.0, 0);
    for (k, &t) in targets.iter().enumerate() {
        let cmd = comp.invert(t).clamp(V_LO, V_HI);
        comp.applied(cmd);
        let x = stage.step(cmd);
        let x_lin = uncompensated.step(V_LO + (t - y_lo) / (y_hi - y_lo) * (V_HI - V_LO));
        if k > 2000 {
            sq += (x - t) * (x - t);
            open_loop_sq += (x_lin - t) * (x_lin - t);
            n += 1;
        }
    }
    let rms_pct = 100.0 * (sq / n as f64).sqrt() / 1e-4;
    let open_pct = 100.0 * (open_loop_sq / n as f64).sqrt() / 1e-4;
    eprintln!("compensated tracking RMS {rms_pct:.4}% of 100 um, uncompensated {open_pct:.2}%");
    assert!(rms_pct < 0.3, "{rms_pct}");
    assert!(rms_pct < 0.1 * open_pct, "{rms_pct} vs {open_pct}");
}

const VALID: &str = r#"
format_version = 1
kind = "pi"
input_offset_v = 5.0
output_offset_m = 5e-5
thresholds_v = [0.0, 1.0, 2.0]
weights_m_per_v = [3e-6, 2e-6, 1e-6]
"#;

#[test]
fn model_file_round_trips() {
    let m = HysteresisModel::from_toml_str(VALID).unwrap();
    assert_eq!(m.weights_m_per_v, vec![3e-6, 2e-6, 1e-6]);
    assert!(m.fit.is_none() && m.dead_zones.is_none());
    for model in [plain_truth(), modified_truth()] {
        let mut model = model;
        model.fit = Some(teleop_common::hysteresis::FitReport {
            rms_pct: 0.123456789,
            max_pct: 1.0 / 3.0,
            samples: 12345,
        });
        let text = model.to_toml_string().unwrap();
        let back = HysteresisModel::from_toml_str(&text).unwrap();
        assert_eq!(back, model, "{text}");
        // The loaded model behaves identically.
        let mut rng = ChaCha8Rng::seed_from_u64(10);
        let v = random_input(&mut rng, 5_000, V_LO, V_HI);
        assert_eq!(run(&model, &v), run(&back, &v));
    }
    eprintln!("{}", modified_truth().to_toml_string().unwrap());
}

fn expect_error(text: &str, needle: &str) {
    match HysteresisModel::from_toml_str(text) {
        Ok(_) => panic!("accepted malformed model:\n{text}"),
        Err(e) => {
            let msg = e.to_string();
            assert!(msg.contains(needle), "error {msg:?} should name {needle:?}");
        }
    }
}

#[test]
fn malformed_model_text_is_refused_with_the_field_named() {
    let with = |from: &str, to: &str| {
        assert!(VALID.contains(from));
        VALID.replace(from, to)
    };
    expect_error(&with("[0.0, 1.0, 2.0]", "[0.0, 2.0, 1.0]"), "thresholds_v");
    expect_error(&with("[0.0, 1.0, 2.0]", "[0.5, 1.0, 2.0]"), "thresholds_v");
    expect_error(&with("[0.0, 1.0, 2.0]", "[0.0, 1.0]"), "weights_m_per_v");
    expect_error(
        &with("[3e-6, 2e-6, 1e-6]", "[3e-6, -4e-6, 1e-6]"),
        "weights_m_per_v",
    );
    expect_error(
        &with("[3e-6, 2e-6, 1e-6]", "[3e-6, nan, 1e-6]"),
        "weights_m_per_v",
    );
    expect_error(
        &with("output_offset_m = 5e-5", "output_offset_m = inf"),
        "output_offset_m",
    );
    expect_error(&with("input_offset_v = 5.0\n", ""), "input_offset_v");
    expect_error(
        &with("format_version = 1", "format_version = 2"),
        "format_version",
    );
    expect_error(&with("kind = \"pi\"", "kind = \"preisach\""), "kind");
    expect_error(&format!("{VALID}colour = \"red\"\n"), "colour");
    expect_error(
        &format!("{VALID}[dead_zones]\ncentre_m = 0.0\nlinear_weight = 1.0\nthresholds_m = [1e-5]\nweights = [0.1]\n"),
        "dead_zones",
    );
    expect_error(
        &with("kind = \"pi\"", "kind = \"modified_pi\""),
        "dead_zones",
    );
    let modified = with("kind = \"pi\"", "kind = \"modified_pi\"");
    expect_error(
        &format!("{modified}[dead_zones]\ncentre_m = 0.0\nlinear_weight = 1.0\nthresholds_m = [0.0]\nweights = [0.1]\n"),
        "dead_zones.thresholds_m",
    );
    expect_error(
        &format!("{modified}[dead_zones]\ncentre_m = 0.0\nlinear_weight = 1.0\nthresholds_m = [1e-5]\nweights = [0.1]\nspare = 1\n"),
        "spare",
    );
    expect_error(
        &format!(
            "{modified}[dead_zones]\ncentre_m = 0.0\nlinear_weight = 1.0\nthresholds_m = [1e-5]\n"
        ),
        "weights",
    );
    expect_error(
        &format!("{VALID}[fit]\nrms_pct = 0.1\nmax_pct = 0.2\nsamples = 10\nmean_pct = 0.0\n"),
        "mean_pct",
    );
    expect_error("this is not toml", "model text");
}

#[test]
fn identification_rejects_bad_input_with_the_problem_named() {
    let v = decaying_sweep(50.0);
    let y = run(&plain_truth(), &v);
    let opts = IdentifyOptions::default();
    let err =
        |v: &[f64], y: &[f64], o: &IdentifyOptions| identify(v, y, o).unwrap_err().to_string();

    assert!(err(&v, &y[..10], &opts).contains("10 displacements"));
    assert!(err(&v[..1], &y[..1], &opts).contains("1 samples"));
    let mut y_nan = y.clone();
    y_nan[17] = f64::NAN;
    assert!(err(&v, &y_nan, &opts).contains("displacement sample 17"));
    let mut v_inf = v.clone();
    v_inf[3] = f64::INFINITY;
    assert!(err(&v_inf, &y, &opts).contains("voltage sample 3"));
    assert!(err(&vec![3.0; v.len()], &y, &opts).contains("voltage range is zero"));
    assert!(err(&v, &vec![1e-5; v.len()], &opts).contains("displacement range is zero"));
    let y_neg: Vec<f64> = y.iter().map(|x| -x).collect();
    assert!(err(&v, &y_neg, &opts).contains("does not increase"));
    assert!(err(&v[..60], &y[..60], &opts).contains("samples after"));
    for n in [0, 1000] {
        let o = IdentifyOptions {
            n_operators: n,
            ..IdentifyOptions::default()
        };
        assert!(err(&v, &y, &o).contains("n_operators"));
    }
    let o = IdentifyOptions {
        modified: true,
        dead_zones_per_side: 0,
        ..IdentifyOptions::default()
    };
    assert!(err(&v, &y, &o).contains("dead_zones_per_side"));
    let o = IdentifyOptions {
        min_slope_fraction: 0.0,
        ..IdentifyOptions::default()
    };
    assert!(err(&v, &y, &o).contains("min_slope_fraction"));
    // Evaluation checks its data the same way.
    let m = plain_truth();
    assert!(evaluate(&m, &v, &y[..5]).is_err());
    assert!(evaluate(&m, &[4.0, 4.1, 4.2], &[1.0, 2.0, 3.0])
        .unwrap_err()
        .to_string()
        .contains("never covers"));
}

#[test]
fn weight_constraint_and_ridge_shape_the_fit() {
    // The truth has a negative weight (w_4): the partial-sum bound (3.13)
    // lets the fit reproduce it, the classical bound (3.15) cannot.
    let v = decaying_sweep(400.0);
    let y = run(&plain_truth(), &v);
    let fit = |constraint, ridge| {
        identify(
            &v,
            &y,
            &IdentifyOptions {
                constraint,
                ridge,
                ..IdentifyOptions::default()
            },
        )
        .unwrap()
    };
    let sums = fit(WeightConstraint::PartialSums, 0.0);
    let classical = fit(WeightConstraint::NonNegative, 0.0);
    assert!(sums.report.rms_pct < 1e-8, "{:?}", sums.report);
    assert!(sums.model.weights_m_per_v[4] < 0.0);
    assert!(classical.model.weights_m_per_v.iter().all(|&w| w >= 0.0));
    assert!(classical.report.rms_pct > 1e-3, "{:?}", classical.report);
    // The ridge (3.16) shrinks the weights beyond w_0 and costs fit.
    let ridged = fit(WeightConstraint::PartialSums, 1e-2);
    let tail = |m: &HysteresisModel| m.weights_m_per_v[1..].iter().map(|w| w * w).sum::<f64>();
    assert!(tail(&ridged.model) < 0.9 * tail(&sums.model));
    assert!(ridged.report.rms_pct > sums.report.rms_pct);
    let bad = IdentifyOptions {
        ridge: -1.0,
        ..IdentifyOptions::default()
    };
    let e = identify(&v, &y, &bad).unwrap_err();
    assert!(e.to_string().contains("ridge"), "{e}");
}

#[test]
fn cross_validation_finds_the_structure_of_a_pi_truth() {
    // Data from a 10-play PI with thresholds (3.11) and a little noise:
    // fewer plays cannot reproduce it, so the cross-validated choice is a
    // plain model with at least the truth's plays, whose error on a
    // different history is near the noise.
    let truth = plain_truth();
    let v = decaying_sweep(400.0);
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let y: Vec<f64> = run(&truth, &v)
        .iter()
        .map(|&x| x + rng.random_range(-1e-3..1e-3) * 1e-4)
        .collect();
    let options = SelectOptions {
        operators: vec![3, 5, 10],
        ..SelectOptions::default()
    };
    let sel = select(&v, &y, &options).unwrap();
    let c = sel.chosen.candidate;
    eprintln!("chosen {c:?}, CV {:?}", sel.chosen.cv_rms_pct);
    assert_eq!(c.operators, 10);
    assert_eq!(sel.scores.len(), 3 * 3 * 2 * 3);
    let worst_of_3 = sel
        .scores
        .iter()
        .filter(|s| s.candidate.operators == 3)
        .filter_map(|s| s.cv_rms_pct)
        .fold(f64::INFINITY, f64::min);
    assert!(sel.chosen.cv_rms_pct.unwrap() < 0.5 * worst_of_3);
    let held_v = random_input(&mut rng, 50_000, V_LO, V_HI);
    let held = evaluate(&sel.identified.model, &held_v, &run(&truth, &held_v)).unwrap();
    assert!(held.rms_pct < 0.05, "{held:?}");
    // Bad choices are refused by name.
    for (bad, field) in [
        (
            SelectOptions {
                folds: 1,
                ..SelectOptions::default()
            },
            "folds",
        ),
        (
            SelectOptions {
                operators: vec![0],
                ..SelectOptions::default()
            },
            "operators",
        ),
        (
            SelectOptions {
                ridges: vec![f64::NAN],
                ..SelectOptions::default()
            },
            "ridges",
        ),
    ] {
        let e = select(&v, &y, &bad).unwrap_err();
        assert!(e.to_string().contains(field), "{e}");
    }
}
