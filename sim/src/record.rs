//! Reading and writing whole records (offline runs, `plot`, the demo); the
//! row itself is `teleop_common::record::Row`.

use std::path::Path;

pub use teleop_common::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};

/// Read a record back (for `teleop-sim plot`), with an error naming the line.
pub fn read_csv(path: &Path) -> anyhow::Result<Vec<Row>> {
    let mut rdr = csv::Reader::from_path(path)
        .map_err(|e| anyhow::anyhow!("cannot open record {}: {e}", path.display()))?;
    let mut rows = Vec::new();
    for (i, r) in rdr.deserialize().enumerate() {
        let row: Row = r.map_err(|e| {
            anyhow::anyhow!(
                "{}: row {} is not a teleop record row: {e}",
                path.display(),
                i + 2
            )
        })?;
        rows.push(row);
    }
    Ok(rows)
}

/// Write a whole record (offline runs; the live sides stream rows instead).
pub fn write_csv(path: &Path, rows: &[Row]) -> anyhow::Result<()> {
    let mut w = csv::Writer::from_path(path)
        .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", path.display()))?;
    for r in rows {
        w.serialize(r)?;
    }
    w.flush()?;
    Ok(())
}
