//! Llewellyn check, max delay and designer against closed forms, brute
//! force and their own definitions (DESIGN §5).

mod cases;

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;
use teleop_common::config::Config;
use teleop_common::control::filter::FilterSpec;
use teleop_common::stability::*;

/// The `paper` preset's two-port: Table 1's desired column, kp = 1e-4/pi,
/// kf = 400, no filters.
fn paper() -> TwoPortParams {
    Config::preset("paper").unwrap().two_port()
}

fn first_order(cutoff_hz: f64) -> FilterSpec {
    FilterSpec {
        order: 1,
        cutoff_hz,
    }
}

/// K = 2 b̄m b̄s / (Lm kp kf).
fn k_of(p: &TwoPortParams) -> f64 {
    2.0 * p.master_damping_nms_per_rad * p.slave_damping_ns_per_m
        / (p.lever_arm_m * p.position_scale_m_per_rad * p.force_scale)
}

/// Dense brute-force minimum of eta on [w_lo, w_hi]: geometric 1e-3 steps,
/// and at least 200 points per delay period.
fn brute_min(p: &TwoPortParams, t: f64, w_lo: f64, w_hi: f64) -> (f64, f64) {
    let lin = if t > 0.0 {
        2.0 * PI / (200.0 * t)
    } else {
        f64::INFINITY
    };
    let (mut w, mut best) = (w_lo, (f64::INFINITY, 0.0));
    let mut n = 0;
    while w < w_hi && n < 2_000_000 {
        let e = eta_at(p, t, w);
        if e < best.0 {
            best = (e, w);
        }
        w += (w * 1e-3).min(lin);
        n += 1;
    }
    best
}

/// A two-port whose high-frequency side is safe (two first-order filters at
/// the slave corner b̄s/m̄s, plateau ratio ~4.7) so the low-frequency bound
/// of DESIGN §5 is the binding one.
fn low_frequency_bound_case() -> TwoPortParams {
    let mut p = paper();
    p.master_damping_nms_per_rad = 0.1125;
    p.force_scale = 100.0;
    p.slave_damping_ns_per_m = 50.0;
    p.slave_stiffness_n_per_m = 2650.0;
    let corner_hz = 50.0 / 0.8 / (2.0 * PI);
    p.force_filter = first_order(corner_hz);
    p.position_filter = first_order(corner_hz);
    p
}

#[test]
fn zero_delay_without_filters_is_exactly_marginal() {
    let c = check_at_delay(&paper(), 0.0).unwrap();
    assert!(c.absolutely_stable);
    assert_eq!(c.eta_min, 1.0);
    assert_eq!(c.omega_at_min_rad_s, Some(0.0));
    assert_eq!(c.failed_condition, None);
    // eta = 1 + term2 > 1 at any finite omega.
    for w in [1e-2, 1.0, 353.0, 1e4, 1e7] {
        assert!(eta_at(&paper(), 0.0, w) >= 1.0);
    }
}

#[test]
fn paper_gains_without_filters_fail_at_any_real_delay() {
    for t in [0.4, 1e-3] {
        let c = check_at_delay(&paper(), t).unwrap();
        assert!(!c.absolutely_stable, "T = {t}");
        assert_eq!(c.failed_condition, Some(FailedCondition::EtaBelowOne));
        // term2 -> 0 and cos reaches -1: inf eta = -1 as w -> infinity.
        assert_eq!(c.eta_min, -1.0);
        assert_eq!(c.omega_at_min_rad_s, None);
        assert!(!is_absolutely_stable(&paper(), t).unwrap());
    }
    // And a dense scan finds eta close to -1 at a finite frequency.
    let (m, _) = brute_min(&paper(), 0.4, 1.0, 1e5);
    assert!(m < -0.99, "brute min {m}");
}

