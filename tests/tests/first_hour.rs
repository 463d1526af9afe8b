//! A researcher's first hour with the server, the client and the router, as
//! a user runs them: bad input is exit 2 and named, whatever the binary; a
//! client with no server fails at once and says why, or, asked to wait,
//! says what it waits for; a slow handshake says what it does; two sites
//! with different configs are told which keys differ before any stability
//! verdict; messages carry no float noise and no source paths.

mod support;
use support::*;

/// A finished binary run with `args`.
fn run(bin_name: &str, args: &[&str]) -> Ended {
    Proc::spawn(bin_name, bin_name, &strings(args)).wait(secs(60.0))
}

/// No number printed with float noise (0.40040000000000003) or 300 digits.
fn assert_no_long_numbers(text: &str) {
    let longest = text
        .split(|c: char| !(c.is_ascii_digit() || c == '.'))
        .map(str::len)
        .max()
        .unwrap_or(0);
    assert!(
        longest <= 14,
        "a number of {longest} characters in:\n{text}"
    );
}

#[test]
fn bad_input_is_exit_2_and_named_on_every_binary() {
    let dir = std::env::temp_dir().join(format!("teleop-first-hour-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let unwritable = "/proc/no-such-dir/s.csv";
    let cases: Vec<(&str, Vec<&str>, &str)> = vec![
        ("teleop-server", vec!["--listen", "garbage"], "--listen"),
        ("teleop-client", vec!["--connect", "garbage"], "--connect"),
        ("teleop-router", vec!["--listen", "garbage"], "--listen"),
        // Not an address of this machine: Zenoh cannot listen there.
        (
            "teleop-server",
            vec!["--listen", "tcp/10.255.255.254:7447", "--duration", "1"],
            "10.255.255.254",
        ),
        ("teleop-server", vec!["--record", unwritable], unwritable),
        // Refused before any handshake: no server is needed to see it.
        ("teleop-client", vec!["--record", unwritable], unwritable),
        ("teleop-server", vec!["--duration", "-5"], "--duration -5"),
        ("teleop-client", vec!["--duration", "-5"], "--duration -5"),
        ("teleop-router", vec!["--duration", "-5"], "--duration -5"),
        (
            "teleop-client",
            vec!["--wait-server", "-1"],
            "--wait-server -1",
        ),
        (
            "teleop-server",
            vec!["--set", "link.delay_bound_s=1e300"],
            "link.delay_bound_s",
        ),
        (
            "teleop-server",
            vec!["--rt-priority", "100"],
            "--rt-priority",
        ),
    ];
    for (bin_name, args, named) in cases {
        let end = run(bin_name, &args);
        let what = format!("{bin_name} {}", args.join(" "));
        assert_eq!(end.status.code(), Some(2), "{what}:\n{}", end.stderr);
        assert!(
            end.stderr.contains(named),
            "{what} names {named}:\n{}",
            end.stderr
        );
        assert!(
            !end.stderr.contains(".rs:") && !end.stderr.contains("registry"),
            "{what}: a source path in the message:\n{}",
            end.stderr
        );
        assert_no_long_numbers(&end.stderr);
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn rt_priority_0_is_normal_scheduling_on_the_server_and_the_client() {
    let port = free_port();
    let srv = server(port, &["--rt-priority", "0", "--duration", "30"]);
    let cli = client(port, &["--rt-priority", "0", "--duration", "0.5"]).wait(secs(60.0));
    let c = cli.json();
    assert_eq!(c["handshake"], "accepted", "{c}\n{}", cli.stderr);
    assert!(
        !cli.stderr.contains("SCHED_FIFO"),
        "0 asks for no real-time scheduling:\n{}",
        cli.stderr
    );
    srv.terminate();
    let s = srv.wait(secs(30.0));
    assert!(s.status.success(), "{}", s.stderr);
    assert!(!s.stderr.contains("SCHED_FIFO"), "{}", s.stderr);
}

#[test]
fn a_client_with_nothing_listening_fails_at_once_and_says_why() {
    let port = free_port();
    let cli = client(port, &[]).wait(secs(60.0));
    assert_eq!(cli.status.code(), Some(4), "{}", cli.stderr);
    let c = cli.json();
    assert_eq!(c["handshake"], "no_server", "{c}");
    let why = c["refusal"].as_str().unwrap();
    assert!(
        why.contains("nothing listens") && why.contains("connection refused"),
        "{why}"
    );
    assert!(why.contains(&endpoint(port)), "{why}");
    assert!(
        !cli.stderr.contains("no server: no server"),
        "{}",
        cli.stderr
    );
    // It did not wait: no progress line, and Zenoh's scouting note is gone.
    assert!(
        !cli.stderr.contains("waiting for the server"),
        "{}",
        cli.stderr
    );
    assert!(!cli.stderr.contains("Scouting delay"), "{}", cli.stderr);
}

#[test]
fn a_client_asked_to_wait_says_what_it_waits_for() {
    let port = free_port();
    let cli = client(port, &["--wait-server", "6.5"]).wait(secs(60.0));
    assert_eq!(cli.status.code(), Some(4), "{}", cli.stderr);
    // A line every 2 s (at 2, 4 and 6 s: two at least on a loaded
    // machine), each naming the cause.
    let lines: Vec<&str> = cli
        .stderr
        .lines()
        .filter(|l| l.contains("waiting for the server of rig"))
        .collect();
    assert!(lines.len() >= 2, "{}", cli.stderr);
    assert!(
        lines.iter().all(|l| l.contains("connection refused")),
        "{lines:#?}"
    );
    let why = cli.json()["refusal"].as_str().unwrap().to_string();
    assert!(why.contains("within 6.5 s"), "{why}");
}

#[test]
fn two_sites_with_different_configs_are_told_which_keys_differ() {
    let port = free_port();
    let srv = server(port, &["--preset", "loopback", "--duration", "60"]);
    for (preset, key, client_value, server_value) in [
        ("paper", "master.desired.damping", 9e-5, 0.1125),
        ("wan", "filters.force.cutoff_hz", 30.0, 40.0),
    ] {
        let cli = client(port, &["--preset", preset]).wait(secs(60.0));
        let c = cli.json();
        assert_eq!(cli.status.code(), Some(3), "{preset}: {c}\n{}", cli.stderr);
        let why = c["refusal"].as_str().unwrap();
        assert!(why.contains("different configs"), "{why}");
        assert!(!why.contains("stable"), "no stability verdict: {why}");
        let d = c["config_differences"]
            .as_array()
            .unwrap()
            .iter()
            .find(|d| d["key"] == key)
            .unwrap_or_else(|| panic!("{preset}: {key} not among {c}"));
        assert_eq!(d["client"].as_f64(), Some(client_value), "{d}");
        assert_eq!(d["server"].as_f64(), Some(server_value), "{d}");
        assert!(why.contains(key), "{why}");
    }
    // The same config with a different --set on the client only.
    let cli = client(port, &["--set", "scaling.force=30"]).wait(secs(60.0));
    assert_eq!(cli.status.code(), Some(3), "{}", cli.stderr);
    let c = cli.json();
    let keys: Vec<&str> = c["config_differences"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["key"].as_str().unwrap())
        .collect();
    assert_eq!(keys, ["scaling.force"], "{c}");
    srv.terminate();
    let s = srv.wait(secs(30.0)).json();
    assert_eq!(s["handshakes"]["accepted"], 0, "{s}");
}

#[test]
fn a_slow_handshake_says_what_it_waits_for() {
    // 0.3 s of round trip: the client's probes take about 6 s, the
    // server's as long again; loopback's gains tolerate 48.8 ms, so the
    // handshake is refused in the end (exit 3).
    let port = free_port();
    let srv = server(port, &["--preset", "loopback", "--duration", "120"]);
    let relay = Relay::start("tcp", port, &["--t1", "0.15", "--t2", "0.15"]);
    let cli = client(relay.port, &["--preset", "loopback"]).wait(secs(120.0));
    assert_eq!(cli.status.code(), Some(3), "{}", cli.stderr);
    for line in [
        "measuring the round trip to the server (up to 100 probes",
        "handshake sent; the server probes the round trip back",
    ] {
        assert!(cli.stderr.contains(line), "no {line:?} in:\n{}", cli.stderr);
    }
    assert_no_long_numbers(&cli.stderr);
    assert!(!cli.stderr.contains(".rs:"), "{}", cli.stderr);
    drop(relay);
    srv.terminate();
    let _ = srv.wait(secs(30.0));
}

#[test]
fn the_servers_help_says_its_own_listen_default() {
    let help = run("teleop-server", &["--help"]);
    assert!(help.status.success(), "{}", help.stderr);
    assert!(
        help.stdout
            .contains("[default: tcp/127.0.0.1:7447, or the config file's]"),
        "{}",
        help.stdout
    );
    assert!(!help.stdout.contains("tcp/127.0.0.1:0"), "{}", help.stdout);
    // Every binary documents its exit statuses in its help.
    for bin_name in ["teleop-server", "teleop-client"] {
        let h = run(bin_name, &["--help"]);
        assert!(h.stdout.contains("Exit status"), "{bin_name}: {}", h.stdout);
    }
}
