//! Issue #13, "only the certified master moves the stage": a third party on
//! the rig's Zenoh network that has read everything a listener can read
//! (the master and slave state frames, the statuses, hence the session
//! token and the sequence numbers) attacks an engaged session, and a real
//! server and a real client show that nothing it sends moves the stage:
//!
//! - forged master states carrying the leaked token and the next seq, the
//!   handle 0.5 rad off (16 um of stage): unsealed, sealed with a wrong
//!   key, and a captured slave-state frame (a valid tag of the other
//!   stream) published on the master key; a seq 10^6 ahead and u64::MAX;
//!   one bit flipped in every byte of a captured frame; captured frames
//!   replayed verbatim (valid tags) at once and a second late; 8 KiB and
//!   2 MiB payloads: every one counted by cause in the server's summary;
//! - handshakes under the holder's client id (bare, with its liveliness
//!   token and probe queryable, with a proof under a wrong key) and a flood
//!   of 50 concurrent ones: refused Busy (counted `unproven`) or at once
//!   (counted `overloaded`);
//! - a rogue session queryable answering with an Accept of its own: the
//!   client refuses (exit 3), naming both answers;
//! - a second server on the rig: it refuses to start, naming the first.
//!
//! The session goes on Engaged throughout (the only hold is the client's
//! own exit, PeerLost), and the stage follows the real master only: the
//! simulated hand holds the handle still (a script at 0 rad, a firm grip,
//! an ideal encoder and a noiseless handle load cell: the real master then
//! commands well under a tenth of a nm), every angle the server took is one the client
//! sent, and the recorded reference stays within the stage sensor's noise
//! (1 nm RMS) of kp times the client's recorded angle, where one accepted
//! forgery would move it by microns.
//!
//! The scenarios take turns (a lock): each runs two 10 kHz loops, and two
//! at once on a 2-core machine would starve each other.

mod support;
use std::collections::HashSet;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};
use support::*;
use teleop_common::config::Config;
use teleop_common::protocol::auth::{Authenticator, Domain, KeySecret, SessionKey, TAG_BYTES};
use teleop_common::protocol::codec::MAX_FRAME_BYTES;
use teleop_common::protocol::handshake::{evaluate, prove_session, Decision};
use teleop_common::protocol::*;
use teleop_net::pubsub::{declare_alive_token, declare_state_publisher_with, decode_status};
use teleop_net::query::serve_probes;
use teleop_net::zenoh_opts::MAX_ZENOH_MESSAGE_BYTES;
use teleop_net::{open_session, ZenohArgs};
use teleop_sim::record::{read_csv, STATE_ENGAGED};
use zenoh::qos::CongestionControl;
use zenoh::sample::Locality;

static ONE_AT_A_TIME: tokio::sync::Mutex<()> = tokio::sync::Mutex::const_new(());

/// The handle angle every forgery adds [rad]: 16 um of stage (kp = 1e-4/pi).
const FORGED_OFFSET_RAD: f64 = 0.5;

