//! Message round trip through the project's own path against a raw Zenoh
//! ping-pong of the same payload sizes, in the same run, with the same
//! process layout and Zenoh configuration.
//!
//! Two processes on loopback: this binary (ping, listens on
//! tcp/127.0.0.1:<port>) re-executes itself as the pong side (connects to
//! it); both are peers without multicast scouting (net/src/zenoh_opts.rs),
//! both run a multi-thread tokio runtime with the default worker count.
//! The variants run interleaved, round after round, so a noisy neighbour
//! hits them alike:
//!
//! - `raw`: zenoh put of the encoded MasterState size; the pong's callback
//!   puts a SlaveState-sized reply at once; the ping task waits on the
//!   subscriber's default FIFO. Publishers as the project's state
//!   publishers: express, RealTime, Drop.
//! - `raw-default`: the same with zenoh's default QoS (express off, Data).
//! - `project`: `Encoder` + `StatePublisher::send`; `declare_state_subscriber`
//!   (decode, validate, sequence filter, latest-value handoff); the pong
//!   looks at the handoff every 100 us as a 10 kHz loop does, builds a
//!   SlaveState with `HeaderBuilder` and sends it the same way; the ping
//!   looks at its handoff as often.
//! - `project-pump`: as `project`, but the pong replies the way the loops
//!   do: it pushes the reply into a queue that
//!   `StatePublisher::spawn_pump_queue` sends, polling as the live pumps
//!   do at the presets' 1 kHz link (`pump_poll_s`: every 100 us; one more
//!   thread hop).
//!
//! Round trip = ping task clock after the reply is in its hands minus before
//! the put.
//!
//!   cargo bench -p teleop-net --bench rtt -- [--n 4000] [--rounds 5] [--port 17461]
//!   cargo bench -p teleop-net --bench rtt -- --test      (smoke: a few exchanges)

#[path = "support/mod.rs"]
mod support;

use std::sync::Arc;
use std::time::Duration;
use support::{flag, has, quantile};
use teleop_common::protocol::auth::{SessionKey, TAG_BYTES};
use teleop_common::protocol::codec::encode_to_vec;
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{MasterState, PortEnergy, ServerState, SlaveState};
use teleop_net::handoff::{queue, LatestReader};
use teleop_net::pubsub::{declare_state_subscriber, wait_for_subscribers, StatePublisher};
use teleop_net::session_keys::SessionKeys;
use teleop_net::{open_session, MonotonicClock};
use zenoh::qos::{CongestionControl, Priority};
use zenoh::Wait;

/// Both processes hold this session's key, as the two sites do after a
/// handshake: the project's path tags and checks every message.
fn bench_keys() -> Arc<SessionKeys> {
    SessionKeys::keyed(0x5EED_0001, &SessionKey::from_bytes([0x5E; 32]), 1e5)
}

const REPLY_TIMEOUT: Duration = Duration::from_millis(200);
/// The loops read their handoffs once a tick (10 kHz): the bench's readers
/// look as often, on the real clock.
const LOOP_PERIOD: Duration = Duration::from_micros(100);
/// The presets' link rate: the pump polls as the live sites' pumps do.
const LINK_RATE_HZ: f64 = 1000.0;
const KEY_QUIT: &str = "bench/rtt/quit";

#[derive(Clone, Copy, Debug, PartialEq)]
enum Variant {
    Raw,
    RawDefault,
    Project,
    ProjectPump,
}

impl Variant {
    const ALL: [Variant; 4] = [
        Variant::Raw,
        Variant::RawDefault,
        Variant::Project,
        Variant::ProjectPump,
    ];
    fn name(self) -> &'static str {
        match self {
            Variant::Raw => "raw",
            Variant::RawDefault => "raw-default",
            Variant::Project => "project",
            Variant::ProjectPump => "project-pump",
        }
    }
    /// (ping key, pong key)
    fn keys(self) -> (&'static str, &'static str) {
        match self {
            Variant::Raw => ("bench/rtt/raw/ping", "bench/rtt/raw/pong"),
            Variant::RawDefault => ("bench/rtt/raw0/ping", "bench/rtt/raw0/pong"),
            Variant::Project => ("bench/rtt/proj/m", "bench/rtt/proj/s"),
            Variant::ProjectPump => ("bench/rtt/pump/m", "bench/rtt/pump/s"),
        }
    }
}

