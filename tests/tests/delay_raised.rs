//! Raising the delay above the certified T during a run puts the server in
//! Hold: engaged through a relay adding nothing, then `t1 0.3 t2 0.5` on the
//! relay's stdin makes the round trip ~0.8 s > T = 0.502 s (wan's 0.5 s
//! bound plus the 2.2 ms exchange hold).
//!
//! The `wan` gains, not `loopback`: what is tested is the supervisor's rule,
//! and loopback's 20 ms watchdog leaves no margin for a loaded 2-core
//! machine (seen: a Watchdog hold right after engagement). The server's
//! watchdog is set to 1.5 s: a round trip of 0.8 s is above wan's 0.51 s
//! watchdog, where the stale-echo rule (DESIGN eq. 10.11) would hold first;
//! with 1.5 s neither it nor the forward step's gap (0.3 s) trips, so the
//! one cause is the delay.

mod support;
use support::*;

#[test]
fn raising_the_delay_mid_run_puts_the_server_in_hold() {
    let port = free_port();
    let srv = server_on(
        "tcp",
        port,
        &["--preset", "wan", "--set", "link.watchdog_s=1.5"],
    );
    let mut relay = Relay::start("tcp", port, &[]);
    let mut cli = client_on("tcp", relay.port, &["--preset", "wan", "--duration", "6"]);
    cli.wait_for_line("ENGAGED", secs(60.0));
    relay.command("t1 0.3 t2 0.5");
    relay.wait_event("set", secs(10.0));
    let cli = cli.wait(secs(60.0));
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}");
    assert_eq!(c["server_state_final"], "hold", "{c}\n{}", cli.stderr);
    assert_eq!(c["server_hold_cause_final"], "DelayAboveCertified", "{c}");
    assert_eq!(cli.status.code(), Some(5), "{c}\n{}", cli.stderr);
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    let holds = s["holds"].as_array().expect("holds");
    assert_eq!(holds[0]["cause"], "DelayAboveCertified", "{s}");
    // The round trip measured at the end is above T.
    let t = c["accept"]["certified_delay_s"].as_f64().unwrap();
    let rtt = c["link_to_master"]["rtt_last_s"].as_f64().unwrap();
    assert!(rtt > t, "rtt {rtt} T {t}");
    drop(relay);
}

/// The band between T minus the exchange hold and T: a network round trip
/// there keeps the loops' delay (the round trip plus the hold, as the
/// certificate counts it, DESIGN eq. 9.2) above T, so the server holds; a
/// round trip below the band does not. A 25 Hz exchange makes the hold
/// 80.2 ms wide, so the relay's steps sit 40 ms from either edge (the
/// excess window must then span 32 link periods: 1.5 s).
fn run_at_network_round_trip(below_t_s: f64) -> (serde_json::Value, serde_json::Value, f64) {
    let sets = [
        "--set",
        "link.rate_hz=25",
        "--set",
        "link.delay_excess_window_s=1.5",
    ];
    let cfg = teleop_common::config::Config::preset("wan")
        .unwrap()
        .with_overrides(&[
            "link.rate_hz=25".into(),
            "link.delay_excess_window_s=1.5".into(),
        ])
        .unwrap();
    let t = cfg.certified_delay_s(None);
    let hold = cfg.pair().exchange_hold_delay_s();
    assert!((hold - 0.0802).abs() < 1e-12, "{hold}");
    let port = free_port();
    let mut srv_args = vec!["--preset", "wan"];
    srv_args.extend(sets);
    let srv = server_on("tcp", port, &srv_args);
    let mut relay = Relay::start("tcp", port, &[]);
    let mut cli_args = vec!["--preset", "wan", "--duration", "7"];
    cli_args.extend(sets);
    let mut cli = client_on("tcp", relay.port, &cli_args);
    cli.wait_for_line("ENGAGED", secs(60.0));
    std::thread::sleep(secs(0.5));
    let half = 0.5 * (t - below_t_s);
    relay.command(&format!("t1 {half} t2 {half}"));
    relay.wait_event("set", secs(10.0));
    let cli = cli.wait(secs(60.0));
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}\n{}", cli.stderr);
    // The premise: the server certified the T computed here.
    let certified = c["accept"]["certified_delay_s"].as_f64().unwrap();
    assert!(
        (certified - t).abs() < 1e-9,
        "certified {certified}, expected {t}"
    );
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    drop(relay);
    (c, s, hold)
}

#[test]
fn a_round_trip_inside_the_hold_band_below_t_holds() {
    // Network round trip T - 40 ms: the loops see T + 40 ms.
    let (c, s, hold) = run_at_network_round_trip(0.040);
    assert!(0.040 < hold);
    assert_eq!(c["server_state_final"], "hold", "{c}");
    assert_eq!(c["server_hold_cause_final"], "DelayAboveCertified", "{c}");
    assert_eq!(s["holds"][0]["cause"], "DelayAboveCertified", "{s}");
}

#[test]
fn a_round_trip_below_the_hold_band_stays_engaged() {
    // Network round trip T - hold - 40 ms: the loops see T - 40 ms.
    let hold = 0.0802;
    let (c, s, _) = run_at_network_round_trip(hold + 0.040);
    assert_eq!(c["server_state_final"], "engaged", "{c}");
    // The only holds are the client's leaving and the shutdown.
    let holds = s["holds"].as_array().expect("holds");
    assert!(
        holds
            .iter()
            .all(|h| h["cause"] == "PeerLost" || h["cause"] == "Shutdown"),
        "{s}"
    );
}
