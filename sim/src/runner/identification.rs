//! The PI model the slave controls with: identified from the simulated
//! stage's training sweep (cell disabled) and judged on the held-out sweep
//! (DESIGN §3, §6), or loaded from a model file and judged the same way.
//! Also the sweep CSV files (`time_s,voltage_v,position_m`) that
//! `teleop-sim identify` reads and `run --scenario sweep` writes.

use super::RunError;
use std::path::Path;
use teleop_common::device::StageDriver;
use teleop_common::hysteresis::{evaluate, identify, FitReport, HysteresisModel, IdentifyOptions};
use teleop_world::{CellParams, SimStage, Sweep, WorldParams};

/// An open-loop sweep as recorded: the voltage applied each sample and the
/// strain gauge's reading after it.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SweepRecord {
    pub time_s: Vec<f64>,
    pub voltage_v: Vec<f64>,
    pub position_m: Vec<f64>,
}

impl SweepRecord {
    pub fn len(&self) -> usize {
        self.time_s.len()
    }
    pub fn is_empty(&self) -> bool {
        self.time_s.is_empty()
    }
}

/// Drive a fresh copy of the world's stage, cell disabled, with `sweep`
/// sampled every `dt_s`; `seed` picks the sensor noise.
pub fn record_sweep(
    world: &WorldParams,
    sweep: &Sweep,
    dt_s: f64,
    seed: u64,
) -> Result<SweepRecord, RunError> {
    let world_err = |e| RunError::World {
        context: "identification sweep".into(),
        error: e,
    };
    let voltages = sweep.samples(dt_s).map_err(world_err)?;
    let cell = CellParams {
        enabled: false,
        ..world.cell.clone()
    };
    let mut stage = SimStage::new(&world.stage, &cell, seed).map_err(world_err)?;
    let mut rec = SweepRecord {
        time_s: Vec::with_capacity(voltages.len()),
        voltage_v: Vec::with_capacity(voltages.len()),
        position_m: Vec::with_capacity(voltages.len()),
    };
    for (k, &v) in voltages.iter().enumerate() {
        let t = k as f64 * dt_s;
        let applied = stage.write_voltage(v, dt_s);
        rec.time_s.push(t);
        rec.voltage_v.push(applied);
        rec.position_m.push(stage.read(t + dt_s).position_m);
    }
    Ok(rec)
}

/// Write `time_s,voltage_v,position_m` with a header row.
pub fn write_sweep_csv(path: &Path, rec: &SweepRecord) -> anyhow::Result<()> {
    let mut w = csv::Writer::from_path(path)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    w.write_record(["time_s", "voltage_v", "position_m"])?;
    for k in 0..rec.len() {
        w.write_record(&[
            rec.time_s[k].to_string(),
            rec.voltage_v[k].to_string(),
            rec.position_m[k].to_string(),
        ])?;
    }
    w.flush()?;
    Ok(())
}

/// Read a sweep CSV: a header naming `time_s`, `voltage_v`, `position_m`
/// (in any order, other columns ignored), then numbers, `time_s` finite,
/// not negative and increasing row by row: hysteresis depends on the order of the
/// samples, so shuffled, reversed or repeated rows are refused, not fitted.
/// Errors name the file, the line and the values, as written.
pub fn read_sweep_csv(path: &Path) -> anyhow::Result<SweepRecord> {
    let name = path.display();
    let mut rdr = csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| anyhow::anyhow!("cannot open {name}: {e}"))?;
    let headers = rdr
        .headers()
        .map_err(|e| anyhow::anyhow!("{name}: line 1: {e}"))?
        .clone();
    let col = |want: &str| {
        headers.iter().position(|h| h == want).ok_or_else(|| {
            anyhow::anyhow!(
                "{name}: line 1: no `{want}` column (need a header time_s,voltage_v,position_m; got `{}`)",
                headers.iter().collect::<Vec<_>>().join(",")
            )
        })
    };
    let (ct, cv, cx) = (col("time_s")?, col("voltage_v")?, col("position_m")?);
    let mut rec = SweepRecord::default();
    // The previous row's line and time_s as written, for the order check.
    let mut previous: Option<(u64, String)> = None;
    for r in rdr.records() {
        let r = r.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            anyhow::anyhow!("{name}: line {line}: {e}")
        })?;
        let line = r.position().map_or(0, |p| p.line());
        let field = |c: usize, what: &str| -> anyhow::Result<f64> {
            let s = r.get(c).unwrap_or("");
            s.parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| {
                    anyhow::anyhow!("{name}: line {line}: {what} `{s}` is not a finite number")
                })
        };
        let t = field(ct, "time_s")?;
        let t_text = r.get(ct).unwrap_or("").to_string();
        if t < 0.0 {
            anyhow::bail!("{name}: line {line}: time_s {t_text} is negative");
        }
        if let (Some(&last), Some((last_line, last_text))) = (rec.time_s.last(), &previous) {
            if t <= last {
                anyhow::bail!(
                    "{name}: line {line}: time_s {t_text} does not increase (line {last_line} has {last_text})"
                );
            }
        }
        previous = Some((line, t_text));
        rec.time_s.push(t);
        rec.voltage_v.push(field(cv, "voltage_v")?);
        rec.position_m.push(field(cx, "position_m")?);
    }
    if rec.len() < 2 {
        anyhow::bail!("{name}: {} data rows (need at least 2)", rec.len());
    }
    Ok(rec)
}