fn master_state(h: &mut HeaderBuilder, now_s: f64, k: u64) -> MasterState {
    let x = (k % 1000) as f64 * 1e-3;
    MasterState {
        header: h.next(now_s),
        session_token: 0x5EED_0001,
        energy: PortEnergy::default(),
        theta_rad: 0.5 + x,
        theta_dot_rad_s: -0.25 + x,
        theta_ddot_rad_s2: 12.5 + x,
        operator_force_n: 0.125 + x,
    }
}

fn slave_state(h: &mut HeaderBuilder, now_s: f64, m: &MasterState) -> SlaveState {
    SlaveState {
        header: h.next(now_s),
        session_token: m.session_token,
        energy: PortEnergy::default(),
        position_m: 50e-6 + 1e-9 * m.theta_rad,
        reference_m: 50.1e-6,
        force_n: 1.5e-3,
        voltage_v: 42.25,
        sliding_s: 1e-4,
        pest_n: 0.75,
        server_state: ServerState::Engaged,
        hold_cause: None,
    }
}

/// Encoded sizes [bytes] of typical state messages (what the raw variants send).
fn payload_sizes() -> (usize, usize) {
    let mut h = HeaderBuilder::new().with_unix_offset(Some(1.8e9)); // wall stamps, as the live sites send them
    h.on_peer_message(&h.clone().next(1234.5), 1234.5);
    let m = master_state(&mut h, 1234.5678, 7);
    let s = slave_state(&mut h, 1234.5679, &m);
    (
        // What the project puts: the message and its tag.
        encode_to_vec(&m).expect("valid").len() + TAG_BYTES,
        encode_to_vec(&s).expect("valid").len() + TAG_BYTES,
    )
}

fn runtime() -> tokio::runtime::Runtime {
    tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime")
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let port: u16 = flag(&args, "--port", 17461);
    if std::env::var(support::ROLE_ENV).as_deref() == Ok("pong") {
        runtime().block_on(pong(port));
        return;
    }
    let smoke = has(&args, "--test");
    let n: usize = flag(&args, "--n", if smoke { 50 } else { 4000 });
    let rounds: usize = flag(&args, "--rounds", if smoke { 1 } else { 5 });
    let warmup = if smoke { 5 } else { 200 };
    runtime().block_on(ping(port, n, rounds, warmup));
}

