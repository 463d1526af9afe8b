//! The offline loop on two threads (`Teleop::run_split`: the master's half
//! on its own core) is the loop on one (`Teleop::step`): the same samples
//! bit for bit, and the loop left in the same state, at delays that are
//! and are not whole link periods, with either direction's delay zero, and
//! with the master at another rate than the slave.

use teleop_common::config::Config;
use teleop_sim::runner::{RunRequest, Scenario, Teleop, TeleopSample};

/// A loop as `run` builds it.
fn teleop(scenario: Scenario, sets: &[&str], t1_s: f64, t2_s: f64) -> Teleop {
    let p = RunRequest {
        scenario,
        config: Config::preset("loopback").unwrap(),
        config_label: "loopback".into(),
        preset: Some("loopback".into()),
        sets: sets.iter().map(|s| s.to_string()).collect(),
        t1_s: Some(t1_s),
        t2_s: Some(t2_s),
        seed: None,
        model: None,
    }
    .prepare()
    .unwrap();
    let (fit, _, _) = p.model_fit().unwrap();
    p.teleop(&fit.model).unwrap()
}

/// Every value of a sample, as bits (NaN compares equal to itself).
fn bits(s: &TeleopSample) -> Vec<u64> {
    let r = &s.row;
    let o = |x: Option<f64>| x.map_or(u64::MAX - 1, f64::to_bits);
    vec![
        r.t_s.to_bits(),
        o(r.master_angle_rad),
        o(r.slave_reference_m),
        o(r.slave_position_m),
        o(r.voltage_v),
        o(r.fe_n),
        o(r.fh_n),
        o(r.kf_fe_received_n),
        o(r.rendered_force_n),
        o(r.s_m_per_s),
        o(r.pest_n),
        o(r.true_position_m),
        r.state.map_or(u64::MAX, u64::from),
        u64::from(s.engaged),
        u64::from(s.saturated),
        u64::from(s.master_saturated),
        s.master_scaled_m.to_bits(),
        s.cell_force_n.to_bits(),
    ]
}

/// `chunks` of samples, each either split (true) or stepped one by one;
/// then 50 steps more, which show the state the loop was left in.
fn run(lp: &mut Teleop, chunks: &[(usize, bool)]) -> Vec<Vec<u64>> {
    let mut out = Vec::new();
    for &(n, split) in chunks {
        if split {
            lp.run_split(n, |s| out.push(bits(s)));
        } else {
            for _ in 0..n {
                out.push(bits(&lp.step()));
            }
        }
    }
    for _ in 0..50 {
        out.push(bits(&lp.step()));
    }
    out
}

fn same(scenario: Scenario, sets: &[&str], t1_s: f64, t2_s: f64, n: usize) {
    let one = run(&mut teleop(scenario, sets, t1_s, t2_s), &[(n, false)]);
    let two = run(&mut teleop(scenario, sets, t1_s, t2_s), &[(n, true)]);
    // Split, stepped, split again: each hand-over leaves the same state.
    let mixed = run(
        &mut teleop(scenario, sets, t1_s, t2_s),
        &[(n / 3, true), (n / 3, false), (n - 2 * (n / 3), true)],
    );
    assert_eq!(one.len(), n + 50);
    for (name, other) in [("split", &two), ("mixed", &mixed)] {
        assert_eq!(other.len(), one.len(), "{name}: sample count");
        if let Some(k) = (0..one.len()).find(|&k| one[k] != other[k]) {
            panic!(
                "{scenario:?} {sets:?} T1 = {t1_s} s, T2 = {t2_s} s: {name} differs from the \
                 one-thread loop first at sample {k}:\n  one: {:?}\n  {name}: {:?}",
                one[k], other[k]
            );
        }
    }
    // Not a loop that sat still: the master moved the stage.
    let moved = one
        .iter()
        .map(|b| f64::from_bits(b[11]))
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), x| {
            (lo.min(x), hi.max(x))
        });
    assert!(
        moved.1 - moved.0 > 1e-7,
        "the stage barely moved: {moved:?}"
    );
}

#[test]
fn two_threads_make_the_same_samples_as_one_without_delay() {
    same(Scenario::Inject, &[], 0.0, 0.0, 12_000);
    same(Scenario::Free, &[], 0.0, 0.0, 6_000);
}

#[test]
fn two_threads_make_the_same_samples_as_one_across_a_delay() {
    // Not whole link periods, and unequal.
    same(Scenario::Free, &[], 0.000_35, 0.001_2, 6_000);
    // One direction without delay, the other long (the master runs far
    // ahead of, or behind, the slave).
    same(Scenario::Free, &[], 0.05, 0.0, 6_000);
    same(Scenario::Free, &[], 0.0, 0.05, 6_000);
    // Longer than the master's history and the sample ring together.
    same(Scenario::Free, &[], 0.35, 0.4, 12_000);
}

#[test]
fn two_threads_make_the_same_samples_as_one_at_other_rates() {
    // The master at a quarter of the slave's rate, the link at half of
    // the master's: events of the two halves at different instants.
    same(
        Scenario::Free,
        &["master.rate_hz=2500", "link.rate_hz=1250"],
        0.000_5,
        0.0,
        6_000,
    );
}

/// A whole `run` with `run.threads` set: its rows and its summary but the
/// timing.
fn run_with_threads(threads: &str) -> (Vec<teleop_sim::record::Row>, serde_json::Value) {
    let out = RunRequest {
        scenario: Scenario::Inject,
        config: Config::preset("loopback").unwrap(),
        config_label: "loopback".into(),
        preset: Some("loopback".into()),
        sets: vec![format!("run.threads={threads}"), "run.duration_s=2".into()],
        t1_s: Some(0.002),
        t2_s: Some(0.003),
        seed: None,
        model: None,
    }
    .prepare()
    .unwrap()
    .execute()
    .unwrap();
    let mut summary = serde_json::to_value(&out.summary).unwrap();
    assert_eq!(
        summary["loop_threads"],
        serde_json::json!(threads.parse::<u64>().unwrap())
    );
    for timing in ["realtime_factor", "realtime_factor_cpu", "loop_threads"] {
        summary.as_object_mut().unwrap().remove(timing);
    }
    (out.rows, summary)
}

#[test]
fn a_run_on_two_threads_records_and_reports_what_it_does_on_one() {
    let (rows_one, summary_one) = run_with_threads("1");
    let (rows_two, summary_two) = run_with_threads("2");
    assert_eq!(rows_one.len(), 20_000);
    assert!(rows_one == rows_two, "run.csv's rows differ");
    assert_eq!(summary_one, summary_two);
}

#[test]
fn run_threads_takes_one_or_two() {
    for bad in ["0", "3", "two", ""] {
        let err = RunRequest {
            scenario: Scenario::Free,
            config: Config::preset("loopback").unwrap(),
            config_label: "loopback".into(),
            preset: Some("loopback".into()),
            sets: vec![format!("run.threads={bad}")],
            t1_s: None,
            t2_s: None,
            seed: None,
            model: None,
        }
        .prepare()
        .err()
        .unwrap_or_else(|| panic!("run.threads={bad} was taken"))
        .to_string();
        assert!(
            err.contains("run.threads") && err.contains("1 or 2"),
            "{err}"
        );
    }
}
