//! Only the token holder controls: a second client is refused while the
//! first one is engaged, and the first one is not disturbed.

mod support;
use support::*;

#[test]
fn a_second_client_is_refused_while_one_is_engaged() {
    let port = free_port();
    // wan gains (certified for 0.5 s): this test is not about the
    // certificate, which probes on a loaded 2-core machine can push past the
    // the loopback gains' tolerance (12.3 ms then, 48.8 ms since the as-built check; seen: a refusal at 14.8 ms).
    let srv = server(port, &["--preset", "wan", "--set", "link.watchdog_s=0.2"]);
    let mut a = client(
        port,
        &["--preset", "wan", "--client-id", "alice", "--duration", "4"],
    );
    a.wait_for_line("ENGAGED", secs(30.0));
    let b = client(
        port,
        &["--preset", "wan", "--client-id", "bob", "--duration", "1"],
    )
    .wait(secs(30.0));
    assert_eq!(b.status.code(), Some(3), "{}\n{}", b.stdout, b.stderr);
    let bj = b.json();
    assert_eq!(bj["handshake"], "refused");
    let why = bj["refusal"].as_str().unwrap();
    assert!(why.contains("in use by client \"alice\""), "{why}");
    let a = a.wait(secs(30.0));
    assert!(a.status.success(), "{}", a.stderr);
    let aj = a.json();
    assert_eq!(aj["server_state_final"], "engaged", "{aj}");
    srv.terminate();
    let sj = srv.wait(secs(30.0)).json();
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
    assert_eq!(sj["handshakes"]["refused"], 1, "{sj}");
    // Alice's session ran to its end without a hold.
    let holds = sj["holds"].as_array().unwrap();
    assert_eq!(holds.len(), 1, "{sj}");
    assert_eq!(holds[0]["cause"], "PeerLost", "{sj}");
}
