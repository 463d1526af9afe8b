//! `teleop-sim plot RECORD.csv --out DIR`: the figures of any record
//! (run.csv, server.csv, client.csv); columns a record lacks are skipped.

use std::path::PathBuf;
use teleop_sim::record::read_csv;
use teleop_sim::runner::figures::write_figures;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A record CSV (sim::record::Row columns; empty cells allowed).
    pub record: PathBuf,
    /// Output directory (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let rows = read_csv(&a.record)?;
    if rows.is_empty() {
        anyhow::bail!("{}: no rows to plot", a.record.display());
    }
    std::fs::create_dir_all(&a.out)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", a.out.display()))?;
    let title = a
        .record
        .file_name()
        .map_or("record".into(), |n| n.to_string_lossy().into_owned());
    let files = write_figures(&a.out, &title, &rows, None, None)?;
    if files.is_empty() {
        anyhow::bail!(
            "{}: no column to plot (need positions, forces or voltages)",
            a.record.display()
        );
    }
    for f in files {
        println!("wrote {}", f.display());
    }
    Ok(0)
}
