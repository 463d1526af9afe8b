//! The loop threads make no system call per tick but their timed sleep.
//!
//! The real slave and master loop bodies run on their real loop threads
//! ("slave-loop", "master-loop", spawned by `rt_loop::spawn_loop` on the
//! simulated stage and handle), engaged with each other through the real
//! handoffs, with the records on and the async sides as the nodes run
//! them (a thread that polls each outgoing queue at the link rate, as the
//! publisher pumps do, and the records' writer threads). This test re-runs its own executable as that probe under
//! `strace -f -ff` (one trace file per thread), finds each loop thread's
//! file by the name it gives itself (`prctl(PR_SET_NAME, ...)`), and counts
//! what it called between two markers the loop body makes 10 000 ticks
//! apart (`getppid`, a call nothing else in the loop makes).
//!
//! Allowed in the window: `clock_nanosleep` (the loop's timed sleep) and
//! `clock_gettime` (the clock, normally in the vDSO and not seen at all).
//! The simulated drivers do no I/O, so anything else, a `futex` first of
//! all (a lock or a wake-up), fails the test.
//!
//!   cargo test --workspace --release --test loop_syscalls

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use teleop_client::drivers as client_drivers;
use teleop_client::master_loop::{MasterIo, MasterLoop, MasterLoopParams, SessionCell};
use teleop_common::config::Config;
use teleop_common::protocol::{MasterState, ServerState, SlaveState, StateMessage};
use teleop_common::record::Row;
use teleop_common::site::master::MasterSite;
use teleop_common::site::slave::SlaveSite;
use teleop_net::handoff::{latest, queue, LatestWriter, QueueReader};
use teleop_net::pubsub::{Received, STATE_QUEUE_DEPTH};
use teleop_net::record::{Recorder, RECORD_QUEUE_ROWS};
use teleop_net::rt_loop::{spawn_loop, LoopConfig};
use teleop_net::MonotonicClock;
use teleop_server::drivers::{self as server_drivers, DriverContext};
use teleop_server::slave_loop::{
    EngageCommand, LoopFlags, LoopIo, OperatorHold, SlaveLoop, SlaveLoopParams,
};

/// Ticks between the two markers.
const WINDOW_TICKS: u64 = 10_000;
/// The first marker: 1.5 s of loop ticks at 10 kHz, well after the session
/// engages (0.2 s after the start, within a few link periods).
const WINDOW_START: u64 = 15_000;
/// Set in the probe's environment: the directory for its results.
const PROBE_DIR: &str = "TELEOP_LOOP_PROBE_DIR";
const ALLOWED: [&str; 2] = ["clock_nanosleep", "clock_gettime"];
const MARKER: &str = "getppid";

