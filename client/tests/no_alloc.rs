//! The master loop's tick does not allocate once warmed up: a counting
//! global allocator counts the allocations made *on the loop's thread*
//! while many ticks of the real `MasterLoop::tick` run on the simulated
//! handle and hand, opened through the driver registry as the client opens
//! them (a `Box<dyn ClientDevice>`), across 20 sessions (a new token each, as
//! a re-engagement sets it), each with slave states arriving at the link
//! rate, then a Hold (the server's states saying so, or the slave silent,
//! in turn), records pushed, and the last tick. The first session is the
//! warm-up.
//!
//!   cargo test -p teleop-client --release --test no_alloc

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use teleop_client::drivers::{self, DriverContext};
use teleop_client::master_loop::{
    ClientSnapshot, MasterIo, MasterLoop, MasterLoopParams, SessionCell,
};
use teleop_common::config::Config;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{MasterState, PortEnergy, ServerState, SlaveState};
use teleop_common::record::Row;
use teleop_common::site::master::MasterSite;
use teleop_net::alloc_count::{allocations_in, CountingAllocator};
use teleop_net::handoff::{latest, queue, LatestWriter};
use teleop_net::pubsub::{Received, STATE_QUEUE_DEPTH};
use teleop_net::record::Recorder;
use teleop_net::rt_loop::{Flow, Tick};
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

#[test]
fn master_tick_does_not_allocate_after_warm_up() {
    let cfg = Config::preset("loopback").unwrap();
    let device = drivers::find("sim")
        .unwrap()
        .open(&DriverContext {
            cfg: &cfg,
            script: None,
            keyboard: false,
        })
        .unwrap();
    let site = MasterSite::new(cfg.master_site_params()).unwrap();
    let (mut slave_tx, slave_rx) = latest::<Received<SlaveState>>();
    let (master_tx, mut master_rx) = queue::<MasterState>(STATE_QUEUE_DEPTH);
    let (snapshot_tx, mut snap_rx) = latest::<ClientSnapshot>();
    let stop = Arc::new(AtomicBool::new(false));
    let path =
        std::env::temp_dir().join(format!("teleop-no-alloc-client-{}.csv", std::process::id()));
    // Ticks here run far faster than 10 kHz: a ring for all the rows.
    let (recorder, record) = Recorder::<Row>::create(&path, 1 << 17, &cfg.record).unwrap();
    let watchdog_s = cfg.watchdog_s(cfg.certified_delay_s(None));
    let session = Arc::new(SessionCell::new(0x99, watchdog_s));
    let link_every = (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64;
    let params = MasterLoopParams {
        link_every,
        max_ticks: None,
        link_lost_fade_s: cfg.master.link_lost_fade_s,
    };
    let io = MasterIo {
        slave_all: None,
        slave_rx,
        master_tx,
        snapshot_tx,
        stop: stop.clone(),
        session: session.clone(),
        record: Some(record),
    };
    // With wall-clock stamps, as the live client runs it.
    let mut lp = MasterLoop::new(params, site, device, io).with_unix_offset(Some(1.8e9));
    let period = 1.0 / cfg.master.rate_hz;
    let mut k = 0u64;
    let tick = |lp: &mut MasterLoop<_>, k: &mut u64| {
        let t = *k as f64 * period;
        let flow = lp.tick(&Tick {
            index: *k,
            deadline_s: t,
            now_s: t,
            period_s: period,
            dt_s: period,
        });
        *k += 1;
        flow
    };
    let mut h = HeaderBuilder::new();
    let mut slave = |tx: &mut LatestWriter<Received<SlaveState>>,
                     token: u64,
                     state: ServerState,
                     t: f64,
                     i: u64| {
        let msg = SlaveState {
            header: h.next(t),
            session_token: token,
            energy: PortEnergy::default(),
            position_m: 50e-6 + 1e-9 * (i % 100) as f64,
            reference_m: 50e-6,
            force_n: 1e-4 * (i % 10) as f64,
            voltage_v: 40.0,
            sliding_s: 0.0,
            pest_n: 0.0,
            server_state: state,
            hold_cause: None,
        };
        tx.write(Received {
            msg,
            received_at_s: t,
            rtt_s: Some(300e-6),
        });
    };
    // 20 sessions of 0.3 s engaged and 0.1 s held; session 0 is the warm-up.
    let sessions = 20u64;
    let (mut with_slave, mut held) = (0, 0);
    for n in 0..sessions {
        let session_token = 0x99 + n;
        session.set(session_token, watchdog_s);
        for i in 0..3000u64 {
            if i.is_multiple_of(link_every) {
                slave(
                    &mut slave_tx,
                    session_token,
                    ServerState::Engaged,
                    k as f64 * period,
                    i,
                );
            }
            let a = allocations_in(|| {
                tick(&mut lp, &mut k);
            });
            with_slave += if n > 0 { a } else { 0 };
            while master_rx.pop().is_some() {}
            snap_rx.take_new();
        }
        let s = *lp.snapshot();
        assert_eq!(
            s.server_state,
            Some(ServerState::Engaged),
            "session {n}: {s:?}"
        );
        // Even sessions: the server says Hold; odd ones: the slave goes silent.
        let says_hold = n % 2 == 0;
        for i in 0..1000u64 {
            if says_hold && i.is_multiple_of(link_every) {
                slave(
                    &mut slave_tx,
                    session_token,
                    ServerState::Hold,
                    k as f64 * period,
                    i,
                );
            }
            let a = allocations_in(|| {
                tick(&mut lp, &mut k);
            });
            held += if n > 0 { a } else { 0 };
            while master_rx.pop().is_some() {}
            snap_rx.take_new();
        }
        if says_hold {
            assert_eq!(
                lp.snapshot().server_state,
                Some(ServerState::Hold),
                "session {n}"
            );
        }
    }
    // The count restarts with each session: the last one's 300.
    let s = *lp.snapshot();
    assert!(s.slave.messages > 250, "{s:?}");
    stop.store(true, Ordering::Relaxed);
    let mut flow = Flow::Continue;
    let last = allocations_in(|| flow = tick(&mut lp, &mut k));
    assert_eq!(flow, Flow::Stop);
    assert!(lp.snapshot().finished);
    drop(lp);
    let summary = recorder.finish();
    std::fs::remove_file(&path).ok();
    println!(
        "allocations: engaged {with_slave} in 19 x 3000 ticks, held {held} in 19 x 1000, \
         last tick {last}; rows written {}, dropped {}",
        summary.rows_written, summary.rows_dropped
    );
    assert_eq!(
        with_slave, 0,
        "the tick allocated with slave states arriving"
    );
    assert_eq!(
        held, 0,
        "the tick allocated in a Hold or with the slave silent"
    );
    assert_eq!(last, 0, "the last tick allocated");
    assert_eq!(summary.error, None);
    assert!(summary.rows_written > 50_000);
}
