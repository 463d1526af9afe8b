//! Periodic loop runner for a dedicated OS thread (the 10 kHz control loops).
//!
//! Deadlines are absolute (`t0 + k * period`), so timing errors do not
//! accumulate. Each wait sleeps until shortly before the deadline and spins
//! the rest, because an OS sleep alone overshoots by tens of microseconds
//! (timer slack is 50 us by default; the runner lowers it to 1 ns). A tick
//! whose work runs past the next deadline is an overrun; deadlines already
//! past are skipped rather than run in a burst, and counted.
//!
//! The clock is a trait so the scheduling logic is tested with a fake clock.

use crate::clock::MonotonicClock;
use crate::handoff::{latest, LatestReader, LatestWriter};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;
use teleop_common::protocol::link::{LoopTiming, LoopTimingSummary};

/// Time source and waiting strategy of a loop.
pub trait LoopClock {
    fn now_s(&self) -> f64;
    /// Return at or after `deadline_s` (as soon after as practical).
    fn sleep_until(&self, deadline_s: f64);
}

/// The real clock: OS sleep until `spin_margin_s` before the deadline, then
/// spin. A larger margin costs CPU (the spin) and buys accuracy.
#[derive(Debug, Clone, Copy)]
pub struct SpinSleepClock {
    pub clock: MonotonicClock,
    pub spin_margin_s: f64,
}

impl LoopClock for SpinSleepClock {
    fn now_s(&self) -> f64 {
        self.clock.now_s()
    }

    fn sleep_until(&self, deadline_s: f64) {
        let ahead = deadline_s - self.clock.now_s() - self.spin_margin_s;
        if ahead > 0.0 {
            std::thread::sleep(Duration::from_secs_f64(ahead));
        }
        while self.clock.now_s() < deadline_s {
            std::hint::spin_loop();
        }
    }
}

/// What the loop body gets each tick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Tick {
    /// 0, 1, 2, ... (skipped deadlines are not numbered).
    pub index: u64,
    /// When this tick was due [s, loop clock].
    pub deadline_s: f64,
    /// When it actually started [s, loop clock].
    pub now_s: f64,
    /// Nominal period [s]: the controllers' sample time.
    pub period_s: f64,
    /// Measured time since the previous tick started [s] (nominal on the first).
    pub dt_s: f64,
}

/// Whether the loop goes on after a tick.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    Continue,
    Stop,
}

/// Why [`run_loop`] returned.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LoopExit {
    /// The stop flag was set.
    StopFlag,
    /// The body returned [`Flow::Stop`].
    Body,
}

/// Run `body` every `period_s` until `stop` is set or the body says stop.
/// The first tick is due immediately. Timing goes into `timing`; every
/// `on_summary_every` ticks (0 = never) `on_summary` gets a snapshot.
pub fn run_loop<C: LoopClock>(
    clock: &C,
    period_s: f64,
    stop: &AtomicBool,
    timing: &mut LoopTiming,
    on_summary_every: u64,
    mut on_summary: impl FnMut(&LoopTiming),
    mut body: impl FnMut(&Tick) -> Flow,
) -> LoopExit {
    let t0 = clock.now_s();
    let mut k: u64 = 0; // deadline number: due at t0 + k * period
    let mut index: u64 = 0;
    let mut prev_start: Option<f64> = None;
    let mut until_summary = on_summary_every;
    loop {
        if stop.load(Ordering::Relaxed) {
            return LoopExit::StopFlag;
        }
        let deadline = t0 + k as f64 * period_s;
        clock.sleep_until(deadline);
        let start = clock.now_s();
        let tick = Tick {
            index,
            deadline_s: deadline,
            now_s: start,
            period_s,
            dt_s: prev_start.map_or(period_s, |p| start - p),
        };
        let flow = body(&tick);
        let end = clock.now_s();
        timing.record_tick(deadline, start, end);
        prev_start = Some(start);
        index += 1;
        k += 1;
        let next = t0 + k as f64 * period_s;
        if end > next {
            // Deadlines at or before `end`, after `next`, cannot be met any more.
            let missed = ((end - next) / period_s).floor() as u64;
            timing.record_overrun(missed);
            k += missed;
        }
        if on_summary_every > 0 {
            until_summary -= 1;
            if until_summary == 0 {
                on_summary(timing);
                until_summary = on_summary_every;
            }
        }
        if flow == Flow::Stop {
            return LoopExit::Body;
        }
    }
}

