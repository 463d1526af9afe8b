//! The handshake model (teleop_common::protocol::handshake): the request
//! from a config, the pair's two-port, the one formula for T, the decision,
//! and the client's tolerated delay.

mod cases;

use teleop_common::config::Config;
use teleop_common::protocol::auth::KeyShare;
use teleop_common::protocol::handshake::{
    certified_delay_s, evaluate, exchange_hold_delay_s, tolerated_delay_s, Decision, MasterSide,
    Pair,
};
use teleop_common::protocol::{encode_to_vec, HandshakeReply, Refusal, Validate, PROTOCOL_VERSION};
use teleop_common::stability::{
    apply_suggestion, check_at_delay, check_stability, is_stable_up_to_delay, suggest,
};

fn preset(name: &str) -> Config {
    Config::preset(name).unwrap()
}

/// The fields of a `Refusal::Unstable`, or a panic naming the refusal.
fn unstable(r: &Refusal) -> (&f64, &Option<f64>, &f64, &String, &Vec<String>) {
    match r {
        Refusal::Unstable {
            eta_min,
            max_delay_s,
            certified_delay_s,
            failed_condition,
            suggestions,
            ..
        } => (
            eta_min,
            max_delay_s,
            certified_delay_s,
            failed_condition,
            suggestions,
        ),
        other => panic!("{other:?}"),
    }
}

fn accepted(d: Decision) -> Box<teleop_common::protocol::handshake::Certificate> {
    match d {
        Decision::Accept(c) => c,
        Decision::Refuse(r) => panic!("refused: {r}"),
    }
}

#[test]
fn the_request_states_the_configs_master_side_and_reads_back() {
    let cfg = preset("loopback");
    let req = cfg.master_side().request("op", Some(3e-4));
    assert_eq!(req.protocol_version, PROTOCOL_VERSION);
    assert_eq!(req.client_id, "op");
    assert_eq!(req.master.inertia_kg_m2, cfg.master.desired.inertia);
    assert_eq!(req.master.damping_n_m_s_per_rad, cfg.master.desired.damping);
    assert_eq!(req.master.lever_arm_m, cfg.master.lever_arm);
    assert_eq!(req.force_scale, cfg.scaling.force);
    assert_eq!(req.force_filter, cfg.filters.force);
    assert_eq!(req.declared_delay_bound_s, cfg.link.delay_bound_s);
    assert_eq!(req.measured_rtt_p99_s, Some(3e-4));
    assert!(!req.allow_unstable);
    // The model's request has no key share yet: the client draws one for
    // each request it sends, and a request without one does not validate.
    assert!(req.key_share.is_zero());
    let msg = req.validate().unwrap_err().to_string();
    assert!(msg.contains("key_share"), "{msg}");
    let req = req.with_key_share(KeyShare([1; 32]));
    assert!(req.validate().is_ok());
    assert_eq!(MasterSide::from_request(&req), cfg.master_side());
}

#[test]
fn the_pair_of_a_config_with_itself_is_the_configs_two_port() {
    for name in ["paper", "loopback", "wan"] {
        let cfg = preset(name);
        let tp = cfg.pair().two_port();
        assert_eq!(tp.lever_arm_m, cfg.master.lever_arm);
        assert_eq!(tp.master_damping_nms_per_rad, cfg.master.desired.damping);
        assert_eq!(tp.slave_stiffness_n_per_m, cfg.slave.desired.stiffness);
        assert_eq!(tp.position_scale_m_per_rad, cfg.scaling.position);
        assert_eq!(tp.force_scale, cfg.scaling.force);
        assert_eq!(tp.force_filter, cfg.filters.force);
        assert_eq!(tp.position_filter, cfg.filters.position);
        assert_eq!(tp, cfg.two_port());
    }
}

