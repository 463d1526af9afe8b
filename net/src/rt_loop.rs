//! Periodic loop runner for a dedicated OS thread (the 10 kHz control loops).
//!
//! Deadlines are absolute (`t0 + k * period`), so timing errors do not
//! accumulate. Each wait sleeps until shortly before the deadline with an
//! absolute-deadline sleep (`clock_nanosleep(CLOCK_MONOTONIC,
//! TIMER_ABSTIME)`: no drift from computing a relative duration, and a
//! preemption between reading the clock and sleeping costs nothing) and
//! spins the rest, because an OS sleep alone wakes late by tens of
//! microseconds (timer slack is 50 us by default; the runner lowers it to
//! 1 ns). A tick whose work runs past the next deadline is an overrun;
//! deadlines already past are skipped rather than run in a burst, and
//! counted.
//!
//! Before the first tick the loop thread can also ask for SCHED_FIFO, pin
//! itself to a CPU, lock the process's memory (`mlockall`) and pre-fault
//! its stack; each request that is refused is logged once, clearly, and
//! reported in [`LoopReport::setup`]. See docs/PERFORMANCE.md for what each
//! buys on a 2-core VM.
//!
//! The clock is a trait so the scheduling logic is tested with a fake clock.

use crate::clock::MonotonicClock;
use crate::handoff::{latest, LatestReader, LatestWriter};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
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
        let wake_s = deadline_s - self.spin_margin_s;
        if wake_s > self.clock.now_s() {
            sleep_until_monotonic_ns(self.clock.monotonic_ns_at(wake_s));
        }
        while self.clock.now_s() < deadline_s {
            std::hint::spin_loop();
        }
    }
}

/// Sleep until CLOCK_MONOTONIC reaches `target_ns` (absolute deadline;
/// restarts after signals).
pub fn sleep_until_monotonic_ns(target_ns: i128) {
    #[cfg(target_os = "linux")]
    {
        let ts = libc::timespec {
            tv_sec: (target_ns / 1_000_000_000) as libc::time_t,
            tv_nsec: (target_ns % 1_000_000_000) as libc::c_long,
        };
        // SAFETY: valid timespec; a null remainder is allowed with TIMER_ABSTIME.
        while unsafe {
            libc::clock_nanosleep(
                libc::CLOCK_MONOTONIC,
                libc::TIMER_ABSTIME,
                &ts,
                std::ptr::null_mut(),
            )
        } == libc::EINTR
        {}
    }
    #[cfg(not(target_os = "linux"))]
    {
        let now = crate::clock::monotonic_ns();
        if target_ns > now {
            std::thread::sleep(std::time::Duration::from_nanos((target_ns - now) as u64));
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
    /// Pin the loop thread to this CPU (0-based); `None` = any CPU.
    pub cpu: Option<usize>,
    /// Lock the whole process's pages in RAM (`mlockall(MCL_CURRENT |
    /// MCL_FUTURE)`) so the loop never takes a page fault. Process-wide;
    /// only attempted when the memlock limit is unlimited (or as root):
    /// with a finite limit, later allocations of other threads would fail.
    pub lock_memory: bool,
}

impl LoopConfig {
    pub fn new(name: impl Into<String>, period_s: f64) -> Self {
        Self {
            name: name.into(),
            period_s,
            spin_margin_s: 50e-6,
            realtime_priority: None,
            summary_every_s: 0.5,
            cpu: None,
            lock_memory: false,
        }
    }

    pub fn with_cpu(mut self, cpu: usize) -> Self {
        self.cpu = Some(cpu);
        self
    }

    pub fn with_lock_memory(mut self, lock: bool) -> Self {
        self.lock_memory = lock;
        self
    }

    pub fn with_realtime_priority(mut self, priority: i32) -> Self {
        self.realtime_priority = Some(priority);
        self
    }

    /// `--rt-priority` as every binary reads it: 1-99 SCHED_FIFO at that
    /// priority; 0 or absent, normal scheduling.
    pub fn with_rt_priority_flag(self, rt_priority: Option<i32>) -> Self {
        match rt_priority {
            Some(p) if p > 0 => self.with_realtime_priority(p),
            _ => self,
        }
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
    /// The body panicked with this message ([`spawn_guarded_loop`]); the
    /// loop then ran the body's safe stop.
    pub panic: Option<String>,
    pub timing: LoopTimingSummary,
    /// Result of the real-time priority request, if one was made.
    pub realtime: Option<Result<(), String>>,
    /// Results of the CPU pinning and memory locking requests.
    pub setup: LoopSetup,
}

/// What the loop thread asked the OS for before its first tick, and what it
/// got (`None`: not asked).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LoopSetup {
    pub realtime: Option<Result<(), String>>,
    pub cpu: Option<Result<usize, String>>,
    pub lock_memory: Option<Result<(), String>>,
}

impl LoopSetup {
    /// Prepare the calling thread as `config` asks: timer slack 1 ns,
    /// memory locked and stack pre-faulted, CPU pinned, SCHED_FIFO. Logs one
    /// line per request (info when granted, warn when refused).
    pub fn apply(config: &LoopConfig) -> LoopSetup {
        let name = &config.name;
        lower_timer_slack();
        let lock_memory = config.lock_memory.then(|| {
            let r = try_lock_memory();
            match &r {
                Ok(()) => tracing::info!(thread = %name, "process memory locked (mlockall)"),
                Err(e) => tracing::warn!(
                    thread = %name,
                    "memory not locked ({e}); the loop may take page faults"
                ),
            }
            r
        });
        prefault_stack();
        let cpu = config.cpu.map(|c| {
            let r = try_pin_to_cpu(c).map(|()| c);
            match &r {
                Ok(c) => tracing::info!(thread = %name, cpu = c, "loop thread pinned"),
                Err(e) => tracing::warn!(thread = %name, "loop thread not pinned ({e})"),
            }
            r
        });
        let realtime = config.realtime_priority.map(|p| {
            let r = try_realtime_priority(p);
            match &r {
                Ok(()) => tracing::info!(thread = %name, priority = p, "loop runs SCHED_FIFO"),
                Err(e) => tracing::warn!(
                    thread = %name,
                    "no real-time priority ({e}); the loop runs SCHED_OTHER and may jitter more"
                ),
            }
            r
        });
        LoopSetup {
            realtime,
            cpu,
            lock_memory,
        }
    }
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
            Some(t) => t
                .join()
                .map_err(|e| format!("loop thread panicked: {}", panic_text(e.as_ref()))),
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
            let setup = LoopSetup::apply(&config);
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
                panic: None,
                timing: summary,
                realtime: setup.realtime.clone(),
                setup,
            }
        })?;
    Ok(LoopHandle {
        stop,
        thread: Some(thread),
        timing: summary_rx,
    })
}

