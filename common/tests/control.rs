//! Closed-loop tests of the controllers (DESIGN §2, §4) against simulated
//! plants: the plant here is the controller's own model, integrated finely
//! (RK4, 20 substeps per 100 us sample, voltage held over the sample), so
//! every departure from the desired behaviour is the controller's doing.

use std::f64::consts::PI;

use teleop_common::config::Config;
use teleop_common::control::filter::{FilterSpec, StateVariableFilter};
use teleop_common::control::master::*;
use teleop_common::control::smcpe::*;
use teleop_common::control::ControlError;
use teleop_common::hysteresis::{Compensator, LinearCompensator};

const FS: f64 = 10_000.0;
const DT: f64 = 1.0 / FS;
/// 10 um/V: the amplifier's -2..12 V input gives -20..120 um.
const GAIN_M_PER_V: f64 = 1e-5;

/// One RK4 step of m y'' + b y' + k y = force, `force` held over `h`.
fn rk4_msd(m: f64, b: f64, k: f64, force: f64, y: &mut f64, dy: &mut f64, h: f64) {
    let acc = |y: f64, v: f64| (force - b * v - k * y) / m;
    let (y0, v0) = (*y, *dy);
    let (k1y, k1v) = (v0, acc(y0, v0));
    let (k2y, k2v) = (
        v0 + 0.5 * h * k1v,
        acc(y0 + 0.5 * h * k1y, v0 + 0.5 * h * k1v),
    );
    let (k3y, k3v) = (
        v0 + 0.5 * h * k2v,
        acc(y0 + 0.5 * h * k2y, v0 + 0.5 * h * k2v),
    );
    let (k4y, k4v) = (v0 + h * k3v, acc(y0 + h * k3y, v0 + h * k3v));
    *y += h / 6.0 * (k1y + 2.0 * k2y + 2.0 * k3y + k4y);
    *dy += h / 6.0 * (k1v + 2.0 * k2v + 2.0 * k3v + k4v);
}

/// Hold `force` for one sample.
fn advance_msd(m: f64, b: f64, k: f64, force: f64, y: &mut f64, dy: &mut f64) {
    let n = 20;
    for _ in 0..n {
        rk4_msd(m, b, k, force, y, dy, DT / n as f64);
    }
}

/// The slave plant of DESIGN §3: ms x'' + bs x' + ks x = ks Hx(v) + P - Fe.
struct Stage {
    p: SlaveParams,
    hx: fn(f64) -> f64,
    x: f64,
    v: f64,
}

impl Stage {
    fn new(p: &SlaveParams, hx: fn(f64) -> f64, x0: f64) -> Stage {
        Stage {
            p: *p,
            hx,
            x: x0,
            v: 0.0,
        }
    }
    fn advance(&mut self, volt: f64, pert_n: f64, fe_n: f64) {
        let p = &self.p;
        let force = p.plant_stiffness_n_per_m * (self.hx)(volt) + pert_n - fe_n;
        advance_msd(
            p.plant_mass_kg,
            p.plant_damping_n_s_per_m,
            p.plant_stiffness_n_per_m,
            force,
            &mut self.x,
            &mut self.v,
        );
    }
}

fn linear_hx(v: f64) -> f64 {
    GAIN_M_PER_V * v
}

/// A test-only static nonlinearity, x = g (v + c v^2), monotone on -2..12 V,
/// and its exact inverse: the controller must not care what Hx is.
const QUAD_C: f64 = 0.02;
fn quad_hx(v: f64) -> f64 {
    GAIN_M_PER_V * (v + QUAD_C * v * v)
}
struct QuadCompensator;
impl Compensator for QuadCompensator {
    fn invert(&mut self, target_m: f64) -> f64 {
        let r = target_m / GAIN_M_PER_V;
        (-1.0 + (1.0 + 4.0 * QUAD_C * r).max(0.0).sqrt()) / (2.0 * QUAD_C)
    }
    fn applied(&mut self, _voltage_v: f64) {}
}

/// Counts what the controller tells the compensator about saturation.
struct Recording {
    inner: LinearCompensator,
    applied_calls: usize,
    last_applied_v: f64,
}
impl Compensator for Recording {
    fn invert(&mut self, target_m: f64) -> f64 {
        self.inner.invert(target_m)
    }
    fn applied(&mut self, voltage_v: f64) {
        self.applied_calls += 1;
        self.last_applied_v = voltage_v;
    }
}

fn linear() -> LinearCompensator {
    LinearCompensator {
        gain_m_per_v: GAIN_M_PER_V,
    }
}

/// The `paper` preset's master: Table 1, the paper's gains, kf = 400, no
/// force filter, 1 N m limit, 10 kHz.
fn paper_master() -> MasterParams {
    Config::preset("paper").unwrap().master_params()
}

/// The `paper` preset's slave (Table 1, the paper's gains, kp = 1e-4/pi, no
/// reference filter, 1 kHz estimator, 10 kHz) without a slew limit, with a
/// desired damping the sampled loop can realise.
///
/// Beware the paper's b̄s = 5 N s/m: the desired impedance is then a 56 Hz
/// mode with damping ratio 0.009, and the estimator's lag, through the
/// finite sliding gain, shifts the realised damping by about -7 N s/m at
/// 1 kHz (-18 at 300 Hz): with an exact linear plant that mode grows (pole
/// +1.1 +- 353j rad/s at 1 kHz). b̄s = 100 N s/m is realised to within 4 %
/// of the desired force-step response, 283 (damping ratio 0.5) to within 2 %.
fn slave_params(desired_damping: f64) -> SlaveParams {
    SlaveParams {
        desired_damping_n_s_per_m: desired_damping,
        slew_v_per_s: f64::INFINITY,
        ..Config::preset("paper").unwrap().slave_params()
    }
}