/// Where the model came from and how good it is.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct IdentificationReport {
    /// "identified" (from the simulated training sweep) or the model file.
    pub source: String,
    /// "pi" or "modified_pi".
    pub kind: String,
    pub operators: usize,
    /// Fit on the training sweep [% of its displacement range], if known.
    pub train_rms_pct: Option<f64>,
    pub train_max_pct: Option<f64>,
    /// Error on the held-out sweep of this world [% of its range].
    pub test_rms_pct: f64,
    pub test_max_pct: f64,
}

/// A model and its report.
#[derive(Debug, Clone)]
pub struct ModelFit {
    pub model: HysteresisModel,
    pub report: IdentificationReport,
}

fn report_of(
    model: &HysteresisModel,
    source: String,
    train: Option<FitReport>,
    test: FitReport,
) -> IdentificationReport {
    IdentificationReport {
        source,
        kind: match model.kind {
            teleop_common::hysteresis::ModelKind::Pi => "pi".into(),
            teleop_common::hysteresis::ModelKind::ModifiedPi => "modified_pi".into(),
        },
        operators: model.thresholds_v.len(),
        train_rms_pct: train.map(|f| f.rms_pct),
        train_max_pct: train.map(|f| f.max_pct),
        test_rms_pct: test.rms_pct,
        test_max_pct: test.max_pct,
    }
}

/// Seeds of the two identification sweeps, apart from the run's own noise.
fn sweep_seeds(seed: u64) -> (u64, u64) {
    (seed.wrapping_add(101), seed.wrapping_add(202))
}

/// The training and held-out sweeps of `world` at `dt_s`.
pub fn identification_sweeps(
    world: &WorldParams,
    dt_s: f64,
) -> Result<(SweepRecord, SweepRecord), RunError> {
    let (s_train, s_test) = sweep_seeds(world.seed);
    Ok((
        record_sweep(world, &Sweep::training(), dt_s, s_train)?,
        record_sweep(world, &Sweep::held_out(), dt_s, s_test)?,
    ))
}

/// Identify on the training sweep, judge on the held-out one.
pub fn identify_model(
    train: &SweepRecord,
    test: &SweepRecord,
    options: &IdentifyOptions,
) -> Result<ModelFit, RunError> {
    let id = identify(&train.voltage_v, &train.position_m, options)?;
    let test_fit = evaluate(&id.model, &test.voltage_v, &test.position_m)?;
    let report = report_of(&id.model, "identified".into(), Some(id.report), test_fit);
    Ok(ModelFit {
        model: id.model,
        report,
    })
}

/// A model from a file, judged on the held-out sweep.
pub fn judge_model(
    model: HysteresisModel,
    source: String,
    test: &SweepRecord,
) -> Result<ModelFit, RunError> {
    let test_fit = evaluate(&model, &test.voltage_v, &test.position_m)?;
    let report = report_of(&model, source, model.fit, test_fit);
    Ok(ModelFit { model, report })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `text` as a file of its own, read back as a sweep.
    fn read(tag: &str, text: &str) -> anyhow::Result<SweepRecord> {
        let path =
            std::env::temp_dir().join(format!("teleop-sweep-{tag}-{}.csv", std::process::id()));
        std::fs::write(&path, text).unwrap();
        let r = read_sweep_csv(&path);
        std::fs::remove_file(&path).ok();
        r
    }

    #[test]
    fn time_must_be_finite_non_negative_and_increasing() {
        let head = "time_s,voltage_v,position_m\n";
        let ok = read("ok", &format!("{head}0,0,0\n0.1,1,1e-6\n0.2,2,2e-6\n")).unwrap();
        assert_eq!(ok.time_s, vec![0.0, 0.1, 0.2]);
        for (tag, rows, want) in [
            (
                "back",
                "0,0,0\n0.4,1,1e-6\n0.3,2,2e-6\n",
                "line 4: time_s 0.3 does not increase (line 3 has 0.4)",
            ),
            (
                "dup",
                "0,0,0\n0.1,1,1e-6\n0.1,2,2e-6\n",
                "line 4: time_s 0.1 does not increase (line 3 has 0.1)",
            ),
            (
                "neg",
                "-1,0,0\n0.1,1,1e-6\n",
                "line 2: time_s -1 is negative",
            ),
            (
                "nan",
                "0,0,0\nNaN,1,1e-6\n",
                "line 3: time_s `NaN` is not a finite number",
            ),
        ] {
            let e = read(tag, &format!("{head}{rows}")).unwrap_err().to_string();
            assert!(e.contains(want), "{tag}: {e}");
            assert!(e.contains(".csv: line"), "{tag}: names the file: {e}");
        }
    }
}
