//! The slave loop's tick does not allocate once warmed up: a counting
//! global allocator counts the allocations made *on the loop's thread*
//! while many ticks of the real `SlaveLoop::tick` run on the simulated
//! stage, opened through the driver registry as the server opens it (a
//! `Box<dyn ServerStage>`) — parking, 20 sessions with master messages at
//! the link rate, each ended by a Hold (on the watchdog or the operator's
//! request, in turn) and followed by a re-engagement, records pushed, and
//! the shutdown ramp (the final tick excepted: it hands over the report, a
//! `Vec` clone, once). The first session is the warm-up.
//!
//!   cargo test -p teleop-server --release --test no_alloc

use std::sync::atomic::Ordering;
use std::sync::Arc;
use teleop_common::config::Config;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{Header, MasterState, PortEnergy, ServerState, SlaveState};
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
    let (mut operator_tx, operator) = latest::<OperatorHold>();
    let (slave_tx, mut slave_rx) = queue::<SlaveState>(STATE_QUEUE_DEPTH);
    let (snapshot_tx, mut snap_rx) = latest::<Snapshot>();
    let (final_tx, mut final_rx) = latest::<FinalReport>();
    let flags = Arc::new(LoopFlags::default());
    let path = std::env::temp_dir().join(format!("teleop-no-alloc-{}.csv", std::process::id()));
    // Ticks here run far faster than 10 kHz: a ring for all the rows.
    let (recorder, record) = Recorder::<Row>::create(&path, 1 << 17, &cfg.record).unwrap();
    let io = LoopIo {
        master_all: None,
        master_rx,
        commands,
        operator,
        slave_tx,
        snapshot_tx,
        final_tx,
        flags: flags.clone(),
        record: Some(record),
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
    flags.peer_alive.store(true, Ordering::Relaxed);
    let mut h = HeaderBuilder::new();
    let mut send = |tx: &mut teleop_net::handoff::LatestWriter<Received<MasterState>>,
                    token: u64,
                    t: f64,
                    theta: f64| {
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
            energy: PortEnergy::default(),
            theta_rad: theta,
            theta_dot_rad_s: 0.3,
            theta_ddot_rad_s2: 0.0,
            operator_force_n: 0.01,
        };
        tx.write(Received {
            msg,
            received_at_s: t,
            rtt_s: Some(300e-6),
        });
    };

    // 20 sessions: engage, 0.3 s of master messages at the link rate (the
    // async side draining the outgoing handoffs as the node does), then a
    // Hold, 0.1 s of it, and the next session engages from the Hold.
    // Session 0 is the warm-up of every path.
    let sessions = 20u64;
    let (mut session_allocs, mut hold_allocs) = (0, 0);
    let mut master_messages = 0;
    for n in 0..sessions {
        let token = 0x77 + n;
        cmd_tx.write(EngageCommand {
            token,
            limits: cfg.supervisor_params(cfg.certified_delay_s(None)),
            accepted_at_s: k as f64 * period,
        });
        for i in 0..3000u64 {
            let t = k as f64 * period;
            if i.is_multiple_of(link_every) {
                send(&mut master_tx, token, t, 0.3 * i as f64 * period);
            }
            let a = allocations_in(|| {
                tick(&mut lp, &mut k);
            });
            session_allocs += if n > 0 { a } else { 0 };
            while slave_rx.pop().is_some() {}
            snap_rx.take_new();
        }
        let s = *lp.last_snapshot().unwrap();
        assert_eq!(s.state, ServerState::Engaged, "session {n}: {s:?}");
        assert_eq!(s.token, Some(token), "session {n}");
        master_messages += s.session.master.messages;
        // Even sessions end on the watchdog (the master goes silent), odd
        // ones on the operator's request (the master goes on).
        let operator_hold = n % 2 == 1;
        if operator_hold {
            operator_tx.write(OperatorHold { token });
        }
        for i in 0..1000u64 {
            let t = k as f64 * period;
            if operator_hold && i.is_multiple_of(link_every) {
                send(&mut master_tx, token, t, 0.3);
            }
            let a = allocations_in(|| {
                tick(&mut lp, &mut k);
            });
            hold_allocs += if n > 0 { a } else { 0 };
            while slave_rx.pop().is_some() {}
            snap_rx.take_new();
        }
        let s = *lp.last_snapshot().unwrap();
        assert_eq!(s.state, ServerState::Hold, "session {n}: {s:?}");
    }
    assert!(master_messages > sessions * 200, "{master_messages}");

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
    let summary = recorder.finish();
    std::fs::remove_file(&path).ok();
    println!(
        "allocations: engaged {session_allocs} in 19 x 3000 ticks, hold {hold_allocs} in \
         19 x 1000, shutdown {stop_allocs} in {ticks_to_stop}; rows written {}, dropped {}",
        summary.rows_written, summary.rows_dropped
    );
    assert_eq!(session_allocs, 0, "the tick allocated while engaged");
    assert_eq!(hold_allocs, 0, "the tick allocated while holding");
    assert_eq!(stop_allocs, 0, "the tick allocated while stopping");
    assert_eq!(summary.error, None);
    assert!(summary.rows_written > 50_000);
}
