//! Period jitter of the 10 kHz loop runner (net/src/rt_loop.rs) on this
//! machine, for the waiting strategies and thread settings it offers.
//!
//! Each configuration runs `run_loop` on its own thread, set up by
//! `LoopSetup::apply` exactly as `spawn_loop` does, with a body that only
//! records its start time (plus `--work-us` of busy work). Reported: the
//! period (start-to-start) quantiles, jitter = |period - nominal| at p99.9,
//! lateness (start - deadline) p99.9, overruns, and the loop thread's CPU
//! use (what the spin costs).
//!
//!   cargo bench -p teleop-net --bench loop_jitter -- [--duration 10] [--rate-hz 10000]
//!       [--spin-us 10] [--prio 50] [--cpu 1] [--mlock] [--sleep abs|rel] [--work-us 0]
//!   cargo bench -p teleop-net --bench loop_jitter -- --sweep [--duration 10]
//!   cargo bench -p teleop-net --bench loop_jitter -- --test    (smoke: 0.2 s)
//!
//!   cargo bench -p teleop-net --bench loop_jitter -- --hwlat [--prio 50] [--cpu 1] [--duration 10]
//!
//! `--hwlat` measures the floor under any loop: a thread that only reads the
//! clock in a tight loop (in 0.5 s bursts with 0.1 s pauses, so SCHED_FIFO
//! stays below the kernel's RT throttling) and counts the gaps between
//! consecutive reads; a gap is time the thread did not run (an interrupt,
//! another task, or the host not running this vCPU).
//!
//! `--sleep rel` is the runner's former wait (a relative `thread::sleep`
//! then the spin), kept here for comparison.

#[path = "support/mod.rs"]
mod support;

use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::Duration;
use support::{flag, has, quantile};
use teleop_common::protocol::link::LoopTiming;
use teleop_net::rt_loop::{run_loop, Flow, LoopClock, LoopConfig, LoopSetup, SpinSleepClock};
use teleop_net::MonotonicClock;

/// The former waiting strategy: relative sleep, then spin.
struct RelativeSleepClock {
    clock: MonotonicClock,
    spin_margin_s: f64,
}

