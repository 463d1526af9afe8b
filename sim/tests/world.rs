//! Behaviour of the simulated world: hysteresis widths, puncture,
//! determinism, sensor noise, amplifier limits, master and hand dynamics,
//! parameters.

use teleop_common::device::{MasterDevice, StageDriver};
use teleop_world::*;

const DT: f64 = 1e-4;

fn stage_without_cell(params: &StageParams) -> SimStage {
    let cell = CellParams {
        enabled: false,
        ..CellParams::default()
    };
    SimStage::new(params, &cell, 7).unwrap()
}

/// Max width of the last loop of a triangle sweep / travel, and the loop's
/// own stroke / travel. Branches are binned by applied voltage.
fn loop_width(params: &StageParams, sweep: &Sweep) -> (f64, f64) {
    let Sweep::Triangle {
        low_v,
        high_v,
        period_s,
        ..
    } = *sweep
    else {
        panic!("needs a triangle");
    };
    let mut stage = stage_without_cell(params);
    let v = sweep.samples(DT).unwrap();
    let last_start = v.len() - 1 - (period_s / DT).round() as usize;
    const BINS: usize = 100;
    let mut up = [(0.0, 0usize); BINS];
    let mut down = [(0.0, 0usize); BINS];
    let (mut xmin, mut xmax) = (f64::INFINITY, f64::NEG_INFINITY);
    let mut prev = 0.0;
    for (k, &vk) in v.iter().enumerate() {
        stage.read(k as f64 * DT);
        let applied = stage.write_voltage(vk, DT);
        let x = stage.truth().position_m;
        if k > last_start {
            let bin = (((applied - low_v) / (high_v - low_v)) * BINS as f64)
                .floor()
                .clamp(0.0, BINS as f64 - 1.0) as usize;
            let b = if applied > prev {
                &mut up[bin]
            } else {
                &mut down[bin]
            };
            b.0 += x;
            b.1 += 1;
            xmin = xmin.min(x);
            xmax = xmax.max(x);
        }
        prev = applied;
    }
    let mut width: f64 = 0.0;
    for i in 0..BINS {
        if up[i].1 > 0 && down[i].1 > 0 {
            width = width.max((down[i].0 / down[i].1 as f64 - up[i].0 / up[i].1 as f64).abs());
        }
    }
    let travel = params.travel_m;
    (width / travel, (xmax - xmin) / travel)
}

fn std_dev(xs: &[f64]) -> f64 {
    let n = xs.len() as f64;
    let mean = xs.iter().sum::<f64>() / n;
    (xs.iter().map(|x| (x - mean) * (x - mean)).sum::<f64>() / n).sqrt()
}

// ---------------------------------------------------------------- stage

#[test]
fn full_stroke_hysteresis_is_10_to_15_percent_of_travel() {
    let (width, stroke) = loop_width(&StageParams::default(), &Sweep::full_stroke_triangle());
    assert!(
        (0.10..=0.15).contains(&width),
        "full-stroke width {:.2}%",
        width * 100.0
    );
    assert!(
        (0.9..=1.1).contains(&stroke),
        "0..10 V should span the travel, got {:.1}%",
        stroke * 100.0
    );
}

#[test]
fn small_amplitude_hysteresis_is_about_2_percent_of_travel() {
    let (width, stroke) = loop_width(&StageParams::default(), &Sweep::small_triangle());
    assert!(
        (0.01..=0.03).contains(&width),
        "small-amplitude width {:.2}%",
        width * 100.0
    );
    assert!(
        stroke < 0.15,
        "small triangle should be ~10% of travel, got {:.1}%",
        stroke * 100.0
    );
}

#[test]
fn hysteresis_width_grows_with_bouc_wen_beta() {
    let base = StageParams::default();
    let wider = StageParams {
        bouc_wen_beta_per_v: base.bouc_wen_beta_per_v * 2.0,
        ..base.clone()
    };
    let (w0, _) = loop_width(&base, &Sweep::full_stroke_triangle());
    let (w1, _) = loop_width(&wider, &Sweep::full_stroke_triangle());
    assert!(w1 > w0 * 1.1, "beta x2: {w0} -> {w1}");
}

#[test]
fn creep_adds_a_few_percent_over_seconds() {
    let mut stage = stage_without_cell(&StageParams::default());
    let x_at = |t_end: f64, stage: &mut SimStage| {
        while stage.time_s() < t_end - 0.5 * DT {
            stage.write_voltage(5.0, DT);
        }
        stage.truth().position_m
    };
    let x_early = x_at(0.05, &mut stage);
    let x_late = x_at(20.0, &mut stage);
    let creep = (x_late - x_early) / x_early;
    assert!(
        (0.01..=0.05).contains(&creep),
        "creep from 0.05 s to 20 s: {:.2}%",
        creep * 100.0
    );
}

