//! A preset whose gains do not tolerate the delay the handshake measures is
//! refused: the loopback preset tolerates 48.8 ms of round trip; through a
//! relay adding 40 ms (certified T = 1.5 x 40 + 2.2 = 62 ms) the client is
//! told why and exits with status 3, and the stage never leaves its parked
//! position.

mod support;
use support::*;

#[test]
fn a_delay_the_gains_cannot_tolerate_is_refused_at_the_handshake() {
    let port = free_port();
    let srv = server_on("tcp", port, &["--preset", "loopback"]);
    let relay = Relay::start("tcp", port, &["--t1", "0.030", "--t2", "0.010"]);
    let cli = client_on(
        "tcp",
        relay.port,
        &["--preset", "loopback", "--duration", "2"],
    )
    .wait(secs(90.0));
    let c = cli.json();
    assert_eq!(cli.status.code(), Some(3), "{c}\n{}", cli.stderr);
    assert_eq!(c["handshake"], "refused", "{c}");
    let why = c["refusal"].as_str().unwrap_or_default();
    assert!(why.contains("not absolutely stable"), "{why}");
    assert!(why.contains("tolerate at most"), "{why}");
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    assert_eq!(s["handshakes"]["accepted"], 0, "{s}");
    assert!(s["handshakes"]["refused"].as_u64().unwrap() >= 1, "{s}");
    drop(relay);
}
