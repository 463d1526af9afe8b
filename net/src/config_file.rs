//! Loading the one control config on either site: a TOML file or a preset,
//! then `--set` overrides. The server and the client read it the same way.

use std::path::Path;
use teleop_common::config::Config;

/// The config from `path` (or else the preset `preset`, or else
/// `default_preset`), with `sets` applied; and a name for it (for logs and
/// summaries). Errors name the file or the key.
pub fn load_config(
    path: Option<&Path>,
    preset: Option<&str>,
    default_preset: &str,
    sets: &[String],
) -> anyhow::Result<(Config, String)> {
    let (cfg, name) = match path {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("cannot read config {}: {e}", path.display()))?;
            let cfg = Config::from_toml_str(&text)
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
            (cfg, path.display().to_string())
        }
        None => {
            let name = preset.unwrap_or(default_preset);
            (Config::preset(name)?, format!("preset {name}"))
        }
    };
    let cfg = if sets.is_empty() {
        cfg
    } else {
        cfg.with_overrides(sets)?
    };
    Ok((cfg, name))
}
