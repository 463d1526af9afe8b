//! `teleop-sim plot` as a user runs it: on a record, on a sweep file, on a
//! file that is neither, and its --help.

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-plot-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn plot(file: &Path, out: &Path) -> Output {
    Command::new(env!("CARGO_BIN_EXE_teleop-sim"))
        .arg("plot")
        .arg(file)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

fn text(b: &[u8]) -> String {
    String::from_utf8_lossy(b).into_owned()
}

fn is_png(p: &Path) -> bool {
    std::fs::read(p).is_ok_and(|b| b.len() > 8 && &b[1..4] == b"PNG")
}

#[test]
fn a_sweep_file_plots_as_a_sweep() {
    let d = dir("sweep");
    let f = d.join("train.csv");
    let mut csv = String::from("time_s,voltage_v,position_m\n");
    for k in 0..400 {
        let t = k as f64 * 5e-3;
        let v = 10.0 * (1.0 - (2.0 * (t % 1.0) - 1.0).abs());
        csv += &format!("{t},{v},{}\n", 11.3e-6 * v + 1e-6 * (v * 0.3).sin());
    }
    std::fs::write(&f, csv).unwrap();
    let o = plot(&f, &d.join("out"));
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));
    assert!(text(&o.stdout).contains("sweep.png"), "{}", text(&o.stdout));
    assert!(is_png(&d.join("out/sweep.png")));
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn a_file_that_is_neither_says_which_columns_it_wanted() {
    let d = dir("other");
    let f = d.join("x.csv");
    std::fs::write(&f, "time,volts\n0,1\n").unwrap();
    let o = plot(&f, &d.join("out"));
    assert_eq!(o.status.code(), Some(2));
    let e = text(&o.stderr);
    assert!(e.contains("line 1"), "{e}");
    assert!(e.contains("t_s"), "{e}");
    assert!(
        e.contains("time_s,voltage_v,position_m"),
        "names a sweep's columns: {e}"
    );
    assert!(e.contains("`time,volts`"), "names what it found: {e}");
    assert!(!e.contains("missing field"), "{e}");
    assert!(
        !d.join("out").exists(),
        "nothing created for a refused file"
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn a_partial_record_plots_what_it_has() {
    let d = dir("partial");
    let f = d.join("cut.csv");
    let mut csv = String::from("voltage_v,t_s,state\n");
    for k in 0..200 {
        let state = if k < 50 { 0 } else { 1 };
        csv += &format!(
            "{},{},{state}\n",
            (k as f64 * 0.1).sin() + 5.0,
            k as f64 * 1e-3
        );
    }
    std::fs::write(&f, csv).unwrap();
    let o = plot(&f, &d.join("out"));
    assert_eq!(o.status.code(), Some(0), "{}", text(&o.stderr));
    assert!(is_png(&d.join("out/controller.png")));
    assert!(
        !d.join("out/position.png").exists(),
        "no positions, no figure"
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn a_bad_cell_is_named_by_line_and_column() {
    let d = dir("bad");
    let f = d.join("run.csv");
    std::fs::write(&f, "t_s,voltage_v,state\n0,1,1\n0.001,abc,1\n").unwrap();
    let o = plot(&f, &d.join("out"));
    assert_eq!(o.status.code(), Some(2));
    let e = text(&o.stderr);
    assert!(e.contains("line 3") && e.contains("voltage_v `abc`"), "{e}");
    std::fs::write(&f, "t_s,voltage_v,state\n0,1,engaged\n").unwrap();
    let e = text(&plot(&f, &d.join("out")).stderr);
    assert!(
        e.contains("line 2") && e.contains("state `engaged`") && e.contains("0 idle"),
        "{e}"
    );
    std::fs::remove_dir_all(&d).ok();
}

#[test]
fn help_speaks_of_files_not_types() {
    let o = Command::new(env!("CARGO_BIN_EXE_teleop-sim"))
        .args(["plot", "--help"])
        .output()
        .unwrap();
    assert_eq!(o.status.code(), Some(0));
    let h = text(&o.stdout);
    assert!(!h.contains("::") && !h.contains("Row"), "{h}");
    assert!(
        h.contains("sweep") && h.contains("time_s,voltage_v,position_m"),
        "{h}"
    );
}