#[test]
fn paper_gains_tolerate_no_delay_and_closed_form_is_ten_microseconds() {
    assert_eq!(max_delay_s(&paper()).unwrap(), Some(0.0));
    let p = paper();
    let closed = (4.0 * p.master_damping_nms_per_rad * p.slave_damping_ns_per_m
        / (p.lever_arm_m
            * p.position_scale_m_per_rad
            * p.force_scale
            * p.slave_stiffness_n_per_m.powi(2)))
    .sqrt();
    let c = check_at_delay(&p, 0.0).unwrap();
    let bound = c.low_frequency_delay_bound_s.unwrap();
    assert!((bound - closed).abs() < 1e-12 * closed);
    assert!(closed > 9e-6 && closed < 1.1e-5, "closed form {closed}");
}

#[test]
fn max_delay_matches_low_frequency_bound_when_it_binds() {
    let p = low_frequency_bound_case();
    let lag = filter_dc_lag_s(&p.force_filter) + filter_dc_lag_s(&p.position_filter);
    let closed = (4.0 * p.master_damping_nms_per_rad * p.slave_damping_ns_per_m
        / (p.lever_arm_m
            * p.position_scale_m_per_rad
            * p.force_scale
            * p.slave_stiffness_n_per_m.powi(2)))
    .sqrt()
        - lag;
    assert!(closed > 0.02 && closed < 0.2, "closed {closed}");
    let md = max_delay_s(&p).unwrap().unwrap();
    // The bisection stops at 1e-7 of T: nothing else separates the two.
    assert!(
        (md - closed).abs() < 2e-7 * closed,
        "max delay {md} vs closed form {closed}"
    );
    assert!(is_absolutely_stable(&p, 0.99 * md).unwrap());
    assert!(!is_absolutely_stable(&p, 1.01 * md).unwrap());
    // Softer slave: more delay, still by the same law (1/k̄s).
    let mut q = p;
    q.slave_stiffness_n_per_m *= 0.5;
    let md2 = max_delay_s(&q).unwrap().unwrap();
    // (T + lag) = sqrt(4 b̄m b̄s / (Lm kp kf)) / k̄s: halving k̄s doubles it.
    assert!(
        ((md2 + lag) / (md + lag) - 2.0).abs() < 1e-6,
        "{md2} vs {md}"
    );
}

#[test]
fn max_delay_brackets_the_pass_fail_boundary() {
    let p = low_frequency_bound_case();
    let md = max_delay_s(&p).unwrap().unwrap();
    for t in [0.0, 0.25 * md, 0.5 * md, 0.999 * md] {
        assert!(is_absolutely_stable(&p, t).unwrap(), "T = {t}");
        let (m, w) = brute_min(&p, t, 1e-3, 1e5);
        assert!(m >= 1.0 - 1e-7, "brute force finds {m} at {w} for T = {t}");
    }
    assert!(!is_absolutely_stable(&p, 1.001 * md).unwrap());
}

#[test]
fn infimum_approached_at_infinity_is_l_minus_one() {
    // k̄s = 0 and both first-order filters above the corner b̄s/m̄s: term2 falls
    // monotonically from K/b̄s^2 to L = K/(m̄s^2 wc^2) < 2.
    let mut p = paper();
    p.slave_stiffness_n_per_m = 0.0;
    p.master_damping_nms_per_rad = 0.02;
    p.force_scale = 100.0;
    p.slave_damping_ns_per_m = 30.0;
    let wc = 2.0 * 30.0 / 0.8; // twice the corner [rad/s]
    p.force_filter = first_order(wc / (2.0 * PI));
    p.position_filter = first_order(wc / (2.0 * PI));
    let l = k_of(&p) / (0.8f64.powi(2) * wc * wc);
    assert!(l > 0.1 && l < 1.9, "L = {l}");
    let c = check_at_delay(&p, 0.2).unwrap();
    assert!(!c.absolutely_stable);
    assert_eq!(c.omega_at_min_rad_s, None);
    assert!(
        (c.eta_min - (l - 1.0)).abs() < 1e-6,
        "{} vs {}",
        c.eta_min,
        l - 1.0
    );
    // Brute force never goes below L - 1 but gets close.
    let (m, _) = brute_min(&p, 0.2, 1e-2, 1e5);
    assert!(
        m >= l - 1.0 - 1e-9 && m < l - 1.0 + 0.05,
        "brute {m}, L-1 {}",
        l - 1.0
    );
}