#[test]
fn loopback_is_accepted_with_the_hold_delays_added() {
    let cfg = preset("loopback");
    let req = cfg.master_side().request("op", Some(300e-6));
    let c = accepted(evaluate(&cfg.slave_side(), &req, Some(300e-6), false));
    // 8 ms declared (> 1.5 x 0.3 ms) + 2/1 kHz + 1/10 kHz + 1/10 kHz = 10.2 ms.
    assert!(
        (c.certified_delay_s() - 0.0102).abs() < 1e-12,
        "{}",
        c.certified_delay_s()
    );
    assert!(c.report().absolutely_stable && !c.unstable_override);
    assert!(c.eta_min() >= 1.0 - 1e-9);
    // The certificate: the largest tolerated T (48.8 ms, the preset says),
    // ideal and as built, and the margin.
    assert!(c.certification.as_built.passes);
    let max = c.max_delay_s().unwrap();
    assert!((0.0485..0.0490).contains(&max), "{max}");
    assert!(max <= c.report().max_delay_s.unwrap());
    assert!((c.margin_s().unwrap() - (max - 0.0102)).abs() < 1e-15);
    // Watchdog: 10 link periods + T.
    assert!((c.watchdog_s() - (0.010 + 0.0102)).abs() < 1e-12);
    let a = c.accept(7, KeyShare([7; 32]), "s");
    assert!(a.validate().is_ok());
    assert_eq!(a.session_token, 7);
    assert_eq!(a.slave.stiffness_n_per_m, cfg.slave.desired.stiffness);
    assert_eq!(a.position_filter, cfg.filters.position);
    assert_eq!(a.certified_delay_s, c.certified_delay_s());
    assert_eq!(a.measured_rtt_p99_s, Some(300e-6));
}

