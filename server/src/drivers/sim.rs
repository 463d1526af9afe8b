//! The `sim` stage driver: the simulated piezo stage, needle and cell of
//! teleop-world, with the parameters of the config's `[world]` table
//! (missing keys take teleop-world's defaults, unknown keys are refused).
//! Nothing physical: dropping it releases nothing.

use super::{DriverContext, DriverError, ServerStage, StageDriverEntry};
use crate::model::{self, ModelOrigin};
use teleop_common::config::Config;
use teleop_common::hysteresis::HysteresisModel;
use teleop_world::{SimStage, WorldParams};

pub const ENTRY: StageDriverEntry = StageDriverEntry {
    name: "sim",
    description: "simulated piezo stage, needle and cell (teleop-world; the [world] table)",
    open,
    identify: Some(identify),
};

/// The simulated world's parameters, from the config's `[world]` table.
pub fn world_params(cfg: &Config) -> Result<WorldParams, DriverError> {
    WorldParams::from_table(&cfg.world).map_err(|e| open_error(format!("[world] {e}")))
}

fn open_error(e: impl std::fmt::Display) -> DriverError {
    DriverError::Open {
        driver: ENTRY.name,
        message: e.to_string(),
    }
}

fn open(ctx: &DriverContext) -> Result<Box<dyn ServerStage>, DriverError> {
    let world = world_params(ctx.cfg)?;
    // The stage of the world the offline runner builds, from the same seed.
    let (stage, _) = world
        .build()
        .map_err(|e| open_error(format!("world: {e}")))?;
    Ok(Box::new(stage))
}

fn identify(ctx: &DriverContext) -> Result<(HysteresisModel, ModelOrigin), DriverError> {
    let world = world_params(ctx.cfg)?;
    model::identify_sim_stage(&world, 1.0 / ctx.cfg.slave.rate_hz)
        .map_err(|e| open_error(format!("{e:#}")))
}

impl ServerStage for SimStage {
    fn true_position_m(&self) -> Option<f64> {
        Some(self.truth().position_m)
    }
    fn punctured(&self) -> Option<bool> {
        Some(self.truth().punctured)
    }
}
