//! CSV recorder that never blocks the loop and whose file survives a crash.
//!
//! The loop pushes rows into a lock-free single-producer ring
//! ([`crate::handoff::queue`]): no lock, no allocation, no system call; a
//! full ring drops the row and counts it, never waits. The writer thread
//! polls the ring every [`WRITE_POLL`] (the loop never wakes it), serialises
//! at most `record.batch_rows` rows into a buffer of whole rows and hands the
//! buffer to the kernel in one write, so the file ends on a row boundary
//! after every write: a kill -9 loses the rows of at most one poll and
//! leaves no torn row (the kernel keeps what was written; it cuts a write
//! only if the kill lands during that write's copy, microseconds every
//! 10 ms, and then at a page boundary). An `fdatasync` at least every
//! `record.fsync_interval_s` puts the rows on the disk against a power cut.
//!
//! A write that fails (a full disk, a file-size limit) stops the recording,
//! not the control: the writer truncates the file back to its last whole
//! row, logs the error once and ends; the error reaches the status
//! ([`RecordHealth`]) and the summary ([`RecordInfo`]), and the loop's rows
//! from then on are counted as unrecorded.

use crate::handoff::{queue, QueueReader, QueueWriter};
use anyhow::Context;
use serde::Serialize;
use std::fs::File;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};
use teleop_common::config::RecordConfig;

/// What a finished recording holds: the summaries' record entry.
pub use teleop_common::report::RecordInfo;

/// Rows the ring between a loop and its writer holds: 3 s of a 10 kHz
/// loop, so a disk that stalls the writer that long loses no row.
pub const RECORD_QUEUE_ROWS: usize = 30_000;

/// How often the writer looks for rows: a tenth of the 100 ms within which
/// a row must reach the file.
pub const WRITE_POLL: Duration = Duration::from_millis(10);

/// Between the loop's sink, the writer thread and the async side. The loop
/// touches only the atomics.
struct Shared {
    written: AtomicU64,
    unrecorded: AtomicU64,
    /// Set by the writer when it stopped on an error (then `error` is set).
    failed: AtomicBool,
    error: OnceLock<String>,
    stop: AtomicBool,
}

/// The loop's end: [`RowSink::push`] never blocks, locks, allocates or
/// makes a system call. One per recorder (a single producer).
pub struct RowSink<R> {
    tx: QueueWriter<R>,
    shared: Arc<Shared>,
}

impl<R: Send> RowSink<R> {
    /// Queue `row`; `false` if it was not (ring full, or the recording
    /// stopped on an error).
    pub fn push(&mut self, row: R) -> bool {
        if self.shared.failed.load(Ordering::Relaxed) {
            self.shared.unrecorded.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        self.tx.push(row)
    }
}

/// How the recording goes, for the status: cheap to clone, read on the
/// async side.
#[derive(Clone)]
pub struct RecordHealth {
    shared: Arc<Shared>,
}

impl RecordHealth {
    /// Why the recording stopped, if it did.
    pub fn error(&self) -> Option<&str> {
        self.shared.error.get().map(String::as_str)
    }

    /// The error as a status may carry it: no control characters, at most
    /// `MAX_TEXT_LEN` bytes.
    pub fn status_text(&self) -> Option<String> {
        let max = teleop_common::protocol::MAX_TEXT_LEN;
        let mut text = String::new();
        for c in self.error()?.chars() {
            let c = if c.is_control() { ' ' } else { c };
            if text.len() + c.len_utf8() > max {
                break;
            }
            text.push(c);
        }
        Some(text)
    }

