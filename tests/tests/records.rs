//! Records that survive a crash and a full disk (net/src/record.rs):
//! - kill -9 of both sites in mid-session: each record parses to its last
//!   row, and its last row is within 100 ms of the kill (its `unix_s`
//!   against the kill's wall time);
//! - the server's disk fills in mid-session: a clear error in the log, the
//!   status and the summary, the record stops at a whole row, and the
//!   control goes on (the session stays engaged until the client ends it).

mod support;
use std::time::{Duration, SystemTime, UNIX_EPOCH};
use support::*;
use teleop_common::protocol::{Keys, PeerState, Side, Status};
use teleop_net::open_session;
use teleop_net::pubsub::declare_status_subscriber;
use teleop_net::zenoh_opts::ZenohArgs;
use teleop_sim::record::read_csv;

/// What a record may lag a kill by: the requirement.
const MAX_LAG_S: f64 = 0.1;

/// The two tests here each run a server and a client at 10 kHz; together
/// on two cores they miss ticks by the ten thousand, which slows the
/// simulated stage's shutdown ramp past its bound. Neither tests timing:
/// they run one at a time.
static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

fn unix_now_s() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_secs_f64()
}

/// Every row whole (the file ends with a newline and parses), and the last
/// row's wall time.
fn last_row_unix_s(path: &std::path::Path) -> (usize, f64) {
    let text = std::fs::read_to_string(path).unwrap();
    assert!(
        text.ends_with('\n'),
        "{}: torn last row {:?}",
        path.display(),
        text.lines().last()
    );
    let rows = read_csv(path).unwrap_or_else(|e| panic!("{e:#}"));
    let last = rows.last().expect("rows").unix_s.expect("unix_s stamps");
    (rows.len(), last)
}

