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
use teleop_net::record::{Recorder, RECORD_QUEUE_ROWS};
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

#[derive(serde::Serialize)]
struct Row {
    t_s: f64,
    position_m: f64,
}

#[test]
fn a_record_row_push_does_not_allocate() {
    let path = std::env::temp_dir().join(format!("teleop-net-no-alloc-{}.csv", std::process::id()));
    let cfg = teleop_common::config::RecordConfig::default();
    let (recorder, mut sink) = Recorder::<Row>::create(&path, RECORD_QUEUE_ROWS, &cfg).unwrap();
    // 5 s of a 10 kHz loop's rows, 10 at a time per 1 ms: the writer keeps up.
    let mut pushed = 0u64;
    let mut allocations = 0;
    for k in 0..5000u64 {
        allocations += allocations_in(|| {
            for j in 0..10 {
                let t_s = (k * 10 + j) as f64 * 1e-4;
                pushed += u64::from(sink.push(Row {
                    t_s,
                    position_m: 1e-6,
                }));
            }
        });
        std::thread::sleep(std::time::Duration::from_micros(100));
    }
    let info = recorder.finish();
    std::fs::remove_file(&path).ok();
    assert_eq!(
        allocations, 0,
        "pushing {pushed} rows allocated {allocations} times"
    );
    assert_eq!(info.rows_written + info.rows_dropped, 50_000, "{info:?}");
    assert_eq!(info.rows_written, pushed);
}
