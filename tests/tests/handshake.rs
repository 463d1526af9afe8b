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
    // Up to three clients: on a loaded 2-core machine, two stalls during
    // the probes can raise the measured p99 past the 48.8 ms loopback
    // tolerates, and the server is right to refuse then. Such a refusal must
    // name a round trip above the declared bound's T; any other refusal, or
    // three in a row, fails.
    let cfg = Config::preset("loopback").unwrap();
    let mut attempt = 0;
    let (cli, c) = loop {
        attempt += 1;
        let cli = client(port, &["--preset", "loopback", "--duration", "1.5"]).wait(secs(60.0));
        let c = cli.json();
        if c["handshake"] == "refused" && attempt < 3 {
            let why = c["refusal"].as_str().unwrap_or_default().to_string();
            let at_s = why
                .split("every round-trip delay up to ")
                .nth(1)
                .and_then(|r| r.split(" ms").next())
                .and_then(|ms| ms.parse::<f64>().ok())
                .map(|ms| ms * 1e-3);
            assert!(
                at_s.is_some_and(|t| t > cfg.certified_delay_s(None)),
                "refused for another reason than a slow machine: {why}"
            );
            eprintln!("attempt {attempt} refused on a slow round trip: {why}");
            continue;
        }
        break (cli, c);
    };
    assert!(
        cli.status.success(),
        "client failed: {}\n{}",
        cli.status,
        cli.stderr
    );
    assert_eq!(c["handshake"], "accepted", "{c}");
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
    assert_eq!(sj["handshakes"]["refused"], attempt - 1, "{sj}");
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
        // The paper's loops as built are unstable even without delay
        // (docs/DESIGN.md §12): no delay to tolerate.
        "they are not stable even without delay",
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
