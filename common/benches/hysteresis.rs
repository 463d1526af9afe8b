//! Per-sample cost of the hysteresis code on the slave's 10 kHz path: the
//! budget for a whole slave step (inverse + SMCPE) is 1 us.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, BenchmarkId, Criterion};
use teleop_common::hysteresis::{Compensator, DeadZoneParams, HysteresisModel};

/// n plays over a centred 0..10 V input, piezo-like decaying weights.
fn model(n: usize, modified: bool) -> HysteresisModel {
    let thresholds: Vec<f64> = (0..n).map(|i| i as f64 * 5.0 / n as f64).collect();
    let weights: Vec<f64> = (0..n)
        .map(|i| 3e-6 * (-(i as f64) / 4.0).exp() * if i == 3 { -0.3 } else { 1.0 })
        .collect();
    if modified {
        HysteresisModel::modified(
            5.0,
            5e-5,
            thresholds,
            weights,
            DeadZoneParams {
                centre_m: 0.0,
                linear_weight: 1.0,
                thresholds_m: vec![-3e-5, -2e-5, -1e-5, 1e-5, 2e-5, 3e-5],
                weights: vec![0.1, -0.1, -0.1, 0.2, 0.2, 0.2],
            },
        )
        .unwrap()
    } else {
        HysteresisModel::plain(5.0, 5e-5, thresholds, weights).unwrap()
    }
}

/// A fixed pseudo-random sequence in [lo, hi] (LCG: no rand in the hot loop).
fn sequence(len: usize, lo: f64, hi: f64) -> Vec<f64> {
    let mut s: u64 = 0x2545_f491_4f6c_dd1d;
    (0..len)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            lo + (hi - lo) * ((s >> 11) as f64 / (1u64 << 53) as f64)
        })
        .collect()
}

const LEN: usize = 4096;

fn benches(c: &mut Criterion) {
    let volts = sequence(LEN, 0.0, 10.0);
    let targets = sequence(LEN, 1e-5, 9e-5);

    let mut g = c.benchmark_group("pi_model_step");
    for n in [10, 20] {
        let mut m = model(n, false).build().unwrap();
        let mut i = 0;
        g.bench_function(BenchmarkId::from_parameter(n), |b| {
            b.iter(|| {
                i = (i + 1) % LEN;
                black_box(m.step(black_box(volts[i])))
            })
        });
    }
    g.finish();

    for (group, modified) in [
        ("pi_inverse_step", false),
        ("modified_pi_inverse_step_6dz", true),
    ] {
        let mut g = c.benchmark_group(group);
        for n in [10, 20] {
            let mut inv = model(n, modified).build().unwrap().inverse().unwrap();
            let mut i = 0;
            g.bench_function(BenchmarkId::from_parameter(n), |b| {
                b.iter(|| {
                    i = (i + 1) % LEN;
                    black_box(inv.step(black_box(targets[i])))
                })
            });
        }
        g.finish();
    }

    for (group, modified) in [
        ("compensator_invert_applied", false),
        ("modified_compensator_invert_applied_6dz", true),
    ] {
        let mut g = c.benchmark_group(group);
        for n in [10, 20] {
            let mut comp = model(n, modified).compensator(0.0).unwrap();
            let mut i = 0;
            g.bench_function(BenchmarkId::from_parameter(n), |b| {
                b.iter(|| {
                    i = (i + 1) % LEN;
                    let v = comp.invert(black_box(targets[i]));
                    // Saturate as the slave does, so `applied` sometimes differs.
                    comp.applied(black_box(v.clamp(0.0, 10.0)));
                    black_box(v)
                })
            });
        }
        g.finish();
    }
}

criterion_group!(hysteresis, benches);
criterion_main!(hysteresis);
