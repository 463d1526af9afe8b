//! The release queue of one direction ([`Lane`]) and the thread loop that
//! serves it.
//!
//! Producers (socket readers) stamp each item on arrival, ask the direction's
//! [`Impairer`] for its release instant (or a drop) and push it. The release
//! thread waits on a condition variable until `spin_s` before the earliest
//! release, then spins to the instant and sends. Measured on this machine
//! (2 vCPU VM, shared): with the default 50 us timer slack a 1-10 ms wait
//! wakes 85-110 us late at the median; with the slack at 1 ns, 35-50 us; a
//! spin of 200 us then lands within ~1 us unless the thread is preempted.
//! The spin calls `sched_yield` rather than the PAUSE instruction: on this VM
//! a PAUSE loop cost 10-20 us more end to end at the median (the hypervisor
//! treats long PAUSE loops as lock spinning), and yielding lets another
//! runnable thread use the core meanwhile. A tokio timer (1 ms wheel) could
//! not meet the 50 us budget at all.

use super::impair::{Decision, DirParams, Impairer};
use super::stats::DirCounters;
use std::cmp::Ordering as CmpOrdering;
use std::collections::BinaryHeap;
use std::ops::ControlFlow;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Condvar, Mutex, MutexGuard};
use std::time::{Duration, Instant};

struct Entry<T> {
    at: Instant,
    seq: u64,
    len: usize,
    item: T,
}

// Min-heap on (release instant, arrival sequence): equal instants keep order.
impl<T> PartialEq for Entry<T> {
    fn eq(&self, o: &Self) -> bool {
        self.at == o.at && self.seq == o.seq
    }
}
impl<T> Eq for Entry<T> {}
impl<T> PartialOrd for Entry<T> {
    fn partial_cmp(&self, o: &Self) -> Option<CmpOrdering> {
        Some(self.cmp(o))
    }
}
impl<T> Ord for Entry<T> {
    fn cmp(&self, o: &Self) -> CmpOrdering {
        (o.at, o.seq).cmp(&(self.at, self.seq))
    }
}

struct State<T> {
    heap: BinaryHeap<Entry<T>>,
    next_seq: u64,
    bytes: usize,
    impairer: Impairer,
    closed: bool,
    /// Someone (the release thread or a producer) is in the sink: nobody
    /// else may send, or order could break.
    sending: bool,
}

/// What [`Lane::admit`] did with an item.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Admitted {
    Queued,
    DroppedLoss,
    DroppedOverflow,
    /// The lane is closed (relay stopping or the connection broken).
    Closed,
}

/// Where released items go (a socket send). A `Break` ends the lane (TCP
/// end of stream).
pub type Sink<T> = Box<dyn Fn(T) -> ControlFlow<()> + Send + Sync>;

/// One direction's queue of held items, shared by its producers and its
/// release thread.
///
/// An item already due when it arrives (no delay) and finding the queue
/// empty and nobody sending is sent by the producer itself: that saves the
/// cross-thread wake-up (~10 us here) at zero delay.
pub struct Lane<T> {
    sink: Sink<T>,
    state: Mutex<State<T>>,
    /// Wakes the release thread: a new earliest item, or close.
    release_cv: Condvar,
    /// Wakes producers waiting for room.
    room_cv: Condvar,
    counters: Arc<DirCounters>,
    max_bytes: usize,
    spin: Duration,
}

impl<T> Lane<T> {
    pub fn new(
        impairer: Impairer,
        counters: Arc<DirCounters>,
        max_bytes: usize,
        spin_s: f64,
        sink: Sink<T>,
    ) -> Self {
        Lane {
            sink,
            state: Mutex::new(State {
                heap: BinaryHeap::new(),
                next_seq: 0,
                bytes: 0,
                impairer,
                closed: false,
                sending: false,
            }),
            release_cv: Condvar::new(),
            room_cv: Condvar::new(),
            counters,
            max_bytes,
            spin: Duration::from_secs_f64(spin_s),
        }
    }

