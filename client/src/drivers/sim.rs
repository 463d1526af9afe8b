//! The `sim` master device: the simulated motorised handle and the
//! operator's hand of teleop-world, with the parameters of the config's
//! `[world]` table (the hand's task is `world.operator.task`, injection by
//! default; `--script` and `--keyboard` replace it). Nothing physical:
//! dropping it releases nothing.

use super::{ClientDevice, DriverContext, DriverError, MasterDriverEntry};
use crate::hand::{Hand, KeyboardHand, KeyboardTarget};
use teleop_world::{InjectionPhase, SimMaster, TaskKind, WorldParams};

pub const ENTRY: MasterDriverEntry = MasterDriverEntry {
    name: "sim",
    description: "simulated handle and operator's hand (teleop-world; the [world] table)",
    simulated_hand: true,
    open,
};

fn open_error(e: impl std::fmt::Display) -> DriverError {
    DriverError::Open {
        driver: ENTRY.name,
        message: e.to_string(),
    }
}

fn open(ctx: &DriverContext) -> Result<Box<dyn ClientDevice>, DriverError> {
    let mut world =
        WorldParams::from_table(&ctx.cfg.world).map_err(|e| open_error(format!("[world] {e}")))?;
    if let Some(points) = ctx.script {
        world.operator.task = TaskKind::Scripted;
        world.operator.scripted.points = points.to_vec();
    }
    // The master of the world the offline runner builds, from the same seed.
    let sim = SimMaster::new(&world.master, &world.operator, world.seed)
        .map_err(|e| open_error(format!("world: {e}")))?;
    Ok(if ctx.keyboard {
        let target = KeyboardTarget::new(world.master.initial_angle_rad);
        Box::new(Hand::Keyboard(Box::new(KeyboardHand::new(sim, target))))
    } else {
        Box::new(Hand::Sim(Box::new(sim)))
    })
}

impl ClientDevice for SimMaster {
    fn puncture_felt_s(&self) -> Option<f64> {
        self.truth().puncture_felt_s
    }
    fn task_done(&self) -> bool {
        self.truth().phase == InjectionPhase::Done
    }
}
