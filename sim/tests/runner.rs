//! The offline runner: determinism, the accuracy targets of issue 3 (short
//! runs), the puncture, identification on the simulated sweeps, `--set`
//! validation, and the CLI's run/identify/plot.

use std::path::PathBuf;
use std::process::Command;
use teleop_common::config::Config;
use teleop_common::hysteresis::evaluate;
use teleop_sim::record::{read_csv, Row, STATE_ENGAGED, STATE_HOLD};
use teleop_sim::runner::identification::identification_sweeps;
use teleop_sim::runner::{RunOutput, RunRequest, Scenario, Summary};

fn request(scenario: Scenario, preset: &str, sets: &[&str]) -> RunRequest {
    RunRequest {
        scenario,
        config: Config::preset(preset).unwrap(),
        config_label: format!("preset {preset}"),
        preset: Some(preset.into()),
        sets: sets.iter().map(|s| s.to_string()).collect(),
        t1_s: None,
        t2_s: None,
        seed: None,
        model: None,
    }
}

fn run(scenario: Scenario, preset: &str, sets: &[&str]) -> RunOutput {
    request(scenario, preset, sets)
        .prepare()
        .unwrap()
        .execute()
        .unwrap()
}

/// The summary without its wall-clock figures.
fn deterministic(s: &Summary) -> Summary {
    Summary {
        realtime_factor: 0.0,
        realtime_factor_cpu: 0.0,
        ..s.clone()
    }
}

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-runner-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn same_seed_same_run_and_another_seed_differs() {
    let sets = ["run.duration_s=0.5"];
    let a = run(Scenario::Inject, "loopback", &sets);
    let b = run(Scenario::Inject, "loopback", &sets);
    assert_eq!(a.rows.len(), 5000);
    assert_eq!(a.rows, b.rows, "rows differ between two runs of one seed");
    assert_eq!(deterministic(&a.summary), deterministic(&b.summary));
    let mut r = request(Scenario::Inject, "loopback", &sets);
    r.seed = Some(2);
    let c = r.prepare().unwrap().execute().unwrap();
    assert_eq!(c.summary.seed, 2);
    let differing = a
        .rows
        .iter()
        .zip(&c.rows)
        .filter(|(x, y)| x.slave_position_m != y.slave_position_m)
        .count();
    assert!(
        differing > 4000,
        "only {differing} rows differ with another seed"
    );
}

#[test]
fn free_motion_tracks_within_a_tenth_of_a_percent_of_travel() {
    // The first 4 s of the chirp (0.2 -> 0.52 Hz, +-32 um).
    let out = run(Scenario::Free, "loopback", &["run.duration_s=4"]);
    let s = &out.summary;
    assert_eq!(s.engaged_pct, Some(100.0), "{:?}", s.hold);
    assert!(
        s.tracking_rms_pct_travel <= 0.1,
        "RMS {} nm",
        s.tracking_rms_nm
    );
    assert!(s.tracking_measured_rms_nm <= 100.0);
    assert!(
        s.force_tracking_rms_pct.is_none(),
        "no cell, no force figure"
    );
    assert_eq!(s.peak_force_n, 0.0);
    // It really moved: the needle covered tens of um.
    let xs: Vec<f64> = out.rows.iter().filter_map(|r| r.true_position_m).collect();
    let span =
        xs.iter().cloned().fold(f64::MIN, f64::max) - xs.iter().cloned().fold(f64::MAX, f64::min);
    assert!(span > 40e-6, "span {span} m");
    let st = s.stability.as_ref().unwrap();
    assert!(st.report.absolutely_stable);
    assert_eq!(s.master_torque_saturated_pct, Some(0.0));
}

fn first_index(rows: &[Row], t: f64) -> usize {
    rows.iter().position(|r| r.t_s >= t).unwrap_or(rows.len())
}

#[test]
fn inject_punctures_and_the_operator_feels_a_peak_then_the_drop() {
    let out = run(Scenario::Inject, "loopback", &[]);
    let s = &out.summary;
    let tp = s.puncture_time_s.expect("no puncture");
    let tf = s.puncture_felt_s.expect("the hand did not feel it");
    assert!(tf > tp && tf < tp + 0.3, "puncture {tp} s, felt {tf} s");
    // The membrane breaks at its threshold (3 mN by default).
    assert!((s.peak_force_n - 3e-3).abs() < 0.1e-3, "{}", s.peak_force_n);
    assert_eq!(s.engaged_pct, Some(100.0));
    // What the operator is rendered: rising to ~kf x 3 mN, then the drop.
    let k = first_index(&out.rows, tp);
    let rendered = |r: &Row| r.kf_fe_received_n.unwrap();
    let peak = out.rows[..k + 50]
        .iter()
        .map(rendered)
        .fold(f64::MIN, f64::max);
    let kf = Config::preset("loopback").unwrap().scaling.force;
    assert!(
        (peak - kf * 3e-3).abs() < 0.15 * kf * 3e-3,
        "rendered peak {peak} N"
    );
    let after = &out.rows[first_index(&out.rows, tp + 0.1)..first_index(&out.rows, tp + 0.3)];
    let after_max = after.iter().map(rendered).fold(f64::MIN, f64::max);
    assert!(
        after_max < 0.3 * peak,
        "still {after_max} N after the puncture"
    );
    // The needle was retracted in the end, back out of the cell.
    let last = out.rows.last().unwrap();
    assert!(last.true_position_m.unwrap() < 45e-6);
    assert!(s.force_reflection_rms_pct.unwrap() < 10.0);
}

