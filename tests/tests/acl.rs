//! The slave site's access control (deploy/zenoh/slave-site-secure.json5),
//! with real processes over QUIC on loopback, in the directories
//! deploy/make-certs.sh writes.
//!
//! While a real session is engaged, a third user with valid credentials (a
//! client certificate of the sites' CA and a user/password of the slave's
//! dictionary) but no ACL rule can neither write into the rig nor read it:
//! its puts on the master's state stream and its queries never reach the
//! server, and its subscriber and liveliness subscriber on `teleop/@v6/**`
//! get nothing. The same operations made with
//! the master site's credentials do reach it (the controls), which also
//! shows what the message-size bound does: an oversize put is dropped and
//! the link stays up.
//!
//! The same through a slave-site router running the slave site's config,
//! the server connecting to it as user slave-site: the ACL's slave-site
//! rules carry the session.
//!
//! And the templates' placeholder passwords, in a config or in the
//! dictionary it names, are refused at start with exit status 2 and a
//! message naming the file.

mod support;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;
use support::*;
use teleop_common::protocol::*;
use teleop_net::zenoh_opts::MAX_ZENOH_MESSAGE_BYTES;
use teleop_net::{open_session, ZenohArgs};

/// The two process scenarios run one after the other (each runs two 10 kHz
/// loops; side by side on 2 cores they would starve each other).
static HEAVY: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// Wait until `count` reaches `n` (at most `timeout`), then `settle` more.
async fn wait_count(count: &AtomicU64, n: u64, timeout: Duration, settle: Duration) {
    let deadline = std::time::Instant::now() + timeout;
    while count.load(Ordering::Relaxed) < n && std::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    tokio::time::sleep(settle).await;
}

/// A session of this process through the config file `config`.
async fn session(config: &std::path::Path, port: u16) -> zenoh::Session {
    open_session(&ZenohArgs {
        zenoh_config: Some(config.to_path_buf()),
        connect: vec![format!("quic/127.0.0.1:{port}")],
        ..Default::default()
    })
    .await
    .unwrap_or_else(|e| panic!("session with {}: {e:#}", config.display()))
}

/// Count the samples a subscriber on `key` gets.
async fn counting_subscriber(
    z: &zenoh::Session,
    key: &str,
) -> (zenoh::pubsub::Subscriber<()>, Arc<AtomicU64>) {
    let n = Arc::new(AtomicU64::new(0));
    let c = n.clone();
    let sub = z
        .declare_subscriber(key.to_string())
        .callback(move |_| {
            c.fetch_add(1, Ordering::Relaxed);
        })
        .await
        .unwrap();
    (sub, n)
}

/// Replies to one query on `key` with `payload`, waiting `timeout`.
async fn replies(z: &zenoh::Session, key: &str, payload: Vec<u8>, timeout: Duration) -> usize {
    let r = z
        .get(key.to_string())
        .payload(payload)
        .timeout(timeout)
        .await
        .unwrap();
    let mut n = 0;
    while r.recv_async().await.is_ok() {
        n += 1;
    }
    n
}

/// The session was not disturbed: the server's only holds are the client's
/// own exit at the end (PeerLost) and, if this loaded machine stalled a
/// loop for longer than the link tolerates, the timing holds such a stall
/// causes by itself (Watchdog, DelayAboveCertified; printed as a note);
/// never one the intruder's messages could cause (bad input, a limit, an
/// operator request).
fn assert_undisturbed(cj: &serde_json::Value, sj: &serde_json::Value) {
    let holds = sj["holds"].as_array().expect("holds");
    let causes: Vec<&str> = holds.iter().filter_map(|h| h["cause"].as_str()).collect();
    assert_eq!(causes.len(), holds.len(), "{sj}");
    // The client's exit holds an engaged session (a held one stays held).
    let stalls = match causes.split_last() {
        Some((&"PeerLost", rest)) => rest,
        _ => &causes[..],
    };
    assert!(
        stalls
            .iter()
            .all(|c| matches!(*c, "Watchdog" | "DelayAboveCertified")),
        "a hold the machine's timing does not explain: {sj}"
    );
    if stalls.is_empty() {
        assert_eq!(causes, ["PeerLost"], "the client's exit: {sj}");
        assert_eq!(cj["server_state_final"], "engaged", "{cj}");
    } else {
        eprintln!("note: a stalled loop held the session ({stalls:?}); not the intruder's doing");
    }
}

