//! A user-space network impairment relay (DESIGN §7: no `netem` qdisc on
//! these machines). It sits between a client and a server, holds every UDP
//! datagram or TCP chunk for its direction's delay plus jitter, drops UDP
//! datagrams with a seeded probability, and counts what it did.
//!
//! Directions: `c2s` carries what arrives on the listen side towards the
//! target (client -> server, master -> slave, delay T1); `s2c` carries the
//! replies back (server -> client, delay T2).
//!
//! Data path on plain OS threads, not tokio: a tokio timer has ~1 ms
//! granularity and an epoll wake-up adds tens of microseconds, while the relay
//! must add at most 50 us beyond the requested delay at the median. Each
//! direction has a release queue served by its own thread that sleeps until
//! shortly before the release instant (timer slack lowered to 1 ns) and spins
//! the rest ([`scheduler`]).
//!
//! Jitter is uniform on [-jitter, +jitter] around the delay, clamped so the
//! hold is never negative: the largest delay a direction can see is exactly
//! `t + jitter`, which is what a stability certificate needs to know.
//! Order: TCP chunks are never reordered (release = max(previous release,
//! arrival + delay + jitter)); UDP datagrams keep their order too unless
//! [`RelayConfig::reorder`] is set, in which case jitter may reorder them.

pub mod control;
pub mod impair;
pub mod scheduler;
pub mod stats;
mod tcp;
mod udp;

pub use control::{parse_command, ControlCommand};
pub use impair::{LinkParams, LiveParams};
pub use stats::{DirStatsSnapshot, RelayStats};
pub use udp::enlarge_receive_buffer;

use std::net::SocketAddr;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Instant;

/// Transport the relay carries.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Proto {
    Tcp,
    Udp,
}

impl std::fmt::Display for Proto {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Proto::Tcp => "tcp",
            Proto::Udp => "udp",
        })
    }
}

/// Everything the relay needs to start.
#[derive(Debug, Clone, PartialEq)]
pub struct RelayConfig {
    pub proto: Proto,
    /// Where clients connect (port 0: the OS picks, see [`RelayHandle::local_addr`]).
    pub listen: SocketAddr,
    /// The server the relay forwards to.
    pub target: SocketAddr,
    /// Initial delays, jitter and loss (changeable at run time).
    pub params: LinkParams,
    /// Seed of the loss and jitter draws: the same seed and the same traffic
    /// give the same drops.
    pub seed: u64,
    /// UDP only: let jitter reorder datagrams (default: keep arrival order).
    pub reorder: bool,
    /// The release thread sleeps until this long before a release, then
    /// spins [s]. Larger: more precise under load, more CPU.
    pub spin_s: f64,
    /// UDP only: a client address with no traffic for this long loses its
    /// session (its socket towards the target) [s].
    pub udp_idle_s: f64,
    /// Bytes a direction may hold before it pushes back (TCP: the reader waits)
    /// or drops (UDP, counted as `dropped_overflow`).
    pub max_queue_bytes: usize,
    /// SCHED_FIFO priority (1..=99) for the relay's socket and release
    /// threads, so a loaded machine does not preempt them; None: normal
    /// scheduling. Refused (no CAP_SYS_NICE / rtprio limit): a warning, and
    /// the relay runs without it.
    pub realtime_priority: Option<i32>,
}

impl RelayConfig {
    /// A config with no impairment and the defaults below.
    pub fn new(proto: Proto, listen: SocketAddr, target: SocketAddr) -> Self {
        RelayConfig {
            proto,
            listen,
            target,
            params: LinkParams::default(),
            seed: 0,
            reorder: false,
            spin_s: DEFAULT_SPIN_S,
            udp_idle_s: 60.0,
            max_queue_bytes: 64 << 20,
            realtime_priority: None,
        }
    }

    /// Check everything; the message names the field (as its CLI flag).
    pub fn validate(&self) -> Result<(), RelayError> {
        self.params.validate()?;
        if self.proto == Proto::Tcp && self.params.any_loss() {
            return Err(RelayError::LossOnTcp);
        }
        if self.proto == Proto::Tcp && self.reorder {
            return Err(RelayError::Invalid(
                "--reorder is UDP only: a TCP byte stream is never reordered".into(),
            ));
        }
        if !(self.spin_s.is_finite() && (0.0..=0.01).contains(&self.spin_s)) {
            return Err(RelayError::Invalid(format!(
                "--spin-us {}: must be within 0..=10000 us",
                self.spin_s * 1e6
            )));
        }
        if !(self.udp_idle_s.is_finite() && self.udp_idle_s > 0.0) {
            return Err(RelayError::Invalid(format!(
                "--udp-idle {}: must be a finite number of seconds > 0",
                self.udp_idle_s
            )));
        }
        if let Some(p) = self.realtime_priority {
            if !(1..=99).contains(&p) {
                return Err(RelayError::Invalid(format!(
                    "--rt-priority {p}: SCHED_FIFO priorities are 1..=99"
                )));
            }
        }
        if self.max_queue_bytes < 65536 {
            return Err(RelayError::Invalid(format!(
                "max_queue_bytes {}: must be at least 65536 (one datagram)",
                self.max_queue_bytes
            )));
        }
        Ok(())
    }
}

/// Sleep-then-spin margin: measured here, a 1-10 ms sleep with 1 ns timer
/// slack wakes 20-50 us late at the median, more under load; 200 us of spin
/// covers that with room.
pub const DEFAULT_SPIN_S: f64 = 200e-6;

