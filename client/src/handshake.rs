//! The client's side of the handshake: the round-trip probes and the request
//! (from the config, through the handshake model in
//! `teleop_common::protocol::handshake`, which also gives the delay the
//! accepted pair tolerates).

use anyhow::Context;
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::protocol::auth::{Authenticator, SessionKey};
use teleop_common::protocol::handshake::prove_session;
use teleop_common::protocol::{HandshakeAccept, HandshakeReply, Keys, Refusal};
use teleop_net::pubsub::declare_alive_token;
use teleop_net::query::{
    measure_rtt, request_all_retrying, serve_probes, wait_for_queryable, RttMeasurement,
};
use teleop_net::reach::{links_up, refused_tcp_endpoints, with_progress};
use teleop_net::session_keys::fresh_key_secret;
use teleop_net::MonotonicClock;
use tracing::info;

/// How long the client waits for a server without `--wait-server` [s].
pub const DEFAULT_WAIT_SERVER_S: f64 = 10.0;

/// How often a long wait says what it waits for.
const PROGRESS_EVERY: Duration = Duration::from_secs(2);

/// How long one handshake query waits for its reply on a fast link; a
/// slow one adds [`attempt_timeout`]'s share for the server's probes.
pub const HANDSHAKE_ATTEMPT_TIMEOUT: Duration = Duration::from_secs(8);

/// The server's probes per handshake that wait their round trip in turn:
/// 3 warm-up and the first 20 (server `--probes`).
const SERVER_SEQUENTIAL_PROBES: f64 = 23.0;

/// How long one handshake query waits: [`HANDSHAKE_ATTEMPT_TIMEOUT`] plus
/// the server's sequential probes at the round trip the client measured.
/// At 0.4 s of round trip the probes alone take 9.2 s, so a fixed 8 s
/// timed every handshake out (seen with `delay-effects`' 400 ms case).
pub fn attempt_timeout(measured_rtt_p99_s: Option<f64>) -> Duration {
    let rtt = measured_rtt_p99_s
        .filter(|r| r.is_finite() && *r > 0.0)
        .unwrap_or(0.0);
    // Bounded: the request's own validation caps a round trip at 60 s.
    HANDSHAKE_ATTEMPT_TIMEOUT
        + Duration::from_secs_f64((SERVER_SEQUENTIAL_PROBES * rtt).min(1500.0))
}
/// Handshake queries sent before the client gives up.
pub const HANDSHAKE_ATTEMPTS: usize = 3;

/// What the server must see of the client before it accepts: the
/// liveliness token (how a crashed client is noticed) and the probe
/// queryable (the server measures the round trip to it).
pub struct Presence {
    token: Option<zenoh::liveliness::LivelinessToken>,
    probes: tokio::task::JoinHandle<()>,
}

impl Presence {
    pub async fn declare(
        session: &zenoh::Session,
        alive_key: &str,
        probe_key: &str,
    ) -> anyhow::Result<Self> {
        Ok(Self {
            token: Some(declare_alive_token(session, alive_key).await?),
            probes: serve_probes(session, probe_key).await?,
        })
    }

    /// The session is over: the token goes at once (the server holds on
    /// its loss within milliseconds), and so does the probe queryable.
    pub fn end(&mut self) {
        self.token = None;
        self.probes.abort();
    }
}

/// What a new handshake proves: the session in force (its token and key)
/// and a counter above every one used before in it (DESIGN §8.4).
#[derive(Debug, Clone)]
pub struct Proof {
    pub token: u64,
    pub counter: u64,
    pub auth: Authenticator,
}

/// How a handshake ended.
#[derive(Debug)]
pub enum Outcome {
    /// One server accepted; `key` is the session's, agreed from the two
    /// key shares (eq. 8.6).
    Accepted {
        accept: Box<HandshakeAccept>,
        key: SessionKey,
    },
    /// One server refused.
    Refused(Refusal),
    /// More than one party answered on the session key, or the one Accept
    /// gives no key: the client trusts none of them. The text says why.
    Ambiguous(String),
}

