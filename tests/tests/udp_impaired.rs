//! Zenoh over UDP through the relay with 2 % loss each way and 0.5 ms of
//! jitter: the loops keep their rate, the lost messages are counted (by
//! sequence number) rather than stalling anything, and the session stays
//! engaged to its end (the watchdog tolerates a lost message).

mod support;
use support::*;

#[test]
fn loss_and_jitter_on_udp_do_not_stall_the_loops() {
    let port = free_udp_port();
    // wan gains (certified for 0.5 s): the test is about the loops under loss,
    // not about the certificate, which a lost or late probe on a loaded
    // machine can push past what the loopback gains tolerate (48.8 ms).
    let srv = server_on("udp", port, &["--preset", "wan"]);
    let relay = Relay::start(
        "udp",
        port,
        &[
            "--t1", "0.001", "--t2", "0.001", "--jitter", "0.0005", "--loss", "0.02", "--seed", "7",
        ],
    );
    let cli =
        client_on("udp", relay.port, &["--preset", "wan", "--duration", "3"]).wait(secs(90.0));
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}\n{}", cli.stderr);
    assert!(cli.status.success(), "{}", cli.stderr);
    assert_eq!(c["server_state_final"], "engaged", "{c}");
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    let fin = relay.stop();

    // Loss happened both ways and was seen as loss by the receivers.
    let dropped_c2s = fin["c2s"]["dropped_loss"].as_u64().unwrap();
    let dropped_s2c = fin["s2c"]["dropped_loss"].as_u64().unwrap();
    assert!(dropped_c2s > 0 && dropped_s2c > 0, "{fin}");
    assert!(s["link_to_slave"]["lost"].as_u64().unwrap() > 0, "{s}");
    assert!(c["link_to_master"]["lost"].as_u64().unwrap() > 0, "{c}");
    // No hold while the client was there (the only hold is the PeerLost
    // after it exits).
    for h in s["holds"].as_array().unwrap() {
        assert_ne!(h["cause"], "Watchdog", "{s}");
        assert_ne!(h["cause"], "DelayAboveCertified", "{s}");
    }
    // Both loops ran near their rate: neither waited on the link (a loop
    // that waited for a lost message would fall far below). 15 %, not 10:
    // the loops run without real-time priority here, and a loaded machine's
    // stalls count as missed ticks, which this test does not test.
    let slave = s["slave_rate_hz"].as_f64().unwrap();
    let master = c["master_rate_hz"].as_f64().unwrap();
    assert!(
        slave > 8_500.0 && master > 8_500.0,
        "slave {slave} Hz, master {master} Hz"
    );
    // Messages still flowed at ~the link rate minus the loss.
    let rx = c["link_to_master"]["accepted"].as_u64().unwrap();
    assert!(rx > 2_000, "{c}");
}
