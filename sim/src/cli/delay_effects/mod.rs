//! `teleop-sim delay-effects`: the loopback demo (real server and client
//! processes, real Zenoh) through the delay relay at several links, and a
//! table and a plot of what the link does to position tracking, force
//! tracking and the operator's feel (`teleop_sim::transparency`).
//!
//! A case (`case.rs`) is a link (delays, jitter, loss, transport, delay
//! steps) and, when it names them, its gains and passivity mode; `--tdpa`
//! is issue 17's sweep. Every case is checked before the first session
//! starts. Each session's outcome is judged against what the certificate
//! predicts (`judge`); a failed session is recorded as failed and the sweep
//! goes on; the exit status is 1 when any case failed.
//!
//! Writes, in `--out`: `case-<n>/` (each session's records, logs, plots),
//! `delay-effects.csv`, `delay-effects.md` (the table), `delay-effects.json`
//! (every case's outcome and summary) and `delay-effects.png`. Prints the
//! table on stdout; with `--json`, stdout holds `delay-effects.json`
//! instead and the text goes to stderr.

mod case;
mod plot;
mod table;

use super::demo::{self, DelayStep, DemoSummary, Transparency};
use super::{preset_help, ConfigSource};
use anyhow::{bail, Context};
use case::{Case, Expect, Gains};
use serde::Serialize;
use std::io::Write as _;
use std::path::PathBuf;
use teleop_common::config::PassivityMode;
use teleop_common::fmt::num;
use teleop_sim::relay::Proto;

/// Without --config or --preset: `wan`, not the other commands' `loopback`,
/// whose 10 ms certified round trip refuses the 100 and 400 ms cases.
pub const DEFAULT_PRESET: &str = "wan";

/// Length of a session without `--duration` [s]; the `--tdpa` sweep's is
/// the 20 s (its drift target is at the end of a 20 s session).
const DEFAULT_DURATION_S: f64 = 15.0;
const TDPA_DURATION_S: f64 = 20.0;

#[derive(clap::Args, Debug)]
#[command(mut_arg("preset", |a| a.help(preset_help(
    DEFAULT_PRESET,
    "certified for 0.5 s of round trip; loopback's 10 ms would refuse the 100 and 400 ms cases",
))))]
#[command(after_long_help = "\
A case (--case, repeatable): T1_S:T2_S[:JITTER_S] (one-way delays master -> slave and
back, the half-width of a uniform jitter on each), then any of, comma-separated:
  preset=NAME | config=FILE   this case's gains (else the sweep's --preset/--config)
  passivity=off|tdpa          this case's passivity.mode (DESIGN §13)
  loss=FRACTION               drop probability per datagram, each way, 0 <= loss < 1 (UDP only)
  proto=tcp|udp               this case's transport (else --link-proto)
  step=AT_S:T1_S:T2_S[:LOSS]  new one-way delays (and loss, UDP) at AT_S after the client starts
                              (repeatable)
  set=KEY=VALUE               a config override, after the sweep's --set (repeatable)
  label=TEXT                  the case's name in the table and the plot
e.g. --case 0.005:0.005,preset=loopback,passivity=tdpa,step=5:0.2:0.2
     --case 0.05:0.05,loss=0.02,proto=udp

--tdpa runs issue 17's sweep (20 s sessions unless --duration): for each link of RTT 0, 10,
100, 400 ms, 100 ms +-50 ms jitter, a step 10 -> 400 ms at 5 s, 100 ms with 2 % UDP loss
(from the start, and from 8 s, after the handshake):
wan without the layer, then loopback with passivity.mode=tdpa (declaring wan's 0.5 s delay
bound: the layer makes the gains' check independent of it, the supervisor's delay and watchdog
rules still count from it); then free motion (no cell): loopback at RTT 0 without the layer,
loopback + tdpa at 400 ms.

Each case's handshake is predicted from the certificate (refused when the gains fail at the
configured round trip, accepted when they pass with the jitter and 5 ms of load on it).