    pub fn rows_written(&self) -> u64 {
        self.shared.written.load(Ordering::Relaxed)
    }
}

/// Close `recorder`, if there is one: what it wrote, dropped and why it
/// stopped, for the summary of the process that recorded.
pub fn finish_optional<R>(recorder: Option<Recorder<R>>) -> Option<RecordInfo> {
    recorder.map(Recorder::finish)
}

/// Owner of the writer thread.
pub struct Recorder<R> {
    path: PathBuf,
    shared: Arc<Shared>,
    /// The ring's counters (pushed, dropped), read at the end.
    counts: crate::handoff::QueueCounts,
    thread: Option<JoinHandle<()>>,
    _rows: std::marker::PhantomData<fn(R)>,
}

impl<R: Serialize + Send + 'static> Recorder<R> {
    /// Create (truncate) `path` and start the writer; the ring holds
    /// `capacity` rows (e.g. [`RECORD_QUEUE_ROWS`]). Returns the recorder
    /// and the loop's sink.
    pub fn create(
        path: impl AsRef<Path>,
        capacity: usize,
        cfg: &RecordConfig,
    ) -> anyhow::Result<(Self, RowSink<R>)> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path)
            .with_context(|| format!("cannot create record file {}", path.display()))?;
        ignore_file_size_signal();
        let (tx, rx) = queue::<R>(capacity.max(1));
        let shared = Arc::new(Shared {
            written: AtomicU64::new(0),
            unrecorded: AtomicU64::new(0),
            failed: AtomicBool::new(false),
            error: OnceLock::new(),
            stop: AtomicBool::new(false),
        });
        let writer = Writer {
            rx,
            file,
            shared: shared.clone(),
            shown: path.display().to_string(),
            batch_rows: cfg.batch_rows.max(1),
            fsync_interval: Duration::from_secs_f64(cfg.fsync_interval_s),
        };
        let counts = writer.rx.counts();
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || writer.run())
            .context("cannot start the recorder thread")?;
        Ok((
            Self {
                path,
                shared: shared.clone(),
                counts,
                thread: Some(thread),
                _rows: std::marker::PhantomData,
            },
            RowSink { tx, shared },
        ))
    }
}

impl<R> Recorder<R> {
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// For the status: how the recording goes.
    pub fn health(&self) -> RecordHealth {
        RecordHealth {
            shared: self.shared.clone(),
        }
    }

    /// Write what is queued, sync, close: call it after the loop ended.
    /// Always returns what happened, an error included.
    pub fn finish(mut self) -> RecordInfo {
        self.stop_and_join();
        RecordInfo {
            path: self.path.clone(),
            rows_written: self.shared.written.load(Ordering::Relaxed),
            rows_dropped: self.counts.dropped(),
            rows_unrecorded: self.shared.unrecorded.load(Ordering::Relaxed),
            error: self.shared.error.get().cloned(),
        }
    }

    fn stop_and_join(&mut self) {
        self.shared.stop.store(true, Ordering::Release);
        if let Some(t) = self.thread.take() {
            if t.join().is_err() {
                let e = format!(
                    "recording stopped: the writer of {} panicked",
                    self.path.display()
                );
                tracing::error!("{e}");
                let _ = self.shared.error.set(e);
            }
        }
    }
}

impl<R> Drop for Recorder<R> {
    fn drop(&mut self) {
        self.stop_and_join();
    }
}

/// A file-size limit (RLIMIT_FSIZE) must end the recording with an error,
/// like a full disk, not kill the process with SIGXFSZ while the stage is
/// engaged. Process-wide; nothing here wants that signal's default.
fn ignore_file_size_signal() {
    #[cfg(unix)]
    // SAFETY: setting a signal's disposition to SIG_IGN has no
    // preconditions and runs no handler code.
    unsafe {
        libc::signal(libc::SIGXFSZ, libc::SIG_IGN);
    }
}

/// The bytes of one write: whole rows only.
struct Batch {
    buf: Vec<u8>,
    header_written: bool,
}

struct Writer<R> {
    rx: QueueReader<R>,
    file: File,
    shared: Arc<Shared>,
    shown: String,
    batch_rows: usize,
    fsync_interval: Duration,
}