#[test]
fn failure_only_at_high_frequency_is_caught() {
    // T = 0, a second-order force filter at 100 Hz, a first-order position
    // filter at 1 kHz: n = 3 so the far tail is safe, and eta >= 1 below
    // ~100 Hz, but the phase passes -pi where term2 is still small.
    let mut p = paper();
    p.master_damping_nms_per_rad = 0.1125;
    p.force_scale = 100.0;
    p.slave_damping_ns_per_m = 100.0;
    p.slave_stiffness_n_per_m = 100.0;
    p.force_filter = FilterSpec {
        order: 2,
        cutoff_hz: 100.0,
    };
    p.position_filter = first_order(1000.0);
    let (low, _) = brute_min(&p, 0.0, 1e-3, 2.0 * PI * 20.0);
    assert!(low >= 1.0, "low band min {low}");
    let c = check_at_delay(&p, 0.0).unwrap();
    assert!(!c.absolutely_stable);
    let w = c.omega_at_min_rad_s.expect("finite minimum");
    assert!(w > 2.0 * PI * 100.0, "minimum at {w} rad/s");
    assert!(eta_at(&p, 0.0, w) < 1.0);
    assert!((eta_at(&p, 0.0, w) - c.eta_min).abs() < 1e-12);

    // With a delay and one filter above the slave corner, the failure sits
    // in a mid-high band while the far tail (n = 3) is safe again.
    let mut q = low_frequency_bound_case();
    q.force_filter = FilterSpec {
        order: 2,
        cutoff_hz: 500.0,
    };
    q.position_filter = first_order(500.0);
    let c = check_at_delay(&q, 1e-3).unwrap();
    assert!(!c.absolutely_stable);
    let w = c.omega_at_min_rad_s.expect("finite minimum");
    assert!(w > 100.0, "minimum at {w} rad/s");
    let (m, _) = brute_min(&q, 1e-3, 1e-2, 1e6);
    assert!((m - c.eta_min).abs() < 1e-3, "brute {m} vs {}", c.eta_min);
}

#[test]
fn fast_eta_equals_the_h_parameter_definition() {
    let mut p = low_frequency_bound_case();
    p.force_filter = FilterSpec {
        order: 2,
        cutoff_hz: 7.0,
    };
    p.master_stiffness_nm_per_rad = 0.3;
    for t in [0.0, 1e-3, 0.37] {
        for w in [1e-3, 0.1, 2.0, 57.0, 900.0, 3e4] {
            let a = eta_at(&p, t, w);
            let b = eta_from_h(&p, t, w);
            assert!(
                (a - b).abs() < 1e-9 * (1.0 + b.abs()),
                "T {t} w {w}: {a} vs {b}"
            );
        }
    }
}

#[test]
fn filter_lag_is_minus_the_response_argument() {
    for order in [1u8, 2] {
        let f = FilterSpec {
            order,
            cutoff_hz: 12.0,
        };
        for w in [0.1, 10.0, 75.0, 200.0, 1e3] {
            let arg = f.response(w).arg();
            assert!(
                (filter_lag_rad(&f, w) + arg).abs() < 1e-12,
                "order {order} w {w}"
            );
        }
    }
}

