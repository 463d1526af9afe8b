//! UDP relay: one listen socket, one session per client address (a socket
//! connected to the target, so the target's replies come back to the right
//! client), one release queue and thread per direction.
//!
//! Threads: the listen reader, one reader per session, the c2s and the s2c
//! release threads. Readers poll the stop flag every [`POLL`].

use super::impair::{Dir, Impairer};
use super::scheduler::Lane;
use super::{RelayConfig, RelayError, Shared, Started};
use std::collections::HashMap;
use std::net::{Ipv4Addr, Ipv6Addr, SocketAddr, UdpSocket};
use std::ops::ControlFlow;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

/// How often blocked readers look at the stop flag and the idle timer.
const POLL: Duration = Duration::from_millis(100);
/// Largest UDP payload.
const MAX_DATAGRAM: usize = 65536;

type C2sItem = (Arc<UdpSocket>, Vec<u8>);
type S2cItem = (SocketAddr, Vec<u8>);

struct Session {
    sock: Arc<UdpSocket>,
    /// Last traffic either way [ns since the relay started].
    last_seen_ns: AtomicU64,
}

/// Socket receive buffer asked for (the kernel caps it at net.core.rmem_max):
/// the default ~200 KiB holds only ~200 small datagrams, 20 ms at 10 kHz,
/// less than a reader can be preempted for on a loaded machine.
const RECV_BUFFER_BYTES: libc::c_int = 4 << 20;

/// Ask for [`RECV_BUFFER_BYTES`] of receive buffer on `sock` (the relay's
/// sockets, and a test's receiver of 10 kHz traffic).
pub fn enlarge_receive_buffer(sock: &UdpSocket) {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        let v: libc::c_int = RECV_BUFFER_BYTES;
        // SAFETY: setsockopt on a socket we own, with a pointer to a live
        // c_int and its size. Failure only leaves the default size.
        unsafe {
            libc::setsockopt(
                sock.as_raw_fd(),
                libc::SOL_SOCKET,
                libc::SO_RCVBUF,
                (&v as *const libc::c_int).cast(),
                std::mem::size_of::<libc::c_int>() as libc::socklen_t,
            );
        }
    }
}

fn is_timeout(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::WouldBlock | std::io::ErrorKind::TimedOut
    )
}

fn io_err(what: &'static str, addr: SocketAddr) -> impl FnOnce(std::io::Error) -> RelayError {
    move |source| RelayError::Io { what, addr, source }
}

pub(crate) fn start(cfg: &RelayConfig, shared: &Arc<Shared>) -> Result<Started, RelayError> {
    let listen = UdpSocket::bind(cfg.listen).map_err(io_err("bind UDP", cfg.listen))?;
    enlarge_receive_buffer(&listen);
    listen
        .set_read_timeout(Some(POLL))
        .map_err(io_err("configure UDP", cfg.listen))?;
    let local_addr = listen
        .local_addr()
        .map_err(io_err("configure UDP", cfg.listen))?;
    let listen = Arc::new(listen);
    let fifo = !cfg.reorder;
    let sh = shared.clone();
    let c2s: Arc<Lane<C2sItem>> = Arc::new(Lane::new(
        Impairer::new(cfg.seed, Dir::C2s, fifo),
        shared.stats.c2s.clone(),
        cfg.max_queue_bytes,
        cfg.spin_s,
        Box::new(move |(sock, data): C2sItem| {
            if sock.send(&data).is_err() {
                sh.stats.c2s.send_errors.fetch_add(1, Ordering::Relaxed);
            }
            ControlFlow::Continue(())
        }),
    ));
    let sh = shared.clone();
    let sock = listen.clone();
    let s2c: Arc<Lane<S2cItem>> = Arc::new(Lane::new(
        Impairer::new(cfg.seed, Dir::S2c, fifo),
        shared.stats.s2c.clone(),
        cfg.max_queue_bytes,
        cfg.spin_s,
        Box::new(move |(addr, data): S2cItem| {
            if sock.send_to(&data, addr).is_err() {
                sh.stats.s2c.send_errors.fetch_add(1, Ordering::Relaxed);
            }
            ControlFlow::Continue(())
        }),
    ));

    let mut threads = Vec::new();
    let spawn = |name: &str, f: Box<dyn FnOnce() + Send>| {
        std::thread::Builder::new()
            .name(name.into())
            .spawn(f)
            .map_err(io_err("start a thread for", cfg.listen))
    };
    let (lane, sh) = (c2s.clone(), shared.clone());
    threads.push(spawn(
        "relay-udp-c2s",
        Box::new(move || {
            sh.enter_data_thread();
            lane.run()
        }),
    )?);
    let (lane, sh) = (s2c.clone(), shared.clone());
    threads.push(spawn(
        "relay-udp-s2c",
        Box::new(move || {
            sh.enter_data_thread();
            lane.run()
        }),
    )?);

    let reader = ListenReader {
        listen,
        target: cfg.target,
        idle: Duration::from_secs_f64(cfg.udp_idle_s),
        shared: shared.clone(),
        c2s: c2s.clone(),
        s2c: s2c.clone(),
    };
    threads.push(spawn("relay-udp-listen", Box::new(move || reader.run()))?);

    Ok(Started {
        local_addr,
        threads,
        stopper: Some(Box::new(move || {
            c2s.close();
            s2c.close();
        })),
    })
}

