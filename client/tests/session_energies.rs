//! The master loop and the passivity layer (DESIGN §13), tick by tick on
//! an injected clock: the slave's energies reach the layer only from
//! states of the session in force; each master state carries the handle
//! port's energies; a new session (a new Accept) counts both from zero.
//!
//!   cargo test -p teleop-client --release --test session_energies

use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use teleop_client::drivers::{self, DriverContext};
use teleop_client::master_loop::{
    ClientSnapshot, MasterIo, MasterLoop, MasterLoopParams, SessionCell,
};
use teleop_common::config::Config;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{MasterState, PortEnergy, ServerState, SlaveState};
use teleop_common::site::master::MasterSite;
use teleop_net::handoff::{latest, queue};
use teleop_net::pubsub::{Received, STATE_QUEUE_DEPTH};
use teleop_net::rt_loop::Tick;

#[test]
fn the_slaves_energies_count_from_the_session_in_force_only() {
    let cfg = Config::preset("loopback")
        .unwrap()
        .with_overrides(&["passivity.mode=tdpa".into()])
        .unwrap();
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
    let (snapshot_tx, _snap_rx) = latest::<ClientSnapshot>();
    let session = Arc::new(SessionCell::new(7, 0.05));
    let link_every = (cfg.master.rate_hz / cfg.link.rate_hz).round().max(1.0) as u64;
    let io = MasterIo {
        slave_all: None,
        slave_rx,
        master_tx,
        snapshot_tx,
        stop: Arc::new(AtomicBool::new(false)),
        session: session.clone(),
        record: None,
    };
    let params = MasterLoopParams {
        link_every,
        max_ticks: None,
        link_lost_fade_s: cfg.master.link_lost_fade_s,
    };
    let mut lp = MasterLoop::new(params, site, device, io);
    let period = 1.0 / cfg.master.rate_hz;
    let mut h = HeaderBuilder::new();
    let e = |in_j: f64| PortEnergy {
        in_j,
        out_j: 3.0 * in_j,
    };
    // `ticks` ticks with a slave state of `token` carrying `energy` every
    // link period (a 2 mN needle force, felt at the handle); the last
    // master state sent and the snapshot.
    let mut k = 0u64;
    let mut run = |lp: &mut MasterLoop<_>, ticks: u64, token: u64, energy: PortEnergy| {
        let mut sent = None;
        for _ in 0..ticks {
            let t = k as f64 * period;
            if k.is_multiple_of(link_every) {
                slave_tx.write(Received {
                    msg: SlaveState {
                        header: h.next(t),
                        session_token: token,
                        energy,
                        position_m: 50e-6,
                        reference_m: 50e-6,
                        force_n: 2e-3,
                        voltage_v: 40.0,
                        sliding_s: 0.0,
                        pest_n: 0.0,
                        server_state: ServerState::Engaged,
                        hold_cause: None,
                    },
                    received_at_s: t,
                    rtt_s: Some(300e-6),
                });
            }
            lp.tick(&Tick {
                index: k,
                deadline_s: t,
                now_s: t,
                period_s: period,
                dt_s: period,
            });
            k += 1;
            while let Some(m) = master_rx.pop() {
                sent = Some(m);
            }
        }
        (sent.expect("no master state sent"), *lp.snapshot())
    };

    // Session 7: the slave's energies are taken; the handle's go out.
    let (m, s) = run(&mut lp, 5000, 7, e(1e-3));
    let layer = s.passivity.expect("the layer is on");
    assert_eq!(layer.figures.peer, e(1e-3));
    assert!(layer.drift_m.is_none(), "no drift at the master");
    let own_7 = layer.figures.own;
    assert!(
        own_7.in_j + own_7.out_j > 0.0,
        "the 2 mN did no work: {own_7:?}"
    );
    assert!(m.energy.in_j <= own_7.in_j && m.energy.out_j <= own_7.out_j);
    // A state of another session, however large it claims, changes nothing.
    let (_, s) = run(&mut lp, 50, 6, e(1.0));
    assert_eq!(s.passivity.unwrap().figures.peer, e(1e-3));

    // Session 8: from zero, on both sides; the smaller energy of the new
    // session is the one held, not the old session's larger one.
    session.set(8, 0.05);
    let (m, s) = run(&mut lp, 1, 8, e(2e-4));
    assert_eq!(m.session_token, 8);
    assert!(
        m.energy.in_j < own_7.in_j || m.energy.out_j < own_7.out_j,
        "the new session's first state carries the old one's energies: {:?}",
        m.energy
    );
    assert_eq!(s.passivity.unwrap().figures.peer, e(2e-4));
    let (_, s) = run(&mut lp, 100, 8, e(2e-4));
    assert_eq!(s.passivity.unwrap().figures.peer, e(2e-4));
}