/// A loop body that knows how to leave its device safe when it fails.
pub trait LoopBody: Send + 'static {
    /// One tick (as the closure of [`spawn_loop`]).
    fn tick(&mut self, tick: &Tick) -> Flow;
    /// After [`LoopBody::tick`] panicked: one period of bringing the
    /// device's output to its safe state, through the driver, without
    /// trusting the state the panic left (the controller's, say). Called
    /// every period until it returns [`Flow::Stop`], for at most
    /// [`SAFE_STOP_LIMIT_S`]; a stop request does not cut it short.
    fn safe_stop(&mut self, tick: &Tick) -> Flow;
}

/// The longest a safe stop runs after a panic [s].
pub const SAFE_STOP_LIMIT_S: f64 = 30.0;

/// The panic's message.
fn panic_text(e: &(dyn std::any::Any + Send)) -> String {
    e.downcast_ref::<&str>()
        .map(|s| s.to_string())
        .or_else(|| e.downcast_ref::<String>().cloned())
        .unwrap_or_else(|| "unknown panic".into())
}

/// A body whose panic runs its safe stop instead of ending the thread
/// with the output where the panic left it.
struct Guarded<B: LoopBody> {
    body: B,
    panic: Option<String>,
    /// The safe stop ended (done, timed out, or panicked itself).
    stopped: bool,
    safe_since_s: f64,
}

impl<B: LoopBody> Guarded<B> {
    fn tick(&mut self, t: &Tick) -> Flow {
        use std::panic::{catch_unwind, AssertUnwindSafe};
        if self.panic.is_none() {
            match catch_unwind(AssertUnwindSafe(|| self.body.tick(t))) {
                Ok(flow) => return flow,
                Err(e) => {
                    // The failure path: allocating and logging are fine here.
                    let what = panic_text(e.as_ref());
                    tracing::error!(
                        "the loop panicked ({what}); bringing the output to its safe state"
                    );
                    self.panic = Some(what);
                    self.safe_since_s = t.now_s;
                }
            }
        }
        if self.stopped {
            return Flow::Stop;
        }
        let flow = catch_unwind(AssertUnwindSafe(|| self.body.safe_stop(t))).unwrap_or_else(|e| {
            tracing::error!("the safe stop panicked too: {}", panic_text(e.as_ref()));
            Flow::Stop
        });
        if flow == Flow::Stop || t.now_s - self.safe_since_s > SAFE_STOP_LIMIT_S {
            self.stopped = true;
            return Flow::Stop;
        }
        Flow::Continue
    }
}