/// Probe the round trip to the server (after a short warm-up), then send
/// the handshake (with `proof` while a session is in force); the one answer
/// and the probes' figures. Used for the first session and for every new
/// handshake the operator asks for.
pub async fn handshake(
    session: &zenoh::Session,
    keys: &Keys,
    cfg: &Config,
    client_id: &str,
    probes: usize,
    clock: MonotonicClock,
    proof: Option<Proof>,
) -> anyhow::Result<(Outcome, RttMeasurement)> {
    // Warm-up: the first queries on a fresh route are slower (ms) than the
    // link is; they would inflate the p99 that enters the certificate.
    measure_rtt(
        session,
        &keys.probe,
        clock,
        3,
        Duration::from_millis(1),
        Duration::from_secs(2),
    )
    .await
    .context("probing the server")?;
    let rtt = with_progress(
        &format!("measuring the round trip to the server (up to {probes} probes, one at a time)"),
        PROGRESS_EVERY,
        measure_rtt(
            session,
            &keys.probe,
            clock,
            probes,
            Duration::from_millis(2),
            Duration::from_secs(2),
        ),
    )
    .await
    .context("measuring the round trip to the server")?;
    info!(
        "round trip to the server: {} of {} probes, p50 {:.1} us, p99 {:.1} us",
        rtt.answered,
        rtt.sent,
        rtt.p50_s.unwrap_or(f64::NAN) * 1e6,
        rtt.p99_s.unwrap_or(f64::NAN) * 1e6
    );
    // This request's half of the key agreement (eq. 8.6); its retries
    // send the same request, so the server can answer a repeat with the
    // Accept it made (whose first copy was lost).
    let secret = fresh_key_secret()?;
    let mut req = cfg
        .master_side()
        .request(client_id, rtt.p99_s)
        .with_key_share(secret.share());
    if let Some(p) = proof {
        req = prove_session(req, p.token, p.counter, &p.auth)
            .context("cannot prove the current session")?;
    }
    // The server probes back (23 round trips in turn, up to ~1 s more,
    // plus 2 s for each lost probe) and checks the pair before it
    // answers: `attempt_timeout` covers that with margin, and three
    // attempts keep a lost query or reply on UDP from ending the session
    // before it starts.
    let timeout = attempt_timeout(rtt.p99_s);
    let mut answers = with_progress(
        &format!(
            "handshake sent; the server probes the round trip back and checks the pair's \
             stability (up to {:.0} s per attempt)",
            timeout.as_secs_f64()
        ),
        PROGRESS_EVERY,
        request_all_retrying::<_, HandshakeReply>(
            session,
            &keys.session,
            &req,
            timeout,
            HANDSHAKE_ATTEMPTS,
        ),
    )
    .await
    .context("handshake")?;
    if answers.len() > 1 {
        return Ok((Outcome::Ambiguous(ambiguous(keys, &answers)), rtt));
    }
    let outcome = match answers.remove(0).context("handshake")? {
        HandshakeReply::Refuse(r) => Outcome::Refused(r),
        HandshakeReply::Accept(accept) => {
            match secret.session_key(
                &accept.key_share,
                &req.key_share,
                &accept.key_share,
                accept.session_token,
            ) {
                Ok(key) => Outcome::Accepted {
                    accept: Box::new(accept),
                    key,
                },
                Err(e) => Outcome::Ambiguous(format!(
                    "refused: the Accept from server {} gives no session key: {e}",
                    accept.server_id
                )),
            }
        }
    };
    Ok((outcome, rtt))
}