async fn ping(port: u16, n: usize, rounds: usize, warmup: usize) {
    let (m_len, s_len) = payload_sizes();
    let session = open_session(&support::zenoh_listen(port))
        .await
        .unwrap_or_else(|e| panic!("ping session: {e:#}"));
    let clock = MonotonicClock::new();

    // Raw publishers and subscribers (FIFO handler, zenoh's default).
    let mut raw = Vec::new();
    for v in [Variant::Raw, Variant::RawDefault] {
        let (kp, ks) = v.keys();
        let mut b = session.declare_publisher(kp);
        if v == Variant::Raw {
            b = b
                .express(true)
                .priority(Priority::RealTime)
                .congestion_control(CongestionControl::Drop);
        }
        let publisher = b.await.expect("raw publisher");
        let sub = session
            .declare_subscriber(ks)
            .await
            .expect("raw subscriber");
        raw.push((v, publisher, sub));
    }
    // Project publishers and subscribers.
    let mut proj = Vec::new();
    let keys = bench_keys();
    for v in [Variant::Project, Variant::ProjectPump] {
        let (km, ks) = v.keys();
        let publisher = StatePublisher::declare(&session, km, keys.clone())
            .await
            .expect("state publisher");
        let (sub, rx) =
            declare_state_subscriber::<SlaveState, _>(&session, ks, clock, keys.clone())
                .await
                .expect("state subscriber");
        proj.push((v, publisher, sub, rx));
    }
    let quit = session.declare_publisher(KEY_QUIT).await.expect("quit");

    let child = support::spawn_peer("pong", &["--port".into(), port.to_string()]);
    for (_, p, _) in &raw {
        assert!(
            wait_for_subscribers(p, Duration::from_secs(20))
                .await
                .unwrap(),
            "the pong never subscribed"
        );
    }
    for (_, p, _, _) in &proj {
        assert!(
            wait_for_subscribers(p.publisher(), Duration::from_secs(20))
                .await
                .unwrap(),
            "the pong never subscribed"
        );
    }

    let mut samples: Vec<(Variant, Vec<f64>, u64)> =
        Variant::ALL.iter().map(|v| (*v, Vec::new(), 0)).collect();
    let mut header = HeaderBuilder::new().with_unix_offset(Some(1.8e9)); // wall stamps, as the live sites send them
    let mut k: u64 = 0;
    for round in 0..rounds {
        for v in Variant::ALL {
            let slot = samples.iter_mut().find(|s| s.0 == v).unwrap();
            for i in 0..(n + if round == 0 { warmup } else { 0 }) {
                k += 1;
                let rtt = match v {
                    Variant::Raw | Variant::RawDefault => {
                        let (_, p, sub) = raw.iter().find(|r| r.0 == v).unwrap();
                        let mut buf = vec![0u8; m_len];
                        buf[..8].copy_from_slice(&k.to_le_bytes());
                        let t0 = clock.now_s();
                        p.put(buf).await.expect("raw put");
                        loop {
                            match tokio::time::timeout(REPLY_TIMEOUT, sub.recv_async()).await {
                                Ok(Ok(s)) => {
                                    let b = s.payload().to_bytes();
                                    if b.len() >= 8 && b[..8] == k.to_le_bytes() {
                                        break Some(clock.now_s() - t0);
                                    }
                                }
                                Ok(Err(_)) => panic!("raw subscriber closed"),
                                Err(_) => break None,
                            }
                        }
                    }
                    Variant::Project | Variant::ProjectPump => {
                        let (_, p, _, rx) = proj.iter_mut().find(|r| r.0 == v).unwrap();
                        let t0 = clock.now_s();
                        let m = master_state(&mut header, t0, k);
                        p.send(&m).await.expect("state send");
                        let deadline = std::time::Instant::now() + REPLY_TIMEOUT;
                        loop {
                            if rx
                                .take_new()
                                .is_some_and(|r| r.msg.header.echo_peer_sent_at_s == Some(t0))
                            {
                                break Some(clock.now_s() - t0);
                            }
                            if std::time::Instant::now() >= deadline {
                                break None;
                            }
                            // As a loop: blocking this task's worker is
                            // what a loop thread would do; zenoh runs on
                            // its own threads.
                            std::thread::sleep(LOOP_PERIOD);
                        }
                    }
                };
                let counted = round > 0 || i >= warmup;
                match rtt {
                    Some(r) if counted => slot.1.push(r),
                    None if counted => slot.2 += 1,
                    _ => {}
                }
            }
        }
    }
    let _ = quit.put("bye").await;
    drop(session);
    support::reap(child, Duration::from_secs(3));

    println!(
        "rtt: payload {m_len} B ping (MasterState) / {s_len} B pong (SlaveState); \
         {rounds} interleaved rounds x {n} exchanges per variant"
    );
    println!(
        "{:<14} {:>7} {:>6} {:>9} {:>9} {:>9} {:>9} {:>9}",
        "variant", "n", "lost", "p50_us", "p90_us", "p99_us", "p99.9_us", "max_us"
    );
    let mut p = std::collections::HashMap::new();
    for (v, s, lost) in &mut samples {
        s.sort_by(|a, b| a.total_cmp(b));
        let q = |x| quantile(s, x) * 1e6;
        println!(
            "{:<14} {:>7} {:>6} {:>9.1} {:>9.1} {:>9.1} {:>9.1} {:>9.1}",
            v.name(),
            s.len(),
            lost,
            q(0.5),
            q(0.9),
            q(0.99),
            q(0.999),
            s.last().map_or(f64::NAN, |x| x * 1e6)
        );
        p.insert(v.name(), (q(0.5), q(0.99)));
    }
    for v in ["project", "project-pump"] {
        let (a, b) = (p[v], p["raw"]);
        println!(
            "ratio {v}/raw: p50 {:.2}x, p99 {:.2}x (target <= 1.25x)",
            a.0 / b.0,
            a.1 / b.1
        );
    }
}

