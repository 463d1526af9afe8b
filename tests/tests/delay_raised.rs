//! Raising the delay above the certified T during a run puts the server in
//! Hold: engaged through a relay adding nothing, then `t1 0.3 t2 0.5` on the
//! relay's stdin makes the round trip ~0.8 s > T = 0.602 s.
//!
//! The `wan` gains, not `loopback`: what is tested is the supervisor's rule,
//! and loopback's 20 ms watchdog and 12.3 ms tolerance leave no margin for a
//! loaded 2-core machine (seen: a Watchdog hold right after engagement).
//! The forward step (0.3 s) stays inside wan's 0.61 s watchdog, so the one
//! cause is the delay.

mod support;
use support::*;

#[test]
fn raising_the_delay_mid_run_puts_the_server_in_hold() {
    let port = free_port();
    let srv = server_on("tcp", port, &["--preset", "wan"]);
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