#[test]
fn after_kill_9_each_record_is_whole_and_ends_within_100_ms_of_the_kill() {
    let _alone = ONE_AT_A_TIME.blocking_lock();
    let dir = std::env::temp_dir().join(format!("teleop-records-kill-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let (srv_rec, cli_rec) = (dir.join("server.csv"), dir.join("client.csv"));
    let port = free_port();
    // wan gains: not about the certificate (see crash.rs).
    let mut srv = server(
        port,
        &["--preset", "wan", "--record", srv_rec.to_str().unwrap()],
    );
    let (mut cli, _) = engaged_client(
        || {
            client(
                port,
                &[
                    "--preset",
                    "wan",
                    "--duration",
                    "60",
                    "--record",
                    cli_rec.to_str().unwrap(),
                ],
            )
        },
        3,
        secs(30.0),
    );
    std::thread::sleep(secs(2.0));
    let cli_kill_s = unix_now_s();
    cli.kill9();
    let srv_kill_s = unix_now_s();
    srv.kill9();
    drop((cli.wait(secs(10.0)), srv.wait(secs(10.0))));
    for (what, path, kill_s) in [
        ("server", &srv_rec, srv_kill_s),
        ("client", &cli_rec, cli_kill_s),
    ] {
        let (rows, last_s) = last_row_unix_s(path);
        let lag_s = kill_s - last_s;
        println!(
            "{what}: {rows} rows; last row {:.1} ms before the kill",
            lag_s * 1e3
        );
        // A row stamped after the kill cannot be (1 ms for the two clocks'
        // reading order).
        assert!(lag_s > -1e-3, "{what}: last row {lag_s} s after the kill");
        assert!(
            lag_s <= MAX_LAG_S,
            "{what}: the record ends {:.1} ms before the kill, more than {} ms",
            lag_s * 1e3,
            MAX_LAG_S * 1e3
        );
        assert!(rows > 10_000, "{what}: {rows} rows");
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A disk that fills up under the server's record: a small tmpfs when this
/// process may mount one (then a filler file takes what is left), else a
/// file-size limit set on the running server (`prlimit`), which fails the
/// writes with EFBIG as a full disk fails them with ENOSPC.
enum FullDisk {
    Tmpfs(std::path::PathBuf),
    FileSizeLimit,
}

impl FullDisk {
    fn prepare(dir: &std::path::Path) -> FullDisk {
        let mnt = dir.join("disk");
        std::fs::create_dir_all(&mnt).unwrap();
        let mounted = std::process::Command::new("mount")
            .args(["-t", "tmpfs", "-o", "size=256m", "tmpfs"])
            .arg(&mnt)
            .stderr(std::process::Stdio::null())
            .status()
            .is_ok_and(|s| s.success());
        if mounted {
            FullDisk::Tmpfs(mnt)
        } else {
            FullDisk::FileSizeLimit
        }
    }

    fn record_dir(&self, dir: &std::path::Path) -> std::path::PathBuf {
        match self {
            FullDisk::Tmpfs(m) => m.clone(),
            FullDisk::FileSizeLimit => dir.to_path_buf(),
        }
    }

    /// Fill the disk now (or cap the server's files at what they hold).
    fn fill(&self, server_pid: u32, record: &std::path::Path) {
        match self {
            FullDisk::Tmpfs(m) => {
                use std::io::Write;
                let mut f = std::fs::File::create(m.join("filler")).unwrap();
                let chunk = vec![0u8; 1 << 20];
                while f.write_all(&chunk).is_ok() {}
            }
            FullDisk::FileSizeLimit => {
                let len = std::fs::metadata(record).unwrap().len();
                let lim = libc::rlimit {
                    rlim_cur: len + (64 << 10),
                    rlim_max: libc::RLIM_INFINITY,
                };
                // SAFETY: prlimit on our own child with a valid rlimit.
                let r = unsafe {
                    libc::prlimit(
                        server_pid as libc::pid_t,
                        libc::RLIMIT_FSIZE,
                        &lim,
                        std::ptr::null_mut(),
                    )
                };
                assert_eq!(r, 0, "prlimit: {}", std::io::Error::last_os_error());
            }
        }
    }
}

impl Drop for FullDisk {
    fn drop(&mut self) {
        if let FullDisk::Tmpfs(m) = self {
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&*m)
                .status();
        }
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_full_disk_stops_the_record_with_a_clear_error_and_the_control_goes_on() {
    let _alone = ONE_AT_A_TIME.lock().await;
    let dir = std::env::temp_dir().join(format!("teleop-records-full-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let disk = FullDisk::prepare(&dir);
    let record = disk.record_dir(&dir).join("server.csv");
    let port = free_port();
    let rec = record.clone();
    let (srv, cli) = tokio::task::spawn_blocking(move || {
        // wan gains: not about the certificate (see crash.rs).
        let srv = server(
            port,
            &["--preset", "wan", "--record", rec.to_str().unwrap()],
        );
        let (cli, _) = engaged_client(
            || client(port, &["--preset", "wan", "--duration", "12"]),
            3,
            secs(30.0),
        );
        (srv, cli)
    })
    .await
    .unwrap();
    let z = open_session(&ZenohArgs::loopback(&[], &[&endpoint(port)]))
        .await
        .unwrap();
    let statuses = std::sync::Arc::new(std::sync::Mutex::new(Vec::<Status>::new()));
    let st = statuses.clone();
    let keys = Keys::new("t").unwrap();
    let _status_sub =
        declare_status_subscriber(&z, &format!("{}/status/*", keys.prefix()), move |_, s| {
            if s.side == Side::Server {
                st.lock().unwrap().push(s)
            }
        })
        .await
        .unwrap();
    tokio::time::sleep(secs(1.0)).await;
    disk.fill(srv.pid(), &record);
    let mut srv = srv;
    let srv = tokio::task::spawn_blocking(move || {
        srv.wait_for_line("recording stopped", secs(10.0));
        srv
    })
    .await
    .unwrap();
    // The status says so, while the session goes on.
    let t0 = std::time::Instant::now();
    let seen = loop {
        let got = statuses
            .lock()
            .unwrap()
            .iter()
            .rev()
            .find(|s| s.recording.is_some())
            .cloned();
        if let Some(s) = got {
            break s;
        }
        assert!(
            t0.elapsed() < secs(10.0),
            "no server status with the recording's error within 10 s ({} server statuses seen)",
            statuses.lock().unwrap().len()
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    };
    let why = seen.recording.clone().unwrap();
    assert!(why.contains("recording stopped"), "{why}");
    assert_eq!(seen.state, PeerState::Engaged, "{seen:?}");

    // The client ends its session by its --duration: it was engaged to the
    // end, and the server held only then.
    let c = tokio::task::spawn_blocking(move || cli.wait(secs(60.0)))
        .await
        .unwrap();
    assert!(c.status.success(), "client: {}\n{}", c.status, c.stderr);
    assert_eq!(c.json()["server_state_final"], "engaged", "{}", c.json());
    srv.terminate();
    let s = tokio::task::spawn_blocking(move || srv.wait(secs(60.0)))
        .await
        .unwrap();
    assert!(s.status.success(), "server: {}\n{}", s.status, s.stderr);
    let sj = s.json();
    assert_eq!(sj["holds"][0]["cause"], "PeerLost", "{sj}");
    assert!(sj["ramped_down"].as_bool().unwrap(), "{sj}");
    let info = &sj["record"];
    let error = info["error"]
        .as_str()
        .expect("the record's error in the summary");
    assert!(error.contains("recording stopped"), "{error}");
    assert!(info["rows_unrecorded"].as_u64().unwrap() > 0, "{info}");
    // What was recorded is whole.
    let rows = read_csv(&record).unwrap_or_else(|e| panic!("{e:#}"));
    assert_eq!(rows.len() as u64, info["rows_written"].as_u64().unwrap());
    drop(disk);
    std::fs::remove_dir_all(&dir).ok();
}