/// How to run a loop thread.
#[derive(Debug, Clone)]
pub struct LoopConfig {
    /// Thread name (shows in `top -H`, panics and logs).
    pub name: String,
    pub period_s: f64,
    /// Spin this long before each deadline [s]; 0 = sleep only.
    pub spin_margin_s: f64,
    /// SCHED_FIFO priority 1..=99 to ask for; `None` = stay SCHED_OTHER.
    /// Off by default: a spinning FIFO thread can starve the network threads
    /// on a machine with few cores.
    pub realtime_priority: Option<i32>,
    /// Publish a timing summary every this many seconds of loop time.
    pub summary_every_s: f64,
}

impl LoopConfig {
    pub fn new(name: impl Into<String>, period_s: f64) -> Self {
        Self {
            name: name.into(),
            period_s,
            spin_margin_s: 50e-6,
            realtime_priority: None,
            summary_every_s: 0.5,
        }
    }

    pub fn with_realtime_priority(mut self, priority: i32) -> Self {
        self.realtime_priority = Some(priority);
        self
    }

    pub fn with_spin_margin_s(mut self, spin_margin_s: f64) -> Self {
        self.spin_margin_s = spin_margin_s;
        self
    }
}

/// A running loop thread.
pub struct LoopHandle {
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<LoopReport>>,
    /// Timing snapshots, every `summary_every_s` (for status messages).
    pub timing: LatestReader<LoopTimingSummary>,
}

/// What a loop thread returns when it ends.
#[derive(Debug, Clone)]
pub struct LoopReport {
    pub exit: LoopExit,
    pub timing: LoopTimingSummary,
    /// Result of the real-time priority request, if one was made.
    pub realtime: Option<Result<(), String>>,
}

impl LoopHandle {
    /// Ask the loop to stop after its current tick.
    pub fn request_stop(&self) {
        self.stop.store(true, Ordering::Relaxed);
    }

    pub fn stop_flag(&self) -> Arc<AtomicBool> {
        self.stop.clone()
    }

    pub fn is_finished(&self) -> bool {
        self.thread.as_ref().is_none_or(|t| t.is_finished())
    }

    /// Stop and wait for the thread; `Err` if the body panicked.
    pub fn stop_and_join(mut self) -> Result<LoopReport, String> {
        self.request_stop();
        self.join_inner()
    }

    /// Wait for the loop to end by itself (body returned `Flow::Stop`).
    pub fn join(mut self) -> Result<LoopReport, String> {
        self.join_inner()
    }

    fn join_inner(&mut self) -> Result<LoopReport, String> {
        match self.thread.take() {
            Some(t) => t.join().map_err(|e| {
                let what = e
                    .downcast_ref::<&str>()
                    .map(|s| s.to_string())
                    .or_else(|| e.downcast_ref::<String>().cloned())
                    .unwrap_or_else(|| "unknown panic".into());
                format!("loop thread panicked: {what}")
            }),
            None => Err("loop thread already joined".into()),
        }
    }
}