#[test]
fn loop_threads_make_no_system_call_but_the_timed_sleep() {
    let dir = std::env::temp_dir().join(format!("teleop-loop-syscalls-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    std::fs::create_dir_all(&dir).unwrap();
    let exe = std::env::current_exe().unwrap();
    let out = match Command::new("strace")
        .arg("-f")
        .arg("-ff")
        .arg("-qq")
        .arg("-o")
        .arg(dir.join("trace"))
        .arg(&exe)
        .args([
            "--ignored",
            "--exact",
            "probe_both_loops",
            "--nocapture",
            "--test-threads=1",
        ])
        .env(PROBE_DIR, &dir)
        .output()
    {
        Ok(o) => o,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => panic!(
            "strace is not installed: this test counts the loop threads' system calls with it \
             (install the strace package)"
        ),
        Err(e) => panic!("cannot run strace: {e}"),
    };
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("Operation not permitted"),
        "strace may not trace here (ptrace refused: a container without CAP_SYS_PTRACE, or \
         seccomp); this test cannot run without it:\n{stderr}"
    );
    assert!(
        out.status.success(),
        "the probe failed under strace ({}):\nstdout:\n{}\nstderr:\n{stderr}",
        out.status,
        String::from_utf8_lossy(&out.stdout)
    );
    let probe = std::fs::read_to_string(dir.join("probe.txt"))
        .unwrap_or_else(|e| panic!("the probe left no results ({e}):\n{stderr}"));
    println!("probe: {}", probe.trim());
    for (name, engaged_key) in [
        ("slave-loop", "slave_engaged_ticks"),
        ("master-loop", "master_engaged_ticks"),
    ] {
        let engaged = probe_value(&probe, engaged_key);
        assert!(
            engaged >= WINDOW_TICKS / 10,
            "{name}: only {engaged} of the window's {WINDOW_TICKS} ticks engaged: the window \
             did not cover a session ({probe})"
        );
        let trace = thread_trace(&dir, name);
        let calls = calls_between_markers(&trace);
        println!("{name}: system calls in {WINDOW_TICKS} ticks: {calls:?}");
        let sleeps = calls.get("clock_nanosleep").copied().unwrap_or(0);
        // The trace sees the loop: most ticks sleep (a tick that starts
        // after its deadline, or within the spin margin, does not).
        assert!(
            sleeps >= WINDOW_TICKS / 10,
            "{name}: only {sleeps} timed sleeps seen in {WINDOW_TICKS} ticks: {calls:?}"
        );
        let other: BTreeMap<_, _> = calls
            .iter()
            .filter(|(c, _)| !ALLOWED.contains(&c.as_str()))
            .collect();
        assert!(
            other.is_empty(),
            "{name} made system calls beyond its timed sleep in {WINDOW_TICKS} ticks: {other:?}"
        );
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// `key=value` from the probe's results.
fn probe_value(probe: &str, key: &str) -> u64 {
    probe
        .split_whitespace()
        .find_map(|kv| kv.strip_prefix(key)?.strip_prefix('=')?.parse().ok())
        .unwrap_or_else(|| panic!("no {key} in the probe's results: {probe}"))
}

/// The trace file of the thread that named itself `name`.
fn thread_trace(dir: &Path, name: &str) -> String {
    let needle = format!("PR_SET_NAME, \"{name}\"");
    let files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .flatten()
        .map(|e| e.path())
        .filter(|p| {
            p.file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("trace."))
        })
        .collect();
    let found: Vec<String> = files
        .iter()
        .filter_map(|p| std::fs::read_to_string(p).ok())
        .filter(|t| t.contains(&needle))
        .collect();
    assert_eq!(
        found.len(),
        1,
        "expected one thread named {name:?} among {} traced threads",
        files.len()
    );
    found.into_iter().next().unwrap()
}

/// System calls by name, strictly between the first two markers.
fn calls_between_markers(trace: &str) -> BTreeMap<String, u64> {
    let mut calls = BTreeMap::new();
    let mut markers = 0;
    for line in trace.lines() {
        // `name(args) = ret`; signals (`--- SIG...`) and exits (`+++`) are
        // not calls.
        let Some((name, _)) = line.split_once('(') else {
            continue;
        };
        if name.is_empty() || !name.chars().all(|c| c.is_ascii_alphanumeric() || c == '_') {
            continue;
        }
        if name == MARKER {
            markers += 1;
            if markers == 2 {
                return calls;
            }
            continue;
        }
        if markers == 1 {
            *calls.entry(name.to_string()).or_insert(0) += 1;
        }
    }
    panic!("the trace holds {markers} of the loop body's two markers:\n{trace}");
}

/// The async side of one direction, as a node runs it: look at the loop's
/// outgoing queue every link period, as the publisher's pump does, and
/// hand every message to the peer's incoming handoff (what zenoh and the
/// peer's subscriber callback do), until the loop's writer is gone.
fn carry<T: StateMessage + Copy + Send + 'static>(
    mut from: QueueReader<T>,
    mut to: LatestWriter<Received<T>>,
    clock: MonotonicClock,
    period: Duration,
) -> std::thread::JoinHandle<()> {
    std::thread::spawn(move || loop {
        let gone = from.writer_gone();
        while let Some(msg) = from.pop() {
            let now = clock.now_s();
            to.write(Received {
                msg,
                received_at_s: now,
                rtt_s: msg.header().rtt_s(now),
            });
        }
        if gone {
            return;
        }
        std::thread::sleep(period);
    })
}

/// Run by `loop_threads_make_no_system_call_but_the_timed_sleep` under
/// strace; on its own it runs the two loops engaged and checks that much.
#[test]
#[ignore = "the probe that loop_threads_make_no_system_call_but_the_timed_sleep traces"]
fn probe_both_loops() {
    let dir = std::env::var_os(PROBE_DIR)
        .map(PathBuf::from)
        .unwrap_or_else(std::env::temp_dir);
    let mut cfg = Config::preset("loopback").unwrap();
    // Under strace every system call of every thread stops the process: a
    // generous watchdog, so the session does not hold for that.
    cfg.link.watchdog_s = 0.5;
    let clock = MonotonicClock::new();
    let link_period = Duration::from_secs_f64(1.0 / cfg.link.rate_hz);

    // The handoffs between the loops and their async sides.
    let (master_in_tx, master_rx) = latest::<Received<MasterState>>();
    let (mut cmd_tx, commands) = latest::<EngageCommand>();
    let (_operator_tx, operator) = latest::<OperatorHold>();
    let (slave_tx, slave_out) = queue::<SlaveState>(STATE_QUEUE_DEPTH);
    let (snapshot_tx, _snapshots) = latest();
    let (final_tx, _finals) = latest();
    let (slave_in_tx, slave_rx) = latest::<Received<SlaveState>>();
    let (master_tx, master_out) = queue::<MasterState>(STATE_QUEUE_DEPTH);
    let (client_snapshot_tx, _client_snapshots) = latest();
    let carriers = [
        carry(slave_out, slave_in_tx, clock, link_period),
        carry(master_out, master_in_tx, clock, link_period),
    ];

    let (slave_record, slave_sink) =
        Recorder::<Row>::create(dir.join("slave.csv"), RECORD_QUEUE_ROWS, &cfg.record).unwrap();
    let (master_record, master_sink) =
        Recorder::<Row>::create(dir.join("master.csv"), RECORD_QUEUE_ROWS, &cfg.record).unwrap();

    // The slave loop on the simulated stage, as the server opens it.
    let driver = server_drivers::find("sim").unwrap();
    let ctx = DriverContext { cfg: &cfg };
    let (model, _) = (driver.identify.unwrap())(&ctx).unwrap();
    let stage = (driver.open)(&ctx).unwrap();
    let site = SlaveSite::new(
        cfg.slave_site_params(cfg.certified_delay_s(None)),
        model.compensator(0.0).unwrap(),
    )
    .unwrap();
    let flags = Arc::new(LoopFlags::default());
    let io = LoopIo {
        master_all: None,
        master_rx,
        commands,
        operator,
        slave_tx,
        snapshot_tx,
        final_tx,
        flags: flags.clone(),
        record: Some(slave_sink),
    };
    let mut slave = SlaveLoop::new(SlaveLoopParams::new(cfg.clone()), site, stage, io)
        .with_unix_offset(clock.unix_offset_s());

    // The master loop on the simulated handle and hand.
    let device = client_drivers::find("sim")
        .unwrap()
        .open(&client_drivers::DriverContext {
            cfg: &cfg,
            script: None,
            keyboard: false,
        })
        .unwrap();
    let token = 0x5157_CA11;
    let stop_master = Arc::new(AtomicBool::new(false));
    let mio = MasterIo {
        slave_all: None,
        slave_rx,
        master_tx,
        snapshot_tx: client_snapshot_tx,
        stop: stop_master.clone(),
        session: Arc::new(SessionCell::new(
            token,
            cfg.watchdog_s(cfg.certified_delay_s(None)),
        )),
        record: Some(master_sink),
    };
    let mp = MasterLoopParams {
        link_every: (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64,
        max_ticks: None,
        link_lost_fade_s: cfg.master.link_lost_fade_s,
    };
    let mut master = MasterLoop::new(
        mp,
        MasterSite::new(cfg.master_site_params()).unwrap(),
        device,
        mio,
    )
    .with_unix_offset(clock.unix_offset_s());

    // Each body marks the window with getppid and counts its engaged ticks.
    let slave_engaged = Arc::new(AtomicU64::new(0));
    let master_engaged = Arc::new(AtomicU64::new(0));
    let slave_done = Arc::new(AtomicBool::new(false));
    let master_done = Arc::new(AtomicBool::new(false));
    let (engaged, done) = (slave_engaged.clone(), slave_done.clone());
    let slave_handle = spawn_loop(
        LoopConfig::new("slave-loop", 1.0 / cfg.slave.rate_hz),
        clock,
        move |t| {
            mark_window(t.index, &done);
            let flow = slave.tick(t);
            if in_window(t.index)
                && slave
                    .last_snapshot()
                    .is_some_and(|s| s.state == ServerState::Engaged)
            {
                engaged.fetch_add(1, Ordering::Relaxed);
            }
            flow
        },
    )
    .unwrap();
    let (engaged, done) = (master_engaged.clone(), master_done.clone());
    let master_handle = spawn_loop(
        LoopConfig::new("master-loop", 1.0 / cfg.master.rate_hz),
        clock,
        move |t| {
            mark_window(t.index, &done);
            let flow = master.tick(t);
            if in_window(t.index) && master.snapshot().server_state == Some(ServerState::Engaged) {
                engaged.fetch_add(1, Ordering::Relaxed);
            }
            flow
        },
    )
    .unwrap();

    // The handshake's outcome, as the async sides deliver it.
    std::thread::sleep(Duration::from_millis(200));
    flags.peer_alive.store(true, Ordering::Relaxed);
    cmd_tx.write(EngageCommand {
        token,
        limits: cfg.supervisor_params(cfg.certified_delay_s(None)),
        accepted_at_s: clock.now_s(),
    });

    let t0 = Instant::now();
    while !(slave_done.load(Ordering::Relaxed) && master_done.load(Ordering::Relaxed)) {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "the loops did not reach the end of the window in 120 s"
        );
        std::thread::sleep(Duration::from_millis(20));
    }
    stop_master.store(true, Ordering::Relaxed);
    flags.shutdown.store(true, Ordering::Relaxed);
    let slave_report = slave_handle.join().expect("slave loop");
    let master_report = master_handle.join().expect("master loop");
    for c in carriers {
        c.join().unwrap();
    }
    let slave_rows = slave_record.finish().rows_written;
    let master_rows = master_record.finish().rows_written;
    let results = format!(
        "slave_engaged_ticks={} master_engaged_ticks={} slave_ticks={} master_ticks={} \
         slave_rows={slave_rows} master_rows={master_rows}\n",
        slave_engaged.load(Ordering::Relaxed),
        master_engaged.load(Ordering::Relaxed),
        slave_report.timing.ticks,
        master_report.timing.ticks,
    );
    print!("{results}");
    std::fs::write(dir.join("probe.txt"), &results).unwrap();
    assert!(slave_rows >= WINDOW_START + WINDOW_TICKS, "{results}");
    assert!(master_rows >= WINDOW_START + WINDOW_TICKS, "{results}");
}

fn in_window(index: u64) -> bool {
    (WINDOW_START..WINDOW_START + WINDOW_TICKS).contains(&index)
}

/// The markers: before the first tick of the window and after its last.
fn mark_window(index: u64, done: &AtomicBool) {
    if index == WINDOW_START || index == WINDOW_START + WINDOW_TICKS {
        // SAFETY: getppid has no preconditions; it is the trace's marker.
        unsafe { libc::getppid() };
    }
    if index == WINDOW_START + WINDOW_TICKS {
        done.store(true, Ordering::Relaxed);
    }
}