#[test]
fn inject_delay_runs_with_the_papers_delays_and_wan_passes_the_check() {
    let out = run(Scenario::InjectDelay, "wan", &[]);
    let s = &out.summary;
    assert_eq!((s.t1_s, s.t2_s), (0.3, 0.1));
    let st = s.stability.as_ref().unwrap();
    assert!(st.report.absolutely_stable, "{st:?}");
    assert!(out.stability_warning.is_none());
    assert_eq!(s.parked_settled, Some(true));
    assert!(out.parking_warning.is_none());
    // T is the handshake's one formula, with T1 + T2 as the measured round
    // trip: max(0.5 s declared, 0.4 s x 1.5) + the exchange hold = 0.6022 s.
    let wan = Config::preset("wan").unwrap();
    let t = wan.certified_delay_s(Some(s.t1_s + s.t2_s));
    assert_eq!(st.certified_delay_s, t);
    assert_eq!(st.report.delay_s, t);
    assert!((t - 0.6022).abs() < 1e-9, "{t}");
    assert!(s.puncture_time_s.is_some());
    assert!(
        s.puncture_felt_s.unwrap() > s.puncture_time_s.unwrap() + 0.1,
        "T2 later"
    );
    // The slave starts moving T1 after the master.
    let moved = |f: &dyn Fn(&Row) -> f64| {
        let x0 = f(&out.rows[0]);
        out.rows
            .iter()
            .find(|r| (f(r) - x0).abs() > 1e-6)
            .unwrap()
            .t_s
    };
    let master = moved(&|r| r.master_angle_rad.unwrap() * 3.183e-5);
    let slave = moved(&|r| r.true_position_m.unwrap());
    assert!(
        (slave - master - 0.3).abs() < 0.05,
        "master {master} s, slave {slave} s"
    );
}

#[test]
fn the_papers_gains_are_flagged_and_do_not_latch_the_amplifier_in_hold() {
    let out = run(Scenario::InjectDelay, "paper", &[]);
    let s = &out.summary;
    assert!(!s.stability.as_ref().unwrap().report.absolutely_stable);
    assert!(out
        .stability_warning
        .as_deref()
        .unwrap()
        .contains("NOT absolutely stable"));
    // The paper's slave never settles while parked: said in the summary
    // and the warning, as the outcome it is (a live server refuses then).
    assert_eq!(s.parked_settled, Some(false));
    assert!(out
        .parking_warning
        .as_deref()
        .unwrap()
        .contains("did not settle"));
    // The slave rings (b̄s = 5 N s/m) far beyond what `wan` does, and the
    // supervisor holds.
    assert!(s.tracking_rms_nm > 2000.0, "{}", s.tracking_rms_nm);
    let hold = s.hold.expect("no hold");
    let rows_hold: Vec<&Row> = out
        .rows
        .iter()
        .filter(|r| r.state == Some(STATE_HOLD))
        .collect();
    assert!(rows_hold.len() > 10_000, "hold at {} s", hold.t_s);
    // In Hold the command is not pinned at an amplifier limit (it was,
    // for good, with the integral frozen while saturated).
    let cfg = Config::preset("paper").unwrap();
    let pinned = rows_hold
        .iter()
        .filter(|r| {
            let v = r.voltage_v.unwrap();
            v <= cfg.slave.amplifier.min_v || v >= cfg.slave.amplifier.max_v
        })
        .count();
    assert!(
        pinned * 2 < rows_hold.len(),
        "{pinned} of {} hold samples at a limit",
        rows_hold.len()
    );
    assert!(out.rows.iter().all(|r| r.voltage_v.unwrap().is_finite()));
    // The slave engages on the first master state, which arrives after T1:
    // the hundred samples after that are engaged (no hold at engagement).
    let first = out
        .rows
        .iter()
        .position(|r| r.state == Some(STATE_ENGAGED))
        .expect("the session engages");
    assert!(out.rows[first..first + 100]
        .iter()
        .all(|r| r.state == Some(STATE_ENGAGED)));
}

