//! The master loop's watch on the slave stream (DESIGN eqs. 10.11-10.12),
//! tick by tick on an injected clock: the real `MasterLoop` on the
//! simulated handle and hand, slave states at the link rate carrying a
//! force, then none. The rendered force follows the reflected one while
//! the stream lives, fades linearly to zero from one watchdog after the
//! last state, and stays zero (the handle only damped) until a new session.
//!
//!   cargo test -p teleop-client --release --test stream_watch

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
use teleop_net::handoff::{latest, queue, LatestWriter};
use teleop_net::pubsub::{Received, STATE_QUEUE_DEPTH};
use teleop_net::rt_loop::Tick;

#[test]
fn a_silent_stream_fades_the_force_out_after_the_watchdog_and_a_new_session_restores_it() {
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
    let (snapshot_tx, _snap_rx) = latest::<ClientSnapshot>();
    let watchdog_s = 0.02;
    let fade_s = cfg.master.link_lost_fade_s;
    let session = Arc::new(SessionCell::new(7, watchdog_s));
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
        link_lost_fade_s: fade_s,
    };
    let mut lp = MasterLoop::new(params, site, device, io);
    let period = 1.0 / cfg.master.rate_hz;
    let mut k = 0u64;
    let mut tick = |lp: &mut MasterLoop<_>, k: &mut u64| {
        let t = *k as f64 * period;
        lp.tick(&Tick {
            index: *k,
            deadline_s: t,
            now_s: t,
            period_s: period,
            dt_s: period,
        });
        *k += 1;
        while master_rx.pop().is_some() {}
        *lp.snapshot()
    };
    let mut h = HeaderBuilder::new();
    let mut slave = |tx: &mut LatestWriter<Received<SlaveState>>, t: f64, token: u64| {
        tx.write(Received {
            msg: SlaveState {
                header: h.next(t),
                session_token: token,
                energy: PortEnergy::default(),
                position_m: 50e-6,
                reference_m: 50e-6,
                // 2 mN against the needle: kf times it at the handle.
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
    };

    // 1 s with the stream: the force is rendered as it is reflected.
    let mut last_state_s = 0.0;
    let mut s = ClientSnapshot::default();
    for i in 0..10_000u64 {
        if i.is_multiple_of(link_every) {
            last_state_s = k as f64 * period;
            slave(&mut slave_tx, last_state_s, 7);
        }
        s = tick(&mut lp, &mut k);
        assert!(s.link_lost.is_none(), "lost with a live stream at tick {i}");
        assert_eq!(s.rendered_force_n, s.reflected_force_n);
    }
    assert!(s.reflected_force_n.abs() > 1e-4, "{s:?}");
    let reflected = s.reflected_force_n;

    // Silent: live until the watchdog, then a linear fade to 0 over fade_s.
    let mut lost_at = None;
    let mut zero_at = None;
    let mut prev_gain = 1.0;
    for _ in 0..5_000u64 {
        let now = k as f64 * period;
        s = tick(&mut lp, &mut k);
        match s.link_lost {
            None => {
                assert!(now - last_state_s <= watchdog_s + period, "{now}");
                assert_eq!(s.rendered_force_n, s.reflected_force_n);
            }
            Some(l) => {
                let at = *lost_at.get_or_insert(now);
                assert_eq!(l.at_s, at);
                assert_eq!(l.watchdog_s, watchdog_s);
                assert!(l.why().contains("LINK LOST"), "{}", l.why());
                // The held force stays what the link last delivered; the
                // gain falls as eq. 10.12 says.
                assert!((s.reflected_force_n - reflected).abs() < 1e-9 * reflected.abs());
                let gain = s.rendered_force_n / s.reflected_force_n;
                let expect = (1.0 - (now - at) / fade_s).clamp(0.0, 1.0);
                assert!((gain - expect).abs() < 1e-9, "gain {gain} vs {expect}");
                assert!(gain <= prev_gain);
                prev_gain = gain;
                if gain == 0.0 && zero_at.is_none() {
                    zero_at = Some(now);
                }
            }
        }
    }
    let lost_at = lost_at.expect("the silence was never noticed");
    assert!(
        lost_at - last_state_s > watchdog_s && lost_at - last_state_s <= watchdog_s + 2.0 * period,
        "lost {} s after the last state",
        lost_at - last_state_s
    );
    let zero_at = zero_at.expect("the force never faded out");
    assert!((zero_at - lost_at - fade_s).abs() <= 1.5 * period);
    assert_eq!(s.rendered_force_n, 0.0);

    // States coming back do not restore the force...
    for i in 0..1000u64 {
        if i.is_multiple_of(link_every) {
            slave(&mut slave_tx, k as f64 * period, 7);
        }
        s = tick(&mut lp, &mut k);
    }
    assert!(s.link_lost.is_some());
    assert_eq!(s.rendered_force_n, 0.0);
    // ...a new session does.
    session.set(8, watchdog_s);
    for i in 0..2000u64 {
        if i.is_multiple_of(link_every) {
            slave(&mut slave_tx, k as f64 * period, 8);
        }
        s = tick(&mut lp, &mut k);
    }
    assert!(s.link_lost.is_none(), "{s:?}");
    assert!(s.rendered_force_n.abs() > 1e-4);
    assert_eq!(s.rendered_force_n, s.reflected_force_n);
}
