//! The secured deployment of deploy/zenoh/*-secure.json5: TLS 1.3 (inside
//! QUIC) with mutual TLS, user/password authentication and the slave site's
//! access control, with the directories deploy/make-certs.sh writes (run
//! here, with openssl). The master site's generated config engages from its
//! own directory; a client without credentials, with a wrong password, or
//! without the master site's client certificate reaches no session: the
//! server never sees a handshake.
//!
//! The gains are `wan`'s: the test is about security, and QUIC's handshake
//! and encryption beside two 10 kHz loops must not be able to push the
//! measured round trip past what the gains tolerate.

mod support;
use support::*;

#[test]
fn secured_link_engages_and_keeps_out_clients_without_credentials() {
    let sites = make_sites("secured");
    let password = sites.password("master-site");
    let (key, crt) = sites.master_cert();
    // The master site's certificate, but no user and password.
    let no_credentials = sites.session_config("no-credentials", "peer", None, Some((&key, &crt)));
    // The master site's certificate and user, a wrong password.
    let wrong_password = sites.session_config(
        "wrong-password",
        "peer",
        Some(("master-site", "not-the-password")),
        Some((&key, &crt)),
    );
    // The right user and password, but no client certificate: mutual TLS
    // refuses the link before user/password is asked.
    let no_certificate = sites.session_config(
        "no-certificate",
        "peer",
        Some(("master-site", &password)),
        None,
    );

    let port = free_udp_port();
    let srv = secured_server(&sites, port, &[]);

    // No session, so no server found (exit 4) and no handshake at the server.
    for bad in [&no_credentials, &wrong_password, &no_certificate] {
        let c = secured_client(
            &sites,
            bad.to_str().unwrap(),
            port,
            &["--duration", "1", "--wait-server", "3"],
        )
        .wait(secs(60.0));
        let j = c.json();
        let name = bad.display();
        assert_eq!(c.status.code(), Some(4), "{name}: {j}\n{}", c.stderr);
        assert_eq!(j["stop_reason"], "no server", "{name}: {j}");
    }

    // The master site's generated config engages, over an encrypted link.
    let (ok, delay_refusals) = engaged_client(
        || {
            secured_client(
                &sites,
                "master-site-secure.json5",
                port,
                &["--duration", "2"],
            )
        },
        3,
        secs(90.0),
    );
    let ok = ok.wait(secs(60.0));
    let j = ok.json();
    assert!(ok.status.success(), "{j}\n{}", ok.stderr);
    assert_eq!(j["handshake"], "accepted", "{j}");
    // Engaged to the end, unless this loaded machine stalled a loop for
    // longer than the link tolerates: the timing hold such a stall causes by
    // itself is noted, anything else fails.
    match (
        j["server_state_final"].as_str(),
        j["server_hold_cause_final"].as_str(),
    ) {
        (Some("engaged"), _) => {}
        (Some("hold"), Some(c @ ("Watchdog" | "DelayAboveCertified"))) => {
            eprintln!("note: a stalled loop held the session ({c})")
        }
        _ => panic!("the session did not stay engaged: {j}"),
    }
    assert!(
        j["link_to_master"]["accepted"].as_u64().unwrap() > 1000,
        "{j}"
    );

    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    // Only the credentialed client ever reached the server.
    assert_eq!(s["handshakes"]["accepted"], 1, "{s}");
    assert_eq!(s["handshakes"]["refused"], delay_refusals, "{s}");
}