    fn lock(&self) -> MutexGuard<'_, State<T>> {
        // A panicking holder cannot leave the queue inconsistent: every
        // mutation is a single push or pop.
        self.state.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// Queue `item` (`len` bytes) that arrived at `arrival`. `may_drop`:
    /// loss applies (UDP datagrams). `wait_for_room`: block while the lane is
    /// full (TCP back-pressure) instead of dropping (UDP).
    pub fn admit(
        &self,
        arrival: Instant,
        item: T,
        len: usize,
        params: DirParams,
        may_drop: bool,
        wait_for_room: bool,
    ) -> Admitted {
        let c = &self.counters;
        c.items.fetch_add(1, Ordering::Relaxed);
        c.bytes.fetch_add(len as u64, Ordering::Relaxed);
        let mut g = self.lock();
        if wait_for_room {
            while !g.closed && g.bytes > 0 && g.bytes + len > self.max_bytes {
                g = self.room_cv.wait(g).unwrap_or_else(|e| e.into_inner());
            }
        } else if g.bytes + len > self.max_bytes {
            c.dropped_overflow.fetch_add(1, Ordering::Relaxed);
            return Admitted::DroppedOverflow;
        }
        if g.closed {
            return Admitted::Closed;
        }
        let (at, order_held) = match g.impairer.decide(arrival, params, may_drop) {
            Decision::Drop => {
                c.dropped_loss.fetch_add(1, Ordering::Relaxed);
                return Admitted::DroppedLoss;
            }
            Decision::Release { at, order_held } => (at, order_held),
        };
        if at > arrival {
            c.delayed.fetch_add(1, Ordering::Relaxed);
        }
        if order_held {
            c.order_held.fetch_add(1, Ordering::Relaxed);
        }
        if g.heap.is_empty() && !g.sending && at <= Instant::now() {
            g.sending = true;
            drop(g);
            c.queued(1);
            self.send(at, item, len);
            return Admitted::Queued;
        }
        let seq = g.next_seq;
        g.next_seq += 1;
        g.bytes += len;
        g.heap.push(Entry { at, seq, len, item });
        let is_head = g.heap.peek().is_some_and(|e| e.seq == seq);
        c.queued(g.heap.len());
        drop(g);
        if is_head {
            self.release_cv.notify_one();
        }
        Admitted::Queued
    }

    /// Send one item (the caller set `sending`), count it, clear `sending`.
    /// Returns false when the sink ended the lane.
    fn send(&self, at: Instant, item: T, len: usize) -> bool {
        // The spin of the module doc: sched_yield, not PAUSE.
        while Instant::now() < at {
            std::thread::yield_now();
        }
        let released = Instant::now();
        let flow = (self.sink)(item);
        self.counters
            .released(len, released.saturating_duration_since(at).as_secs_f64());
        let mut g = self.lock();
        g.sending = false;
        if flow.is_break() {
            g.closed = true;
        }
        let wake = g.closed || !g.heap.is_empty();
        drop(g);
        if wake {
            self.release_cv.notify_all();
        }
        flow.is_continue()
    }

    /// Stop accepting and wake everyone; the release loop returns without
    /// sending what is left.
    pub fn close(&self) {
        self.lock().closed = true;
        self.release_cv.notify_all();
        self.room_cv.notify_all();
    }

    /// Serve the lane on the calling thread until it is closed or the sink
    /// breaks: each item goes to the sink at its release instant. Call
    /// [`lower_timer_slack`] on the thread first, or waits end ~50 us late.
    pub fn run(&self) {
        let mut g = self.lock();
        loop {
            if g.closed {
                break;
            }
            if g.sending {
                g = self.release_cv.wait(g).unwrap_or_else(|e| e.into_inner());
                continue;
            }
            let Some(at) = g.heap.peek().map(|e| e.at) else {
                g = self.release_cv.wait(g).unwrap_or_else(|e| e.into_inner());
                continue;
            };
            let now = Instant::now();
            if at > now + self.spin {
                g = self
                    .release_cv
                    .wait_timeout(g, at - now - self.spin)
                    .unwrap_or_else(|e| e.into_inner())
                    .0;
                continue;
            }
            let Some(e) = g.heap.pop() else { continue };
            g.bytes -= e.len;
            g.sending = true;
            drop(g);
            self.room_cv.notify_all();
            self.send(at, e.item, e.len);
            g = self.lock();
        }
        // Items never sent no longer count as queued.
        let left = g.heap.len() as u64;
        self.counters.queue_depth.fetch_sub(left, Ordering::Relaxed);
        g.heap.clear();
        g.bytes = 0;
        g.closed = true;
        drop(g);
        self.room_cv.notify_all();
    }
}

/// Timer slack of the calling thread to 1 ns, so timed waits end on time
/// (the default 50 us slack alone would use the whole budget).
pub(crate) fn lower_timer_slack() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl with PR_SET_TIMERSLACK only changes this thread's slack.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
    }
}

