//! The as-built two-port (teleop_common::stability::as_built) against the
//! loops' own code run in the time domain: the sites step, the plants are
//! integrated finely between samples, and what comes out at the ports is
//! compared with H(j omega). Then its verdicts against what the loops do
//! with a released handle and a free stage.

use nalgebra::Complex;
use std::f64::consts::PI;
use teleop_common::config::Config;
use teleop_common::control::smcpe::{SlaveInputs, SlaveParams, Smcpe};
use teleop_common::device::MasterSensors;
use teleop_common::hysteresis::LinearCompensator;
use teleop_common::site::master::{MasterSite, MasterSiteParams};
use teleop_common::stability::as_built::{AsBuiltFailure, AsBuiltTwoPort};

fn preset(name: &str) -> Config {
    Config::preset(name).unwrap()
}

/// `loopback` with the loops it had before the as-built check: inertia and
/// mass reduction (j̄m 2e-5 < jm, m̄s 0.8 < ms), a 200 Hz velocity filter.
fn old_loopback() -> Config {
    preset("loopback")
        .with_overrides(&[
            "master.desired.inertia=2e-5".into(),
            "master.velocity_cutoff_hz=200".into(),
            "slave.desired.mass=0.8".into(),
            "slave.desired.damping=250".into(),
            "smcpe.phi=0.05".into(),
            "scaling.force=100".into(),
        ])
        .unwrap()
}

/// Fourier coefficient X of x(t) = Re(X e^{jwt}) from a piecewise-constant
/// signal held over [t_k, t_k + dt).
fn held_phasor(values: &[f64], t0: f64, dt: f64, w: f64) -> Complex<f64> {
    let span = values.len() as f64 * dt;
    let mut acc = Complex::new(0.0, 0.0);
    for (k, v) in values.iter().enumerate() {
        let (a, b) = (t0 + k as f64 * dt, t0 + (k + 1) as f64 * dt);
        acc += (Complex::from_polar(1.0, -w * a) - Complex::from_polar(1.0, -w * b))
            / Complex::new(0.0, w)
            * *v;
    }
    acc * (2.0 / span)
}

/// The handle angle imposed as theta = A cos(w t): the load cell reads
/// Fh = (jm theta'' + bm theta' + km theta - u) / Lm just before each
/// sample (last sample's torque), the site steps, its torque is held.
/// Returns h11 = Fh / (Lm j w Theta) from the continuous Fh.
fn measured_h11(params: MasterSiteParams, w: f64) -> Complex<f64> {
    let c = params.controller;
    let (jm, bm, km, lm) = (
        c.plant_inertia_kg_m2,
        c.plant_damping_n_m_s_per_rad,
        c.plant_stiffness_n_m_per_rad,
        c.lever_arm_m,
    );
    let dt = 1.0 / c.sample_rate_hz;
    let a = 1e-6;
    let mut site = MasterSite::new(params).unwrap();
    let period_samples = (2.0 * PI / (w * dt)).round() as usize;
    let settle = (0.5 / dt) as usize;
    let n = settle + 20 * period_samples;
    let mut u_prev = 0.0;
    let mut held = Vec::new();
    for k in 0..n {
        let t = k as f64 * dt;
        let th = a * (w * t).cos();
        let dth = -a * w * (w * t).sin();
        let ddth = -a * w * w * (w * t).cos();
        let fh = (jm * ddth + bm * dth + km * th - u_prev) / lm;
        let out = site.step(
            &MasterSensors {
                angle_rad: th,
                operator_force_n: fh,
            },
            Some(0.0),
            dt,
        );
        assert!(!out.saturated && !out.refused);
        if k >= settle {
            held.push(out.torque_nm);
        }
        u_prev = out.torque_nm;
    }
    let t0 = settle as f64 * dt;
    let s = Complex::new(0.0, w);
    let zm = s * s * jm + s * bm + km;
    // Fh = (zm theta - u) / Lm; theta's phasor is A e^{j0}.
    let fh = (zm * a - held_phasor(&held, t0, dt, w)) / lm;
    fh / (s * lm * a)
}

#[test]
fn the_masters_h11_is_what_the_site_does_with_the_handle_imposed() {
    for name in ["loopback", "paper"] {
        let cfg = preset(name);
        let built = AsBuiltTwoPort::new(cfg.master_site_params(), cfg.slave_params()).unwrap();
        let fs = cfg.master.rate_hz;
        // Whole numbers of samples per period: the window holds whole periods.
        for samples_per_period in [2000.0, 200.0, 20.0, 5.0, 3.0] {
            let w = 2.0 * PI * fs / samples_per_period;
            let got = measured_h11(cfg.master_site_params(), w);
            let want = built.hybrid(w).h11;
            assert!(
                (got - want).norm() < 1e-7 * want.norm(),
                "{name} at {:.0} Hz: time domain {got}, model {want}",
                w / (2.0 * PI)
            );
        }
    }
}

