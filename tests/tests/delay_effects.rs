//! `teleop-sim delay-effects` end to end: a case whose relay raises the
//! delay during the session, beside one the certificate refuses; and a
//! sweep whose sessions fail exits 1, names the case, and still writes the
//! table.
//!
//! The step case uses `wan`'s gains (T = 0.502 s): 200 ms of round trip
//! after the step is far inside it, and a loaded 2-core machine's probes
//! cannot push the handshake's T past what wan tolerates (0.81 s). What is
//! asserted is that the step reached the relay and the client saw it, not
//! the session's figures.

mod support;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use support::{bin, strings};

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-de-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn delay_effects(args: &[String]) -> Output {
    Command::new(bin("teleop-sim"))
        .arg("delay-effects")
        .args(args)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdin(Stdio::null())
        .output()
        .expect("cannot run teleop-sim")
}

fn document(out: &Output) -> Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str(&stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not one JSON document ({e}; exit {}):\n{stdout}\n--- stderr\n{}",
            out.status,
            stderr(out)
        )
    })
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn a_delay_step_reaches_the_relay_and_a_predicted_refusal_is_no_failure() {
    let dir = temp_dir("step");
    let bins = bin("teleop-server").parent().unwrap().to_path_buf();
    let out = delay_effects(&strings(&[
        "--case",
        "0.005:0.005,preset=wan,step=2:0.1:0.1",
        "--case",
        "0.05:0.05,preset=loopback",
        "--duration",
        "5",
        "--rt-priority",
        "0",
        "--json",
        "--bin-dir",
        &path(&bins),
        "--out",
        &path(&dir),
    ]));
    let v = document(&out);
    assert!(out.status.success(), "{v}\n{}", stderr(&out));
    let cases = v.as_array().expect("a list of outcomes");
    assert_eq!(cases.len(), 2, "{v}");

    let step = &cases[0];
    assert_eq!(step["label"], "RTT 10 -> 200 ms at 2 s, wan", "{step}");
    assert_eq!(step["expected"], "accept", "{step}");
    assert!(step["failure"].is_null(), "{step}");
    let s = &step["summary"];
    assert_eq!(s["handshake"], "accepted", "{s}");
    assert_eq!(s["delay_steps"].as_array().map(Vec::len), Some(1), "{s}");
    assert_eq!(s["delay_steps"][0]["t1_s"], 0.1, "{s}");
    assert!(s["delay_steps"][0]["at_s"].as_f64().unwrap() >= 2.0, "{s}");
    // The client's round trips after the step: 200 ms and more (before it,
    // 10 ms); the p99 is among them, whatever the load.
    let p99 = s["rtt_measured_p99_s"].as_f64().expect("a measured p99");
    assert!(p99 > 0.15, "round trip p99 {p99} s: the step was not seen");

    let refused = &cases[1];
    assert_eq!(refused["expected"], "refuse", "{refused}");
    assert_eq!(refused["summary"]["handshake"], "refused", "{refused}");
    assert!(refused["failure"].is_null(), "{refused}");

    let table = std::fs::read_to_string(dir.join("delay-effects.md")).unwrap();
    assert!(
        table.contains("| RTT 100 ms, loopback | refused (as the certificate predicts) |"),
        "{table}"
    );
    assert!(!table.contains("Failed cases"), "{table}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn failed_sessions_exit_1_name_the_case_and_keep_the_table() {
    let dir = temp_dir("fail");
    // Binaries that exit before they are ready: every session fails.
    let bins = dir.join("bin");
    std::fs::create_dir_all(&bins).unwrap();
    for name in ["teleop-server", "teleop-client"] {
        let p = bins.join(name);
        std::fs::write(&p, "#!/bin/sh\necho 'cannot start: no stage' >&2\nexit 1\n").unwrap();
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    }
    let out = delay_effects(&strings(&[
        "--case",
        "0:0",
        "--case",
        "0.01:0.01,label=second",
        "--duration",
        "2",
        "--json",
        "--bin-dir",
        &path(&bins),
        "--out",
        &path(&dir.join("out")),
    ]));
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let v = document(&out);
    assert_eq!(v.as_array().map(Vec::len), Some(2), "{v}");
    for o in v.as_array().unwrap() {
        let why = o["failure"].as_str().unwrap_or_default();
        assert!(
            why.contains("teleop-server exited before it was ready"),
            "{o}"
        );
        assert!(o["summary"].is_null(), "{o}");
    }
    assert!(err.contains("2 of 2 cases failed"), "{err}");
    assert!(err.contains("  second: the session failed"), "{err}");
    let table = std::fs::read_to_string(dir.join("out/delay-effects.md")).unwrap();
    assert!(table.contains("| second | failed |"), "{table}");
    assert!(table.contains("Failed cases"), "{table}");
    std::fs::remove_dir_all(&dir).ok();
}