#[test]
fn open_loop_is_realistic_and_feedforward_is_within_two_percent() {
    let sweep = run(Scenario::Sweep, "loopback", &[]);
    let w = sweep.summary.hysteresis_width_pct_travel.unwrap();
    assert!((8.0..=15.0).contains(&w), "full-stroke loop width {w}%");
    let small = sweep.summary.small_signal_width_pct_travel.unwrap();
    assert!(
        (0.5..=4.0).contains(&small),
        "small-signal loop width {small}%"
    );
    let (train, test) = sweep.sweeps.as_ref().unwrap();
    assert_eq!(train.len(), 120_001);
    assert_eq!(test.len(), 120_001);

    let ff = run(Scenario::Feedforward, "loopback", &[]);
    let s = &ff.summary;
    assert!(
        s.tracking_rms_pct_travel <= 2.0,
        "{}%",
        s.tracking_rms_pct_travel
    );
    let after = s.hysteresis_width_pct_travel.unwrap();
    assert!(
        after < w / 4.0,
        "loop width {after}% after compensation, {w}% before"
    );
    assert!(s.stability.is_none());
}

#[test]
fn the_model_is_identified_on_the_training_sweep_and_judged_on_the_held_out_one() {
    let p = request(Scenario::Free, "loopback", &["run.duration_s=0.1"])
        .prepare()
        .unwrap();
    let (fit, train, test) = p.model_fit().unwrap();
    assert_eq!(fit.report.source, "identified");
    assert_eq!(fit.report.operators, 5);
    let (t2, h2) = identification_sweeps(&p.world, 1e-4).unwrap();
    assert_eq!(
        (&train, &test),
        (&t2, &h2),
        "the sweeps are the world's, reproducibly"
    );
    // The reported held-out error is the model's error on the held-out sweep.
    let again = evaluate(&fit.model, &test.voltage_v, &test.position_m).unwrap();
    assert_eq!(fit.report.test_rms_pct, again.rms_pct);
    assert_eq!(fit.report.test_max_pct, again.max_pct);
    assert!(fit.report.test_rms_pct < 1.5, "{}", fit.report.test_rms_pct);
    assert!(fit.report.test_max_pct < 3.5, "{}", fit.report.test_max_pct);
    // Judged on data it was not fitted to: worse than on its training data.
    assert!(fit.report.test_rms_pct > fit.report.train_rms_pct.unwrap());
    let out = p.execute().unwrap();
    assert_eq!(out.summary.identification, fit.report);
    assert_eq!(out.model, fit.model);
}

#[test]
fn unknown_set_keys_are_refused_by_name() {
    for (key, needle) in [
        (
            "world.cell.puncture_forse_n=1",
            "world.cell.puncture_forse_n",
        ),
        ("smcpe.gammma=3", "smcpe.gammma"),
        ("run.durration_s=3", "run.durration_s"),
        ("run.duration_s=-1", "run.duration_s"),
        ("world.stage.mass_kg=-1", "stage.mass_kg"),
        ("nosuch.key=1", "nosuch"),
        ("noequals", "noequals"),
    ] {
        let err = request(Scenario::Free, "loopback", &[key])
            .prepare()
            .unwrap_err()
            .to_string();
        assert!(err.contains(needle), "`{key}`: {err}");
    }
    // Known keys apply.
    let p = request(
        Scenario::Inject,
        "loopback",
        &[
            "world.cell.puncture_force_n=2e-3",
            "smcpe.gamma=300",
            "run.duration_s=2",
        ],
    )
    .prepare()
    .unwrap();
    assert_eq!(p.world.cell.puncture_force_n, 2e-3);
    assert_eq!(p.config.smcpe.gamma, 300.0);
    assert_eq!(p.settings.duration_s, 2.0);
    // The scenario's own world defaults are there, and --set overrides them.
    assert_eq!(p.world.cell.surface_position_m, 45e-6);
    let p = request(Scenario::Free, "loopback", &["world.cell.enabled=true"])
        .prepare()
        .unwrap();
    assert!(p.world.cell.enabled);
    // Open-loop scenarios have no link to delay.
    let mut r = request(Scenario::Sweep, "loopback", &[]);
    r.t1_s = Some(0.1);
    assert!(r.prepare().unwrap_err().to_string().contains("no link"));
}

// ---------------------------------------------------------------- CLI

fn cli() -> Command {
    Command::new(env!("CARGO_BIN_EXE_teleop-sim"))
}

