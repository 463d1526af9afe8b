//! `teleop-sim run --scenario NAME`: one offline experiment on virtual time
//! (see docs/SIMULATION.md), into `--out DIR`: run.csv, summary.json,
//! model.toml, PNG figures (and train.csv/test.csv for `sweep`).

use super::{preset_help, ConfigSource};
use std::io::Write;
use std::path::PathBuf;
use teleop_common::fmt::num;
use teleop_common::hysteresis::HysteresisModel;
use teleop_sim::runner::{RunRequest, Scenario, Summary, SCENARIO_NAMES};

#[derive(clap::Args, Debug)]
#[command(mut_arg("preset", |a| a.help(preset_help(
    "loopback",
    "wan for --scenario inject-delay, the preset certified for its 0.4 s of round trip",
))))]
pub struct Args {
    /// sweep, feedforward, free, inject or inject-delay.
    #[arg(long, value_parser = clap::builder::PossibleValuesParser::new(SCENARIO_NAMES))]
    pub scenario: String,
    #[command(flatten)]
    pub source: ConfigSource,
    /// Master -> slave delay [s] (default 0; 0.3 for inject-delay).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub t1: Option<f64>,
    /// Slave -> master delay [s] (default 0; 0.1 for inject-delay).
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub t2: Option<f64>,
    /// Seed of all sensor noise, 0 or more (default 1).
    #[arg(long, allow_negative_numbers = true)]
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
    let config = a.source.load(default)?;
    let (label, preset) = a.source.label(default);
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
        num(s.t1_s),
        num(s.t2_s),
        s.steps,
        s.realtime_factor,
        s.realtime_factor_cpu
    )?;
    if s.tracking_rms_nm.is_finite() {
        writeln!(
            out,
            "tracking (true position - reference): RMS {:.1} nm ({:.3}% of travel), max {:.1} nm ({:.3}%)",
            s.tracking_rms_nm, s.tracking_rms_pct_travel, s.tracking_max_nm, s.tracking_max_pct_travel
        )?;
    } else {
        writeln!(out, "tracking: no engaged sample in this run")?;
    }
    if let Some(w) = s.hysteresis_width_pct_travel {
        writeln!(out, "loop width: {w:.2}% of travel")?;
    }
    match (s.force_tracking_rms_pct, s.force_reflection_rms_pct) {
        (None, None) if s.stability.is_some() => {
            writeln!(out, "force: no contact with the cell in this run")?
        }
        (None, None) => {}
        (p, r) => {
            let pct = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1}%"));
            writeln!(
                out,
                "force reflection (rendered - kf Fe at the slave): RMS {} of kf peak Fe; \
                 force tracking (Fh - rendered, the handle's own impedance and noise): RMS {} of peak rendered",
                pct(r),
                pct(p)
            )?;
        }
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