#[test]
fn voltage_is_clamped_and_slew_limited() {
    let p = StageParams::default();
    let mut stage = stage_without_cell(&p);
    // From 0 V, a 10 V command moves the piezo by at most slew * dt.
    let first = stage.write_voltage(10.0, DT);
    let expected = p.slew_rate_v_per_s * DT / p.amplifier_gain;
    assert!(
        (first - expected).abs() < 1e-12,
        "first step {first}, expected {expected}"
    );
    let mut applied = first;
    for _ in 0..100 {
        applied = stage.write_voltage(20.0, DT);
    }
    assert_eq!(applied, p.input_max_v);
    assert_eq!(
        stage.truth().plant.piezo_voltage_v,
        p.input_max_v * p.amplifier_gain
    );
    for _ in 0..100 {
        applied = stage.write_voltage(-50.0, DT);
    }
    assert_eq!(applied, p.input_min_v);
    // NaN holds the last applied voltage; infinities clamp.
    assert_eq!(stage.write_voltage(f64::NAN, DT), p.input_min_v);
    assert!(stage.truth().position_m.is_finite());
    for _ in 0..100 {
        applied = stage.write_voltage(f64::INFINITY, DT);
    }
    assert_eq!(applied, p.input_max_v);
}

#[test]
fn position_sensor_noise_is_about_1_nm_rms_and_quantised() {
    let p = StageParams::default();
    let mut stage = stage_without_cell(&p);
    let lsb = stage.position_lsb_m();
    let mut err = Vec::new();
    for k in 0..20_000 {
        let r = stage.read(k as f64 * DT);
        err.push(r.position_m - stage.truth().position_m);
        let code = (r.position_m - p.position_adc_min_m) / lsb;
        assert!(
            (code - code.round()).abs() < 1e-6,
            "reading off the ADC grid"
        );
        stage.write_voltage(0.0, DT);
    }
    let rms = std_dev(&err);
    assert!(
        (0.9e-9..=1.4e-9).contains(&rms),
        "position noise {rms:e} m RMS"
    );
}

#[test]
fn force_sensor_noise_is_about_10_un_rms() {
    let mut stage = stage_without_cell(&StageParams::default());
    let mut f = Vec::new();
    for k in 0..20_000 {
        f.push(stage.read(k as f64 * DT).force_n);
        stage.write_voltage(0.0, DT);
    }
    let rms = std_dev(&f);
    assert!((8e-6..=12e-6).contains(&rms), "force noise {rms:e} N RMS");
}

#[test]
fn position_reading_is_one_sample_late() {
    let p = StageParams {
        position_noise_m: 0.0,
        position_adc_bits: 0,
        ..StageParams::default()
    };
    let mut stage = stage_without_cell(&p);
    let mut prev_truth = stage.truth().position_m;
    for k in 0..200 {
        stage.write_voltage(5.0, DT);
        let r = stage.read(k as f64 * DT);
        assert_eq!(r.position_m, prev_truth, "step {k}");
        prev_truth = stage.truth().position_m;
    }
    assert!(prev_truth > 1e-6, "the stage should have moved");
}

#[test]
fn stiff_steps_stay_stable_and_settle_quasi_statically() {
    // Full-range steps at a slow 1 kHz loop: trapezoid and hysteresis
    // substeps keep everything finite and the stage settles to its drive.
    let mut stage = stage_without_cell(&StageParams::default());
    for k in 0..4000 {
        let v = if (k / 500) % 2 == 0 { 12.0 } else { -2.0 };
        stage.write_voltage(v, 1e-3);
        let t = stage.truth();
        assert!(t.position_m.is_finite() && t.position_m.abs() < 1e-3);
    }
    let t = stage.truth();
    assert!(
        t.velocity_m_s.abs() < 1e-5,
        "still moving: {} m/s",
        t.velocity_m_s
    );
    assert!(
        (t.position_m - t.plant.drive_m).abs() < 5e-9,
        "{} vs {}",
        t.position_m,
        t.plant.drive_m
    );
}

#[test]
fn bouc_wen_with_n_2_gives_a_bounded_loop() {
    // H_sat = (alpha / (beta + gamma))^(1/n): keep it near the n = 1 value.
    let p = StageParams {
        bouc_wen_n: 2.0,
        bouc_wen_beta_per_v: 3.4e-4,
        bouc_wen_gamma_per_v: 1.4e-4,
        ..StageParams::default()
    };
    let (width, stroke) = loop_width(&p, &Sweep::full_stroke_triangle());
    assert!(
        (0.03..=0.3).contains(&width),
        "n = 2 width {:.2}%",
        width * 100.0
    );
    assert!(
        (0.7..=1.3).contains(&stroke),
        "n = 2 stroke {:.1}%",
        stroke * 100.0
    );
}

