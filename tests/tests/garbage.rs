//! Garbage, truncated and out-of-range payloads published on every key of
//! the rig (and sent to every queryable) while a session is engaged are
//! counted and ignored: no panic, no hold, both sides report the counts.
//! And bad input on the command line: an unknown `--driver` is refused at
//! start, naming the known drivers.

mod support;
use std::time::Duration;
use support::*;
use teleop_common::protocol::*;
use teleop_net::pubsub::declare_status_subscriber;
use teleop_net::{open_session, ZenohArgs};

/// The encoding of `msg` with the first occurrence of the f64 `marker`
/// replaced by `with`: valid framing, invalid value.
fn patched<T: serde::Serialize + Validate>(msg: &T, marker: f64, with: f64) -> Vec<u8> {
    let mut b = encode_to_vec(msg).unwrap();
    let m = marker.to_le_bytes();
    let at = b
        .windows(8)
        .position(|w| w == m)
        .expect("marker in the encoding");
    b[at..at + 8].copy_from_slice(&with.to_le_bytes());
    b
}

fn payloads(valid: &[u8], patched: &[Vec<u8>]) -> Vec<Vec<u8>> {
    let mut out: Vec<Vec<u8>> = Vec::new();
    // Every truncation of a valid message.
    for cut in 0..valid.len() {
        out.push(valid[..cut].to_vec());
    }
    // Deterministic noise of many lengths, and an oversized payload.
    let mut x: u32 = 2009;
    for len in [1usize, 3, 7, 16, 40, 90, 200, 1000] {
        let v = (0..len)
            .map(|_| {
                x = x.wrapping_mul(1_664_525).wrapping_add(1_013_904_223);
                (x >> 24) as u8
            })
            .collect();
        out.push(v);
    }
    out.push(vec![0xFF; MAX_MESSAGE_BYTES + 10]);
    // Trailing bytes after a valid message.
    let mut t = valid.to_vec();
    t.push(0);
    out.push(t);
    out.extend(patched.iter().cloned());
    out
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_on_every_key_is_counted_and_ignored() {
    let port = free_port();
    let (srv, cli) = tokio::task::spawn_blocking(move || {
        // wan gains (certified for 0.5 s): this test is not about the
        // certificate, which probes on a loaded 2-core machine can push past the
        // the loopback gains' tolerance (12.3 ms then, 48.8 ms since the as-built check; seen: a refusal at 14.8 ms).
        let srv = server(port, &["--preset", "wan", "--set", "link.watchdog_s=0.2"]);
        let mut cli = client(port, &["--preset", "wan", "--duration", "6"]);
        cli.wait_for_line("ENGAGED", secs(30.0));
        (srv, cli)
    })
    .await
    .unwrap();

    // The intruder: a third Zenoh peer on the rig.
    let z = open_session(&ZenohArgs::loopback(&[], &[&endpoint(port)]))
        .await
        .unwrap();
    let keys = Keys::new("t").unwrap();
    // Both sides publish their status as JSON; the garbage published on the
    // status keys below must not be taken for one.
    let statuses = std::sync::Arc::new(std::sync::Mutex::new(Vec::<Status>::new()));
    let st = statuses.clone();
    let _status_sub =
        declare_status_subscriber(&z, &format!("{}/status/*", keys.prefix()), move |_, s| {
            st.lock().unwrap().push(s)
        })
        .await
        .unwrap();
    let header = Header {
        seq: 5,
        sent_at_s: 1.0,
        sent_at_unix_s: Some(1.8e9),
        echo_peer_sent_at_s: Some(0.5),
        echo_hold_s: 1e-4,
    };
    let master = MasterState {
        header,
        session_token: 1,
        energy: PortEnergy::default(),
        theta_rad: 0.123_456_789,
        theta_dot_rad_s: 0.0,
        theta_ddot_rad_s2: 0.0,
        operator_force_n: 0.0,
    };
    let slave = SlaveState {
        header,
        session_token: 1,
        energy: PortEnergy::default(),
        position_m: 1.234_567e-5,
        reference_m: 0.0,
        force_n: 0.0,
        voltage_v: 0.0,
        sliding_s: 0.0,
        pest_n: 0.0,
        server_state: ServerState::Engaged,
        hold_cause: None,
    };
    let m_bad = vec![
        patched(&master, 0.123_456_789, f64::NAN),
        patched(&master, 0.123_456_789, f64::INFINITY),
        patched(&master, 0.123_456_789, 1e6), // beyond +-1e4 rad
    ];
    let s_bad = vec![
        patched(&slave, 1.234_567e-5, f64::NAN),
        patched(&slave, 1.234_567e-5, 5.0), // a 5 m stage
    ];
    let m_payloads = payloads(&encode_to_vec(&master).unwrap(), &m_bad);
    let s_payloads = payloads(&encode_to_vec(&slave).unwrap(), &s_bad);
    for (key, list) in [
        (&keys.master_state, &m_payloads),
        (&keys.slave_state, &s_payloads),
    ] {
        for p in list {
            z.put(key.clone(), p.clone()).await.unwrap();
            tokio::time::sleep(Duration::from_millis(2)).await;
        }
    }
    for key in [&keys.status_server, &keys.status_client] {
        for p in m_payloads.iter().step_by(7) {
            z.put(key.clone(), p.clone()).await.unwrap();
        }
    }
    // Queryables: the handshake, the server's probes, the client's probes.
    let client_probe = format!("{}/probe/client/operator", keys.prefix());
    let mut answered = 0;
    for key in [&keys.session, &keys.probe, &client_probe] {
        for p in m_payloads.iter().step_by(5) {
            let replies = z
                .get(key.clone())
                .payload(p.clone())
                .timeout(Duration::from_secs(2))
                .await
                .unwrap();
            while let Ok(r) = replies.recv_async().await {
                answered += 1;
                // Garbage never gets an Accept.
                if let Ok(sample) = r.result() {
                    let reply = decode::<HandshakeReply>(&sample.payload().to_bytes());
                    assert!(!matches!(reply, Ok(HandshakeReply::Accept(_))), "{reply:?}");
                }
            }
        }
    }
    // Statuses come every 0.5 s.
    tokio::time::sleep(Duration::from_millis(1200)).await;
    {
        let got = statuses.lock().unwrap();
        let server = got
            .iter()
            .find(|s| s.side == Side::Server)
            .expect("a server status");
        let client = got
            .iter()
            .find(|s| s.side == Side::Client)
            .expect("a client status");
        assert_eq!(server.state, PeerState::Engaged, "{server:?}");
        assert_eq!(client.state, PeerState::Engaged, "{client:?}");
        assert_eq!(server.peer.as_deref(), Some("operator"));
        assert!(
            server.loop_timing.ticks > 0 && server.link.accepted > 0,
            "{server:?}"
        );
        assert!(server.certified_delay_s.is_some());
        assert!(client.link.rtt_p50_s.is_some(), "{client:?}");
        // Each side names the driver it runs.
        assert_eq!(server.driver.as_deref(), Some("sim"), "{server:?}");
        assert_eq!(client.driver.as_deref(), Some("sim"), "{client:?}");
    }
    z.close().await.unwrap();
    let queries = 3 * m_payloads.iter().step_by(5).count();
    assert!(answered > 0, "no queryable answered the garbage");

    let (c, s) = tokio::task::spawn_blocking(move || {
        let c = cli.wait(secs(30.0));
        srv.terminate();
        (c, srv.wait(secs(30.0)))
    })
    .await
    .unwrap();
    assert!(c.status.success(), "client: {}\n{}", c.status, c.stderr);
    assert!(s.status.success(), "server: {}\n{}", s.status, s.stderr);
    let cj = c.json();
    let sj = s.json();
    // The session went on undisturbed.
    assert_eq!(cj["server_state_final"], "engaged", "{cj}");
    assert_eq!(sj["driver"], "sim", "{sj}");
    assert_eq!(cj["driver"], "sim", "{cj}");
    let holds = sj["holds"].as_array().unwrap();
    assert_eq!(holds.len(), 1, "{sj}");
    assert_eq!(
        holds[0]["cause"], "PeerLost",
        "only the client's own exit holds: {sj}"
    );
    assert_eq!(sj["rejected"]["refused_samples"], 0, "{sj}");
    // Counted: every master-state payload is garbage to the server, and
    // none carries the session's tag: all forged, none even decoded.
    let forged_m = sj["rejected"]["master_state_forged"].as_u64().unwrap();
    assert_eq!(forged_m, m_payloads.len() as u64, "{sj}");
    assert_eq!(sj["rejected"]["master_state"], 0, "{sj}");
    let forged_s = cj["link_to_master"]["forged"].as_u64().unwrap();
    assert_eq!(forged_s, s_payloads.len() as u64, "{cj}");
    // Handshake and probe queries: each unusable request counted.
    let bad_hs = sj["rejected"]["session_queries"].as_u64().unwrap();
    let bad_probes = sj["rejected"]["probe_queries"].as_u64().unwrap();
    assert_eq!(bad_hs as usize, queries / 3, "{sj}");
    assert_eq!(bad_probes as usize, queries / 3, "{sj}");
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
}

/// `--driver nosuch`: exit 2 (bad input) before doing anything, the error
/// naming every driver the registry knows, with its description.
#[test]
fn an_unknown_driver_is_refused_with_the_known_ones() {
    let stage: Vec<(&str, &str)> = teleop_server::drivers::STAGE_DRIVERS
        .iter()
        .map(|e| (e.name, e.description))
        .collect();
    let master: Vec<(&str, &str)> = teleop_client::drivers::MASTER_DRIVERS
        .iter()
        .map(|e| (e.name, e.description))
        .collect();
    for (bin_name, known) in [("teleop-server", &stage), ("teleop-client", &master)] {
        let p = Proc::spawn(
            bin_name,
            bin_name,
            &strings(&["--rig", "t", "--json", "--driver", "nosuch"]),
        );
        let end = p.wait(secs(30.0));
        assert_eq!(end.status.code(), Some(2), "{bin_name}: {}", end.stderr);
        assert!(end.stdout.is_empty(), "{bin_name}: {}", end.stdout);
        assert!(end.stderr.contains("--driver nosuch"), "{}", end.stderr);
        for (name, description) in known {
            assert!(
                end.stderr.contains(name) && end.stderr.contains(description),
                "{bin_name} does not name {name}: {}",
                end.stderr
            );
        }
    }
}