struct ListenReader {
    listen: Arc<UdpSocket>,
    target: SocketAddr,
    idle: Duration,
    shared: Arc<Shared>,
    c2s: Arc<Lane<C2sItem>>,
    s2c: Arc<Lane<S2cItem>>,
}

impl ListenReader {
    fn run(self) {
        self.shared.enter_data_thread();
        let sessions: Arc<Mutex<HashMap<SocketAddr, Arc<Session>>>> = Arc::default();
        let mut readers: Vec<JoinHandle<()>> = Vec::new();
        let mut buf = vec![0u8; MAX_DATAGRAM];
        while !self.shared.stop.load(Ordering::Relaxed) {
            let (n, client) = match self.listen.recv_from(&mut buf) {
                Ok(x) => x,
                Err(e) if is_timeout(&e) => continue,
                // ICMP errors and the like: nothing to forward.
                Err(_) => continue,
            };
            let arrival = Instant::now();
            let session = {
                let mut map = sessions.lock().unwrap_or_else(|e| e.into_inner());
                match map.get(&client) {
                    Some(s) => s.clone(),
                    None => match self.open_session(client, &sessions) {
                        Ok((s, h)) => {
                            readers.retain(|h| !h.is_finished());
                            readers.push(h);
                            map.insert(client, s.clone());
                            s
                        }
                        Err(e) => {
                            tracing::warn!("relay: no session for {client}: {e}");
                            continue;
                        }
                    },
                }
            };
            session.last_seen_ns.store(self.now_ns(), Ordering::Relaxed);
            let params = self.shared.live.for_dir(Dir::C2s);
            self.c2s.admit(
                arrival,
                (session.sock.clone(), buf[..n].to_vec()),
                n,
                params,
                true,
                false,
            );
        }
        for h in readers {
            let _ = h.join();
        }
    }

    fn now_ns(&self) -> u64 {
        self.shared.started.elapsed().as_nanos() as u64
    }

    /// A socket towards the target for `client`, and its reader thread.
    fn open_session(
        &self,
        client: SocketAddr,
        sessions: &Arc<Mutex<HashMap<SocketAddr, Arc<Session>>>>,
    ) -> std::io::Result<(Arc<Session>, JoinHandle<()>)> {
        let any: SocketAddr = match self.target {
            SocketAddr::V4(_) => (Ipv4Addr::UNSPECIFIED, 0).into(),
            SocketAddr::V6(_) => (Ipv6Addr::UNSPECIFIED, 0).into(),
        };
        let sock = UdpSocket::bind(any)?;
        sock.connect(self.target)?;
        enlarge_receive_buffer(&sock);
        sock.set_read_timeout(Some(POLL))?;
        let session = Arc::new(Session {
            sock: Arc::new(sock),
            last_seen_ns: AtomicU64::new(self.now_ns()),
        });
        let s = session.clone();
        let shared = self.shared.clone();
        let lane = self.s2c.clone();
        let map = sessions.clone();
        let idle_ns = self.idle.as_nanos() as u64;
        let counters = &self.shared.stats;
        counters.sessions_opened.fetch_add(1, Ordering::Relaxed);
        counters.sessions_active.fetch_add(1, Ordering::Relaxed);
        let h = std::thread::Builder::new()
            .name("relay-udp-session".into())
            .spawn(move || {
                shared.enter_data_thread();
                let mut buf = vec![0u8; MAX_DATAGRAM];
                while !shared.stop.load(Ordering::Relaxed) {
                    match s.sock.recv(&mut buf) {
                        Ok(n) => {
                            let arrival = Instant::now();
                            let now_ns = shared.started.elapsed().as_nanos() as u64;
                            s.last_seen_ns.store(now_ns, Ordering::Relaxed);
                            let params = shared.live.for_dir(Dir::S2c);
                            lane.admit(
                                arrival,
                                (client, buf[..n].to_vec()),
                                n,
                                params,
                                true,
                                false,
                            );
                        }
                        Err(e) if is_timeout(&e) => {
                            let now_ns = shared.started.elapsed().as_nanos() as u64;
                            let last = s.last_seen_ns.load(Ordering::Relaxed);
                            if now_ns.saturating_sub(last) > idle_ns {
                                map.lock()
                                    .unwrap_or_else(|e| e.into_inner())
                                    .remove(&client);
                                break;
                            }
                        }
                        // ECONNREFUSED while the target is not up yet: keep the session.
                        Err(_) => std::thread::sleep(Duration::from_millis(1)),
                    }
                }
                shared.stats.sessions_active.fetch_sub(1, Ordering::Relaxed);
            })
            .inspect_err(|_| {
                counters.sessions_active.fetch_sub(1, Ordering::Relaxed);
            })?;
        Ok((session, h))
    }
}