impl<R: Serialize + Send> Writer<R> {
    fn run(mut self) {
        let mut batch = Batch {
            buf: Vec::with_capacity(1 << 16),
            header_written: false,
        };
        // File length at the end of the last whole row written.
        let mut whole_len: u64 = 0;
        let mut next_sync = Instant::now() + self.fsync_interval;
        let mut unsynced = false;
        let mut reported_dropped = 0;
        let mut last_report = Instant::now() - Duration::from_secs(10);
        loop {
            // Read before draining: every row pushed before the stop is
            // written below.
            let stopping = self.shared.stop.load(Ordering::Acquire);
            let rows = match self.write_batch(&mut batch, &mut whole_len) {
                Ok(n) => n,
                Err(e) => return self.fail(e, whole_len),
            };
            unsynced |= rows > 0;
            let done = stopping && self.rx.is_empty();
            if unsynced && (done || Instant::now() >= next_sync) {
                if let Err(e) = self
                    .file
                    .sync_data()
                    .with_context(|| format!("cannot sync {}", self.shown))
                {
                    return self.fail(e, whole_len);
                }
                unsynced = false;
                next_sync = Instant::now() + self.fsync_interval;
            }
            if done {
                return;
            }
            let dropped = self.rx.dropped();
            if dropped > reported_dropped && last_report.elapsed() >= Duration::from_secs(5) {
                tracing::warn!(
                    "record {}: {} rows dropped (queue full: the disk is slower than the loop)",
                    self.shown,
                    dropped - reported_dropped
                );
                reported_dropped = dropped;
                last_report = Instant::now();
            }
            // A full batch: more rows are likely waiting.
            if rows < self.batch_rows {
                let to_sync = next_sync.saturating_duration_since(Instant::now());
                std::thread::sleep(if unsynced {
                    WRITE_POLL.min(to_sync)
                } else {
                    WRITE_POLL
                });
            }
        }
    }

    /// Serialise up to `batch_rows` queued rows and write them in one go.
    fn write_batch(&mut self, batch: &mut Batch, whole_len: &mut u64) -> anyhow::Result<usize> {
        if self.rx.is_empty() {
            return Ok(0);
        }
        batch.buf.clear();
        let mut rows = 0;
        {
            // The header (from the row's field names) once, before the
            // first row.
            let mut csv = csv::WriterBuilder::new()
                .has_headers(!batch.header_written)
                .from_writer(&mut batch.buf);
            while rows < self.batch_rows {
                let Some(row) = self.rx.pop() else { break };
                csv.serialize(row)
                    .with_context(|| format!("cannot encode a row of {}", self.shown))?;
                rows += 1;
            }
            csv.flush()
                .with_context(|| format!("cannot encode rows of {}", self.shown))?;
        }
        batch.header_written = true;
        self.file
            .write_all(&batch.buf)
            .with_context(|| format!("cannot write {}", self.shown))?;
        *whole_len += batch.buf.len() as u64;
        self.shared
            .written
            .fetch_add(rows as u64, Ordering::Relaxed);
        Ok(rows)
    }

