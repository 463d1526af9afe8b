//! `teleop-sim terminations` as a script sees it: one JSON document on
//! stdout with the fields the docs name, and the exit status (0 bounded and
//! certified, 1 a certified case not bounded, 2 bad input, 3 refused by the
//! certificate). Small grids and short runs; everything checked is
//! deterministic (virtual time, seeded noise), nothing is timed.

use serde_json::Value;
use std::process::{Command, Output};

fn lab(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_teleop-sim"))
        .arg("terminations")
        .args(args)
        .output()
        .unwrap()
}

/// The whole stdout must be one JSON document.
fn json_of(out: &Output) -> Value {
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not one JSON document ({e}):\n{}\nstderr:\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

fn check_case_fields(case: &Value) {
    for key in [
        "termination",
        "delay_s",
        "bounded",
        "verdict",
        "torque_saturated_pct",
        "voltage_saturated_pct",
        "oscillation_peak_nm",
        "oscillation_hz",
        "hold",
        "certified",
        "channels",
    ] {
        assert!(case.get(key).is_some(), "no `{key}` in {case}");
    }
    assert!(case["bounded"].is_boolean());
    assert!(case["delay_s"].as_f64().unwrap() >= 0.0);
    for key in ["torque_saturated_pct", "voltage_saturated_pct"] {
        let p = case[key].as_f64().unwrap();
        assert!((0.0..=100.0).contains(&p), "{key} = {p}");
    }
    // `hold` is null or a cause.
    assert!(case["hold"].is_null() || case["hold"].is_string(), "{case}");
}

fn names(doc: &Value) -> Vec<String> {
    doc["cases"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c["termination"].as_str().unwrap().to_string())
        .collect()
}

#[test]
fn the_papers_gains_at_1_ms_are_refused_run_anyway_and_unbounded() {
    let out = lab(&[
        "--preset",
        "paper",
        "--delay",
        "0.001",
        "--env",
        "free",
        "--stiffness",
        "1000",
        "--damping",
        "2",
        "--duration",
        "1.5",
        "--json",
    ]);
    assert_eq!(
        out.status.code(),
        Some(3),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let doc = json_of(&out);
    assert_eq!(doc["preset"], "paper");
    assert_eq!(doc["certified_delay_s"], 0.001);
    assert_eq!(doc["certificate_accepts"], false);
    assert_eq!(doc["all_bounded"], false);
    assert_eq!(doc["exit_code"], 3);
    // Released plus the one grip, at 0 and at T minus the exchange hold.
    let cases = doc["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 4, "{doc}");
    assert_eq!(
        names(&doc),
        [
            "released/free",
            "released/free",
            "k=1000 b=2/free",
            "k=1000 b=2/free"
        ]
    );
    let hold_s = doc["exchange_hold_s"].as_f64().unwrap();
    assert!((cases[1]["delay_s"].as_f64().unwrap() - (0.001 - hold_s)).abs() < 1e-9);
    for c in cases {
        check_case_fields(c);
        assert_eq!(c["certified"], false);
        assert_eq!(c["bounded"], false, "the paper's slave rings: {c}");
    }
    // The text for a person went to stderr, and says the certificate refuses.
    let text = String::from_utf8_lossy(&out.stderr);
    assert!(text.contains("REFUSES"), "{text}");
}

#[test]
fn a_certified_grid_exits_1_exactly_when_a_case_is_not_bounded() {
    let out = lab(&[
        "--preset",
        "loopback",
        "--env",
        "free,wall",
        "--stiffness",
        "1000",
        "--damping",
        "2",
        "--duration",
        "1.5",
        "--json",
    ]);
    let doc = json_of(&out);
    assert_eq!(doc["preset"], "loopback");
    assert_eq!(doc["certificate_accepts"], true);
    let t = doc["certified_delay_s"].as_f64().unwrap();
    assert!(
        (t - 0.0102).abs() < 1e-9,
        "loopback certifies 8 ms + 2.2 ms: {t}"
    );
    let cases = doc["cases"].as_array().unwrap();
    assert_eq!(cases.len(), 8);
    assert_eq!(names(&doc)[2], "k=1000 b=2/free");
    assert_eq!(names(&doc)[6], "k=1000 b=2/wall");
    for c in cases {
        check_case_fields(c);
        assert_eq!(c["certified"], true);
        // A firm, damped grip is a stable case, free and at the wall.
        if c["termination"]
            .as_str()
            .unwrap()
            .starts_with("k=1000 b=2/")
        {
            assert_eq!(c["bounded"], true, "{c}");
            assert!(c["hold"].is_null(), "{c}");
        }
    }
    // Whatever the released handle does on these gains (today: a limit
    // cycle at the torque limit), the status says it.
    let any_unbounded = cases.iter().any(|c| c["bounded"] == false);
    assert_eq!(doc["all_bounded"], !any_unbounded);
    let expected = if any_unbounded { 1 } else { 0 };
    assert_eq!(out.status.code(), Some(expected));
    assert_eq!(doc["exit_code"], expected);
    let listed = doc["unbounded"].as_array().unwrap().len();
    assert_eq!(
        listed,
        cases.iter().filter(|c| c["bounded"] == false).count()
    );
}

#[test]
fn bad_input_exits_2_naming_the_problem() {
    for (args, named) in [
        (&["--preset", "nope"][..], "nope"),
        (&["--preset", "loopback", "--delay", "-0.5"][..], "--delay"),
        (
            &["--preset", "loopback", "--set", "world.cell.nope=1"][..],
            "world.cell.nope",
        ),
        (
            &[
                "--preset",
                "loopback",
                "--set",
                "world.operator.hand_damping_n_s_per_m=1",
            ][..],
            "--damping",
        ),
        (
            &["--preset", "loopback", "--duration", "0.5"][..],
            "--duration",
        ),
    ] {
        let out = lab(args);
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(named), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
        assert!(out.stdout.is_empty(), "{args:?}");
    }
}

#[test]
fn help_documents_the_exit_codes() {
    let out = lab(&["--help"]);
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for s in [
        "Exit status",
        "  1  ",
        "  2  ",
        "  3  ",
        "--delay",
        "--duration",
    ] {
        assert!(help.contains(s), "no `{s}` in:\n{help}");
    }
}

/// Llewellyn's promise, checked in the time domain: every preset the
/// certificate accepts keeps every case of the full grid bounded (released
/// handle, grips up to 5000 N/m and 20 N s/m; free stage, cell, rigid wall;
/// at no delay and at the certified one). About 10 s per preset.
#[test]
fn every_accepted_preset_passes_every_case() {
    for preset in ["loopback", "wan"] {
        let out = lab(&["--preset", preset, "--json"]);
        let doc = json_of(&out);
        assert_eq!(doc["certificate_accepts"], true, "{preset}");
        assert_eq!(
            doc["unbounded"].as_array().map(|u| u.len()),
            Some(0),
            "{preset}: {}",
            doc["unbounded"]
        );
        assert_eq!(doc["all_bounded"], true, "{preset}");
        assert_eq!(doc["cases"].as_array().unwrap().len(), 102, "{preset}");
        assert_eq!(out.status.code(), Some(0), "{preset}");
    }
}
