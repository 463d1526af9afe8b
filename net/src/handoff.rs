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
//! For an *outgoing* state stream whose every value should be sent (the
//! link at the loop rate, 10 kHz), [`queue`] is a lock-free single-producer
//! single-consumer ring instead: a sender task that is late by a few periods
//! (a wake-up delayed by the OS or the host) sends the values it missed
//! instead of losing them; only a full ring drops (the newest, counted).
//!
//! One writer and one reader ([`LatestWriter`] and [`LatestReader`] are not
//! `Clone`). A zenoh callback may run on several threads at once, so that
//! side wraps its writer in a mutex *on the async side*; the loop side never
//! touches that lock.
//!
//! A write wakes no one: a reader that waits looks again every tick of a
//! timer it owns (`changed`, or the publisher pumps' own poll at the link
//! rate, net/src/pubsub.rs). Waking a reader would take a lock and a
//! system call on the writing thread, a loop thread at SCHED_FIFO
//! (docs/DESIGN.md, handoffs).

use std::cell::UnsafeCell;
use std::sync::atomic::{AtomicBool, AtomicU64, AtomicU8, Ordering};
use std::sync::Arc;
use tokio::time::Interval;

const INDEX_MASK: u8 = 0b011;
const FRESH: u8 = 0b100;

struct Shared<T> {
    slots: [UnsafeCell<Option<T>>; 3],
    /// Index of the back slot (bits 0-1), FRESH if written since the last read.
    back: AtomicU8,
    writes: AtomicU64,
    overwritten: AtomicU64,
    writer_gone: AtomicBool,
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
    /// Publish `value` as the latest. Wait-free: atomics only, no lock,
    /// no system call, no wake-up.
    pub fn write(&mut self, value: T) {
        // SAFETY: the writer owns slot `self.index` (see `Shared`).
        unsafe { *self.shared.slots[self.index as usize].get() = Some(value) };
        let prev = self.shared.back.swap(self.index | FRESH, Ordering::AcqRel);
        self.index = prev & INDEX_MASK;
        if prev & FRESH != 0 {
            self.shared.overwritten.fetch_add(1, Ordering::Relaxed);
        }
        self.shared.writes.fetch_add(1, Ordering::Relaxed);
    }

    /// Values written so far.
    pub fn writes(&self) -> u64 {
        self.shared.writes.load(Ordering::Relaxed)
    }
}

