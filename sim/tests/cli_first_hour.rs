//! Issue 15, a researcher's first hour, as a user runs `teleop-sim`: figures
//! that do not apply are null and not printed, one name per definition,
//! the sweep's time column checked, `stability`'s exit status, options the
//! same on every subcommand, `link`'s errors once and without colour codes,
//! numbers without float noise. Offline runs on virtual time and bad input
//! only: nothing here starts a server or times anything.

use serde_json::Value;
use std::io::{BufRead, BufReader, Write};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

const BIN: &str = env!("CARGO_BIN_EXE_teleop-sim");

fn sim(args: &[&str]) -> Output {
    Command::new(BIN)
        .args(args)
        .stdin(Stdio::null())
        .output()
        .unwrap()
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

fn json(o: &Output) -> Value {
    serde_json::from_slice(&o.stdout).unwrap_or_else(|e| {
        panic!(
            "stdout is not one JSON document ({e}):\n{}\nstderr:\n{}",
            stdout(o),
            stderr(o)
        )
    })
}

/// A fresh directory of this test's own.
fn temp_dir(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-first-hour-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn path(p: &Path) -> &str {
    p.to_str().unwrap()
}

// 1. Figures that do not apply are null, and not printed.

#[test]
fn a_run_that_ends_before_the_puncture_has_no_puncture_figures() {
    let dir = temp_dir("no-puncture");
    // The injection punctures at about 4.5 s; at 2 s the needle presses on
    // the cell, unbroken.
    let out = sim(&[
        "run",
        "--scenario",
        "inject",
        "--set",
        "run.duration_s=2",
        "--json",
        "--out",
        path(&dir),
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let v = json(&out);
    assert!(v["puncture_time_s"].is_null(), "{v}");
    assert!(v["puncture_felt_s"].is_null(), "{v}");
    assert!(v["peak_force_n"].as_f64().unwrap() > 0.0, "in contact: {v}");
    assert!(v["force_reflection_rms_pct"].is_number(), "{v}");
    let text = stderr(&out);
    assert!(text.contains("no puncture"), "{text}");
    assert!(!text.contains("puncture at"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn a_run_that_ends_before_contact_has_no_force_figures() {
    let dir = temp_dir("no-contact");
    let out = sim(&[
        "run",
        "--scenario",
        "inject",
        "--set",
        "run.duration_s=0.5",
        "--json",
        "--out",
        path(&dir),
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let v = json(&out);
    assert_eq!(v["peak_force_n"].as_f64(), Some(0.0), "{v}");
    for key in [
        "force_tracking_rms_pct",
        "force_reflection_rms_pct",
        "puncture_time_s",
        "puncture_felt_s",
    ] {
        assert!(v[key].is_null(), "{key}: {v}");
    }
    let text = stderr(&out);
    assert!(text.contains("no contact with the cell"), "{text}");
    assert!(!text.contains("RMS NaN"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

// 2. One name per definition.

#[test]
fn run_names_its_force_figures_by_definition_and_reflection_is_a_few_percent() {
    let dir = temp_dir("names");
    let out = sim(&["run", "--scenario", "inject", "--json", "--out", path(&dir)]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let v = json(&out);
    assert!(v["puncture_time_s"].is_number(), "{v}");
    // Rendered - kf Fe at the slave: the link and the force filter, a few %
    // with loopback (the demo's figure of the same name, 2.2 % in the issue).
    let reflection = v["force_reflection_rms_pct"].as_f64().unwrap();
    assert!(reflection > 0.0 && reflection < 10.0, "{reflection}");
    // Fh - rendered: the handle's own impedance force, another definition
    // under another name.
    assert!(v["force_tracking_rms_pct"].as_f64().unwrap() > reflection);
    assert!(v.get("force_error_rms_pct").is_none(), "{v}");
    let text = stderr(&out);
    assert!(
        text.contains("force reflection (rendered - kf Fe"),
        "{text}"
    );
    assert!(text.contains("force tracking (Fh - rendered"), "{text}");
    std::fs::remove_dir_all(&dir).ok();
}

// 3. identify checks the time column.

/// A copy of `src` (a sweep CSV) with its data rows changed by `edit`.
fn edited(src: &Path, dst: &Path, edit: impl Fn(&mut Vec<String>)) {
    let text = std::fs::read_to_string(src).unwrap();
    let mut lines: Vec<String> = text.lines().map(str::to_string).collect();
    edit(&mut lines);
    std::fs::write(dst, lines.join("\n") + "\n").unwrap();
}

#[test]
fn identify_refuses_a_sweep_whose_time_does_not_increase() {
    let dir = temp_dir("identify");
    let out = sim(&["run", "--scenario", "sweep", "--out", path(&dir)]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let train = dir.join("train.csv");
    let model = dir.join("m.toml");
    // The file as written: accepted.
    let out = sim(&["identify", "--train", path(&train), "--out", path(&model)]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));

    let bad = dir.join("bad.csv");
    // Line 1 is the header: line 6 holds t = 0.0004 s, line 7 0.0005 s.
    type Edit = Box<dyn Fn(&mut Vec<String>)>;
    let cases: [(&str, Edit, String); 4] = [
        (
            "two rows swapped",
            Box::new(|l: &mut Vec<String>| l.swap(5, 6)),
            "line 7: time_s 0.0004 does not increase (line 6 has 0.0005)".into(),
        ),
        (
            "a row repeated",
            Box::new(|l: &mut Vec<String>| {
                let r = l[6].clone();
                l.insert(7, r)
            }),
            "line 8: time_s 0.0005 does not increase (line 7 has 0.0005)".into(),
        ),
        (
            "reversed",
            Box::new(|l: &mut Vec<String>| l[1..].reverse()),
            "line 3: time_s".into(),
        ),
        (
            "negative time",
            Box::new(|l: &mut Vec<String>| {
                l[1] = l[1].replacen('0', "-1", 1);
            }),
            "line 2: time_s -1 is negative".into(),
        ),
    ];
    for (what, edit, want) in cases {
        edited(&train, &bad, edit);
        let out = sim(&["identify", "--train", path(&bad), "--out", path(&model)]);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{what}: {err}");
        assert!(
            err.contains(want.as_str()),
            "{what}: `{err}` lacks `{want}`"
        );
        assert!(err.contains("bad.csv"), "{what}: names the file: {err}");
    }
    // The held-out file is checked the same way.
    edited(&dir.join("test.csv"), &bad, |l| l.swap(5, 6));
    let out = sim(&[
        "identify",
        "--train",
        path(&train),
        "--test",
        path(&bad),
        "--out",
        path(&model),
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("does not increase"),
        "{}",
        stderr(&out)
    );
    std::fs::remove_dir_all(&dir).ok();
}

// 4. stability's exit status and --set.

#[test]
fn stability_exits_3_when_not_absolutely_stable_and_takes_set() {
    let out = sim(&["stability", "--preset", "paper"]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    assert!(stdout(&out).contains("absolutely stable at every round trip in [0, T]: NO"));
    let out = sim(&["stability", "--preset", "loopback", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert_eq!(json(&out)["certified"], true);
    // loopback tolerates about 49 ms: --set raises the declared bound past it.
    let out = sim(&[
        "stability",
        "--preset",
        "loopback",
        "--set",
        "link.delay_bound_s=0.2",
        "--json",
    ]);
    assert_eq!(out.status.code(), Some(3), "{}", stderr(&out));
    let v = json(&out);
    assert_eq!(v["absolutely_stable"], false, "{v}");
    assert!((v["delay_s"].as_f64().unwrap() - 0.2).abs() < 1e-12, "{v}");
    let out = sim(&["stability", "--set", "no.such_key=1"]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("no.such_key"), "{}", stderr(&out));
    // The help says so.
    let help = stdout(&sim(&["stability", "--help"]));
    assert!(help.contains("3  NOT absolutely stable"), "{help}");
    assert!(help.contains("--set <KEY=VALUE>"), "{help}");
}

// 5. Options: the default preset said, negative numbers reach validation.

#[test]
fn every_help_with_a_preset_says_its_default() {
    for (cmd, default) in [
        ("run", "[default: loopback"),
        ("demo", "[default: loopback"),
        ("stability", "[default: loopback"),
        ("terminations", "[default: loopback"),
        ("delay-effects", "[default: wan"),
    ] {
        let out = sim(&[cmd, "--help"]);
        assert_eq!(out.status.code(), Some(0), "{cmd}");
        let help = stdout(&out);
        assert!(
            help.contains(default),
            "{cmd} --help lacks `{default}`:\n{help}"
        );
    }
    // What the default is, stability uses without being told.
    let out = sim(&["stability", "--json"]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    for cmd in ["demo", "delay-effects"] {
        let help = stdout(&sim(&[cmd, "--help"]));
        assert!(help.contains("0: normal scheduling"), "{cmd}:\n{help}");
    }
}

#[test]
fn negative_numbers_get_the_options_own_message() {
    for (args, want) in [
        (
            &["demo", "--duration", "-5"][..],
            "--duration -5: must be > 0 s and at most 3600 s",
        ),
        (
            &["demo", "--duration", "0"][..],
            "--duration 0: must be > 0 s and at most 3600 s",
        ),
        (
            &["delay-effects", "--duration", "-5"][..],
            "--duration -5: must be > 0 s and at most 3600 s",
        ),
        (&["demo", "--t1", "-1"][..], "--t1 -1"),
        (&["stability", "--delay", "-1"][..], "--delay -1: must be"),
        (
            &["run", "--scenario", "inject", "--t1", "-1", "--out", "x"][..],
            "--t1",
        ),
        (
            &["run", "--scenario", "inject", "--seed", "-1", "--out", "x"][..],
            "--seed",
        ),
    ] {
        let out = sim(args);
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: `{err}` lacks `{want}`");
        assert!(!err.contains("unexpected argument"), "{args:?}: {err}");
        assert!(!err.contains("between"), "{args:?}: {err}");
    }
}

// 5, 6. link: locators as the other binaries write them; errors once.

/// `teleop-sim link` with piped stdin and stdout, stderr to a file (not a
/// terminal); the first stdout line is the `listening` event.
struct Link {
    child: std::process::Child,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
    listen: String,
}

impl Link {
    fn spawn(args: &[&str], stderr_file: &Path) -> Link {
        let mut child = Command::new(BIN)
            .arg("link")
            .args(args)
            .arg("--jsonl")
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(std::fs::File::create(stderr_file).unwrap())
            .spawn()
            .unwrap();
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let first: Value = serde_json::from_str(&lines.next().unwrap().unwrap()).unwrap();
        assert_eq!(first["event"], "listening", "{first}");
        let listen = first["listen"].as_str().unwrap().to_string();
        Link {
            child,
            lines,
            listen,
        }
    }

    fn say(&mut self, line: &str) -> Value {
        let stdin = self.child.stdin.as_mut().unwrap();
        writeln!(stdin, "{line}").unwrap();
        stdin.flush().unwrap();
        serde_json::from_str(&self.lines.next().unwrap().unwrap()).unwrap()
    }
}

/// A local TCP port nothing listens on (bound, then released).
fn closed_port() -> u16 {
    let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    l.local_addr().unwrap().port()
}

#[test]
fn link_takes_locators_says_each_error_once_and_logs_without_colour() {
    let dir = temp_dir("link");
    let log = dir.join("link.err");
    let target = format!("tcp/127.0.0.1:{}", closed_port());
    let mut link = Link::spawn(&["--listen", "tcp/127.0.0.1:0", "--target", &target], &log);
    // A control error: one event, and nothing more on stderr.
    let e = link.say("t1 -3");
    assert_eq!(e["event"], "error", "{e}");
    assert!(e["message"].as_str().unwrap().contains("--t1 -3"), "{e}");
    // A client whose upstream is refused: the relay warns through its log.
    let _client = std::net::TcpStream::connect(&link.listen).unwrap();
    let deadline = Instant::now() + Duration::from_secs(60);
    loop {
        let s = link.say("stats");
        if s["connect_failures"].as_u64().unwrap_or(0) >= 1 {
            break;
        }
        assert!(Instant::now() < deadline, "no connect failure counted: {s}");
        std::thread::sleep(Duration::from_millis(50));
    }
    let last = link.say("quit");
    assert_eq!(last["event"], "final", "{last}");
    assert!(link.child.wait().unwrap().success());
    let err = std::fs::read_to_string(&log).unwrap();
    assert!(
        !err.contains("must be a finite"),
        "the error again on stderr: {err}"
    );
    assert!(err.contains("cannot connect"), "{err}");
    assert!(!err.contains('\x1b'), "colour codes into a file: {err:?}");

    // Plain HOST:PORT with --proto, as before; a contradiction is refused.
    let out = sim(&[
        "link",
        "--proto",
        "udp",
        "--listen",
        "tcp/127.0.0.1:0",
        "--target",
        "127.0.0.1:9",
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("--listen says tcp where --proto says udp"),
        "{}",
        stderr(&out)
    );
    let out = sim(&[
        "link",
        "--listen",
        "127.0.0.1:0",
        "--target",
        "127.0.0.1:9",
        "--duration",
        "0.1",
    ]);
    assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
    assert!(stderr(&out).contains("give --proto"), "{}", stderr(&out));
    let out = sim(&[
        "link",
        "--listen",
        "udp/127.0.0.1:0",
        "--target",
        "udp/127.0.0.1:9",
        "--duration",
        "0.1",
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    assert!(
        stdout(&out).starts_with("listening: udp/127.0.0.1:"),
        "{}",
        stdout(&out)
    );
    std::fs::remove_dir_all(&dir).ok();
}

// 7. Numbers without float noise.

#[test]
fn stability_echoes_a_delay_with_four_significant_digits() {
    let out = sim(&[
        "stability",
        "--preset",
        "wan",
        "--delay",
        "0.40040000000000003",
    ]);
    assert_eq!(out.status.code(), Some(0), "{}", stderr(&out));
    let text = stdout(&out);
    assert!(text.contains("round-trip delay T = 0.4004 s"), "{text}");
    assert!(
        text.contains("for every round trip up to T = 0.4004 s"),
        "{text}"
    );
    // The suggestions' notes are teleop-common's words (its designer), not
    // this binary's: left to that crate.
    let own: Vec<&str> = text.lines().filter(|l| !l.contains(" now ")).collect();
    assert!(
        own.iter().all(|l| !l.contains("0.40040000000000003")),
        "{}",
        own.join("\n")
    );
}

// 8. demo's exit status is documented (the mapping is unit-tested in
// sim/src/cli/demo/mod.rs: no server needed).

#[test]
fn demo_help_gives_the_exit_statuses() {
    let help = stdout(&sim(&["demo", "--help"]));
    for want in [
        "3   the handshake was refused",
        "4   no server",
        "5   the session ended in a hold",
        "70  a loop panicked",
    ] {
        assert!(help.contains(want), "lacks `{want}`:\n{help}");
    }
}