// ---------------------------------------------------------------- cell

/// Ramp the stage open loop into the cell; returns (stage, force trace).
fn press_into_cell(cell: &CellParams) -> (SimStage, Vec<f64>) {
    let mut stage = SimStage::new(&StageParams::default(), cell, 3).unwrap();
    let mut trace = Vec::new();
    let steps = 80_000; // 8 s: 0 -> 8 V, ~10 um/s
    for k in 0..steps {
        stage.read(k as f64 * DT);
        stage.write_voltage(8.0 * k as f64 / steps as f64, DT);
        trace.push(stage.truth().force_n);
    }
    (stage, trace)
}

#[test]
fn cell_punctures_at_threshold_and_force_drops() {
    let cell = CellParams::default();
    let (stage, trace) = press_into_cell(&cell);
    let st = stage.truth().cell;
    assert!(st.punctured);
    let tp = st.puncture_time_s.expect("puncture time recorded");
    let kp = (tp / DT).round() as usize;
    let peak = trace.iter().cloned().fold(0.0, f64::max);
    assert!(
        (peak - cell.puncture_force_n).abs() < 0.03 * cell.puncture_force_n,
        "peak {peak:e} vs threshold {:e}",
        cell.puncture_force_n
    );
    // Force rises before and collapses within ~5 release times after.
    assert!(trace[kp.saturating_sub(1000)] < 0.95 * peak);
    let after = trace[kp + 50];
    assert!(after < 0.1 * peak, "10 ms after puncture Fe = {after:e}");
    assert!(
        after > 0.0,
        "drag/friction remain while the needle moves inside"
    );
    let d_expected = cell.puncture_indentation_m();
    assert!(
        (st.puncture_indentation_m - d_expected).abs() < 0.05 * d_expected,
        "indentation {:e} vs {:e}",
        st.puncture_indentation_m,
        d_expected
    );
}

#[test]
fn puncture_threshold_follows_the_parameter() {
    let mut w = WorldParams::default();
    w.set("cell.puncture_force_n", "4.5e-3").unwrap();
    let (_, trace) = press_into_cell(&w.cell);
    let peak = trace.iter().cloned().fold(0.0, f64::max);
    assert!((peak - 4.5e-3).abs() < 0.03 * 4.5e-3, "peak {peak:e}");
}

#[test]
fn contact_force_follows_hunt_crossley_before_puncture() {
    let cell = CellParams::default();
    let mut c = Cell::new(&cell);
    let d = 20e-6;
    let f = c.step(
        CellInputs {
            t_s: 0.0,
            tip_position_m: cell.surface_position_m + d,
            tip_velocity_m_s: 10e-6,
        },
        DT,
    );
    let expected =
        cell.stiffness_n_per_m_pow * d.powf(cell.exponent) * (1.0 + cell.damping_s_per_m * 10e-6);
    assert!(
        (f - expected).abs() < 1e-12 * expected.max(1.0),
        "{f} vs {expected}"
    );
    // Retracting fast never pulls the needle.
    let f = c.step(
        CellInputs {
            t_s: 0.0,
            tip_position_m: cell.surface_position_m + d,
            tip_velocity_m_s: -1.0,
        },
        DT,
    );
    assert_eq!(f, 0.0);
    assert!(!c.state().punctured);
}

#[test]
fn a_wall_stops_the_needle_never_pulls_never_breaks_and_settles() {
    let wall = CellParams {
        kind: CellKind::Wall,
        surface_position_m: 20e-6,
        ..CellParams::default()
    };
    let (stage, trace) = press_into_cell(&wall);
    let truth = stage.truth();
    // 8 V drives the free stage to ~60 um: the wall holds it back, the
    // force over K_w beyond its surface, and never lets it through.
    let f = truth.force_n;
    assert!(f > 1.0, "the stage presses with its own stiffness: {f} N");
    let beyond = truth.position_m - wall.surface_position_m;
    assert!(
        beyond > 0.0 && beyond < 1.01 * f / wall.wall_stiffness_n_per_m + 1e-9,
        "needle {beyond:e} m beyond the wall under {f} N"
    );
    assert!(!truth.cell.punctured);
    assert!(trace.iter().all(|&x| x >= 0.0));
    // Passive as simulated: a step of the drive against the wall rings
    // down instead of growing (the held force's half-step lag would act as
    // -15 N s/m; the wall's 50 N s/m pay for it).
    let mut stage = stage;
    let mut forces = Vec::new();
    for k in 0..20_000 {
        stage.read(k as f64 * DT);
        stage.write_voltage(if k < 10 { 10.0 } else { 8.0 }, DT);
        forces.push(stage.truth().force_n);
    }
    let spread = |w: &[f64]| {
        let (lo, hi) = w
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &x| {
                (a.min(x), b.max(x))
            });
        hi - lo
    };
    let early = spread(&forces[..2_000]);
    let late = spread(&forces[18_000..]);
    assert!(
        early > 0.0 && late < 0.01 * early,
        "ring {early} N -> {late} N"
    );
    // Away from the wall there is no force.
    let mut c = Cell::new(&wall);
    let away = CellInputs {
        t_s: 0.0,
        tip_position_m: 19e-6,
        tip_velocity_m_s: 1.0,
    };
    assert_eq!(c.step(away, DT), 0.0);
}

