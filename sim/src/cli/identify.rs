//! `teleop-sim identify --train A.csv [--test B.csv] --out MODEL`: fit the
//! PI model (DESIGN §3) to recorded sweeps (`time_s,voltage_v,position_m`)
//! and write the model file the server loads. The model's structure (plays,
//! dead zones, weight constraint, ridge) is chosen by cross-validation on
//! the training sweep alone (DESIGN §3, eq. 3.17); `--test` only judges the
//! result.

use serde::Serialize;
use std::io::Write;
use std::path::PathBuf;
use teleop_common::hysteresis::{evaluate, select, CvScore, SelectOptions};
use teleop_sim::runner::identification::read_sweep_csv;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// Training sweep CSV: header time_s,voltage_v,position_m, then numbers.
    #[arg(long, value_name = "CSV")]
    pub train: PathBuf,
    /// Held-out sweep CSV to judge the model on (never used to choose it).
    #[arg(long, value_name = "CSV")]
    pub test: Option<PathBuf>,
    /// Play operators, including r0 = 0: only this number is tried
    /// (default: chosen by cross-validation among 2..15).
    #[arg(long)]
    pub operators: Option<usize>,
    /// Only Kuhnen's modified PI (dead zones) is tried (default: plain and
    /// modified, chosen by cross-validation).
    #[arg(long)]
    pub modified: bool,
    /// Contiguous blocks of the training sweep for the cross-validation.
    #[arg(long, default_value_t = SelectOptions::default().folds)]
    pub folds: usize,
    /// Model file to write (TOML).
    #[arg(long, value_name = "MODEL")]
    pub out: PathBuf,
    /// Print one JSON document on stdout (the text goes to stderr).
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct SelectionOut {
    folds: usize,
    blocks_per_fold: usize,
    /// How the choice was made (DESIGN eq. 3.18): "reference",
    /// "beats_reference" or "lowest_cv".
    rule: &'static str,
    /// The classical 5-play PI preferred unless beaten on every fold.
    reference: Option<CvScore>,
    min_fold_gain: f64,
    warmup_samples: usize,
    stride: usize,
    chosen: CvScore,
    /// Every candidate's cross-validated error, in the order tried.
    scores: Vec<CvScore>,
}

#[derive(Serialize)]
struct Output {
    train_rms_pct: f64,
    train_max_pct: f64,
    test_rms_pct: Option<f64>,
    test_max_pct: Option<f64>,
    kind: String,
    operators: usize,
    dead_zones_per_side: usize,
    constraint: String,
    ridge: f64,
    train_samples: usize,
    test_samples: Option<usize>,
    model: String,
    selection: SelectionOut,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let train = read_sweep_csv(&a.train)?;
    let test = a.test.as_deref().map(read_sweep_csv).transpose()?;
    let mut options = SelectOptions {
        folds: a.folds,
        ..SelectOptions::default()
    };
    if let Some(n) = a.operators {
        options.operators = vec![n];
    }
    if a.modified {
        options.dead_zones_per_side.retain(|&m| m > 0);
    }
    let sel = select(&train.voltage_v, &train.position_m, &options)
        .map_err(|e| anyhow::anyhow!("{}: {e}", a.train.display()))?;
    let id = &sel.identified;
    let test_fit = match (&test, &a.test) {
        (Some(t), Some(path)) => Some(
            evaluate(&id.model, &t.voltage_v, &t.position_m)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?,
        ),
        _ => None,
    };
    std::fs::write(&a.out, id.model.to_toml_string()?)
        .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", a.out.display()))?;
    let c = sel.chosen.candidate;
    let out = Output {
        train_rms_pct: id.report.rms_pct,
        train_max_pct: id.report.max_pct,
        test_rms_pct: test_fit.map(|f| f.rms_pct),
        test_max_pct: test_fit.map(|f| f.max_pct),
        kind: if c.dead_zones_per_side > 0 {
            "modified_pi"
        } else {
            "pi"
        }
        .into(),
        operators: c.operators,
        dead_zones_per_side: c.dead_zones_per_side,
        constraint: c.constraint.name().into(),
        ridge: c.ridge,
        train_samples: id.report.samples,
        test_samples: test_fit.map(|f| f.samples),
        model: a.out.display().to_string(),
        selection: SelectionOut {
            folds: sel.folds,
            blocks_per_fold: sel.blocks_per_fold,
            rule: sel.rule,
            reference: sel.reference.clone(),
            min_fold_gain: sel.min_fold_gain,
            warmup_samples: sel.warmup_samples,
            stride: sel.stride,
            chosen: sel.chosen.clone(),
            scores: sel.scores.clone(),
        },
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
    let cv = &o.selection.chosen;
    writeln!(
        out,
        "{} model, {} operators, {} dead zones per side, weights {}, ridge {:e}, written to {}",
        o.kind, o.operators, o.dead_zones_per_side, o.constraint, o.ridge, o.model
    )?;
    writeln!(
        out,
        "chosen by {}-fold cross-validation on the training sweep among {} candidates: \
         CV RMS {:.3}% (+- {:.3}%) of range",
        o.selection.folds,
        o.selection.scores.len(),
        cv.cv_rms_pct.unwrap_or(f64::NAN),
        cv.cv_se_pct.unwrap_or(f64::NAN),
    )?;
    let gain = fmt_pct(100.0 * o.selection.min_fold_gain);
    match (o.selection.rule, &o.selection.reference) {
        ("reference", _) => writeln!(
            out,
            "no candidate beat the classical 5-play PI by {gain}% on every fold: kept it"
        )?,
        ("beats_reference", Some(r)) => writeln!(
            out,
            "beats the classical 5-play PI (CV RMS {:.3}%) by more than {gain}% on every fold",
            r.cv_rms_pct.unwrap_or(f64::NAN)
        )?,
        _ => writeln!(
            out,
            "lowest CV RMS (the classical 5-play PI was not a candidate)"
        )?,
    }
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

/// A percentage as written in the options: 5, not 5.000.
fn fmt_pct(x: f64) -> String {
    let r = (x * 1000.0).round() / 1000.0;
    format!("{r}")
}
