//! Sustained 10 kHz in each direction through the project path, in two
//! processes on loopback: loss by sequence numbers, and the memory (RSS) of
//! both processes over the run.
//!
//! Each process runs a 10 kHz loop on `rt_loop::spawn_loop` (as the server
//! and the client do): every tick it takes the newest peer state from its
//! `declare_state_subscriber` handoff, builds the next state with
//! `HeaderBuilder` (seq +1 per tick) and writes it into a handoff that
//! `StatePublisher::spawn_pump` encodes and puts. This binary is the master side
//! (listens on tcp/127.0.0.1:<port>); it re-executes itself as the slave
//! side (connects). RSS comes from /proc/self/statm once a second.
//!
//! Loss = sequence gaps at the receiver (`LinkSummary::lost`) over
//! (accepted + lost); the pump's `superseded` counts the part of it that
//! never left the sender (the pump task fell behind the loop).
//!
//!   cargo bench -p teleop-net --bench sustained -- [--duration 60] [--rate-hz 10000]
//!       [--spin-us 10] [--prio 0] [--port 17462] [--handoff queue|latest] [--cc drop|block]
//!       [--queue-depth 256]
//!   cargo bench -p teleop-net --bench sustained -- --test     (smoke: 1 s)

#[path = "support/mod.rs"]
mod support;

use serde::{Deserialize, Serialize};
use std::io::BufRead;
use std::time::Duration;
use support::{flag, has, rss_kib, slope};
use teleop_common::protocol::link::HeaderBuilder;
use teleop_common::protocol::{MasterState, PortEnergy, ServerState, SlaveState};
use teleop_net::handoff::{latest, queue, LatestWriter, QueueWriter};
use teleop_net::pubsub::{declare_state_subscriber, wait_for_subscribers, StatePublisher};
use teleop_net::rt_loop::{spawn_loop, Flow, LoopConfig};
use teleop_net::{open_session, MonotonicClock};
use zenoh::qos::CongestionControl;

const KEY_M: &str = "bench/sustained/m";
const KEY_S: &str = "bench/sustained/s";

/// What one side measured.
#[derive(Debug, Clone, Serialize, Deserialize)]
struct SideReport {
    side: String,
    /// Loop ticks = states written into the pump's handoff.
    written: u64,
    superseded: u64,
    sent: u64,
    /// Of the peer's stream.
    received: u64,
    accepted: u64,
    lost: u64,
    late: u64,
    duplicate: u64,
    rejected: u64,
    loop_period_p999_us: Option<f64>,
    loop_overruns: u64,
    rss_start_kib: u64,
    rss_end_kib: u64,
    rss_max_kib: u64,
    /// Least-squares slope over the whole run [KiB/min].
    rss_slope_kib_per_min: f64,
    /// The same over the second half of the run.
    rss_slope_second_half_kib_per_min: f64,
    rss_samples: usize,
}

#[derive(Clone, Copy)]
struct Opts {
    port: u16,
    duration_s: f64,
    rate_hz: f64,
    spin_us: f64,
    prio: i32,
    /// Outgoing handoff: `queue` (`handoff::queue` + `pump_queue`) or
    /// `latest` (the triple buffer + `pump`).
    use_queue: bool,
    /// State publishers with `CongestionControl::Block` instead of Drop.
    block: bool,
    /// Depth of the outgoing queue handoff [values].
    queue_depth: usize,
}

/// Default queue depth of the outgoing handoff [values]: 25.6 ms at 10 kHz.
const QUEUE_DEPTH: usize = 256;

enum Tx<T> {
    Latest(LatestWriter<T>),
    Queue(QueueWriter<T>),
}

impl<T: Send> Tx<T> {
    fn put(&mut self, v: T) {
        match self {
            Tx::Latest(w) => w.write(v),
            Tx::Queue(w) => {
                w.push(v);
            }
        }
    }
}

fn master_state(h: &mut HeaderBuilder, now_s: f64) -> MasterState {
    MasterState {
        header: h.next(now_s),
        session_token: 1,
        energy: PortEnergy::default(),
        theta_rad: 0.5,
        theta_dot_rad_s: 0.1,
        theta_ddot_rad_s2: 2.0,
        operator_force_n: 0.01,
    }
}

