//! Through the delay relay (`teleop-sim link`, a real process) on TCP, with
//! different delays per direction: the one-way delays the server (T1) and
//! the client (T2) measure from the messages' wall-clock stamps agree with
//! the configured ones within 5 % or 1 ms, and the round trip is their sum.

mod support;
use support::*;

/// 5 % or 1 ms, whichever is larger (the demo's criterion).
fn agrees(configured_s: f64, measured_s: f64) -> bool {
    (measured_s - configured_s).abs() <= (0.05 * configured_s).max(1e-3)
}

#[test]
fn measured_one_way_delays_match_the_configured_ones() {
    let (t1, t2) = (0.040, 0.015);
    let port = free_port();
    // The wan preset is certified for 0.5 s of round trip: 55 ms passes
    // whatever the probes' spikes on a loaded machine.
    let srv = server_on("tcp", port, &["--preset", "wan"]);
    let relay = Relay::start(
        "tcp",
        port,
        &["--t1", &t1.to_string(), "--t2", &t2.to_string()],
    );
    let cli =
        client_on("tcp", relay.port, &["--preset", "wan", "--duration", "2.5"]).wait(secs(90.0));
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}\n{}", cli.stderr);
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    let fin = relay.stop();

    let t1_m = s["link_to_slave"]["one_way_p50_s"]
        .as_f64()
        .expect("server T1");
    let t2_m = c["link_to_master"]["one_way_p50_s"]
        .as_f64()
        .expect("client T2");
    let rtt = c["link_to_master"]["rtt_p50_s"].as_f64().expect("rtt");
    assert!(agrees(t1, t1_m), "T1 configured {t1}, measured {t1_m}");
    assert!(agrees(t2, t2_m), "T2 configured {t2}, measured {t2_m}");
    // The directions are told apart: T1 is the larger.
    assert!(t1_m > t2_m + 0.02, "T1 {t1_m} vs T2 {t2_m}");
    // The echo round trip (no shared clock needed) is the sum.
    assert!(agrees(t1 + t2, rtt), "rtt {rtt} vs {}", t1 + t2);
    // The relay carried the session both ways.
    assert!(fin["c2s"]["forwarded"].as_u64().unwrap() > 1000, "{fin}");
    assert!(fin["s2c"]["forwarded"].as_u64().unwrap() > 1000, "{fin}");
}
