//! A batch run (`PreparedRun::execute_in_batch`, the termination lab's
//! cases) is the run `execute_certified` makes, sample for sample, whether
//! its session starts from a kept parking or parks anew, and the lab's
//! report is the same on one thread or two.

use teleop_sim::runner::{ParkCache, PreparedRun, RunOutput, RunRequest, Scenario};
use teleop_sim::terminations::{Environment, Grid, Lab, LabRequest};

fn prepared(scenario: Scenario, rtt_s: f64, sets: &[&str]) -> PreparedRun {
    let mut sets = sets.to_vec();
    sets.push("run.duration_s=1.5");
    RunRequest::preset(scenario, "loopback", &sets, rtt_s / 2.0, rtt_s / 2.0)
        .unwrap()
        .prepare()
        .unwrap()
}

/// What a run leaves, with the figures that time the machine (and the
/// shutdown a batch leaves out) taken away.
fn outcome(r: Result<RunOutput, teleop_sim::runner::RunError>) -> String {
    match r {
        Ok(out) => {
            let mut summary = serde_json::to_value(&out.summary).unwrap();
            let m = summary.as_object_mut().unwrap();
            for key in [
                "realtime_factor",
                "realtime_factor_cpu",
                "shutdown_ramped_down",
            ] {
                assert!(m.remove(key).is_some(), "the summary has {key}");
            }
            // Debug prints every f64 so that it reads back to the same bits.
            format!("{summary}\n{:?}\n{:?}", out.rows, out.clipped)
        }
        Err(e) => format!("error: {e}"),
    }
}

#[test]
fn a_batch_run_is_the_run_whether_it_reuses_a_parking_or_not() {
    let cases: Vec<(Scenario, f64, Vec<&str>)> = vec![
        (Scenario::Free, 0.0, vec![]),
        (Scenario::Inject, 0.0, vec![]),
        (Scenario::Inject, 0.0, vec!["world.cell.kind=wall"]),
        (Scenario::Inject, 0.0, vec!["world.cell.enabled=false"]),
        (
            Scenario::Free,
            0.008,
            vec!["world.operator.hand_stiffness_n_per_m=1000"],
        ),
        (
            Scenario::Free,
            0.0,
            vec!["world.operator.hand_damping_n_s_per_m=20"],
        ),
        (Scenario::Inject, 0.008, vec!["world.cell.kind=wall"]),
        (Scenario::Inject, 0.008, vec![]),
        // A cell the needle passes while parking: never a kept parking.
        (
            Scenario::Inject,
            0.0,
            vec!["world.cell.surface_position_m=5e-6"],
        ),
        (
            Scenario::Inject,
            0.0,
            vec!["world.cell.kind=wall", "world.cell.surface_position_m=5e-6"],
        ),
    ];
    let (fit, _, _) = prepared(Scenario::Free, 0.0, &[]).model_fit().unwrap();
    let kept = ParkCache::default();
    for (scenario, rtt_s, sets) in &cases {
        let p = prepared(*scenario, *rtt_s, sets);
        let c = p.certificate().unwrap();
        let alone = outcome(p.execute_certified(&fit, &c));
        let batch = outcome(p.execute_in_batch(&fit, &c, &kept));
        assert!(
            alone == batch,
            "{} at {rtt_s} s with {sets:?}: the batch run differs",
            scenario.name()
        );
    }
    // Free and the cell's cases park alike per round trip; the reached
    // cell parks each time. Fewer parkings than runs, or nothing was kept.
    assert!(
        kept.parkings() < cases.len() - 2,
        "{} parkings for {} runs",
        kept.parkings(),
        cases.len()
    );
}

#[test]
fn the_lab_reports_the_same_on_one_thread_and_two() {
    let request = || LabRequest {
        config: teleop_common::config::Config::preset("loopback").unwrap(),
        config_label: "preset loopback".into(),
        preset: Some("loopback".into()),
        sets: Vec::new(),
        delay_s: None,
        duration_s: None,
        grid: Grid {
            stiffness_n_per_m: vec![0.0, 1000.0],
            damping_n_s_per_m: vec![2.0],
            environments: vec![Environment::Free, Environment::Cell, Environment::Wall],
        },
    };
    let report = |jobs: usize| {
        let lab = Lab::new(request()).unwrap();
        let mut seen = Vec::new();
        let r = lab
            .run_on(jobs, |c| seen.push(c.termination.clone()))
            .unwrap();
        // Each case is seen once, in the report's order.
        let names: Vec<String> = r.cases.iter().map(|c| c.termination.clone()).collect();
        assert_eq!(seen, names, "on {jobs} thread(s)");
        let mut v = serde_json::to_value(&r).unwrap();
        v.as_object_mut().unwrap().remove("run_time_s").unwrap();
        v
    };
    let one = report(1);
    assert!(one["cases"].as_array().unwrap().len() >= 9);
    assert_eq!(one, report(2));
}