#[test]
fn cli_run_writes_its_files_and_json() {
    let dir = temp_dir("run");
    let out = cli()
        .args([
            "run",
            "--scenario",
            "inject",
            "--set",
            "run.duration_s=0.3",
            "--json",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let printed: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let file: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap();
    for key in [
        "tracking_rms_nm",
        "tracking_max_nm",
        "tracking_rms_pct_travel",
        "force_tracking_rms_pct",
        "puncture_time_s",
        "peak_force_n",
        "voltage_saturated_pct",
        "steps",
        "realtime_factor",
        "stability",
        "identification",
    ] {
        assert!(printed.get(key).is_some(), "no `{key}` in {printed}");
    }
    assert_eq!(printed["steps"], 3000);
    assert_eq!(printed["tracking_rms_nm"], file["tracking_rms_nm"]);
    assert_eq!(printed["preset"], "loopback");
    let rows = read_csv(&dir.join("run.csv")).unwrap();
    assert_eq!(rows.len(), 3000);
    for f in [
        "position.png",
        "force.png",
        "hysteresis.png",
        "controller.png",
        "model.toml",
    ] {
        assert!(dir.join(f).exists(), "{f}");
    }
    // The record plots again.
    let pdir = dir.join("replot");
    let out = cli()
        .arg("plot")
        .arg(dir.join("run.csv"))
        .arg("--out")
        .arg(&pdir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(pdir.join("position.png").exists());
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cli_identify_fits_the_sweep_files_and_names_bad_lines() {
    let dir = temp_dir("identify");
    let out = cli()
        .args([
            "run",
            "--scenario",
            "sweep",
            "--set",
            "run.duration_s=4",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let model = dir.join("m.toml");
    let out = cli()
        .args(["identify", "--json", "--train"])
        .arg(dir.join("train.csv"))
        .arg("--test")
        .arg(dir.join("test.csv"))
        .arg("--out")
        .arg(&model)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let test_rms = j["test_rms_pct"].as_f64().unwrap();
    assert!(test_rms > 0.0 && test_rms < 1.5, "{j}");
    assert!(j["train_max_pct"].as_f64().unwrap() > j["train_rms_pct"].as_f64().unwrap());
    // How the structure was chosen (DESIGN eq. 3.18) is reported.
    let sel = &j["selection"];
    assert!(
        ["reference", "beats_reference"].contains(&sel["rule"].as_str().unwrap()),
        "{sel}"
    );
    assert_eq!(sel["reference"]["candidate"]["operators"], 5, "{sel}");
    assert_eq!(sel["min_fold_gain"], 0.05, "{sel}");
    // The model file is what `run --model` and the server load; run with it.
    let out = cli()
        .args(["run", "--scenario", "feedforward", "--json", "--model"])
        .arg(&model)
        .arg("--out")
        .arg(dir.join("ff"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let s: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(s["identification"]["source"], model.display().to_string());
    assert!((s["identification"]["test_rms_pct"].as_f64().unwrap() - test_rms).abs() < 1e-9);

    // A bad number on line 4: exit 2, the line named.
    let bad = dir.join("bad.csv");
    std::fs::write(
        &bad,
        "time_s,voltage_v,position_m\n0,0,0\n0.1,1,1e-6\n0.2,x,2e-6\n",
    )
    .unwrap();
    let out = cli()
        .args(["identify", "--train"])
        .arg(&bad)
        .arg("--out")
        .arg(dir.join("n.toml"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("line 4") && err.contains("voltage_v"), "{err}");
    // A missing column is named too.
    std::fs::write(&bad, "time_s,volts,position_m\n0,0,0\n").unwrap();
    let out = cli()
        .args(["identify", "--train"])
        .arg(&bad)
        .arg("--out")
        .arg(dir.join("n.toml"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("voltage_v"));
    // A record may lack columns, but not have bad numbers (`plot`).
    std::fs::write(&bad, "t_s,voltage_v\n0,1\n0.1,2\n").unwrap();
    let out = cli()
        .arg("plot")
        .arg(&bad)
        .arg("--out")
        .arg(dir.join("p"))
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(dir.join("p").join("controller.png").exists());
    std::fs::write(&bad, "t_s,voltage_v\n0,1\nabc,2\n").unwrap();
    let out = cli()
        .arg("plot")
        .arg(&bad)
        .arg("--out")
        .arg(dir.join("p"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    // The bad cell, named by its line, column and value.
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("line 3") && err.contains("t_s") && err.contains("abc"),
        "{err}"
    );
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn cli_refuses_an_unknown_set_key_with_exit_2() {
    let dir = temp_dir("badset");
    let out = cli()
        .args([
            "run",
            "--scenario",
            "free",
            "--set",
            "world.cell.nope=1",
            "--out",
        ])
        .arg(&dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("world.cell.nope"));
    std::fs::remove_dir_all(&dir).ok();
}
