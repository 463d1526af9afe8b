//! TCP relay: each accepted connection gets its own connection to the
//! target and, per direction, a reader and a release queue with its thread.
//!
//! A chunk is whatever one `read` returned; it is written whole at its
//! release instant, and release instants never decrease within a direction,
//! so jitter cannot reorder the byte stream. End of stream (the peer's FIN,
//! or a read error) is queued like a chunk and becomes a write shutdown on
//! the other side once everything before it is delivered. A failed write
//! closes both sockets of the connection. Connection set-up is not delayed.
//! Nagle is off on both sides: it would hold small chunks for the peer's ACK.

use super::impair::{Dir, Impairer};
use super::scheduler::{Admitted, Lane};
use super::{RelayConfig, RelayError, Shared, Started};
use std::collections::HashMap;
use std::io::{Read, Write};
use std::net::{Ipv4Addr, Ipv6Addr, Shutdown, SocketAddr, TcpListener, TcpStream};
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

const CONNECT_TIMEOUT: Duration = Duration::from_secs(3);
const READ_BUF: usize = 65536;

enum Chunk {
    Data(Vec<u8>),
    Eof,
}

/// What the stopper needs to unblock a connection's threads.
struct ConnHandles {
    streams: [TcpStream; 2],
    lanes: [Arc<Lane<Chunk>>; 2],
}

impl ConnHandles {
    fn shut(&self) {
        for s in &self.streams {
            let _ = s.shutdown(Shutdown::Both);
        }
        for l in &self.lanes {
            l.close();
        }
    }
}

type Registry = Arc<Mutex<HashMap<u64, ConnHandles>>>;

fn io_err(what: &'static str, addr: SocketAddr) -> impl FnOnce(std::io::Error) -> RelayError {
    move |source| RelayError::Io { what, addr, source }
}

pub(crate) fn start(cfg: &RelayConfig, shared: &Arc<Shared>) -> Result<Started, RelayError> {
    let listener = TcpListener::bind(cfg.listen).map_err(io_err("listen on TCP", cfg.listen))?;
    let local_addr = listener
        .local_addr()
        .map_err(io_err("listen on TCP", cfg.listen))?;
    let registry: Registry = Arc::default();
    let acceptor = Acceptor {
        listener,
        cfg: cfg.clone(),
        shared: shared.clone(),
        registry: registry.clone(),
    };
    let accept = std::thread::Builder::new()
        .name("relay-tcp-accept".into())
        .spawn(move || acceptor.run())
        .map_err(io_err("start a thread for", cfg.listen))?;
    // A connection to ourselves wakes the blocked accept after stop is set.
    let wake: SocketAddr = match local_addr {
        SocketAddr::V4(a) if a.ip().is_unspecified() => (Ipv4Addr::LOCALHOST, a.port()).into(),
        SocketAddr::V6(a) if a.ip().is_unspecified() => (Ipv6Addr::LOCALHOST, a.port()).into(),
        a => a,
    };
    Ok(Started {
        local_addr,
        threads: vec![accept],
        stopper: Some(Box::new(move || {
            for c in registry.lock().unwrap_or_else(|e| e.into_inner()).values() {
                c.shut();
            }
            let _ = TcpStream::connect_timeout(&wake, Duration::from_secs(1));
        })),
    })
}

struct Acceptor {
    listener: TcpListener,
    cfg: RelayConfig,
    shared: Arc<Shared>,
    registry: Registry,
}

impl Acceptor {
    fn run(self) {
        let mut conns: Vec<JoinHandle<()>> = Vec::new();
        let mut next_id = 0u64;
        loop {
            let accepted = self.listener.accept();
            if self.shared.stop.load(Ordering::SeqCst) {
                break;
            }
            let client = match accepted {
                Ok((s, _)) => s,
                Err(e) => {
                    tracing::warn!("relay: accept failed: {e}");
                    std::thread::sleep(Duration::from_millis(10));
                    continue;
                }
            };
            let id = next_id;
            next_id += 1;
            let conn = Conn {
                id,
                cfg: self.cfg.clone(),
                shared: self.shared.clone(),
                registry: self.registry.clone(),
            };
            conns.retain(|h| !h.is_finished());
            match std::thread::Builder::new()
                .name("relay-tcp-conn".into())
                .spawn(move || conn.run(client))
            {
                Ok(h) => conns.push(h),
                Err(e) => tracing::warn!("relay: no thread for a connection: {e}"),
            }
        }
        for h in conns {
            let _ = h.join();
        }
    }
}

struct Conn {
    id: u64,
    cfg: RelayConfig,
    shared: Arc<Shared>,
    registry: Registry,
}

