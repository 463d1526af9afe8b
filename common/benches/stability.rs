//! Cost of Llewellyn's check (one delay) and of the largest-delay search,
//! and of the whole handshake decision per preset (what the server runs in
//! `spawn_blocking`). Target: one check at T = 0.4 s well within 1 s.

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use teleop_common::config::{Config, PRESET_NAMES};
use teleop_common::control::filter::FilterSpec;
use teleop_common::stability::{
    check_at_delay, check_stability, is_absolutely_stable, max_delay_s, TwoPortParams,
};

/// The proposed `wan` gain set (see tests/stability.rs).
fn wan() -> TwoPortParams {
    TwoPortParams {
        master_damping_nms_per_rad: 0.1125,
        force_scale: 100.0,
        slave_damping_ns_per_m: 140.0,
        slave_stiffness_n_per_m: 450.0,
        force_filter: FilterSpec {
            order: 2,
            cutoff_hz: 30.0,
        },
        ..Config::preset("paper").unwrap().two_port()
    }
}

/// Fails in a mid-high band at T = 0.4 s, so the search must resolve the
/// delay's oscillation there (the expensive kind of check).
fn band_failure() -> TwoPortParams {
    TwoPortParams {
        force_filter: FilterSpec {
            order: 2,
            cutoff_hz: 500.0,
        },
        position_filter: FilterSpec {
            order: 1,
            cutoff_hz: 500.0,
        },
        ..wan()
    }
}

fn benches(c: &mut Criterion) {
    let paper = Config::preset("paper").unwrap().two_port();
    let wan = wan();
    let band = band_failure();
    c.bench_function("check_at_delay paper T=0.4", |b| {
        b.iter(|| check_at_delay(black_box(&paper), black_box(0.4)).unwrap())
    });
    c.bench_function("check_at_delay wan T=0.4 (passes)", |b| {
        b.iter(|| check_at_delay(black_box(&wan), black_box(0.4)).unwrap())
    });
    c.bench_function("check_at_delay band-failure T=0.4", |b| {
        b.iter(|| check_at_delay(black_box(&band), black_box(0.4)).unwrap())
    });
    c.bench_function("is_absolutely_stable wan T=0.6", |b| {
        b.iter(|| is_absolutely_stable(black_box(&wan), black_box(0.6)).unwrap())
    });
    c.bench_function("max_delay_s wan", |b| {
        b.iter(|| max_delay_s(black_box(&wan)).unwrap())
    });
    c.bench_function("max_delay_s paper", |b| {
        b.iter(|| max_delay_s(black_box(&paper)).unwrap())
    });
    c.bench_function("check_stability wan T=0.4 (report incl. max delay)", |b| {
        b.iter(|| check_stability(black_box(&wan), black_box(0.4)).unwrap())
    });
    // The handshake's decision at the certified T of each preset on both
    // sides, with no measurement: the check, the largest tolerated delay
    // and, on a refusal (paper), the designer's suggestions.
    let mut g = c.benchmark_group("handshake decide");
    g.sample_size(10);
    for name in PRESET_NAMES {
        let pair = Config::preset(name).unwrap().pair();
        g.bench_function(name, |b| b.iter(|| black_box(&pair).decide(None, false)));
    }
    g.finish();
}

criterion_group!(stability, benches);
criterion_main!(stability);
