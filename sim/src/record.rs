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

/// Smallest buffer worth backing with huge pages [bytes]: one 2 MiB page
/// and a little, or the advice covers no whole huge page.
const HUGE_PAGE_MIN_BYTES: usize = 4 << 20;

/// An empty vector with room for `n` records, backed by transparent huge
/// pages where the kernel offers them (Linux, THP `madvise` or `always`).
/// A 10 s run at 10 kHz records 19 MB of rows; touched for the first time
/// in 4 KiB pages, that is one page fault every 21 rows, and the faults
/// were 40% of the loop's time (docs/SIMULATION.md, "Speed"). In 2 MiB
/// pages it is ten. Elsewhere, or if the kernel says no, an ordinary
/// vector: the advice changes the cost, never the contents.
pub fn record_buffer<T>(n: usize) -> Vec<T> {
    let v = Vec::with_capacity(n);
    let bytes = v.capacity().saturating_mul(std::mem::size_of::<T>());
    if bytes >= HUGE_PAGE_MIN_BYTES {
        advise_huge_pages(v.as_ptr() as usize, bytes);
    }
    v
}

#[cfg(target_os = "linux")]
fn advise_huge_pages(start: usize, bytes: usize) {
    // madvise wants a page-aligned start: advise the whole pages inside.
    const PAGE: usize = 4096;
    let first = start.next_multiple_of(PAGE);
    let end = (start + bytes) / PAGE * PAGE;
    if end > first {
        // SAFETY: [first, end) lies inside the vector's own allocation,
        // which it still owns; MADV_HUGEPAGE changes how the kernel backs
        // those pages, not their contents or ownership. A refusal (THP
        // off) leaves ordinary pages, so the result is ignored.
        unsafe {
            libc::madvise(first as *mut libc::c_void, end - first, libc::MADV_HUGEPAGE);
        }
    }
}

#[cfg(not(target_os = "linux"))]
fn advise_huge_pages(_start: usize, _bytes: usize) {}
