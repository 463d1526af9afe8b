//! The master loop's tick does not allocate once warmed up: a counting
//! global allocator counts the allocations made *on the loop's thread*
//! while many ticks of the real `MasterLoop::tick` run on the simulated
//! handle and hand, opened through the driver registry as the client opens
//! them (a `Box<dyn ClientDevice>`), with slave states arriving at the link rate and
//! records pushed, then with the slave silent, and the last tick.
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
use teleop_common::protocol::{MasterState, ServerState, SlaveState};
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
    let recorder = Recorder::<Row>::create(&path, 1 << 17).unwrap();
    let token = 0x99;
    let link_every = (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64;
    let params = MasterLoopParams {
        link_every,
        max_ticks: None,
        link_lost_fade_s: cfg.master.link_lost_fade_s,
    };
    let io = MasterIo {
        slave_rx,
        master_tx,
        snapshot_tx,
        stop: stop.clone(),
        session: Arc::new(SessionCell::new(
            token,
            cfg.watchdog_s(cfg.certified_delay_s(None)),
        )),
        record: Some(recorder.sink()),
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
    let mut slave = |tx: &mut LatestWriter<Received<SlaveState>>, t: f64, i: u64| {
        let msg = SlaveState {
            header: h.next(t),
            session_token: token,
            position_m: 50e-6 + 1e-9 * (i % 100) as f64,
            reference_m: 50e-6,
            force_n: 1e-4 * (i % 10) as f64,
            voltage_v: 40.0,
            sliding_s: 0.0,
            pest_n: 0.0,
            server_state: ServerState::Engaged,
            hold_cause: None,
        };
        tx.write(Received {
            msg,
            received_at_s: t,
            rtt_s: Some(300e-6),
        });
    };
    // Warm-up.
    for i in 0..5000u64 {
        if i.is_multiple_of(link_every) {
            slave(&mut slave_tx, k as f64 * period, i);
        }
        tick(&mut lp, &mut k);
        while master_rx.pop().is_some() {}
        snap_rx.take_new();
    }
    // Measured: 3 s with slave states, then 2 s with the slave silent.
    let mut with_slave = 0;
    for i in 0..30_000u64 {
        if i.is_multiple_of(link_every) {
            slave(&mut slave_tx, k as f64 * period, i);
        }
        with_slave += allocations_in(|| {
            tick(&mut lp, &mut k);
        });
        while master_rx.pop().is_some() {}
        snap_rx.take_new();
    }
    let s = *lp.snapshot();
    assert!(s.slave.messages > 3000, "{s:?}");
    assert_eq!(s.server_state, Some(ServerState::Engaged));
    let mut silent = 0;
    for _ in 0..20_000u64 {
        silent += allocations_in(|| {
            tick(&mut lp, &mut k);
        });
    }
    stop.store(true, Ordering::Relaxed);
    let mut flow = Flow::Continue;
    let last = allocations_in(|| flow = tick(&mut lp, &mut k));
    assert_eq!(flow, Flow::Stop);
    assert!(lp.snapshot().finished);
    drop(lp);
    let summary = recorder.finish().unwrap();
    std::fs::remove_file(&path).ok();
    println!(
        "allocations: with slave states {with_slave} in 30000 ticks, slave silent {silent} in \
         20000, last tick {last}; rows written {}, dropped {}",
        summary.rows_written, summary.rows_dropped
    );
    assert_eq!(
        with_slave, 0,
        "the tick allocated with slave states arriving"
    );
    assert_eq!(silent, 0, "the tick allocated with the slave silent");
    assert_eq!(last, 0, "the last tick allocated");
    assert!(summary.rows_written > 50_000);
}
