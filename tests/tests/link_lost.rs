//! A silent link while both processes live (DESIGN §10, eqs. 10.11-10.12):
//! a one-way outage through the relay in each direction, and kill -9 of
//! the server on UDP (no TCP close to tell the client). The client notices
//! a silent slave stream within the session's watchdog, fades the rendered
//! force to zero, damps the handle, says LINK LOST; the server holds on the
//! client's stale echo as it holds on a missing master.
//!
//! `wan` gains (certified for 0.5 s, watchdog 0.512 s): these tests are
//! about the watch, not the certificate, and a 2-core machine under load
//! stalls for tens of milliseconds, which would trip loopback's 20 ms
//! watchdog for reasons these tests do not test.

mod support;
use std::path::{Path, PathBuf};
use std::time::{SystemTime, UNIX_EPOCH};
use support::*;
use teleop_common::config::Config;
use teleop_common::record::Row;
use teleop_sim::record::read_csv;

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-linklost-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

fn rows(path: &Path) -> Vec<Row> {
    read_csv(path).unwrap_or_else(|e| panic!("{}: {e:#}", path.display()))
}

/// The watchdog and fade the client runs with under `wan`.
fn wan_watch_s(certified_delay_s: f64) -> (f64, f64) {
    let cfg = Config::preset("wan").unwrap();
    (
        cfg.watchdog_s(certified_delay_s),
        cfg.master.link_lost_fade_s,
    )
}

/// What the client's record shows of the loss after `cut_unix_s`: the
/// rendered force is the reflected one times a gain that falls from 1 to 0
/// (never above the reflected force, never growing back), and 0 from at
/// most watchdog + fade + `margin_s` after the cut to the end.
fn assert_faded_out(rows: &[Row], cut_unix_s: f64, watchdog_s: f64, fade_s: f64, margin_s: f64) {
    let before: Vec<&Row> = rows
        .iter()
        .filter(|r| r.unix_s.is_some_and(|u| u < cut_unix_s))
        .collect();
    // The force was rendered before the cut (the load cell's noise is
    // enough): the zero after it is the fade's, not the force's.
    assert!(
        before
            .iter()
            .any(|r| r.rendered_force_n.is_some_and(|f| f != 0.0)),
        "no force was rendered before the cut"
    );
    let after: Vec<&Row> = rows
        .iter()
        .filter(|r| r.unix_s.is_some_and(|u| u >= cut_unix_s))
        .collect();
    assert!(after.len() > 1000, "{} rows after the cut", after.len());
    let mut last_gain = 1.0f64;
    let mut zero_since: Option<f64> = None;
    for r in &after {
        let (Some(rendered), Some(reflected)) = (r.rendered_force_n, r.kf_fe_received_n) else {
            panic!("a master row without its forces: {r:?}");
        };
        assert!(
            rendered.abs() <= reflected.abs() + 1e-15,
            "rendered {rendered} N above the reflected {reflected} N"
        );
        if reflected.abs() > 1e-9 {
            let gain = rendered / reflected;
            assert!(
                (-1e-9..=last_gain + 1e-9).contains(&gain),
                "gain {gain} after {last_gain}"
            );
            last_gain = gain;
        }
        match (rendered == 0.0, zero_since) {
            (true, None) => zero_since = r.unix_s,
            (false, Some(z)) => panic!("force rendered again after it faded out at {z}: {r:?}"),
            _ => {}
        }
    }
    let zero_at = zero_since.expect("the rendered force never reached 0");
    let bound = watchdog_s + fade_s + margin_s;
    assert!(
        zero_at - cut_unix_s <= bound,
        "the force reached 0 {} s after the cut, bound {bound} s",
        zero_at - cut_unix_s
    );
    // Not before the watchdog either: a live stream is never faded.
    assert!(
        zero_at - cut_unix_s >= watchdog_s,
        "faded out {} s after the cut, before the watchdog {watchdog_s} s",
        zero_at - cut_unix_s
    );
}

