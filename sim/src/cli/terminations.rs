//! `teleop-sim terminations`: the termination lab (`teleop_sim::terminations`,
//! docs/SIMULATION.md "Terminations"): the offline loop against a grid of
//! passive operators and environments, at zero round trip and at the
//! certified T, and whether each response stays bounded. This file only
//! wires the flags to the library and prints.

use super::{ConfigSource, DEFAULT_PRESET};
use std::io::Write;
use teleop_sim::terminations::{
    CaseReport, Environment, Grid, Lab, LabReport, LabRequest, DEFAULT_DAMPING_N_S_PER_M,
    DEFAULT_STIFFNESS_N_PER_M, ENVIRONMENT_NAMES,
};

#[derive(clap::Args, Debug)]
#[command(after_long_help = "\
Exit status:
  0  the certificate accepts the configuration at T and every case is bounded
  1  the certificate accepts it and at least one case is NOT bounded: the
     promise of Llewellyn's criterion fails in the time domain
  2  bad input (unknown preset, bad --set, negative --delay, ...)
  3  the certificate refuses the configuration at T (the grid still runs and
     shows what the gains do)")]
pub struct Args {
    #[command(flatten)]
    pub source: ConfigSource,
    /// KEY=VALUE, as for `teleop-sim run` (config, world.* and run.* keys),
    /// applied to every case; the keys the grid sets are refused.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Round-trip delay T to certify and run at [s], instead of the T the
    /// handshake would certify (declared bound + exchange hold). The delayed
    /// cases run at a network round trip of T minus the exchange hold, so
    /// the loops see at most T.
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub delay: Option<f64>,
    /// Threads to run the cases on [default: the machine's cores]; the
    /// report is the same for any number.
    #[arg(long, value_name = "N", value_parser = clap::value_parser!(u16).range(1..))]
    pub jobs: Option<u16>,
    /// Simulated time of every case [s] (default: the hand's motion and a
    /// round trip, then 2 s or 6 T of quiet, whichever is longer).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Hand stiffnesses of the grips [N/m], comma-separated (default
    /// 0,100,1000,5000).
    #[arg(
        long,
        value_name = "N_PER_M",
        value_delimiter = ',',
        allow_negative_numbers = true
    )]
    pub stiffness: Option<Vec<f64>>,
    /// Hand dampings of the grips [N s/m], comma-separated (default
    /// 0,0.5,2,20).
    #[arg(
        long,
        value_name = "N_S_PER_M",
        value_delimiter = ',',
        allow_negative_numbers = true
    )]
    pub damping: Option<Vec<f64>>,
    /// Environments, comma-separated (default all three).
    #[arg(long = "env", value_name = "NAMES", value_delimiter = ',',
          value_parser = clap::builder::PossibleValuesParser::new(ENVIRONMENT_NAMES))]
    pub env: Option<Vec<String>>,
    /// Print one JSON document on stdout (the table goes to stderr).
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let config = a.source.load(DEFAULT_PRESET)?;
    let (label, preset) = a.source.label(DEFAULT_PRESET);
    let environments = match &a.env {
        Some(names) => names
            .iter()
            .map(|n| {
                Environment::from_name(n).ok_or_else(|| anyhow::anyhow!("--env: unknown `{n}`"))
            })
            .collect::<anyhow::Result<Vec<_>>>()?,
        None => Grid::default().environments,
    };
    let grid = Grid {
        stiffness_n_per_m: a.stiffness.unwrap_or(DEFAULT_STIFFNESS_N_PER_M.to_vec()),
        damping_n_s_per_m: a.damping.unwrap_or(DEFAULT_DAMPING_N_S_PER_M.to_vec()),
        environments,
    };
    let lab = Lab::new(LabRequest {
        config,
        config_label: label,
        preset,
        sets: a.set,
        delay_s: a.delay,
        duration_s: a.duration,
        grid,
    })?;
    let mut text: Box<dyn Write> = if a.json {
        Box::new(std::io::stderr())
    } else {
        Box::new(std::io::stdout())
    };
    print_header(&lab, &mut text)?;
    let print = |c: &CaseReport| {
        // A closed stdout or stderr must not stop the grid.
        let _ = print_case(c, &mut text);
    };
    let report = match a.jobs {
        Some(jobs) => lab.run_on(usize::from(jobs), print)?,
        None => lab.run(print)?,
    };
    print_footer(&report, &mut text)?;
    if a.json {
        println!("{}", serde_json::to_string(&report)?);
    }
    Ok(report.exit_code)
}

