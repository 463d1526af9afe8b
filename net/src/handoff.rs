//! Latest-value handoff between a loop thread and the async side: a
//! lock-free triple buffer.
//!
//! The writer and the reader each own one of three slots; the third is the
//! "back" slot, exchanged with one atomic swap per write and per fresh read.
//! Neither side ever waits for the other, neither allocates after
//! construction, and a slow reader simply sees the newest value (older ones
//! are overwritten, and counted). That is what a control loop needs from a
//! state stream: never block, never queue, always the latest.
//!
//! One writer and one reader ([`LatestWriter`] and [`LatestReader`] are not
//! `Clone`). A zenoh callback may run on several threads at once, so that
//! side wraps its writer in a mutex *on the async side*; the loop side never
//! touches that lock.

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use tokio::sync::Notify;

const INDEX_MASK: u8 = 0b011;
const FRESH: u8 = 0b100;

struct Shared<T> {
    slots: [UnsafeCell<Option<T>>; 3],
    /// Index of the back slot (bits 0-1), FRESH if written since the last read.
    back: AtomicU8,
    writes: AtomicU64,
    overwritten: AtomicU64,
    writer_gone: AtomicBool,
    notify: Notify,
}

// SAFETY: a slot is only accessed by the side that currently owns its index;
// ownership moves between sides only through the AcqRel swap on `back`, which
// orders the previous owner's accesses before the next owner's. T crosses
// threads by value, hence T: Send.
unsafe impl<T: Send> Sync for Shared<T> {}
unsafe impl<T: Send> Send for Shared<T> {}

/// The writing end: [`LatestWriter::write`] never blocks.
pub struct LatestWriter<T> {
    shared: Arc<Shared<T>>,
    index: u8,
}

/// The reading end: [`LatestReader::latest`] never blocks;
/// [`LatestReader::changed`] waits asynchronously for a new value.
pub struct LatestReader<T> {
    shared: Arc<Shared<T>>,
    index: u8,
    reads: u64,
}

/// A new, empty handoff.
pub fn latest<T: Send>() -> (LatestWriter<T>, LatestReader<T>) {
    let shared = Arc::new(Shared {
        slots: [
            UnsafeCell::new(None),
            UnsafeCell::new(None),
            UnsafeCell::new(None),
        ],
        back: AtomicU8::new(1),
        writes: AtomicU64::new(0),
        overwritten: AtomicU64::new(0),
        writer_gone: AtomicBool::new(false),
        notify: Notify::new(),
    });
    (
        LatestWriter {
            shared: shared.clone(),
            index: 0,
        },
        LatestReader {
            shared,
            index: 2,
            reads: 0,
        },
    )
}

impl<T: Send> LatestWriter<T> {
    /// Publish `value` as the latest. Wait-free; wakes an async reader
    /// waiting in [`LatestReader::changed`] (an atomic operation when no
    /// one waits).
    pub fn write(&mut self, value: T) {
        // SAFETY: the writer owns slot `self.index` (see `Shared`).
        unsafe { *self.shared.slots[self.index as usize].get() = Some(value) };
        let prev = self.shared.back.swap(self.index | FRESH, Ordering::AcqRel);
        self.index = prev & INDEX_MASK;
        if prev & FRESH != 0 {
            self.shared.overwritten.fetch_add(1, Ordering::Relaxed);
        }
        self.shared.writes.fetch_add(1, Ordering::Relaxed);
        self.shared.notify.notify_one();
    }

    /// Values written so far.
    pub fn writes(&self) -> u64 {
        self.shared.writes.load(Ordering::Relaxed)
    }
}

impl<T> Drop for LatestWriter<T> {
    fn drop(&mut self) {
        self.shared.writer_gone.store(true, Ordering::Release);
        self.shared.notify.notify_one();
    }
}

impl<T: Send> LatestReader<T> {
    /// Take the back slot if it holds a value newer than ours.
    fn refresh(&mut self) -> bool {
        if self.shared.back.load(Ordering::Relaxed) & FRESH == 0 {
            return false;
        }
        let prev = self.shared.back.swap(self.index, Ordering::AcqRel);
        self.index = prev & INDEX_MASK;
        self.reads += 1;
        true
    }

