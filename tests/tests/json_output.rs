//! `--json` means JSON: every command of every binary that has the flag
//! prints exactly one JSON document on stdout and nothing else (the text
//! for a person goes to stderr), so `... --json | jq .` works. Each command
//! runs in a cheap variant: short durations, no peer where none is needed.
//!
//! The commands run one at a time (a lock): the demo runs two 10 kHz loops,
//! and anything beside them on a 2-core machine would starve them.

mod support;

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::sync::Mutex;
use support::{bin, free_port, strings};

static ONE_AT_A_TIME: Mutex<()> = Mutex::new(());

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-json-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Run `binary args` to its end (stdin closed) and return its output.
fn run(binary: &str, args: &[String]) -> Output {
    let _one = ONE_AT_A_TIME.lock().unwrap_or_else(|p| p.into_inner());
    Command::new(bin(binary))
        .args(args)
        .env("RUST_LOG", "info,zenoh=warn")
        .stdin(Stdio::null())
        .output()
        .unwrap_or_else(|e| panic!("cannot run {binary}: {e}"))
}

/// The whole stdout must parse as one JSON document.
fn one_document(what: &str, out: &Output) -> Value {
    let stdout = String::from_utf8_lossy(&out.stdout);
    serde_json::from_str::<Value>(&stdout).unwrap_or_else(|e| {
        panic!(
            "{what}: stdout is not one JSON document ({e}; exit {}):\n--- stdout\n{stdout}\n--- stderr\n{}",
            out.status,
            String::from_utf8_lossy(&out.stderr)
        )
    })
}

fn stderr(out: &Output) -> String {
    String::from_utf8_lossy(&out.stderr).into_owned()
}

/// The directory of the binaries (for the demo's --bin-dir: no nested build).
fn bin_dir() -> PathBuf {
    bin("teleop-server").parent().unwrap().to_path_buf()
}

fn path(p: &Path) -> String {
    p.display().to_string()
}

#[test]
fn sim_stability() {
    let out = run(
        "teleop-sim",
        &strings(&["stability", "--preset", "loopback", "--json"]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_document("stability", &out);
    assert!(v["eta_min"].is_number(), "{v}");
    assert!(
        stderr(&out).contains("absolutely stable"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn sim_run_and_identify() {
    let dir = temp_dir("run");
    let free = dir.join("free");
    let out = run(
        "teleop-sim",
        &strings(&[
            "run",
            "--scenario",
            "free",
            "--set",
            "run.duration_s=0.3",
            "--json",
            "--out",
            &path(&free),
        ]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_document("run", &out);
    assert_eq!(v["steps"], 3000, "{v}");
    assert!(stderr(&out).contains("wrote"), "{}", stderr(&out));

    // identify needs sweeps: a short open-loop sweep writes them.
    let sweep = dir.join("sweep");
    let out = run(
        "teleop-sim",
        &strings(&[
            "run",
            "--scenario",
            "sweep",
            "--set",
            "run.duration_s=4",
            "--json",
            "--out",
            &path(&sweep),
        ]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    one_document("run sweep", &out);
    let out = run(
        "teleop-sim",
        &strings(&[
            "identify",
            "--json",
            "--train",
            &path(&sweep.join("train.csv")),
            "--test",
            &path(&sweep.join("test.csv")),
            "--out",
            &path(&dir.join("model.toml")),
        ]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_document("identify", &out);
    assert!(v["test_rms_pct"].is_number(), "{v}");
    assert!(stderr(&out).contains("model"), "{}", stderr(&out));
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sim_link() {
    let out = run(
        "teleop-sim",
        &strings(&[
            "link",
            "--proto",
            "tcp",
            "--listen",
            "127.0.0.1:0",
            "--target",
            &format!("127.0.0.1:{}", free_port()),
            "--duration",
            "0.3",
            "--json",
        ]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_document("link", &out);
    assert_eq!(v["event"], "final", "{v}");
    assert!(stderr(&out).contains("listening:"), "{}", stderr(&out));
}

#[test]
fn server_alone() {
    let port = free_port();
    let out = run(
        "teleop-server",
        &strings(&[
            "--rig",
            "json",
            "--listen",
            &format!("tcp/127.0.0.1:{port}"),
            "--duration",
            "1",
            "--json",
        ]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_document("teleop-server", &out);
    assert_eq!(v["stop_reason"], "duration", "{v}");
    assert!(
        stderr(&out).contains("teleop-server summary"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn client_without_a_server() {
    let port = free_port();
    let out = run(
        "teleop-client",
        &strings(&[
            "--rig",
            "json",
            "--connect",
            &format!("tcp/127.0.0.1:{port}"),
            "--wait-server",
            "0.5",
            "--json",
        ]),
    );
    assert_eq!(out.status.code(), Some(4), "{}", stderr(&out));
    let v = one_document("teleop-client", &out);
    assert_eq!(v["handshake"], "no_server", "{v}");
    assert!(
        stderr(&out).contains("teleop-client summary"),
        "{}",
        stderr(&out)
    );
}

#[test]
fn sim_demo_and_delay_effects() {
    let dir = temp_dir("demo");
    let out = run(
        "teleop-sim",
        &strings(&[
            "demo",
            "--duration",
            "2",
            "--rt-priority",
            "0",
            "--json",
            "--bin-dir",
            &path(&bin_dir()),
            "--out",
            &path(&dir.join("demo")),
        ]),
    );
    let v = one_document("demo", &out);
    // Accepted or refused (a loaded machine may refuse): one document either way.
    assert!(
        v["handshake"] == "accepted" || v["handshake"] == "refused",
        "{v}"
    );
    assert!(stderr(&out).contains("demo summary"), "{}", stderr(&out));

    let out = run(
        "teleop-sim",
        &strings(&[
            "delay-effects",
            // wan (the default): a loaded machine's probes cannot make the
            // handshake refuse it, and a refusal the certificate does not
            // predict is a failure (exit 1).
            "--case",
            "0:0",
            "--duration",
            "2",
            "--rt-priority",
            "0",
            "--json",
            "--bin-dir",
            &path(&bin_dir()),
            "--out",
            &path(&dir.join("delay-effects")),
        ]),
    );
    assert!(out.status.success(), "{}", stderr(&out));
    let v = one_document("delay-effects", &out);
    assert_eq!(v.as_array().map(Vec::len), Some(1), "{v}");
    assert!(v[0]["summary"]["handshake"].is_string(), "{v}");
    assert!(stderr(&out).contains("written:"), "{}", stderr(&out));
    std::fs::remove_dir_all(&dir).ok();
}
