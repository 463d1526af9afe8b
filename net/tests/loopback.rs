//! Two zenoh sessions in one process on loopback, wired the way the server
//! and the client will be: state streams through the pub/sub helpers into
//! the handoff, garbage rejected, liveliness loss seen, queries answered.

use std::sync::{Arc, Mutex};
use std::time::Duration;
use teleop_common::protocol::auth::{Authenticator, Domain, KeyShare, SessionKey};
use teleop_common::protocol::link::{HeaderBuilder, SampleWindow};
use teleop_common::protocol::*;
use teleop_net::pubsub::*;
use teleop_net::query::*;
use teleop_net::session_keys::SessionKeys;
use teleop_net::{open_session, MonotonicClock, ZenohArgs};
use zenoh::Session;

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// A server-like session listening on a fresh port and a client-like one
/// connected to it.
async fn pair() -> (Session, Session) {
    let port = free_port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let server = open_session(&ZenohArgs::loopback(&[&listen], &[]))
        .await
        .unwrap();
    let client = open_session(&ZenohArgs::loopback(&[], &[&listen]))
        .await
        .unwrap();
    (server, client)
}

fn master(header: Header, token: u64, theta: f64) -> MasterState {
    MasterState {
        header,
        session_token: token,
        energy: PortEnergy::default(),
        theta_rad: theta,
        theta_dot_rad_s: 0.0,
        theta_ddot_rad_s2: 0.0,
        operator_force_n: 0.5,
    }
}

fn slave(header: Header, token: u64, x: f64) -> SlaveState {
    SlaveState {
        header,
        session_token: token,
        energy: PortEnergy::default(),
        position_m: x,
        reference_m: x,
        force_n: 1e-3,
        voltage_v: 10.0,
        sliding_s: 0.0,
        pest_n: 0.0,
        server_state: ServerState::Engaged,
        hold_cause: None,
    }
}