/// Why the relay cannot start or a setting is refused.
#[derive(Debug, thiserror::Error)]
pub enum RelayError {
    #[error("{flag} {value}: must be a finite number of seconds >= 0")]
    BadDelay { flag: &'static str, value: f64 },
    #[error("--loss {0}: must be a probability within 0..=1")]
    BadLoss(f64),
    #[error(
        "--loss is UDP only: dropping part of a TCP byte stream would corrupt it, not delay it"
    )]
    LossOnTcp,
    #[error("{0}")]
    Invalid(String),
    #[error("cannot {what} {addr}: {source}")]
    Io {
        what: &'static str,
        addr: SocketAddr,
        source: std::io::Error,
    },
}

/// Shared by every thread of one relay.
pub(crate) struct Shared {
    pub live: Arc<LiveParams>,
    pub stop: AtomicBool,
    pub stats: stats::RelayCounters,
    pub started: Instant,
    pub realtime_priority: Option<i32>,
    /// The SCHED_FIFO refusal is reported once, not per thread.
    pub realtime_warned: AtomicBool,
}

impl Shared {
    /// First thing in every data-path thread: 1 ns timer slack and, if
    /// asked, real-time scheduling.
    pub(crate) fn enter_data_thread(&self) {
        scheduler::lower_timer_slack();
        if let Some(p) = self.realtime_priority {
            if let Err(e) = set_realtime(p) {
                if !self.realtime_warned.swap(true, Ordering::Relaxed) {
                    tracing::warn!("relay: {e}; running with normal scheduling");
                }
            }
        }
    }
}

/// SCHED_FIFO at `priority` for the calling thread.
fn set_realtime(priority: i32) -> Result<(), String> {
    #[cfg(target_os = "linux")]
    {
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
                "SCHED_FIFO {priority} refused: {} (needs CAP_SYS_NICE or an rtprio limit)",
                std::io::Error::from_raw_os_error(rc)
            ))
        }
    }
    #[cfg(not(target_os = "linux"))]
    {
        Err(format!("SCHED_FIFO {priority}: only on Linux"))
    }
}

/// A running relay. Dropping it stops it.
pub struct RelayHandle {
    proto: Proto,
    local_addr: SocketAddr,
    target: SocketAddr,
    shared: Arc<Shared>,
    threads: Vec<JoinHandle<()>>,
    stopper: Option<Box<dyn FnOnce() + Send>>,
}

impl RelayHandle {
    /// The address clients reach the relay at (the real port when 0 was asked).
    pub fn local_addr(&self) -> SocketAddr {
        self.local_addr
    }

    pub fn proto(&self) -> Proto {
        self.proto
    }

    /// Delays, jitter and loss in force.
    pub fn params(&self) -> LinkParams {
        self.shared.live.get()
    }

    /// Change the settings at run time (checked as the flags are: no loss on
    /// TCP). Items already queued keep their release instants.
    pub fn set_params(&self, p: LinkParams) -> Result<(), RelayError> {
        if self.proto == Proto::Tcp && p.any_loss() {
            return Err(RelayError::LossOnTcp);
        }
        self.shared.live.set(p)
    }

    /// Counters so far.
    pub fn stats(&self) -> RelayStats {
        self.shared
            .snapshot(self.proto, self.local_addr, self.target)
    }

    /// Stop every thread, close every socket, return the final counters.
    pub fn stop(mut self) -> RelayStats {
        self.shutdown();
        self.stats()
    }

    fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::SeqCst);
        if let Some(f) = self.stopper.take() {
            f();
        }
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for RelayHandle {
    fn drop(&mut self) {
        self.shutdown();
    }
}

impl Shared {
    fn snapshot(&self, proto: Proto, listen: SocketAddr, target: SocketAddr) -> RelayStats {
        RelayStats {
            proto,
            listen,
            target,
            elapsed_s: self.started.elapsed().as_secs_f64(),
            params: self.live.get(),
            c2s: self.stats.c2s.snapshot(),
            s2c: self.stats.s2c.snapshot(),
            sessions_opened: self.stats.sessions_opened.load(Ordering::Relaxed),
            sessions_active: self.stats.sessions_active.load(Ordering::Relaxed),
            connect_failures: self.stats.connect_failures.load(Ordering::Relaxed),
        }
    }
}

/// Bind the listen side and start relaying.
pub fn start(cfg: &RelayConfig) -> Result<RelayHandle, RelayError> {
    cfg.validate()?;
    let shared = Arc::new(Shared {
        live: Arc::new(LiveParams::new(cfg.params)),
        stop: AtomicBool::new(false),
        stats: stats::RelayCounters::default(),
        started: Instant::now(),
        realtime_priority: cfg.realtime_priority,
        realtime_warned: AtomicBool::new(false),
    });
    let parts = match cfg.proto {
        Proto::Udp => udp::start(cfg, &shared)?,
        Proto::Tcp => tcp::start(cfg, &shared)?,
    };
    Ok(RelayHandle {
        proto: cfg.proto,
        local_addr: parts.local_addr,
        target: cfg.target,
        shared,
        threads: parts.threads,
        stopper: parts.stopper,
    })
}

/// What a transport's `start` hands back.
pub(crate) struct Started {
    pub local_addr: SocketAddr,
    pub threads: Vec<JoinHandle<()>>,
    /// Wakes the threads that block (accept, reads) after `stop` is set.
    pub stopper: Option<Box<dyn FnOnce() + Send>>,
}
