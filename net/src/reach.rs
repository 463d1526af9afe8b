//! Whether a peer can be reached, and saying so while we wait.
//!
//! A Zenoh peer whose `--connect` endpoint refuses the connection keeps
//! retrying in the background and says nothing a person can act on; these
//! helpers tell a refused TCP endpoint (nothing listens there: say so at
//! once) from a slow one, and print a progress line while something slow
//! (a wait for the server, the round-trip probes) runs.

use std::future::Future;
use std::time::{Duration, Instant};
use zenoh::Session;

/// How long one TCP connect attempt of [`refused_tcp_endpoints`] may take.
const TCP_CHECK_TIMEOUT: Duration = Duration::from_millis(500);

/// Zenoh links this session has up: peers and routers it is connected to.
pub async fn links_up(session: &Session) -> usize {
    let peers = session.info().peers_zid().await.count();
    let routers = session.info().routers_zid().await.count();
    peers + routers
}

/// The `HOST:PORT` of a `tcp/HOST:PORT[#...][?...]` endpoint, if TCP.
pub fn tcp_address(endpoint: &str) -> Option<&str> {
    let rest = endpoint.strip_prefix("tcp/")?;
    let end = rest.find(['#', '?']).unwrap_or(rest.len());
    Some(&rest[..end])
}

/// When every endpoint is TCP and each refuses a connection (nothing
/// listens there), one line naming them; None if any endpoint is not TCP,
/// accepts, or does not answer in time (a slow network is no verdict).
pub async fn refused_tcp_endpoints(endpoints: &[String]) -> Option<String> {
    if endpoints.is_empty() {
        return None;
    }
    let mut refused = Vec::new();
    for e in endpoints {
        let addr = tcp_address(e)?;
        let attempt =
            tokio::time::timeout(TCP_CHECK_TIMEOUT, tokio::net::TcpStream::connect(addr)).await;
        match attempt {
            Ok(Err(err)) if err.kind() == std::io::ErrorKind::ConnectionRefused => {
                refused.push(format!("{e} (connection refused)"))
            }
            _ => return None,
        }
    }
    Some(format!("nothing listens at {}", refused.join(", ")))
}

/// Runs `fut`; every `every` while it is pending, logs `what` with the
/// time so far (at info), so a long wait is never silent.
pub async fn with_progress<F: Future>(what: &str, every: Duration, fut: F) -> F::Output {
    let start = Instant::now();
    tokio::pin!(fut);
    let mut tick = tokio::time::interval_at(tokio::time::Instant::now() + every, every);
    loop {
        tokio::select! {
            out = &mut fut => return out,
            _ = tick.tick() => {
                tracing::info!("{what}: {:.0} s so far", start.elapsed().as_secs_f64());
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_address_of_a_tcp_endpoint() {
        assert_eq!(tcp_address("tcp/127.0.0.1:7447"), Some("127.0.0.1:7447"));
        assert_eq!(tcp_address("tcp/[::1]:7447#iface=lo"), Some("[::1]:7447"));
        assert_eq!(tcp_address("udp/127.0.0.1:7447"), None);
        assert_eq!(tcp_address("quic/127.0.0.1:7447"), None);
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn a_closed_port_is_refused_and_an_open_one_is_not() {
        let open = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
        let open_ep = format!("tcp/{}", open.local_addr().unwrap());
        // A port that was free a moment ago: nothing listens there.
        let closed = {
            let l = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
            format!("tcp/{}", l.local_addr().unwrap())
        };
        let why = refused_tcp_endpoints(std::slice::from_ref(&closed)).await;
        assert!(
            why.as_deref().is_some_and(|w| w.contains(&closed)),
            "{why:?}"
        );
        assert_eq!(
            refused_tcp_endpoints(std::slice::from_ref(&open_ep)).await,
            None
        );
        // One that listens among them: no verdict.
        assert_eq!(
            refused_tcp_endpoints(&[closed.clone(), open_ep]).await,
            None
        );
        // Not TCP: no verdict.
        assert_eq!(
            refused_tcp_endpoints(&["udp/127.0.0.1:9".to_string()]).await,
            None
        );
        assert_eq!(refused_tcp_endpoints(&[]).await, None);
    }

    #[tokio::test(flavor = "multi_thread")]
    async fn progress_returns_the_output() {
        let v = with_progress("waiting", Duration::from_millis(5), async {
            tokio::time::sleep(Duration::from_millis(20)).await;
            7
        })
        .await;
        assert_eq!(v, 7);
    }
}