#[test]
fn random_two_ports_agree_with_brute_force() {
    let mut r = ChaCha8Rng::seed_from_u64(2009);
    let lu = |r: &mut ChaCha8Rng, lo: f64, hi: f64| {
        (lo.ln() + r.random::<f64>() * (hi.ln() - lo.ln())).exp()
    };
    let (mut passes, mut fails) = (0, 0);
    for i in 0..60 {
        let mut p = paper();
        p.master_damping_nms_per_rad = lu(&mut r, 1e-3, 0.5);
        p.slave_damping_ns_per_m = lu(&mut r, 1.0, 1e3);
        p.slave_stiffness_n_per_m = lu(&mut r, 10.0, 1e4);
        p.force_scale = lu(&mut r, 10.0, 400.0);
        let order = r.random_range(1..3u8);
        p.force_filter = FilterSpec {
            order,
            cutoff_hz: lu(&mut r, 0.5, 100.0),
        };
        p.position_filter = first_order(lu(&mut r, 0.5, 100.0));
        let t = lu(&mut r, 1e-3, 0.5);
        let c = check_at_delay(&p, t).unwrap();
        assert_eq!(c.absolutely_stable, is_absolutely_stable(&p, t).unwrap());
        let (m, w) = brute_min(&p, t, 1e-3, 1e5);
        if c.absolutely_stable {
            passes += 1;
            assert!(m >= 1.0 - 1e-7, "case {i}: passed but eta({w}) = {m}");
        } else {
            fails += 1;
            // The reported infimum is never above what brute force sees.
            assert!(
                c.eta_min <= m + 1e-6,
                "case {i}: {} vs brute {m}",
                c.eta_min
            );
            // And the refusal is right: the failure it names is there.
            match c.omega_at_min_rad_s {
                // eta straight from h11..h22 at the reported frequency.
                Some(w) if w > 0.0 => assert!(
                    eta_from_h(&p, t, w) < 1.0 - 1e-9,
                    "case {i}: refused at w = {w}, where eta_from_h = {}",
                    eta_from_h(&p, t, w)
                ),
                // Just above w = 0: the low-frequency bound is below T.
                Some(_) => assert!(
                    c.low_frequency_delay_bound_s.is_some_and(|b| b < t),
                    "case {i}: refused at w -> 0 with bound {:?} >= T = {t}",
                    c.low_frequency_delay_bound_s
                ),
                // As w -> inf: brute force far out sees eta near the limit.
                None => assert!(
                    brute_min(&p, t, 1e5, 1e8).0 < 1.0 - 1e-6,
                    "case {i}: refused in the tail, but eta >= 1 up to 1e8 rad/s"
                ),
            }
        }
    }
    assert!(passes >= 5 && fails >= 5, "passes {passes} fails {fails}");
}

#[test]
fn structural_conditions() {
    let mut p = paper();
    p.master_stiffness_nm_per_rad = -1e-3;
    let c = check_at_delay(&p, 0.0).unwrap();
    assert_eq!(c.failed_condition, Some(FailedCondition::H11Poles));
    assert!(!c.absolutely_stable);
    let mut p = paper();
    p.slave_damping_ns_per_m = -1.0;
    assert_eq!(
        check_at_delay(&p, 0.0).unwrap().failed_condition,
        Some(FailedCondition::H22Poles)
    );
    let mut p = paper();
    p.slave_stiffness_n_per_m = -10.0;
    assert_eq!(structural_failure(&p), Some(FailedCondition::H22Poles));
    let mut p = paper();
    p.master_damping_nms_per_rad = -1e-6;
    let c = check_stability(&p, 0.0).unwrap();
    assert_eq!(c.failed_condition, Some(FailedCondition::ReH11Negative));
    assert_eq!(c.max_delay_s, None);
    // k̄m > 0: pole at s = 0 with positive residue is allowed.
    let mut p = paper();
    p.master_stiffness_nm_per_rad = 1e-3;
    assert!(is_absolutely_stable(&p, 0.0).unwrap());
    // b̄s = 0: imaginary-axis poles with positive residue are allowed, and
    // eta = cos(...) is exactly 1 only without delay and filters.
    let mut p = paper();
    p.slave_damping_ns_per_m = 0.0;
    assert!(is_absolutely_stable(&p, 0.0).unwrap());
    assert!(!is_absolutely_stable(&p, 1e-3).unwrap());
}

