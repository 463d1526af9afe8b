//! kill -9 of the client: the server holds within the watchdog time, the
//! voltage never steps, the record stays intact, and a restarted client
//! engages again.

mod support;
use support::*;
use teleop_common::config::Config;
use teleop_sim::record::{read_csv, STATE_ENGAGED, STATE_HOLD};

#[test]
fn kill_9_holds_within_the_watchdog_and_a_restarted_client_engages_again() {
    let dir = std::env::temp_dir().join(format!("teleop-crash-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let record = dir.join("server.csv");
    let port = free_port();
    // wan gains (certified for 0.5 s): this test is not about the
    // certificate, which probes on a loaded 2-core machine can push past the
    // the loopback gains' tolerance (12.3 ms then, 48.8 ms since the as-built check; seen: a refusal at 14.8 ms). A
    // 250 ms watchdog, not loopback's 20 ms: a 100 ms stall of this VM (seen
    // once in CI) held the restarted client's session on it, a cause this
    // test does not test; the kill -9 must still be held within it.
    let srv = server(
        port,
        &[
            "--preset",
            "wan",
            "--record",
            record.to_str().unwrap(),
            "--set",
            "link.watchdog_s=0.25",
        ],
    );
    let mut first = client(
        port,
        &["--preset", "wan", "--client-id", "op", "--duration", "60"],
    );
    first.wait_for_line("ENGAGED", secs(30.0));
    std::thread::sleep(secs(1.0));
    first.kill9();
    let _ = first.wait(secs(10.0));
    std::thread::sleep(secs(0.5));

    let again = client(
        port,
        &["--preset", "wan", "--client-id", "op", "--duration", "1.5"],
    )
    .wait(secs(30.0));
    assert!(again.status.success(), "{}", again.stderr);
    let aj = again.json();
    assert_eq!(aj["handshake"], "accepted", "{aj}");
    assert_eq!(aj["server_state_final"], "engaged", "{aj}");

    srv.terminate();
    let s = srv.wait(secs(30.0));
    assert!(s.status.success(), "{}", s.stderr);
    let sj = s.json();
    assert_eq!(sj["handshakes"]["accepted"], 2, "{sj}");
    // The first hold is the crash, noticed well within the watchdog time.
    let mut cfg = Config::preset("wan").unwrap();
    cfg.link.watchdog_s = 0.25;
    let t = sj["sessions"][0]["certified_delay_s"].as_f64().unwrap();
    let watchdog = cfg.watchdog_s(t);
    let hold = &sj["holds"][0];
    assert!(
        hold["cause"] == "PeerLost" || hold["cause"] == "Watchdog",
        "{hold}"
    );
    let late = hold["since_last_master_s"].as_f64().unwrap();
    assert!(
        late <= watchdog + 1e-3,
        "held {late} s after the last message, watchdog {watchdog} s"
    );
    // The restarted client engaged again: a second session, ended by its
    // own exit (PeerLost), then the shutdown.
    assert_eq!(sj["sessions"].as_array().unwrap().len(), 2, "{sj}");
    assert_eq!(sj["holds"][1]["cause"], "PeerLost", "{sj}");

    // The record: every row parses, none was dropped, it reaches the end.
    let info = &sj["record"];
    assert_eq!(info["rows_dropped"], 0, "{info}");
    let rows = read_csv(&record).unwrap();
    assert_eq!(rows.len() as u64, info["rows_written"].as_u64().unwrap());
    let engaged = rows
        .iter()
        .filter(|r| r.state == Some(STATE_ENGAGED))
        .count();
    let held = rows.iter().filter(|r| r.state == Some(STATE_HOLD)).count();
    assert!(
        engaged > 10_000 && held > 1000,
        "engaged {engaged}, hold {held} rows"
    );
    // No voltage step beyond the slew limit, across every transition.
    let max_step = cfg.slave.amplifier.slew_v_per_s / cfg.slave.rate_hz * (1.0 + 1e-9);
    let v: Vec<f64> = rows.iter().map(|r| r.voltage_v.unwrap()).collect();
    let (k, worst) = v
        .windows(2)
        .map(|w| (w[1] - w[0]).abs())
        .enumerate()
        .fold((0, 0.0), |a, (k, d)| if d > a.1 { (k, d) } else { a });
    assert!(
        worst <= max_step,
        "voltage step {worst} V at row {k} > {max_step} V"
    );
    // The stage ended at 0 V after ramping down.
    assert_eq!(*v.last().unwrap(), 0.0);
    std::fs::remove_dir_all(&dir).ok();
}
