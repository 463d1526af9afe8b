//! Issue #17's lossy link, at the handshake: Zenoh over UDP resends
//! nothing, so a datagram lost during the handshake must not cost the
//! session.
//!
//! An Accept lost on the way (`a_lost_accept_...`). The session key is agreed
//! from two key shares (DESIGN eq. 8.6), so the server answers a repeat of
//! the accepted request with the same Accept, and that Accept is of no use
//! to anyone else:
//!
//! - a client (a raw Zenoh session here, so that it can "lose" the first
//!   Accept) is refused `NotSeen` while it has no slave-state subscriber;
//!   with one it handshakes, ignores the Accept, and waits past the server's
//!   wait for a first master state (3 s);
//! - an onlooker replays the same request: it gets the same Accept, and the
//!   key it derives from it with its own secret is not the session's;
//! - the same client id with a new key share and no proof: Busy;
//! - the client repeats its request: the same Accept, and master states
//!   tagged with the key it derives engage the server (the engagement,
//!   expired meanwhile, is told to the loop again).
//!
//! A declaration the server does not see (`a_client_whose_token_...`): a
//! stand-in server answers the real client's first handshake `NotSeen`;
//! the client joins the Zenoh network anew (a new session: its liveliness
//! token and probe queryable declared anew; the stand-in sees the token
//! come a second time) and asks again.

mod support;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;
use std::time::{Duration, Instant};
use support::*;
use teleop_common::config::Config;
use teleop_common::protocol::auth::{Authenticator, Domain, KeySecret};
use teleop_common::protocol::link::header::HeaderBuilder;
use teleop_common::protocol::*;
use teleop_net::pubsub::{declare_alive_token, decode_status, watch_liveliness, Liveness};
use teleop_net::query::{declare_typed_queryable, serve_probes};
use teleop_net::{open_session, ZenohArgs};

/// The one answer to `req`.
async fn handshake(z: &zenoh::Session, key: &str, req: &HandshakeRequest) -> HandshakeReply {
    let mut out = handshake_on(z, key, req).await;
    assert_eq!(out.len(), 1, "{out:?}");
    out.remove(0).unwrap()
}

