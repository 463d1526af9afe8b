//! CSV recorder that never blocks the loop.
//!
//! The loop pushes rows into a bounded channel with `try_send` (lock-free
//! while the writer is not parked on an empty channel; then a short wake-up);
//! when the channel is full the row is dropped and counted, never waited
//! for. A writer thread serialises rows (header from the row's field names)
//! into a buffered file, flushes at least once a second when idle, and
//! flushes and closes on [`Recorder::finish`] or drop, which is what the
//! Ctrl-C path must call.

use anyhow::Context;
use serde::Serialize;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

struct Counters {
    dropped: AtomicU64,
    written: AtomicU64,
    stop: AtomicBool,
}

/// The loop's end: cheap to clone, [`RowSink::push`] never blocks.
pub struct RowSink<R> {
    tx: SyncSender<R>,
    counters: Arc<Counters>,
}

impl<R> Clone for RowSink<R> {
    fn clone(&self) -> Self {
        Self {
            tx: self.tx.clone(),
            counters: self.counters.clone(),
        }
    }
}

impl<R: Send> RowSink<R> {
    /// Queue `row`; `false` if it was dropped (queue full or recorder closed).
    pub fn push(&self, row: R) -> bool {
        match self.tx.try_send(row) {
            Ok(()) => true,
            Err(TrySendError::Full(_)) | Err(TrySendError::Disconnected(_)) => {
                self.counters.dropped.fetch_add(1, Ordering::Relaxed);
                false
            }
        }
    }

    pub fn dropped(&self) -> u64 {
        self.counters.dropped.load(Ordering::Relaxed)
    }
}

/// What a finished recording holds: the summaries' record entry.
pub use teleop_common::report::RecordInfo;

/// Close `recorder`, if there is one: what it wrote and dropped, for the
/// summary of the process that recorded.
pub fn finish_optional<R>(recorder: Option<Recorder<R>>) -> anyhow::Result<Option<RecordInfo>> {
    recorder.map(Recorder::finish).transpose()
}

/// Owner of the writer thread.
pub struct Recorder<R> {
    path: PathBuf,
    sink: RowSink<R>,
    thread: Option<JoinHandle<anyhow::Result<()>>>,
}

impl<R: Serialize + Send + 'static> Recorder<R> {
    /// Create (truncate) `path` and start the writer; the channel holds
    /// `capacity` rows (e.g. 1 s of a 10 kHz loop = 10 000).
    pub fn create(path: impl AsRef<Path>, capacity: usize) -> anyhow::Result<Self> {
        let path = path.as_ref().to_path_buf();
        let file = File::create(&path)
            .with_context(|| format!("cannot create record file {}", path.display()))?;
        let (tx, rx) = mpsc::sync_channel::<R>(capacity.max(1));
        let counters = Arc::new(Counters {
            dropped: AtomicU64::new(0),
            written: AtomicU64::new(0),
            stop: AtomicBool::new(false),
        });
        let c = counters.clone();
        let shown = path.display().to_string();
        let thread = std::thread::Builder::new()
            .name("recorder".into())
            .spawn(move || write_rows(rx, file, &c, &shown))
            .context("cannot start the recorder thread")?;
        Ok(Self {
            path,
            sink: RowSink { tx, counters },
            thread: Some(thread),
        })
    }
}

impl<R> Recorder<R> {
    /// A sink for the loop.
    pub fn sink(&self) -> RowSink<R> {
        self.sink.clone()
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Write what is queued, flush, close. Rows pushed after this are dropped.
    pub fn finish(mut self) -> anyhow::Result<RecordInfo> {
        self.stop_and_join()?;
        Ok(RecordInfo {
            path: self.path.clone(),
            rows_written: self.sink.counters.written.load(Ordering::Relaxed),
            rows_dropped: self.sink.counters.dropped.load(Ordering::Relaxed),
        })
    }

    fn stop_and_join(&mut self) -> anyhow::Result<()> {
        self.sink.counters.stop.store(true, Ordering::Release);
        match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| anyhow::anyhow!("recorder thread panicked"))?,
            None => Ok(()),
        }
    }
}

impl<R> Drop for Recorder<R> {
    fn drop(&mut self) {
        if let Err(e) = self.stop_and_join() {
            tracing::error!("record {}: {e:#}", self.path.display());
        }
    }
}

