//! `teleop-sim run --scenario NAME`: one offline experiment on virtual time
//! (see docs/SIMULATION.md), into `--out DIR`: run.csv, summary.json,
//! model.toml, PNG figures (and train.csv/test.csv for `sweep`).

use super::ConfigSource;
use std::io::Write;
use std::path::PathBuf;
use teleop_common::hysteresis::HysteresisModel;
use teleop_sim::runner::{RunRequest, Scenario, Summary, SCENARIO_NAMES};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// sweep, feedforward, free, inject or inject-delay.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(SCENARIO_NAMES))]
    pub scenario: String,
    /// Default: the `wan` preset for inject-delay, `loopback` otherwise.
    #[command(flatten)]
    pub source: ConfigSource,
    /// Master -> slave delay [s] (default 0; 0.3 for inject-delay).
    #[arg(long, value_name = "SECONDS")]
    pub t1: Option<f64>,
    /// Slave -> master delay [s] (default 0; 0.1 for inject-delay).
    #[arg(long, value_name = "SECONDS")]
    pub t2: Option<f64>,
    /// Seed of all sensor noise (default 1).
    #[arg(long)]
    pub seed: Option<u64>,
    /// KEY=VALUE: a config key (smcpe.gamma=300), a world key
    /// (world.cell.puncture_force_n=2e-3) or a run key (run.duration_s=5).
    /// Repeatable; unknown keys are refused.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Control with this model file instead of identifying one.
    #[arg(long, value_name = "FILE")]
    pub model: Option<PathBuf>,
    /// Output directory (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// Print summary.json on stdout as one JSON document (the text goes to stderr).
    #[arg(long)]
    pub json: bool,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let scenario = Scenario::from_name(&a.scenario)
        .ok_or_else(|| anyhow::anyhow!("unknown scenario `{}`", a.scenario))?;
    let default = scenario.default_preset();
    let config = a.source.load(Some(default))?;
    let (label, preset) = match (&a.source.config, &a.source.preset) {
        (Some(p), _) => (p.display().to_string(), None),
        (None, Some(n)) => (format!("preset {n}"), Some(n.clone())),
        (None, None) => (format!("preset {default}"), Some(default.to_string())),
    };
    let model = match &a.model {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .map_err(|e| anyhow::anyhow!("cannot read model {}: {e}", p.display()))?;
            let m = HysteresisModel::from_toml_str(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", p.display()))?;
            Some((m, p.display().to_string()))
        }
        None => None,
    };
    let prepared = RunRequest {
        scenario,
        config,
        config_label: label,
        preset,
        sets: a.set.clone(),
        t1_s: a.t1,
        t2_s: a.t2,
        seed: a.seed,
        model,
    }
    .prepare()?;
    let out = prepared.execute()?;
    for w in [&out.stability_warning, &out.parking_warning]
        .into_iter()
        .flatten()
    {
        eprintln!("teleop-sim: WARNING: {w}");
    }
    let files = out.write(&a.out)?;
    let s = &out.summary;
    if a.json {
        print_text(s, &files, &mut std::io::stderr())?;
        println!("{}", serde_json::to_string(s)?);
    } else {
        print_text(s, &files, &mut std::io::stdout())?;
    }
    Ok(0)
}

/// The run's summary and files, for a person.
fn print_text(s: &Summary, files: &[PathBuf], out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{} ({}), seed {}, T1 = {} s, T2 = {} s: {} steps, {:.0}x real time ({:.0}x in CPU time)",
        s.scenario,
        s.config,
        s.seed,
        s.t1_s,
        s.t2_s,
        s.steps,
        s.realtime_factor,
        s.realtime_factor_cpu
    )?;
    writeln!(
        out,
        "tracking: RMS {:.1} nm ({:.3}% of travel), max {:.1} nm ({:.3}%)",
        s.tracking_rms_nm, s.tracking_rms_pct_travel, s.tracking_max_nm, s.tracking_max_pct_travel
    )?;
    if let Some(w) = s.hysteresis_width_pct_travel {
        writeln!(out, "loop width: {w:.2}% of travel")?;
    }
    if let (Some(p), Some(r)) = (s.force_tracking_rms_pct, s.force_reflection_rms_pct) {
        writeln!(out, "force tracking (Fh - rendered kf Fe): RMS {p:.1}% of peak; reflection (rendered - kf Fe at the cell): RMS {r:.1}%")?;
    }
    match s.puncture_time_s {
        Some(t) => writeln!(
            out,
            "puncture at {t:.3} s, peak force {:.3} mN",
            1e3 * s.peak_force_n
        )?,
        None if s.peak_force_n > 0.0 => writeln!(
            out,
            "no puncture; peak force {:.3} mN",
            1e3 * s.peak_force_n
        )?,
        None => {}
    }
    if let Some(h) = &s.hold {
        writeln!(out, "slave held at {:.3} s: {}", h.t_s, h.cause)?;
    }
    writeln!(
        out,
        "PI model ({}): held-out RMS {:.2}%, max {:.2}% of range",
        s.identification.source, s.identification.test_rms_pct, s.identification.test_max_pct
    )?;
    for f in files {
        writeln!(out, "wrote {}", f.display())?;
    }
    Ok(())
}
