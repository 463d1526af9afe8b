//! The passivity layer on the live path (DESIGN §13), with the real
//! binaries over Zenoh on loopback:
//! - a client whose `passivity.mode` is not the server's is refused, the
//!   reason naming the key and both modes, before any stability check;
//! - a `tdpa` session is accepted with the passivity layer as its stated
//!   guarantee (Llewellyn checked at the loops' own hold T_loc, below T),
//!   and both records carry the port energies: finite, never
//!   decreasing within the session, grown by the contact; what the master
//!   holds of the slave's energies never exceeds what the slave's record
//!   shows it had at that time, and the other way round (eq. 13.5);
//! - both summaries report the layer, the server's with the drift.
//!
//! Nothing here is about timing: the watchdog is widened for a loaded
//! 2-core machine, and the records are compared with 2 ms of slack on
//! their wall-clock stamps (the two processes' clock offsets).

mod support;
use support::*;
use teleop_common::config::Config;
use teleop_common::record::Row;
use teleop_sim::record::read_csv;

/// Slack on the two records' wall-clock alignment [s].
const ALIGN_S: f64 = 2e-3;

/// The energy columns of a row: (own in, own out, peer in, peer out,
/// dissipated).
fn energies(r: &Row) -> Option<[f64; 5]> {
    Some([
        r.energy_in_j?,
        r.energy_out_j?,
        r.peer_energy_in_j?,
        r.peer_energy_out_j?,
        r.dissipated_j?,
    ])
}

/// Every row has the layer's columns, finite, >= 0, never decreasing (one
/// session); returns the last row's.
fn check_grow(name: &str, rows: &[Row]) -> [f64; 5] {
    assert!(!rows.is_empty(), "{name}: no rows");
    let mut last = [0.0; 5];
    for (i, r) in rows.iter().enumerate() {
        let e = energies(r).unwrap_or_else(|| panic!("{name} row {i}: no energy columns"));
        for (k, (now, before)) in e.iter().zip(last.iter()).enumerate() {
            assert!(
                now.is_finite() && *now >= 0.0,
                "{name} row {i}: column {k} = {now}"
            );
            assert!(
                now >= before,
                "{name} row {i}: column {k} fell from {before} to {now}"
            );
        }
        last = e;
    }
    last
}

/// What `held`'s record (peer columns) shows of the energies `sender`'s
/// record (own columns) had: never more, at any time, with [`ALIGN_S`] of
/// slack on the stamps. Returns how many rows were compared.
fn check_never_ahead(held_name: &str, held: &[Row], sender: &[Row]) -> usize {
    let stamps: Vec<f64> = sender.iter().map(|r| r.unix_s.unwrap()).collect();
    let mut compared = 0;
    for (i, r) in held.iter().enumerate() {
        let t = r.unix_s.unwrap();
        // The sender's last row at t + slack.
        let k = stamps.partition_point(|s| *s <= t + ALIGN_S);
        let (pin, pout) = (r.peer_energy_in_j.unwrap(), r.peer_energy_out_j.unwrap());
        if k == 0 {
            assert!(
                pin == 0.0 && pout == 0.0,
                "{held_name} row {i}: peer energies before the peer's first row"
            );
            continue;
        }
        let s = &sender[k - 1];
        let (sin, sout) = (s.energy_in_j.unwrap(), s.energy_out_j.unwrap());
        assert!(
            pin <= sin && pout <= sout,
            "{held_name} row {i} (t {t}): holds the peer's in {pin} out {pout}, its record had \
             in {sin} out {sout}"
        );
        compared += 1;
    }
    compared
}