fn write_rows<R: Serialize>(
    rx: mpsc::Receiver<R>,
    file: File,
    counters: &Counters,
    shown: &str,
) -> anyhow::Result<()> {
    let mut out = csv::Writer::from_writer(BufWriter::with_capacity(1 << 16, file));
    let mut last_flush = Instant::now();
    let mut reported_dropped = 0;
    let mut last_report = Instant::now() - Duration::from_secs(10);
    let write_one = |out: &mut csv::Writer<BufWriter<File>>, row: R| -> anyhow::Result<()> {
        out.serialize(row)
            .with_context(|| format!("cannot write a row to {shown}"))?;
        counters.written.fetch_add(1, Ordering::Relaxed);
        Ok(())
    };
    loop {
        match rx.recv_timeout(Duration::from_millis(100)) {
            Ok(row) => write_one(&mut out, row)?,
            Err(RecvTimeoutError::Timeout) => {}
            Err(RecvTimeoutError::Disconnected) => break,
        }
        if counters.stop.load(Ordering::Acquire) {
            break;
        }
        if last_flush.elapsed() >= Duration::from_secs(1) {
            out.flush()
                .with_context(|| format!("cannot flush {shown}"))?;
            last_flush = Instant::now();
        }
        let dropped = counters.dropped.load(Ordering::Relaxed);
        if dropped > reported_dropped && last_report.elapsed() >= Duration::from_secs(5) {
            tracing::warn!(
                "record {shown}: {} rows dropped (queue full: the disk is slower than the loop)",
                dropped - reported_dropped
            );
            reported_dropped = dropped;
            last_report = Instant::now();
        }
    }
    // Whatever was queued before the stop is still written.
    while let Ok(row) = rx.try_recv() {
        write_one(&mut out, row)?;
    }
    out.flush()
        .with_context(|| format!("cannot flush {shown}"))?;
    Ok(())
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

    #[test]
    fn rows_from_another_thread_reach_the_file_in_order() {
        let path = temp_path("order");
        let rec = Recorder::<Row>::create(&path, 100_000).unwrap();
        let sink = rec.sink();
        let loop_thread = std::thread::spawn(move || {
            for k in 0..20_000 {
                assert!(sink.push(Row {
                    t_s: k as f64 * 1e-4,
                    position_m: 1e-6 * k as f64,
                    state: "engaged",
                }));
            }
        });
        loop_thread.join().unwrap();
        let summary = rec.finish().unwrap();
        assert_eq!(summary.rows_written, 20_000);
        assert_eq!(summary.rows_dropped, 0);
        let text = std::fs::read_to_string(&path).unwrap();
        let mut lines = text.lines();
        assert_eq!(lines.next(), Some("t_s,position_m,state"));
        let rows: Vec<&str> = lines.collect();
        assert_eq!(rows.len(), 20_000);
        assert_eq!(rows[1], "0.0001,1e-6,engaged");
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let path = temp_path("full");
        let rec = Recorder::<Row>::create(&path, 4).unwrap();
        let sink = rec.sink();
        let mut accepted = 0u64;
        // Far faster than the writer: the queue fills.
        for k in 0..100_000 {
            accepted += u64::from(sink.push(Row {
                t_s: k as f64,
                position_m: 0.0,
                state: "x",
            }));
        }
        assert!(sink.dropped() > 0);
        assert_eq!(accepted + sink.dropped(), 100_000);
        let summary = rec.finish().unwrap();
        assert_eq!(summary.rows_written, accepted);
        assert_eq!(summary.rows_dropped, 100_000 - accepted);
        // After finish, pushes are dropped, not blocked.
        assert!(!sink.push(Row {
            t_s: 0.0,
            position_m: 0.0,
            state: "late",
        }));
        std::fs::remove_file(path).ok();
    }

    #[test]
    fn drop_flushes_without_finish() {
        let path = temp_path("drop");
        {
            let rec = Recorder::<Row>::create(&path, 10).unwrap();
            rec.sink().push(Row {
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
    fn bad_path_names_the_file() {
        let err = Recorder::<Row>::create("/nonexistent-dir/x.csv", 10)
            .err()
            .unwrap();
        assert!(
            format!("{err:#}").contains("/nonexistent-dir/x.csv"),
            "{err:#}"
        );
    }
}
