//! Cost of one 10 kHz step of the simulated world (read + write), per
//! device. Budget: world + controllers < 250 ns per step (400x real time).

use criterion::{criterion_group, criterion_main, Criterion};
use std::hint::black_box;
use teleop_common::device::{MasterDevice, StageDriver};
use teleop_sim::world::{Sweep, WorldParams};

const DT: f64 = 1e-4;

fn benches(c: &mut Criterion) {
    let world = WorldParams::default();

    // Stage driven by the training sweep (smooth, 1 Hz, full stroke), the
    // cell in the way: the usual path through hysteresis, creep and contact.
    let voltages = Sweep::training().samples(DT).unwrap();
    let (mut stage, _) = world.build().unwrap();
    let mut k = 0usize;
    c.bench_function("sim_stage_step", |b| {
        b.iter(|| {
            let s = stage.read(k as f64 * DT);
            let v = voltages[k];
            k += 1;
            if k == voltages.len() {
                k = 0;
            }
            black_box(stage.write_voltage(black_box(v) + 0.0 * s.position_m, DT))
        })
    });

    // Master with the injection hand and a spring-like torque.
    let (_, mut master) = world.build().unwrap();
    let mut t = 0.0;
    c.bench_function("sim_master_step", |b| {
        b.iter(|| {
            let s = master.read(t);
            t += DT;
            master.reflected_force_hint(0.1);
            black_box(master.write_torque(-0.01 * s.angle_rad, DT))
        })
    });

    // Both, as one loop iteration of the offline experiment sees them.
    let (mut stage, mut master) = world.build().unwrap();
    let mut t = 0.0;
    c.bench_function("sim_world_step", |b| {
        b.iter(|| {
            let m = master.read(t);
            let s = stage.read(t);
            t += DT;
            let v = 1e5 * (m.angle_rad * 1e-4 / std::f64::consts::PI);
            black_box(stage.write_voltage(v.clamp(-2.0, 12.0), DT));
            black_box(master.write_torque(-0.15 * 400.0 * s.force_n, DT))
        })
    });
}

criterion_group!(sim, benches);
criterion_main!(sim);