fn master_state(token: u64, seq: u64) -> MasterState {
    MasterState {
        header: Header {
            seq,
            sent_at_s: 1.0,
            sent_at_unix_s: None,
            echo_peer_sent_at_s: None,
            echo_hold_s: 0.0,
        },
        session_token: token,
        energy: PortEnergy::default(),
        theta_rad: 0.5,
        theta_dot_rad_s: 0.0,
        theta_ddot_rad_s2: 0.0,
        operator_force_n: 0.0,
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_user_without_acl_rules_can_neither_write_into_nor_read_the_rig() {
    let _heavy = HEAVY.lock().await;
    let sites = make_sites("acl");
    // The third user: valid credentials, no ACL rule.
    sites.add_user("intruder", "d4c3b2a1e5f60789");
    let (ikey, icrt) = sites.issue_client_cert("intruder");
    let intruder_cfg = sites.session_config(
        "intruder",
        "client",
        Some(("intruder", "d4c3b2a1e5f60789")),
        Some((&ikey, &icrt)),
    );
    let (mkey, mcrt) = sites.master_cert();
    let password = sites.password("master-site");
    let master_cfg = sites.session_config(
        "master-control",
        "client",
        Some(("master-site", &password)),
        Some((&mkey, &mcrt)),
    );

    let port = free_udp_port();
    let (sites, srv, cli, delay_refusals) = tokio::task::spawn_blocking(move || {
        let srv = secured_server(&sites, port, &[]);
        // Long enough for everything below on a loaded machine; stopped
        // with SIGTERM once done.
        let (cli, delay_refusals) = engaged_client(
            || {
                secured_client(
                    &sites,
                    "master-site-secure.json5",
                    port,
                    &["--duration", "120"],
                )
            },
            3,
            secs(90.0),
        );
        (sites, srv, cli, delay_refusals)
    })
    .await
    .unwrap();
    let keys = Keys::new("t").unwrap();

    // --- The intruder, connected while the session is engaged: one
    // session reads, one writes (a session's own puts and tokens reach its
    // own subscribers locally, which is not the rig's data).
    let t0 = std::time::Instant::now();
    let reader = session(&intruder_cfg, port).await;
    let z = session(&intruder_cfg, port).await;
    let (_all, read_by_intruder) = counting_subscriber(&reader, "teleop/@v6/**").await;
    let alive_seen = Arc::new(AtomicU64::new(0));
    let a = alive_seen.clone();
    let _alive = reader
        .liveliness()
        .declare_subscriber("teleop/@v6/**")
        .history(true)
        .callback(move |_| {
            a.fetch_add(1, Ordering::Relaxed);
        })
        .await
        .unwrap();
    // Writes into the rig: garbage, and a well-formed master state with a
    // guessed session token. In client mode a put without a declared
    // publisher goes to the peer whatever it declared, so these reach the
    // slave site's ingress filter.
    let forged = encode_to_vec(&master_state(1, 7)).unwrap();
    for i in 0..50u64 {
        z.put(keys.master_state.clone(), vec![0xEE; 40])
            .await
            .unwrap();
        z.put(keys.master_state.clone(), forged.clone())
            .await
            .unwrap();
        if i % 10 == 0 {
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }
    // Queries: the handshake, the probes, a command, and everything.
    let t = Duration::from_secs(3);
    let mut intruder_replies = 0;
    for key in [
        keys.session.as_str(),
        keys.probe.as_str(),
        keys.command.as_str(),
        "teleop/@v6/**",
    ] {
        intruder_replies += replies(&z, key, vec![0xEE; 16], t).await;
    }
    let intruder_liveliness_replies = {
        let r = reader
            .liveliness()
            .get("teleop/@v6/**")
            .timeout(t)
            .await
            .unwrap();
        let mut n = 0;
        while r.recv_async().await.is_ok() {
            n += 1;
        }
        n
    };
    eprintln!("acl: the intruder's part took {:?}", t0.elapsed());

    // --- The controls: the same kinds of operation with the master site's
    // credentials reach the server.
    let m = session(&master_cfg, port).await;
    let (_slave_sub, read_by_master) = counting_subscriber(&m, &keys.slave_state).await;
    // An oversize put first, then small garbage on the same link: the
    // oversize one is dropped by Zenoh (never counted), the link stays up
    // (the garbage after it is counted).
    let oversize = MAX_ZENOH_MESSAGE_BYTES as usize + 4096;
    m.put(keys.master_state.clone(), vec![0xEE; oversize])
        .await
        .unwrap();
    const CONTROL_GARBAGE: u64 = 5;
    for _ in 0..CONTROL_GARBAGE {
        m.put(keys.master_state.clone(), vec![0xEE; 40])
            .await
            .unwrap();
    }
    let probe = encode_to_vec(&Probe {
        id: 1,
        sent_at_s: 1.0,
    })
    .unwrap();
    let master_probe_replies = replies(&m, &keys.probe, probe, Duration::from_secs(10)).await;

    // What each could read, over a few seconds of the engaged session.
    wait_count(
        &read_by_master,
        100,
        Duration::from_secs(20),
        Duration::from_secs(3),
    )
    .await;
    let read_by_master = read_by_master.load(Ordering::Relaxed);
    let read_by_intruder = read_by_intruder.load(Ordering::Relaxed);
    let alive_seen = alive_seen.load(Ordering::Relaxed);
    eprintln!("acl: the controls done at {:?}", t0.elapsed());
    z.close().await.unwrap();
    reader.close().await.unwrap();
    m.close().await.unwrap();

    let (c, s) = tokio::task::spawn_blocking(move || {
        cli.terminate();
        let c = cli.wait(secs(60.0));
        srv.terminate();
        let s = srv.wait(secs(60.0));
        drop(sites);
        (c, s)
    })
    .await
    .unwrap();
    let cj = c.json();
    let sj = s.json();

    eprintln!(
        "acl: intruder read {read_by_intruder} samples, saw {alive_seen} tokens, got \
         {intruder_replies} replies and {intruder_liveliness_replies} liveliness replies; \
         master-site read {read_by_master}, {master_probe_replies} probe replies; \
         server rejected {}",
        sj["rejected"]
    );
    // The intruder read nothing and got no answer.
    assert_eq!(read_by_intruder, 0, "samples the intruder read");
    assert_eq!(alive_seen, 0, "liveliness tokens the intruder saw");
    assert_eq!(intruder_replies, 0, "replies to the intruder's queries");
    assert_eq!(intruder_liveliness_replies, 0);
    // The master site's credentials read the slave's state and get a probe
    // answered: what the intruder lacks is the ACL's permission.
    assert!(read_by_master >= 100, "master-site read {read_by_master}");
    assert_eq!(master_probe_replies, 1);

    // The session was not disturbed.
    assert!(c.status.success(), "client: {}\n{}", c.status, c.stderr);
    assert!(s.status.success(), "server: {}\n{}", s.status, s.stderr);
    assert_eq!(cj["handshake"], "accepted", "{cj}");
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
    assert_eq!(sj["handshakes"]["refused"], delay_refusals, "{sj}");
    assert_undisturbed(&cj, &sj);
    // Nothing of the intruder's reached the server: of master-state
    // payloads it counted only the control's small garbage, as forged (it
    // carries no tag; not the intruder's, not the oversize one), none
    // rejected and none foreign; no unusable handshake or probe query
    // either (the intruder's never arrived).
    assert_eq!(
        sj["rejected"]["master_state_forged"], CONTROL_GARBAGE,
        "master-state payloads counted forged: {sj}"
    );
    assert_eq!(sj["rejected"]["master_state"], 0, "{sj}");
    assert_eq!(sj["rejected"]["master_state_foreign"], 0, "{sj}");
    assert_eq!(sj["rejected"]["session_queries"], 0, "{sj}");
    assert_eq!(sj["rejected"]["probe_queries"], 0, "{sj}");
    assert_eq!(sj["link_to_slave"]["forged"], CONTROL_GARBAGE, "{sj}");
    assert_eq!(sj["link_to_slave"]["rejected"], 0, "{sj}");
    assert_eq!(sj["link_to_slave"]["foreign"], 0, "{sj}");
}

/// The slave site's config on a slave-site router, the server connecting to
/// it as user slave-site (deploy/zenoh/slave-server-via-router.json5): the
/// ACL's slave-site rules let the session engage, and the third user still
/// reads and writes nothing.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn through_a_slave_site_router_the_session_engages_and_the_third_user_is_kept_out() {
    let _heavy = HEAVY.lock().await;
    let sites = make_sites("acl-routed");
    sites.add_user("intruder", "d4c3b2a1e5f60789");
    let (ikey, icrt) = sites.issue_client_cert("intruder");
    let intruder_cfg = sites.session_config(
        "intruder",
        "client",
        Some(("intruder", "d4c3b2a1e5f60789")),
        Some((&ikey, &icrt)),
    );
    let (mkey, mcrt) = sites.master_cert();
    let password = sites.password("master-site");
    let master_cfg = sites.session_config(
        "master-control",
        "client",
        Some(("master-site", &password)),
        Some((&mkey, &mcrt)),
    );
    let port = free_udp_port();
    let quic = format!("quic/127.0.0.1:{port}");
    let (sites, rtr, srv, cli, delay_refusals) = tokio::task::spawn_blocking(move || {
        let mut rtr = Proc::spawn_in(
            Some(&sites.slave),
            "teleop-router",
            "teleop-router",
            &strings(&[
                "--zenoh-config",
                "slave-site-secure.json5",
                "--listen",
                &quic,
            ]),
        );
        rtr.wait_for_line("routing", secs(60.0));
        let mut srv = Proc::spawn_in(
            Some(&sites.slave),
            "teleop-server",
            "teleop-server",
            &strings(&[
                "--zenoh-config",
                "slave-server-via-router.json5",
                "--connect",
                &quic,
                "--rig",
                "t",
                "--json",
                "--preset",
                "wan",
            ]),
        );
        srv.wait_for_line("ready:", secs(90.0));
        let (cli, delay_refusals) = engaged_client(
            || {
                secured_client(
                    &sites,
                    "master-site-secure.json5",
                    port,
                    &["--duration", "120"],
                )
            },
            3,
            secs(90.0),
        );
        (sites, rtr, srv, cli, delay_refusals)
    })
    .await
    .unwrap();
    let keys = Keys::new("t").unwrap();

    let reader = session(&intruder_cfg, port).await;
    let z = session(&intruder_cfg, port).await;
    let (_all, read_by_intruder) = counting_subscriber(&reader, "teleop/@v6/**").await;
    for _ in 0..50 {
        z.put(keys.master_state.clone(), vec![0xEE; 40])
            .await
            .unwrap();
    }
    let intruder_replies = replies(&z, &keys.session, vec![0xEE; 16], Duration::from_secs(3)).await;
    let m = session(&master_cfg, port).await;
    let (_slave_sub, read_by_master) = counting_subscriber(&m, &keys.slave_state).await;
    wait_count(
        &read_by_master,
        100,
        Duration::from_secs(20),
        Duration::from_secs(3),
    )
    .await;
    let read_by_master = read_by_master.load(Ordering::Relaxed);
    let read_by_intruder = read_by_intruder.load(Ordering::Relaxed);
    z.close().await.unwrap();
    reader.close().await.unwrap();
    m.close().await.unwrap();

    let (c, s) = tokio::task::spawn_blocking(move || {
        cli.terminate();
        let c = cli.wait(secs(60.0));
        srv.terminate();
        let s = srv.wait(secs(60.0));
        rtr.terminate();
        let _ = rtr.wait(secs(30.0));
        drop(sites);
        (c, s)
    })
    .await
    .unwrap();
    let cj = c.json();
    let sj = s.json();
    eprintln!(
        "acl (routed): intruder read {read_by_intruder} samples, got {intruder_replies} \
         replies; master-site read {read_by_master}; server rejected {}",
        sj["rejected"]
    );
    assert_eq!(read_by_intruder, 0, "samples the intruder read");
    assert_eq!(intruder_replies, 0, "replies to the intruder's handshake");
    assert!(read_by_master >= 100, "master-site read {read_by_master}");
    assert!(c.status.success(), "client: {}\n{}", c.status, c.stderr);
    assert!(s.status.success(), "server: {}\n{}", s.status, s.stderr);
    assert_eq!(cj["handshake"], "accepted", "{cj}");
    assert!(
        cj["link_to_master"]["accepted"].as_u64().unwrap() > 100,
        "{cj}"
    );
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
    assert_eq!(sj["handshakes"]["refused"], delay_refusals, "{sj}");
    assert_undisturbed(&cj, &sj);
    assert_eq!(sj["rejected"]["master_state"], 0, "{sj}");
    assert_eq!(sj["rejected"]["session_queries"], 0, "{sj}");
}

/// The templates' placeholder passwords are refused at start, exit 2,
/// naming the file: in the config itself, and in the dictionary it names.
#[test]
fn placeholder_passwords_are_refused_at_start() {
    let sites = make_sites("acl-placeholder");
    for (site, dir, prog) in [
        ("slave-site", &sites.slave, "teleop-server"),
        ("master-site", &sites.master, "teleop-client"),
    ] {
        // Beside the generated config, as the template is.
        let name = format!("template-{site}-secure.json5");
        std::fs::copy(
            repo_root().join(format!("deploy/zenoh/{site}-secure.json5")),
            dir.join(&name),
        )
        .unwrap();
        let p = Proc::spawn_in(
            Some(dir),
            prog,
            prog,
            &strings(&["--zenoh-config", &name, "--rig", "t", "--json"]),
        )
        .wait(secs(60.0));
        assert_eq!(p.status.code(), Some(2), "{prog}: {}", p.stderr);
        assert!(
            p.stderr.contains(&name)
                && p.stderr.contains("change-me")
                && p.stderr.contains("make-certs.sh"),
            "{prog}: {}",
            p.stderr
        );
    }
    // The generated slave config (a real password) naming a dictionary
    // that gives the master site a placeholder.
    std::fs::write(sites.dictionary(), "master-site:change-me-master-site\n").unwrap();
    let p = Proc::spawn_in(
        Some(&sites.slave),
        "teleop-server",
        "teleop-server",
        &strings(&[
            "--zenoh-config",
            "slave-site-secure.json5",
            "--rig",
            "t",
            "--json",
        ]),
    )
    .wait(secs(60.0));
    assert_eq!(p.status.code(), Some(2), "{}", p.stderr);
    assert!(
        p.stderr.contains("certs/dictionary.txt")
            && p.stderr.contains("\"master-site\"")
            && p.stderr.contains("slave-site-secure.json5"),
        "{}",
        p.stderr
    );
}
