//! A routed deployment: one Zenoh router per site (teleop-router), the
//! routers connected to each other, the server and the client connected as
//! Zenoh *clients* to their own site's router only. The handshake, the
//! engagement and both state streams go through the two routers.
//!
//! The gains are `wan`'s: this test is about routing, not about how much
//! delay the gains tolerate. Through two routers beside two 10 kHz loops on
//! a 2-core machine the handshake's probes measured a p99 of up to 7.6 ms,
//! which with the exchange's hold exceeded what `loopback` tolerated (12.3 ms then, 48.8 ms now)
//! and would make the test fail on a slow run for a reason it does not test.

mod support;
use support::*;

#[test]
fn handshake_and_session_through_two_routers() {
    let (p_slave_site, p_master_site) = (free_port(), free_port());
    let r_slave = router(&["--listen", &endpoint(p_slave_site)]);
    let r_master = router(&[
        "--listen",
        &endpoint(p_master_site),
        "--connect",
        &endpoint(p_slave_site),
    ]);
    let srv = server_with(&[
        "--mode",
        "client",
        "--connect",
        &endpoint(p_slave_site),
        "--preset",
        "wan",
    ]);
    let cli = client_with(&[
        "--mode",
        "client",
        "--connect",
        &endpoint(p_master_site),
        "--preset",
        "wan",
        "--duration",
        "2",
    ])
    .wait(secs(90.0));
    let c = cli.json();
    assert!(cli.status.success(), "{}\n{}", cli.status, cli.stderr);
    assert_eq!(c["handshake"], "accepted", "{c}");
    assert_eq!(c["server_state_final"], "engaged", "{c}");
    assert!(
        c["link_to_master"]["accepted"].as_u64().unwrap() > 1000,
        "{c}"
    );
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    assert_eq!(s["handshakes"]["accepted"], 1, "{s}");
    assert!(
        s["link_to_slave"]["accepted"].as_u64().unwrap() > 1000,
        "{s}"
    );
    // Both routers were needed: stopping them is clean.
    for r in [r_master, r_slave] {
        r.terminate();
        let e = r.wait(secs(30.0));
        assert!(e.status.success(), "{}", e.stderr);
    }
}
