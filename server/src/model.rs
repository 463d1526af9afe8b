//! The hysteresis model the slave compensates with (DESIGN §3): a model file
//! (`--model FILE`, the TOML written by `teleop-sim identify`), or, with the
//! simulated stage, one identified at start from a training sweep.
//!
//! Identification runs on a second copy of the simulated stage with the cell
//! moved out of the way, as a lab identifies a stage before a cell is in
//! front of the needle: the training sweep crosses the whole travel and would
//! puncture the cell. The fit is judged on a held-out sweep (DESIGN §3).

use anyhow::{anyhow, Context};
use std::path::Path;
use teleop_common::device::StageDriver;
use teleop_common::hysteresis::{evaluate, identify, HysteresisModel, IdentifyOptions};
use teleop_world::{CellParams, SimStage, Sweep, WorldParams};

/// Where the model came from, for logs and the summary.
pub use teleop_common::report::ModelOrigin;

/// Read and validate a model file.
pub fn load_model_file(path: &Path) -> anyhow::Result<HysteresisModel> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("cannot read the model file {}", path.display()))?;
    HysteresisModel::from_toml_str(&text).map_err(|e| anyhow!("model file {}: {e}", path.display()))
}

/// Run `sweep` open loop on `stage` at `dt_s` and return the applied
/// voltages with the measured positions they produced. The strain gauge
/// reads one sample late, so the reading after sample k+1 pairs with the
/// voltage of sample k.
fn record_sweep(
    stage: &mut SimStage,
    sweep: &Sweep,
    dt_s: f64,
) -> anyhow::Result<(Vec<f64>, Vec<f64>)> {
    let v = sweep.samples(dt_s).map_err(|e| anyhow!("{e}"))?;
    let mut volts = Vec::with_capacity(v.len());
    let mut xs = Vec::with_capacity(v.len());
    let mut prev_applied: Option<f64> = None;
    for (k, &vk) in v.iter().enumerate() {
        let reading = stage.read(k as f64 * dt_s);
        if let Some(p) = prev_applied {
            volts.push(p);
            xs.push(reading.position_m);
        }
        prev_applied = Some(stage.write_voltage(vk, dt_s));
    }
    Ok((volts, xs))
}

/// Identify a PI model of the simulated stage of `world` (training sweep,
/// then the held-out sweep for the report), sampled at `dt_s`.
pub fn identify_sim_stage(
    world: &WorldParams,
    dt_s: f64,
) -> anyhow::Result<(HysteresisModel, ModelOrigin)> {
    let no_cell = CellParams {
        enabled: false,
        ..world.cell.clone()
    };
    let mut stage = SimStage::new(&world.stage, &no_cell, world.seed.wrapping_add(1))
        .map_err(|e| anyhow!("world: {e}"))?;
    let (v_train, x_train) = record_sweep(&mut stage, &Sweep::training(), dt_s)?;
    let options = IdentifyOptions::default();
    let identified = identify(&v_train, &x_train, &options)
        .map_err(|e| anyhow!("identifying the stage's hysteresis failed: {e}"))?;
    // A fresh stage for the held-out sweep: it starts at rest at 0 V too.
    let mut stage = SimStage::new(&world.stage, &no_cell, world.seed.wrapping_add(2))
        .map_err(|e| anyhow!("world: {e}"))?;
    let (v_held, x_held) = record_sweep(&mut stage, &Sweep::held_out(), dt_s)?;
    let held_out = evaluate(&identified.model, &v_held, &x_held)
        .map_err(|e| anyhow!("evaluating the identified model failed: {e}"))?;
    Ok((
        identified.model,
        ModelOrigin::Identified {
            training: identified.report,
            held_out,
        },
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_simulated_stage_is_identified_to_a_few_percent() {
        let t0 = std::time::Instant::now();
        let (model, origin) = identify_sim_stage(&WorldParams::default(), 1e-4).unwrap();
        println!("identified in {:?}: {origin:?}", t0.elapsed());
        let ModelOrigin::Identified { training, held_out } = origin else {
            panic!("{origin:?}")
        };
        // DESIGN §7: PI feedforward residuals ~1-2.5 %.
        assert!(training.rms_pct < 2.5, "{training:?}");
        assert!(held_out.rms_pct < 3.0, "{held_out:?}");
        assert!(model.compensator(0.0).is_ok());
    }
}