    /// Stop recording on `e`: back to the last whole row, say why once.
    fn fail(self, e: anyhow::Error, whole_len: u64) {
        let written = self.shared.written.load(Ordering::Relaxed);
        let truncated = match self.file.set_len(whole_len) {
            Ok(()) => String::new(),
            Err(t) => format!("; cutting it back to its last whole row failed too: {t}"),
        };
        let msg = format!(
            "recording stopped: {e:#} ({written} rows recorded{truncated}); the control goes on \
             without a record"
        );
        tracing::error!("{msg}");
        let _ = self.shared.error.set(msg);
        self.shared.failed.store(true, Ordering::Release);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[derive(Serialize)]
    struct Row {
        t_s: f64,
        position_m: f64,
        state: &'static str,
    }

    fn temp_path(name: &str) -> PathBuf {
        std::env::temp_dir().join(format!("teleop-net-{}-{name}.csv", std::process::id()))
    }

    fn row(k: u64) -> Row {
        Row {
            t_s: k as f64 * 1e-4,
            position_m: 1e-6 * k as f64,
            state: "engaged",
        }
    }

    #[test]
    fn rows_from_another_thread_reach_the_file_in_order() {
        let path = temp_path("order");
        let (rec, mut sink) =
            Recorder::<Row>::create(&path, 100_000, &RecordConfig::default()).unwrap();
        let loop_thread = std::thread::spawn(move || {
            for k in 0..20_000 {
                assert!(sink.push(row(k)));
            }
        });
        loop_thread.join().unwrap();
        let summary = rec.finish();
        assert_eq!(summary.rows_written, 20_000);
        assert_eq!(summary.rows_dropped, 0);
        assert_eq!(summary.error, None);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("t_s,position_m,state"));
        let rows: Vec<&str> = lines.collect();
        assert_eq!(rows.len(), 20_000);
        assert_eq!(rows[1], "0.0001,1e-6,engaged");
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn rows_reach_the_file_within_a_poll_without_finish() {
        // What a kill -9 finds: the rows pushed up to a poll ago, in the
        // file, whole, while the recorder still runs.
        let path = temp_path("live");
        let cfg = RecordConfig {
            batch_rows: 7,
            fsync_interval_s: 0.02,
        };
        let (rec, mut sink) = Recorder::<Row>::create(&path, 1000, &cfg).unwrap();
        for k in 0..100 {
            assert!(sink.push(row(k)));
        }
        let t0 = Instant::now();
        let text = loop {
            let text = std::fs::read_to_string(&path).unwrap();
            if text.lines().count() == 101 || t0.elapsed() > Duration::from_secs(20) {
                break text;
            }
            std::thread::sleep(Duration::from_millis(2));
        };
        assert!(text.ends_with('\n'), "torn last row: {text:?}");
        assert_eq!(text.lines().count(), 101, "{text}");
        assert_eq!(rec.health().rows_written(), 100);
        drop(rec);
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let path = temp_path("full");
        let (rec, mut sink) = Recorder::<Row>::create(&path, 4, &RecordConfig::default()).unwrap();
        let mut accepted = 0u64;
        // Far faster than the writer's 10 ms poll: the ring fills.
        for k in 0..100_000 {
            accepted += u64::from(sink.push(row(k)));
        }
        assert!(accepted < 100_000);
        let summary = rec.finish();
        assert_eq!(summary.rows_written, accepted);
        assert_eq!(summary.rows_dropped, 100_000 - accepted);
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn drop_writes_what_was_queued() {
        let path = temp_path("drop");
        {
            let (_rec, mut sink) =
                Recorder::<Row>::create(&path, 10, &RecordConfig::default()).unwrap();
            sink.push(Row {
                t_s: 1.5,
                position_m: 2.0,
                state: "hold",
            });
        }
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text, "t_s,position_m,state\n1.5,2.0,hold\n");
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn a_failed_write_stops_the_recording_at_a_whole_row_and_says_why() {
        // /dev/full fails every write with ENOSPC, as a full disk does.
        let path = PathBuf::from("/dev/full");
        if !path.exists() {
            eprintln!("no /dev/full here: skipped");
            return;
        }
        let (rec, mut sink) =
            Recorder::<Row>::create(&path, 100, &RecordConfig::default()).unwrap();
        assert!(sink.push(row(1)));
        let health = rec.health();
        let t0 = Instant::now();
        while health.error().is_none() {
            assert!(t0.elapsed() < Duration::from_secs(20), "no error seen");
            std::thread::sleep(Duration::from_millis(5));
        }
        // From now on the loop's rows are counted, not queued.
        assert!(!sink.push(row(2)));
        assert!(!sink.push(row(3)));
        let info = rec.finish();
        let e = info.error.expect("the error in the summary");
        assert!(
            e.contains("recording stopped") && e.contains("/dev/full"),
            "{e}"
        );
        assert!(e.to_lowercase().contains("no space"), "{e}");
        assert_eq!((info.rows_written, info.rows_unrecorded), (0, 2));
    }

    #[test]
    fn bad_path_names_the_file() {
        let err = Recorder::<Row>::create("/nonexistent-dir/x.csv", 10, &RecordConfig::default())
            .err()
            .unwrap();
        assert!(
            format!("{err:#}").contains("/nonexistent-dir/x.csv"),
            "{err:#}"
        );
    }
}
