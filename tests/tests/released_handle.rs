//! The operator lets go of the handle: the real client with its simulated
//! hand released (no stiffness, no damping) against the real server, the
//! `loopback` gains. Llewellyn's certificate covers this termination (a
//! force source of zero is passive), so the loops must stay quiet: before
//! the as-built check (DESIGN §12) the handle oscillated against its
//! torque limit and the stage voltage sat at its limits on about half of
//! the samples, the reference buzzing by 0.78 um peak to peak.

mod support;
use support::*;
use teleop_common::config::Config;
use teleop_sim::record::{read_csv, STATE_ENGAGED};

#[test]
fn a_released_handle_keeps_the_rig_quiet() {
    let dir = std::env::temp_dir().join(format!("teleop-released-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let record = dir.join("server.csv");
    let port = free_port();
    // A 300 ms watchdog: this VM stalls ~100 ms at times, which would hold
    // loopback's 20 ms watchdog; this test is about the released handle.
    let srv = server(
        port,
        &[
            "--preset",
            "loopback",
            "--record",
            record.to_str().unwrap(),
            "--set",
            "link.watchdog_s=0.3",
        ],
    );
    let cli = client(
        port,
        &[
            "--preset",
            "loopback",
            "--duration",
            "4",
            "--set",
            "world.operator.hand_stiffness_n_per_m=0",
            "--set",
            "world.operator.hand_damping_n_s_per_m=0",
        ],
    )
    .wait(secs(60.0));
    assert!(cli.status.success(), "{}", cli.stderr);
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}");
    srv.terminate();
    let s = srv.wait(secs(30.0));
    assert!(s.status.success(), "{}", s.stderr);
    let sj = s.json();
    // No hold while the client was there (its leaving and the shutdown
    // come after).
    let holds = sj["holds"].as_array().expect("holds");
    assert!(
        holds
            .iter()
            .all(|h| h["cause"] == "PeerLost" || h["cause"] == "Shutdown"),
        "{sj}"
    );

    let cfg = Config::preset("loopback").unwrap();
    let (v_min, v_max) = (cfg.slave.amplifier.min_v, cfg.slave.amplifier.max_v);
    let rows = read_csv(&record).unwrap();
    let engaged: Vec<_> = rows
        .iter()
        .filter(|r| r.state == Some(STATE_ENGAGED))
        .collect();
    // At least 3 s of the 4 s engaged at 10 kHz (the record is every sample).
    assert!(engaged.len() > 20_000, "{} engaged rows", engaged.len());
    let at_limit = engaged
        .iter()
        .filter(|r| {
            let v = r.voltage_v.unwrap();
            v <= v_min + 1e-6 || v >= v_max - 1e-6
        })
        .count();
    let pct = 100.0 * at_limit as f64 / engaged.len() as f64;
    assert!(
        pct < 1.0,
        "voltage at its limits on {pct:.1} % of the engaged samples"
    );
    // The handle rests where it was let go: the reference stays put (after
    // the first 0.2 s, the engagement).
    let settled = &engaged[2_000..];
    let (lo, hi) = settled
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), r| {
            let x = r.slave_reference_m.unwrap();
            (lo.min(x), hi.max(x))
        });
    assert!(
        hi - lo < 0.1e-6,
        "the reference moved by {:.3} um peak to peak with the handle released",
        (hi - lo) * 1e6
    );
    let _ = std::fs::remove_dir_all(&dir);
}
