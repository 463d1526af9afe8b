//! `teleop-sim delay-effects`: the loopback demo (real server and client
//! processes, real Zenoh) through the delay relay at several delays, with the
//! same gains and the same simulated operator, and a table and a plot of what
//! the delay does to position tracking, force tracking and the operator's
//! feel (`teleop_sim::transparency`).
//!
//! Writes, in `--out`: `case-<n>/` (each session's records, logs, plots),
//! `delay-effects.csv`, `delay-effects.md` (the table), `delay-effects.json`
//! (every session's summary) and `delay-effects.png`. Prints the table on
//! stdout; with `--json`, stdout holds `delay-effects.json` instead and the
//! text goes to stderr.

use super::demo::{self, DemoSummary, Transparency};
use super::{preset_help, ConfigSource};
use anyhow::{bail, Context};
use serde::Serialize;
use std::fmt::Write as _;
use std::io::Write as _;
use std::path::{Path, PathBuf};
use teleop_common::fmt::num;
use teleop_common::protocol::HoldCause;
use teleop_sim::plot::{plot_panels, Panel, Series};
use teleop_sim::record::read_csv;
use teleop_sim::relay::Proto;

/// One session of the sweep: one-way delays and jitter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Case {
    pub t1_s: f64,
    pub t2_s: f64,
    pub jitter_s: f64,
}

impl std::str::FromStr for Case {
    type Err = String;
    fn from_str(text: &str) -> Result<Self, String> {
        let parts: Vec<&str> = text.split(':').collect();
        let (t1, t2, j) = match parts.as_slice() {
            [t1, t2] => (*t1, *t2, "0"),
            [t1, t2, j] => (*t1, *t2, *j),
            _ => {
                return Err(format!(
                    "{text:?}: expected T1_S:T2_S or T1_S:T2_S:JITTER_S"
                ))
            }
        };
        let num = |what: &str, v: &str| -> Result<f64, String> {
            let x: f64 = v
                .trim()
                .parse()
                .map_err(|_| format!("{text:?}: {what} {v:?} is not a number"))?;
            if x.is_finite() && (0.0..=10.0).contains(&x) {
                Ok(x)
            } else {
                Err(format!(
                    "{text:?}: {what} {}: must be within 0..=10 s",
                    v.trim()
                ))
            }
        };
        Ok(Case {
            t1_s: num("T1_S", t1)?,
            t2_s: num("T2_S", t2)?,
            jitter_s: num("JITTER_S", j)?,
        })
    }
}

impl Case {
    fn label(&self) -> String {
        let rtt_ms = (self.t1_s + self.t2_s) * 1e3;
        if self.jitter_s > 0.0 {
            format!("RTT {rtt_ms:.0} ms +-{:.0} ms jitter", self.jitter_s * 1e3)
        } else {
            format!("RTT {rtt_ms:.0} ms")
        }
    }
}

/// The default sweep: 0, 10, 100 and 400 ms of round trip split evenly, and
/// 100 ms with +-10 ms of jitter on each direction.
const DEFAULT_CASES: [Case; 5] = [
    Case {
        t1_s: 0.0,
        t2_s: 0.0,
        jitter_s: 0.0,
    },
    Case {
        t1_s: 0.005,
        t2_s: 0.005,
        jitter_s: 0.0,
    },
    Case {
        t1_s: 0.05,
        t2_s: 0.05,
        jitter_s: 0.0,
    },
    Case {
        t1_s: 0.2,
        t2_s: 0.2,
        jitter_s: 0.0,
    },
    Case {
        t1_s: 0.05,
        t2_s: 0.05,
        jitter_s: 0.01,
    },
];

/// Without --config or --preset: `wan`, not the other commands' `loopback`,
/// whose 10 ms certified round trip refuses the 100 and 400 ms cases.
pub const DEFAULT_PRESET: &str = "wan";