#[test]
fn wall_parameters_are_validated_by_name() {
    let mut w = WorldParams::default();
    w.set("cell.kind", "wall").unwrap();
    assert_eq!(w.cell.kind, CellKind::Wall);
    let e = w.set("cell.wall_stiffness_n_per_m", "0").unwrap_err();
    assert!(e.to_string().contains("cell.wall_stiffness_n_per_m"), "{e}");
    let e = w.set("cell.wall_damping_n_s_per_m", "-1").unwrap_err();
    assert!(e.to_string().contains("cell.wall_damping_n_s_per_m"), "{e}");
    assert!(w.set("cell.kind", "glass").is_err());
}

// ---------------------------------------------------------------- determinism

fn run_stage(seed: u64) -> Vec<(f64, f64)> {
    let w = WorldParams {
        seed,
        ..WorldParams::default()
    };
    let (mut stage, _) = w.build().unwrap();
    let v = Sweep::training().samples(DT).unwrap();
    v.iter()
        .take(30_000)
        .enumerate()
        .map(|(k, &vk)| {
            let r = stage.read(k as f64 * DT);
            stage.write_voltage(vk, DT);
            (r.position_m, r.force_n)
        })
        .collect()
}

fn run_master(seed: u64) -> Vec<(f64, f64)> {
    let w = WorldParams {
        seed,
        ..WorldParams::default()
    };
    let (_, mut master) = w.build().unwrap();
    (0..30_000)
        .map(|k| {
            let r = master.read(k as f64 * DT);
            master.write_torque(-0.01 * r.angle_rad, DT);
            (r.angle_rad, r.operator_force_n)
        })
        .collect()
}

#[test]
fn same_seed_gives_identical_runs_and_different_seeds_differ() {
    let a = run_stage(11);
    assert_eq!(a, run_stage(11));
    let b = run_stage(12);
    let differing = a.iter().zip(&b).filter(|(x, y)| x.1 != y.1).count();
    assert!(
        differing > a.len() / 2,
        "force noise should differ: {differing}"
    );
    let m = run_master(11);
    assert_eq!(m, run_master(11));
    let n = run_master(12);
    assert!(m.iter().zip(&n).filter(|(x, y)| x.1 != y.1).count() > m.len() / 2);
}

// ---------------------------------------------------------------- master and hand

fn hands_off() -> OperatorParams {
    OperatorParams {
        hand_stiffness_n_per_m: 0.0,
        hand_damping_n_s_per_m: 0.0,
        task: TaskKind::Idle,
        ..OperatorParams::default()
    }
}

#[test]
fn constant_torque_accelerates_per_jm_and_bm() {
    let p = MasterParams::default();
    let mut m = SimMaster::new(&p, &hands_off(), 1).unwrap();
    let tau = 2e-3;
    let (j, b) = (p.inertia_kg_m2, p.damping_n_m_s_per_rad);
    for k in 1..=2000 {
        m.write_torque(tau, DT);
        let t = k as f64 * DT;
        let tc = j / b;
        let w = tau / b * (1.0 - (-t / tc).exp());
        let th = tau / b * (t - tc * (1.0 - (-t / tc).exp()));
        let s = m.truth();
        // Trapezoid: 2nd order, ~dt/tc relative error on the first steps.
        if t >= 1e-3 {
            assert!(
                (s.velocity_rad_s - w).abs() < 1e-3 * w,
                "t={t}: {} vs {w}",
                s.velocity_rad_s
            );
            assert!(
                (s.angle_rad - th).abs() < 1e-2 * th,
                "t={t}: {} vs {th}",
                s.angle_rad
            );
        }
    }
    // The encoder reads the angle to within one count, below it.
    let r = m.read(0.2);
    let res = m.encoder_resolution_rad();
    let truth = m.truth().angle_rad;
    assert!(r.angle_rad <= truth && truth - r.angle_rad < res);
    assert!((res - 2.0 * std::f64::consts::PI / 16384.0).abs() < 1e-15);
}

