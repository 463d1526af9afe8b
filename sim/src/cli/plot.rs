//! `teleop-sim plot FILE.csv --out DIR`: the figures of a record (run.csv,
//! server.csv, client.csv; columns a record lacks are skipped) or of an
//! identification sweep (train.csv, test.csv: sweep.png).

use std::path::PathBuf;
use teleop_sim::record::{csv_kind, read_csv, CsvKind};
use teleop_sim::runner::figures::{sweep_figure, write_figures};
use teleop_sim::runner::identification::read_sweep_csv;

#[derive(clap::Args, Debug)]
pub struct Args {
    /// A record (run.csv, server.csv, client.csv: a t_s column and any of
    /// the positions, forces, voltage, S, Pest, state; empty cells allowed)
    /// or an identification sweep (train.csv, test.csv:
    /// time_s,voltage_v,position_m).
    #[arg(value_name = "FILE.csv")]
    pub record: PathBuf,
    /// Output directory (created).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let title = a
        .record
        .file_name()
        .map_or("record".into(), |n| n.to_string_lossy().into_owned());
    let files = match csv_kind(&a.record)? {
        CsvKind::Sweep => {
            let sweep = read_sweep_csv(&a.record)?;
            create_out(&a)?;
            let p = a.out.join("sweep.png");
            sweep_figure(&p, &format!("{title}: identification sweep"), &sweep)?;
            vec![p]
        }
        // read_csv says what a file that is not a record looks like.
        CsvKind::Record | CsvKind::Other(_) => {
            let rows = read_csv(&a.record)?;
            if rows.is_empty() {
                anyhow::bail!("{}: no rows to plot", a.record.display());
            }
            create_out(&a)?;
            write_figures(&a.out, &title, &rows, None, None)?
        }
    };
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

fn create_out(a: &Args) -> anyhow::Result<()> {
    std::fs::create_dir_all(&a.out)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", a.out.display()))
}