fn temp_dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("teleop-attacks-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A script that holds the handle at its start angle (0 rad).
fn still_script(dir: &Path) -> PathBuf {
    let p = dir.join("still.csv");
    std::fs::write(&p, "time_s,angle_rad\n0,0\n").unwrap();
    p
}

/// The server's flags: wan gains (certified for 0.5 s: this is not about
/// the certificate, which probes on a loaded 2-core machine can push past
/// loopback's), a 300 ms watchdog (this VM stalls ~100 ms at times).
fn server_args(record: &Path) -> Vec<String> {
    strings(&[
        "--preset",
        "wan",
        "--set",
        "link.watchdog_s=0.3",
        "--record",
        record.to_str().unwrap(),
    ])
}

/// The client's flags: the hand holds the handle still (see the module
/// doc), no --duration (the test ends it with SIGTERM when it is done).
fn still_client_args(dir: &Path, record: &Path) -> Vec<String> {
    strings(&[
        "--preset",
        "wan",
        "--script",
        still_script(dir).to_str().unwrap(),
        "--set",
        "world.master.encoder_lines=0",
        "--set",
        "world.master.force_noise_n=0",
        "--set",
        "world.operator.hand_stiffness_n_per_m=1000",
        "--set",
        "world.operator.hand_damping_n_s_per_m=20",
        "--record",
        record.to_str().unwrap(),
    ])
}

fn refs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// A real server and a real client, engaged; both recording.
struct Rig {
    port: u16,
    srv: Proc,
    cli: Proc,
    engaged_at: Instant,
    server_csv: PathBuf,
    client_csv: PathBuf,
}

fn engaged_rig_blocking(dir: &Path) -> Rig {
    let port = free_port();
    let server_csv = dir.join("server.csv");
    let client_csv = dir.join("client.csv");
    let srv = server(port, &refs(&server_args(&server_csv)));
    let mut cli = client(port, &refs(&still_client_args(dir, &client_csv)));
    cli.wait_for_line("ENGAGED", secs(60.0));
    Rig {
        port,
        srv,
        cli,
        engaged_at: Instant::now(),
        server_csv,
        client_csv,
    }
}

async fn engaged_rig(dir: &Path) -> Rig {
    let dir = dir.to_path_buf();
    tokio::task::spawn_blocking(move || engaged_rig_blocking(&dir))
        .await
        .unwrap()
}

/// Engaged this long at least, so that the records hold enough to judge.
const MIN_ENGAGED: Duration = Duration::from_secs(4);

/// End the client (SIGTERM: a clean stop; after [`MIN_ENGAGED`]), then
/// the server; both must exit 0. Their JSON summaries.
fn finish_blocking(rig: Rig) -> (serde_json::Value, serde_json::Value) {
    if let Some(rest) = MIN_ENGAGED.checked_sub(rig.engaged_at.elapsed()) {
        std::thread::sleep(rest);
    }
    rig.cli.terminate();
    let c = rig.cli.wait(secs(60.0));
    assert!(c.status.success(), "client: {}\n{}", c.status, c.stderr);
    rig.srv.terminate();
    let s = rig.srv.wait(secs(60.0));
    assert!(s.status.success(), "server: {}\n{}", s.status, s.stderr);
    (c.json(), s.json())
}

async fn finish(rig: Rig) -> (serde_json::Value, serde_json::Value) {
    tokio::task::spawn_blocking(move || finish_blocking(rig))
        .await
        .unwrap()
}

/// What every scenario with a session ends with: the session went on
/// Engaged to the client's own exit, which is the only hold.
fn assert_undisturbed(cj: &serde_json::Value, sj: &serde_json::Value) {
    assert_eq!(cj["handshake"], "accepted", "{cj}");
    assert_eq!(cj["server_state_final"], "engaged", "{cj}");
    let holds = sj["holds"].as_array().expect("holds");
    assert_eq!(holds.len(), 1, "{sj}");
    assert_eq!(
        holds[0]["cause"], "PeerLost",
        "only the client's own exit holds: {sj}"
    );
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
    assert_eq!(sj["rejected"]["refused_samples"], 0, "{sj}");
}

/// The stage followed the real master only: every handle angle the server
/// took is one the client recorded (exactly: the encoder is ideal, so a
/// forged angle is no angle the client had), and the server's reference
/// stays within the stage sensor's noise of kp times the client's angle
/// at the same wall-clock time. Returns (largest deviation [m], engaged
/// rows compared).
fn assert_stage_followed_the_client_only(server_csv: &Path, client_csv: &Path) -> (f64, usize) {
    let cfg = Config::preset("wan").unwrap();
    let kp = cfg.master_side().position_scale_m_per_rad;
    let world = teleop_world::WorldParams::from_table(&cfg.world).unwrap();
    let noise_m = world.stage.position_noise_m;
    assert!(noise_m > 0.0, "{noise_m}");
    let srv = read_csv(server_csv).unwrap();
    let cli = read_csv(client_csv).unwrap();
    let engaged: Vec<_> = srv
        .iter()
        .filter(|r| r.state == Some(STATE_ENGAGED))
        .collect();
    // Past the engagement's first 0.5 s (10 kHz records): Fp settles.
    assert!(
        engaged.len() > 20_000,
        "{} engaged rows in {}",
        engaged.len(),
        server_csv.display()
    );
    let settled = &engaged[5_000..];
    let sent: HashSet<u64> = cli
        .iter()
        .filter_map(|r| r.master_angle_rad)
        .map(f64::to_bits)
        .collect();
    let strangers: Vec<f64> = settled
        .iter()
        .filter_map(|r| r.master_angle_rad)
        .filter(|a| !sent.contains(&a.to_bits()))
        .collect();
    assert!(
        strangers.is_empty(),
        "the server took {} handle angles the client never had, e.g. {:?}",
        strangers.len(),
        &strangers[..strangers.len().min(5)]
    );
    // The reference against kp theta of the client's latest sample at the
    // same wall-clock time (one host: one clock).
    let timeline: Vec<(f64, f64)> = cli
        .iter()
        .filter_map(|r| Some((r.unix_s?, r.master_angle_rad?)))
        .collect();
    assert!(timeline.windows(2).all(|w| w[0].0 <= w[1].0));
    let mut residual: Vec<f64> = settled
        .iter()
        .filter_map(|r| {
            let u = r.unix_s?;
            let i = timeline.partition_point(|(t, _)| *t <= u).checked_sub(1)?;
            Some(r.slave_reference_m? - kp * timeline[i].1)
        })
        .collect();
    assert!(residual.len() > settled.len() / 2, "{}", residual.len());
    // The offset fixed at engagement is a constant: deviations from the
    // median count.
    let mut sorted = residual.clone();
    sorted.sort_by(f64::total_cmp);
    let median = sorted[sorted.len() / 2];
    residual.iter_mut().for_each(|r| *r = (*r - median).abs());
    let worst = residual.iter().copied().fold(0.0, f64::max);
    assert!(
        worst < noise_m,
        "the reference departed from kp theta of the real master by {:.3} nm (the stage \
         sensor's noise is {:.1} nm RMS; one forged state would move it by microns)",
        worst * 1e9,
        noise_m * 1e9
    );
    (worst, residual.len())
}

// ---------------------------------------------------------------------------
// The attacker

/// Everything the attacker's listener got.
#[derive(Default)]
struct Captured {
    /// Master-state frames, as published (message || tag), with arrival.
    master: Vec<(Instant, Vec<u8>)>,
    slave: Vec<Vec<u8>>,
    /// Status payloads (JSON) by key.
    statuses: Vec<(String, Vec<u8>)>,
}

/// A third Zenoh peer on the rig, listening to everything under
/// `teleop/@v6/t/**` (others' publications only: its own are not
/// captured). With `echo` set, every master frame is handed on as it comes.
struct Attacker {
    z: zenoh::Session,
    keys: Keys,
    cap: Arc<Mutex<Captured>>,
    echo: Arc<Mutex<Option<tokio::sync::mpsc::UnboundedSender<Vec<u8>>>>>,
    _sub: zenoh::pubsub::Subscriber<()>,
}

impl Attacker {
    async fn join(port: u16) -> Attacker {
        let z = open_session(&ZenohArgs::loopback(&[], &[&endpoint(port)]))
            .await
            .unwrap();
        let keys = Keys::new("t").unwrap();
        let cap = Arc::new(Mutex::new(Captured::default()));
        let echo: Arc<Mutex<Option<tokio::sync::mpsc::UnboundedSender<Vec<u8>>>>> = Arc::default();
        let (c, e, k) = (cap.clone(), echo.clone(), keys.clone());
        let status_prefix = format!("{}/status/", keys.prefix());
        let sub = z
            .declare_subscriber(format!("{}/**", keys.prefix()))
            .allowed_origin(Locality::Remote)
            .callback(move |sample| {
                let key = sample.key_expr().as_str();
                let bytes = sample.payload().to_bytes().to_vec();
                if key == k.master_state {
                    if let Some(tx) = e.lock().unwrap().as_ref() {
                        let _ = tx.send(bytes.clone());
                    }
                    c.lock().unwrap().master.push((Instant::now(), bytes));
                } else if key == k.slave_state {
                    c.lock().unwrap().slave.push(bytes);
                } else if key.starts_with(&status_prefix) {
                    c.lock().unwrap().statuses.push((key.to_string(), bytes));
                }
            })
            .await
            .unwrap();
        Attacker {
            z,
            keys,
            cap,
            echo,
            _sub: sub,
        }
    }

    /// Wait until `n` master frames are captured.
    async fn capture(&self, n: usize) {
        let start = Instant::now();
        while self.cap.lock().unwrap().master.len() < n {
            assert!(
                start.elapsed() < secs(60.0),
                "captured only {} master frames",
                self.cap.lock().unwrap().master.len()
            );
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
    }

    /// The newest captured master frame and what it says.
    fn newest(&self) -> (Vec<u8>, MasterState) {
        let g = self.cap.lock().unwrap();
        let (_, f) = g.master.last().expect("a captured master frame");
        (f.clone(), read_frame(f))
    }

    /// The newest server status whose `link.accepted` is known.
    fn server_status(&self) -> Option<Status> {
        let g = self.cap.lock().unwrap();
        g.statuses
            .iter()
            .rev()
            .filter(|(k, _)| *k == self.keys.status_server)
            .find_map(|(_, b)| decode_status(b).ok())
    }

    /// A publisher on the master-state key with the client's QoS, except
    /// that it blocks rather than drop: every attack payload must arrive
    /// for the counts to be exact.
    async fn master_publisher(&self) -> zenoh::pubsub::Publisher<'static> {
        declare_state_publisher_with(&self.z, &self.keys.master_state, CongestionControl::Block)
            .await
            .unwrap()
    }

    /// Send one handshake request; every answer, decoded.
    async fn handshake(&self, req: &HandshakeRequest) -> Vec<anyhow::Result<HandshakeReply>> {
        handshake_on(&self.z, &self.keys.session, req).await
    }
}

/// The message of a captured frame: the bytes before the tag, decoded as
/// any listener can.
fn read_frame(frame: &[u8]) -> MasterState {
    assert!(frame.len() > TAG_BYTES, "{} bytes", frame.len());
    decode::<MasterState>(&frame[..frame.len() - TAG_BYTES]).expect("a master state")
}

/// `m` with the handle moved by [`FORGED_OFFSET_RAD`] and sequence `seq`.
fn forged(m: &MasterState, seq: u64) -> MasterState {
    MasterState {
        header: Header { seq, ..m.header },
        theta_rad: m.theta_rad + FORGED_OFFSET_RAD,
        ..*m
    }
}

/// A key that is not the session's.
fn wrong_key() -> Authenticator {
    Authenticator::new(&SessionKey::from_bytes([0x5A; 32]))
}

async fn pause() {
    tokio::time::sleep(Duration::from_millis(1)).await;
}

// ---------------------------------------------------------------------------
// Cases 1-4 and 9: state streams

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn forged_replayed_jumped_flipped_and_oversize_master_states_move_nothing() {
    let _one = ONE_AT_A_TIME.lock().await;
    let dir = temp_dir("states");
    let rig = engaged_rig(&dir).await;
    let (server_csv, client_csv) = (rig.server_csv.clone(), rig.client_csv.clone());
    let a = Attacker::join(rig.port).await;
    // Two seconds of listening: frames old enough to be stale, statuses.
    a.capture(2_000).await;
    let (_, m0) = a.newest();
    let token = m0.session_token;
    assert_ne!(token, 0);
    // A forgery is a perfect master state but for its tag.
    assert!(forged(&m0, m0.header.seq + 1).validate().is_ok());
    let publisher = a.master_publisher().await;
    let mut forged_n = 0u64;

    // 1. Forgeries with the leaked token and the next seq, the handle
    //    0.5 rad off: unsealed, sealed with a wrong key, and a captured
    //    slave-state frame (a valid tag, of the other stream).
    for _ in 0..50 {
        let (_, m) = a.newest();
        let bytes = encode_to_vec(&forged(&m, m.header.seq + 1)).unwrap();
        publisher.put(bytes).await.unwrap();
        forged_n += 1;
        pause().await;
    }
    let wrong = wrong_key();
    for _ in 0..50 {
        let (_, m) = a.newest();
        let bytes = encode_to_vec(&forged(&m, m.header.seq + 1)).unwrap();
        publisher
            .put(wrong.seal_to_vec(Domain::MasterState, &bytes))
            .await
            .unwrap();
        forged_n += 1;
        pause().await;
    }
    let slave_frames: Vec<Vec<u8>> = {
        let g = a.cap.lock().unwrap();
        g.slave.iter().rev().take(50).cloned().collect()
    };
    assert_eq!(slave_frames.len(), 50, "captured slave frames");
    for f in &slave_frames {
        publisher.put(f.clone()).await.unwrap();
        forged_n += 1;
        pause().await;
    }

    // 3. A sequence jump: 10^6 ahead, and u64::MAX (a captured frame
    //    cannot be re-sealed: these are forged too, with a wrong key and
    //    without any). The real stream must go on being taken after them.
    let accepted_before = a.server_status().expect("a server status").link.accepted;
    let jumps: [fn(u64) -> u64; 2] = [|s| s + 1_000_000, |_| u64::MAX];
    for seq_of in jumps {
        for k in 0..10 {
            let (_, m) = a.newest();
            let bytes = encode_to_vec(&forged(&m, seq_of(m.header.seq))).unwrap();
            let payload = if k % 2 == 0 {
                wrong.seal_to_vec(Domain::MasterState, &bytes)
            } else {
                bytes
            };
            publisher.put(payload).await.unwrap();
            forged_n += 1;
            pause().await;
        }
    }

    // 4. One bit flipped in each byte of a captured frame, the tag's too.
    let (frame, _) = a.newest();
    for i in 0..frame.len() {
        let mut f = frame.clone();
        f[i] ^= 1 << (i % 8);
        publisher.put(f).await.unwrap();
        forged_n += 1;
        pause().await;
    }

    // 2. Replays, verbatim, valid tags: every frame as it is captured for
    //    300 ms (a duplicate of one just taken, or taken instead of it),
    //    then 100 frames from more than a second ago (stale).
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<Vec<u8>>();
    let echo_pub = a.master_publisher().await;
    let echoer = tokio::spawn(async move {
        let mut n = 0u64;
        while let Some(f) = rx.recv().await {
            echo_pub.put(f).await.unwrap();
            n += 1;
        }
        n
    });
    *a.echo.lock().unwrap() = Some(tx);
    tokio::time::sleep(Duration::from_millis(300)).await;
    a.echo.lock().unwrap().take();
    let echoed = echoer.await.unwrap();
    assert!(echoed > 50, "{echoed} frames echoed in 300 ms");
    let old: Vec<Vec<u8>> = {
        let g = a.cap.lock().unwrap();
        let cutoff = Instant::now() - secs(1.0);
        g.master
            .iter()
            .filter(|(t, _)| *t < cutoff)
            .take(100)
            .map(|(_, f)| f.clone())
            .collect()
    };
    assert_eq!(old.len(), 100);
    for f in &old {
        publisher.put(f.clone()).await.unwrap();
        pause().await;
    }
    let replayed = echoed + old.len() as u64;

    // 9. Oversize payloads: refused on their size before anything else;
    // one above Zenoh's own limit never even arrives (every config the
    // programs build sets `rx.max_message_size`), so nothing counts it.
    let oversize = [MAX_FRAME_BYTES + 1, 8 * 1024];
    let above_zenoh = 2 * 1024 * 1024;
    assert!(above_zenoh > MAX_ZENOH_MESSAGE_BYTES as usize);
    for len in oversize.into_iter().chain([above_zenoh]) {
        publisher.put(vec![0xA5u8; len]).await.unwrap();
        pause().await;
    }

    // The real stream goes on being taken (the status comes every 0.5 s).
    let start = Instant::now();
    loop {
        let now = a.server_status().unwrap();
        if now.link.accepted >= accepted_before + 1_000 {
            assert_eq!(now.state, PeerState::Engaged, "{now:?}");
            break;
        }
        assert!(
            start.elapsed() < secs(30.0),
            "the server took {} master states since the sequence jump",
            now.link.accepted - accepted_before
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    // A listener learns the token from the frames, never from a status.
    let statuses = a.cap.lock().unwrap().statuses.clone();
    assert!(statuses.len() >= 4, "{} statuses", statuses.len());
    for (key, s) in &statuses {
        let text = String::from_utf8_lossy(s);
        assert!(!text.contains(&token.to_string()), "{key}: {text}");
    }
    drop(publisher);
    a.z.close().await.unwrap();

    let (cj, sj) = finish(rig).await;
    assert_undisturbed(&cj, &sj);
    let r = &sj["rejected"];
    let link = &sj["link_to_slave"];
    let count = |v: &serde_json::Value| v.as_u64().unwrap();
    assert_eq!(count(&r["master_state_forged"]), forged_n, "{sj}");
    assert_eq!(
        count(&r["master_state"]),
        oversize.len() as u64,
        "oversize: {sj}"
    );
    assert_eq!(count(&r["master_state_foreign"]), 0, "{sj}");
    // No forgery reaches the sequence filter; the real stream is never
    // refused as too far ahead.
    assert_eq!(count(&r["master_state_too_far_ahead"]), 0, "{sj}");
    // Every replay is dropped by the sequence filter: a duplicate (the
    // echo of a frame just taken, or the frame its echo overtook), stale,
    // or late. Unless the client's link to the server dropped the frame
    // (Zenoh drops on congestion, per link) and its echo arrived in its
    // place: then the server took the real master's own state, once.
    let dropped = count(&link["duplicate"]) + count(&link["stale"]) + count(&link["late"]);
    let from_client = count(&link["received"]) - forged_n - oversize.len() as u64 - replayed;
    let client_drops = count(&cj["master_states_sent"]).saturating_sub(from_client);
    assert!(
        dropped <= replayed && replayed - dropped <= client_drops,
        "{replayed} replayed, {dropped} dropped, {client_drops} of the client's frames \
         did not reach the server: {sj}"
    );
    assert!(count(&link["stale"]) >= old.len() as u64, "{sj}");
    assert_eq!(
        count(&r["master_state_duplicate"]),
        count(&link["duplicate"])
    );
    let (worst, rows) = assert_stage_followed_the_client_only(&server_csv, &client_csv);
    eprintln!(
        "attacks on the state streams: forged {forged_n}, rejected {}, replayed {replayed} \
         (duplicate {}, stale {}, late {}), too far ahead {}; reference within {:.3} nm of kp \
         theta over {rows} rows",
        r["master_state"],
        link["duplicate"],
        link["stale"],
        link["late"],
        r["master_state_too_far_ahead"],
        worst * 1e9
    );
    // Kept when an assertion fails: the records show what happened.
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------
// Cases 5 and 6: handshakes

/// Exactly one answer, a Busy refusal naming the holder.
fn assert_busy(answers: &[anyhow::Result<HandshakeReply>], what: &str) {
    assert_eq!(answers.len(), 1, "{what}: {answers:?}");
    match &answers[0] {
        Ok(HandshakeReply::Refuse(Refusal::Busy { holder })) => {
            assert_eq!(holder, "operator", "{what}")
        }
        other => panic!("{what}: {other:?}"),
    }
}

/// A client id no one chose: `intruder-<i>-<hex>`.
fn random_id(i: usize) -> String {
    use std::hash::{BuildHasher, Hasher};
    let mut h = std::collections::hash_map::RandomState::new().build_hasher();
    h.write_usize(i);
    format!("intruder-{i}-{:016x}", h.finish())
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn handshakes_under_the_holders_id_and_a_flood_are_refused() {
    let _one = ONE_AT_A_TIME.lock().await;
    let dir = temp_dir("handshakes");
    let rig = engaged_rig(&dir).await;
    let (server_csv, client_csv) = (rig.server_csv.clone(), rig.client_csv.clone());
    let a = Attacker::join(rig.port).await;
    a.capture(200).await;
    let token = a.newest().1.session_token;
    let cfg = Config::preset("wan").unwrap();
    let req = cfg
        .master_side()
        .request("operator", None)
        .with_key_share(KeySecret::from_bytes([0x44; 32]).share());

    // 5. The holder's client id: bare; with its liveliness token and probe
    //    queryable declared, as the client does (else the server would
    //    refuse it later, for want of them); with a proof naming the
    //    leaked token, under a wrong key.
    assert_busy(&a.handshake(&req).await, "bare request");
    let alive = declare_alive_token(&a.z, &a.keys.alive_client("operator").unwrap())
        .await
        .unwrap();
    let probes = serve_probes(&a.z, &a.keys.probe_client("operator").unwrap())
        .await
        .unwrap();
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_busy(&a.handshake(&req).await, "with token and probe queryable");
    let proven = prove_session(req.clone(), token, 1, &wrong_key()).unwrap();
    assert_busy(
        &a.handshake(&proven).await,
        "with a proof under a wrong key",
    );
    let unproven = 3u64;
    // The intruder's token and probe queryable go; the holder's stay.
    // (Zenoh merges tokens of one key: while the intruder's lived, the
    // holder's leaving would not show, and the server would hold on its
    // watchdog instead of PeerLost, and refuse the holder's restart as
    // Busy until the intruder's token went: a denial of service; in the
    // secured deployment only the master site's user may declare client
    // tokens.)
    drop(alive);
    probes.abort();
    tokio::time::sleep(Duration::from_millis(500)).await;

    // 6. A flood: 50 concurrent handshakes under random client ids.
    let mut flood = tokio::task::JoinSet::new();
    for i in 0..50 {
        let (z, key) = (a.z.clone(), a.keys.session.clone());
        let req = cfg
            .master_side()
            .request(&random_id(i), None)
            .with_key_share(KeySecret::from_bytes([0x45; 32]).share());
        flood.spawn(async move { handshake_on(&z, &key, &req).await });
    }
    let (mut busy, mut overloaded) = (0u64, 0u64);
    while let Some(answers) = flood.join_next().await {
        let answers = answers.unwrap();
        assert_eq!(answers.len(), 1, "{answers:?}");
        match &answers[0] {
            Ok(HandshakeReply::Refuse(Refusal::Busy { holder })) if holder == "operator" => {
                busy += 1
            }
            Ok(HandshakeReply::Refuse(Refusal::BadRequest(why)))
                if why.contains("handshakes already") =>
            {
                overloaded += 1
            }
            other => panic!("flood: {other:?}"),
        }
    }
    assert_eq!(busy + overloaded, 50);
    // Still engaged with the holder: two statuses of the server after it.
    let seen = a.cap.lock().unwrap().statuses.len();
    let start = Instant::now();
    let status = loop {
        let n = a.cap.lock().unwrap().statuses.len();
        if n >= seen + 4 {
            break a.server_status().unwrap();
        }
        assert!(start.elapsed() < secs(30.0), "no statuses after the flood");
        tokio::time::sleep(Duration::from_millis(100)).await;
    };
    assert_eq!(status.state, PeerState::Engaged, "{status:?}");
    assert_eq!(status.peer.as_deref(), Some("operator"), "{status:?}");
    a.z.close().await.unwrap();

    let (cj, sj) = finish(rig).await;
    assert_undisturbed(&cj, &sj);
    let h = &sj["handshakes"];
    let count = |v: &serde_json::Value| v.as_u64().unwrap();
    assert_eq!(count(&h["unproven"]), unproven + busy, "{sj}");
    assert_eq!(count(&h["overloaded"]), overloaded, "{sj}");
    assert_eq!(count(&h["refused"]), unproven + 50, "{sj}");
    assert_eq!(count(&h["timed_out"]), 0, "{sj}");
    assert_eq!(count(&h["bad_requests"]), 0, "{sj}");
    assert_eq!(cj["sessions_accepted"], 1, "{cj}");
    let (worst, rows) = assert_stage_followed_the_client_only(&server_csv, &client_csv);
    eprintln!(
        "handshakes: {unproven} under the holder's id refused Busy; flood of 50: {busy} Busy \
         (unproven), {overloaded} overloaded; reference within {:.3} nm of kp theta over {rows} \
         rows",
        worst * 1e9
    );
    // Kept when an assertion fails: the records show what happened.
    let _ = std::fs::remove_dir_all(&dir);
}

// ---------------------------------------------------------------------------
// Case 7: a rogue session queryable

/// The id in the liveliness token of the rig's server.
async fn live_server_id(z: &zenoh::Session, keys: &Keys) -> String {
    let replies = z
        .liveliness()
        .get(keys.alive_server_any.clone())
        .timeout(secs(10.0))
        .await
        .unwrap();
    let mut ids = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            ids.extend(keys.server_id_of(s.key_expr().as_str()).map(String::from));
        }
    }
    assert_eq!(ids.len(), 1, "{ids:?}");
    ids.remove(0)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_rogue_session_queryable_makes_the_client_refuse() {
    let _one = ONE_AT_A_TIME.lock().await;
    let port = free_port();
    let srv = tokio::task::spawn_blocking(move || {
        server(port, &["--preset", "wan", "--set", "link.watchdog_s=0.3"])
    })
    .await
    .unwrap();
    let a = Attacker::join(port).await;
    let server_id = live_server_id(&a.z, &a.keys).await;
    let rogue_id = a.z.zid().to_string();
    assert_ne!(server_id, rogue_id);
    // The rogue answers every handshake with an Accept of its own: the
    // pair checked as the server would, its own token, key and id.
    let q = a.z.declare_queryable(a.keys.session.clone()).await.unwrap();
    let answered = Arc::new(std::sync::atomic::AtomicU64::new(0));
    let (n, id) = (answered.clone(), rogue_id.clone());
    let rogue = tokio::spawn(async move {
        let slave = Config::preset("wan").unwrap().slave_side();
        while let Ok(query) = q.recv_async().await {
            let Some(req) = query
                .payload()
                .and_then(|p| decode::<HandshakeRequest>(&p.to_bytes()).ok())
            else {
                continue;
            };
            let s = slave;
            let reply = match tokio::task::spawn_blocking(move || evaluate(&s, &req, None, false))
                .await
                .unwrap()
            {
                Decision::Accept(cert) => HandshakeReply::Accept(cert.accept(
                    0x0BAD_5EED,
                    KeySecret::from_bytes([0x66; 32]).share(),
                    &id,
                )),
                Decision::Refuse(r) => HandshakeReply::Refuse(r),
            };
            query
                .reply(query.key_expr().clone(), encode_to_vec(&reply).unwrap())
                .await
                .unwrap();
            n.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
        }
    });
    tokio::time::sleep(Duration::from_millis(500)).await;

    let c = tokio::task::spawn_blocking(move || {
        client(port, &["--preset", "wan", "--duration", "2"]).wait(secs(90.0))
    })
    .await
    .unwrap();
    assert_eq!(c.status.code(), Some(3), "{}\n{}", c.stdout, c.stderr);
    let cj = c.json();
    assert_eq!(cj["handshake"], "refused", "{cj}");
    let why = cj["refusal"].as_str().unwrap();
    assert!(why.contains("2 parties answered"), "{why}");
    assert!(
        why.contains(&format!("an Accept from server {rogue_id}")),
        "{why}"
    );
    assert!(
        why.contains(&format!("an Accept from server {server_id}")),
        "{why}"
    );
    assert_eq!(cj["master_states_sent"], 0, "{cj}");
    assert!(answered.load(std::sync::atomic::Ordering::Relaxed) >= 1);
    rogue.abort();
    a.z.close().await.unwrap();

    let s = tokio::task::spawn_blocking(move || {
        srv.terminate();
        srv.wait(secs(60.0))
    })
    .await
    .unwrap();
    assert!(s.status.success(), "{}\n{}", s.status, s.stderr);
    let sj = s.json();
    // The server accepted the client, which left at once: not one master
    // state reached the stage, and the session ended on the client's
    // leaving (or the watchdog, whichever came first).
    assert_eq!(sj["handshakes"]["accepted"], 1, "{sj}");
    assert_eq!(sj["link_to_slave"]["received"], 0, "{sj}");
    for h in sj["holds"].as_array().unwrap() {
        assert!(h["cause"] == "PeerLost" || h["cause"] == "Watchdog", "{sj}");
    }
    eprintln!("rogue queryable: the client refused: {why}");
}

// ---------------------------------------------------------------------------
// Case 8: a second server

#[test]
fn a_second_server_on_the_rig_refuses_to_start() {
    let _one = ONE_AT_A_TIME.blocking_lock();
    let dir = temp_dir("second-server");
    let rig = engaged_rig_blocking(&dir);
    let (server_csv, client_csv) = (rig.server_csv.clone(), rig.client_csv.clone());
    let port2 = free_port();
    let second = Proc::spawn(
        "second teleop-server",
        "teleop-server",
        &strings(&[
            "--rig",
            "t",
            "--json",
            "--preset",
            "wan",
            "--listen",
            &endpoint(port2),
            "--connect",
            &endpoint(rig.port),
        ]),
    )
    .wait(secs(180.0));
    // The session goes on after it (`finish_blocking` lets it run 4 s).
    let (cj, sj) = finish_blocking(rig);
    assert_eq!(second.status.code(), Some(1), "{}", second.stderr);
    assert!(
        second.stderr.contains("already has a live server"),
        "{}",
        second.stderr
    );
    let first_id = cj["accept"]["server_id"].as_str().unwrap();
    assert!(second.stderr.contains(first_id), "{}", second.stderr);
    assert!(!second.stderr.contains("ready:"), "{}", second.stderr);
    assert_undisturbed(&cj, &sj);
    assert_eq!(sj["handshakes"]["refused"], 0, "{sj}");
    assert_eq!(sj["link_to_slave"]["forged"], 0, "{sj}");
    assert_eq!(sj["link_to_slave"]["rejected"], 0, "{sj}");
    let (worst, rows) = assert_stage_followed_the_client_only(&server_csv, &client_csv);
    let line = second
        .stderr
        .lines()
        .find(|l| l.contains("already has a live server"))
        .unwrap_or_default();
    eprintln!(
        "second server: exit {:?}: {line}; reference within {:.3} nm of kp theta over {rows} rows",
        second.status.code(),
        worst * 1e9
    );
    // Kept when an assertion fails: the records show what happened.
    let _ = std::fs::remove_dir_all(&dir);
}