#[test]
fn bad_input_is_an_error_naming_the_parameter() {
    let field_of = |e: StabilityError| match e {
        StabilityError::InvalidParameter { field, .. } => field.to_string(),
        StabilityError::InvalidDelay { .. } => "delay".to_string(),
        other => format!("{other:?}"),
    };
    let mut p = paper();
    p.slave_mass_kg = -0.8;
    assert_eq!(
        field_of(check_at_delay(&p, 0.1).unwrap_err()),
        "slave_mass_kg"
    );
    let mut p = paper();
    p.lever_arm_m = 0.0;
    assert_eq!(field_of(max_delay_s(&p).unwrap_err()), "lever_arm_m");
    let mut p = paper();
    p.master_damping_nms_per_rad = f64::NAN;
    let e = is_absolutely_stable(&p, 0.1).unwrap_err();
    assert!(e.to_string().contains("master.desired.damping"), "{e}");
    assert_eq!(field_of(e), "master_damping_nms_per_rad");
    let mut p = paper();
    p.force_filter = FilterSpec {
        order: 3,
        cutoff_hz: 10.0,
    };
    assert_eq!(
        field_of(suggest(&p, 0.1).unwrap_err()),
        "force_filter.order"
    );
    let mut p = paper();
    p.position_filter = first_order(f64::INFINITY);
    assert_eq!(
        field_of(check_stability(&p, 0.1).unwrap_err()),
        "position_filter.cutoff_hz"
    );
    assert_eq!(
        field_of(check_at_delay(&paper(), -0.1).unwrap_err()),
        "delay"
    );
    assert_eq!(
        field_of(check_at_delay(&paper(), f64::NAN).unwrap_err()),
        "delay"
    );
    assert!(matches!(
        paper().with("slave.desired.colour", 1.0),
        Err(StabilityError::UnknownKey(_))
    ));
}

#[test]
fn report_serialises_readably() {
    let r = check_stability(&paper(), 0.4).unwrap();
    let json = serde_json::to_value(&r).unwrap();
    assert_eq!(json["failed_condition"], "eta_below_one");
    assert_eq!(json["absolutely_stable"], false);
    assert_eq!(json["max_delay_s"], 0.0);
    assert!(json["omega_at_min_rad_s"].is_null());
    assert_eq!(
        FailedCondition::ReH22Negative.to_string(),
        "re_h22_negative"
    );
}

#[test]
fn suggestions_pass_when_applied() {
    // Fails at 0.1 s on the low-frequency side.
    let p = low_frequency_bound_case();
    let t = 0.1;
    assert!(!is_absolutely_stable(&p, t).unwrap());
    let s = suggest(&p, t).unwrap();
    let keys: Vec<&str> = s.iter().map(|s| s.parameter.as_str()).collect();
    assert_eq!(
        keys,
        [
            "master.desired.damping",
            "slave.desired.stiffness",
            "scaling.force",
            "filters.force.cutoff_hz"
        ]
    );
    for sug in &s {
        let Some(v) = sug.required else { continue };
        let q = apply_suggestion(&p, sug).unwrap();
        assert!(is_absolutely_stable(&q, t).unwrap(), "{sug:?}");
        // And it is a boundary: 1 % further toward the current value fails.
        let back = v + 0.01 * (sug.current - v);
        let q_back = p.with(&sug.parameter, back).unwrap();
        assert!(!is_absolutely_stable(&q_back, t).unwrap(), "{sug:?}");
    }
    let bm = &s[0];
    assert!(bm.required.unwrap() > bm.current);
    let ks = &s[1];
    assert!(ks.required.unwrap() < ks.current);
    let kf = &s[2];
    assert!(kf.required.unwrap() < kf.current);
}

