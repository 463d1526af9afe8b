//! `teleop-sim preset NAME`: the preset file, comments and all (a preset
//! may `include` another and state only what differs); `--resolved`: every
//! key with the value the loader gives it.

use teleop_common::config::{preset_text, Config, PRESET_NAMES};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// One of: paper, loopback, wan.
    #[arg(value_parser = clap::builder::PossibleValuesParser::new(PRESET_NAMES))]
    pub name: String,
    /// Print every key as loaded (includes resolved), without the comments.
    #[arg(long)]
    pub resolved: bool,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    if a.resolved {
        print!("{}", Config::preset(&a.name)?.to_toml_string());
    } else {
        print!("{}", preset_text(&a.name)?);
    }
    Ok(0)
}