async fn pong(port: u16) {
    let (_, s_len) = payload_sizes();
    let session = open_session(&support::zenoh_connect(port))
        .await
        .unwrap_or_else(|e| panic!("pong session: {e:#}"));
    let clock = MonotonicClock::new();

    // Publishers first, matched before the subscribers exist, so that the
    // ping's matching status means both directions are ready.
    let mut raw_pubs = Vec::new();
    for v in [Variant::Raw, Variant::RawDefault] {
        let mut b = session.declare_publisher(v.keys().1);
        if v == Variant::Raw {
            b = b
                .express(true)
                .priority(Priority::RealTime)
                .congestion_control(CongestionControl::Drop);
        }
        let p = b.await.expect("raw publisher");
        assert!(wait_for_subscribers(&p, Duration::from_secs(20))
            .await
            .unwrap());
        raw_pubs.push((v, Arc::new(p)));
    }
    let mut proj_pubs = Vec::new();
    let keys = bench_keys();
    for v in [Variant::Project, Variant::ProjectPump] {
        let p = StatePublisher::declare(&session, v.keys().1, keys.clone())
            .await
            .expect("state publisher");
        assert!(wait_for_subscribers(p.publisher(), Duration::from_secs(20))
            .await
            .unwrap());
        proj_pubs.push(p);
    }

    let mut keep = Vec::new();
    for (v, p) in raw_pubs {
        let sub = session
            .declare_subscriber(v.keys().0)
            .callback(move |sample| {
                let b = sample.payload().to_bytes();
                let mut out = vec![0u8; s_len];
                let n = b.len().min(8);
                out[..n].copy_from_slice(&b[..n]);
                let _ = p.put(out).wait();
            })
            .await
            .expect("raw subscriber");
        keep.push(sub);
    }
    let mut proj_pubs = proj_pubs.into_iter();
    let direct = proj_pubs.next().unwrap();
    let pumped = proj_pubs.next().unwrap();
    let (sub_direct, mut rx_direct) = declare_state_subscriber::<MasterState, _>(
        &session,
        Variant::Project.keys().0,
        clock,
        keys.clone(),
    )
    .await
    .expect("state subscriber");
    let (sub_pump, mut rx_pump) = declare_state_subscriber::<MasterState, _>(
        &session,
        Variant::ProjectPump.keys().0,
        clock,
        keys.clone(),
    )
    .await
    .expect("state subscriber");

    // project: look at the handoff as a loop does, reply with
    // StatePublisher::send.
    let quit_flag = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let quitting = quit_flag.clone();
    let t_direct = std::thread::spawn(move || {
        let mut publisher = direct;
        let mut h = HeaderBuilder::new().with_unix_offset(Some(1.8e9)); // wall stamps, as the live sites send them
        poll_like_a_loop(&mut rx_direct, &quitting, |r| {
            h.on_peer_message(&r.msg.header, r.received_at_s);
            let reply = slave_state(&mut h, clock.now_s(), &r.msg);
            let _ = publisher.send_now(&reply);
        });
    });
    // project-pump: look at the handoff as a loop does, push the reply into
    // a queue that the pump thread sends (the loops' path).
    let (mut tx, pump_rx) = queue::<SlaveState>(64);
    let pump = pumped
        .spawn_pump_queue(pump_rx, teleop_net::pubsub::pump_poll_s(LINK_RATE_HZ))
        .expect("pump thread");
    let quitting = quit_flag.clone();
    let t_pump = std::thread::spawn(move || {
        let mut h = HeaderBuilder::new().with_unix_offset(Some(1.8e9)); // wall stamps, as the live sites send them
        poll_like_a_loop(&mut rx_pump, &quitting, |r| {
            h.on_peer_message(&r.msg.header, r.received_at_s);
            tx.push(slave_state(&mut h, clock.now_s(), &r.msg));
        });
    });

    let quit = session.declare_subscriber(KEY_QUIT).await.expect("quit");
    let _ = quit.recv_async().await;
    quit_flag.store(true, std::sync::atomic::Ordering::Relaxed);
    let _ = t_direct.join();
    let _ = t_pump.join();
    let _ = pump.finish(Duration::from_secs(2)).await;
    drop((sub_direct, sub_pump, keep));
    let _ = session.close().await;
}

/// Hand every fresh message of `rx` to `f`, looking every [`LOOP_PERIOD`]
/// until `quit`.
fn poll_like_a_loop<T: Copy + Send>(
    rx: &mut LatestReader<T>,
    quit: &std::sync::atomic::AtomicBool,
    mut f: impl FnMut(T),
) {
    while !quit.load(std::sync::atomic::Ordering::Relaxed) {
        if let Some(r) = rx.take_new().copied() {
            f(r);
        }
        std::thread::sleep(LOOP_PERIOD);
    }
}