#[derive(clap::Args, Debug)]
#[command(mut_arg("preset", |a| a.help(preset_help(
    DEFAULT_PRESET,
    "certified for 0.5 s of round trip; loopback's 10 ms would refuse the 100 and 400 ms cases",
))))]
pub struct Args {
    /// Gains for every case.
    #[command(flatten)]
    pub source: ConfigSource,
    /// A case T1_S:T2_S[:JITTER_S] (repeatable) [default: 0, 10, 100, 400 ms
    /// of round trip, and 100 ms with +-10 ms jitter].
    #[arg(long = "case", value_name = "T1_S:T2_S[:JITTER_S]")]
    pub cases: Vec<Case>,
    /// Length of each session [s], > 0 and at most 3600 (the injection
    /// takes about 10 s: a shorter session ends before the puncture).
    #[arg(
        long,
        default_value_t = 15.0,
        value_name = "SECONDS",
        allow_negative_numbers = true
    )]
    pub duration: f64,
    /// Output directory.
    #[arg(long, default_value = "delay-effects-out", value_name = "DIR")]
    pub out: PathBuf,
    /// Zenoh transport and relay protocol.
    #[arg(long, value_enum, default_value_t = Proto::Tcp)]
    pub link_proto: Proto,
    /// SCHED_FIFO priority of both loops, 1-99 (0: normal scheduling, no
    /// --rt-priority passed to the binaries).
    #[arg(long, value_name = "PRIORITY", default_value_t = 50,
          value_parser = clap::value_parser!(i32).range(0..=99))]
    pub rt_priority: i32,
    /// Directory with teleop-server and teleop-client [default: next to this executable].
    #[arg(long, value_name = "DIR")]
    pub bin_dir: Option<PathBuf>,
    /// Print delay-effects.json (every session's summary) as one JSON
    /// document on stdout; the table and the sessions' text go to stderr.
    #[arg(long)]
    pub json: bool,
}

/// One case and the demo's summary of its session (`delay-effects.json`
/// holds a list of these).
#[derive(Serialize)]
struct Outcome {
    #[serde(skip)]
    case: Case,
    t1_s: f64,
    t2_s: f64,
    jitter_s: f64,
    summary: DemoSummary,
}

impl Outcome {
    fn new(case: Case, summary: DemoSummary) -> Self {
        Outcome {
            case,
            t1_s: case.t1_s,
            t2_s: case.t2_s,
            jitter_s: case.jitter_s,
            summary,
        }
    }
    /// A transparency figure, if the session had them.
    fn tr(&self, f: fn(&Transparency) -> Option<f64>) -> Option<f64> {
        self.summary.transparency.as_ref().and_then(f)
    }
    fn accepted(&self) -> bool {
        self.summary.accepted()
    }
}

/// A table cell: the figure, or "-" where it does not apply (the event it
/// needs did not happen, or the session was refused).
fn cell(v: Option<f64>, scale: f64, digits: usize) -> String {
    v.map_or("-".into(), |x| format!("{:.*}", digits, x * scale))
}

/// Table columns: header, unit, value.
type Column = (&'static str, fn(&Outcome) -> String);

const COLUMNS: [Column; 13] = [
    ("case", |o| o.case.label()),
    ("RTT measured [ms]", |o| {
        cell(o.summary.delays.rtt_measured_s, 1e3, 1)
    }),
    ("T1 / T2 measured [ms]", |o| {
        format!(
            "{} / {}",
            cell(o.summary.delays.t1_measured_s, 1e3, 1),
            cell(o.summary.delays.t2_measured_s, 1e3, 1)
        )
    }),
    ("certified T [ms]", |o| {
        cell(o.summary.certified_delay_s, 1e3, 1)
    }),
    ("master-slave position error rms [um]", |o| {
        cell(o.tr(|t| t.metrics.position_error_rms_m), 1e6, 2)
    }),
    ("slave tracking (gauge) rms [nm]", |o| {
        cell(o.summary.tracking_measured_rms_nm, 1.0, 0)
    }),
    ("force reflection rms [% of kf peak Fe]", |o| {
        cell(o.tr(|t| t.force_reflection_rms_pct), 1.0, 1)
    }),
    ("force tracking rms [% of peak rendered]", |o| {
        cell(o.tr(|t| t.force_tracking_rms_pct), 1.0, 1)
    }),
    ("felt puncture lag [ms]", |o| {
        cell(o.tr(|t| t.metrics.felt_puncture_lag_s), 1e3, 1)
    }),
    ("felt / true peak [%]", |o| {
        cell(o.tr(|t| t.metrics.felt_peak_ratio), 100.0, 0)
    }),
    ("needle travel after puncture [um]", |o| {
        cell(o.tr(|t| t.metrics.overshoot_after_puncture_m), 1e6, 2)
    }),
    ("states lost to slave / master", |o| {
        format!(
            "{} / {}",
            o.summary
                .delays
                .lost_to_slave
                .map_or("-".to_string(), |n| n.to_string()),
            o.summary.delays.lost_to_master
        )
    }),
    ("holds", |o| {
        let holds: Vec<String> = o
            .summary
            .server_holds
            .iter()
            .flatten()
            .filter_map(|e| e.cause)
            // The PeerLost after the client's exit is every run's end.
            .filter(|c| *c != HoldCause::PeerLost)
            .map(|c| format!("{c:?}"))
            .collect();
        if !o.accepted() {
            "refused".into()
        } else if holds.is_empty() {
            "none".into()
        } else {
            holds.join(" ")
        }
    }),
];

fn markdown(outcomes: &[Outcome], preset: &str, duration_s: f64) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Delay effects: {preset} gains, {} s injection sessions, loopback through the relay \
         (\"-\": the figure's event, contact or puncture, did not happen)\n",
        num(duration_s)
    );
    let _ = writeln!(
        s,
        "| {} |",
        COLUMNS.iter().map(|c| c.0).collect::<Vec<_>>().join(" | ")
    );
    let _ = writeln!(s, "|{}", " --- |".repeat(COLUMNS.len()));
    for o in outcomes {
        let _ = writeln!(
            s,
            "| {} |",
            COLUMNS
                .iter()
                .map(|c| (c.1)(o))
                .collect::<Vec<_>>()
                .join(" | ")
        );
    }
    s
}

