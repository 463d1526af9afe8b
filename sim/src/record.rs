//! Reading and writing whole records (offline runs, `plot`, the demo); the
//! row itself is `teleop_common::record::Row`.

use std::path::Path;

pub use teleop_common::record::{Row, STATE_ENGAGED, STATE_HOLD, STATE_IDLE};

/// The header of an identification sweep (train.csv, test.csv).
pub const SWEEP_COLUMNS: [&str; 3] = ["time_s", "voltage_v", "position_m"];

/// The columns of a record, in [`Row`]'s order: its serialized header, so
/// that the list cannot drift from the schema.
pub fn record_columns() -> anyhow::Result<Vec<String>> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.serialize(Row::default())?;
    let bytes = w.into_inner().map_err(|e| anyhow::anyhow!("{e}"))?;
    let text = String::from_utf8(bytes)?;
    Ok(text
        .lines()
        .next()
        .unwrap_or("")
        .split(',')
        .map(str::to_string)
        .collect())
}

/// What a CSV file is, by its header.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum CsvKind {
    /// A record: has `t_s`.
    Record,
    /// An identification sweep: has time_s, voltage_v and position_m.
    Sweep,
    /// Neither; the header it has.
    Other(Vec<String>),
}

fn open(path: &Path) -> anyhow::Result<csv::Reader<std::fs::File>> {
    csv::ReaderBuilder::new()
        .trim(csv::Trim::All)
        .from_path(path)
        .map_err(|e| anyhow::anyhow!("cannot open {}: {e}", path.display()))
}

fn header(path: &Path, rdr: &mut csv::Reader<std::fs::File>) -> anyhow::Result<Vec<String>> {
    Ok(rdr
        .headers()
        .map_err(|e| anyhow::anyhow!("{}: line 1: {e}", path.display()))?
        .iter()
        .map(str::to_string)
        .collect())
}

fn kind_of(header: &[String]) -> CsvKind {
    let has = |c: &str| header.iter().any(|h| h == c);
    if has("t_s") {
        CsvKind::Record
    } else if SWEEP_COLUMNS.iter().all(|c| has(c)) {
        CsvKind::Sweep
    } else {
        CsvKind::Other(header.to_vec())
    }
}

/// What `path` holds, by its header line.
pub fn csv_kind(path: &Path) -> anyhow::Result<CsvKind> {
    let mut rdr = open(path)?;
    Ok(kind_of(&header(path, &mut rdr)?))
}

/// Why a header is not a record's: what it looks like instead, what a
/// record has.
fn not_a_record(path: &Path, header: &[String], columns: &[String]) -> anyhow::Error {
    let found = if header.iter().all(|h| h.is_empty()) {
        "an empty header".to_string()
    } else {
        format!("the header `{}`", header.join(","))
    };
    let what = match kind_of(header) {
        CsvKind::Sweep => format!(
            "this looks like an identification sweep ({}), not a record; `teleop-sim plot` draws a sweep, `teleop-sim identify` fits one",
            SWEEP_COLUMNS.join(",")
        ),
        _ => format!(
            "this is neither a record nor an identification sweep (a sweep has {})",
            SWEEP_COLUMNS.join(",")
        ),
    };
    anyhow::anyhow!(
        "{}: line 1: {what}: a record (run.csv, server.csv, client.csv) has a column t_s and any of {}; found {found}",
        path.display(),
        columns[1..].join(",")
    )
}

/// Read a record back (for `teleop-sim plot`). Columns may come in any
/// order and a record may lack any of them but `t_s` (an older or a
/// hand-cut file); a column it lacks reads as empty. Errors name the file,
/// the line and the column.
pub fn read_csv(path: &Path) -> anyhow::Result<Vec<Row>> {
    let name = path.display();
    let mut rdr = open(path)?;
    let header = header(path, &mut rdr)?;
    let columns = record_columns()?;
    if kind_of(&header) != CsvKind::Record {
        return Err(not_a_record(path, &header, &columns));
    }
    let known = columns.iter().skip(1).any(|c| header.contains(c));
    if !known {
        anyhow::bail!(
            "{name}: line 1: a record with t_s and nothing else known: expected any of {}; found the header `{}`",
            columns[1..].join(","),
            header.join(",")
        );
    }
    // Where each of Row's columns is in this file.
    let at: Vec<Option<usize>> = columns
        .iter()
        .map(|c| header.iter().position(|h| h == c))
        .collect();
    let canonical = csv::StringRecord::from(columns.clone());
    let mut rows = Vec::new();
    for r in rdr.records() {
        let r = r.map_err(|e| {
            let line = e.position().map_or(0, |p| p.line());
            anyhow::anyhow!("{name}: line {line}: {e}")
        })?;
        let line = r.position().map_or(0, |p| p.line());
        let row: csv::StringRecord = at
            .iter()
            .map(|i| i.and_then(|i| r.get(i)).unwrap_or(""))
            .collect();
        let parsed: Row = row.deserialize(Some(&canonical)).map_err(|e| {
            let field = match e.kind() {
                csv::ErrorKind::Deserialize { err, .. } => err.field(),
                _ => None,
            };
            match field.map(|f| f as usize) {
                Some(f) if f < columns.len() => {
                    let col = &columns[f];
                    let cell = row.get(f).unwrap_or("");
                    let want = match col.as_str() {
                        "t_s" => "a number (every row needs a time)",
                        "state" => "a state code (0 idle, 1 engaged, 2 hold) or empty",
                        _ => "a number or empty",
                    };
                    anyhow::anyhow!("{name}: line {line}: {col} `{cell}` is not {want}")
                }
                _ => anyhow::anyhow!("{name}: line {line}: not a record row: {e}"),
            }
        })?;
        rows.push(parsed);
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