impl LoopClock for RelativeSleepClock {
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

#[derive(Debug, Clone)]
struct Case {
    spin_us: f64,
    prio: Option<i32>,
    cpu: Option<usize>,
    mlock: bool,
    relative: bool,
}

impl Case {
    fn label(&self) -> String {
        format!(
            "{} spin {:>3}us {:<7} {:<5} {}",
            if self.relative { "rel" } else { "abs" },
            self.spin_us,
            self.prio.map_or("OTHER".into(), |p| format!("FIFO{p}")),
            self.cpu.map_or("any".into(), |c| format!("cpu{c}")),
            if self.mlock { "mlock" } else { "-" }
        )
    }
}

struct Outcome {
    periods_s: Vec<f64>,
    lateness_s: Vec<f64>,
    overruns: u64,
    missed: u64,
    cpu_frac: f64,
    setup: LoopSetup,
}

fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: valid pointer.
    unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

fn run_case(case: &Case, rate_hz: f64, duration_s: f64, work_us: f64) -> Outcome {
    let period = 1.0 / rate_hz;
    let n = (duration_s * rate_hz).round().max(2.0) as usize;
    let mut cfg = LoopConfig::new("jitter-loop", period).with_spin_margin_s(case.spin_us * 1e-6);
    cfg.realtime_priority = case.prio;
    cfg.cpu = case.cpu;
    cfg.lock_memory = case.mlock;
    let relative = case.relative;
    let data = Arc::new(Mutex::new((
        Vec::<f64>::with_capacity(n),
        Vec::<f64>::with_capacity(n),
    )));
    let d = data.clone();
    let handle = std::thread::Builder::new()
        .name("jitter-loop".into())
        .spawn(move || {
            let setup = LoopSetup::apply(&cfg);
            let clock = MonotonicClock::new();
            let stop = AtomicBool::new(false);
            let mut timing = LoopTiming::new(period);
            let cpu0 = thread_cpu_s();
            let wall0 = clock.now_s();
            let mut body = |t: &teleop_net::rt_loop::Tick| {
                let mut g = d.lock().unwrap();
                g.0.push(t.now_s);
                g.1.push(t.now_s - t.deadline_s);
                let full = g.0.len() >= n;
                drop(g);
                if work_us > 0.0 {
                    let until = t.now_s + work_us * 1e-6;
                    while clock.now_s() < until {
                        std::hint::spin_loop();
                    }
                }
                if full {
                    Flow::Stop
                } else {
                    Flow::Continue
                }
            };
            if relative {
                let c = RelativeSleepClock {
                    clock,
                    spin_margin_s: cfg.spin_margin_s,
                };
                run_loop(&c, period, &stop, &mut timing, 0, |_| {}, &mut body);
            } else {
                let c = SpinSleepClock {
                    clock,
                    spin_margin_s: cfg.spin_margin_s,
                };
                run_loop(&c, period, &stop, &mut timing, 0, |_| {}, &mut body);
            }
            let cpu_frac = (thread_cpu_s() - cpu0) / (clock.now_s() - wall0).max(1e-9);
            (setup, timing.summary(), cpu_frac)
        })
        .expect("loop thread");
    let (setup, summary, cpu_frac) = handle.join().expect("loop thread panicked");
    let (starts, late) = std::mem::take(&mut *data.lock().unwrap());
    let mut periods_s: Vec<f64> = starts.windows(2).map(|w| w[1] - w[0]).collect();
    periods_s.sort_by(|a, b| a.total_cmp(b));
    let mut lateness_s = late;
    lateness_s.sort_by(|a, b| a.total_cmp(b));
    Outcome {
        periods_s,
        lateness_s,
        overruns: summary.overruns,
        missed: summary.missed_ticks,
        cpu_frac,
        setup,
    }
}

fn report(case: &Case, o: &Outcome, period_s: f64) {
    let p = |q| quantile(&o.periods_s, q) * 1e6;
    let mut jitter: Vec<f64> = o.periods_s.iter().map(|x| (x - period_s).abs()).collect();
    jitter.sort_by(|a, b| a.total_cmp(b));
    let refused = [
        o.setup
            .realtime
            .as_ref()
            .and_then(|r| r.as_ref().err().cloned()),
        o.setup.cpu.as_ref().and_then(|r| r.as_ref().err().cloned()),
        o.setup
            .lock_memory
            .as_ref()
            .and_then(|r| r.as_ref().err().cloned()),
    ]
    .into_iter()
    .flatten()
    .collect::<Vec<_>>();
    println!(
        "{:<34} {:>7} {:>7.1} {:>7.1} {:>7.1} {:>8.1} {:>8.1} {:>8.1} {:>6} {:>6} {:>5.0}%{}",
        case.label(),
        o.periods_s.len(),
        p(0.5),
        p(0.99),
        p(0.999),
        o.periods_s.last().map_or(f64::NAN, |x| x * 1e6),
        quantile(&jitter, 0.999) * 1e6,
        quantile(&o.lateness_s, 0.999) * 1e6,
        o.overruns,
        o.missed,
        o.cpu_frac * 100.0,
        if refused.is_empty() {
            String::new()
        } else {
            format!("  REFUSED: {}", refused.join("; "))
        }
    );
}

fn header() {
    println!(
        "{:<34} {:>7} {:>7} {:>7} {:>7} {:>8} {:>8} {:>8} {:>6} {:>6} {:>6}",
        "case (sleep, spin, sched, cpu, mlock)",
        "periods",
        "p50_us",
        "p99_us",
        "p999_us",
        "max_us",
        "jit999",
        "late999",
        "overr",
        "missed",
        "cpu"
    );
}

/// Gaps between consecutive clock reads of a spinning thread.
fn hwlat(duration_s: f64, prio: Option<i32>, cpu: Option<usize>) {
    let mut cfg = LoopConfig::new("hwlat", 1e-4);
    cfg.realtime_priority = prio;
    cfg.cpu = cpu;
    let t = std::thread::spawn(move || {
        let setup = LoopSetup::apply(&cfg);
        let clock = MonotonicClock::new();
        let limits_us = [2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 1000.0];
        let mut counts = [0u64; 7];
        let (mut max_gap, mut lost, mut spun) = (0.0f64, 0.0f64, 0.0f64);
        let end = clock.now_s() + duration_s;
        while clock.now_s() < end {
            let burst_end = (clock.now_s() + 0.5).min(end);
            let mut prev = clock.now_s();
            let start = prev;
            while prev < burst_end {
                let now = clock.now_s();
                let gap = now - prev;
                if gap > 2e-6 {
                    lost += gap;
                    max_gap = max_gap.max(gap);
                    for (c, l) in counts.iter_mut().zip(limits_us) {
                        if gap * 1e6 > l {
                            *c += 1;
                        }
                    }
                }
                prev = now;
            }
            spun += prev - start;
            std::thread::sleep(Duration::from_millis(100));
        }
        (setup, limits_us, counts, max_gap, lost, spun)
    });
    let (setup, limits, counts, max_gap, lost, spun) = t.join().unwrap();
    println!(
        "hwlat: {:.1} s spinning ({}, {}): time not running {:.3}%, largest gap {:.1} us",
        spun,
        match &setup.realtime {
            Some(Ok(())) => format!("SCHED_FIFO {}", prio.unwrap_or(0)),
            Some(Err(e)) => format!("SCHED_OTHER, FIFO refused: {e}"),
            None => "SCHED_OTHER".into(),
        },
        match &setup.cpu {
            Some(Ok(c)) => format!("cpu{c}"),
            Some(Err(e)) => format!("not pinned: {e}"),
            None => "any cpu".into(),
        },
        100.0 * lost / spun.max(1e-9),
        max_gap * 1e6
    );
    for (l, c) in limits.iter().zip(counts) {
        println!(
            "  gaps > {l:>6} us: {c:>8}  ({:.1} per second)",
            c as f64 / spun.max(1e-9)
        );
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let smoke = has(&args, "--test");
    let duration: f64 = flag(&args, "--duration", if smoke { 0.2 } else { 10.0 });
    let rate_hz: f64 = flag(&args, "--rate-hz", 10_000.0);
    let work_us: f64 = flag(&args, "--work-us", 0.0);
    let prio: i32 = flag(&args, "--prio", 0);
    let cpu: i64 = flag(&args, "--cpu", -1);
    let single = Case {
        spin_us: flag(&args, "--spin-us", 10.0),
        prio: (prio > 0).then_some(prio),
        cpu: (cpu >= 0).then_some(cpu as usize),
        mlock: has(&args, "--mlock"),
        relative: flag::<String>(&args, "--sleep", "abs".into()) == "rel",
    };
    if has(&args, "--hwlat") {
        hwlat(duration, single.prio, single.cpu);
        return;
    }
    let cases: Vec<Case> = if has(&args, "--sweep") {
        let mut v = Vec::new();
        for (relative, spin_us, prio, cpu, mlock) in [
            (true, 10.0, Some(50), None, false),
            (false, 10.0, Some(50), None, false),
            (false, 10.0, None, None, false),
            (false, 30.0, Some(50), None, false),
            (false, 50.0, Some(50), None, false),
            (false, 10.0, Some(50), Some(1), true),
            (false, 30.0, Some(50), Some(1), true),
            (false, 50.0, Some(50), Some(1), true),
        ] {
            v.push(Case {
                spin_us,
                prio,
                cpu,
                mlock,
                relative,
            });
        }
        v
    } else {
        vec![single]
    };
    println!(
        "loop_jitter: {rate_hz} Hz, {duration} s per case, work {work_us} us per tick, {} CPUs",
        std::thread::available_parallelism().map_or(0, |n| n.get())
    );
    header();
    for case in &cases {
        let o = run_case(case, rate_hz, duration, work_us);
        report(case, &o, 1.0 / rate_hz);
    }
}