#[test]
fn paper_gains_need_more_than_one_change_at_ten_ms() {
    // No filters: the high-frequency tail fails whatever one scalar does, and
    // a force filter alone slow enough for the tail lags too much.
    let s = suggest(&paper(), 0.01).unwrap();
    assert_eq!(s.len(), 4);
    for sug in &s {
        assert_eq!(sug.required, None, "{sug:?}");
        assert!(sug.note.contains("passes"), "{}", sug.note);
        assert!(apply_suggestion(&paper(), sug).is_err());
    }
}

#[test]
fn filter_suggestion_when_the_force_filter_is_off() {
    // High frequency is what fails: the position filter alone (n = 1) cannot
    // make term2 grow, a force filter can.
    let mut p = low_frequency_bound_case();
    p.force_filter = FilterSpec::NONE;
    let t = 0.02;
    assert!(!is_absolutely_stable(&p, t).unwrap());
    let s = suggest(&p, t).unwrap();
    let f = s
        .iter()
        .find(|s| s.parameter == "filters.force.cutoff_hz")
        .unwrap();
    assert!(f.required.is_some(), "{f:?}");
    assert_eq!(f.requires_also.len(), 1);
    assert_eq!(f.requires_also[0].key, "filters.force.order");
    let q = apply_suggestion(&p, f).unwrap();
    assert!(q.force_filter.order >= 1);
    assert!(is_absolutely_stable(&q, t).unwrap());
}

#[test]
fn designed_gain_set_certifies_its_delay() {
    let goal = DesignGoal {
        delay_s: 0.6,
        delay_margin: 1.0,
        handle_damping_ns_per_m: 5.0,
        force_scale: 100.0,
    };
    let d = design_gain_set(&paper(), &goal).unwrap();
    assert!(d.check.absolutely_stable);
    assert!(d.max_delay_s.unwrap() >= 0.6);
    assert!((d.params.handle_damping_ns_per_m() - 5.0).abs() < 1e-12);
    assert_eq!(d.params.force_scale, 100.0);
    // The stiffest slave it found really is at the boundary.
    let stiffer = d
        .params
        .with(
            "slave.desired.stiffness",
            d.params.slave_stiffness_n_per_m * 1.05,
        )
        .unwrap();
    assert!(max_delay_s(&stiffer).unwrap().unwrap() < 0.6);
    // Brute force agrees over the band that matters.
    let (m, w) = brute_min(&d.params, 0.6, 1e-3, 1e4);
    assert!(m >= 1.0 - 1e-7, "eta({w}) = {m}");
}

#[test]
fn cutoff_suggestion_moves_into_the_passing_window() {
    let t = 0.02;
    let base = low_frequency_bound_case();
    assert!(is_absolutely_stable(&base, t).unwrap());
    let cutoff = |p: &TwoPortParams| {
        suggest(p, t)
            .unwrap()
            .into_iter()
            .find(|s| s.parameter == "filters.force.cutoff_hz")
            .unwrap()
    };
    // Passing: required is the lowest passing cutoff, below the current one.
    let s = cutoff(&base);
    let low = s.required.unwrap();
    assert!(low < base.force_filter.cutoff_hz, "{s:?}");
    assert!(is_absolutely_stable(&apply_suggestion(&base, &s).unwrap(), t).unwrap());
    assert!(!is_absolutely_stable(&base.with(&s.parameter, 0.99 * low).unwrap(), t).unwrap());
    // Too high a cutoff: the tail fails, lower it.
    let high = base.with("filters.force.cutoff_hz", 300.0).unwrap();
    assert!(!is_absolutely_stable(&high, t).unwrap());
    let s = cutoff(&high);
    let v = s.required.unwrap();
    assert!(v < 300.0 && s.note.contains("lower"), "{s:?}");
    assert!(is_absolutely_stable(&apply_suggestion(&high, &s).unwrap(), t).unwrap());
    // Too low: the lag fails at low frequency, raise it.
    let slow = base.with("filters.force.cutoff_hz", 0.5).unwrap();
    assert!(!is_absolutely_stable(&slow, t).unwrap());
    let s = cutoff(&slow);
    let v = s.required.unwrap();
    assert!(v > 0.5 && s.note.contains("raise"), "{s:?}");
    assert!(is_absolutely_stable(&apply_suggestion(&slow, &s).unwrap(), t).unwrap());
}