#[cfg(test)]
mod tests {
    use super::super::impair::Dir;
    use super::*;

    fn params(delay_s: f64) -> DirParams {
        DirParams {
            delay_s,
            jitter_s: 0.0,
            loss: 0.0,
        }
    }

    #[test]
    fn releases_in_release_order_not_push_order_when_reordering() {
        let counters = Arc::new(DirCounters::default());
        let t0 = Instant::now();
        let got = Arc::new(Mutex::new(Vec::new()));
        let g2 = got.clone();
        let lane = Arc::new(Lane::new(
            Impairer::new(0, Dir::C2s, false),
            counters.clone(),
            1 << 20,
            200e-6,
            Box::new(move |k: u32| {
                let mut got = g2.lock().unwrap();
                got.push((k, t0.elapsed().as_secs_f64()));
                if got.len() == 3 {
                    ControlFlow::Break(())
                } else {
                    ControlFlow::Continue(())
                }
            }),
        ));
        // Pushed in order 0, 1, 2 with holds 30, 10, 20 ms.
        for (k, d) in [(0u32, 0.03), (1, 0.01), (2, 0.02)] {
            lane.admit(t0, k, 4, params(d), false, false);
        }
        let l2 = lane.clone();
        std::thread::spawn(move || l2.run()).join().unwrap();
        let got = got.lock().unwrap().clone();
        assert_eq!(got.iter().map(|g| g.0).collect::<Vec<_>>(), vec![1, 2, 0]);
        for ((_, at), want) in got.iter().zip([0.01, 0.02, 0.03]) {
            assert!(*at >= want, "released at {at} before {want}");
        }
        let s = counters.snapshot();
        assert_eq!(
            (s.items, s.forwarded, s.delayed, s.queue_depth),
            (3, 3, 3, 0)
        );
        assert_eq!(s.max_queue_depth, 3);
    }

    #[test]
    fn a_full_lane_drops_or_reports_closed() {
        let counters = Arc::new(DirCounters::default());
        let lane: Lane<()> = Lane::new(
            Impairer::new(0, Dir::C2s, true),
            counters.clone(),
            65536,
            200e-6,
            Box::new(|_| ControlFlow::Continue(())),
        );
        let t0 = Instant::now();
        assert_eq!(
            lane.admit(t0, (), 60000, params(1.0), true, false),
            Admitted::Queued
        );
        assert_eq!(
            lane.admit(t0, (), 6000, params(1.0), true, false),
            Admitted::DroppedOverflow
        );
        lane.close();
        // A producer that would wait for room is released by close.
        assert_eq!(
            lane.admit(t0, (), 6000, params(1.0), false, true),
            Admitted::Closed
        );
        assert_eq!(counters.snapshot().dropped_overflow, 1);
    }

    #[test]
    fn due_items_are_sent_at_once_but_never_overtake_held_ones() {
        let counters = Arc::new(DirCounters::default());
        let got = Arc::new(Mutex::new(Vec::new()));
        let g2 = got.clone();
        let lane = Arc::new(Lane::new(
            Impairer::new(0, Dir::C2s, true),
            counters.clone(),
            1 << 20,
            200e-6,
            Box::new(move |k: u32| {
                g2.lock().unwrap().push(k);
                ControlFlow::Continue(())
            }),
        ));
        let l2 = lane.clone();
        let server = std::thread::spawn(move || l2.run());
        // No delay, empty queue: sent by the producer before admit returns.
        lane.admit(Instant::now(), 0, 1, params(0.0), false, false);
        assert_eq!(*got.lock().unwrap(), vec![0]);
        // Held 20 ms, then a zero-delay item: it must wait behind.
        lane.admit(Instant::now(), 1, 1, params(0.02), false, false);
        lane.admit(Instant::now(), 2, 1, params(0.0), false, false);
        assert_eq!(*got.lock().unwrap(), vec![0]);
        let t = Instant::now();
        while got.lock().unwrap().len() < 3 && t.elapsed() < Duration::from_secs(5) {
            std::thread::sleep(Duration::from_millis(1));
        }
        assert_eq!(*got.lock().unwrap(), vec![0, 1, 2]);
        assert_eq!(counters.snapshot().order_held, 1);
        lane.close();
        server.join().unwrap();
        assert_eq!(counters.snapshot().queue_depth, 0);
    }
}