#[test]
fn torque_is_limited_and_nan_is_zero() {
    let p = MasterParams::default();
    let mut m = SimMaster::new(&p, &hands_off(), 1).unwrap();
    assert_eq!(m.write_torque(10.0, DT), p.torque_limit_nm);
    assert_eq!(m.write_torque(-10.0, DT), -p.torque_limit_nm);
    assert_eq!(m.write_torque(f64::NAN, DT), 0.0);
    assert!(m.truth().angle_rad.is_finite());
}

fn scripted_hold(angle: f64) -> OperatorParams {
    OperatorParams {
        task: TaskKind::Scripted,
        scripted: ScriptedParams {
            points: vec![[0.0, angle], [10.0, angle]],
        },
        ..OperatorParams::default()
    }
}

#[test]
fn hand_pulls_handle_to_intent_and_resisting_torque_deflects_it() {
    let mp = MasterParams::default();
    let op = scripted_hold(0.3);
    let mut m = SimMaster::new(&mp, &op, 1).unwrap();
    for _ in 0..5000 {
        m.write_torque(0.0, DT);
    }
    assert!(
        (m.truth().angle_rad - 0.3).abs() < 1e-4,
        "free hand: {}",
        m.truth().angle_rad
    );
    // A resisting torque (what force reflection does) moves the handle back
    // by tau / (K_hand Lm^2) and the hand pushes with -tau / Lm.
    let tau = -0.05;
    for _ in 0..5000 {
        m.write_torque(tau, DT);
    }
    let kc = op.hand_stiffness_n_per_m * mp.lever_arm_m * mp.lever_arm_m;
    let expected = 0.3 + tau / kc;
    let s = m.truth();
    assert!(
        (s.angle_rad - expected).abs() < 1e-3 * 0.3,
        "{} vs {expected}",
        s.angle_rad
    );
    assert!(
        (s.hand_force_n + tau / mp.lever_arm_m).abs() < 1e-3,
        "Fh {}",
        s.hand_force_n
    );
    let fh: Vec<f64> = (0..2000)
        .map(|k| {
            m.write_torque(tau, DT);
            m.read(k as f64 * DT).operator_force_n
        })
        .collect();
    let mean = fh.iter().sum::<f64>() / fh.len() as f64;
    assert!(
        (mean + tau / mp.lever_arm_m).abs() < 2e-3,
        "measured Fh {mean}"
    );
    assert!(
        (3e-3..=7e-3).contains(&std_dev(&fh)),
        "Fh noise {}",
        std_dev(&fh)
    );
}

#[test]
fn a_released_handle_feels_no_hand_at_all() {
    let mp = MasterParams::default();
    // Never held: the intent pulls nothing.
    let never = OperatorParams {
        hand_stiffness_n_per_m: 0.0,
        hand_damping_n_s_per_m: 0.0,
        ..scripted_hold(0.3)
    };
    let mut m = SimMaster::new(&mp, &never, 1).unwrap();
    for _ in 0..2000 {
        m.write_torque(0.0, DT);
        assert_eq!(m.truth().hand_force_n, 0.0);
    }
    assert_eq!(m.truth().angle_rad, 0.0);
    // Held, then let go at 0.1 s while the hand moves it at 1 rad/s: the
    // force is the hand's before and exactly 0 after; from then on the
    // handle coasts on its own damping (jm / bm = 15 ms), wherever the
    // intent goes.
    let op = OperatorParams {
        release_time_s: 0.1,
        task: TaskKind::Scripted,
        scripted: ScriptedParams {
            points: vec![[0.0, 0.0], [10.0, 10.0]],
        },
        ..OperatorParams::default()
    };
    let mut m = SimMaster::new(&mp, &op, 1).unwrap();
    for _ in 0..900 {
        m.write_torque(0.0, DT);
    }
    assert!(m.truth().hand_force_n.abs() > 1e-4, "held: {:?}", m.truth());
    while m.truth().hand_force_n != 0.0 {
        assert!(m.time_s() < 0.1 + 1.5 * DT, "still held at {}", m.time_s());
        m.write_torque(0.0, DT);
    }
    let at_release = m.truth();
    assert!(at_release.velocity_rad_s.abs() > 0.1, "{at_release:?}");
    for _ in 0..1000 {
        m.write_torque(0.0, DT);
        assert_eq!(m.truth().hand_force_n, 0.0);
    }
    let tc = mp.inertia_kg_m2 / mp.damping_n_m_s_per_rad;
    let coast = at_release.velocity_rad_s * tc * (1.0 - (-0.1 / tc).exp());
    let moved = m.truth().angle_rad - at_release.angle_rad;
    assert!(
        (moved - coast).abs() < 0.02 * coast.abs() + 1e-6,
        "moved {moved} rad, coasting {coast} rad"
    );
    assert!(OperatorParams {
        release_time_s: -1.0,
        ..OperatorParams::default()
    }
    .validate()
    .is_err());
}