fn csv(outcomes: &[Outcome]) -> anyhow::Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "t1_configured_s",
        "t2_configured_s",
        "jitter_configured_s",
        "handshake",
        "rtt_measured_s",
        "t1_measured_s",
        "t2_measured_s",
        "certified_delay_s",
        "position_error_rms_m",
        "position_error_max_m",
        "tracking_measured_rms_m",
        "force_reflection_rms_n",
        "force_reflection_rms_pct",
        "force_tracking_rms_n",
        "force_tracking_rms_pct",
        "felt_puncture_lag_s",
        "felt_peak_ratio",
        "overshoot_after_puncture_m",
        "operator_force_peak_n",
    ])?;
    let o2s = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
    for o in outcomes {
        w.write_record([
            o.case.t1_s.to_string(),
            o.case.t2_s.to_string(),
            o.case.jitter_s.to_string(),
            if o.accepted() { "accepted" } else { "refused" }.to_string(),
            o2s(o.summary.delays.rtt_measured_s),
            o2s(o.summary.delays.t1_measured_s),
            o2s(o.summary.delays.t2_measured_s),
            o2s(o.summary.certified_delay_s),
            o2s(o.tr(|t| t.metrics.position_error_rms_m)),
            o2s(o.tr(|t| t.metrics.position_error_max_m)),
            o2s(o.summary.tracking_measured_rms_nm.map(|x| x * 1e-9)),
            o2s(o.tr(|t| t.metrics.force_reflection_rms_n)),
            o2s(o.tr(|t| t.force_reflection_rms_pct)),
            o2s(o.tr(|t| t.metrics.force_tracking_rms_n)),
            o2s(o.tr(|t| t.force_tracking_rms_pct)),
            o2s(o.tr(|t| t.metrics.felt_puncture_lag_s)),
            o2s(o.tr(|t| t.metrics.felt_peak_ratio)),
            o2s(o.tr(|t| t.metrics.overshoot_after_puncture_m)),
            o2s(o.tr(|t| t.metrics.operator_force_peak_n)),
        ])?;
    }
    Ok(String::from_utf8(w.into_inner()?)?)
}