/// One RK4 step of x'' = accel(t, x, x') over `h` from (x, v) at `t`.
fn rk4(t: f64, x: f64, v: f64, h: f64, accel: impl Fn(f64, f64, f64) -> f64) -> (f64, f64) {
    let f = |t: f64, x: f64, v: f64| (v, accel(t, x, v));
    let (k1x, k1v) = f(t, x, v);
    let (k2x, k2v) = f(t + 0.5 * h, x + 0.5 * h * k1x, v + 0.5 * h * k1v);
    let (k3x, k3v) = f(t + 0.5 * h, x + 0.5 * h * k2x, v + 0.5 * h * k2v);
    let (k4x, k4v) = f(t + h, x + h * k3x, v + h * k3v);
    (
        x + h / 6.0 * (k1x + 2.0 * k2x + 2.0 * k3x + k4x),
        v + h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v),
    )
}

/// The SMCPE on its identified stage: the stage integrated by RK4 with 100
/// substeps per sample under the held force and a continuous cell force
/// `fe(t)`; the reference fed as `received(t)`. Returns the continuous xs's
/// phasor at `w` over whole periods after settling.
fn measured_stage_position(
    p: SlaveParams,
    w: f64,
    received: impl Fn(f64) -> [f64; 3],
    fe: impl Fn(f64) -> f64,
) -> Complex<f64> {
    let (ms, bs, ks) = (
        p.plant_mass_kg,
        p.plant_damping_n_s_per_m,
        p.plant_stiffness_n_per_m,
    );
    let dt = 1.0 / p.sample_rate_hz;
    // Gain 1 m/V: v = uF / ks, and the stage gets ks v = uF.
    let mut c = Smcpe::new(p, LinearCompensator { gain_m_per_v: 1.0 }).unwrap();
    let period_samples = (2.0 * PI / (w * dt)).round() as usize;
    let settle = (1.0 / dt) as usize;
    let n = settle + 10 * period_samples;
    let sub = 100;
    let h = dt / sub as f64;
    let (mut x, mut v) = (0.0f64, 0.0f64);
    let mut acc = Complex::new(0.0, 0.0);
    for k in 0..n {
        let t = k as f64 * dt;
        let r = received(t);
        let out = c
            .step(
                &SlaveInputs {
                    xs_m: x,
                    fe_n: fe(t),
                    theta_rad: r[0],
                    theta_dot_rad_s: r[1],
                    theta_ddot_rad_s2: r[2],
                },
                dt,
            )
            .unwrap();
        assert!(!out.saturated, "clipped at t = {t}");
        let force = ks * out.voltage_v;
        for j in 0..sub {
            let ts = t + j as f64 * h;
            let x_before = x;
            (x, v) = rk4(ts, x, v, h, |tt, x, v| {
                (force - fe(tt) - bs * v - ks * x) / ms
            });
            if k >= settle {
                // Trapezoid rule for the integral of x e^{-jwt}.
                let e = |tt: f64| Complex::from_polar(1.0, -w * tt);
                acc += (e(ts) * x_before + e(ts + h) * x) * (0.5 * h);
            }
        }
    }
    acc * (2.0 / ((n - settle) as f64 * dt))
}

#[test]
fn the_slaves_response_is_what_the_smcpe_does_on_its_stage() {
    let cfg = preset("loopback");
    let p = cfg.slave_params();
    let c = Smcpe::new(p, LinearCompensator { gain_m_per_v: 1.0 }).unwrap();
    let lin = c.linearised();
    let zero = Complex::new(0.0, 0.0);
    for samples_per_period in [1000.0, 100.0, 20.0, 6.0] {
        let w = 2.0 * PI * p.sample_rate_hz / samples_per_period;
        // A cell force F cos(w t) with the reference at rest: h22.
        let f = 1e-4;
        let got = measured_stage_position(p, w, |_| [0.0; 3], |t| f * (w * t).cos());
        let want = lin.stage_position(w, [zero; 3], Complex::new(f, 0.0));
        assert!(
            (got - want).norm() < 5e-5 * want.norm(),
            "cell force at {:.0} Hz: time domain {got}, model {want}",
            w / (2.0 * PI)
        );
        // A reference theta = A cos(w t) with its exact derivatives: h21.
        let a = 1e-3 / (1.0 + w / 100.0);
        let got = measured_stage_position(
            p,
            w,
            |t| {
                [
                    a * (w * t).cos(),
                    -a * w * (w * t).sin(),
                    -a * w * w * (w * t).cos(),
                ]
            },
            |_| 0.0,
        );
        let th = Complex::new(a, 0.0);
        let s = Complex::new(0.0, w);
        let want = lin.stage_position(w, [th, s * th, s * s * th], zero);
        assert!(
            (got - want).norm() < 5e-5 * want.norm(),
            "reference at {:.0} Hz: time domain {got}, model {want}",
            w / (2.0 * PI)
        );
    }
}