async fn eventually(what: &str, timeout: Duration, mut cond: impl FnMut() -> bool) {
    let start = std::time::Instant::now();
    while !cond() {
        assert!(start.elapsed() < timeout, "timed out waiting for {what}");
        tokio::time::sleep(Duration::from_millis(2)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn state_streams_round_trip_through_the_handoff() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-rt").unwrap();
    let clock = MonotonicClock::new();
    let token = 0x5EED;

    let key = SessionKey::from_bytes([0x5E; 32]);
    let srv_keys = SessionKeys::keyed(token, &key, 1e4);
    let cli_keys = SessionKeys::keyed(token, &key, 1e4);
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
    let mut cli_pub = StatePublisher::declare(&client, &keys.master_state, cli_keys)
        .await
        .unwrap();
    let mut srv_pub = StatePublisher::declare(&server, &keys.slave_state, srv_keys)
        .await
        .unwrap();
    assert!(
        wait_for_subscribers(cli_pub.publisher(), Duration::from_secs(5))
            .await
            .unwrap()
    );
    assert!(
        wait_for_subscribers(srv_pub.publisher(), Duration::from_secs(5))
            .await
            .unwrap()
    );

    // The server echoes every master message it gets, as its loop would.
    let echo = tokio::spawn(async move {
        let mut hb = HeaderBuilder::new();
        let mut answered = 0u64;
        // The loop reads its handoff every tick; this echo looks every 1 ms.
        let mut poll = tokio::time::interval(Duration::from_millis(1));
        while srv_in.changed(&mut poll).await {
            let r = *srv_in.latest().unwrap();
            hb.on_peer_message(&r.msg.header, r.received_at_s);
            let reply = slave(hb.next(clock.now_s()), token, r.msg.theta_rad * 1e-5);
            srv_pub.send(&reply).await.unwrap();
            answered += 1;
            if r.msg.theta_rad < 0.0 {
                break; // end marker
            }
        }
        (answered, srv_sub)
    });

    let n = 2000;
    let mut hb = HeaderBuilder::new();
    let mut rtts = SampleWindow::new(n);
    let mut poll = tokio::time::interval(Duration::from_millis(1));
    for k in 0..n {
        let theta = 0.001 * (k + 1) as f64;
        cli_pub
            .send(&master(hb.next(clock.now_s()), token, theta))
            .await
            .unwrap();
        // Wait for the echo of this very message (one in flight at a time).
        let got = tokio::time::timeout(Duration::from_secs(2), async {
            loop {
                assert!(cli_in.changed(&mut poll).await);
                let r = *cli_in.latest().unwrap();
                if (r.msg.position_m - theta * 1e-5).abs() < 1e-15 {
                    break r;
                }
            }
        })
        .await
        .expect("echo within 2 s");
        hb.on_peer_message(&got.msg.header, got.received_at_s);
        rtts.record(got.rtt_s.expect("echo header present"));
    }
    cli_pub
        .send(&master(hb.next(clock.now_s()), token, -1.0))
        .await
        .unwrap();
    let (answered, srv_sub) = echo.await.unwrap();
    assert_eq!(answered, n as u64 + 1);

    let p50 = rtts.quantile(0.5).unwrap();
    let p99 = rtts.quantile(0.99).unwrap();
    println!(
        "in-process loopback round trip over {n} echoes: p50 {:.1} us, p99 {:.1} us, max {:.1} us",
        p50 * 1e6,
        p99 * 1e6,
        rtts.max().unwrap() * 1e6
    );
    assert!(p50 > 0.0 && p50 < 0.1, "p50 {p50}");

    let s = srv_sub.summary(clock.now_s());
    assert_eq!(s.rejected, 0);
    assert_eq!(s.foreign, 0);
    assert_eq!(s.lost, 0, "{s:?}");
    assert_eq!(s.accepted, n as u64 + 1);
    eventually("the last echo", Duration::from_secs(5), || {
        cli_sub.summary(clock.now_s()).accepted == answered
    })
    .await;
    let c = cli_sub.summary(clock.now_s());
    assert!(c.rtt_p50_s.is_some());
}

/// A bare publisher on the master-state key, its subscriber matched:
/// what a third party on the network (or a test) puts frames with.
async fn raw_master_publisher(client: &Session, keys: &Keys) -> zenoh::pubsub::Publisher<'static> {
    let raw = client
        .declare_publisher(keys.master_state.clone())
        .await
        .unwrap();
    assert!(wait_for_subscribers(&raw, Duration::from_secs(5))
        .await
        .unwrap());
    raw
}

/// Over a reordering link most messages come after a newer one: the
/// loop's handoff drops them (a latest-value stream never goes back), the
/// playout's tap keeps them for their send time; a duplicate goes nowhere.
#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn out_of_order_messages_reach_the_tap_and_not_the_handoff() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-reorder").unwrap();
    let clock = MonotonicClock::new();
    let k = SessionKey::from_bytes([3; 32]);
    let a = Authenticator::new(&k);
    let (sub, mut inbox) = declare_state_subscriber::<MasterState, _>(
        &server,
        &keys.master_state,
        clock,
        SessionKeys::keyed(3, &k, 1e4),
    )
    .await
    .unwrap();
    let mut tap = sub.tap(PLAYOUT_TAP_DEPTH);
    let raw = raw_master_publisher(&client, &keys).await;
    let mut hb = HeaderBuilder::new();
    let frames: Vec<Vec<u8>> = (0..3)
        .map(|i| {
            let m = master(hb.next(1.0 + 0.001 * i as f64), 3, i as f64);
            a.seal_to_vec(Domain::MasterState, &encode_to_vec(&m).unwrap())
        })
        .collect();
    // Sent 0, 1, 2; arriving 0, 2, 1, then 1 again.
    for i in [0, 2, 1, 1] {
        raw.put(frames[i].clone()).await.unwrap();
    }
    eventually("the four messages", Duration::from_secs(5), || {
        sub.summary(clock.now_s()).received == 4
    })
    .await;
    let s = sub.summary(clock.now_s());
    assert_eq!((s.accepted, s.late, s.duplicate), (2, 1, 1), "{s:?}");
    assert_eq!(inbox.latest().unwrap().msg.theta_rad, 2.0);
    let mut tapped = Vec::new();
    while let Some(r) = tap.pop() {
        tapped.push(r.msg.theta_rad);
    }
    assert_eq!(tapped, vec![0.0, 2.0, 1.0], "the tap, in arrival order");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn garbage_forgeries_and_foreign_sessions_are_counted_not_used() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-garbage").unwrap();
    let clock = MonotonicClock::new();
    // Session 7 is current, session 6 the one before; 9 is a stranger's.
    let k6 = SessionKey::from_bytes([6; 32]);
    let k7 = SessionKey::from_bytes([7; 32]);
    let site = SessionKeys::keyed(6, &k6, 1e4);
    site.install(7, &k7, 1e4);
    let (a6, a7) = (Authenticator::new(&k6), Authenticator::new(&k7));
    let a9 = Authenticator::new(&SessionKey::from_bytes([9; 32]));
    let (sub, mut inbox) =
        declare_state_subscriber::<MasterState, _>(&server, &keys.master_state, clock, site)
            .await
            .unwrap();
    let raw = raw_master_publisher(&client, &keys).await;
    let seal = |a: &Authenticator, bytes: &[u8]| a.seal_to_vec(Domain::MasterState, bytes);

    // Noise; a good frame truncated; an unsealed message with the right
    // token (what a listener can make); a stranger's key; a slave-state tag
    // on master-state bytes: all forged. A NaN sealed with the session's
    // key: rejected. Session 6's message: foreign.
    let mut hb = HeaderBuilder::new();
    let bytes = encode_to_vec(&master(hb.next(1.0), 7, 0.25)).unwrap();
    let good = seal(&a7, &bytes);
    raw.put(vec![0xFFu8; 300]).await.unwrap();
    raw.put(&good[..good.len() - 3]).await.unwrap();
    raw.put(bytes.clone()).await.unwrap();
    raw.put(seal(&a9, &bytes)).await.unwrap();
    raw.put(a7.seal_to_vec(Domain::SlaveState, &bytes))
        .await
        .unwrap();
    let mut nan = bytes.clone();
    // theta_rad is the f64 right after the header and the token varint:
    // overwrite the last 8+8+8+8 bytes' first f64 with a NaN pattern.
    let at = nan.len() - 32;
    nan[at..at + 8].copy_from_slice(&f64::NAN.to_le_bytes());
    raw.put(seal(&a7, &nan)).await.unwrap();
    raw.put(seal(
        &a6,
        &encode_to_vec(&master(hb.next(1.1), 6, 0.5)).unwrap(),
    ))
    .await
    .unwrap();
    // An oversize payload: refused before it is copied.
    raw.put(vec![
        0u8;
        teleop_common::protocol::codec::MAX_FRAME_BYTES + 1
    ])
    .await
    .unwrap();
    eventually("the eight bad payloads", Duration::from_secs(5), || {
        sub.summary(clock.now_s()).received == 8
    })
    .await;
    assert!(!inbox.has_new(), "a bad payload reached the handoff");
    let s = sub.summary(clock.now_s());
    assert_eq!(
        (s.forged, s.rejected, s.foreign, s.accepted),
        (5, 2, 1, 0),
        "{s:?}"
    );
    assert_eq!(
        s.rtt_last_s, None,
        "nothing unauthentic enters the statistics"
    );
    raw.put(good.clone()).await.unwrap();

    eventually("the good message", Duration::from_secs(5), || {
        inbox.has_new()
    })
    .await;
    let r = *inbox.latest().unwrap();
    assert_eq!(r.msg.theta_rad, 0.25);
    // A replay of the good one is dropped by the sequence filter; one
    // authentic message u64::MAX ahead would stall the stream: refused.
    raw.put(good).await.unwrap();
    let mut far = master(hb.next(1.2), 7, 0.75);
    far.header.seq = u64::MAX;
    raw.put(seal(&a7, &encode_to_vec(&far).unwrap()))
        .await
        .unwrap();
    let next = seal(&a7, &encode_to_vec(&master(hb.next(1.3), 7, 1.0)).unwrap());
    raw.put(next).await.unwrap();
    eventually(
        "the replay, the jump and the next",
        Duration::from_secs(5),
        || sub.summary(clock.now_s()).received == 12,
    )
    .await;
    let s = sub.summary(clock.now_s());
    assert_eq!(
        (s.duplicate, s.too_far_ahead, s.accepted),
        (1, 1, 2),
        "{s:?}"
    );
    assert_eq!(
        inbox.latest().unwrap().msg.theta_rad,
        1.0,
        "the stream went on"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn liveliness_loss_is_seen_for_undeclare_and_for_a_closed_session() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-alive").unwrap();
    let events = Arc::new(Mutex::new(Vec::<Liveness>::new()));
    let ev = events.clone();
    let _watch = watch_liveliness(&server, &keys.alive_client_any, move |e| {
        ev.lock().unwrap().push(e)
    })
    .await
    .unwrap();
    let key = keys.alive_client("op-1").unwrap();
    let has = |e: &Liveness| events.lock().unwrap().contains(e);

    let token = declare_alive_token(&client, &key).await.unwrap();
    eventually("token alive", Duration::from_secs(5), || {
        has(&Liveness::Alive(key.clone()))
    })
    .await;
    assert!(
        is_alive(&server, &keys.alive_client_any, Duration::from_secs(2))
            .await
            .unwrap()
    );
    token.undeclare().await.unwrap();
    eventually("token gone", Duration::from_secs(5), || {
        has(&Liveness::Gone(key.clone()))
    })
    .await;

    // A session that closes takes its tokens with it.
    events.lock().unwrap().clear();
    let _token = declare_alive_token(&client, &key).await.unwrap();
    eventually("token alive again", Duration::from_secs(5), || {
        has(&Liveness::Alive(key.clone()))
    })
    .await;
    let t0 = std::time::Instant::now();
    client.close().await.unwrap();
    eventually(
        "token gone with the session",
        Duration::from_secs(5),
        || has(&Liveness::Gone(key.clone())),
    )
    .await;
    println!(
        "liveliness loss seen {:?} after session close",
        t0.elapsed()
    );
    assert!(
        !is_alive(&server, &keys.alive_client_any, Duration::from_millis(500))
            .await
            .unwrap()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 4)]
async fn probes_and_handshake_queries_are_answered() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-query").unwrap();
    let clock = MonotonicClock::new();
    let _probes = serve_probes(&server, &keys.probe).await.unwrap();
    let m = measure_rtt(
        &client,
        &keys.probe,
        clock,
        100,
        Duration::from_millis(1),
        Duration::from_secs(2),
    )
    .await
    .unwrap();
    assert_eq!(m.answered, 100);
    let (p50, p99) = (m.p50_s.unwrap(), m.p99_s.unwrap());
    println!(
        "probe query round trip: p50 {:.1} us, p99 {:.1} us",
        p50 * 1e6,
        p99 * 1e6
    );
    assert!(p50 <= p99 && p99 <= m.max_s.unwrap());

    // A handshake server that accepts v1 and refuses anything else.
    let q = declare_typed_queryable::<HandshakeRequest>(&server, &keys.session)
        .await
        .unwrap();
    tokio::spawn(async move {
        while let Some(incoming) = q.recv().await {
            let reply = match &incoming.request {
                Ok(r) if r.protocol_version != PROTOCOL_VERSION => {
                    HandshakeReply::Refuse(Refusal::VersionMismatch {
                        server: PROTOCOL_VERSION,
                        client: r.protocol_version,
                    })
                }
                Ok(r) => HandshakeReply::Accept(HandshakeAccept {
                    session_token: 1234,
                    key_share: KeyShare([0x12; 32]),
                    server_id: "5e1f".into(),
                    slave: SlaveImpedance {
                        mass_kg: 0.8,
                        damping_n_s_per_m: 5.0,
                        stiffness_n_per_m: 1e5,
                    },
                    position_filter: r.force_filter,
                    slave_rate_hz: 10_000.0,
                    link_rate_hz: r.link_rate_hz,
                    certified_delay_s: r.declared_delay_bound_s,
                    watchdog_s: 0.01 + r.declared_delay_bound_s,
                    eta_min: 1.1,
                    max_delay_s: Some(0.05),
                    measured_rtt_p99_s: r.measured_rtt_p99_s,
                    guarantee: teleop_common::protocol::Guarantee::Llewellyn,
                    checked_delay_s: 0.0,
                }),
                Err((_, Some(v))) if *v != PROTOCOL_VERSION => {
                    HandshakeReply::Refuse(Refusal::VersionMismatch {
                        server: PROTOCOL_VERSION,
                        client: *v,
                    })
                }
                Err((e, _)) => HandshakeReply::Refuse(Refusal::BadRequest(e.to_string())),
            };
            incoming.reply(&reply).await.unwrap();
        }
    });
    assert!(
        wait_for_queryable(&client, &keys.session, Duration::from_secs(5))
            .await
            .unwrap()
    );
    let mut req = HandshakeRequest {
        protocol_version: PROTOCOL_VERSION,
        client_id: "op-1".into(),
        master: MasterImpedance {
            inertia_kg_m2: 2e-5,
            damping_n_m_s_per_rad: 9e-5,
            stiffness_n_m_per_rad: 0.0,
            lever_arm_m: 0.15,
        },
        plant: MasterPlant {
            inertia_kg_m2: 3.5e-5,
            damping_n_m_s_per_rad: 0.0023,
            stiffness_n_m_per_rad: 0.0,
        },
        velocity_cutoff_hz: 500.0,
        position_scale_m_per_rad: 1e-4 / std::f64::consts::PI,
        force_scale: 400.0,
        force_filter: teleop_common::control::filter::FilterSpec {
            order: 2,
            cutoff_hz: 50.0,
        },
        link_rate_hz: 10_000.0,
        master_rate_hz: 10_000.0,
        declared_delay_bound_s: 0.01,
        measured_rtt_p99_s: Some(p99),
        allow_unstable: false,
        session_proof: None,
        passivity_mode: teleop_common::protocol::PassivityMode::Off,
        key_share: KeyShare([0x21; 32]),
    };
    let reply: HandshakeReply = request(&client, &keys.session, &req, Duration::from_secs(2))
        .await
        .unwrap();
    match reply {
        HandshakeReply::Accept(a) => {
            assert_eq!(a.session_token, 1234);
            assert_eq!(a.measured_rtt_p99_s, Some(p99));
        }
        other => panic!("{other:?}"),
    }
    req.protocol_version = 9;
    let reply: HandshakeReply = request(&client, &keys.session, &req, Duration::from_secs(2))
        .await
        .unwrap();
    assert_eq!(
        reply,
        HandshakeReply::Refuse(Refusal::VersionMismatch {
            server: PROTOCOL_VERSION,
            client: 9
        })
    );
    // Nobody on another rig: a clear error, not a hang.
    let other = Keys::new("nobody-here").unwrap();
    assert!(
        !wait_for_queryable(&client, &other.session, Duration::from_millis(200))
            .await
            .unwrap()
    );
    let err =
        request::<_, HandshakeReply>(&client, &other.session, &req, Duration::from_millis(300))
            .await
            .unwrap_err()
            .to_string();
    assert!(err.contains("no reply"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn matching_times_out_without_subscriber_and_status_travels_as_json() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-status").unwrap();
    let publisher = declare_status_publisher(&server, &keys.status_server)
        .await
        .unwrap();
    assert!(
        !wait_for_subscribers(&publisher, Duration::from_millis(200))
            .await
            .unwrap()
    );
    let got = Arc::new(Mutex::new(Vec::new()));
    let g = got.clone();
    let _sub = declare_status_subscriber(
        &client,
        &format!("{}/status/*", keys.prefix()),
        move |k, s| g.lock().unwrap().push((k, s)),
    )
    .await
    .unwrap();
    assert!(wait_for_subscribers(&publisher, Duration::from_secs(5))
        .await
        .unwrap());
    let status = Status {
        side: Side::Server,
        id: "stage".into(),
        time_s: 1.0,
        state: PeerState::Hold,
        hold_cause: Some(HoldCause::Watchdog),
        peer: None,
        loop_timing: Default::default(),
        link: Default::default(),
        certified_delay_s: None,
        driver: Some("sim".into()),
        message: None,
        recording: None,
        passivity: None,
    };
    publish_status(&publisher, &status).await.unwrap();
    eventually("status", Duration::from_secs(5), || {
        !got.lock().unwrap().is_empty()
    })
    .await;
    let (k, s) = got.lock().unwrap()[0].clone();
    assert_eq!(k, keys.status_server);
    assert_eq!(s, status);
}

#[tokio::test(flavor = "current_thread")]
async fn current_thread_runtime_is_refused_with_a_reason() {
    let err = open_session(&ZenohArgs::loopback(&[], &[]))
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("multi-thread"), "{err}");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn open_errors_name_the_problem() {
    // Listening on a port that is taken.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let port = taken.local_addr().unwrap().port();
    let listen = format!("tcp/127.0.0.1:{port}");
    let err = open_session(&ZenohArgs::loopback(&[&listen], &[]))
        .await
        .expect_err("port in use must fail");
    let text = format!("{err:#}");
    println!("port in use: {text}");
    assert!(
        text.contains("cannot open the Zenoh session") && text.contains(&listen),
        "{text}"
    );
    // Client mode with no router to talk to fails at once.
    let nobody = format!("tcp/127.0.0.1:{}", free_port());
    let args = ZenohArgs {
        mode: Some(teleop_net::ZenohMode::Client),
        connect: vec![nobody.clone()],
        ..ZenohArgs::loopback(&[], &[])
    };
    let t0 = std::time::Instant::now();
    let err = open_session(&args).await.expect_err("no router must fail");
    println!("no router: {err:#}");
    assert!(format!("{err:#}").contains(&nobody), "{err:#}");
    println!("client mode without router failed after {:?}", t0.elapsed());
}

/// A retrying request's error after `attempts` silent attempts.
fn assert_gave_up(err: &str, attempts: u32) {
    assert!(
        err.contains("no reply") && err.contains(&format!("{attempts} attempts")),
        "{err}"
    );
}

/// What [`probe_queryable`] does with the n-th query (from 1).
enum Answer {
    /// The probe's echo.
    Reply,
    /// An error reply.
    Error(&'static str),
    /// Nothing.
    Silent,
}

/// Whether a query is dropped once handled (zenoh then sends its final
/// message) or held for ever (no final message is ever sent).
#[derive(Clone, Copy, PartialEq)]
enum Keep {
    Drop,
    Hold,
}

/// A probe queryable on `server` answering each query as `answer` says,
/// visible to `client`; returns the count of queries it has seen.
async fn probe_queryable(
    server: &Session,
    client: &Session,
    keys: &Keys,
    keep: Keep,
    answer: impl Fn(u32, &Probe) -> Answer + Send + 'static,
) -> Arc<Mutex<u32>> {
    let q = declare_typed_queryable::<Probe>(server, &keys.probe)
        .await
        .unwrap();
    let seen = Arc::new(Mutex::new(0u32));
    let seen_srv = seen.clone();
    tokio::spawn(async move {
        let mut held = Vec::new();
        while let Some(incoming) = q.recv().await {
            let n = {
                let mut s = seen_srv.lock().unwrap();
                *s += 1;
                *s
            };
            if let Ok(p) = &incoming.request {
                match answer(n, p) {
                    Answer::Reply => {
                        let reply = ProbeReply {
                            id: p.id,
                            echo_sent_at_s: p.sent_at_s,
                        };
                        incoming.reply(&reply).await.unwrap();
                    }
                    Answer::Error(why) => incoming.reply_error(why).await.unwrap(),
                    Answer::Silent => {}
                }
            }
            if keep == Keep::Hold {
                held.push(incoming);
            }
        }
    });
    assert!(
        wait_for_queryable(client, &keys.probe, Duration::from_secs(5))
            .await
            .unwrap()
    );
    seen
}

/// A lost query or reply (a UDP datagram) is asked again, silence only:
/// a server that lets its first two queries go unanswered is reached on
/// the third attempt; one that never answers gives a clear error after the
/// attempts; an error reply is returned at once, not repeated.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silence_is_retried_and_errors_are_not() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-retry").unwrap();
    let seen = probe_queryable(&server, &client, &keys, Keep::Drop, |n, p| match p.id {
        // Silent for its first two queries (dropped unanswered, as a lost
        // datagram looks to the asker), then answers.
        7 if n <= 2 => Answer::Silent,
        7 => Answer::Reply,
        // Never answers.
        8 => Answer::Silent,
        // Always an error.
        _ => Answer::Error("no such probe"),
    })
    .await;
    let t = Duration::from_secs(2);
    let probe = |id| Probe { id, sent_at_s: 1.5 };
    let r: ProbeReply = request_retrying(&client, &keys.probe, &probe(7), t, 3)
        .await
        .unwrap();
    assert_eq!((r.id, *seen.lock().unwrap()), (7, 3));

    *seen.lock().unwrap() = 10;
    let err = request_retrying::<_, ProbeReply>(&client, &keys.probe, &probe(8), t, 3)
        .await
        .unwrap_err()
        .to_string();
    assert_gave_up(&err, 3);
    assert_eq!(*seen.lock().unwrap(), 13);

    let err = request_retrying::<_, ProbeReply>(&client, &keys.probe, &probe(9), t, 3)
        .await
        .unwrap_err()
        .to_string();
    assert!(err.contains("no such probe"), "{err}");
    assert_eq!(
        *seen.lock().unwrap(),
        14,
        "an error reply is not asked again"
    );
}

/// A query whose answer came but whose final message did not (over UDP it
/// can be lost; here the queryable holds the query past the timeout): the
/// answer is used when it comes, not at the timeout, and zenoh's own
/// `Timeout` at the end is silence, not a second answer. A query held
/// with no answer at all is silence too, and asked again.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn an_answer_without_its_final_message_is_used_and_the_timeout_is_silence() {
    let (server, client) = pair().await;
    let keys = Keys::new("loopback-final").unwrap();
    let seen = probe_queryable(&server, &client, &keys, Keep::Hold, |_, p| {
        if p.id == 20 {
            Answer::Reply
        } else {
            Answer::Silent
        }
    })
    .await;
    let t = Duration::from_secs(4);
    let probe = |id| Probe { id, sent_at_s: 1.5 };
    let start = std::time::Instant::now();
    let r: ProbeReply = request(&client, &keys.probe, &probe(20), t).await.unwrap();
    assert_eq!(r.id, 20);
    assert!(
        start.elapsed() < t / 2,
        "the answer waited for the final message: {:?}",
        start.elapsed()
    );
    let all: Vec<anyhow::Result<ProbeReply>> =
        request_all(&client, &keys.probe, &probe(20), Duration::from_secs(1))
            .await
            .unwrap();
    assert_eq!(all.len(), 1, "zenoh's Timeout is no second answer");
    assert_eq!(all[0].as_ref().unwrap().id, 20);

    *seen.lock().unwrap() = 0;
    let t = Duration::from_millis(500);
    let err = request_retrying::<_, ProbeReply>(&client, &keys.probe, &probe(21), t, 2)
        .await
        .unwrap_err()
        .to_string();
    assert_gave_up(&err, 2);
    let err = request_all_retrying::<_, ProbeReply>(&client, &keys.probe, &probe(21), t, 2)
        .await
        .unwrap_err()
        .to_string();
    assert_gave_up(&err, 2);
    assert_eq!(*seen.lock().unwrap(), 4, "each silent attempt asked again");
}