#[test]
fn a_tdpa_session_states_its_guarantee_records_the_energies_and_a_mismatch_is_refused() {
    let dir = std::env::temp_dir().join(format!("teleop-live-tdpa-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (srv_rec, cli_rec) = (dir.join("server.csv"), dir.join("client.csv"));
    let port = free_port();
    let tdpa = ["--set", "passivity.mode=tdpa"];
    let srv = server(
        port,
        &[
            "--preset",
            "loopback",
            tdpa[0],
            tdpa[1],
            // Margin for a loaded machine's stalls: not what is tested.
            "--set",
            "link.watchdog_s=0.5",
            "--record",
            srv_rec.to_str().unwrap(),
        ],
    );

    // A client without the layer: refused, naming the key and both modes.
    let off = client(port, &["--preset", "loopback", "--duration", "1"]).wait(secs(60.0));
    assert_eq!(off.status.code(), Some(3), "{}", off.stderr);
    let c = off.json();
    assert_eq!(c["handshake"], "refused", "{c}");
    let why = c["refusal"].as_str().unwrap();
    for want in [
        "passivity.mode = off on the client",
        "passivity.mode = tdpa on the server",
    ] {
        assert!(why.contains(want), "missing {want:?} in: {why}");
    }

    // The session: the simulated operator approaches and presses the cell
    // (it punctures about 6 s after engagement on an idle machine; a loaded
    // one runs the simulated hand slower, and the puncture is not tested).
    let cli = client(
        port,
        &[
            "--preset",
            "loopback",
            tdpa[0],
            tdpa[1],
            "--duration",
            "9",
            "--record",
            cli_rec.to_str().unwrap(),
        ],
    )
    .wait(secs(120.0));
    assert!(cli.status.success(), "{}\n{}", cli.status, cli.stderr);
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}");
    let a = &c["accept"];
    assert_eq!(a["guarantee"], "passivity_layer", "{a}");
    let cfg = Config::preset("loopback").unwrap();
    let t_loc = cfg.pair().local_hold_delay_s();
    let checked = a["checked_delay_s"].as_f64().unwrap();
    assert!((checked - t_loc).abs() < 1e-12, "checked at {checked} s");
    assert!(checked < a["certified_delay_s"].as_f64().unwrap(), "{a}");
    assert!(
        cli.stderr.contains("guarantee: passivity layer (tdpa)"),
        "the client prints the guarantee:\n{}",
        cli.stderr
    );
    let cp = &c["passivity"];
    assert!(cp["figures"]["own"]["in_j"].as_f64().unwrap() > 0.0, "{cp}");
    assert!(cp["drift_m"].is_null(), "the master has no drift: {cp}");

    srv.terminate();
    let s = srv.wait(secs(60.0));
    assert!(s.status.success(), "{}\n{}", s.status, s.stderr);
    let sj = s.json();
    let sp = &sj["passivity"];
    assert!(
        sp["figures"]["peer"]["in_j"].as_f64().unwrap() > 0.0,
        "{sp}"
    );
    assert!(sp["drift_m"].as_f64().unwrap().is_finite(), "{sp}");
    assert!(sp["drift_peak_m"].as_f64().unwrap() >= 0.0, "{sp}");

    let srv_rows = read_csv(&srv_rec).unwrap_or_else(|e| panic!("{e:#}"));
    let cli_rows = read_csv(&cli_rec).unwrap_or_else(|e| panic!("{e:#}"));
    assert!(srv_rows
        .iter()
        .all(|r| r.drift_m.is_some_and(f64::is_finite)));
    assert!(cli_rows.iter().all(|r| r.drift_m.is_none()));
    let srv_last = check_grow("server.csv", &srv_rows);
    let cli_last = check_grow("client.csv", &cli_rows);
    // The contact put energy in at the handle, and the slave heard of it;
    // the cell took energy out at the needle, and the master heard of it.
    assert!(
        cli_last[0] > 0.0 && srv_last[2] > 0.0,
        "{cli_last:?} {srv_last:?}"
    );
    assert!(
        srv_last[1] > 0.0 && cli_last[3] > 0.0,
        "{cli_last:?} {srv_last:?}"
    );
    // eq. 13.5: what a side holds of its peer is what the peer had sent.
    let n = check_never_ahead("client.csv", &cli_rows, &srv_rows);
    assert!(
        n > cli_rows.len() / 2,
        "{n} of {} rows compared",
        cli_rows.len()
    );
    let n = check_never_ahead("server.csv", &srv_rows, &cli_rows);
    assert!(n > 10_000, "{n} of {} rows compared", srv_rows.len());
    let _ = std::fs::remove_dir_all(&dir);
}