/// Handle angle, rate and acceleration for a stage reference (x, x', x'').
fn handle(p: &SlaveParams, x: f64, dx: f64, ddx: f64) -> (f64, f64, f64) {
    let kp = p.position_scale_m_per_rad;
    (x / kp, dx / kp, ddx / kp)
}

fn inputs(xs_m: f64, fe_n: f64, th: (f64, f64, f64)) -> SlaveInputs {
    SlaveInputs {
        xs_m,
        fe_n,
        theta_rad: th.0,
        theta_dot_rad_s: th.1,
        theta_ddot_rad_s2: th.2,
    }
}

/// Engage at rest at `x0` holding it, reference there too.
fn engaged<C: Compensator>(p: &SlaveParams, comp: C, x0: f64, v0: f64) -> Smcpe<C> {
    let mut c = Smcpe::new(*p, comp).unwrap();
    c.reset(&inputs(x0, 0.0, handle(p, x0, 0.0, 0.0)), v0);
    c
}

/// A known external force on the needle with xr fixed: the error must be the
/// desired impedance's response, m̄s e'' + b̄s e' + k̄s e = -Fe (DESIGN §4).
#[test]
fn slave_realises_the_desired_impedance_against_a_known_force() {
    // (b̄s, tolerance on |e - e_desired| as a fraction of the peak |e_desired|,
    // tolerance on the overshoot as a fraction of the steady deflection)
    for (bd, tol, os_tol) in [(283.0, 0.02, 0.02), (100.0, 0.04, 0.05)] {
        let p = slave_params(bd);
        let x0 = 40e-6;
        let mut c = engaged(&p, linear(), x0, x0 / GAIN_M_PER_V);
        let mut st = Stage::new(&p, linear_hx, x0);
        let th = handle(&p, x0, 0.0, 0.0);
        let fe_step = 0.01; // 10 mN: e settles at -100 nm
        let (mut e_d, mut de_d) = (0.0, 0.0);
        let (mut worst, mut peak, mut overshoot) = (0.0f64, 0.0f64, 0.0f64);
        let mut max_pest = 0.0f64;
        let mut last = SlaveOutputs::default();
        for k in 0..20_000 {
            let fe = if k >= 100 { fe_step } else { 0.0 };
            let out = c.step(&inputs(st.x, fe, th), DT).unwrap();
            assert!(!out.saturated);
            max_pest = max_pest.max(out.pest_n.abs());
            worst = worst.max((out.error_m - e_d).abs());
            peak = peak.max(e_d.abs());
            overshoot = overshoot.max(-out.error_m);
            st.advance(out.voltage_v, 0.0, fe);
            let (md, kd) = (p.desired_mass_kg, p.desired_stiffness_n_per_m);
            advance_msd(md, bd, kd, -fe, &mut e_d, &mut de_d);
            last = out;
        }
        // The model is exact and P = 0: Pest stays near zero through the
        // force step only because Fe enters it through the same filter as xs.
        assert!(
            max_pest < 0.2 * fe_step,
            "b̄s {bd}: |Pest| reached {max_pest}"
        );
        let e_ss = -fe_step / p.desired_stiffness_n_per_m;
        assert!(
            (last.error_m - e_ss).abs() < 1e-3 * e_ss.abs(),
            "b̄s {bd}: steady e {} want {e_ss}",
            last.error_m
        );
        assert!(
            worst < tol * peak,
            "b̄s {bd}: worst deviation {worst:e} of peak {peak:e}"
        );
        // The desired response overshoots (under-damped): the realised one
        // must too, by about as much.
        let zeta = bd / (2.0 * (p.desired_mass_kg * p.desired_stiffness_n_per_m).sqrt());
        let want_os = (-PI * zeta / (1.0 - zeta * zeta).sqrt()).exp();
        let got_os = overshoot / e_ss.abs() - 1.0;
        assert!(
            (got_os - want_os).abs() < os_tol,
            "b̄s {bd}: overshoot {got_os} want {want_os}"
        );
    }
}

