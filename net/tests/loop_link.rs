//! The whole path as the server and the client will run it: a loop thread
//! on each side writes its state into a handoff, a pump thread publishes it,
//! the peer's subscriber callback hands the newest message to the peer's
//! loop thread, which echoes its header. Nothing here asserts timing (the
//! machine is shared); it asserts that the path works and prints figures.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use teleop_common::protocol::link::{HeaderBuilder, SampleWindow};
use teleop_common::protocol::*;
use teleop_net::handoff::latest;
use teleop_net::pubsub::*;
use teleop_net::rt_loop::{spawn_loop, Flow, LoopConfig};
use teleop_net::{open_session, MonotonicClock, ZenohArgs};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn two_loop_threads_exchange_state_at_link_rate() {
    let rate_hz = 10_000.0;
    let run_s = 1.0;
    let token = 77;
    let listen = format!("tcp/127.0.0.1:{}", free_port());
    let server = open_session(&ZenohArgs::loopback(&[&listen], &[]))
        .await
        .unwrap();
    let client = open_session(&ZenohArgs::loopback(&[], &[&listen]))
        .await
        .unwrap();
    let keys = Keys::new("loop-link").unwrap();
    let clock = MonotonicClock::new();

    // Each site holds the session's key, as after a handshake.
    let key = teleop_common::protocol::auth::SessionKey::from_bytes([0x77; 32]);
    let srv_keys = teleop_net::session_keys::SessionKeys::keyed(token, &key, rate_hz);
    let cli_keys = teleop_net::session_keys::SessionKeys::keyed(token, &key, rate_hz);
    let (srv_sub, mut srv_in) = declare_state_subscriber::<MasterState, _>(
        &server,
        &keys.master_state,
        clock,
        srv_keys.clone(),
    )
    .await
    .unwrap();
    let (cli_sub, mut cli_in) = declare_state_subscriber::<SlaveState, _>(
        &client,
        &keys.slave_state,
        clock,
        cli_keys.clone(),
    )
    .await
    .unwrap();
    let srv_pub = StatePublisher::declare(&server, &keys.slave_state, srv_keys)
        .await
        .unwrap();
    let cli_pub = StatePublisher::declare(&client, &keys.master_state, cli_keys)
        .await
        .unwrap();
    assert!(
        wait_for_subscribers(srv_pub.publisher(), Duration::from_secs(5))
            .await
            .unwrap()
    );
    assert!(
        wait_for_subscribers(cli_pub.publisher(), Duration::from_secs(5))
            .await
            .unwrap()
    );
    let (mut srv_out, srv_out_rx) = latest::<SlaveState>();
    let (mut cli_out, cli_out_rx) = latest::<MasterState>();
    let srv_sent = srv_pub.counters();
    let cli_sent = cli_pub.counters();
    let srv_pump = srv_pub.spawn_pump(srv_out_rx, 1.0 / rate_hz).unwrap();
    let cli_pump = cli_pub.spawn_pump(cli_out_rx, 1.0 / rate_hz).unwrap();

    // Server loop: follow the newest master state, echo it.
    let ticks = (rate_hz * run_s) as u64;
    let srv_fresh = Arc::new(AtomicU64::new(0));
    let sf = srv_fresh.clone();
    let mut srv_hb = HeaderBuilder::new();
    let srv_loop = spawn_loop(
        LoopConfig::new("server-loop", 1.0 / rate_hz),
        clock,
        move |tick| {
            if let Some(r) = srv_in.take_new() {
                srv_hb.on_peer_message(&r.msg.header, r.received_at_s);
                sf.fetch_add(1, Ordering::Relaxed);
            }
            let header = srv_hb.next(tick.now_s);
            let x = srv_in.latest().map_or(0.0, |r| r.msg.theta_rad * 1e-5);
            srv_out.write(SlaveState {
                header,
                session_token: token,
                energy: PortEnergy::default(),
                position_m: x,
                reference_m: x,
                force_n: 0.0,
                voltage_v: 0.0,
                sliding_s: 0.0,
                pest_n: 0.0,
                server_state: ServerState::Engaged,
                hold_cause: None,
            });
            if tick.index + 1 >= ticks {
                Flow::Stop
            } else {
                Flow::Continue
            }
        },
    )
    .unwrap();

    // Client loop: send the handle state, collect round trips.
    let mut cli_hb = HeaderBuilder::new();
    let mut rtts = SampleWindow::new(ticks as usize);
    let cli_loop = spawn_loop(
        LoopConfig::new("client-loop", 1.0 / rate_hz),
        clock,
        move |tick| {
            if let Some(r) = cli_in.take_new() {
                cli_hb.on_peer_message(&r.msg.header, r.received_at_s);
                if let Some(rtt) = r.rtt_s {
                    rtts.record(rtt);
                }
            }
            let header = cli_hb.next(tick.now_s);
            cli_out.write(MasterState {
                header,
                session_token: token,
                energy: PortEnergy::default(),
                theta_rad: (tick.now_s * 3.0).sin(),
                theta_dot_rad_s: 0.0,
                theta_ddot_rad_s2: 0.0,
                operator_force_n: 0.0,
            });
            if tick.index + 1 >= ticks {
                let w = &mut rtts;
                println!(
                    "loop-to-loop round trip ({} samples): p50 {:.1} us, p99 {:.1} us",
                    w.len(),
                    w.quantile(0.5).unwrap_or(f64::NAN) * 1e6,
                    w.quantile(0.99).unwrap_or(f64::NAN) * 1e6
                );
                Flow::Stop
            } else {
                Flow::Continue
            }
        },
    )
    .unwrap();

    let srv_report = tokio::task::spawn_blocking(move || srv_loop.join())
        .await
        .unwrap()
        .unwrap();
    let cli_report = tokio::task::spawn_blocking(move || cli_loop.join())
        .await
        .unwrap()
        .unwrap();
    // Loops ended: their writers are gone, so the pumps end.
    let srv_pumped = srv_pump.finish(Duration::from_secs(10)).await.unwrap();
    let cli_pumped = cli_pump.finish(Duration::from_secs(10)).await.unwrap();
    println!("pumps: client {cli_pumped:?}, server {srv_pumped:?}");
    tokio::time::sleep(Duration::from_millis(50)).await;

    let now = clock.now_s();
    let s = srv_sub.summary(now);
    let c = cli_sub.summary(now);
    for (name, r) in [("server", &srv_report), ("client", &cli_report)] {
        let t = &r.timing;
        println!(
            "{name} loop: {} ticks, period p50 {:.1} us p99 {:.1} us p99.9 {:.1} us max {:.1} us, overruns {}",
            t.ticks,
            t.period_p50_s.unwrap() * 1e6,
            t.period_p99_s.unwrap() * 1e6,
            t.period_p999_s.unwrap() * 1e6,
            t.period_max_s.unwrap() * 1e6,
            t.overruns
        );
    }
    println!(
        "master->slave: sent {} accepted {} lost {} rate {:?} Hz; slave->master: sent {} accepted {} lost {}; \
         server loop took {} fresh",
        cli_sent.sent.load(Ordering::Relaxed),
        s.accepted,
        s.lost,
        s.rate_hz.map(|r| r.round()),
        srv_sent.sent.load(Ordering::Relaxed),
        c.accepted,
        c.lost,
        srv_fresh.load(Ordering::Relaxed)
    );
    assert_eq!(srv_report.timing.ticks, ticks);
    assert_eq!(cli_report.timing.ticks, ticks);
    assert_eq!((s.rejected, s.foreign, c.rejected, c.foreign), (0, 0, 0, 0));
    assert!(s.accepted > 0 && c.accepted > 0);
    // Every value the loop wrote was sent or superseded in the handoff.
    assert_eq!(cli_pumped.written, ticks);
    assert_eq!(cli_pumped.sent + cli_pumped.superseded, ticks);
    // The state streams use CongestionControl::Drop, so a loaded machine may
    // drop a few at the writer: nothing arrives that was not sent, and
    // nearly all that was sent arrives.
    for (what, accepted, sent) in [
        ("master->slave", s.accepted, cli_pumped.sent),
        ("slave->master", c.accepted, srv_pumped.sent),
    ] {
        assert!(
            accepted <= sent,
            "{what}: accepted {accepted} > sent {sent}"
        );
        // Half, not 90 %: a 2-core machine running other tests has dropped
        // 12 % here (6639 of 7510); the test is about the exchange, not
        // about the loss a loaded machine causes (PERFORMANCE.md measures it).
        assert!(
            accepted as f64 >= 0.5 * sent as f64,
            "{what}: accepted only {accepted} of {sent}"
        );
    }
    assert!(s.lost <= cli_pumped.superseded + (cli_pumped.sent - s.accepted));
    assert!(c.rtt_p50_s.is_some() && s.rtt_p50_s.is_some());
}