/// A fake force reflection: the "cell" resists from 1.0 rad, up to
/// `peak_n` at 1.6 rad, then breaks. Returns the master after the task.
fn inject_against_fake_cell(op: OperatorParams, peak_n: f64) -> (SimMaster, Vec<MasterTruth>) {
    let mp = MasterParams::default();
    let mut m = SimMaster::new(&mp, &op, 5).unwrap();
    let mut broken = false;
    let mut log = Vec::new();
    for k in 0..150_000 {
        let r = m.read(k as f64 * DT);
        let a = r.angle_rad;
        if a > 1.6 {
            broken = true;
        }
        let f = if !broken && a > 1.0 {
            peak_n * (a - 1.0) / 0.6
        } else {
            0.0
        };
        m.reflected_force_hint(f);
        m.write_torque(-mp.lever_arm_m * f, DT);
        log.push(m.truth());
    }
    (m, log)
}

#[test]
fn injection_hand_feels_the_puncture_holds_and_retracts() {
    for felt in [FeltForce::Handle, FeltForce::Hint] {
        let op = OperatorParams {
            felt_force: felt,
            ..OperatorParams::default()
        };
        let (m, log) = inject_against_fake_cell(op.clone(), 1.2);
        let s = m.truth();
        assert_eq!(s.phase, InjectionPhase::Done, "{felt:?}");
        let tf = s.puncture_felt_s.expect("puncture felt");
        // The break happens when the handle passes 1.6 rad; the hand feels
        // it shortly after (force perception ~10 Hz).
        let t_break = log.iter().find(|t| t.angle_rad > 1.6).unwrap().t_s;
        assert!(
            tf > t_break && tf < t_break + 0.2,
            "{felt:?}: break {t_break}, felt {tf}"
        );
        // It kept pressing for the reaction time, then held.
        let k_hold = log
            .iter()
            .position(|t| matches!(t.phase, InjectionPhase::Hold { .. }))
            .unwrap();
        let t_hold = log[k_hold].t_s;
        assert!((t_hold - tf - op.injection.reaction_time_s).abs() < 2e-3);
        assert!(log[k_hold].intent.angle_rad < op.injection.max_angle_rad);
        assert!(s.angle_rad.abs() < 0.01, "back at start: {}", s.angle_rad);
    }
}

#[test]
fn reflected_force_changes_the_handle_trajectory() {
    let op = OperatorParams::default();
    let (_, free) = inject_against_fake_cell(op.clone(), 0.0);
    let (_, resisted) = inject_against_fake_cell(op.clone(), 1.2);
    // Without force the hand never feels a puncture and presses to the
    // maximum angle; with it, it stops soon after the break.
    let max_free = free.iter().map(|t| t.angle_rad).fold(0.0, f64::max);
    let max_res = resisted.iter().map(|t| t.angle_rad).fold(0.0, f64::max);
    assert!(max_free > op.injection.max_angle_rad - 0.05, "{max_free}");
    assert!(max_res < 1.8, "{max_res}");
    // While pressing against the cell, the handle lags the intent by about
    // F / K_hand in handle angle.
    let k = resisted.iter().position(|t| t.angle_rad > 1.5).unwrap();
    let lag = resisted[k].intent.angle_rad - resisted[k].angle_rad;
    let f = 1.2 * 0.5 / 0.6;
    let expected = f / op.hand_stiffness_n_per_m / 0.15;
    assert!(
        (lag - expected).abs() < 0.25 * expected,
        "lag {lag} vs {expected}"
    );
    assert!(free[k].intent.angle_rad - free[k].angle_rad < 0.2 * expected);
}

#[test]
fn free_motion_intent_stays_within_travel_and_starts_smoothly() {
    let mut op = Operator::new(
        &OperatorParams {
            task: TaskKind::FreeMotion,
            ..OperatorParams::default()
        },
        0.0,
    );
    let mut prev = op.intent();
    assert_eq!(prev.angle_rad, 0.0);
    assert_eq!(prev.velocity_rad_s, 0.0);
    for k in 0..300_000 {
        let i = op.step(
            OperatorInputs {
                t_s: k as f64 * DT,
                felt_force_n: 0.0,
            },
            DT,
        );
        assert!((0.0..=std::f64::consts::PI).contains(&i.angle_rad), "{i:?}");
        // Velocity is the derivative of the angle.
        let fd = (i.angle_rad - prev.angle_rad) / DT;
        assert!(
            (fd - 0.5 * (i.velocity_rad_s + prev.velocity_rad_s)).abs() < 1e-3 * (1.0 + fd.abs())
        );
        prev = i;
    }
}