impl Drop for LoopHandle {
    fn drop(&mut self) {
        self.request_stop();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}

/// Start `body` on a new OS thread, on the real clock. `clock` is the time
/// base the body and the zenoh callbacks share.
pub fn spawn_loop<F>(
    config: LoopConfig,
    clock: MonotonicClock,
    body: F,
) -> std::io::Result<LoopHandle>
where
    F: FnMut(&Tick) -> Flow + Send + 'static,
{
    let stop = Arc::new(AtomicBool::new(false));
    let (mut summary_tx, summary_rx): (LatestWriter<LoopTimingSummary>, _) = latest();
    let thread_stop = stop.clone();
    let thread = std::thread::Builder::new()
        .name(config.name.clone())
        .spawn(move || {
            lower_timer_slack();
            let realtime = config.realtime_priority.map(|p| {
                let r = try_realtime_priority(p);
                match &r {
                    Ok(()) => {
                        tracing::info!(thread = %config.name, priority = p, "loop runs SCHED_FIFO")
                    }
                    Err(e) => tracing::warn!(
                        thread = %config.name,
                        "no real-time priority ({e}); the loop runs SCHED_OTHER and may jitter more"
                    ),
                }
                r
            });
            let spin = SpinSleepClock {
                clock,
                spin_margin_s: config.spin_margin_s,
            };
            let mut timing = LoopTiming::new(config.period_s);
            let every = (config.summary_every_s / config.period_s).round().max(1.0) as u64;
            let exit = run_loop(
                &spin,
                config.period_s,
                &thread_stop,
                &mut timing,
                every,
                |t| summary_tx.write(t.summary()),
                body,
            );
            let summary = timing.summary();
            summary_tx.write(summary.clone());
            LoopReport {
                exit,
                timing: summary,
                realtime,
            }
        })?;
    Ok(LoopHandle {
        stop,
        thread: Some(thread),
        timing: summary_rx,
    })
}

/// Ask for SCHED_FIFO at `priority` for the calling thread.
pub fn try_realtime_priority(priority: i32) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        if !(1..=99).contains(&priority) {
            return Err(format!("SCHED_FIFO priority {priority} is outside 1..=99"));
        }
        let param = libc::sched_param {
            sched_priority: priority,
        };
        // SAFETY: plain syscall on the current thread with a valid parameter.
        let rc =
            unsafe { libc::pthread_setschedparam(libc::pthread_self(), libc::SCHED_FIFO, &param) };
        if rc == 0 {
            Ok(())
        } else {
            Err(format!(
                "SCHED_FIFO {priority} refused: {} (needs CAP_SYS_NICE or an rtprio limit, see `ulimit -r`)",
                std::io::Error::from_raw_os_error(rc)
            ))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(format!("SCHED_FIFO {priority}: only implemented on Linux"))
    }
}

