//! `teleop-sim identify --train A.csv [--test B.csv] --out MODEL`: fit the
//! PI model (DESIGN §3) to recorded sweeps (`time_s,voltage_v,position_m`)
//! and write the model file the server loads.

use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use teleop_common::hysteresis::{evaluate, identify, IdentifyOptions};
use teleop_sim::runner::identification::read_sweep_csv;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training sweep CSV: header time_s,voltage_v,position_m, then numbers.
    #[arg(long, value_name = "CSV")]
    pub train: PathBuf,
    /// Held-out sweep CSV to judge the model on.
    #[arg(long, value_name = "CSV")]
    pub test: Option<PathBuf>,
    /// Play operators, including r0 = 0.
    #[arg(long, default_value_t = 5)]
    pub operators: usize,
    /// Fit Kuhnen's modified PI (dead zones) for asymmetric loops.
    #[arg(long)]
    pub modified: bool,
    /// Model file to write (TOML).
    #[arg(long, value_name = "MODEL")]
    pub out: PathBuf,
    /// Print one JSON document on stdout (the text goes to stderr).
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Output {
    train_rms_pct: f64,
    train_max_pct: f64,
    test_rms_pct: Option<f64>,
    test_max_pct: Option<f64>,
    kind: String,
    operators: usize,
    train_samples: usize,
    test_samples: Option<usize>,
    model: String,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let train = read_sweep_csv(&a.train)?;
    let test = a.test.as_deref().map(read_sweep_csv).transpose()?;
    let options = IdentifyOptions {
        n_operators: a.operators,
        modified: a.modified,
        ..IdentifyOptions::default()
    };
    let id = identify(&train.voltage_v, &train.position_m, &options)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.train.display()))?;
    let test_fit = match (&test, &a.test) {
        (Some(t), Some(path)) => Some(
            evaluate(&id.model, &t.voltage_v, &t.position_m)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
        ),
        _ => None,
    };
    std::fs::write(&a.out, id.model.to_toml_string()?)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", a.out.display()))?;
    let out = Output {
        train_rms_pct: id.report.rms_pct,
        train_max_pct: id.report.max_pct,
        test_rms_pct: test_fit.map(|f| f.rms_pct),
        test_max_pct: test_fit.map(|f| f.max_pct),
        kind: if a.modified { "modified_pi" } else { "pi" }.into(),
        operators: a.operators,
        train_samples: id.report.samples,
        test_samples: test_fit.map(|f| f.samples),
        model: a.out.display().to_string(),
    };
    if a.json {
        print_text(&out, &mut std::io::stderr())?;
        println!("{}", serde_json::to_string(&out)?);
    } else {
        print_text(&out, &mut std::io::stdout())?;
    }
    Ok(0)
}

fn print_text(o: &Output, out: &mut dyn Write) -> std::io::Result<()> {
    writeln!(
        out,
        "{} model, {} operators, written to {}",
        o.kind, o.operators, o.model
    )?;
    writeln!(
        out,
        "train: RMS {:.3}%, max {:.3}% of range ({} samples after warm-up)",
        o.train_rms_pct, o.train_max_pct, o.train_samples
    )?;
    if let (Some(r), Some(m)) = (o.test_rms_pct, o.test_max_pct) {
        writeln!(out, "test:  RMS {r:.3}%, max {m:.3}% of range")?;
    }
    Ok(())
}
