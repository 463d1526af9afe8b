//! Cost of one 10 kHz step of the simulated world (read + write), per
//! device, and of the whole teleoperated loop (world, both sites, link).
//! Budget: world + controllers < 250 ns per step (400x real time).

use criterion::measurement::{Measurement, ValueFormatter, WallTime};
use criterion::{criterion_group, criterion_main, Criterion, Throughput};
use std::hint::black_box;
use teleop_common::config::Config;
use teleop_common::device::{MasterDevice, StageDriver};
use teleop_sim::runner::{RunRequest, Scenario, Teleop};
use teleop_world::{Sweep, WorldParams};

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

/// A teleoperated loop of `scenario` with `preset`, built as `run` builds
/// it, and the number of slave samples its session lasts.
fn teleop(scenario: Scenario, preset: &str) -> (Teleop, u64) {
    let p = RunRequest {
        scenario,
        config: Config::preset(preset).unwrap(),
        config_label: preset.into(),
        preset: Some(preset.into()),
        sets: vec![],
        t1_s: None,
        t2_s: None,
        seed: None,
        model: None,
    }
    .prepare()
    .unwrap();
    let (fit, _, _) = p.model_fit().unwrap();
    let lp = p.teleop(&fit.model).unwrap();
    let steps = p.session_samples() as u64;
    (lp, steps)
}

/// One slave sample of the whole loop (with its master sample and link
/// events): what `teleop-sim run` does per step, without storing the row.
/// Only steps of the scenario's own session are timed: once a loop has
/// run its duration (the needle through the whole injection) a fresh one
/// is built, untimed. An earlier version stepped one loop for ever and so
/// mostly timed the cheap idle hold after its session: 240 ns a step,
/// while a run paid 2-3 times that.
fn loop_benches<M: Measurement + 'static>(c: &mut Criterion<M>, suffix: &str, meter: fn() -> M) {
    for (name, scenario, preset) in [
        ("teleop_step_inject_loopback", Scenario::Inject, "loopback"),
        ("teleop_step_inject_delay_wan", Scenario::InjectDelay, "wan"),
        ("teleop_step_free_loopback", Scenario::Free, "loopback"),
    ] {
        let (mut lp, steps) = teleop(scenario, preset);
        let mut left = steps;
        c.bench_function(&format!("{name}{suffix}"), |b| {
            b.iter_custom(|iters| {
                let m = meter();
                let mut total = m.zero();
                let mut todo = iters;
                while todo > 0 {
                    if left == 0 {
                        (lp, left) = teleop(scenario, preset);
                    }
                    let k = todo.min(left);
                    let start = m.start();
                    for _ in 0..k {
                        black_box(lp.step());
                    }
                    total = m.add(&total, &m.end(start));
                    todo -= k;
                    left -= k;
                }
                total
            })
        });
    }
}

fn loop_benches_wall(c: &mut Criterion) {
    loop_benches(c, "", || WallTime);
}

fn loop_benches_cpu(c: &mut Criterion<CpuTime>) {
    loop_benches(c, "_cpu", || CpuTime);
}

/// The bench thread's CPU time (CLOCK_THREAD_CPUTIME_ID) instead of wall
/// time: on a machine shared with other work, wall time also counts the
/// time the thread waited for a core.
struct CpuTime;

impl Measurement for CpuTime {
    type Intermediate = f64;
    type Value = f64;
    fn start(&self) -> f64 {
        teleop_sim::runner::clock::thread_cpu_s()
    }
    fn end(&self, start: f64) -> f64 {
        (teleop_sim::runner::clock::thread_cpu_s() - start) * 1e9
    }
    fn add(&self, a: &f64, b: &f64) -> f64 {
        a + b
    }
    fn zero(&self) -> f64 {
        0.0
    }
    fn to_f64(&self, v: &f64) -> f64 {
        *v
    }
    fn formatter(&self) -> &dyn ValueFormatter {
        &NanosCpu
    }
}

struct NanosCpu;

impl ValueFormatter for NanosCpu {
    fn scale_values(&self, _typical: f64, _values: &mut [f64]) -> &'static str {
        "ns (CPU)"
    }
    fn scale_throughputs(&self, _typical: f64, t: &Throughput, values: &mut [f64]) -> &'static str {
        let n = match *t {
            Throughput::Elements(n) => n as f64,
            _ => 1.0,
        };
        for v in values {
            *v = n * 1e9 / *v;
        }
        "elem/s (CPU)"
    }
    fn scale_for_machines(&self, _values: &mut [f64]) -> &'static str {
        "ns"
    }
}

criterion_group!(sim, benches, loop_benches_wall);
criterion_group! {
    name = sim_cpu;
    config = Criterion::default().with_measurement(CpuTime);
    targets = loop_benches_cpu
}
criterion_main!(sim, sim_cpu);
