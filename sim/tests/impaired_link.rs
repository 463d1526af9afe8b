//! The offline runner's impaired link (`run.link.*`, `runner::impaired`):
//! jitter, delay steps and loss as the relay does them, seeded, counted,
//! refused where they cannot run, and the termination lab with the
//! passivity layer over them. Deterministic (virtual time, seeded draws);
//! nothing is timed.

use teleop_common::config::Config;
use teleop_sim::runner::{RunError, RunOutput, RunRequest, Scenario};
use teleop_sim::terminations::{Environment, Grid, Lab, LabRequest};

fn request(scenario: Scenario, rtt_s: f64, seed: u64, sets: &[&str]) -> RunRequest {
    RunRequest {
        scenario,
        config: Config::preset("loopback").unwrap(),
        config_label: "preset loopback".into(),
        preset: Some("loopback".into()),
        sets: sets.iter().map(|s| s.to_string()).collect(),
        t1_s: Some(rtt_s / 2.0),
        t2_s: Some(rtt_s / 2.0),
        seed: Some(seed),
        model: None,
    }
}

fn run(rtt_s: f64, seed: u64, sets: &[&str]) -> RunOutput {
    request(Scenario::Free, rtt_s, seed, sets)
        .prepare()
        .unwrap()
        .execute()
        .unwrap()
}

const JITTER_LOSS: [&str; 5] = [
    "run.duration_s=5",
    "run.link.jitter_s=0.01",
    "run.link.loss=0.02",
    "run.link.proto=udp",
    "run.link.reorder=true",
];

#[test]
fn same_seed_same_run_and_every_drop_is_counted() {
    let a = run(0.02, 3, &JITTER_LOSS);
    let b = run(0.02, 3, &JITTER_LOSS);
    assert_eq!(a.rows, b.rows, "same seed, same run");
    let link = a
        .summary
        .link
        .as_ref()
        .expect("an impaired link is reported");
    assert_eq!(Some(link), b.summary.link.as_ref());
    for (dir, c) in [("m2s", link.m2s), ("s2m", link.s2m)] {
        // 1 kHz for 5 s.
        assert!(c.sent > 4900, "{dir}: {c:?}");
        // Binomial(~5000, 0.02): sd 10; 5 sd each side.
        let lost = c.lost as f64 / c.sent as f64;
        assert!((0.01..0.03).contains(&lost), "{dir}: {c:?}");
        // +-10 ms of jitter on messages 1 ms apart: most are overtaken.
        assert!(c.late > c.sent / 4, "{dir}: {c:?}");
        assert_eq!(c.order_held, 0, "{dir}: UDP with reordering holds none");
    }
    // Another seed: other draws, another run.
    let c = run(0.02, 4, &JITTER_LOSS);
    assert_ne!(a.rows, c.rows);
    // The session is certified for the worst round trip: 20 ms + 2 x 10.
    let st = a.summary.stability.as_ref().unwrap();
    assert!(
        (st.round_trip_s - 0.04).abs() < 1e-12,
        "{}",
        st.round_trip_s
    );
    assert!(a.summary.hold.is_none(), "{:?}", a.summary.hold);
}

#[test]
fn tcp_keeps_order_and_a_constant_link_reports_nothing() {
    let a = run(0.02, 1, &["run.duration_s=0.5", "run.link.jitter_s=0.005"]);
    let link = a.summary.link.as_ref().unwrap();
    assert_eq!((link.m2s.lost, link.m2s.late), (0, 0), "{link:?}");
    assert!(link.m2s.order_held > 100, "{link:?}");
    let b = run(0.02, 1, &["run.duration_s=0.5"]);
    assert!(b.summary.link.is_none());
}

fn refused(scenario: Scenario, sets: &[&str]) -> String {
    match request(scenario, 0.02, 1, sets).prepare() {
        Err(e @ RunError::Setting { .. }) => e.to_string(),
        other => panic!("expected a refusal, got {other:?}"),
    }
}

