//! The operator's dashboard as a person sees it: the real client runs in a
//! terminal (a detached tmux pane, 120x40) against a real server; the test
//! reads the screen (`tmux capture-pane -p`) and types keys (`send-keys`).
//!
//! Live values change (the keyboard hand moves the target, the master's
//! kp*theta follows, loop time advances); the hold key puts the server in
//! Hold by operator request; the engage key runs a new handshake and the
//! server engages again (new session token); the quit key ends the client
//! with exit status 0 and its summary printed on the main screen.
//!
//! Every wait polls the screen with a generous timeout; nothing is timed.

mod support;
use std::process::Command;
use std::time::{Duration, Instant};
use support::*;
use teleop_common::protocol::{
    Keys, OperatorAction, OperatorCommand, OperatorCommandReply, PROTOCOL_VERSION,
};
use teleop_net::query::{request, wait_for_queryable};
use teleop_net::{open_session, ZenohArgs};

/// A tmux server of our own (unique socket), killed on drop.
struct Tmux {
    socket: String,
}

impl Tmux {
    fn available() -> bool {
        Command::new("tmux")
            .arg("-V")
            .output()
            .is_ok_and(|o| o.status.success())
    }

    fn new(cmd: &str) -> Tmux {
        let socket = format!("teleop-dash-{}-{}", std::process::id(), free_port());
        let t = Tmux { socket };
        let st = t
            .cmd(&[
                "new-session",
                "-d",
                "-s",
                "dash",
                "-x",
                "120",
                "-y",
                "40",
                cmd,
            ])
            .status()
            .expect("running tmux");
        assert!(st.success(), "tmux new-session failed: {st}");
        t
    }

    fn cmd(&self, args: &[&str]) -> Command {
        let mut c = Command::new("tmux");
        c.arg("-L").arg(&self.socket).args(args);
        c
    }

    fn screen(&self) -> String {
        let o = self
            .cmd(&["capture-pane", "-p", "-t", "dash"])
            .output()
            .expect("tmux capture-pane");
        String::from_utf8_lossy(&o.stdout).into_owned()
    }

    fn keys(&self, keys: &[&str]) {
        for k in keys {
            let st = self
                .cmd(&["send-keys", "-t", "dash", k])
                .status()
                .expect("tmux send-keys");
            assert!(st.success(), "tmux send-keys {k}: {st}");
            std::thread::sleep(Duration::from_millis(30));
        }
    }

    /// Poll the screen until `ok` holds; panics with the last screen after
    /// `timeout`.
    fn wait_for(&self, what: &str, timeout: Duration, ok: impl Fn(&str) -> bool) -> String {
        let start = Instant::now();
        loop {
            let s = self.screen();
            if ok(&s) {
                return s;
            }
            assert!(
                start.elapsed() < timeout,
                "the screen did not show {what} within {timeout:?}:\n{s}"
            );
            std::thread::sleep(Duration::from_millis(100));
        }
    }
}

impl Drop for Tmux {
    fn drop(&mut self) {
        let _ = self.cmd(&["kill-server"]).status();
    }
}

/// The number right after `label` on the screen.
fn number_after(screen: &str, label: &str) -> Option<f64> {
    let rest = &screen[screen.find(label)? + label.len()..];
    let n: String = rest
        .trim_start()
        .chars()
        .take_while(|c| c.is_ascii_digit() || matches!(c, '.' | '-' | 'e'))
        .collect();
    n.parse().ok()
}

/// The word right after `label` on the screen.
fn word_after(screen: &str, label: &str) -> Option<String> {
    let rest = &screen[screen.find(label)? + label.len()..];
    rest.split_whitespace().next().map(str::to_string)
}

