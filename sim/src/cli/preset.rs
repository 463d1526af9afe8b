//! `teleop-sim preset NAME`: the preset file, comments and all.

use teleop_common::config::{preset_text, PRESET_NAMES};

#[derive(clap::Args, Debug)]
pub struct Args {
    /// One of: paper, loopback, wan.
    #[arg(value_parser = clap::builder::PossibleValuesParser::new(PRESET_NAMES))]
    pub name: String,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    print!("{}", preset_text(&a.name)?);
    Ok(0)
}
