//! Cost of one control-loop sample: the slave SMCPE step (with the linear
//! compensator, so the figure is the controller's own), the master step and
//! one LowPass sample. The loops run at 10 kHz: a step has 100 us.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use teleop_common::config::Config;
use teleop_common::control::filter::{FilterSpec, LowPass, StateVariableFilter};
use teleop_common::control::master::{MasterController, MasterInputs, MasterParams};
use teleop_common::control::smcpe::{SlaveInputs, SlaveParams, Smcpe};
use teleop_common::hysteresis::{HysteresisModel, LinearCompensator};

fn benches(c: &mut Criterion) {
    let p = SlaveParams {
        desired_damping_n_s_per_m: 283.0,
        slew_v_per_s: f64::INFINITY,
        ..Config::preset("paper").unwrap().slave_params()
    };
    let mut slave = Smcpe::new(p, LinearCompensator { gain_m_per_v: 1e-5 }).unwrap();
    let kp = p.position_scale_m_per_rad;
    let mut k = 0u32;
    c.bench_function("smcpe_step", |b| {
        b.iter(|| {
            // A slowly varying input keeps the branch pattern realistic.
            k = k.wrapping_add(1);
            let x = 50e-6 + 1e-9 * (k % 64) as f64;
            let i = SlaveInputs {
                xs_m: x,
                fe_n: 1e-3,
                theta_rad: x / kp,
                theta_dot_rad_s: 0.0,
                theta_ddot_rad_s2: 0.0,
            };
            black_box(slave.step(black_box(&i), 1e-4).unwrap())
        })
    });

    // The full slave step the loop runs: SMCPE with the inverse PI of 20
    // operators (target: within 1 us).
    let n = 20;
    let thresholds: Vec<f64> = (0..n).map(|i| 7.0 * i as f64 / n as f64).collect();
    let weights: Vec<f64> = (0..n)
        .map(|i| {
            if i == 0 {
                6e-6
            } else {
                4e-7 / (1.0 + i as f64)
            }
        })
        .collect();
    let model = HysteresisModel::plain(5.0, 50e-6, thresholds, weights).unwrap();
    let mut full = Smcpe::new(p, model.compensator(5.0).unwrap()).unwrap();
    c.bench_function("slave_step_smcpe_pi20", |b| {
        b.iter(|| {
            k = k.wrapping_add(1);
            // A 64-sample triangle of +-32 nm: reversals keep the plays moving.
            let x = 50e-6 + 1e-9 * ((k % 64) as f64 - 32.0).abs();
            let i = SlaveInputs {
                xs_m: x,
                fe_n: 1e-3,
                theta_rad: x / kp,
                theta_dot_rad_s: 0.0,
                theta_ddot_rad_s2: 0.0,
            };
            black_box(full.step(black_box(&i), 1e-4).unwrap())
        })
    });

    let mut master = MasterController::new(MasterParams {
        force_filter: FilterSpec {
            order: 2,
            cutoff_hz: 50.0,
        },
        ..Config::preset("paper").unwrap().master_params()
    })
    .unwrap();
    c.bench_function("master_step", |b| {
        b.iter(|| {
            let i = MasterInputs {
                theta_rad: 0.3,
                theta_dot_rad_s: 0.1,
                operator_force_n: 1e-3,
                fe_received_n: 2e-6,
            };
            black_box(master.step(black_box(&i), 1e-4).unwrap())
        })
    });

    let mut lp = LowPass::new(
        FilterSpec {
            order: 2,
            cutoff_hz: 100.0,
        },
        10_000.0,
    )
    .unwrap();
    c.bench_function("lowpass_order2_step", |b| {
        b.iter(|| black_box(lp.step(black_box(1.0))))
    });

    let mut svf = StateVariableFilter::new(1_000.0, 10_000.0).unwrap();
    c.bench_function("state_variable_filter_step", |b| {
        b.iter(|| black_box(svf.step(black_box(1.0))))
    });
}

criterion_group!(control, benches);
criterion_main!(control);