/// [`spawn_loop`] for a [`LoopBody`]: a panic in a tick is caught, logged
/// and reported ([`LoopReport::panic`]), and the body's safe stop runs
/// every period until it is done, before the thread ends.
pub fn spawn_guarded_loop<B: LoopBody>(
    config: LoopConfig,
    clock: MonotonicClock,
    body: B,
) -> std::io::Result<LoopHandle> {
    let stop = Arc::new(AtomicBool::new(false));
    let (mut summary_tx, summary_rx): (LatestWriter<LoopTimingSummary>, _) = latest();
    let thread_stop = stop.clone();
    let thread = std::thread::Builder::new()
        .name(config.name.clone())
        .spawn(move || {
            let setup = LoopSetup::apply(&config);
            let spin = SpinSleepClock {
                clock,
                spin_margin_s: config.spin_margin_s,
            };
            let mut timing = LoopTiming::new(config.period_s);
            let every = (config.summary_every_s / config.period_s).round().max(1.0) as u64;
            let mut guard = Guarded {
                body,
                panic: None,
                stopped: false,
                safe_since_s: 0.0,
            };
            let exit = run_loop(
                &spin,
                config.period_s,
                &thread_stop,
                &mut timing,
                every,
                |t| summary_tx.write(t.summary()),
                |t| guard.tick(t),
            );
            if guard.panic.is_some() && !guard.stopped {
                // A stop request came during the safe stop: finish it.
                let never = AtomicBool::new(false);
                run_loop(
                    &spin,
                    config.period_s,
                    &never,
                    &mut timing,
                    0,
                    |_| {},
                    |t| guard.tick(t),
                );
            }
            let summary = timing.summary();
            summary_tx.write(summary.clone());
            LoopReport {
                exit,
                panic: guard.panic,
                timing: summary,
                realtime: setup.realtime.clone(),
                setup,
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

/// Pin the calling thread to `cpu`.
pub fn try_pin_to_cpu(cpu: usize) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        // SAFETY: sysconf has no preconditions.
        let n = unsafe { libc::sysconf(libc::_SC_NPROCESSORS_ONLN) };
        if n > 0 && cpu >= n as usize {
            return Err(format!("CPU {cpu} does not exist (CPUs 0..{})", n - 1));
        }
        // SAFETY: a zeroed cpu_set_t is the empty set; CPU_SET stays in bounds
        // (cpu < CPU_SETSIZE is checked by the libc macro's caller below).
        unsafe {
            let mut set: libc::cpu_set_t = std::mem::zeroed();
            if cpu >= 8 * std::mem::size_of::<libc::cpu_set_t>() {
                return Err(format!("CPU {cpu} is beyond CPU_SETSIZE"));
            }
            libc::CPU_SET(cpu, &mut set);
            if libc::sched_setaffinity(0, std::mem::size_of::<libc::cpu_set_t>(), &set) == 0 {
                Ok(())
            } else {
                Err(format!(
                    "sched_setaffinity to CPU {cpu} refused: {}",
                    std::io::Error::last_os_error()
                ))
            }
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(format!("pinning to CPU {cpu}: only implemented on Linux"))
    }
}

/// Lock all current and future pages of the process in RAM, if the memlock
/// limit allows it without risking later allocation failures.
pub fn try_lock_memory() -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
        let mut lim = libc::rlimit {
            rlim_cur: 0,
            rlim_max: 0,
        };
        // SAFETY: valid pointer; geteuid has no preconditions.
        let (rc, root) = unsafe {
            (
                libc::getrlimit(libc::RLIMIT_MEMLOCK, &mut lim),
                libc::geteuid() == 0,
            )
        };
        if !root && (rc != 0 || lim.rlim_cur != libc::RLIM_INFINITY) {
            return Err(format!(
                "the memlock limit is {} KiB, not unlimited (`ulimit -l`); locking all future \
                 pages could make allocations fail",
                lim.rlim_cur / 1024
            ));
        }
        // SAFETY: plain syscall.
        if unsafe { libc::mlockall(libc::MCL_CURRENT | libc::MCL_FUTURE) } == 0 {
            Ok(())
        } else {
            Err(format!(
                "mlockall refused: {}",
                std::io::Error::last_os_error()
            ))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err("mlockall: only implemented on Linux".into())
    }
}

/// Touch the next 256 KiB of the calling thread's stack so that the loop
/// does not fault stack pages in during its first deep calls.
fn prefault_stack() {
    let mut buf = [0u8; 256 * 1024];
    // black_box keeps the writes.
    std::hint::black_box(&mut buf);
    for i in (0..buf.len()).step_by(4096) {
        // SAFETY: in bounds; volatile so the touch is not optimised away.
        unsafe { std::ptr::write_volatile(&mut buf[i], 1) };
    }
    std::hint::black_box(&buf);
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
    use std::time::Duration;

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
    fn a_cpu_that_does_not_exist_is_refused_by_name() {
        let e = try_pin_to_cpu(100_000).unwrap_err();
        assert!(e.contains("100000"), "{e}");
        // And the setup reports it instead of failing the loop.
        let cfg = LoopConfig::new("x", 1e-3).with_cpu(100_000);
        let setup = std::thread::spawn(move || LoopSetup::apply(&cfg))
            .join()
            .unwrap();
        assert!(setup.cpu.unwrap().is_err());
        assert!(setup.realtime.is_none() && setup.lock_memory.is_none());
    }

    #[test]
    fn out_of_range_priority_is_an_error() {
        let e = try_realtime_priority(0).unwrap_err();
        assert!(e.contains("1..=99"), "{e}");
    }
}