Exit status: 0 every case ran as predicted; 1 a case failed (its session failed, was refused
where the certificate accepts, accepted where it refuses, or recorded nothing): the table and
the files are written first, and stderr names each failed case and why; 2 bad input.")]
pub struct Args {
    /// Gains for every case that names none.
    #[command(flatten)]
    pub source: ConfigSource,
    /// A case T1_S:T2_S[:JITTER_S][,KEY=VALUE...] (repeatable; keys below)
    /// [default: 0, 10, 100, 400 ms of round trip, and 100 ms with +-10 ms
    /// jitter].
    #[arg(long = "case", value_name = case::SYNTAX)]
    pub cases: Vec<Case>,
    /// Issue 17's sweep: wan without the passivity layer against loopback
    /// with it, at every link of the issue (see below).
    #[arg(long, conflicts_with_all = ["cases", "preset", "config"])]
    pub tdpa: bool,
    /// Length of each session [s], > 0 and at most 3600 (the injection
    /// takes about 10 s: a shorter session ends before the puncture)
    /// [default: 15, 20 with --tdpa].
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Config override for every case, KEY=VALUE (repeatable).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Output directory.
    #[arg(long, default_value = "delay-effects-out", value_name = "DIR")]
    pub out: PathBuf,
    /// Zenoh transport and relay protocol of the cases that name none.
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
    /// Print delay-effects.json (every case's outcome and summary) as one
    /// JSON document on stdout; the table and the sessions' text go to stderr.
    #[arg(long)]
    pub json: bool,
}

/// One case and what became of it (`delay-effects.json` holds a list of
/// these).
#[derive(Serialize)]
pub struct Outcome {
    #[serde(skip)]
    pub case: Case,
    pub label: String,
    /// The gains: the preset or the file.
    pub gains: String,
    pub passivity: PassivityMode,
    pub t1_s: f64,
    pub t2_s: f64,
    pub jitter_s: f64,
    pub loss: f64,
    pub link_proto: Proto,
    pub delay_steps: Vec<DelayStep>,
    /// What the certificate predicts for the handshake.
    pub expected: Expect,
    /// The demo's exit status (None: the session did not run to its end).
    pub exit_status: Option<i32>,
    /// Why the case failed; None when it ran as predicted.
    pub failure: Option<String>,
    /// The demo's summary (None: the session failed before it had one).
    pub summary: Option<DemoSummary>,
}

impl Outcome {
    /// A transparency figure, if the session had them.
    fn tr(&self, f: fn(&Transparency) -> Option<f64>) -> Option<f64> {
        self.summary.as_ref()?.transparency.as_ref().and_then(f)
    }
    fn accepted(&self) -> bool {
        self.summary.as_ref().is_some_and(DemoSummary::accepted)
    }
    fn summary_field<T>(&self, f: impl Fn(&DemoSummary) -> Option<T>) -> Option<T> {
        self.summary.as_ref().and_then(f)
    }
}

/// Why a session's outcome is a failure, or None: the session ran as the
/// certificate predicts. A hold is a result (the table's column), not a
/// failure, unless no state ever reached one site; a refusal is one only
/// where the certificate accepts.
pub fn judge(expected: Expect, session: &anyhow::Result<(i32, DemoSummary)>) -> Option<String> {
    let (code, s) = match session {
        Err(e) => return Some(format!("the session failed: {e:#}")),
        Ok(r) => r,
    };
    if !s.accepted() {
        let why = s.refusal.as_deref().unwrap_or("(no reason given)");
        return (expected == Expect::Accept).then(|| {
            format!("refused, where the certificate accepts these gains at this link: {why}")
        });
    }
    if expected == Expect::Refuse {
        return Some(
            "accepted, where the certificate refuses these gains at this link's round trip".into(),
        );
    }
    if s.transparency.is_none() {
        return Some(format!(
            "accepted, but the records hold nothing to measure (no engaged sample on the \
             two sites' shared clock; demo exit status {code}): see {}",
            s.out_dir
        ));
    }
    // A hold is a result, but not a route that never carried a state:
    // then nothing of the session was teleoperation (seen: a declaration
    // lost on UDP at the start, the session held on EchoStale at once).
    for (side, rate) in [
        ("the client", s.link_rate_to_master_hz),
        ("the server", s.link_rate_to_slave_hz),
    ] {
        if rate.is_none() {
            return Some(format!(
                "accepted, but no state ever reached {side}: the route never carried the \
                 session (demo exit status {code}): see {}",
                s.out_dir
            ));
        }
    }
    match *code {
        0 | 5 => None,
        c => Some(format!(
            "the demo exited {c} ({}): see {}",
            match c {
                4 => "the server was lost",
                70 => "a loop panicked",
                _ => "a process failed",
            },
            s.out_dir
        )),
    }
}