impl<T> Drop for LatestWriter<T> {
    fn drop(&mut self) {
        self.shared.writer_gone.store(true, Ordering::Release);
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
    /// [`LatestReader::latest`]), looking at every tick of `poll`. Returns
    /// `false` once the writer is gone and nothing new is left.
    pub async fn changed(&mut self, poll: &mut Interval) -> bool {
        loop {
            // Gone first: a value written before the drop is still seen.
            let gone = self.writer_gone();
            if self.has_new() {
                return true;
            }
            if gone {
                return false;
            }
            poll.tick().await;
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

// ---------------------------------------------------------------------------
// Bounded SPSC queue

struct QueueShared<T> {
    slots: Box<[UnsafeCell<std::mem::MaybeUninit<T>>]>,
    mask: usize,
    /// Next slot to read (written by the reader only).
    head: std::sync::atomic::AtomicUsize,
    /// Next slot to write (written by the writer only).
    tail: std::sync::atomic::AtomicUsize,
    counts: Arc<QueueCounters>,
    writer_gone: AtomicBool,
}

#[derive(Default)]
struct QueueCounters {
    pushed: AtomicU64,
    dropped: AtomicU64,
}

/// A [`queue`]'s counters, readable by whoever holds this, after either
/// end is gone.
#[derive(Clone)]
pub struct QueueCounts(Arc<QueueCounters>);

impl QueueCounts {
    /// Values pushed (including dropped ones).
    pub fn pushed(&self) -> u64 {
        self.0.pushed.load(Ordering::Relaxed)
    }

    /// Values the writer dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.0.dropped.load(Ordering::Relaxed)
    }
}

// SAFETY: slot `i` is written only by the writer while `tail <= i < head +
// capacity` says it is free, and read only by the reader while `head <= i <
// tail` says it is full; the Release stores / Acquire loads of `head` and
// `tail` order those accesses. T crosses threads by value, hence T: Send.
unsafe impl<T: Send> Sync for QueueShared<T> {}
unsafe impl<T: Send> Send for QueueShared<T> {}

impl<T> Drop for QueueShared<T> {
    fn drop(&mut self) {
        let (h, t) = (*self.head.get_mut(), *self.tail.get_mut());
        let mut i = h;
        while i != t {
            // SAFETY: slots in [head, tail) hold initialised values; we have
            // exclusive access in drop.
            unsafe { (*self.slots[i & self.mask].get()).assume_init_drop() };
            i = i.wrapping_add(1);
        }
    }
}

/// The writing end of a [`queue`]: [`QueueWriter::push`] never blocks.
pub struct QueueWriter<T> {
    shared: Arc<QueueShared<T>>,
}

/// The reading end of a [`queue`].
pub struct QueueReader<T> {
    shared: Arc<QueueShared<T>>,
}

/// A new, empty queue of at least `capacity` values (rounded up to a power
/// of two, at least 2); all memory is allocated here.
pub fn queue<T: Send>(capacity: usize) -> (QueueWriter<T>, QueueReader<T>) {
    let cap = capacity.max(2).next_power_of_two();
    let slots = (0..cap)
        .map(|_| UnsafeCell::new(std::mem::MaybeUninit::uninit()))
        .collect::<Vec<_>>()
        .into_boxed_slice();
    let shared = Arc::new(QueueShared {
        slots,
        mask: cap - 1,
        head: std::sync::atomic::AtomicUsize::new(0),
        tail: std::sync::atomic::AtomicUsize::new(0),
        counts: Arc::default(),
        writer_gone: AtomicBool::new(false),
    });
    (
        QueueWriter {
            shared: shared.clone(),
        },
        QueueReader { shared },
    )
}

impl<T: Send> QueueWriter<T> {
    /// Append `value`; `false` (and counted in `dropped`) if the queue is
    /// full. Wait-free: atomics only, no allocation, no lock, no system
    /// call, no wake-up.
    pub fn push(&mut self, value: T) -> bool {
        let q = &*self.shared;
        let t = q.tail.load(Ordering::Relaxed);
        let h = q.head.load(Ordering::Acquire);
        q.counts.pushed.fetch_add(1, Ordering::Relaxed);
        if t.wrapping_sub(h) > q.mask {
            q.counts.dropped.fetch_add(1, Ordering::Relaxed);
            return false;
        }
        // SAFETY: slot t is free (t - h < capacity) and only the writer writes.
        unsafe { (*q.slots[t & q.mask].get()).write(value) };
        q.tail.store(t.wrapping_add(1), Ordering::Release);
        true
    }

    /// Values pushed so far (including dropped ones).
    pub fn pushed(&self) -> u64 {
        self.shared.counts.pushed.load(Ordering::Relaxed)
    }
}

impl<T> Drop for QueueWriter<T> {
    fn drop(&mut self) {
        self.shared.writer_gone.store(true, Ordering::Release);
    }
}

impl<T: Send> QueueReader<T> {
    /// The oldest value not read yet. Wait-free.
    pub fn pop(&mut self) -> Option<T> {
        let q = &*self.shared;
        let h = q.head.load(Ordering::Relaxed);
        let t = q.tail.load(Ordering::Acquire);
        if h == t {
            return None;
        }
        // SAFETY: slot h is full (h != t) and only the reader reads it; the
        // head store below hands it back to the writer.
        let v = unsafe { (*q.slots[h & q.mask].get()).assume_init_read() };
        q.head.store(h.wrapping_add(1), Ordering::Release);
        Some(v)
    }

    /// Values waiting.
    pub fn len(&self) -> usize {
        let q = &*self.shared;
        q.tail
            .load(Ordering::Acquire)
            .wrapping_sub(q.head.load(Ordering::Relaxed))
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Wait until a value is waiting, looking at every tick of `poll`.
    /// Returns `false` once the writer is gone and nothing is left.
    pub async fn changed(&mut self, poll: &mut Interval) -> bool {
        loop {
            // Gone first: a value pushed before the drop is still seen.
            let gone = self.writer_gone();
            if !self.is_empty() {
                return true;
            }
            if gone {
                return false;
            }
            poll.tick().await;
        }
    }

    /// Whether the writer was dropped (values may still be waiting).
    pub fn writer_gone(&self) -> bool {
        self.shared.writer_gone.load(Ordering::Acquire)
    }

    /// The counters, to read after this reader has moved on.
    pub fn counts(&self) -> QueueCounts {
        QueueCounts(self.shared.counts.clone())
    }

    /// Values pushed so far, by the writer (including dropped ones).
    pub fn pushed(&self) -> u64 {
        self.shared.counts.pushed.load(Ordering::Relaxed)
    }

    /// Values the writer dropped because the queue was full.
    pub fn dropped(&self) -> u64 {
        self.shared.counts.dropped.load(Ordering::Relaxed)
    }

    /// Capacity [values].
    pub fn capacity(&self) -> usize {
        self.shared.mask + 1
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn queue_keeps_order_and_drops_the_newest_when_full() {
        let (mut w, mut r) = queue::<u32>(3);
        assert_eq!(r.capacity(), 4);
        assert_eq!(r.pop(), None);
        for k in 1..=6 {
            w.push(k);
        }
        assert_eq!((r.pushed(), r.dropped(), r.len()), (6, 2, 4));
        assert_eq!(r.pop(), Some(1));
        assert!(w.push(7));
        let rest: Vec<u32> = std::iter::from_fn(|| r.pop()).collect();
        assert_eq!(rest, vec![2, 3, 4, 7]);
    }

    #[test]
    fn queue_drops_what_is_left_exactly_once() {
        let token = Arc::new(());
        let (mut w, mut r) = queue::<Arc<()>>(8);
        for _ in 0..5 {
            w.push(token.clone());
        }
        drop(r.pop());
        assert_eq!(Arc::strong_count(&token), 5);
        drop(w);
        drop(r);
        assert_eq!(Arc::strong_count(&token), 1);
    }

    #[test]
    fn queue_crosses_threads_without_loss_or_reordering() {
        let (mut w, mut r) = queue::<[u64; 8]>(64);
        let n = 200_000u64;
        let writer = std::thread::spawn(move || {
            let mut k = 1;
            while k <= n {
                if w.push([k; 8]) {
                    k += 1;
                } else {
                    // Full: a real writer would lose it; here retry so the
                    // order check below sees every value.
                    std::hint::spin_loop();
                }
            }
        });
        let mut next = 1;
        while next <= n {
            if let Some(v) = r.pop() {
                assert!(v.iter().all(|&x| x == next), "got {v:?}, want {next}");
                next += 1;
            }
        }
        writer.join().unwrap();
        assert_eq!(r.pushed() - r.dropped(), n);
    }

    #[test]
    fn a_polling_queue_reader_sees_every_value_and_ends_with_the_writer() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let (mut w, mut r) = queue::<u64>(4096);
        let seen = rt.spawn(async move {
            let mut seen = Vec::new();
            let mut poll = tokio::time::interval(std::time::Duration::from_millis(1));
            while r.changed(&mut poll).await {
                while let Some(v) = r.pop() {
                    seen.push(v);
                }
            }
            seen
        });
        let writer = std::thread::spawn(move || {
            for k in 1..=1000u64 {
                assert!(w.push(k));
                if k % 100 == 0 {
                    std::thread::sleep(std::time::Duration::from_millis(1));
                }
            }
        });
        writer.join().unwrap();
        let seen = rt.block_on(seen).unwrap();
        assert_eq!(seen, (1..=1000).collect::<Vec<_>>());
    }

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
    fn a_polling_reader_sees_the_writes_and_ends_with_the_writer() {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .enable_all()
            .build()
            .unwrap();
        let (mut w, mut r) = latest::<u64>();
        let seen = rt.spawn(async move {
            let mut seen = Vec::new();
            let mut poll = tokio::time::interval(std::time::Duration::from_millis(1));
            while r.changed(&mut poll).await {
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
