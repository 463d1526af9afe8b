//! Wall-clock and CPU time of a run's loop, for `realtime_factor`. Nothing
//! in the simulation reads these: virtual time is what the loop runs on.

use std::time::Instant;

/// CPU time of the calling thread [s] (CLOCK_THREAD_CPUTIME_ID): what the
/// loop itself costs, whatever else the machine is running.
pub fn thread_cpu_s() -> f64 {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime writes one timespec into the valid pointer.
    let rc = unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) };
    if rc != 0 {
        return f64::NAN;
    }
    ts.tv_sec as f64 + ts.tv_nsec as f64 * 1e-9
}

/// Measures a stretch of work in wall-clock and CPU time.
#[derive(Debug, Clone, Copy)]
pub struct Stopwatch {
    wall: Instant,
    cpu_s: f64,
}

impl Stopwatch {
    pub fn start() -> Stopwatch {
        Stopwatch {
            wall: Instant::now(),
            cpu_s: thread_cpu_s(),
        }
    }

    /// (wall [s], CPU [s]) since start.
    pub fn elapsed(&self) -> (f64, f64) {
        (
            self.wall.elapsed().as_secs_f64(),
            thread_cpu_s() - self.cpu_s,
        )
    }
}
