//! The handshake over real Zenoh between the real binaries: accepted for the
//! `loopback` preset (with a certified delay that includes the exchange's
//! sample-and-hold), refused for `paper` with the reason.

mod support;
use support::*;
use teleop_common::config::Config;

#[test]
fn loopback_is_accepted_and_paper_is_refused_with_the_reason() {
    // loopback: accepted, engaged, both streams flowing.
    let port = free_port();
    let srv = server(
        port,
        &["--preset", "loopback", "--set", "link.watchdog_s=0.2"],
    );
    let cli = client(port, &["--preset", "loopback", "--duration", "1.5"]).wait(secs(60.0));
    let c = cli.json();
    assert!(
        cli.status.success(),
        "client failed: {}\n{}",
        cli.status,
        cli.stderr
    );
    assert_eq!(c["handshake"], "accepted", "{c}");
    let cfg = Config::preset("loopback").unwrap();
    let t = c["accept"]["certified_delay_s"].as_f64().unwrap();
    // At least the declared bound plus the sample-and-hold (10.2 ms).
    assert!(t >= cfg.certified_delay_s(None) - 1e-12, "T = {t}");
    assert!(c["accept"]["eta_min"].as_f64().unwrap() >= 1.0 - 1e-6);
    assert_eq!(c["server_state_final"], "engaged", "{c}");
    assert!(
        c["link_to_master"]["accepted"].as_u64().unwrap() > 100,
        "{c}"
    );
    assert!(c["rtt_p50_us"].as_f64().is_some(), "{c}");
    srv.terminate();
    let s = srv.wait(secs(30.0));
    assert!(
        s.status.success(),
        "server failed: {}\n{}",
        s.status,
        s.stderr
    );
    let sj = s.json();
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
    assert_eq!(sj["sessions"][0]["client_id"], "operator");
    assert!(
        sj["sessions"][0]["server_rtt_p99_s"].as_f64().is_some(),
        "{sj}"
    );
    assert!(
        sj["link_to_slave"]["accepted"].as_u64().unwrap() > 100,
        "{sj}"
    );
    assert_eq!(sj["ramped_down"], true, "{sj}");
    assert_eq!(sj["stop_reason"], "SIGTERM");

    // paper: refused, the client says why and exits 3.
    let port = free_port();
    let srv = server(port, &["--preset", "paper"]);
    let cli = client(port, &["--preset", "paper", "--duration", "1"]).wait(secs(60.0));
    assert_eq!(cli.status.code(), Some(3), "{}\n{}", cli.stdout, cli.stderr);
    let c = cli.json();
    assert_eq!(c["handshake"], "refused");
    let why = c["refusal"].as_str().unwrap();
    for part in [
        "not absolutely stable",
        "eta_min",
        "they tolerate at most",
        "  - ",
    ] {
        assert!(why.contains(part), "{part:?} missing from {why}");
    }
    assert!(
        cli.stderr.contains("not absolutely stable"),
        "{}",
        cli.stderr
    );
    srv.terminate();
    let sj = srv.wait(secs(30.0)).json();
    assert_eq!(sj["handshakes"]["accepted"], 0, "{sj}");
    assert_eq!(sj["handshakes"]["refused"], 1, "{sj}");
    assert_eq!(sj["state_final"], "hold", "{sj}");
    assert!(sj["holds"].as_array().unwrap().is_empty(), "{sj}");
}
