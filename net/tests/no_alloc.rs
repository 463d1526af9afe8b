//! The loop runner (`run_loop` with its timing statistics and periodic
//! summaries) and the handoffs (triple buffer, SPSC queue) allocate nothing
//! per tick: a counting global allocator sees no allocation on the loop's
//! thread over 50 000 ticks after a warm-up run.
//!
//!   cargo test -p teleop-net --release --test no_alloc

use std::cell::Cell;
use std::sync::atomic::AtomicBool;
use teleop_common::protocol::link::{LoopTiming, LoopTimingSummary};
use teleop_net::alloc_count::{allocations_in, CountingAllocator};
use teleop_net::handoff::{latest, queue};
use teleop_net::rt_loop::{run_loop, Flow, LoopClock};

#[global_allocator]
static GLOBAL: CountingAllocator = CountingAllocator;

#[test]
fn the_counter_sees_allocations() {
    // The test must be able to fail: a Vec on this thread is counted.
    let n = allocations_in(|| {
        let v: Vec<u64> = (0..100).collect();
        std::hint::black_box(v);
    });
    assert!(n >= 1, "allocation not counted");
}

/// A clock that advances 100 us per sleep: the runner's logic without waiting.
struct StepClock(Cell<f64>);

impl LoopClock for StepClock {
    fn now_s(&self) -> f64 {
        self.0.get()
    }
    fn sleep_until(&self, deadline_s: f64) {
        if self.0.get() < deadline_s {
            self.0.set(deadline_s + 1e-6);
        }
    }
}

#[test]
fn the_runner_and_the_handoffs_do_not_allocate_per_tick() {
    let clock = StepClock(Cell::new(0.0));
    let stop = AtomicBool::new(false);
    let mut timing = LoopTiming::new(1e-4);
    let (mut summary_tx, mut summary_rx) = latest::<LoopTimingSummary>();
    let (mut state_tx, mut state_rx) = latest::<[f64; 12]>();
    let (mut q_tx, mut q_rx) = queue::<[f64; 12]>(256);
    let mut counted = 0;
    let mut ticks = 0u64;
    // Warm-up round, then the measured one: same code, same objects.
    for round in 0..2 {
        let n = allocations_in(|| {
            run_loop(
                &clock,
                1e-4,
                &stop,
                &mut timing,
                1000,
                |t| summary_tx.write(t.summary()),
                |t| {
                    ticks += 1;
                    let v = [t.now_s; 12];
                    state_tx.write(v);
                    q_tx.push(v);
                    // The async side's reads, here on the same thread.
                    let _ = state_rx.take_new();
                    let _ = q_rx.pop();
                    if ticks.is_multiple_of(1000) {
                        let _ = summary_rx.latest();
                    }
                    if t.index == 49_999 {
                        Flow::Stop
                    } else {
                        Flow::Continue
                    }
                },
            );
        });
        if round == 1 {
            counted = n;
        }
    }
    assert_eq!(ticks, 100_000);
    assert!(summary_rx.latest().is_some_and(|s| s.ticks >= 50_000));
    assert_eq!(
        counted, 0,
        "run_loop + handoffs allocated {counted} times in 50000 ticks"
    );
}