fn print_header(lab: &Lab, out: &mut dyn Write) -> std::io::Result<()> {
    let r = lab.request();
    let t = lab.certified_delay_s();
    let source = if r.delay_s.is_some() {
        "--delay".to_string()
    } else {
        format!(
            "the handshake's: declared bound + {:.4} s exchange hold",
            lab.exchange_hold_s()
        )
    };
    writeln!(
        out,
        "termination lab: {}, T = {t:.4} s ({source}); cases at round trips {}",
        r.config_label,
        lab.delays_s()
            .iter()
            .map(|d| format!("{d} s"))
            .collect::<Vec<_>>()
            .join(" and ")
    )?;
    if let Some(l) = lab.link() {
        let steps: Vec<String> = l
            .delay_steps
            .iter()
            .map(|s| format!("at {} s to {} + {} s", s.at_s, s.t1_s, s.t2_s))
            .collect();
        writeln!(
            out,
            "link: {}{}, jitter +-{} s each way, loss {}, delay steps: {}",
            l.proto,
            if l.reorder { " (reordering)" } else { "" },
            l.jitter_s,
            l.loss,
            if steps.is_empty() {
                "none".to_string()
            } else {
                steps.join(", ")
            }
        )?;
    }
    let s = lab.stability();
    let tolerates = s
        .max_delay_s
        .map_or("none".to_string(), |d| format!("{d:.4} s"));
    if lab.certificate_accepts() {
        writeln!(
            out,
            "certificate: ACCEPTS at T (eta_min {:.3}; largest round trip tolerated {tolerates})",
            s.eta_min
        )?;
    } else {
        writeln!(
            out,
            "certificate: REFUSES at T (eta_min {:.3}, {}; largest round trip tolerated {tolerates}): \
             a live server would refuse this session; the grid runs anyway to show what the gains do",
            s.eta_min,
            match (s.failed_condition, lab.as_built().failed) {
                (Some(c), _) => c.to_string(),
                (None, Some(f)) => format!("as built: {}", f.describe()),
                (None, None) => "?".to_string(),
            }
        )?;
    }
    writeln!(
        out,
        "{:<22} {:>8} {:>11} {:>8} {:>8} {:>10} {:>7} {:>8}  why",
        "termination", "delay s", "verdict", "torque%", "volt%", "osc nm", "Hz", "Fe mN"
    )
}

fn print_case(c: &CaseReport, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{:<22} {:>8.4} {:>11} {:>8.1} {:>8.1} {:>10.1} {:>7} {:>8.2}  {}",
        c.termination,
        c.delay_s,
        c.verdict.name(),
        c.torque_saturated_pct,
        c.voltage_saturated_pct,
        c.oscillation_peak_nm,
        c.oscillation_hz
            .map_or("-".to_string(), |f| format!("{f:.0}")),
        c.peak_force_mn,
        c.why
    )
}

fn print_footer(r: &LabReport, out: &mut dyn Write) -> std::io::Result<()> {
    let n = r.cases.len();
    if r.all_bounded {
        writeln!(out, "all bounded: yes ({n} cases, {:.1} s)", r.run_time_s)?;
    } else {
        writeln!(
            out,
            "all bounded: NO, {} of {n} cases are not ({:.1} s): {}",
            r.unbounded.len(),
            r.run_time_s,
            r.unbounded.join(", ")
        )?;
    }
    let meaning = match r.exit_code {
        0 => "the certificate accepts and every case is bounded",
        1 => {
            "the certificate accepts these gains, yet some cases are not bounded: its promise fails"
        }
        _ => "the certificate refuses these gains at T",
    };
    writeln!(out, "exit {}: {meaning}", r.exit_code)
}