/// The gain sets proposed for the `loopback` and `wan` presets (found with
/// `design_gain_set`, handle damping 5 N s/m, kf = 100, then rounded toward
/// safety).
fn proposed_preset(round_trip_s: f64) -> TwoPortParams {
    let mut p = paper();
    p.master_damping_nms_per_rad = 0.1125;
    p.force_scale = 100.0;
    p.position_filter = FilterSpec::NONE;
    if round_trip_s <= 0.01 {
        p.slave_damping_ns_per_m = 250.0;
        p.slave_stiffness_n_per_m = 2.5e4;
        p.force_filter = FilterSpec {
            order: 2,
            cutoff_hz: 40.0,
        };
    } else {
        p.slave_damping_ns_per_m = 140.0;
        p.slave_stiffness_n_per_m = 450.0;
        p.force_filter = FilterSpec {
            order: 2,
            cutoff_hz: 30.0,
        };
    }
    p
}

#[test]
fn proposed_presets_certify_their_delays() {
    for (t, margin) in [(0.01, 1.2), (0.6, 1.2)] {
        let p = proposed_preset(t);
        let r = check_stability(&p, t).unwrap();
        assert!(r.absolutely_stable, "{r:?}");
        let md = r.max_delay_s.unwrap();
        assert!(md >= margin * t, "T {t}: max delay {md}");
        assert!((p.handle_damping_ns_per_m() - 5.0).abs() < 1e-9);
        let (m, w) = brute_min(&p, t, 1e-4, 1e5);
        assert!(m >= 1.0 - 1e-7, "T {t}: eta({w}) = {m}");
        // Not wastefully safe either: 50 % more delay fails.
        assert!(!is_absolutely_stable(&p, 1.5 * t).unwrap());
    }
}

/// A two-port that passes at 30 ms and not at 15 ms: the `loopback`
/// operator feel (b̄m, kf) with a softer, more damped slave and a 32 Hz
/// force filter. term2 rises above 2 at the slave's corner, dips below 2
/// a little higher, and climbs to L > 2: at 30 ms the delay puts psi near
/// 2 pi in the dip, at 15 ms near pi. Its pass set in T is [0, 8.7 ms],
/// [20.4, 42.8 ms], then islands.
fn passes_at_t_not_below() -> TwoPortParams {
    cases::passes_at_t_not_below().two_port()
}

#[test]
fn passing_at_t_does_not_mean_passing_below_it() {
    let p = passes_at_t_not_below();
    let t = 0.030;
    // The premise: the check at T alone passes, a shorter delay fails.
    assert!(check_at_delay(&p, t).unwrap().absolutely_stable);
    assert!(!is_absolutely_stable(&p, 0.015).unwrap());
    // The check up to T refuses, names why, and says where.
    let c = check_up_to_delay(&p, t).unwrap();
    assert!(!c.absolutely_stable);
    assert!(!is_stable_up_to_delay(&p, t).unwrap());
    assert_eq!(
        c.failed_condition,
        Some(FailedCondition::EtaBelowOneAtShorterDelay)
    );
    let (w, d) = (c.omega_at_min_rad_s.unwrap(), c.delay_at_min_s);
    assert!(d > 0.0087 && d < 0.0204, "worst delay {d}");
    // The reported minimum is eta at the reported frequency and delay.
    assert!((eta_at(&p, d, w) - c.eta_min).abs() < 1e-9, "{c:?}");
    assert!(c.eta_min < 0.99, "{c:?}");
    // The largest tolerated delay is the end of the first passing interval.
    let md = max_delay_s(&p).unwrap().unwrap();
    assert!((0.0086..0.0088).contains(&md), "{md}");
    assert!(is_stable_up_to_delay(&p, 0.999 * md).unwrap());
    assert!(!is_stable_up_to_delay(&p, 1.001 * md).unwrap());
}