/// Timer slack of the calling thread to 1 ns, so sleeps end on time.
fn lower_timer_slack() {
    #[cfg(target_os = "linux")]
    // SAFETY: prctl with PR_SET_TIMERSLACK only changes this thread's slack.
    unsafe {
        libc::prctl(libc::PR_SET_TIMERSLACK, 1 as libc::c_ulong, 0, 0, 0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::cell::Cell;

    /// Time moves only when the loop sleeps or the body works.
    struct FakeClock {
        t: Cell<f64>,
        /// Added to every wake-up: the OS being late.
        wake_late_s: f64,
    }

    impl LoopClock for FakeClock {
        fn now_s(&self) -> f64 {
            self.t.get()
        }
        fn sleep_until(&self, deadline_s: f64) {
            if self.t.get() < deadline_s {
                self.t.set(deadline_s + self.wake_late_s);
            }
        }
    }

    #[test]
    fn ticks_follow_absolute_deadlines_without_drift() {
        let clock = FakeClock {
            t: Cell::new(10.0),
            wake_late_s: 3e-6,
        };
        let stop = AtomicBool::new(false);
        let mut timing = LoopTiming::new(1e-4);
        let mut deadlines = Vec::new();
        let exit = run_loop(
            &clock,
            1e-4,
            &stop,
            &mut timing,
            0,
            |_| {},
            |t| {
                deadlines.push(t.deadline_s);
                clock.t.set(clock.t.get() + 20e-6); // work
                if t.index == 9_999 {
                    Flow::Stop
                } else {
                    Flow::Continue
                }
            },
        );
        assert_eq!(exit, LoopExit::Body);
        assert_eq!(deadlines.len(), 10_000);
        // Deadline k is exactly t0 + k period: lateness does not accumulate.
        assert!((deadlines[9_999] - (10.0 + 9_999.0 * 1e-4)).abs() < 1e-9);
        let s = timing.summary();
        assert_eq!((s.ticks, s.overruns, s.missed_ticks), (10_000, 0, 0));
        assert!((s.lateness_max_s.unwrap() - 3e-6).abs() < 1e-9);
        assert!((s.period_p50_s.unwrap() / 1e-4 - 1.0).abs() < 0.012);
    }

    #[test]
    fn overruns_skip_missed_deadlines_and_are_counted() {
        let clock = FakeClock {
            t: Cell::new(0.0),
            wake_late_s: 0.0,
        };
        let stop = AtomicBool::new(false);
        let mut timing = LoopTiming::new(1e-3);
        let mut starts = Vec::new();
        run_loop(
            &clock,
            1e-3,
            &stop,
            &mut timing,
            0,
            |_| {},
            |t| {
                starts.push((t.deadline_s, t.now_s, t.dt_s));
                // Tick 3 works 2.5 periods: deadline 4 is lost, 5 starts late.
                let work = if t.index == 3 { 2.5e-3 } else { 0.1e-3 };
                clock.t.set(clock.t.get() + work);
                if t.index == 6 {
                    Flow::Stop
                } else {
                    Flow::Continue
                }
            },
        );
        let s = timing.summary();
        assert_eq!((s.overruns, s.missed_ticks), (1, 1));
        let deadlines: Vec<f64> = starts.iter().map(|s| (s.0 * 1e3).round()).collect();
        assert_eq!(deadlines, vec![0.0, 1.0, 2.0, 3.0, 5.0, 6.0, 7.0]);
        // Deadline 5 ran late, at 5.5 ms, right after the long tick.
        assert!((starts[4].1 - 5.5e-3).abs() < 1e-12);
        assert!((starts[4].2 - 2.5e-3).abs() < 1e-12);
    }

    #[test]
    fn stop_flag_ends_the_loop_and_summaries_are_delivered() {
        let clock = FakeClock {
            t: Cell::new(0.0),
            wake_late_s: 0.0,
        };
        let stop = AtomicBool::new(false);
        let mut timing = LoopTiming::new(1e-3);
        let mut summaries = 0;
        let exit = run_loop(
            &clock,
            1e-3,
            &stop,
            &mut timing,
            100,
            |_| summaries += 1,
            |t| {
                if t.index == 499 {
                    stop.store(true, Ordering::Relaxed);
                }
                Flow::Continue
            },
        );
        assert_eq!(exit, LoopExit::StopFlag);
        assert_eq!(timing.ticks, 500);
        assert_eq!(summaries, 5);
    }

    #[test]
    fn real_thread_runs_and_stops() {
        let clock = MonotonicClock::new();
        let count = Arc::new(std::sync::atomic::AtomicU64::new(0));
        let c = count.clone();
        let mut cfg = LoopConfig::new("test-loop", 1e-3).with_spin_margin_s(0.0);
        cfg.summary_every_s = 0.01;
        let mut handle = spawn_loop(cfg, clock, move |_| {
            c.fetch_add(1, Ordering::Relaxed);
            Flow::Continue
        })
        .unwrap();
        while count.load(Ordering::Relaxed) < 50 {
            std::thread::sleep(Duration::from_millis(5));
        }
        assert!(handle.timing.latest().is_some_and(|s| s.ticks > 0));
        let report = handle.stop_and_join().unwrap();
        assert_eq!(report.exit, LoopExit::StopFlag);
        assert!(report.timing.ticks >= 50);
        assert!(report.realtime.is_none());
    }

    #[test]
    fn out_of_range_priority_is_an_error() {
        let e = try_realtime_priority(0).unwrap_err();
        assert!(e.contains("1..=99"), "{e}");
    }
}