/// A case made ready to run: its demo arguments and its prediction.
struct Planned {
    case: Case,
    demo: demo::Args,
    gains: String,
    passivity: PassivityMode,
    expected: Expect,
}

/// Check every case before the first session: its config with every
/// override, its link, its steps, its prediction. The error names the case.
fn plan(a: &Args, cases: Vec<Case>, duration_s: f64) -> anyhow::Result<Vec<Planned>> {
    let mut out = Vec::new();
    for (i, c) in cases.into_iter().enumerate() {
        let name = format!("case {} ({})", i + 1, c.label());
        let source = match &c.gains {
            Some(Gains::Preset(p)) => ConfigSource {
                config: None,
                preset: Some(p.clone()),
            },
            Some(Gains::Config(f)) => ConfigSource {
                config: Some(f.clone()),
                preset: None,
            },
            None => ConfigSource {
                config: a.source.config.clone(),
                preset: a
                    .source
                    .config
                    .is_none()
                    .then(|| a.source.preset.clone().unwrap_or(DEFAULT_PRESET.into())),
            },
        };
        let proto = c.proto_or(a.link_proto);
        if c.loss > 0.0 && proto == Proto::Tcp {
            bail!(
                "{name}: loss={} on TCP: the relay drops datagrams, not parts of a stream; add \
                 proto=udp to the case or pass --link-proto udp",
                c.loss
            );
        }
        let d = demo::Args {
            source: source.clone(),
            duration: duration_s,
            out: a.out.join(format!("case-{}", i + 1)),
            json: false,
            port: None,
            set: c.overrides(&a.set),
            allow_unstable: false,
            spin_us: None,
            rt_priority: a.rt_priority,
            bin_dir: a.bin_dir.clone(),
            t1: Some(c.t1_s),
            t2: Some(c.t2_s),
            jitter: Some(c.jitter_s),
            loss: (c.loss > 0.0).then_some(c.loss),
            link_proto: proto,
            delay_steps: c.steps.clone(),
            link_seed: 1 + i as u64,
        };
        let (cfg, _) = demo::check(&d).with_context(|| name.clone())?;
        let expected = case::expect(&cfg, &c).map_err(|e| anyhow::anyhow!("{name}: {e}"))?;
        out.push(Planned {
            gains: c.gains.as_ref().map_or_else(
                || {
                    let (label, preset) = source.label(DEFAULT_PRESET);
                    preset.unwrap_or(label)
                },
                case::gains_name,
            ),
            passivity: cfg.passivity.mode,
            case: c,
            demo: d,
            expected,
        });
    }
    Ok(out)
}