#[test]
fn a_silent_slave_stream_fades_the_force_out_and_the_server_holds_on_the_stale_echo() {
    let dir = temp_dir("s2c");
    let (srv_rec, cli_rec) = (dir.join("server.csv"), dir.join("client.csv"));
    let port = free_udp_port();
    let srv = server_on(
        "udp",
        port,
        &["--preset", "wan", "--record", srv_rec.to_str().unwrap()],
    );
    let mut relay = Relay::start("udp", port, &["--t1", "0.001", "--t2", "0.001"]);
    let mut cli = client_on(
        "udp",
        relay.port,
        &[
            "--preset",
            "wan",
            "--duration",
            "7",
            "--record",
            cli_rec.to_str().unwrap(),
        ],
    );
    cli.wait_for_line("ENGAGED", secs(60.0));
    std::thread::sleep(secs(1.0));
    let cut = unix_now_s();
    relay.command("loss_s2c 1");
    relay.wait_event("set", secs(10.0));
    cli.wait_for_line("LINK LOST", secs(20.0));
    let c = cli.wait(secs(60.0));
    let cj = c.json();
    srv.terminate();
    let s = srv.wait(secs(30.0));
    let sj = s.json();
    let fin = relay.stop();
    assert!(fin["s2c"]["dropped_loss"].as_u64().unwrap() > 100, "{fin}");

    // The client: one loss, said so in its summary, its log and its status.
    assert_eq!(cj["handshake"], "accepted", "{cj}\n{}", c.stderr);
    assert_eq!(cj["link_losses"], 1, "{cj}");
    // A session that ends with its link lost says so in its exit status.
    assert_eq!(c.status.code(), Some(5), "{cj}\n{}", c.stderr);
    assert!(
        cj["ended_held"]
            .as_str()
            .is_some_and(|h| h.contains("LINK LOST")),
        "{cj}"
    );
    let why = cj["link_lost"].as_str().unwrap();
    assert!(
        why.contains("LINK LOST") && why.contains("watchdog"),
        "{why}"
    );
    let t = cj["accept"]["certified_delay_s"].as_f64().unwrap();
    let (watchdog_s, fade_s) = wan_watch_s(t);
    assert_eq!(cj["accept"]["watchdog_s"].as_f64().unwrap(), watchdog_s);
    // 0.3 s of margin for the relay's command and a loaded machine's stalls.
    assert_faded_out(&rows(&cli_rec), cut, watchdog_s, fade_s, 0.3);

    // The server: master states kept coming, echoing nothing new, so it
    // held on the stale echo (not on the watchdog, not on the delay).
    let holds = sj["holds"].as_array().unwrap();
    assert_eq!(holds[0]["cause"], "EchoStale", "{sj}");
    // The hold's loop time, in wall-clock time through the server's record.
    let at = holds[0]["at_s"].as_f64().unwrap();
    let held_unix = rows(&srv_rec)
        .iter()
        .find(|r| r.t_s >= at)
        .and_then(|r| r.unix_s)
        .unwrap();
    assert!(
        held_unix - cut <= watchdog_s + 0.3 && held_unix - cut >= watchdog_s - 0.05,
        "held {} s after the cut, watchdog {watchdog_s} s",
        held_unix - cut
    );
}

#[test]
fn a_silent_master_stream_holds_the_server_and_the_client_shows_the_hold() {
    let port = free_udp_port();
    let srv = server_on("udp", port, &["--preset", "wan"]);
    let mut relay = Relay::start("udp", port, &["--t1", "0.001", "--t2", "0.001"]);
    let mut cli = client_on("udp", relay.port, &["--preset", "wan", "--duration", "6"]);
    cli.wait_for_line("ENGAGED", secs(60.0));
    std::thread::sleep(secs(1.0));
    relay.command("loss_c2s 1");
    relay.wait_event("set", secs(10.0));
    // The slave states still arrive, saying Hold with its cause.
    cli.wait_for_line("HOLD (no fresh message", secs(20.0));
    let c = cli.wait(secs(60.0));
    let cj = c.json();
    srv.terminate();
    let sj = srv.wait(secs(30.0)).json();
    relay.stop();

    // The slave stream never went silent: no LINK LOST at the client.
    assert_eq!(cj["link_losses"], 0, "{cj}");
    assert_eq!(cj["server_state_final"], "hold", "{cj}");
    assert_eq!(cj["server_hold_cause_final"], "Watchdog", "{cj}");
    // It ended held by a fault: exit 5, and the summary says why.
    assert_eq!(c.status.code(), Some(5), "{cj}\n{}", c.stderr);
    assert!(
        cj["ended_held"]
            .as_str()
            .is_some_and(|h| h.contains("watchdog")),
        "{cj}"
    );
    let hold = &sj["holds"][0];
    assert_eq!(hold["cause"], "Watchdog", "{sj}");
    let t = sj["sessions"][0]["certified_delay_s"].as_f64().unwrap();
    let (watchdog_s, _) = wan_watch_s(t);
    let late = hold["since_last_master_s"].as_f64().unwrap();
    assert!(
        late > watchdog_s && late <= watchdog_s + 0.05,
        "held {late} s after the last master state, watchdog {watchdog_s} s"
    );
}

#[test]
fn kill_9_of_a_server_behind_a_udp_relay_is_a_lost_link_long_before_the_lease() {
    let dir = temp_dir("kill");
    let cli_rec = dir.join("client.csv");
    let port = free_udp_port();
    let mut srv = server_on("udp", port, &["--preset", "wan"]);
    // On one host a dead UDP port answers with ICMP and Zenoh closes the
    // link at once; behind the relay (a router, a NAT, another host) the
    // client hears nothing at all.
    let relay = Relay::start("udp", port, &["--t1", "0.001", "--t2", "0.001"]);
    let mut cli = client_on(
        "udp",
        relay.port,
        &[
            "--preset",
            "wan",
            "--duration",
            "30",
            "--record",
            cli_rec.to_str().unwrap(),
        ],
    );
    cli.wait_for_line("ENGAGED", secs(60.0));
    std::thread::sleep(secs(1.0));
    let cut = unix_now_s();
    srv.kill9();
    let _ = srv.wait(secs(10.0));
    // Nothing closes: only the lease (10 s) would end the client's
    // session. The watch says it first.
    cli.wait_for_line("LINK LOST", secs(5.0));
    let c = cli.wait(secs(60.0));
    let cj = c.json();
    assert_eq!(cj["link_losses"], 1, "{cj}");
    // Then the lease expires, the server's token goes, and the client ends.
    assert_eq!(cj["stop_reason"], "server lost", "{cj}");
    assert_eq!(c.status.code(), Some(4), "{}", c.stderr);
    let t = cj["accept"]["certified_delay_s"].as_f64().unwrap();
    let (watchdog_s, fade_s) = wan_watch_s(t);
    let rows = rows(&cli_rec);
    assert_faded_out(&rows, cut, watchdog_s, fade_s, 0.3);
    // The loop let go of the handle with no force commanded.
    assert_eq!(rows.last().unwrap().rendered_force_n, Some(0.0));
    drop(relay);
}