#[test]
fn scripted_intent_interpolates_linearly() {
    let mut op = Operator::new(
        &OperatorParams {
            task: TaskKind::Scripted,
            scripted: ScriptedParams {
                points: vec![[0.0, 0.0], [1.0, 1.0], [3.0, 0.0]],
            },
            ..OperatorParams::default()
        },
        0.0,
    );
    let at = |op: &mut Operator, t: f64| {
        op.step(
            OperatorInputs {
                t_s: t - DT,
                felt_force_n: 0.0,
            },
            DT,
        )
    };
    let i = at(&mut op, 0.5);
    assert!((i.angle_rad - 0.5).abs() < 1e-12 && (i.velocity_rad_s - 1.0).abs() < 1e-12);
    let i = at(&mut op, 2.0);
    assert!((i.angle_rad - 0.5).abs() < 1e-12 && (i.velocity_rad_s + 0.5).abs() < 1e-12);
    let i = at(&mut op, 5.0);
    assert_eq!((i.angle_rad, i.velocity_rad_s), (0.0, 0.0));
    // Going back in time still works.
    let i = at(&mut op, 0.25);
    assert!((i.angle_rad - 0.25).abs() < 1e-12);
}

// ---------------------------------------------------------------- parameters

#[test]
fn set_changes_a_key_and_refuses_unknown_or_bad_ones() {
    let mut w = WorldParams::default();
    w.set("cell.puncture_force_n", "3.5e-3").unwrap();
    assert_eq!(w.cell.puncture_force_n, 3.5e-3);
    w.set("operator.task", "free_motion").unwrap();
    assert_eq!(w.operator.task, TaskKind::FreeMotion);
    w.set("stage.creep_gains", "[0.02]").unwrap_err();
    w.set("stage.position_delay_samples", "2").unwrap();
    assert_eq!(w.stage.position_delay_samples, 2);
    w.set("master.torque_limit_nm", "1").unwrap();
    assert_eq!(w.master.torque_limit_nm, 1.0);
    w.set("operator.scripted.points", "[[0, 0], [1, 0.5]]")
        .unwrap();
    assert_eq!(w.operator.scripted.points, vec![[0.0, 0.0], [1.0, 0.5]]);

    let before = w.clone();
    let err = w.set("cell.puncture_forse_n", "1").unwrap_err();
    assert_eq!(err, WorldError::UnknownKey("cell.puncture_forse_n".into()));
    assert!(err.to_string().contains("cell.puncture_forse_n"));
    let err = w.set("stage.mass_kg", "-1").unwrap_err();
    assert!(err.to_string().contains("stage.mass_kg"), "{err}");
    let err = w.set("stage.mass_kg", "heavy").unwrap_err();
    assert!(err.to_string().contains("stage.mass_kg"), "{err}");
    let err = w.set("cell.release_time_s", "nan").unwrap_err();
    assert!(err.to_string().contains("cell.release_time_s"), "{err}");
    assert!(w.set("stage", "1").is_err());
    assert!(w.set("seed.x", "1").is_err());
    assert_eq!(w, before, "failed sets leave the parameters unchanged");
}

#[test]
fn toml_round_trips_and_refuses_unknown_keys() {
    let w = WorldParams::default();
    let text = w.to_toml_string().unwrap();
    assert_eq!(WorldParams::from_toml_str(&text).unwrap(), w);
    let partial =
        WorldParams::from_toml_str("seed = 9\n[cell]\npuncture_force_n = 2e-3\n").unwrap();
    assert_eq!(partial.seed, 9);
    assert_eq!(partial.cell.puncture_force_n, 2e-3);
    assert_eq!(partial.stage, StageParams::default());
    let err = WorldParams::from_toml_str("[cell]\npunctur_force_n = 2e-3\n").unwrap_err();
    assert!(err.to_string().contains("punctur_force_n"), "{err}");
    let err =
        WorldParams::from_toml_str("[operator.scripted]\npoints = [[1, 0], [0, 1]]\n").unwrap_err();
    assert!(
        err.to_string().contains("operator.scripted.points"),
        "{err}"
    );
}

#[test]
fn defaults_are_off_nominal_by_15_to_25_percent() {
    let p = StageParams::default();
    let n = teleop_common::config::Config::preset("paper")
        .unwrap()
        .slave
        .plant;
    assert_eq!(n, teleop_world::stage::nominal_plant());
    for (truth, nominal) in [
        (p.mass_kg, n.mass),
        (p.damping_n_s_per_m, n.damping),
        (p.stiffness_n_per_m, n.stiffness),
    ] {
        let off = (truth / nominal - 1.0).abs();
        assert!((0.149..=0.251).contains(&off), "{truth} vs {nominal}");
    }
}

