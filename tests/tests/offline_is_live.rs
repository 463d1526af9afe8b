//! Offline is live: the offline runner's step (`teleop_sim::runner::Teleop`)
//! and the live loops' ticks (the server's `SlaveLoop::tick`, the client's
//! `MasterLoop::tick`, driven here with fake ticks and their handoffs, as
//! server/tests/no_alloc.rs drives the server's) give the same outputs,
//! sample for sample, from the same world, model and delays: the same code
//! in the same order, from the stage's conditioning and parking through
//! the engagement on the first master state to the session.
//!
//! The link between the live loops is the runner's own delay line
//! (`runner::link::DelayChannel`), exchanged in the runner's order at each
//! instant: the client's tick, then the link sends, then the server's tick.
//! The client publishes the state its tick just made; the server's tick
//! before a link instant publishes the force the link carries (its tick
//! index is offset so that its link ticks fall there).
//!
//! In process, no network: cargo test -p teleop-tests --release --test offline_is_live

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use teleop_client::master_loop::{
    ClientSnapshot, MasterIo, MasterLoop, MasterLoopParams, SessionCell,
};
use teleop_common::config::Config;
use teleop_common::protocol::{MasterState, ServerState, SlaveState};
use teleop_common::record::{STATE_ENGAGED, STATE_HOLD, STATE_IDLE};
use teleop_common::site::master::MasterSite;
use teleop_common::site::slave::SlaveSite;
use teleop_net::handoff::{latest, queue, LatestReader, LatestWriter, QueueReader};
use teleop_net::pubsub::{Received, STATE_QUEUE_DEPTH};
use teleop_net::rt_loop::Tick;
use teleop_server::slave_loop::{
    EngageCommand, FinalReport, LoopFlags, LoopIo, OperatorHold, SlaveLoop, SlaveLoopParams,
    Snapshot,
};
use teleop_sim::runner::impaired::LinkImpairment;
use teleop_sim::runner::link::DelayChannel;
use teleop_sim::runner::open_loop::{conditioning, conditioning_peak_v};
use teleop_sim::runner::{Teleop, TeleopSetup};
use teleop_world::{SimMaster, SimStage, WorldParams};

const TOKEN: u64 = 0x5EED;

fn ns(s: f64) -> u64 {
    (s * 1e9).round() as u64
}

fn code(s: ServerState) -> u8 {
    match s {
        ServerState::Idle => STATE_IDLE,
        ServerState::Engaged => STATE_ENGAGED,
        ServerState::Hold => STATE_HOLD,
    }
}

/// The live server and client, their handoffs' other ends, and the link.
struct Live {
    server: SlaveLoop<SimStage>,
    client: MasterLoop<SimMaster>,
    master_tx: LatestWriter<Received<MasterState>>,
    cmd_tx: LatestWriter<EngageCommand>,
    _hold_tx: LatestWriter<OperatorHold>,
    slave_out: QueueReader<SlaveState>,
    _snap_rx: LatestReader<Snapshot>,
    _final_rx: LatestReader<FinalReport>,
    slave_rx_tx: LatestWriter<Received<SlaveState>>,
    master_out: QueueReader<MasterState>,
    _client_snap_rx: LatestReader<ClientSnapshot>,
    session: Arc<SessionCell>,
    m2s: DelayChannel<MasterState>,
    s2m: DelayChannel<SlaveState>,
    m2s_seen: Option<u64>,
    s2m_seen: Option<u64>,
    /// The newest state each loop published since the last link instant.
    master_pending: Option<MasterState>,
    slave_pending: Option<SlaveState>,
    rtt_s: f64,
}

fn check_same(what: &str, k: u64, offline: f64, live: f64) {
    let scale = offline.abs().max(live.abs()).max(1e-300);
    assert!(
        offline == live || (offline - live).abs() <= 1e-12 * scale,
        "sample {k}: {what} offline {offline:e}, live {live:e}"
    );
}

