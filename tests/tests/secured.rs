//! The secured deployment of deploy/zenoh/*-secure.json5: TLS 1.3 (inside
//! QUIC) with user/password authentication, with certificates this test
//! makes itself with deploy/make-certs.sh (openssl). A client with the
//! master site's config engages; one without credentials, and one with a
//! wrong password, reach no session: the server never sees a handshake.
//!
//! The gains are `wan`'s: the test is about security, and QUIC's handshake
//! and encryption beside two 10 kHz loops must not be able to push the
//! measured round trip past what the gains tolerate.

mod support;
use std::path::{Path, PathBuf};
use std::process::Command;
use support::*;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A fresh directory with certs/ (made by make-certs.sh) and the two
/// documented configs, plus the two bad client configs.
fn site_dir() -> PathBuf {
    let dir = std::env::temp_dir().join(format!("teleop-secured-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(&dir).unwrap();
    let st = Command::new("sh")
        .arg(repo().join("deploy/make-certs.sh"))
        .arg("127.0.0.1")
        .current_dir(&dir)
        .status()
        .expect("running deploy/make-certs.sh (needs sh and openssl)");
    assert!(st.success(), "make-certs.sh failed: {st}");
    for f in ["slave-site-secure.json5", "master-site-secure.json5"] {
        std::fs::copy(repo().join("deploy/zenoh").join(f), dir.join(f)).unwrap();
    }
    let master = std::fs::read_to_string(dir.join("master-site-secure.json5")).unwrap();
    let wrong = master.replace(
        "password: \"change-me-master-site\"",
        "password: \"not-the-password\"",
    );
    assert_ne!(wrong, master, "the master config's password line moved");
    std::fs::write(dir.join("master-wrong-password.json5"), wrong).unwrap();
    // The same TLS settings without the usrpwd section.
    std::fs::write(
        dir.join("master-no-credentials.json5"),
        r#"{
  mode: "peer",
  listen: { endpoints: [] },
  scouting: { multicast: { enabled: false }, gossip: { enabled: false } },
  transport: { link: { protocols: ["quic"], tls: { root_ca_certificate: "certs/ca.crt" } } },
}"#,
    )
    .unwrap();
    dir
}

fn client_in(dir: &Path, config: &str, port: u16, extra: &[&str]) -> Proc {
    let mut args = strings(&[
        "--zenoh-config",
        config,
        "--connect",
        &format!("quic/127.0.0.1:{port}"),
        "--rig",
        "t",
        "--json",
        "--preset",
        "wan",
    ]);
    args.extend(strings(extra));
    Proc::spawn_in(Some(dir), "teleop-client", "teleop-client", &args)
}

#[test]
fn secured_link_engages_and_keeps_out_clients_without_credentials() {
    let dir = site_dir();
    let port = free_udp_port();
    let mut srv = Proc::spawn_in(
        Some(&dir),
        "teleop-server",
        "teleop-server",
        &strings(&[
            "--zenoh-config",
            "slave-site-secure.json5",
            "--listen",
            &format!("quic/127.0.0.1:{port}"),
            "--rig",
            "t",
            "--json",
            "--preset",
            "wan",
        ]),
    );
    srv.wait_for_line("ready:", secs(60.0));

    // Without credentials, then with a wrong password: no session, so no
    // server found (exit 4) and no handshake at the server.
    for bad in ["master-no-credentials.json5", "master-wrong-password.json5"] {
        let c =
            client_in(&dir, bad, port, &["--duration", "1", "--wait-server", "3"]).wait(secs(60.0));
        let j = c.json();
        assert_eq!(c.status.code(), Some(4), "{bad}: {j}\n{}", c.stderr);
        assert_eq!(j["stop_reason"], "no server", "{bad}: {j}");
    }

    // The documented master-site config engages, over an encrypted link.
    let ok =
        client_in(&dir, "master-site-secure.json5", port, &["--duration", "2"]).wait(secs(60.0));
    let j = ok.json();
    assert!(ok.status.success(), "{j}\n{}", ok.stderr);
    assert_eq!(j["handshake"], "accepted", "{j}");
    assert_eq!(j["server_state_final"], "engaged", "{j}");
    assert!(
        j["link_to_master"]["accepted"].as_u64().unwrap() > 1000,
        "{j}"
    );

    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    // Only the credentialed client ever reached the server.
    assert_eq!(s["handshakes"]["accepted"], 1, "{s}");
    assert_eq!(s["handshakes"]["refused"], 0, "{s}");
    let _ = std::fs::remove_dir_all(&dir);
}