// ---------------------------------------------------------------- sweeps

#[test]
fn sweeps_start_at_zero_stay_in_range_and_differ() {
    let train = Sweep::training().samples(DT).unwrap();
    let held = Sweep::held_out().samples(DT).unwrap();
    for v in [&train, &held] {
        assert!(v[0].abs() < 1e-12);
        assert!(v.iter().all(|&x| (-1e-9..=10.0 + 1e-9).contains(&x)));
    }
    let n = train.len().min(held.len());
    let diff = (0..n).map(|k| (train[k] - held[k]).abs()).sum::<f64>() / n as f64;
    assert!(
        diff > 0.5,
        "held-out sweep should be a different history ({diff} V)"
    );
    // Bad shapes are refused, naming the field.
    let bad = Sweep::DecayingSine {
        center_v: 5.0,
        start_amplitude_v: 5.0,
        end_amplitude_v: 0.5,
        frequency_hz: 0.0,
        cycles: 3,
    };
    let err = bad.samples(DT).unwrap_err();
    assert!(err.to_string().contains("sweep.frequency_hz"), "{err}");
    assert!(Sweep::training().samples(0.0).is_err());
    // Training amplitude decays: the last cycle is small.
    let last: Vec<f64> = train[train.len() - 10_000..].to_vec();
    let span = last.iter().cloned().fold(f64::MIN, f64::max)
        - last.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span < 1.5, "last cycle span {span} V");
}

// ---------------------------------------------------------------- whole world

#[test]
fn crude_teleoperation_punctures_the_cell_and_the_hand_feels_it() {
    // No real controllers: the stage gets a feedforward voltage for the
    // scaled handle angle, the motor renders -kf Fe as measured. Enough to
    // check that the world's pieces fit: the needle reaches the cell, the
    // membrane breaks at its threshold, the hand feels the drop through the
    // handle, holds and retracts.
    let w = WorldParams::default();
    let (mut stage, mut master) = w.build().unwrap();
    let kp = 1e-4 / std::f64::consts::PI;
    let kf = 400.0;
    let volts_per_m = 1.0 / (w.stage.piezo_gain_m_per_v * w.stage.amplifier_gain);
    for k in 0..200_000 {
        let t = k as f64 * DT;
        let m = master.read(t);
        let s = stage.read(t);
        stage.write_voltage(kp * m.angle_rad * volts_per_m, DT);
        master.reflected_force_hint(kf * s.force_n);
        master.write_torque(-w.master.lever_arm_m * kf * s.force_n, DT);
    }
    let st = stage.truth();
    let mt = master.truth();
    assert!(st.punctured);
    let tp = st.cell.puncture_time_s.unwrap();
    let tf = mt.puncture_felt_s.expect("hand felt the puncture");
    assert!(tf > tp && tf < tp + 0.3, "puncture {tp} s, felt {tf} s");
    assert!(
        (st.cell.peak_force_n - w.cell.puncture_force_n).abs() < 0.05 * w.cell.puncture_force_n
    );
    assert_eq!(mt.phase, InjectionPhase::Done);
    // Open loop, hysteresis leaves the needle short of zero (remanence),
    // but it is out of the cell.
    assert!(
        st.position_m < 0.5 * w.cell.surface_position_m,
        "retracted: {} m",
        st.position_m
    );
    assert!(!st.cell.in_contact);
}

#[test]
fn random_ramps_reverse_inside_the_range_at_the_given_rate() {
    let s = Sweep::random_ramps(1.0, 9.0, 10.0, 30, 5).unwrap();
    assert_eq!(s, Sweep::random_ramps(1.0, 9.0, 10.0, 30, 5).unwrap());
    assert_ne!(s, Sweep::random_ramps(1.0, 9.0, 10.0, 30, 6).unwrap());
    let Sweep::Ramps { ref points_v, .. } = s else {
        panic!("ramps expected");
    };
    assert_eq!(points_v.len(), 30);
    assert!(points_v.iter().all(|p| (1.0..=9.0).contains(p)));
    // Alternately up and down: every point is a reversal.
    for (k, w) in points_v.windows(2).enumerate() {
        assert_eq!(w[1] < w[0], k % 2 == 0, "point {k}");
    }
    let v = s.samples(DT).unwrap();
    assert_eq!(v[0], 0.0);
    let steepest = v
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .fold(0.0, f64::max);
    assert!((steepest - 10.0 * DT).abs() < 1e-9, "{steepest}");
    assert!((v[v.len() - 1] - points_v[29]).abs() < 1e-9);
    assert!(Sweep::random_ramps(5.0, 5.0, 10.0, 3, 1).is_err());
    assert!(Sweep::random_ramps(0.0, 10.0, 0.0, 3, 1).is_err());
}