fn offline_and_live_agree(t1_s: f64, t2_s: f64, samples: u64) {
    let cfg = Config::preset("loopback").unwrap();
    let world = WorldParams::default();
    let dt_nominal = 1.0 / cfg.slave.rate_hz;
    let (model, _) = teleop_server::model::identify_sim_stage(&world, dt_nominal).unwrap();
    let start_position_m = 20e-6;

    // Offline: conditioning and parking happen in `new`.
    let mut offline = Teleop::new(&TeleopSetup {
        config: &cfg,
        world: &world,
        model: &model,
        t1_s,
        t2_s,
        start_position_m,
        park_s: 1.0,
        link: &LinkImpairment::default(),
    })
    .unwrap();
    let (dt_slave, dt_master) = offline.periods_s();
    assert_eq!(
        cfg.slave.rate_hz, cfg.master.rate_hz,
        "this harness runs the two loops in step"
    );
    let period_ns = ns(dt_slave);
    let link_period_ns = ns(1.0 / cfg.link.rate_hz);
    let session_start_ns = ns(offline.session_start_s());
    assert_eq!(session_start_ns % period_ns, 0);

    // Live: the same world, model and certified limits; the server parks
    // at the same place after the same conditioning cycle.
    let rtt_s = t1_s + t2_s;
    let certified = cfg.certified_delay_s(Some(rtt_s));
    let (stage, master) = world.build().unwrap();
    let site = SlaveSite::new(
        cfg.slave_site_params(certified),
        model.compensator(0.0).unwrap(),
    )
    .unwrap();
    let (master_tx, master_rx) = latest();
    let (cmd_tx, commands) = latest();
    let (hold_tx, operator) = latest();
    let (slave_tx, slave_out) = queue(STATE_QUEUE_DEPTH);
    let (snapshot_tx, snap_rx) = latest();
    let (final_tx, final_rx) = latest();
    let flags = Arc::new(LoopFlags::default());
    flags.peer_alive.store(true, Ordering::Relaxed);
    let mut params = SlaveLoopParams::new(cfg.clone());
    params.park_position_m = start_position_m;
    params.conditioning = Some(conditioning(conditioning_peak_v(&model, &world).unwrap()));
    let link_every = params.link_every;
    let server = SlaveLoop::new(
        params,
        site,
        stage,
        LoopIo {
            master_all: None,
            master_rx,
            commands,
            operator,
            slave_tx,
            snapshot_tx,
            final_tx,
            flags,
            record: None,
        },
    );
    let (slave_rx_tx, slave_rx) = latest();
    let (master_q_tx, master_out) = queue(STATE_QUEUE_DEPTH);
    let (client_snap_tx, client_snap_rx) = latest();
    let session = Arc::new(SessionCell::new(0, 0.0));
    let client = MasterLoop::new(
        MasterLoopParams {
            link_every: (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64,
            max_ticks: None,
            link_lost_fade_s: cfg.master.link_lost_fade_s,
        },
        MasterSite::new(cfg.master_site_params()).unwrap(),
        master,
        MasterIo {
            slave_all: None,
            slave_rx,
            master_tx: master_q_tx,
            snapshot_tx: client_snap_tx,
            stop: Arc::new(AtomicBool::new(false)),
            session: session.clone(),
            record: None,
        },
    );
    let mut live = Live {
        server,
        client,
        master_tx,
        cmd_tx,
        _hold_tx: hold_tx,
        slave_out,
        _snap_rx: snap_rx,
        _final_rx: final_rx,
        slave_rx_tx,
        master_out,
        _client_snap_rx: client_snap_rx,
        session,
        m2s: DelayChannel::new(ns(t1_s), link_period_ns),
        s2m: DelayChannel::new(ns(t2_s), link_period_ns),
        m2s_seen: None,
        s2m_seen: None,
        master_pending: None,
        slave_pending: None,
        rtt_s,
    };
    // The server's link ticks fall one sample before each link instant.
    let before_link = (session_start_ns / period_ns + link_every - 1) % link_every;
    let server_index_offset = (link_every - before_link) % link_every;
    let server_tick = |live: &mut Live, t_ns: u64| {
        let k = t_ns / period_ns;
        let t = t_ns as f64 * 1e-9;
        live.server.tick(&Tick {
            index: k + server_index_offset,
            deadline_s: t,
            now_s: t,
            period_s: dt_slave,
            dt_s: dt_slave,
        });
        while let Some(s) = live.slave_out.pop() {
            live.slave_pending = Some(s);
        }
    };

    // The stage alone: conditioning and parking, until the session.
    let mut t_ns = 0;
    while t_ns < session_start_ns {
        server_tick(&mut live, t_ns);
        t_ns += period_ns;
    }
    let (x_off, x_live) = (
        offline.stage().truth().position_m,
        live.server.stage().truth().position_m,
    );
    assert_eq!(x_off, x_live, "parked at different places");
    assert_eq!(
        live.server.last_snapshot().unwrap().state,
        ServerState::Idle
    );

    // The handshake is accepted now: the client sends for the token, the
    // server engages on its first state.
    live.session.set(TOKEN, cfg.watchdog_s(certified));
    live.cmd_tx.write(EngageCommand {
        token: TOKEN,
        limits: cfg.supervisor_params(certified),
        accepted_at_s: t_ns as f64 * 1e-9,
    });
    let mut engaged_at = None;
    let mut rendered_peak_n = 0.0f64;
    for k in 0..samples {
        let t = t_ns as f64 * 1e-9;
        // The client's tick, with what the link has brought it.
        live.s2m.receive(t_ns);
        if live.s2m.latest_arrival_ns() != live.s2m_seen {
            live.s2m_seen = live.s2m.latest_arrival_ns();
            if let Some(msg) = live.s2m.receive(t_ns) {
                live.slave_rx_tx.write(Received {
                    msg,
                    received_at_s: live.s2m_seen.unwrap() as f64 * 1e-9,
                    rtt_s: Some(live.rtt_s),
                });
            }
        }
        live.client.tick(&Tick {
            index: k,
            deadline_s: t,
            now_s: t,
            period_s: dt_master,
            dt_s: dt_master,
        });
        while let Some(m) = live.master_out.pop() {
            live.master_pending = Some(m);
        }
        // The link instant.
        if (t_ns - session_start_ns).is_multiple_of(link_period_ns) {
            if let Some(m) = live.master_pending.take() {
                live.m2s.send(t_ns, m);
            }
            if let Some(s) = live.slave_pending.take() {
                live.s2m.send(t_ns, s);
            }
        }
        // The server's tick, with what the link has brought it.
        live.m2s.receive(t_ns);
        if live.m2s.latest_arrival_ns() != live.m2s_seen {
            live.m2s_seen = live.m2s.latest_arrival_ns();
            if let Some(msg) = live.m2s.receive(t_ns) {
                live.master_tx.write(Received {
                    msg,
                    received_at_s: live.m2s_seen.unwrap() as f64 * 1e-9,
                    rtt_s: Some(live.rtt_s),
                });
            }
        }
        // The record's true position is the stage's at the sample, before
        // the tick's voltage advances it.
        let true_position_live_m = live.server.stage().truth().position_m;
        server_tick(&mut live, t_ns);

        // The offline step of the same instant.
        let smp = offline.step();
        let row = smp.row;
        let srv = *live.server.last_snapshot().unwrap();
        let cli = *live.client.snapshot();
        assert_eq!(row.state, Some(code(srv.state)), "sample {k}: state");
        check_same(
            "voltage",
            k,
            row.voltage_v.unwrap(),
            live.server.voltage_v(),
        );
        check_same(
            "reference",
            k,
            row.slave_reference_m.unwrap(),
            srv.reference_m,
        );
        check_same("position", k, row.slave_position_m.unwrap(), srv.position_m);
        check_same("Fe", k, row.fe_n.unwrap(), srv.force_n);
        check_same("theta", k, row.master_angle_rad.unwrap(), cli.theta_rad);
        check_same("Fh", k, row.fh_n.unwrap(), cli.operator_force_n);
        check_same(
            "kf Fe rendered",
            k,
            row.kf_fe_received_n.unwrap(),
            cli.reflected_force_n,
        );
        check_same(
            "true position",
            k,
            row.true_position_m.unwrap(),
            true_position_live_m,
        );
        rendered_peak_n = rendered_peak_n.max(cli.reflected_force_n.abs());
        if engaged_at.is_none() && srv.state == ServerState::Engaged {
            engaged_at = Some(k);
        }
        t_ns += period_ns;
    }
    // The comparison covered a session, not two idle stages.
    let engaged_at = engaged_at.expect("never engaged");
    assert!(
        engaged_at as f64 * dt_slave <= t1_s + 2.0 / cfg.link.rate_hz,
        "engaged at sample {engaged_at}"
    );
    let srv = *live.server.last_snapshot().unwrap();
    assert_eq!(srv.state, ServerState::Engaged);
    assert!(srv.session.master.messages > 100, "{:?}", srv.session);
    let cli = *live.client.snapshot();
    assert!(cli.slave.messages > 100, "{cli:?}");
    assert!(rendered_peak_n > 0.0, "no force was ever rendered");
}

#[test]
fn offline_step_and_live_ticks_agree_without_delay() {
    offline_and_live_agree(0.0, 0.0, 20_000);
}

#[test]
fn offline_step_and_live_ticks_agree_with_delays() {
    offline_and_live_agree(0.7e-3, 0.4e-3, 20_000);
}
