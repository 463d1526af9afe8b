//! The slave loop's tick does not allocate once warmed up: a counting
//! global allocator counts the allocations made *on the loop's thread*
//! while many ticks of the real `SlaveLoop::tick` run on the simulated
//! stage, opened through the driver registry as the server opens it (a
//! `Box<dyn ServerStage>`) — parking, a session with master messages at the link rate,
//! records pushed, a Hold on the watchdog, and the shutdown ramp (the final
//! tick excepted: it hands over the report, a `Vec` clone, once).
//!
//!   cargo test -p teleop-server --release --test no_alloc

use std::sync::atomic::Ordering;
use std::sync::Arc;
use teleop_common::config::Config;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{Header, MasterState, ServerState, SlaveState};
use teleop_common::record::Row;
use teleop_common::site::slave::SlaveSite;
use teleop_net::alloc_count::{allocations_in, CountingAllocator};
use teleop_net::handoff::{latest, queue};
use teleop_net::pubsub::{Received, STATE_QUEUE_DEPTH};
use teleop_net::record::Recorder;
use teleop_net::rt_loop::{Flow, Tick};
use teleop_server::drivers::{self, DriverContext};
use teleop_server::slave_loop::{
    EngageCommand, FinalReport, LoopFlags, LoopIo, OperatorHold, SlaveLoop, SlaveLoopParams,
    Snapshot,
};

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
fn slave_tick_does_not_allocate_after_warm_up() {
    let cfg = Config::preset("loopback").unwrap();
    let driver = drivers::find("sim").unwrap();
    let ctx = DriverContext { cfg: &cfg };
    let (model, _) = (driver.identify.unwrap())(&ctx).unwrap();
    let stage = (driver.open)(&ctx).unwrap();
    let site = SlaveSite::new(
        cfg.slave_site_params(cfg.certified_delay_s(None)),
        model.compensator(0.0).unwrap(),
    )
    .unwrap();
    let (mut master_tx, master_rx) = latest::<Received<MasterState>>();
    let (mut cmd_tx, commands) = latest::<EngageCommand>();
    // Kept alive (no operator hold in this run).
    let (_operator_tx, operator) = latest::<OperatorHold>();
    let (slave_tx, mut slave_rx) = queue::<SlaveState>(STATE_QUEUE_DEPTH);
    let (snapshot_tx, mut snap_rx) = latest::<Snapshot>();
    let (final_tx, mut final_rx) = latest::<FinalReport>();
    let flags = Arc::new(LoopFlags::default());
    let path = std::env::temp_dir().join(format!("teleop-no-alloc-{}.csv", std::process::id()));
    let recorder = Recorder::<Row>::create(&path, 1 << 17).unwrap();
    let io = LoopIo {
        master_rx,
        commands,
        operator,
        slave_tx,
        snapshot_tx,
        final_tx,
        flags: flags.clone(),
        record: Some(recorder.sink()),
    };
    let params = SlaveLoopParams::new(cfg.clone());
    let link_every = params.link_every;
    // With wall-clock stamps, as the live server runs it.
    let mut lp = SlaveLoop::new(params, site, stage, io).with_unix_offset(Some(1.8e9));
    let period = 1.0 / cfg.slave.rate_hz;
    let mut k = 0u64;
    let tick = |lp: &mut SlaveLoop<_>, k: &mut u64| {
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

    // Warm-up: parking (first tick engages the parking reference).
    for _ in 0..3000 {
        tick(&mut lp, &mut k);
    }
    let token = 0x77;
    flags.peer_alive.store(true, Ordering::Relaxed);
    cmd_tx.write(EngageCommand {
        token,
        limits: cfg.supervisor_params(cfg.certified_delay_s(None)),
        accepted_at_s: k as f64 * period,
    });
    let mut h = HeaderBuilder::new();
    let mut seq = 0u64;
    let mut send =
        |tx: &mut teleop_net::handoff::LatestWriter<Received<MasterState>>, t: f64, theta: f64| {
            // Each message echoes a slave message sent 300 us before: a
            // fresh round trip, as a live master's would be.
            let slave = Header {
                seq: 0,
                sent_at_s: t - 300e-6,
                sent_at_unix_s: None,
                echo_peer_sent_at_s: None,
                echo_hold_s: 0.0,
            };
            h.on_peer_message(&slave, t);
            let msg = MasterState {
                header: h.next(t),
                session_token: token,
                theta_rad: theta,
                theta_dot_rad_s: 0.3,
                theta_ddot_rad_s2: 0.0,
                operator_force_n: 0.01,
            };
            seq += 1;
            tx.write(Received {
                msg,
                received_at_s: t,
                rtt_s: Some(300e-6),
            });
        };
    // Engage and run a while (warm-up of the session path).
    for i in 0..2000u64 {
        let t = k as f64 * period;
        if i.is_multiple_of(link_every) {
            send(&mut master_tx, t, 0.3 * i as f64 * period);
        }
        tick(&mut lp, &mut k);
    }
    assert_eq!(lp.last_snapshot().unwrap().state, ServerState::Engaged);

    // Measured: 3 s of session, master messages at the link rate, the
    // async side draining the outgoing handoffs as the node does.
    let mut session_allocs = 0;
    for i in 0..30_000u64 {
        let t = k as f64 * period;
        if i.is_multiple_of(link_every) {
            send(&mut master_tx, t, 0.3 * (2000 + i) as f64 * period);
        }
        session_allocs += allocations_in(|| {
            tick(&mut lp, &mut k);
        });
        while slave_rx.pop().is_some() {}
        snap_rx.take_new();
    }
    let s = *lp.last_snapshot().unwrap();
    assert_eq!(s.state, ServerState::Engaged);
    assert!(s.session.master.messages > 3000, "{s:?}");

    // The master goes silent: Hold on the watchdog (one hold event, pushed
    // into the preallocated list), then shutdown until the last tick.
    let mut hold_allocs = 0;
    for _ in 0..20_000 {
        hold_allocs += allocations_in(|| {
            tick(&mut lp, &mut k);
        });
    }
    assert_eq!(lp.last_snapshot().unwrap().state, ServerState::Hold);
    flags.shutdown.store(true, Ordering::Relaxed);
    let mut stop_allocs = 0;
    let mut ticks_to_stop = 0;
    loop {
        let mut flow = Flow::Continue;
        let n = allocations_in(|| flow = tick(&mut lp, &mut k));
        ticks_to_stop += 1;
        if flow == Flow::Stop {
            break; // the final report's Vec clone is allowed, once
        }
        stop_allocs += n;
        assert!(ticks_to_stop < 400_000, "never stopped");
    }
    let fin = final_rx.latest().unwrap().clone();
    assert!(fin.ramped_down);
    drop(lp);
    let summary = recorder.finish().unwrap();
    std::fs::remove_file(&path).ok();
    println!(
        "allocations: session {session_allocs} in 30000 ticks, hold {hold_allocs} in 20000, \
         shutdown {stop_allocs} in {ticks_to_stop}; rows written {}, dropped {}",
        summary.rows_written, summary.rows_dropped
    );
    assert_eq!(session_allocs, 0, "the tick allocated while engaged");
    assert_eq!(hold_allocs, 0, "the tick allocated while holding");
    assert_eq!(stop_allocs, 0, "the tick allocated while stopping");
    assert!(summary.rows_written > 50_000);
}