/// The least eta over 101 delays in [0, t] and `brute_min`'s frequencies
/// up to 1e4 rad/s.
fn brute_min_up_to(p: &TwoPortParams, t: f64) -> f64 {
    let n = 100;
    (0..=n)
        .map(|k| brute_min(p, t * k as f64 / n as f64, 1e-3, 1e4).0)
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn the_check_up_to_t_agrees_with_every_delay_on_a_grid() {
    // Random two-ports as above: where the check up to T passes, every
    // delay on a fine grid in [0, T] passes; where it fails, its minimum is
    // reached at the delay and frequency it reports, and a grid gets close.
    let mut r = ChaCha8Rng::seed_from_u64(12);
    let lu = |r: &mut ChaCha8Rng, lo: f64, hi: f64| {
        (lo.ln() + r.random::<f64>() * (hi.ln() - lo.ln())).exp()
    };
    let (mut passes, mut fails, mut only_below) = (0, 0, 0);
    for i in 0..40 {
        // Around the case above, where passing at T need not mean below it.
        let mut p = Config::preset("loopback").unwrap().two_port();
        p.slave_damping_ns_per_m = lu(&mut r, 100.0, 250.0);
        p.slave_stiffness_n_per_m = lu(&mut r, 10.0, 3e4);
        p.force_filter.cutoff_hz = lu(&mut r, 20.0, 40.0);
        let t = lu(&mut r, 2e-3, 0.06);
        let c = check_up_to_delay(&p, t).unwrap();
        assert_eq!(c.absolutely_stable, is_stable_up_to_delay(&p, t).unwrap());
        if c.absolutely_stable {
            passes += 1;
            for k in 0..=50 {
                let d = t * k as f64 / 50.0;
                assert!(is_absolutely_stable(&p, d).unwrap(), "case {i}: T' = {d}");
            }
        } else {
            fails += 1;
            if is_absolutely_stable(&p, t).unwrap() {
                only_below += 1;
                assert_eq!(
                    c.failed_condition,
                    Some(FailedCondition::EtaBelowOneAtShorterDelay)
                );
            }
            assert!((0.0..=t).contains(&c.delay_at_min_s));
            if let Some(w) = c.omega_at_min_rad_s.filter(|w| *w > 0.0) {
                let at = eta_at(&p, c.delay_at_min_s, w);
                assert!((at - c.eta_min).abs() < 1e-7, "case {i}: {at} vs {c:?}");
                assert!(!is_absolutely_stable(&p, c.delay_at_min_s).unwrap());
            }
        }
        // No delay in [0, T] goes below the reported infimum.
        if i < 6 {
            let m = brute_min_up_to(&p, t);
            assert!(c.eta_min <= m + 1e-6, "case {i}: {} vs grid {m}", c.eta_min);
        }
    }
    assert!(
        passes >= 5 && fails >= 5 && only_below >= 1,
        "passes {passes} fails {fails} of which only below T {only_below}"
    );
}

#[test]
fn the_presets_pass_every_delay_up_to_their_largest() {
    // max_delay_s bisects the check up to T: nothing between steps to miss.
    for name in ["loopback", "wan"] {
        let p = Config::preset(name).unwrap().two_port();
        let md = max_delay_s(&p).unwrap().unwrap();
        for k in 0..=200 {
            let d = md * k as f64 / 200.0;
            assert!(is_absolutely_stable(&p, d).unwrap(), "{name}: T' = {d}");
        }
        assert!(
            !is_stable_up_to_delay(&p, md * (1.0 + 1e-6)).unwrap(),
            "{name}"
        );
    }
}