fn accepted(reply: HandshakeReply) -> HandshakeAccept {
    match reply {
        HandshakeReply::Accept(a) => a,
        other => panic!("expected an Accept: {other:?}"),
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_lost_accept_is_answered_again_and_only_its_client_can_use_it() {
    let port = free_port();
    let srv = tokio::task::spawn_blocking(move || server(port, &["--preset", "wan"]))
        .await
        .unwrap();
    let keys = Keys::new("t").unwrap();
    let connect = endpoint(port);
    let z = open_session(&ZenohArgs::loopback(&[], &[&connect]))
        .await
        .unwrap();
    // What the real client declares before it handshakes (the server
    // refuses a client whose token, probe queryable or slave-state
    // subscriber it does not see).
    let _alive = declare_alive_token(&z, &keys.alive_client("operator").unwrap())
        .await
        .unwrap();
    let _probes = serve_probes(&z, &keys.probe_client("operator").unwrap())
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let secret = KeySecret::from_bytes([0x31; 32]);
    let req = Config::preset("wan")
        .unwrap()
        .master_side()
        .request("operator", None)
        .with_key_share(secret.share());
    // Without a subscriber of the slave states none would reach the
    // client: refused NotSeen, naming it.
    match handshake(&z, &keys.session, &req).await {
        HandshakeReply::Refuse(Refusal::NotSeen { what }) => {
            assert!(what.contains("subscriber of the slave states"), "{what}")
        }
        r => panic!("expected NotSeen: {r:?}"),
    }
    let slave_rx = z
        .declare_subscriber(keys.slave_state.clone())
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    let first = accepted(handshake(&z, &keys.session, &req).await);
    // "Lost": past the loop's wait for the session's first master state.
    tokio::time::sleep(Duration::from_secs(4)).await;

    // An onlooker that read the request replays it: the same Accept, no
    // new session, and no key it can derive.
    let o = open_session(&ZenohArgs::loopback(&[], &[&connect]))
        .await
        .unwrap();
    let seen = accepted(handshake(&o, &keys.session, &req).await);
    assert_eq!(seen, first);
    let key = secret
        .session_key(
            &first.key_share,
            &req.key_share,
            &first.key_share,
            first.session_token,
        )
        .unwrap();
    let onlooker = KeySecret::from_bytes([0x77; 32]);
    for peer in [&first.key_share, &req.key_share] {
        let guess = onlooker
            .session_key(peer, &req.key_share, &first.key_share, first.session_token)
            .unwrap();
        assert_ne!(guess, key);
    }
    // Another request under the holder's id (a new share, no proof): Busy.
    let other = req
        .clone()
        .with_key_share(KeySecret::from_bytes([0x32; 32]).share());
    match handshake(&o, &keys.session, &other).await {
        HandshakeReply::Refuse(Refusal::Busy { holder }) => assert_eq!(holder, "operator"),
        r => panic!("expected Busy: {r:?}"),
    }
    o.close().await.unwrap();

    // The client asks again: the same Accept; its key engages the server.
    let again = accepted(handshake(&z, &keys.session, &req).await);
    assert_eq!(again, first);
    let status_rx = z
        .declare_subscriber(keys.status_server.clone())
        .await
        .unwrap();
    let auth = Authenticator::new(&key);
    let mut headers = HeaderBuilder::new();
    let t0 = Instant::now();
    let (mut engaged, mut slave_states) = (false, 0u64);
    while t0.elapsed() < secs(20.0) && !(engaged && slave_states >= 100) {
        let m = MasterState {
            header: headers.next(t0.elapsed().as_secs_f64()),
            session_token: first.session_token,
            theta_rad: 0.0,
            theta_dot_rad_s: 0.0,
            theta_ddot_rad_s2: 0.0,
            operator_force_n: 0.0,
            energy: PortEnergy {
                in_j: 0.0,
                out_j: 0.0,
            },
        };
        let frame = auth.seal_to_vec(Domain::MasterState, &encode_to_vec(&m).unwrap());
        z.put(keys.master_state.clone(), frame).await.unwrap();
        // Echo the slave states, as the real client does (the server holds
        // a session whose echo goes stale); each must open under the key
        // the client derived: the server agreed the same one.
        while let Ok(Some(s)) = slave_rx.try_recv() {
            let bytes = s.payload().to_bytes();
            let body = auth
                .open(Domain::SlaveState, &bytes)
                .expect("a slave state tagged under the agreed key");
            let st = decode::<SlaveState>(body).unwrap();
            if st.session_token == first.session_token {
                slave_states += 1;
                headers.on_peer_message(&st.header, t0.elapsed().as_secs_f64());
            }
        }
        while let Ok(Some(s)) = status_rx.try_recv() {
            let st = decode_status(&s.payload().to_bytes()).unwrap();
            engaged |= st.state == PeerState::Engaged && st.peer.as_deref() == Some("operator");
        }
        tokio::time::sleep(Duration::from_millis(1)).await;
    }
    assert!(
        engaged && slave_states >= 100,
        "the repeated Accept's key never engaged the server \
         (engaged {engaged}, slave states of the session {slave_states})"
    );
    z.close().await.unwrap();

    srv.terminate();
    let s = tokio::task::spawn_blocking(move || srv.wait(secs(30.0)))
        .await
        .unwrap()
        .json();
    let h = &s["handshakes"];
    assert_eq!(h["accepted"], 1, "{s}");
    assert_eq!(h["repeated"], 2, "{s}");
    assert_eq!(h["unproven"], 1, "{s}");
    println!(
        "one Accept for 3 requests (the client's, its repeat, an onlooker's replay); \
         a new share refused Busy; the repeat's key engaged the server"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_client_whose_token_is_not_seen_joins_anew_and_asks_again() {
    let port = free_port();
    let keys = Keys::new("t").unwrap();
    let listen = endpoint(port);
    let z = open_session(&ZenohArgs::loopback(&[&listen], &[]))
        .await
        .unwrap();
    // The stand-in server: probes answered, master states subscribed (the
    // client asks only a server that does), the client's token watched.
    let _probes = serve_probes(&z, &keys.probe).await.unwrap();
    let _master = z
        .declare_subscriber(keys.master_state.clone())
        .await
        .unwrap();
    let tokens = Arc::new(AtomicUsize::new(0));
    let t = tokens.clone();
    let _watch = watch_liveliness(&z, &keys.alive_client("operator").unwrap(), move |c| {
        if matches!(c, Liveness::Alive(_)) {
            t.fetch_add(1, Ordering::SeqCst);
        }
    })
    .await
    .unwrap();
    let q = declare_typed_queryable::<HandshakeRequest>(&z, &keys.session)
        .await
        .unwrap();
    let (t, server_keys) = (tokens.clone(), keys.clone());
    let stand_in = tokio::spawn(async move {
        let mut asked = Vec::new();
        while let Some(incoming) = q.recv().await {
            let req = incoming
                .request
                .as_ref()
                .expect("a request that decodes")
                .clone();
            let reply = if asked.is_empty() {
                Refusal::NotSeen {
                    what: format!(
                        "the client's liveliness token at {}",
                        server_keys.alive_client("operator").unwrap()
                    ),
                }
            } else {
                Refusal::BadRequest("the stand-in server ends the test here".into())
            };
            asked.push((req, t.load(Ordering::SeqCst)));
            incoming
                .reply(&HandshakeReply::Refuse(reply))
                .await
                .unwrap();
            if asked.len() == 2 {
                return asked;
            }
        }
        asked
    });

    let cli = tokio::task::spawn_blocking(move || {
        client(port, &["--preset", "wan", "--probes", "5"]).wait(secs(90.0))
    })
    .await
    .unwrap();
    let asked = tokio::time::timeout(secs(10.0), stand_in)
        .await
        .expect("the stand-in was asked twice")
        .unwrap();
    let c = cli.json();
    assert_eq!(c["handshake"], "refused", "{c}");
    assert!(
        c["refusal"]
            .as_str()
            .unwrap()
            .contains("ends the test here"),
        "the second answer is the one that stands: {c}"
    );
    assert!(
        cli.stderr.contains("joining the Zenoh network anew"),
        "{}",
        cli.stderr
    );
    assert_eq!(asked.len(), 2);
    // Between the two requests the token was declared a second time, and
    // each request drew its own key share.
    assert!(asked[0].1 >= 1, "no token before the first request");
    assert!(asked[1].1 > asked[0].1, "the token was not declared again");
    assert_ne!(asked[0].0.key_share, asked[1].0.key_share);
    z.close().await.unwrap();
}