#[test]
fn what_cannot_run_is_refused_naming_the_key() {
    let e = refused(Scenario::Free, &["run.link.loss=0.02"]);
    assert!(e.contains("run.link.loss") && e.contains("udp"), "{e}");
    let e = refused(Scenario::Free, &["run.link.reorder=true"]);
    assert!(e.contains("run.link.reorder"), "{e}");
    let e = refused(Scenario::Free, &["run.link.jitter_s=0.01", "run.threads=2"]);
    assert!(e.contains("run.threads") && e.contains("run.link"), "{e}");
    let e = refused(Scenario::Sweep, &["run.link.jitter_s=0.01"]);
    assert!(e.contains("no link"), "{e}");
    let e = refused(Scenario::Free, &["run.link.delay_steps=1:0.2"]);
    assert!(
        e.contains("run.link.delay_steps") && e.contains("AT_S:T1_S:T2_S"),
        "{e}"
    );
    let e = refused(Scenario::Free, &["run.link.nope=1"]);
    assert!(e.contains("run.link.jitter_s"), "lists the known keys: {e}");
    // The constant link still runs on two threads.
    request(Scenario::Free, 0.02, 1, &["run.threads=2"])
        .prepare()
        .unwrap();
}

/// A delay step from 10 to 400 ms of round trip in the middle of a
/// session: certified for the larger, it does not hold, and the slave
/// receives nothing new for the 195 ms the new delay adds on its way.
#[test]
fn a_delay_step_takes_effect_at_its_time_without_a_hold() {
    let out = run(
        0.01,
        1,
        &["run.duration_s=2", "run.link.delay_steps=1:0.2:0.2"],
    );
    assert!(out.summary.hold.is_none(), "{:?}", out.summary.hold);
    let st = out.summary.stability.as_ref().unwrap();
    assert!((st.round_trip_s - 0.4).abs() < 1e-12);
    // The reference the slave follows stands still (Fp's tail apart) from
    // ~1.005 s, when the last state sent before the step arrives, to 1.2 s,
    // when the first one after it does.
    let largest_step = |from: f64, to: f64| {
        let r: Vec<f64> = out
            .rows
            .iter()
            .filter(|r| r.t_s >= from && r.t_s < to)
            .map(|r| r.slave_reference_m.unwrap())
            .collect();
        r.windows(2)
            .map(|w| (w[1] - w[0]).abs())
            .fold(0.0, f64::max)
    };
    let moving = largest_step(0.9, 1.0);
    assert!(moving > 1e-10, "{moving}");
    assert!(largest_step(1.06, 1.19) < 1e-3 * moving, "Fp's tail only");
    assert!(largest_step(1.25, 1.4) > 0.1 * moving, "moving again");
}

/// The released handle and a firm grip against `envs`, at no delay and at
/// `delay_s` minus the exchange hold, with the layer and `sets`: all
/// bounded, none held.
fn lab_subset_is_bounded(delay_s: f64, sets: &[&str], envs: &[Environment]) -> Lab {
    let mut all = vec!["passivity.mode=tdpa".to_string()];
    all.extend(sets.iter().map(|s| s.to_string()));
    let lab = Lab::new(LabRequest {
        config: Config::preset("loopback").unwrap(),
        config_label: "preset loopback".into(),
        preset: Some("loopback".into()),
        sets: all,
        delay_s: Some(delay_s),
        duration_s: None,
        grid: Grid {
            stiffness_n_per_m: vec![1000.0],
            damping_n_s_per_m: vec![2.0],
            environments: envs.to_vec(),
        },
    })
    .unwrap();
    // Every case of the grid: the released hand and the grip, at each delay.
    lab.run(|c| {
        assert!(c.bounded, "{} @ {} s: {}", c.termination, c.delay_s, c.why);
        assert!(
            c.hold.is_none(),
            "{} @ {} s: {:?}",
            c.termination,
            c.delay_s,
            c.hold
        );
    })
    .unwrap();
    lab
}

/// Issue #17 item 5 on a representative subset: `loopback`'s gains with the
/// layer over a lossy UDP link (2 %) at 100 ms, against the free stage and
/// the pressed cell.
#[test]
fn the_lab_with_the_layer_over_a_lossy_link_is_bounded() {
    let lab = lab_subset_is_bounded(
        0.1022,
        &["run.link.proto=udp", "run.link.loss=0.02"],
        &[Environment::Free, Environment::Cell],
    );
    assert!(lab.link().is_some_and(|l| l.loss == 0.02));
}

/// ... and across a step of the round trip from 10 to 400 ms at 0.8 s
/// (during the press of the cell, after the wall's), the wall included.
#[test]
fn the_lab_with_the_layer_across_a_delay_step_is_bounded() {
    let lab = lab_subset_is_bounded(
        0.0122,
        &["run.link.delay_steps=0.8:0.2:0.2"],
        &[Environment::Free, Environment::Cell, Environment::Wall],
    );
    assert_eq!(lab.link().unwrap().delay_steps.len(), 1);
}
