//! The simulated world's parameters, from the config's `[world]` table
//! (missing keys take teleop-sim's defaults, unknown keys are refused).

use teleop_common::config::Config;
use teleop_world::WorldParams;

pub fn world_params(cfg: &Config) -> anyhow::Result<WorldParams> {
    let text = toml::to_string(&cfg.world)
        .map_err(|e| anyhow::anyhow!("cannot re-read the [world] table: {e}"))?;
    WorldParams::from_toml_str(&text).map_err(|e| anyhow::anyhow!("[world] {e}"))
}