/// Why more than one answer is refused, naming each answer.
fn ambiguous(keys: &Keys, answers: &[anyhow::Result<HandshakeReply>]) -> String {
    let named: Vec<String> = answers
        .iter()
        .map(|a| match a {
            Ok(HandshakeReply::Accept(acc)) => format!("an Accept from server {}", acc.server_id),
            Ok(HandshakeReply::Refuse(r)) => format!("a refusal ({r})"),
            Err(e) => format!("an unusable answer ({e:#})"),
        })
        .collect();
    format!(
        "refused: {} parties answered the handshake on {} ({}): a rig has one server, \
         so another server or a rogue queryable is on this rig's key; trusting none of them",
        answers.len(),
        keys.session,
        named.join("; ")
    )
}

/// Waits for the server's session queryable, saying every 2 s what it
/// waits for. Gives up at once when nothing listens at any of the
/// `--connect` endpoints (connection refused: no server will answer)
/// unless `wait_when_refused` (an explicit `--wait-server`), else after
/// `wait`. None: the server is there; Some: why not, in words.
pub async fn find_server(
    session: &zenoh::Session,
    keys: &Keys,
    connect: &[String],
    wait: Duration,
    wait_when_refused: bool,
) -> anyhow::Result<Option<String>> {
    let start = std::time::Instant::now();
    let mut next_note = PROGRESS_EVERY;
    // The first look is short: a refused endpoint is known at once.
    let mut slice = Duration::from_millis(300);
    loop {
        let left = wait.saturating_sub(start.elapsed());
        if wait_for_queryable(session, &keys.session, slice.min(left)).await? {
            return Ok(None);
        }
        let links = links_up(session).await;
        let refused = match links {
            0 => refused_tcp_endpoints(connect).await,
            _ => None,
        };
        if let (Some(r), false) = (&refused, wait_when_refused) {
            return Ok(Some(format!(
                "{r}. Is teleop-server running, listening there (its --listen)? \
                 Start it first, or give --wait-server S to wait for one"
            )));
        }
        let elapsed = start.elapsed();
        if elapsed >= wait {
            return Ok(Some(no_server(keys, wait, links, refused.as_deref())));
        }
        if elapsed >= next_note {
            info!(
                "waiting for the server of rig {:?} ({}): {:.0} of {:.0} s",
                keys.rig(),
                waiting_for(links, refused.as_deref()),
                elapsed.as_secs_f64(),
                wait.as_secs_f64()
            );
            next_note += PROGRESS_EVERY;
        }
        slice = Duration::from_secs(1);
    }
}

/// What the client is waiting for, in words.
fn waiting_for(links: usize, refused: Option<&str>) -> String {
    match (links, refused) {
        (0, Some(r)) => format!("no Zenoh link up: {r}"),
        (0, None) => "no Zenoh link up yet".to_string(),
        (n, _) => format!(
            "linked to {n} Zenoh node{}, none serves this rig's session key",
            if n == 1 { "" } else { "s" }
        ),
    }
}

/// Why no handshake happened: nobody answered on the session key.
pub fn no_server(keys: &Keys, waited: Duration, links: usize, refused: Option<&str>) -> String {
    format!(
        "no server answered on {} within {:.1} s ({}): is teleop-server running for rig {:?}, \
         and does --connect reach it (with a secured Zenoh config: does the CA accept the \
         server's certificate, and the server this user and password)?",
        keys.session,
        waited.as_secs_f64(),
        waiting_for(links, refused),
        keys.rig()
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_slow_link_gives_the_servers_probes_their_time() {
        assert_eq!(attempt_timeout(None), HANDSHAKE_ATTEMPT_TIMEOUT);
        assert_eq!(attempt_timeout(Some(f64::NAN)), HANDSHAKE_ATTEMPT_TIMEOUT);
        // 0.4 s of round trip: 23 probes take 9.2 s, more than the base.
        let t = attempt_timeout(Some(0.4));
        assert!((t.as_secs_f64() - (8.0 + 9.2)).abs() < 1e-9, "{t:?}");
    }
}