#[test]
fn a_measured_round_trip_above_the_bound_raises_t() {
    let cfg = preset("loopback");
    let req = cfg.master_side().request("op", None);
    // 40 ms x 1.5 = 60 ms > the 8 ms bound; + 2.2 ms = 62.2 ms: beyond
    // the 48.8 ms these gains tolerate.
    match evaluate(&cfg.slave_side(), &req, Some(40e-3), false) {
        Decision::Refuse(Refusal::Unstable {
            certified_delay_s,
            max_delay_s,
            ..
        }) => {
            assert!((certified_delay_s - 0.0622).abs() < 1e-12);
            assert!(max_delay_s.unwrap() < certified_delay_s);
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_pair_that_passes_at_t_but_not_below_it_is_refused() {
    // `loopback`'s operator feel with the ideal two-port of a lighter,
    // softer slave (m̄s = 0.8 kg), kf = 100, no Fp and a 32 Hz force filter,
    // declared for 28 ms: T = 30.2 ms passes the ideal check at T alone,
    // 15 ms does not (tests/stability.rs has the two-port).
    let cfg = cases::passes_at_t_not_below()
        .with_overrides(&["link.delay_bound_s=0.028".into()])
        .unwrap();
    let t = cfg.certified_delay_s(None);
    assert!((t - 0.0302).abs() < 1e-12, "{t}");
    assert!(
        check_at_delay(&cfg.two_port(), t)
            .unwrap()
            .absolutely_stable
    );
    assert!(
        !check_at_delay(&cfg.two_port(), 0.015)
            .unwrap()
            .absolutely_stable
    );
    let req = cfg.master_side().request("op", None);
    let Decision::Refuse(r) = evaluate(&cfg.slave_side(), &req, None, false) else {
        panic!("accepted at T = {t} s, though 15 ms fails")
    };
    let (eta_min, max_delay_s, certified_delay_s, failed_condition, suggestions) = unstable(&r);
    assert_eq!(*certified_delay_s, t);
    assert!(*eta_min < 1.0);
    // The ideal two-port tolerates up to ~9 ms; the loops as built no
    // delay at all (m̄s below the stage's mass, see below): none passes both.
    let ideal = check_stability(&cfg.two_port(), t).unwrap().max_delay_s;
    assert!(ideal.is_some_and(|m| m < 0.009), "{ideal:?}");
    assert_eq!(*max_delay_s, None);
    assert!(
        failed_condition.contains("holds at T but not at every shorter round trip"),
        "{failed_condition}"
    );
    // Each suggestion, applied, certifies every delay up to T.
    assert!(!suggestions.is_empty());
    let tp = cfg.two_port();
    for s in suggest(&tp, t).unwrap() {
        if s.required.is_some() {
            let q = apply_suggestion(&tp, &s).unwrap();
            assert!(is_stable_up_to_delay(&q, t).unwrap(), "{s:?}");
        }
    }
    // At the shorter declared bound it does tolerate, the ideal two-port
    // passes every delay up to T; the loops as built do not (m̄s = 0.8 kg
    // is below the stage's 2.17 kg: the mass reduction makes the stage
    // active at high frequency), and the refusal says so.
    let ok = cfg
        .with_overrides(&["link.delay_bound_s=0.006".into()])
        .unwrap();
    let c = ok.pair().certify(None).unwrap();
    assert!(c.report.absolutely_stable);
    assert!(c.certified_delay_s <= c.report.max_delay_s.unwrap());
    assert!(!c.as_built.passes);
    let Decision::Refuse(Refusal::Unstable {
        failed_condition,
        suggestions,
        ..
    }) = ok.pair().decide(None, false)
    else {
        panic!("accepted though the loops as built are active")
    };
    assert!(
        failed_condition.contains("stage as built is active")
            && failed_condition.contains("the ideal two-port passes"),
        "{failed_condition}"
    );
    assert!(suggestions.is_empty());
}

#[test]
fn paper_gains_are_refused_with_the_reason_and_suggestions() {
    let cfg = preset("paper");
    let req = cfg.master_side().request("op", Some(200e-6));
    let Decision::Refuse(r) = evaluate(&cfg.slave_side(), &req, Some(200e-6), false) else {
        panic!("accepted")
    };
    let (eta_min, max_delay_s, certified_delay_s, failed_condition, suggestions) = unstable(&r);
    assert!(*eta_min < 1.0);
    // The ideal two-port tolerates no delay (the tail); the loops as built
    // not even zero (Re h11 < 0: 4 mN s/m of desired damping through a
    // 200 Hz velocity filter): none passes both.
    let ideal = check_stability(&cfg.two_port(), 0.0).unwrap().max_delay_s;
    assert!(ideal.is_some_and(|m| m < 1e-4), "{ideal:?}");
    assert!(!cfg.pair().certify(None).unwrap().as_built.passes);
    assert_eq!(*max_delay_s, None);
    // 0.4 s declared + 2/10 kHz + 2/10 kHz.
    assert!((certified_delay_s - 0.4004).abs() < 1e-12);
    assert!(
        failed_condition.contains("eta(w) >= 1"),
        "{failed_condition}"
    );
    assert!(!suggestions.is_empty());
    assert!(
        suggestions.iter().any(|s| s.starts_with("scaling.force")),
        "{suggestions:?}"
    );
    // It fits the wire and reads well.
    assert!(encode_to_vec(&HandshakeReply::Refuse(r.clone())).is_ok());
    let text = r.to_string();
    assert!(
        text.contains("not absolutely stable") && text.contains("eta_min"),
        "{text}"
    );
    // --allow-unstable accepts, flagged.
    let c = accepted(evaluate(&cfg.slave_side(), &req, Some(200e-6), true));
    assert!(c.unstable_override);
    assert_eq!(c.margin_s(), None);
}

#[test]
fn a_different_position_scale_is_refused_naming_the_key() {
    let cfg = preset("loopback");
    let mut req = cfg.master_side().request("op", None);
    req.position_scale_m_per_rad *= 2.0;
    match evaluate(&cfg.slave_side(), &req, None, false) {
        Decision::Refuse(Refusal::BadRequest(why)) => {
            assert!(why.contains("scaling.position"), "{why}")
        }
        other => panic!("{other:?}"),
    }
}

#[test]
fn a_force_scale_outside_the_configs_rule_is_refused_naming_the_key() {
    // The wire lets a finite kf through; the model applies the config's rule.
    let cfg = preset("loopback");
    for kf in [0.0, -100.0] {
        let mut req = cfg
            .master_side()
            .request("op", None)
            .with_key_share(KeyShare([1; 32]));
        req.force_scale = kf;
        assert!(req.validate().is_ok());
        match evaluate(&cfg.slave_side(), &req, None, false) {
            Decision::Refuse(Refusal::BadRequest(why)) => {
                assert!(
                    why.contains("scaling.force") && why.contains("> 0"),
                    "{why}"
                )
            }
            other => panic!("kf = {kf}: {other:?}"),
        }
        let err = cfg
            .with_overrides(&[format!("scaling.force={kf}")])
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("scaling.force") && err.contains("> 0"),
            "{err}"
        );
    }
}

#[test]
fn another_protocol_version_is_refused() {
    let cfg = preset("loopback");
    let mut req = cfg.master_side().request("op", None);
    req.protocol_version = PROTOCOL_VERSION + 1;
    assert_eq!(
        evaluate(&cfg.slave_side(), &req, None, false),
        Decision::Refuse(Refusal::VersionMismatch {
            server: PROTOCOL_VERSION,
            client: PROTOCOL_VERSION + 1
        })
    );
}

#[test]
fn the_clients_master_side_enters_the_check() {
    // The server runs loopback; a client with the paper's master damping
    // (and kf = 400) makes the pair unstable.
    let cfg = preset("loopback");
    let paper = preset("paper");
    let mut req = cfg.master_side().request("op", None);
    req.master.damping_n_m_s_per_rad = paper.master.desired.damping;
    req.force_scale = paper.scaling.force;
    assert!(matches!(
        evaluate(&cfg.slave_side(), &req, None, false),
        Decision::Refuse(Refusal::Unstable { .. })
    ));
}

#[test]
fn the_slower_exchange_and_the_larger_bound_set_t() {
    // A client exchanging at 500 Hz and declaring 9 ms, against loopback.
    let server = preset("loopback");
    let client = server
        .with_overrides(&["link.rate_hz=500".into(), "link.delay_bound_s=0.009".into()])
        .unwrap();
    let pair = Pair::new(client.master_side(), server.slave_side());
    assert_eq!(pair.link_rate_hz(), 500.0);
    let hold = 2.0 / 500.0 + 1.0 / 10_000.0 + 1.0 / 10_000.0;
    assert!((pair.exchange_hold_delay_s() - hold).abs() < 1e-15);
    assert!((pair.certified_delay_s(None) - (0.009 + hold)).abs() < 1e-15);
    // The same pair the other way round certifies the same T.
    let other = Pair::new(server.master_side(), client.slave_side());
    assert_eq!(
        other.certified_delay_s(Some(1e-3)),
        pair.certified_delay_s(Some(1e-3))
    );
}

#[test]
fn the_clients_tolerated_delay_is_the_servers_largest_tolerated_t() {
    // Server loopback; the client filters the force at 30 Hz instead of 40.
    let server = preset("loopback");
    let client = server
        .with_overrides(&["filters.force.cutoff_hz=30".into()])
        .unwrap();
    let req = client.master_side().request("op", Some(200e-6));
    let c = accepted(evaluate(&server.slave_side(), &req, Some(200e-6), false));
    let a = c.accept(1, KeyShare([1; 32]), "s");
    let on_client = tolerated_delay_s(&client.master_side(), &a);
    assert!(on_client.is_some());
    assert_eq!(on_client, c.max_delay_s());
    // And it is not the server's own config's figure: the client's side counts.
    let own = check_stability(&server.two_port(), 0.0)
        .unwrap()
        .max_delay_s;
    assert_ne!(on_client, own);
}

#[test]
fn t_is_one_formula_for_the_config_the_pair_and_the_handshake() {
    for name in ["paper", "loopback", "wan"] {
        let cfg = preset(name);
        let l = &cfg.link;
        let hold = exchange_hold_delay_s(l.rate_hz, cfg.master.rate_hz, cfg.slave.rate_hz);
        for measured in [None, Some(1e-4), Some(0.3), Some(0.45)] {
            let t = certified_delay_s(l.delay_bound_s, l.rtt_margin, measured, hold);
            assert_eq!(cfg.certified_delay_s(measured), t, "{name} {measured:?}");
            assert_eq!(cfg.pair().certified_delay_s(measured), t);
            let cert = cfg.pair().certify(measured).unwrap();
            assert_eq!(cert.certified_delay_s, t);
            assert_eq!(cert.report.delay_s, t);
            // What the server certifies for a client of the same config.
            let req = cfg.master_side().request("op", measured);
            match evaluate(&cfg.slave_side(), &req, measured, true) {
                Decision::Accept(c) => assert_eq!(c.certified_delay_s(), t),
                Decision::Refuse(r) => panic!("{name}: {r}"),
            }
        }
    }
    // The formula itself: max(bound, p99 x margin) + hold.
    assert_eq!(
        certified_delay_s(0.008, 1.5, Some(0.01), 0.0022),
        0.015 + 0.0022
    );
    assert_eq!(certified_delay_s(0.008, 1.5, None, 0.0022), 0.008 + 0.0022);
}

/// DESIGN §13 at the handshake: both sites run one channel; with the
/// passivity layer the pair is checked at the loops' own hold T_loc and
/// the Accept says so; without it at T; what neither covers is refused.
#[test]
fn the_accept_states_its_guarantee_and_a_channel_mismatch_is_refused() {
    use teleop_common::protocol::{Guarantee, PassivityMode};
    let off = preset("loopback");
    let tdpa = off.with_overrides(&["passivity.mode=tdpa".into()]).unwrap();
    let key = || KeyShare([7; 32]);

    // Off: Llewellyn at T, checked at T.
    let req = off.master_side().request("op", Some(300e-6));
    let a = accepted(evaluate(&off.slave_side(), &req, Some(300e-6), false)).accept(1, key(), "s");
    assert_eq!(a.guarantee, Guarantee::Llewellyn);
    assert_eq!(a.checked_delay_s, a.certified_delay_s);
    assert!(a.validate().is_ok());

    // Tdpa: the layer, Llewellyn at T_loc = 1/f_m + 1/f_s (0.2 ms); T stays
    // eq. 9.2 (the supervisor's and the watchdog's).
    let req = tdpa.master_side().request("op", Some(300e-6));
    assert_eq!(req.passivity_mode, PassivityMode::Tdpa);
    let c = accepted(evaluate(&tdpa.slave_side(), &req, Some(300e-6), false));
    let a = c.accept(2, key(), "s");
    assert_eq!(a.guarantee, Guarantee::PassivityLayer);
    assert!(
        (a.checked_delay_s - 2e-4).abs() < 1e-15,
        "{}",
        a.checked_delay_s
    );
    assert!((a.certified_delay_s - 0.0102).abs() < 1e-12);
    assert!(a.validate().is_ok());
    let text = a.public().guarantee_text();
    assert!(
        text.contains("passivity layer") && text.contains("T_loc = 0.200 ms"),
        "{text}"
    );

    // A round trip the stiff gains do not tolerate (100 ms, above loopback's
    // 48.8 ms): refused without the layer, accepted with it.
    let slow = Some(0.1);
    let req = off.master_side().request("op", slow);
    match evaluate(&off.slave_side(), &req, slow, false) {
        Decision::Refuse(r) => assert!(*unstable(&r).2 > 0.1, "{r}"),
        Decision::Accept(_) => panic!("loopback's gains accepted at 100 ms without the layer"),
    }
    let req = tdpa.master_side().request("op", slow);
    let c = accepted(evaluate(&tdpa.slave_side(), &req, slow, false));
    assert_eq!(c.guarantee(), Guarantee::PassivityLayer);
    assert!(c.certified_delay_s() > 0.15);

    // Gains that fail even at T_loc (paper's): refused with the layer too,
    // naming the delay checked.
    let paper = preset("paper")
        .with_overrides(&["passivity.mode=tdpa".into()])
        .unwrap();
    let req = paper.master_side().request("op", None);
    match evaluate(&paper.slave_side(), &req, None, false) {
        Decision::Refuse(r) => {
            let at = *unstable(&r).2;
            assert!(
                (at - paper.pair().local_hold_delay_s()).abs() < 1e-15,
                "{r}"
            );
        }
        Decision::Accept(_) => panic!("paper's gains accepted with the layer"),
    }

    // The two sites on different channels: refused before any check, naming
    // the key and both modes, either way round.
    for (client, server) in [(&off, &tdpa), (&tdpa, &off)] {
        let req = client.master_side().request("op", None);
        match evaluate(&server.slave_side(), &req, None, false) {
            Decision::Refuse(r @ Refusal::PassivityMismatch { .. }) => {
                let why = r.to_string();
                let (cm, sm) = (client.passivity.mode, server.passivity.mode);
                assert!(
                    why.contains(&format!("passivity.mode = {cm} on the client"))
                        && why.contains(&format!("passivity.mode = {sm} on the server")),
                    "{why}"
                );
                assert!(HandshakeReply::Refuse(r).validate().is_ok());
            }
            other => panic!("{other:?}"),
        }
    }
}