#[test]
fn the_dashboard_shows_live_values_and_its_keys_act() {
    if !Tmux::available() {
        eprintln!("SKIPPED: tmux is not installed (apt-get install tmux)");
        return;
    }
    let port = free_port();
    // wan's gains (certified for 0.5 s) and a generous watchdog: this test
    // is about the screen and the keys, and a loaded machine must neither
    // refuse a handshake for its probes' p99 (seen: loopback, even with
    // kf = 25, refused at 35.6 ms) nor hold the session before the operator
    // does.
    let srv = server(port, &["--preset", "wan", "--set", "link.watchdog_s=0.5"]);
    let client = bin("teleop-client");
    let cmd = format!(
        "RUST_LOG=info,zenoh=warn '{}' --connect {} --rig t --preset wan --keyboard; \
         echo TELEOP_EXIT=$?; sleep 600",
        client.display(),
        endpoint(port)
    );
    let tmux = Tmux::new(&cmd);
    let long = secs(60.0);

    // Engaged, with the certificate and the keys on screen.
    let first = tmux.wait_for("the engaged session", long, |s| {
        s.contains("server: ENGAGED") && s.contains("certified T")
    });
    for want in [
        "e engage",
        "h hold",
        "q quit",
        "no force is felt",
        "eta_min",
    ] {
        assert!(first.contains(want), "missing {want:?}:\n{first}");
    }
    let t0 = number_after(&first, "t = ").expect("loop time on screen");
    let x0 = number_after(&first, "master kp*theta").expect("kp*theta on screen");
    let token0 = word_after(&first, "session ").expect("session token on screen");

    // Live values change: 6 x 0.05 rad = 9.5 um of target; the hand pulls
    // the handle after it, and time goes on.
    tmux.keys(&["Up", "Up", "Up", "+", "+", "+"]);
    let moved = tmux.wait_for("the master moving to the keyboard target", long, |s| {
        s.contains("target 0.30 rad = 9.5 um")
            && number_after(s, "master kp*theta").is_some_and(|x| x > x0 + 5.0)
            && number_after(s, "t = ").is_some_and(|t| t > t0)
    });
    let x1 = number_after(&moved, "master kp*theta").unwrap();
    println!("kp*theta {x0} um -> {x1} um");

    // Hold: the server holds, and says why.
    tmux.keys(&["h"]);
    let held = tmux.wait_for("the server held by the operator", long, |s| {
        s.contains("server: HOLD: held by the operator")
    });
    assert!(held.contains("applied by the server"), "{held}");

    // Engage: a new handshake, a new session, engaged again.
    tmux.keys(&["e"]);
    let again = tmux.wait_for("the server engaged again", long, |s| {
        s.contains("server: ENGAGED") && word_after(s, "session ").is_some_and(|t| t != token0)
    });
    assert!(again.contains("new session accepted"), "{again}");

    // Quit: the client ends cleanly, the summary is on the main screen.
    tmux.keys(&["q"]);
    let end = tmux.wait_for("the client's exit", long, |s| s.contains("TELEOP_EXIT="));
    assert!(end.contains("TELEOP_EXIT=0"), "{end}");
    assert!(end.contains("teleop-client summary"), "{end}");
    assert!(end.contains("stopped by: quit"), "{end}");
    assert!(
        end.contains("sessions accepted: 2; hold commands: 1 sent, 1 applied"),
        "{end}"
    );
    // The dashboard is gone (main screen back).
    assert!(!end.contains("keys: e engage"), "{end}");

    // A hold for the first (old) session, made by a listener that knows the
    // token but not the key, is refused, not applied: the token is no
    // credential.
    let old = u64::from_str_radix(&token0, 16).expect("hex token");
    let rt = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .enable_all()
        .build()
        .unwrap();
    let reply: OperatorCommandReply = rt
        .block_on(async {
            let z = open_session(&ZenohArgs::loopback(&[], &[&endpoint(port)])).await?;
            let keys = Keys::new("t").unwrap();
            assert!(wait_for_queryable(&z, &keys.command, secs(20.0)).await?);
            let cmd = OperatorCommand {
                protocol_version: PROTOCOL_VERSION,
                client_id: "operator".into(),
                session_token: old,
                seq: 99,
                action: OperatorAction::Hold,
            };
            let r = request(&z, &keys.command, &cmd, secs(10.0)).await;
            let _ = z.close().await;
            r
        })
        .expect("the server answers the command");
    match &reply {
        OperatorCommandReply::Refused { reason, .. } => assert!(
            reason.contains(teleop_net::query::NOT_AUTHENTIC),
            "{reason}"
        ),
        other => panic!("a stale hold was not refused: {other:?}"),
    }

    srv.terminate();
    let s = srv.wait(secs(30.0));
    assert!(s.status.success(), "server: {}\n{}", s.status, s.stderr);
    let j = s.json();
    assert_eq!(j["handshakes"]["accepted"], 2, "{j}");
    let holds = j["holds"].as_array().expect("holds");
    assert!(
        holds.iter().any(|h| h["cause"] == "OperatorRequest"),
        "no operator hold in {j}"
    );
}