/// Run one planned case and judge it.
fn run_case(p: Planned, text: &mut dyn std::io::Write) -> anyhow::Result<Outcome> {
    let result = demo::session(&p.demo);
    let failure = judge(p.expected, &result);
    let (exit_status, summary) = match result {
        Ok((code, s)) => {
            demo::print_text(&s, text)?;
            (Some(code), Some(s))
        }
        Err(_) => (None, None),
    };
    if let Some(f) = &failure {
        eprintln!("delay-effects: {}: FAILED: {f}", p.case.label());
    }
    Ok(Outcome {
        label: p.case.label(),
        gains: p.gains,
        passivity: p.passivity,
        t1_s: p.case.t1_s,
        t2_s: p.case.t2_s,
        jitter_s: p.case.jitter_s,
        loss: p.case.loss,
        link_proto: p.demo.link_proto,
        delay_steps: p.case.steps.clone(),
        expected: p.expected,
        exit_status,
        failure,
        summary,
        case: p.case,
    })
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let duration_s = a.duration.unwrap_or(if a.tdpa {
        TDPA_DURATION_S
    } else {
        DEFAULT_DURATION_S
    });
    demo::check_duration(duration_s)?;
    let cases: Vec<Case> = if a.tdpa {
        case::tdpa_cases(duration_s)
    } else if a.cases.is_empty() {
        case::default_cases()
    } else {
        a.cases.clone()
    };
    // Bad input is reported before any session starts.
    let planned = plan(&a, cases, duration_s)?;
    if planned.is_empty() {
        bail!("no case to run");
    }
    std::fs::create_dir_all(&a.out)
        .with_context(|| format!("cannot create {}", a.out.display()))?;
    // The text for a person: stdout, or stderr when stdout carries the JSON.
    let mut text: Box<dyn std::io::Write> = if a.json {
        Box::new(std::io::stderr())
    } else {
        Box::new(std::io::stdout())
    };
    let n = planned.len();
    let mut outcomes = Vec::new();
    for (i, p) in planned.into_iter().enumerate() {
        let c = &p.demo;
        eprintln!(
            "delay-effects: case {}/{n}: {} ({}, passivity {}, {}: t1 {} s, t2 {} s, jitter {} s, \
             loss {}, {} step(s); certificate: {:?})",
            i + 1,
            p.case.label(),
            p.gains,
            p.passivity,
            c.link_proto,
            num(p.case.t1_s),
            num(p.case.t2_s),
            num(p.case.jitter_s),
            num(p.case.loss),
            p.case.steps.len(),
            p.expected,
        );
        outcomes.push(run_case(p, &mut text)?);
    }
    let table = table::markdown(&outcomes, DEFAULT_PRESET, &a.source, duration_s);
    std::fs::write(a.out.join("delay-effects.md"), &table)?;
    std::fs::write(a.out.join("delay-effects.csv"), table::csv(&outcomes)?)?;
    std::fs::write(
        a.out.join("delay-effects.json"),
        serde_json::to_string_pretty(&outcomes)?,
    )?;
    let png = a.out.join("delay-effects.png");
    if let Err(e) = plot::plot(&png, &outcomes) {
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
    let failed: Vec<&Outcome> = outcomes.iter().filter(|o| o.failure.is_some()).collect();
    if failed.is_empty() {
        return Ok(0);
    }
    eprintln!("delay-effects: {} of {n} cases failed:", failed.len());
    for o in failed {
        eprintln!(
            "  {}: {}",
            o.label,
            o.failure.as_deref().unwrap_or_default()
        );
    }
    Ok(1)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(handshake: &str, with_figures: bool) -> DemoSummary {
        // Only the keys without a default: every other figure is None.
        let mut s: DemoSummary = serde_json::from_value(serde_json::json!({
            "handshake": handshake, "config": "wan", "duration_s": 2.0,
            "out_dir": "case-1", "plots": [], "link_proto": "tcp", "t1_configured_s": 0.0,
            "t2_configured_s": 0.0, "jitter_configured_s": 0.0, "loss_configured": 0.0,
            "lost_to_master": 0, "delay_steps": []
        }))
        .unwrap();
        if handshake == "refused" {
            s.refusal = Some("not absolutely stable".into());
        }
        if with_figures {
            s.transparency = Some(Transparency::of(Default::default()));
            s.link_rate_to_master_hz = Some(1000.0);
            s.link_rate_to_slave_hz = Some(1000.0);
        }
        s
    }

    #[derive(clap::Parser)]
    struct Cmd {
        #[command(flatten)]
        a: Args,
    }

    /// `plan` of a sweep given these flags: the first error, as the user
    /// would read it.
    fn plan_of(flags: &[&str]) -> anyhow::Result<Vec<Planned>> {
        use clap::Parser as _;
        let a = Cmd::try_parse_from(std::iter::once("delay-effects").chain(flags.iter().copied()))
            .map_err(|e| anyhow::anyhow!("{e}"))?
            .a;
        let cases = if a.cases.is_empty() {
            case::default_cases()
        } else {
            a.cases.clone()
        };
        plan(&a, cases, a.duration.unwrap_or(DEFAULT_DURATION_S))
    }

    #[test]
    fn every_case_is_checked_before_the_first_session() {
        for (flags, want) in [
            (
                &["--case", "0:0", "--case", "0.05:0.05,loss=0.02"][..],
                "case 2 (RTT 100 ms, 2 % loss): loss=0.02 on TCP",
            ),
            (
                &["--case", "0.05:0.05,step=8:0.05:0.05:0.02"][..],
                "a loss on TCP",
            ),
            (
                &["--case", "0:0,step=16:0.2:0.2"][..],
                "after the end of the 15 s session",
            ),
            (&["--case", "0:0,set=link.rate_hz=-1"][..], "link.rate_hz"),
            (&["--case", "0:0,preset=nosuch"][..], "nosuch"),
            (&["--tdpa", "--case", "0:0"][..], "cannot be used with"),
        ] {
            let e = format!("{:#}", plan_of(flags).err().expect("an error"));
            assert!(e.contains(want), "{flags:?}: `{e}` lacks `{want}`");
        }
        // Loss on UDP, from the case or from --link-proto.
        assert!(plan_of(&["--case", "0.05:0.05,loss=0.02,proto=udp"]).is_ok());
        let p = plan_of(&[
            "--link-proto",
            "udp",
            "--case",
            "0.05:0.05,step=8:0.05:0.05:0.02",
        ])
        .unwrap();
        assert_eq!(p[0].demo.link_proto, Proto::Udp);
        // The sweep's gains and the case's, and the passivity mode seen in
        // the config the session loads.
        let p = plan_of(&[
            "--case",
            "0.2:0.2",
            "--case",
            "0.2:0.2,preset=loopback,passivity=tdpa",
        ])
        .unwrap();
        assert_eq!(
            (p[0].gains.as_str(), p[0].passivity),
            ("wan", PassivityMode::Off)
        );
        assert_eq!(
            (p[1].gains.as_str(), p[1].passivity),
            ("loopback", PassivityMode::Tdpa)
        );
        assert_eq!(
            (p[0].expected, p[1].expected),
            (Expect::Accept, Expect::Accept)
        );
        assert!(p[1].demo.set.contains(&"passivity.mode=tdpa".to_string()));
    }

    fn outcome(label: &str, expected: Expect, summary: Option<DemoSummary>) -> Outcome {
        let failure = judge(
            expected,
            &summary
                .clone()
                .map(|s| (0, s))
                .ok_or_else(|| anyhow::anyhow!("teleop-server exited before it was ready")),
        );
        Outcome {
            case: Case::link(0.2, 0.2),
            label: label.into(),
            gains: "loopback".into(),
            passivity: PassivityMode::Tdpa,
            t1_s: 0.2,
            t2_s: 0.2,
            jitter_s: 0.0,
            loss: 0.0,
            link_proto: Proto::Tcp,
            delay_steps: Vec::new(),
            expected,
            exit_status: summary.as_ref().map(|_| 0),
            failure,
            summary,
        }
    }

    #[test]
    fn the_table_keeps_refused_and_failed_cases_and_shows_the_layer() {
        use teleop_common::control::passivity::PassivityFigures;
        let mut acc = summary("accepted", true);
        let m = PassivityFigures {
            dissipated_j: 1e-6,
            ..PassivityFigures::default()
        };
        let sl = PassivityFigures {
            dissipated_j: 2e-3,
            ..PassivityFigures::default()
        };
        acc.passivity = Some(teleop_sim::runner::summary::PassivitySummary::from_figures(
            m, sl, 0.5e-6, 18e-6,
        ));
        let outcomes = [
            outcome("layer", Expect::Accept, Some(acc)),
            outcome("off", Expect::Accept, Some(summary("accepted", true))),
            outcome("refused", Expect::Refuse, Some(summary("refused", false))),
            outcome("gone", Expect::Accept, None),
        ];
        let src = ConfigSource {
            config: None,
            preset: None,
        };
        let md = table::markdown(&outcomes, DEFAULT_PRESET, &src, 20.0);
        let row = |name: &str| {
            md.lines()
                .find(|l| l.starts_with(&format!("| {name} |")))
                .unwrap_or_else(|| panic!("no row {name}:\n{md}"))
                .to_string()
        };
        assert!(
            row("layer").contains("| 0.001 / 2.000 | 0.500 / 18.00 |"),
            "{md}"
        );
        // Without the layer: no figure that looks measured.
        assert!(row("off").contains("| - / - | - / - |"), "{md}");
        assert!(
            row("refused").contains("| refused (as the certificate predicts) |"),
            "{md}"
        );
        assert!(row("gone").contains("| gone | failed |"), "{md}");
        assert!(
            md.contains("Failed cases:\n\n- gone: the session failed: teleop-server"),
            "{md}"
        );
        let csv = table::csv(&outcomes).unwrap();
        assert_eq!(csv.lines().count(), 5, "{csv}");
        assert!(csv.lines().nth(1).unwrap().contains(",0.000001,"), "{csv}");
    }

    #[test]
    fn a_session_is_judged_against_the_certificate() {
        let ok = |code, s| -> anyhow::Result<(i32, DemoSummary)> { Ok((code, s)) };
        let acc = || summary("accepted", true);
        let refd = || summary("refused", false);
        assert_eq!(judge(Expect::Accept, &ok(0, acc())), None);
        assert_eq!(judge(Expect::Either, &ok(0, acc())), None);
        // A hold is a result.
        assert_eq!(judge(Expect::Accept, &ok(5, acc())), None);
        // A refusal the certificate predicts, or cannot rule out.
        assert_eq!(judge(Expect::Refuse, &ok(3, refd())), None);
        assert_eq!(judge(Expect::Either, &ok(3, refd())), None);
        let e = judge(Expect::Accept, &ok(3, refd())).unwrap();
        assert!(e.contains("refused, where the certificate accepts"), "{e}");
        assert!(e.contains("not absolutely stable"), "{e}");
        let e = judge(Expect::Refuse, &ok(0, acc())).unwrap();
        assert!(e.contains("accepted, where the certificate refuses"), "{e}");
        let e = judge(Expect::Accept, &ok(0, summary("accepted", false))).unwrap();
        assert!(e.contains("records hold nothing"), "{e}");
        let mut deaf = acc();
        deaf.link_rate_to_master_hz = None;
        let e = judge(Expect::Accept, &ok(5, deaf)).unwrap();
        assert!(e.contains("no state ever reached the client"), "{e}");
        let e = judge(Expect::Accept, &ok(70, acc())).unwrap();
        assert!(e.contains("exited 70 (a loop panicked)"), "{e}");
        let e = judge(Expect::Accept, &ok(4, acc())).unwrap();
        assert!(e.contains("the server was lost"), "{e}");
        let e = judge(
            Expect::Accept,
            &Err(anyhow::anyhow!("teleop-client ended without a summary")),
        )
        .unwrap();
        assert!(e.contains("the session failed: teleop-client ended"), "{e}");
    }
}