fn slave_state(h: &mut HeaderBuilder, now_s: f64) -> SlaveState {
    SlaveState {
        header: h.next(now_s),
        session_token: 1,
        energy: PortEnergy::default(),
        position_m: 50e-6,
        reference_m: 50e-6,
        force_n: 1e-3,
        voltage_v: 40.0,
        sliding_s: 0.0,
        pest_n: 0.1,
        server_state: ServerState::Engaged,
        hold_cause: None,
    }
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let smoke = has(&args, "--test");
    let opts = Opts {
        port: flag(&args, "--port", 17462),
        duration_s: flag(&args, "--duration", if smoke { 1.0 } else { 60.0 }),
        rate_hz: flag(&args, "--rate-hz", 10_000.0),
        spin_us: flag(&args, "--spin-us", 10.0),
        prio: flag(&args, "--prio", 0),
        use_queue: flag::<String>(&args, "--handoff", "queue".into()) == "queue",
        block: flag::<String>(&args, "--cc", "drop".into()) == "block",
        queue_depth: flag(&args, "--queue-depth", QUEUE_DEPTH),
    };
    let rt = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .expect("tokio runtime");
    if std::env::var(support::ROLE_ENV).as_deref() == Ok("slave") {
        let (r, _) = rt.block_on(side(false, opts, None));
        println!("REPORT {}", serde_json::to_string(&r).unwrap());
        return;
    }
    let child_args: Vec<String> = [
        "--port",
        &opts.port.to_string(),
        "--duration",
        &opts.duration_s.to_string(),
        "--rate-hz",
        &opts.rate_hz.to_string(),
        "--spin-us",
        &opts.spin_us.to_string(),
        "--prio",
        &opts.prio.to_string(),
        "--handoff",
        if opts.use_queue { "queue" } else { "latest" },
        "--cc",
        if opts.block { "block" } else { "drop" },
        "--queue-depth",
        &opts.queue_depth.to_string(),
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let (master, child) = rt.block_on(side(true, opts, Some(child_args)));
    let mut child = child.expect("peer process");
    let mut slave: Option<SideReport> = None;
    if let Some(out) = child.stdout.take() {
        for line in std::io::BufReader::new(out).lines().map_while(Result::ok) {
            if let Some(j) = line.strip_prefix("REPORT ") {
                slave = serde_json::from_str(j).ok();
            }
        }
    }
    support::reap(child, Duration::from_secs(5));
    let slave = slave.expect("the slave side reported nothing");
    print_report(&opts, &master, &slave);
}

fn print_report(o: &Opts, m: &SideReport, s: &SideReport) {
    println!(
        "sustained: {} Hz each direction, {} s, outgoing handoff {}, congestion {}, loop spin {} us, {}",
        o.rate_hz,
        o.duration_s,
        if o.use_queue {
            format!("queue({}) + pump_queue", o.queue_depth)
        } else {
            "latest + pump".to_string()
        },
        if o.block { "Block" } else { "Drop" },
        o.spin_us,
        if o.prio > 0 {
            format!("SCHED_FIFO {}", o.prio)
        } else {
            "SCHED_OTHER".into()
        }
    );
    for (dir, tx, rx) in [("master->slave", m, s), ("slave->master", s, m)] {
        let total = rx.accepted + rx.lost;
        println!(
            "{dir}: written {} sent {} superseded {} | received {} accepted {} lost {} \
             ({:.4}%), late {} dup {} rejected {}",
            tx.written,
            tx.sent,
            tx.superseded,
            rx.received,
            rx.accepted,
            rx.lost,
            100.0 * rx.lost as f64 / (total.max(1)) as f64,
            rx.late,
            rx.duplicate,
            rx.rejected
        );
    }
    for r in [m, s] {
        println!(
            "{} RSS: start {} KiB, end {} KiB, max {} KiB, slope {:.1} KiB/min \
             (second half {:.1} KiB/min), {} samples; loop period p99.9 {:.1} us, overruns {}",
            r.side,
            r.rss_start_kib,
            r.rss_end_kib,
            r.rss_max_kib,
            r.rss_slope_kib_per_min,
            r.rss_slope_second_half_kib_per_min,
            r.rss_samples,
            r.loop_period_p999_us.unwrap_or(f64::NAN),
            r.loop_overruns
        );
    }
}

/// One side; the master side starts the peer process (`peer_args`) once
/// its session listens, and returns it.
async fn side(
    is_master: bool,
    o: Opts,
    peer_args: Option<Vec<String>>,
) -> (SideReport, Option<std::process::Child>) {
    let z = if is_master {
        support::zenoh_listen(o.port)
    } else {
        support::zenoh_connect(o.port)
    };
    let session = open_session(&z)
        .await
        .unwrap_or_else(|e| panic!("session: {e:#}"));
    let child = peer_args.map(|a| support::spawn_peer("slave", &a));
    let clock = MonotonicClock::new();
    let (out_key, in_key) = if is_master {
        (KEY_M, KEY_S)
    } else {
        (KEY_S, KEY_M)
    };
    let cc = if o.block {
        CongestionControl::Block
    } else {
        CongestionControl::Drop
    };
    // Both sides hold session 1's key, as after a handshake.
    let keys = teleop_net::session_keys::SessionKeys::keyed(
        1,
        &teleop_common::protocol::auth::SessionKey::from_bytes([0x5E; 32]),
        o.rate_hz,
    );
    let publisher = StatePublisher::declare_with(&session, out_key, cc, keys.clone())
        .await
        .expect("publisher");
    let period = 1.0 / o.rate_hz;
    let mut cfg = LoopConfig::new(if is_master { "master" } else { "slave" }, period)
        .with_spin_margin_s(o.spin_us * 1e-6);
    if o.prio > 0 {
        cfg = cfg.with_realtime_priority(o.prio);
    }
    let duration = o.duration_s;

    macro_rules! run {
        ($out:ty, $in:ty, $make:ident) => {{
            let (sub, mut rx) = declare_state_subscriber::<$in, _>(&session, in_key, clock, keys.clone())
                .await
                .expect("subscriber");
            assert!(
                wait_for_subscribers(publisher.publisher(), Duration::from_secs(30))
                    .await
                    .unwrap(),
                "the peer never subscribed"
            );
            // The pump polls at the stream's rate: one state per loop tick.
            let (mut tx, pump) = if o.use_queue {
                let (w, r) = queue::<$out>(o.queue_depth);
                (Tx::Queue(w), publisher.spawn_pump_queue(r, cfg.period_s))
            } else {
                let (w, r) = latest::<$out>();
                (Tx::Latest(w), publisher.spawn_pump(r, cfg.period_s))
            };
            let pump = pump.expect("pump thread");
            let mut h = HeaderBuilder::new().with_unix_offset(Some(1.8e9)); // wall stamps, as the live sites send them
            let mut end_s = None;
            let handle = spawn_loop(cfg, clock, move |t| {
                let end = *end_s.get_or_insert(t.now_s + duration);
                if let Some(r) = rx.take_new() {
                    h.on_peer_message(&r.msg.header, r.received_at_s);
                }
                tx.put($make(&mut h, t.now_s));
                if t.now_s >= end {
                    Flow::Stop
                } else {
                    Flow::Continue
                }
            })
            .expect("loop thread");
            let t0 = clock.now_s();
            let mut rss = Vec::new();
            while !handle.is_finished() {
                if let Some(k) = rss_kib() {
                    rss.push((clock.now_s() - t0, k as f64));
                }
                tokio::time::sleep(Duration::from_millis(1000)).await;
            }
            if let Some(k) = rss_kib() {
                rss.push((clock.now_s() - t0, k as f64));
            }
            let report = handle.join().expect("loop");
            // The loop's writer is gone: the pump ends.
            let pumped = pump.finish(Duration::from_secs(10)).await.expect("pump");
            // Let the peer's last messages arrive.
            tokio::time::sleep(Duration::from_millis(700)).await;
            let link = sub.summary(clock.now_s());
            (report, pumped, link, rss)
        }};
    }
    let (report, pumped, link, rss) = if is_master {
        run!(MasterState, SlaveState, master_state)
    } else {
        run!(SlaveState, MasterState, slave_state)
    };
    let half = rss.last().map_or(0.0, |p| p.0 / 2.0);
    let second: Vec<(f64, f64)> = rss.iter().copied().filter(|p| p.0 >= half).collect();
    let r = SideReport {
        side: if is_master { "master" } else { "slave" }.into(),
        written: pumped.written,
        superseded: pumped.superseded,
        sent: pumped.sent,
        received: link.received,
        accepted: link.accepted,
        lost: link.lost,
        late: link.late,
        duplicate: link.duplicate,
        rejected: link.rejected,
        loop_period_p999_us: report.timing.period_p999_s.map(|x| x * 1e6),
        loop_overruns: report.timing.overruns,
        rss_start_kib: rss.first().map_or(0, |p| p.1 as u64),
        rss_end_kib: rss.last().map_or(0, |p| p.1 as u64),
        rss_max_kib: rss.iter().map(|p| p.1 as u64).max().unwrap_or(0),
        rss_slope_kib_per_min: slope(&rss) * 60.0,
        rss_slope_second_half_kib_per_min: slope(&second) * 60.0,
        rss_samples: rss.len(),
    };
    let _ = session.close().await;
    (r, child)
}