impl Conn {
    fn run(self, client: TcpStream) {
        let stats = &self.shared.stats;
        let server = match TcpStream::connect_timeout(&self.cfg.target, CONNECT_TIMEOUT) {
            Ok(s) => s,
            Err(e) => {
                tracing::warn!("relay: cannot connect to {}: {e}", self.cfg.target);
                stats.connect_failures.fetch_add(1, Ordering::Relaxed);
                return;
            }
        };
        let _ = client.set_nodelay(true);
        let _ = server.set_nodelay(true);
        stats.sessions_opened.fetch_add(1, Ordering::Relaxed);
        stats.sessions_active.fetch_add(1, Ordering::Relaxed);
        if let Err(e) = self.relay(client, server) {
            tracing::warn!("relay: connection {} failed: {e}", self.id);
        }
        self.registry
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .remove(&self.id);
        stats.sessions_active.fetch_sub(1, Ordering::Relaxed);
    }

    fn lane(&self, dir: Dir, writer: Writer) -> Arc<Lane<Chunk>> {
        let counters = match dir {
            Dir::C2s => self.shared.stats.c2s.clone(),
            Dir::S2c => self.shared.stats.s2c.clone(),
        };
        Arc::new(Lane::new(
            Impairer::new(self.cfg.seed.wrapping_add(self.id), dir, true),
            counters,
            self.cfg.max_queue_bytes,
            self.cfg.spin_s,
            Box::new(move |c| writer.send(c)),
        ))
    }

    fn relay(&self, client: TcpStream, server: TcpStream) -> std::io::Result<()> {
        let broken = Arc::new(AtomicBool::new(false));
        let both = Arc::new([client.try_clone()?, server.try_clone()?]);
        let writer = |dir, dst| Writer {
            dst,
            dir,
            broken: broken.clone(),
            both: both.clone(),
            shared: self.shared.clone(),
        };
        let c2s = self.lane(Dir::C2s, writer(Dir::C2s, server.try_clone()?));
        let s2c = self.lane(Dir::S2c, writer(Dir::S2c, client.try_clone()?));
        {
            let mut reg = self.registry.lock().unwrap_or_else(|e| e.into_inner());
            let h = ConnHandles {
                streams: [client.try_clone()?, server.try_clone()?],
                lanes: [c2s.clone(), s2c.clone()],
            };
            // Checked under the registry lock, so the stopper either sees
            // this connection or this check sees the stop.
            if self.shared.stop.load(Ordering::SeqCst) {
                h.shut();
                return Ok(());
            }
            reg.insert(self.id, h);
        }
        let mut threads = Vec::new();
        for lane in [c2s.clone(), s2c.clone()] {
            let sh = self.shared.clone();
            threads.push(
                std::thread::Builder::new()
                    .name("relay-tcp-write".into())
                    .spawn(move || {
                        sh.enter_data_thread();
                        lane.run()
                    })?,
            );
        }
        let shared = self.shared.clone();
        let lane = s2c.clone();
        let src = server.try_clone()?;
        threads.push(
            std::thread::Builder::new()
                .name("relay-tcp-read".into())
                .spawn(move || read_side(src, &lane, Dir::S2c, &shared))?,
        );
        read_side(client, &c2s, Dir::C2s, &self.shared);
        for t in threads {
            let _ = t.join();
        }
        Ok(())
    }
}

/// Read `src` until end of stream, queueing each chunk, then the end mark.
fn read_side(mut src: TcpStream, lane: &Lane<Chunk>, dir: Dir, shared: &Shared) {
    shared.enter_data_thread();
    let mut buf = vec![0u8; READ_BUF];
    loop {
        let (chunk, len) = match src.read(&mut buf) {
            Ok(0) | Err(_) => (Chunk::Eof, 0),
            Ok(n) => (Chunk::Data(buf[..n].to_vec()), n),
        };
        let eof = matches!(chunk, Chunk::Eof);
        let params = shared.live.for_dir(dir);
        let admitted = lane.admit(Instant::now(), chunk, len, params, false, true);
        if eof || admitted == Admitted::Closed {
            return;
        }
    }
}

/// The release side of one direction of one connection.
struct Writer {
    dst: TcpStream,
    dir: Dir,
    /// Set by whichever writer fails first; the other one discards.
    broken: Arc<AtomicBool>,
    both: Arc<[TcpStream; 2]>,
    shared: Arc<Shared>,
}

impl Writer {
    fn send(&self, c: Chunk) -> ControlFlow<()> {
        match c {
            Chunk::Data(d) => {
                if !self.broken.load(Ordering::Relaxed) && (&self.dst).write_all(&d).is_err() {
                    let counters = match self.dir {
                        Dir::C2s => &self.shared.stats.c2s,
                        Dir::S2c => &self.shared.stats.s2c,
                    };
                    counters.send_errors.fetch_add(1, Ordering::Relaxed);
                    self.broken.store(true, Ordering::Relaxed);
                    // Both readers see end of stream, queue their end marks,
                    // and both writers finish.
                    for s in self.both.iter() {
                        let _ = s.shutdown(Shutdown::Both);
                    }
                }
                ControlFlow::Continue(())
            }
            Chunk::Eof => {
                let _ = self.dst.shutdown(Shutdown::Write);
                ControlFlow::Break(())
            }
        }
    }
}