fn tracking_rms_and_max<C: Compensator>(comp: C, hx: fn(f64) -> f64, noise_m: f64) -> (f64, f64) {
    let p = slave_params(283.0);
    // 20 um amplitude, 2 Hz, about 50 um.
    let (x_mid, amp, w) = (50e-6, 20e-6, 2.0 * PI * 2.0);
    let r = |t: f64| {
        let (sn, cs) = (w * t).sin_cos();
        handle(&p, x_mid + amp * sn, amp * w * cs, -amp * w * w * sn)
    };
    let mut c = Smcpe::new(p, comp).unwrap();
    let mut st = Stage::new(&p, hx, x_mid);
    st.v = amp * w;
    c.reset(&inputs(st.x, 0.0, r(0.0)), 0.0);
    let mut seed = 0x5eed_u64;
    let (mut sum2, mut n, mut worst) = (0.0, 0.0, 0.0f64);
    for k in 0..20_000 {
        let t = k as f64 * DT;
        seed = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        let uniform = (seed >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
        let out = c
            .step(
                &inputs(st.x + noise_m * 12f64.sqrt() * uniform, 0.0, r(t)),
                DT,
            )
            .unwrap();
        assert!(!out.saturated);
        if k >= 2_000 {
            let err = st.x - out.reference_m;
            sum2 += err * err;
            n += 1.0;
            worst = worst.max(err.abs());
        }
        st.advance(out.voltage_v, 0.0, 0.0);
    }
    ((sum2 / n).sqrt(), worst)
}

/// With an exact model the slave tracks a smooth 20 um reference to well
/// under a nanometre, whatever the (known) hysteresis map.
#[test]
fn free_motion_tracking_is_nanometre_level_with_an_exact_model() {
    let (rms, worst) = tracking_rms_and_max(linear(), linear_hx, 0.0);
    assert!(
        rms < 1e-9 && worst < 2e-9,
        "linear: rms {rms:e} max {worst:e}"
    );
    let (rms, worst) = tracking_rms_and_max(QuadCompensator, quad_hx, 0.0);
    assert!(
        rms < 1e-9 && worst < 2e-9,
        "quadratic Hx: rms {rms:e} max {worst:e}"
    );
    // 1 nm RMS of sensor noise: still about a nanometre.
    let (rms, _) = tracking_rms_and_max(linear(), linear_hx, 1e-9);
    assert!(rms < 2e-9, "noisy: rms {rms:e}");
}

/// Run a stage at rest at 50 um under perturbation `pert(t)`; returns, per
/// sample, (P that acted over the last sample, Pest, S).
fn run_with_perturbation(
    p: &SlaveParams,
    pert: impl Fn(f64) -> f64,
    n: usize,
) -> Vec<(f64, f64, f64)> {
    let x0 = 50e-6;
    let mut c = engaged(p, linear(), x0, x0 / GAIN_M_PER_V);
    let mut st = Stage::new(p, linear_hx, x0);
    let th = handle(p, x0, 0.0, 0.0);
    let mut prev_p = 0.0;
    let mut log = Vec::with_capacity(n);
    for k in 0..n {
        let out = c.step(&inputs(st.x, 0.0, th), DT).unwrap();
        assert!(!out.saturated);
        log.push((prev_p, out.pest_n, out.s_m_per_s));
        let pk = pert(k as f64 * DT);
        st.advance(out.voltage_v, pk, 0.0);
        prev_p = pk;
    }
    log
}

/// eqs. 22-28 with the boundary layer: a perturbation step of 4 gamma
/// throws S out of the layer until Pest has caught up; from then on
/// (|P - Pest| < gamma) |S| falls monotonically, on average at least at the
/// Lyapunov rate (gamma - |P - Pest|)/ms, reaches |S| <= phi and stays
/// inside. Checked at the step's onset and at its end.
#[test]
fn sliding_variable_reaches_the_boundary_layer_while_the_perturbation_is_within_gamma() {
    // Same linear gain gamma/phi = 5000 N s/m as the paper, a layer thin
    // enough for a stage-sized excursion to leave it.
    let p = SlaveParams {
        gamma_n: 2.5,
        phi_m_per_s: 5e-4,
        ..slave_params(283.0)
    };
    let (gamma, phi, ms) = (p.gamma_n, p.phi_m_per_s, p.plant_mass_kg);
    let (t_on, t_off) = (0.05, 0.052);
    let pert = |t: f64| {
        if t < t_on {
            0.0
        } else if t < t_off {
            10.0
        } else {
            1.0 * (2.0 * PI * 10.0 * (t - t_off)).sin()
        }
    };
    let log = run_with_perturbation(&p, pert, 1_500);
    let k_on = (t_on * FS).round() as usize + 1;
    let k_off = (t_off * FS).round() as usize + 1;
    for (k_event, k_end) in [(k_on, k_off), (k_off, log.len())] {
        let w = &log[k_event..k_end];
        // Pest catches up with the step within the estimator's lag.
        let k0 = (0..w.len())
            .find(|&k| {
                w[k..]
                    .iter()
                    .all(|&(pk, pe, _)| (pk - pe).abs() < gamma / 2.0)
            })
            .unwrap();
        assert!(k0 <= 8, "Pest took {k0} samples");
        let max_dp = w[k0..]
            .iter()
            .map(|&(pk, pe, _)| (pk - pe).abs())
            .fold(0.0, f64::max);
        // S was thrown out of the layer and peaks just after k0.
        let k_peak = (0..w.len())
            .max_by(|&a, &b| w[a].2.abs().total_cmp(&w[b].2.abs()))
            .unwrap();
        let s_peak = w[k_peak].2.abs();
        assert!(s_peak > 1.5 * phi, "S stayed inside: {s_peak:e}");
        assert!(k_peak <= k0 + 3, "peak at {k_peak}, Pest caught up at {k0}");
        let k_in = (k_peak..w.len())
            .find(|&k| w[k].2.abs() <= phi)
            .expect("never reached the layer");
        for k in k_peak + 1..k_in {
            assert!(
                w[k].2.abs() < w[k - 1].2.abs(),
                "k {k}: |S| rose outside the layer"
            );
        }
        let rate = (s_peak - phi) / ((k_in - k_peak) as f64 * DT);
        let lyapunov = (gamma - max_dp) / ms;
        assert!(
            rate > lyapunov,
            "reaching at {rate} m/s^2, bound {lyapunov}"
        );
        assert!(
            w[k_in..].iter().all(|&(_, _, s)| s.abs() <= phi),
            "S left the layer again"
        );
    }
}

/// Inside the layer ms S' = (P - Pest) - (gamma/phi + lambda) S: a bounded
/// mismatch keeps |S| <= phi |P - Pest|max / gamma (within a factor 2 for
/// the estimator's lag), well inside the layer.
#[test]
fn boundary_layer_bounds_s_for_a_bounded_perturbation() {
    let p = slave_params(283.0);
    let pert = |t: f64| {
        if t < 0.01 {
            0.0
        } else {
            2.0 + 5.0 * (2.0 * PI * 30.0 * t).sin()
        }
    };
    let log = run_with_perturbation(&p, pert, 5_000);
    let tail = &log[200..];
    let max_dp = tail
        .iter()
        .map(|&(pk, pe, _)| (pk - pe).abs())
        .fold(0.0, f64::max);
    let max_s = tail.iter().map(|&(_, _, s)| s.abs()).fold(0.0, f64::max);
    assert!(max_dp < p.gamma_n / 10.0, "|P - Pest| {max_dp}");
    let bound = p.phi_m_per_s * max_dp / p.gamma_n;
    assert!(max_s <= 2.0 * bound, "max |S| {max_s:e} bound {bound:e}");
    assert!(max_s > 0.0);
}

/// A reference beyond the amplifier's range: the command saturates, S and
/// Pest stay bounded while it does (no wind-up), the compensator is told the
/// applied voltage, and the stage comes back without overshoot.
#[test]
fn saturation_does_not_wind_up_and_recovers() {
    let p = slave_params(283.0);
    let x0 = 50e-6;
    let comp = Recording {
        inner: linear(),
        applied_calls: 0,
        last_applied_v: f64::NAN,
    };
    let mut c = engaged(&p, comp, x0, x0 / GAIN_M_PER_V);
    let mut st = Stage::new(&p, linear_hx, x0);
    // Smooth 50 -> 150 um over 0.1..0.3 s (the stage stops at 120 um = 12 V),
    // hold, back to 50 um over 0.6..0.8 s.
    let blend = |t: f64, t0: f64, t1: f64| {
        let d = t1 - t0;
        if t <= t0 {
            (0.0, 0.0, 0.0)
        } else if t >= t1 {
            (1.0, 0.0, 0.0)
        } else {
            let u = PI * (t - t0) / d;
            (
                0.5 - 0.5 * u.cos(),
                0.5 * PI / d * u.sin(),
                0.5 * (PI / d).powi(2) * u.cos(),
            )
        }
    };
    let prof = |t: f64| {
        let (a, da, dda) = blend(t, 0.1, 0.3);
        let (b, db, ddb) = blend(t, 0.6, 0.8);
        handle(
            &p,
            x0 + 100e-6 * (a - b),
            100e-6 * (da - db),
            100e-6 * (dda - ddb),
        )
    };
    let (mut n_sat, mut s_at_350, mut s_at_600) = (0, 0.0, 0.0);
    let (mut max_s, mut max_pest) = (0.0f64, 0.0f64);
    let mut last_v = f64::NAN;
    for k in 0..12_000 {
        let t = k as f64 * DT;
        let out = c.step(&inputs(st.x, 0.0, prof(t)), DT).unwrap();
        if out.saturated {
            n_sat += 1;
            assert_eq!(out.voltage_v, p.v_max_v);
            max_s = max_s.max(out.s_m_per_s.abs());
            max_pest = max_pest.max(out.pest_n.abs());
        }
        if (0.35..0.6).contains(&t) {
            assert!(out.saturated, "t {t}: reference 150 um should saturate");
        }
        if k == 3_500 {
            s_at_350 = out.s_m_per_s;
        }
        if k == 5_999 {
            s_at_600 = out.s_m_per_s;
        }
        if t > 0.7 {
            assert!(!out.saturated, "t {t}: still saturated after the return");
            // No overshoot below the 50 um target on the way back.
            assert!(st.x > x0 - 100e-9, "t {t}: x {} overshoots", st.x);
        }
        if t > 0.85 {
            assert!(
                (st.x - out.reference_m).abs() < 10e-9,
                "t {t}: not recovered"
            );
        }
        last_v = out.voltage_v;
        st.advance(out.voltage_v, 0.0, 0.0);
    }
    assert!(n_sat > 3_500, "saturated only {n_sat} samples");
    // Held at 12 V for 0.25 s, S did not move: nothing integrates.
    assert!(
        (s_at_600 - s_at_350).abs() < 1e-9,
        "S wound from {s_at_350} to {s_at_600}"
    );
    assert!(max_s < 0.02, "|S| {max_s}");
    assert!(max_pest < 0.1, "|Pest| {max_pest}");
    // The compensator hears every applied voltage, saturated or not.
    assert_eq!(c.compensator().applied_calls, 12_000);
    assert_eq!(c.compensator().last_applied_v, last_v);
}

#[test]
fn slew_limit_bounds_every_voltage_step() {
    let p = SlaveParams {
        slew_v_per_s: 1_000.0,
        ..slave_params(283.0)
    };
    let x0 = 20e-6;
    let mut c = engaged(&p, linear(), x0, x0 / GAIN_M_PER_V);
    let mut st = Stage::new(&p, linear_hx, x0);
    let mut prev_v = c.last_voltage_v();
    let mut limited = 0;
    for k in 0..5_000 {
        // A 10 um step of the reference: asks for a 1 V jump at once.
        let x_ref = if k < 100 { x0 } else { x0 + 10e-6 };
        let out = c
            .step(&inputs(st.x, 0.0, handle(&p, x_ref, 0.0, 0.0)), DT)
            .unwrap();
        assert!((out.voltage_v - prev_v).abs() <= 0.1 + 1e-12, "k {k}");
        limited += out.saturated as usize;
        prev_v = out.voltage_v;
        st.advance(out.voltage_v, 0.0, 0.0);
    }
    assert!(limited > 0);
    assert!((st.x - (x0 + 10e-6)).abs() < 1e-9, "settled at {}", st.x);
}

/// Engaging holds the stage where it is: no jump of the command.
#[test]
fn reset_engages_without_a_jump() {
    let p = slave_params(283.0);
    for comp_quad in [false, true] {
        let x0 = 30e-6;
        let v0 = if comp_quad {
            QuadCompensator.invert(x0)
        } else {
            x0 / GAIN_M_PER_V
        };
        let th = handle(&p, x0, 0.0, 0.0);
        let mut st = Stage::new(&p, if comp_quad { quad_hx } else { linear_hx }, x0);
        let mut run = |c: &mut dyn FnMut(&SlaveInputs) -> SlaveOutputs| {
            for _ in 0..1_000 {
                let out = c(&inputs(st.x, 0.0, th));
                assert!(
                    (out.voltage_v - v0).abs() < 1e-9,
                    "voltage {} want {v0}",
                    out.voltage_v
                );
                st.advance(out.voltage_v, 0.0, 0.0);
            }
        };
        if comp_quad {
            let mut c = engaged(&p, QuadCompensator, x0, v0);
            run(&mut |i| c.step(i, DT).unwrap());
        } else {
            let mut c = engaged(&p, linear(), x0, v0);
            run(&mut |i| c.step(i, DT).unwrap());
        }
        assert!((st.x - x0).abs() < 1e-12);
    }
    // Engaging away from the reference and with the master moving: S starts
    // at 0, so the error then follows the impedance from where it is.
    let mut c = Smcpe::new(p, linear()).unwrap();
    let i = inputs(30e-6, 2e-3, handle(&p, 31e-6, 1e-4, 0.0));
    c.reset(&i, 3.0);
    let out = c.step(&i, DT).unwrap();
    assert!(out.s_m_per_s.abs() < 1e-12, "S = {}", out.s_m_per_s);
    assert!((out.error_m + 1e-6).abs() < 1e-15);
}

struct NanCompensator;
impl Compensator for NanCompensator {
    fn invert(&mut self, _target_m: f64) -> f64 {
        f64::NAN
    }
    fn applied(&mut self, _voltage_v: f64) {}
}

/// A NaN or inf input is refused by name and changes nothing: the next good
/// sample gives exactly what it would have given without the bad one.
#[test]
fn non_finite_inputs_never_reach_the_command() {
    let p = slave_params(283.0);
    let good = inputs(10e-6, 1e-3, handle(&p, 10.5e-6, 1e-4, 0.0));
    let mut c = engaged(&p, linear(), 10e-6, 1.0);
    c.step(&good, DT).unwrap();
    let mut twin = c.clone();
    let bad_cases: [(&str, SlaveInputs); 5] = [
        (
            "xs_m",
            SlaveInputs {
                xs_m: f64::NAN,
                ..good
            },
        ),
        (
            "fe_n",
            SlaveInputs {
                fe_n: f64::INFINITY,
                ..good
            },
        ),
        (
            "theta_rad",
            SlaveInputs {
                theta_rad: f64::NAN,
                ..good
            },
        ),
        (
            "theta_dot_rad_s",
            SlaveInputs {
                theta_dot_rad_s: f64::NEG_INFINITY,
                ..good
            },
        ),
        (
            "theta_ddot_rad_s2",
            SlaveInputs {
                theta_ddot_rad_s2: f64::NAN,
                ..good
            },
        ),
    ];
    for (name, bad) in bad_cases {
        match c.step(&bad, DT) {
            Err(ControlError::NonFinite { name: n, .. }) => assert_eq!(n, name),
            other => panic!("{name}: {other:?}"),
        }
    }
    for dt in [f64::NAN, 0.0, -DT] {
        assert!(matches!(
            c.step(&good, dt),
            Err(ControlError::NonFinite { name: "dt_s", .. })
        ));
    }
    assert_eq!(c.step(&good, DT).unwrap(), twin.step(&good, DT).unwrap());
    // A compensator gone bad is refused too, and the held voltage is finite.
    let mut c = engaged(&p, NanCompensator, 10e-6, 1.0);
    assert!(matches!(
        c.step(&good, DT),
        Err(ControlError::NonFinite {
            name: "voltage_v",
            ..
        })
    ));
    assert_eq!(c.last_voltage_v(), 1.0);
}

fn slave_error(p: SlaveParams) -> String {
    Smcpe::new(p, linear()).unwrap_err().to_string()
}

#[test]
fn bad_slave_parameters_are_named() {
    let ok = slave_params(283.0);
    let cases: Vec<(&str, SlaveParams)> = vec![
        (
            "plant_mass_kg",
            SlaveParams {
                plant_mass_kg: -2.17,
                ..ok
            },
        ),
        (
            "plant_stiffness_n_per_m",
            SlaveParams {
                plant_stiffness_n_per_m: 0.0,
                ..ok
            },
        ),
        (
            "desired_mass_kg",
            SlaveParams {
                desired_mass_kg: f64::NAN,
                ..ok
            },
        ),
        (
            "desired_damping_n_s_per_m",
            SlaveParams {
                desired_damping_n_s_per_m: -1.0,
                ..ok
            },
        ),
        (
            "gamma_n",
            SlaveParams {
                gamma_n: f64::NAN,
                ..ok
            },
        ),
        (
            "phi_m_per_s",
            SlaveParams {
                phi_m_per_s: 0.0,
                ..ok
            },
        ),
        (
            "phi_m_per_s",
            SlaveParams {
                phi_m_per_s: -0.05,
                ..ok
            },
        ),
        (
            "lambda_n_s_per_m",
            SlaveParams {
                lambda_n_s_per_m: f64::INFINITY,
                ..ok
            },
        ),
        (
            "v_max_v",
            SlaveParams {
                v_min_v: 12.0,
                v_max_v: 12.0,
                ..ok
            },
        ),
        (
            "v_max_v",
            SlaveParams {
                v_min_v: 5.0,
                v_max_v: -2.0,
                ..ok
            },
        ),
        (
            "v_min_v",
            SlaveParams {
                v_min_v: f64::NAN,
                ..ok
            },
        ),
        (
            "slew_v_per_s",
            SlaveParams {
                slew_v_per_s: 0.0,
                ..ok
            },
        ),
        (
            "estimator_cutoff_hz",
            SlaveParams {
                estimator_cutoff_hz: 6_000.0,
                ..ok
            },
        ),
        (
            "estimator_cutoff_hz",
            SlaveParams {
                estimator_cutoff_hz: 0.0,
                ..ok
            },
        ),
        (
            "reference_filter.order",
            SlaveParams {
                reference_filter: FilterSpec {
                    order: 3,
                    cutoff_hz: 10.0,
                },
                ..ok
            },
        ),
        (
            "reference_filter.cutoff_hz",
            SlaveParams {
                reference_filter: FilterSpec {
                    order: 1,
                    cutoff_hz: 0.0,
                },
                ..ok
            },
        ),
        (
            "sample_rate_hz",
            SlaveParams {
                sample_rate_hz: 0.0,
                ..ok
            },
        ),
        (
            "position_scale_m_per_rad",
            SlaveParams {
                position_scale_m_per_rad: f64::NAN,
                ..ok
            },
        ),
    ];
    for (name, p) in cases {
        let err = slave_error(p);
        assert!(err.contains(&format!("`{name}`")), "{name}: {err}");
    }
    assert!(Smcpe::new(ok, linear()).is_ok());
}

// ---------------------------------------------------------------- master

/// The motor of DESIGN §2: jm theta'' + bm theta' + km theta = um + Lm Fh.
struct Motor {
    p: MasterParams,
    th: f64,
    dth: f64,
}

impl Motor {
    fn advance(&mut self, um: f64, fh: f64) {
        let p = &self.p;
        advance_msd(
            p.plant_inertia_kg_m2,
            p.plant_damping_n_m_s_per_rad,
            p.plant_stiffness_n_m_per_rad,
            um + p.lever_arm_m * fh,
            &mut self.th,
            &mut self.dth,
        );
    }
}

/// Operator force: a smooth 1 mN push over 0.1..0.5 s.
fn push(t: f64) -> f64 {
    if (0.1..0.5).contains(&t) {
        1e-3 * (PI * (t - 0.1) / 0.4).sin().powi(2)
    } else {
        0.0
    }
}

/// Run the master against its plant; `fe(t)` is the received force before
/// Ff and `ff(t)` what the desired model sees after Ff. Returns the worst
/// |theta - theta_desired| relative to the peak |theta_desired|.
fn master_vs_desired(
    p: MasterParams,
    fe: impl Fn(f64) -> f64,
    ff: impl Fn(f64) -> f64,
    estimate_velocity: bool,
) -> f64 {
    let mut c = MasterController::new(p).unwrap();
    let mut motor = Motor {
        p,
        th: 0.0,
        dth: 0.0,
    };
    let (mut th_d, mut dth_d) = (0.0, 0.0);
    let mut svf = StateVariableFilter::new(1_000.0, FS).unwrap();
    let (mut worst, mut peak) = (0.0f64, 0.0f64);
    for k in 0..10_000 {
        let t = k as f64 * DT;
        let dth = if estimate_velocity {
            svf.step(motor.th).dx
        } else {
            motor.dth
        };
        let out = c
            .step(
                &MasterInputs {
                    theta_rad: motor.th,
                    theta_dot_rad_s: dth,
                    operator_force_n: push(t),
                    fe_received_n: fe(t),
                },
                DT,
            )
            .unwrap();
        assert!(!out.saturated);
        worst = worst.max((motor.th - th_d).abs());
        peak = peak.max(th_d.abs());
        let rhs = p.lever_arm_m * (push(t) - p.force_scale * ff(t));
        motor.advance(out.torque_nm, push(t));
        advance_msd(
            p.desired_inertia_kg_m2,
            p.desired_damping_n_m_s_per_rad,
            p.desired_stiffness_n_m_per_rad,
            rhs,
            &mut th_d,
            &mut dth_d,
        );
    }
    worst / peak
}

/// Table 1: the handle feels j̄m, b̄m, k̄m under a known Fh and Fe (eq. 9).
#[test]
fn master_feels_the_desired_impedance() {
    let p = paper_master();
    // 2 uN of cell force from 0.3 s (0.8 mN at the handle, kf = 400).
    let fe = |t: f64| if t >= 0.3 { 2e-6 } else { 0.0 };
    let dev = master_vs_desired(p, fe, fe, false);
    assert!(dev < 5e-3, "theta deviates by {dev} of its peak");
    // With a spring on both sides and the velocity estimated from the angle.
    let p = MasterParams {
        plant_stiffness_n_m_per_rad: 2e-3,
        desired_stiffness_n_m_per_rad: 5e-4,
        ..paper_master()
    };
    let dev = master_vs_desired(p, fe, fe, true);
    assert!(dev < 1e-2, "with k and estimated velocity: {dev}");
}

/// Ff acts on the received force, and that filtered force is what the
/// handle reflects and what drives theta''_d.
#[test]
fn master_filters_the_received_force() {
    let fc = 10.0;
    let p = MasterParams {
        force_filter: FilterSpec {
            order: 1,
            cutoff_hz: fc,
        },
        ..paper_master()
    };
    let tau = 1.0 / (2.0 * PI * fc);
    let t0 = 0.3;
    let fe = move |t: f64| if t >= t0 { 2e-6 } else { 0.0 };
    let ff = move |t: f64| {
        if t >= t0 {
            2e-6 * (1.0 - (-(t - t0 + 0.5 * DT) / tau).exp())
        } else {
            0.0
        }
    };
    let mut c = MasterController::new(p).unwrap();
    for k in 0..6_000 {
        let t = k as f64 * DT;
        let out = c
            .step(
                &MasterInputs {
                    fe_received_n: fe(t),
                    ..Default::default()
                },
                DT,
            )
            .unwrap();
        let want = p.force_scale * ff(t);
        assert!(
            (out.reflected_force_n - want).abs() < 0.01 * p.force_scale * 2e-6,
            "t {t}"
        );
    }
    let dev = master_vs_desired(p, fe, ff, false);
    assert!(dev < 5e-3, "{dev}");
}

#[test]
fn master_torque_saturates_and_says_so() {
    let p = paper_master();
    let mut c = MasterController::new(p).unwrap();
    let i = MasterInputs {
        operator_force_n: 1e4,
        ..Default::default()
    };
    let out = c.step(&i, DT).unwrap();
    assert!(out.saturated);
    assert_eq!(out.torque_nm, p.torque_limit_nm);
    let out = c
        .step(
            &MasterInputs {
                operator_force_n: -1e4,
                ..i
            },
            DT,
        )
        .unwrap();
    assert_eq!(out.torque_nm, -p.torque_limit_nm);
}

#[test]
fn master_refuses_non_finite_inputs_and_bad_parameters() {
    let mut c = MasterController::new(paper_master()).unwrap();
    let good = MasterInputs {
        theta_rad: 0.1,
        theta_dot_rad_s: 0.2,
        operator_force_n: 1e-3,
        fe_received_n: 1e-6,
    };
    let names = [
        "theta_rad",
        "theta_dot_rad_s",
        "operator_force_n",
        "fe_received_n",
    ];
    for (idx, name) in names.iter().enumerate() {
        let mut bad = good;
        match idx {
            0 => bad.theta_rad = f64::NAN,
            1 => bad.theta_dot_rad_s = f64::INFINITY,
            2 => bad.operator_force_n = f64::NAN,
            _ => bad.fe_received_n = f64::NEG_INFINITY,
        }
        match c.step(&bad, DT) {
            Err(ControlError::NonFinite { name: n, .. }) => assert_eq!(n, *name),
            other => panic!("{name}: {other:?}"),
        }
    }
    assert!(c.step(&good, f64::NAN).is_err());
    let ok = paper_master();
    let cases: Vec<(&str, MasterParams)> = vec![
        (
            "plant_inertia_kg_m2",
            MasterParams {
                plant_inertia_kg_m2: -1e-5,
                ..ok
            },
        ),
        (
            "desired_inertia_kg_m2",
            MasterParams {
                desired_inertia_kg_m2: 0.0,
                ..ok
            },
        ),
        (
            "desired_damping_n_m_s_per_rad",
            MasterParams {
                desired_damping_n_m_s_per_rad: f64::NAN,
                ..ok
            },
        ),
        (
            "lever_arm_m",
            MasterParams {
                lever_arm_m: f64::NAN,
                ..ok
            },
        ),
        (
            "torque_limit_nm",
            MasterParams {
                torque_limit_nm: 0.0,
                ..ok
            },
        ),
        (
            "force_scale",
            MasterParams {
                force_scale: -400.0,
                ..ok
            },
        ),
        (
            "force_filter.cutoff_hz",
            MasterParams {
                force_filter: FilterSpec {
                    order: 2,
                    cutoff_hz: -1.0,
                },
                ..ok
            },
        ),
        (
            "force_filter.order",
            MasterParams {
                force_filter: FilterSpec {
                    order: 4,
                    cutoff_hz: 10.0,
                },
                ..ok
            },
        ),
    ];
    for (name, p) in cases {
        let err = MasterController::new(p).unwrap_err().to_string();
        assert!(err.contains(&format!("`{name}`")), "{name}: {err}");
    }
}

// ------------------------------------------------------------ allocation

mod counting {
    use std::alloc::{GlobalAlloc, Layout, System};
    use std::cell::Cell;

    thread_local! {
        pub static ALLOCS: Cell<usize> = const { Cell::new(0) };
    }

    /// Counts allocations made by the current thread.
    pub struct Counting;
    unsafe impl GlobalAlloc for Counting {
        unsafe fn alloc(&self, layout: Layout) -> *mut u8 {
            let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
            unsafe { System.alloc(layout) }
        }
        unsafe fn dealloc(&self, ptr: *mut u8, layout: Layout) {
            unsafe { System.dealloc(ptr, layout) }
        }
    }

    pub fn count<R>(f: impl FnOnce() -> R) -> (R, usize) {
        let before = ALLOCS.with(|c| c.get());
        let r = f();
        (r, ALLOCS.with(|c| c.get()) - before)
    }
}

#[global_allocator]
static GLOBAL: counting::Counting = counting::Counting;

/// The 10 kHz loops must not touch the allocator.
#[test]
fn steps_do_not_allocate() {
    let p = slave_params(283.0);
    let mut slave = engaged(&p, linear(), 10e-6, 1.0);
    let mut master = MasterController::new(MasterParams {
        force_filter: FilterSpec {
            order: 2,
            cutoff_hz: 50.0,
        },
        ..paper_master()
    })
    .unwrap();
    let mut lp = teleop_common::control::filter::LowPass::new(
        FilterSpec {
            order: 2,
            cutoff_hz: 50.0,
        },
        FS,
    )
    .unwrap();
    let mut svf = StateVariableFilter::new(1_000.0, FS).unwrap();
    let (_, n) = counting::count(|| {
        for k in 0..1_000 {
            let x = 10e-6 + 1e-9 * k as f64;
            let si = inputs(x, 1e-3, handle(&p, x, 0.0, 0.0));
            let _ = slave.step(&si, DT);
            let _ = slave.step(
                &SlaveInputs {
                    xs_m: f64::NAN,
                    ..si
                },
                DT,
            );
            let mi = MasterInputs {
                theta_rad: 0.1,
                theta_dot_rad_s: 0.0,
                operator_force_n: 1e-3,
                fe_received_n: 1e-6,
            };
            let _ = master.step(&mi, DT);
            let _ = lp.step(x);
            let _ = svf.step(x);
        }
    });
    assert_eq!(n, 0, "{n} allocations in 1000 loop samples");
    // The counter works.
    let (_, n) = counting::count(|| std::hint::black_box(vec![1u8; 16]));
    assert!(n >= 1);
}

/// A running controller that takes a new reference (a new session after
/// parking or Hold) keeps what Pest has learned: with a model 10 % off,
/// `retarget` leaves the command and the position where they were, while
/// `reset` forgets Pest and the stage dips until it is learned again.
#[test]
fn retarget_keeps_the_learned_perturbation_so_a_new_session_is_bumpless() {
    fn hx_off(v: f64) -> f64 {
        1.1 * GAIN_M_PER_V * v
    }
    let p = slave_params(283.0);
    let x0 = 20e-6;
    let v0 = x0 / (1.1 * GAIN_M_PER_V);
    let mut c = engaged(&p, linear(), x0, v0);
    let mut st = Stage::new(&p, hx_off, x0);
    let th = handle(&p, x0, 0.0, 0.0);
    let mut before = SlaveOutputs::default();
    for _ in 0..5000 {
        before = c.step(&inputs(st.x, 0.0, th), DT).unwrap();
        st.advance(before.voltage_v, 0.0, 0.0);
    }
    // Pest = ks x0 (1 - 1/1.1) = 0.55 N.
    assert!(
        (before.pest_n - 0.545).abs() < 0.05,
        "Pest {}",
        before.pest_n
    );
    // The new session's handle angle is elsewhere; the reference starts
    // where the stage is (the site's offset).
    let th2 = handle(&p, st.x, 0.0, 0.0);
    let mut twin = c.clone();
    c.retarget(&inputs(st.x, 0.0, th2));
    twin.reset(&inputs(st.x, 0.0, th2), before.voltage_v);
    let worst = |mut ctl: Smcpe<LinearCompensator>| {
        let mut s2 = Stage::new(&p, hx_off, st.x);
        s2.v = st.v;
        let (mut dv, mut de) = (0.0f64, 0.0f64);
        for _ in 0..500 {
            let out = ctl.step(&inputs(s2.x, 0.0, th2), DT).unwrap();
            s2.advance(out.voltage_v, 0.0, 0.0);
            dv = dv.max((out.voltage_v - before.voltage_v).abs());
            de = de.max((s2.x - st.x).abs());
        }
        (dv, de)
    };
    let (dv_retarget, dx_retarget) = worst(c);
    let (dv_reset, dx_reset) = worst(twin);
    assert!(
        dv_retarget < 0.01 && dx_retarget < 5e-9,
        "retarget moved v by {dv_retarget} V, x by {dx_retarget:e} m"
    );
    assert!(
        dx_reset > 20.0 * dx_retarget.max(1e-9) && dv_reset > 0.1,
        "reset: v {dv_reset} V, x {dx_reset:e} m (expected a bump)"
    );
}