/// Stage position and handle force of every case against time from the
/// engagement, then the metrics against the measured round trip.
fn plot(path: &Path, outcomes: &[Outcome], preset: &str) -> anyhow::Result<()> {
    let mut position = Vec::new();
    let mut force = Vec::new();
    for o in outcomes.iter().filter(|o| o.accepted()) {
        let dir = PathBuf::from(&o.summary.out_dir);
        let srv = read_csv(&dir.join("server.csv"))?;
        let cli = read_csv(&dir.join("client.csv"))?;
        let t0 = o.summary.server_engaged_at_s.unwrap_or(0.0);
        // Every 10th sample: 1 kHz is plenty for a 1600 px wide figure.
        position.push(Series::new(
            o.case.label(),
            srv.iter()
                .step_by(10)
                .filter(|r| r.t_s >= t0)
                .filter_map(|r| Some((r.t_s - t0, r.slave_position_m? * 1e6)))
                .collect(),
        ));
        force.push(Series::new(
            o.case.label(),
            cli.iter()
                .step_by(10)
                .filter_map(|r| Some((r.t_s, r.kf_fe_received_n?)))
                .collect(),
        ));
    }
    let versus = |k: fn(&Transparency) -> Option<f64>, scale: f64| -> Vec<(f64, f64)> {
        outcomes
            .iter()
            .filter(|o| o.case.jitter_s == 0.0)
            .filter_map(|o| Some((o.summary.delays.rtt_measured_s? * 1e3, o.tr(k)? * scale)))
            .collect()
    };
    plot_panels(
        path,
        &format!("What delay does: {preset} gains, injection task through the relay"),
        &[
            Panel {
                title: "needle (stage) position".into(),
                x_label: "time since engagement [s]".into(),
                y_label: "xs [um]".into(),
                series: position,
            },
            Panel {
                title: "force felt at the handle".into(),
                x_label: "time since engagement [s]".into(),
                y_label: "kf Ff(Fe) rendered [N]".into(),
                series: force,
            },
            Panel {
                title: "position error and needle travel after the puncture".into(),
                x_label: "measured round trip [ms]".into(),
                y_label: "[um]".into(),
                series: vec![
                    Series::new(
                        "master-slave position error rms",
                        versus(|t| t.metrics.position_error_rms_m, 1e6),
                    ),
                    Series::new(
                        "needle travel after the puncture",
                        versus(|t| t.metrics.overshoot_after_puncture_m, 1e6),
                    ),
                ],
            },
            Panel {
                title: "the operator's feel".into(),
                x_label: "measured round trip [ms]".into(),
                y_label: "[ms] / [% of peak]".into(),
                series: vec![
                    Series::new(
                        "felt puncture lag [ms]",
                        versus(|t| t.metrics.felt_puncture_lag_s, 1e3),
                    ),
                    Series::new(
                        "force reflection rms [% of kf peak Fe]",
                        versus(|t| t.force_reflection_rms_pct, 1.0),
                    ),
                ],
            },
        ],
    )
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let cases: Vec<Case> = if a.cases.is_empty() {
        DEFAULT_CASES.to_vec()
    } else {
        a.cases.clone()
    };
    let preset = match (&a.source.config, &a.source.preset) {
        (Some(p), _) => p.display().to_string(),
        (None, Some(p)) => p.clone(),
        (None, None) => DEFAULT_PRESET.into(),
    };
    let source = ConfigSource {
        config: a.source.config.clone(),
        preset: a.source.config.is_none().then(|| preset.clone()),
    };
    // Bad input is reported before any session starts.
    source.load(DEFAULT_PRESET)?;
    demo::check_duration(a.duration)?;
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    // The text for a person: stdout, or stderr when stdout carries the JSON.
    let mut text: Box<dyn std::io::Write> = if a.json {
        Box::new(std::io::stderr())
    } else {
        Box::new(std::io::stdout())
    };
    let mut outcomes = Vec::new();
    for (i, case) in cases.iter().enumerate() {
        eprintln!(
            "delay-effects: case {}/{}: {} (t1 {} s, t2 {} s, jitter {} s)",
            i + 1,
            cases.len(),
            case.label(),
            num(case.t1_s),
            num(case.t2_s),
            num(case.jitter_s)
        );
        let d = demo::Args {
            source: source.clone(),
            duration: a.duration,
            out: a.out.join(format!("case-{}", i + 1)),
            json: false,
            port: None,
            set: Vec::new(),
            allow_unstable: false,
            spin_us: None,
            rt_priority: a.rt_priority,
            bin_dir: a.bin_dir.clone(),
            t1: Some(case.t1_s),
            t2: Some(case.t2_s),
            jitter: Some(case.jitter_s),
            loss: None,
            link_proto: a.link_proto,
            delay_steps: Vec::new(),
            link_seed: 1 + i as u64,
        };
        let (_, summary) = demo::session(&d)?;
        demo::print_text(&summary, &mut text)?;
        outcomes.push(Outcome::new(*case, summary));
    }
    if outcomes.is_empty() {
        bail!("no case to run");
    }
    let table = markdown(&outcomes, &preset, a.duration);
    std::fs::write(a.out.join("delay-effects.md"), &table)?;
    std::fs::write(a.out.join("delay-effects.csv"), csv(&outcomes)?)?;
    std::fs::write(
        a.out.join("delay-effects.json"),
        serde_json::to_string_pretty(&outcomes)?,
    )?;
    let png = a.out.join("delay-effects.png");
    if let Err(e) = plot(&png, &outcomes, &preset) {
        eprintln!("delay-effects: plot not written: {e:#}");
    }
    writeln!(text, "{table}")?;
    writeln!(
        text,
        "written: {}, {}, {}, {}",
        a.out.join("delay-effects.md").display(),
        a.out.join("delay-effects.csv").display(),
        a.out.join("delay-effects.json").display(),
        png.display()
    )?;
    if a.json {
        println!("{}", serde_json::to_string(&outcomes)?);
    }
    Ok(0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cases_parse_and_bad_ones_are_named() {
        let c: Case = "0.1:0.05".parse().unwrap();
        assert_eq!((c.t1_s, c.t2_s, c.jitter_s), (0.1, 0.05, 0.0));
        let c: Case = "0.1:0.05:0.002".parse().unwrap();
        assert_eq!(c.jitter_s, 0.002);
        assert!("0.1".parse::<Case>().unwrap_err().contains("expected"));
        assert!("0.1:x".parse::<Case>().unwrap_err().contains("T2_S"));
        assert!("0.1:-1".parse::<Case>().unwrap_err().contains("within"));
        assert_eq!(DEFAULT_CASES[3].label(), "RTT 400 ms");
        assert_eq!(DEFAULT_CASES[4].label(), "RTT 100 ms +-10 ms jitter");
    }
}