    /// The newest value written so far (`None` before the first write).
    /// Wait-free.
    pub fn latest(&mut self) -> Option<&T> {
        self.refresh();
        // SAFETY: the reader owns slot `self.index`.
        unsafe { (*self.shared.slots[self.index as usize].get()).as_ref() }
    }

    /// The newest value if it was written since the last read, else `None`.
    pub fn take_new(&mut self) -> Option<&T> {
        if self.refresh() {
            // SAFETY: as in `latest`.
            unsafe { (*self.shared.slots[self.index as usize].get()).as_ref() }
        } else {
            None
        }
    }

    /// Whether a value newer than the last one read is waiting.
    pub fn has_new(&self) -> bool {
        self.shared.back.load(Ordering::Acquire) & FRESH != 0
    }

    /// Wait until a new value is available (then read it with
    /// [`LatestReader::latest`]). Returns `false` once the writer is gone
    /// and nothing new is left.
    pub async fn changed(&mut self) -> bool {
        loop {
            let notified = self.shared.notify.notified();
            if self.has_new() {
                return true;
            }
            if self.shared.writer_gone.load(Ordering::Acquire) {
                return self.has_new();
            }
            notified.await;
        }
    }

    /// Values written so far, by the writer.
    pub fn writes(&self) -> u64 {
        self.shared.writes.load(Ordering::Relaxed)
    }

    /// Fresh values this reader took.
    pub fn reads(&self) -> u64 {
        self.reads
    }

    /// Values overwritten before anyone read them: how far the reader falls
    /// behind the writer.
    pub fn overwritten(&self) -> u64 {
        self.shared.overwritten.load(Ordering::Relaxed)
    }

    pub fn writer_gone(&self) -> bool {
        self.shared.writer_gone.load(Ordering::Acquire)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_see_the_latest_and_count_overwrites() {
        let (mut w, mut r) = latest::<u32>();
        assert_eq!(r.latest(), None);
        assert!(!r.has_new());
        w.write(1);
        w.write(2);
        w.write(3);
        assert!(r.has_new());
        assert_eq!(r.take_new(), Some(&3));
        assert_eq!(r.take_new(), None);
        assert_eq!(r.latest(), Some(&3));
        assert_eq!((r.writes(), r.reads(), r.overwritten()), (3, 1, 2));
        w.write(4);
        assert_eq!(r.latest(), Some(&4));
    }

    #[test]
    fn non_copy_values_are_dropped_once() {
        let token = Arc::new(());
        let (mut w, mut r) = latest::<Arc<()>>();
        for _ in 0..10 {
            w.write(token.clone());
        }
        assert!(r.latest().is_some());
        // At most three clones are alive: one per slot.
        assert!(Arc::strong_count(&token) <= 4);
        drop(w);
        drop(r);
        assert_eq!(Arc::strong_count(&token), 1);
    }

    #[test]
    fn values_cross_threads_whole_and_in_order() {
        // A torn read would show a block whose words differ.
        let (mut w, mut r) = latest::<[u64; 16]>();
        let n = 200_000u64;
        let writer = std::thread::spawn(move || {
            for k in 1..=n {
                w.write([k; 16]);
            }
        });
        let mut last = 0;
        let mut fresh = 0u64;
        while last < n {
            if let Some(v) = r.take_new() {
                assert!(v.iter().all(|&x| x == v[0]), "torn read {v:?}");
                assert!(v[0] > last, "went back from {last} to {}", v[0]);
                last = v[0];
                fresh += 1;
            }
        }
        writer.join().unwrap();
        assert_eq!(r.writes(), n);
        // Every write was either read or overwritten, exactly once.
        assert_eq!(fresh + r.overwritten(), n);
    }

    #[test]
    fn async_reader_wakes_on_writes_and_ends_with_the_writer() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let (mut w, mut r) = latest::<u64>();
        let seen = rt.spawn(async move {
            let mut seen = Vec::new();
            while r.changed().await {
                seen.push(*r.latest().unwrap());
            }
            seen
        });
        let writer = std::thread::spawn(move || {
            for k in 1..=1000u64 {
                w.write(k);
                if k % 100 == 0 {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
            }
        });
        writer.join().unwrap();
        let seen = rt.block_on(seen).unwrap();
        assert_eq!(seen.last(), Some(&1000));
        assert!(seen.windows(2).all(|p| p[0] < p[1]), "not increasing");
    }
}
