//! Added latency of the impairment relay on loopback, UDP and TCP, at 0 and
//! 10 ms of delay. Budget (issue 5): at most 50 us beyond the requested delay
//! at the median.
//!
//! A sender thread writes a 16-byte message with its send time every
//! `PERIOD`; a receiver thread stamps the arrival. Both use one `Instant`
//! origin (same process), so one-way delay is measured directly. "added" is
//! one-way minus requested; "vs direct" also subtracts the median of the same
//! traffic sent straight to the receiver (the relay costs one extra hop).
//!
//! Run: `cargo bench -p teleop-sim --bench relay` (about 15 s).
//! `RELAY_BENCH_N` changes the message count per case (default 2000; 50
//! with `--test`, the smoke run CI makes);
//! `RELAY_BENCH_RT=N` runs the relay's threads under SCHED_FIFO N;
//! `RELAY_BENCH_SPIN_US` overrides the spin margin.

use std::io::{Read, Write};
use std::net::{SocketAddr, TcpListener, TcpStream, UdpSocket};
use std::time::{Duration, Instant};
use teleop_sim::relay::{self, LinkParams, Proto, RelayConfig};

const PERIOD: Duration = Duration::from_millis(1);

fn lo() -> SocketAddr {
    "127.0.0.1:0".parse().unwrap()
}

fn stamp(t0: Instant, seq: u64) -> [u8; 16] {
    let mut m = [0u8; 16];
    m[..8].copy_from_slice(&seq.to_le_bytes());
    m[8..].copy_from_slice(&(t0.elapsed().as_nanos() as u64).to_le_bytes());
    m
}

fn one_way_s(t0: Instant, m: &[u8]) -> f64 {
    let sent = u64::from_le_bytes(m[8..16].try_into().unwrap());
    (t0.elapsed().as_nanos() as u64 - sent) as f64 * 1e-9
}

/// One-way delays of `n` datagrams sent to `to`, received on `rx`.
fn udp_one_way(rx: UdpSocket, to: SocketAddr, n: usize) -> Vec<f64> {
    let t0 = Instant::now();
    rx.set_read_timeout(Some(Duration::from_secs(2))).unwrap();
    let recv = std::thread::spawn(move || {
        let mut out = Vec::with_capacity(n);
        let mut buf = [0u8; 64];
        while out.len() < n {
            match rx.recv(&mut buf) {
                Ok(16) => out.push(one_way_s(t0, &buf)),
                Ok(_) => {}
                Err(_) => break,
            }
        }
        out
    });
    let tx = UdpSocket::bind(lo()).unwrap();
    let mut next = Instant::now();
    for k in 0..n as u64 {
        next += PERIOD;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        tx.send_to(&stamp(t0, k), to).unwrap();
    }
    recv.join().unwrap()
}

/// One-way delays of `n` 16-byte messages written to a connection to `to`,
/// read from the connection `listener` accepts.
fn tcp_one_way(listener: TcpListener, to: SocketAddr, n: usize) -> Vec<f64> {
    let t0 = Instant::now();
    let recv = std::thread::spawn(move || {
        let (mut s, _) = listener.accept().unwrap();
        s.set_nodelay(true).unwrap();
        let mut out = Vec::with_capacity(n);
        let mut m = [0u8; 16];
        while out.len() < n && s.read_exact(&mut m).is_ok() {
            out.push(one_way_s(t0, &m));
        }
        out
    });
    let mut tx = TcpStream::connect(to).unwrap();
    tx.set_nodelay(true).unwrap();
    let mut next = Instant::now();
    for k in 0..n as u64 {
        next += PERIOD;
        std::thread::sleep(next.saturating_duration_since(Instant::now()));
        tx.write_all(&stamp(t0, k)).unwrap();
    }
    let out = recv.join().unwrap();
    drop(tx);
    out
}

fn quantile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[((v.len() - 1) as f64 * q).round() as usize]
}

fn run(proto: Proto, delay_s: Option<f64>, n: usize) -> Vec<f64> {
    match proto {
        Proto::Udp => {
            let rx = UdpSocket::bind(lo()).unwrap();
            let target = rx.local_addr().unwrap();
            let Some(d) = delay_s else {
                return udp_one_way(rx, target, n);
            };
            let relay = start(proto, target, d);
            let out = udp_one_way(rx, relay.local_addr(), n);
            report_inside(&relay.stop());
            out
        }
        Proto::Tcp => {
            let listener = TcpListener::bind(lo()).unwrap();
            let target = listener.local_addr().unwrap();
            let Some(d) = delay_s else {
                return tcp_one_way(listener, target, n);
            };
            let relay = start(proto, target, d);
            let out = tcp_one_way(listener, relay.local_addr(), n);
            report_inside(&relay.stop());
            out
        }
    }
}

fn start(proto: Proto, target: SocketAddr, d: f64) -> relay::RelayHandle {
    let mut cfg = RelayConfig::new(proto, lo(), target);
    cfg.realtime_priority = std::env::var("RELAY_BENCH_RT")
        .ok()
        .and_then(|v| v.parse().ok());
    if let Some(us) = std::env::var("RELAY_BENCH_SPIN_US")
        .ok()
        .and_then(|v| v.parse::<f64>().ok())
    {
        cfg.spin_s = us * 1e-6;
    }
    cfg.params = LinkParams {
        t1_s: d,
        t2_s: d,
        ..LinkParams::default()
    };
    relay::start(&cfg).unwrap()
}

fn report_inside(s: &relay::RelayStats) {
    let us = |v: Option<f64>| v.map_or(f64::NAN, |v| v * 1e6);
    println!(
        "    inside the relay (release - scheduled): p50 {:.0} us  p99 {:.0} us  max {:.0} us",
        us(s.c2s.added_delay_p50_s),
        us(s.c2s.added_delay_p99_s),
        us(s.c2s.added_delay_max_s)
    );
}

fn main() {
    // `cargo bench -- --test` (CI's smoke run) only checks that it runs.
    let smoke = std::env::args().any(|a| a == "--test");
    let n: usize = std::env::var("RELAY_BENCH_N")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(if smoke { 50 } else { 2000 });
    println!("relay added latency, loopback, {n} messages of 16 B every 1 ms per case");
    for proto in [Proto::Udp, Proto::Tcp] {
        let mut direct = run(proto, None, n);
        let direct_p50 = quantile(&mut direct, 0.5);
        println!(
            "{proto} direct (no relay): one-way p50 {:.1} us  p99 {:.1} us",
            direct_p50 * 1e6,
            quantile(&mut direct, 0.99) * 1e6
        );
        for d in [0.0, 0.010] {
            let mut v = run(proto, Some(d), n);
            assert_eq!(v.len(), n, "{proto} at {d} s: messages lost");
            let p50 = quantile(&mut v, 0.5) - d;
            let p99 = quantile(&mut v, 0.99) - d;
            println!(
                "{proto} relay delay {:>4.0} ms: added p50 {:.1} us  p99 {:.1} us  \
                 (vs direct: p50 {:.1} us)",
                d * 1e3,
                p50 * 1e6,
                p99 * 1e6,
                (p50 - direct_p50) * 1e6
            );
        }
    }
}