/// Energy-like size of the handle's motion, jm theta'^2 / 2 + km theta^2 / 2
/// [J], over a released handle's free response to a flick: the site's torque
/// held, no hand, the motor integrated by RK4.
fn released_handle_growth(params: MasterSiteParams) -> f64 {
    let c = params.controller;
    let (jm, bm, km) = (
        c.plant_inertia_kg_m2,
        c.plant_damping_n_m_s_per_rad,
        c.plant_stiffness_n_m_per_rad,
    );
    let dt = 1.0 / c.sample_rate_hz;
    let mut site = MasterSite::new(params).unwrap();
    let (mut th, mut dth) = (0.0f64, 1e-3f64);
    let energy = |th: f64, dth: f64| 0.5 * jm * dth * dth + 0.5 * (km + 1e-9) * th * th;
    let e0 = energy(th, dth);
    let mut peak_late: f64 = 0.0;
    let n = (0.4 / dt) as usize;
    for k in 0..n {
        let out = site.step(
            &MasterSensors {
                angle_rad: th,
                operator_force_n: 0.0,
            },
            Some(0.0),
            dt,
        );
        let u = out.torque_nm;
        let sub = 20;
        let h = dt / sub as f64;
        for _ in 0..sub {
            (th, dth) = rk4(0.0, th, dth, h, |_, th, dth| (u - bm * dth - km * th) / jm);
        }
        if k > n / 2 {
            peak_late = peak_late.max(energy(0.0, dth));
        }
    }
    peak_late / e0
}

#[test]
fn a_released_handle_does_what_the_as_built_check_says() {
    // The presets: Re h11 >= 0, and a flicked, released handle comes to rest.
    for name in ["loopback", "wan"] {
        let cfg = preset(name);
        let built = AsBuiltTwoPort::new(cfg.master_site_params(), cfg.slave_params()).unwrap();
        let c = built.check(0.0).unwrap();
        assert!(c.re_h11_min_ns_per_m >= 0.0, "{name}: {c:?}");
        let g = released_handle_growth(cfg.master_site_params());
        assert!(
            g < 1e-6,
            "{name}: the released handle's energy went to {g} of the flick"
        );
    }
    // The old loops: Re h11 < 0, and the released handle's motion grows
    // (until the torque limit, 1 N m, which it does not reach here).
    let cfg = old_loopback();
    let built = AsBuiltTwoPort::new(cfg.master_site_params(), cfg.slave_params()).unwrap();
    let c = built.check(0.0).unwrap();
    assert!(c.re_h11_min_ns_per_m < 0.0, "{c:?}");
    let g = released_handle_growth(cfg.master_site_params());
    assert!(g > 1e3, "the old loops' released handle only went to {g}");
}

/// Largest |xs| in the second half of a free stage's 3 s response to a
/// 10 nm offset, relative to the offset: the SMCPE on its identified stage.
fn free_stage_growth(p: SlaveParams) -> f64 {
    let (ms, bs, ks) = (
        p.plant_mass_kg,
        p.plant_damping_n_s_per_m,
        p.plant_stiffness_n_per_m,
    );
    let dt = 1.0 / p.sample_rate_hz;
    let mut c = Smcpe::new(p, LinearCompensator { gain_m_per_v: 1.0 }).unwrap();
    let x0 = 1e-8;
    let (mut x, mut v) = (x0, 0.0f64);
    // 3 s: the paper's unstable pair grows slowly (x2.2 every 0.2 s).
    let n = (3.0 / dt) as usize;
    let mut late: f64 = 0.0;
    for k in 0..n {
        let out = c
            .step(
                &SlaveInputs {
                    xs_m: x,
                    ..Default::default()
                },
                dt,
            )
            .unwrap();
        let force = ks * out.voltage_v;
        let sub = 20;
        let h = dt / sub as f64;
        for _ in 0..sub {
            (x, v) = rk4(0.0, x, v, h, |_, x, v| (force - bs * v - ks * x) / ms);
        }
        if k > n / 2 {
            late = late.max(x.abs());
        }
    }
    late / x0
}

#[test]
fn a_free_stage_does_what_the_pole_count_says() {
    // The presets: no closed-loop pole outside the unit circle; an offset
    // stage settles.
    for name in ["loopback", "wan"] {
        let cfg = preset(name);
        let built = AsBuiltTwoPort::new(cfg.master_site_params(), cfg.slave_params()).unwrap();
        assert_eq!(built.slave_unstable_poles(), 0, "{name}");
        let g = free_stage_growth(cfg.slave_params());
        assert!(g < 0.5, "{name}: the free stage kept {g} of its offset");
    }
    // The paper's SMCPE gains: two poles outside, and the stage's motion grows.
    let cfg = preset("paper");
    let built = AsBuiltTwoPort::new(cfg.master_site_params(), cfg.slave_params()).unwrap();
    assert_eq!(built.slave_unstable_poles(), 2);
    assert_eq!(
        built.check(0.0).unwrap().failed,
        Some(AsBuiltFailure::SlaveLoopUnstable)
    );
    let g = free_stage_growth(cfg.slave_params());
    assert!(
        g > 10.0,
        "the paper's free stage only went to {g} of its offset"
    );
}
