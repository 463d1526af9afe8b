//! The client's side of the handshake: the request from the config, the
//! round-trip probes before it, and the delay the accepted pair tolerates.

use anyhow::Context;
use std::time::Duration;
use teleop_common::config::Config;
use teleop_common::protocol::{
    HandshakeAccept, HandshakeReply, HandshakeRequest, Keys, MasterImpedance, PROTOCOL_VERSION,
};
use teleop_common::stability::check_stability;
use teleop_net::query::{measure_rtt, request, RttMeasurement};
use teleop_net::MonotonicClock;
use tracing::info;

/// Key of this client's probe queryable; the server's `handshake_task::client_probe_key`
/// builds the same.
pub fn client_probe_key(keys: &Keys, client_id: &str) -> String {
    format!("{}/probe/client/{client_id}", keys.prefix())
}

/// The handshake request for this config.
pub fn request_from_config(
    cfg: &Config,
    client_id: &str,
    measured_rtt_p99_s: Option<f64>,
) -> HandshakeRequest {
    HandshakeRequest {
        protocol_version: PROTOCOL_VERSION,
        client_id: client_id.to_string(),
        master: MasterImpedance {
            inertia_kg_m2: cfg.master.desired.inertia,
            damping_n_m_s_per_rad: cfg.master.desired.damping,
            stiffness_n_m_per_rad: cfg.master.desired.stiffness,
            lever_arm_m: cfg.master.lever_arm,
        },
        position_scale_m_per_rad: cfg.scaling.position,
        force_scale: cfg.scaling.force,
        force_filter: cfg.filters.force,
        link_rate_hz: cfg.link.rate_hz,
        master_rate_hz: cfg.master.rate_hz,
        declared_delay_bound_s: cfg.link.delay_bound_s,
        measured_rtt_p99_s,
        allow_unstable: false,
    }
}

/// Probe the round trip to the server (after a short warm-up), then send
/// the handshake; the reply and the probes' figures. Used for the first
/// session and for every new handshake the operator asks for.
pub async fn handshake(
    session: &zenoh::Session,
    keys: &Keys,
    cfg: &Config,
    client_id: &str,
    probes: usize,
    clock: MonotonicClock,
) -> anyhow::Result<(HandshakeReply, RttMeasurement)> {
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
    let rtt = measure_rtt(
        session,
        &keys.probe,
        clock,
        probes,
        Duration::from_millis(2),
        Duration::from_secs(2),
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
    let req = request_from_config(cfg, client_id, rtt.p99_s);
    let reply: HandshakeReply = request(session, &keys.session, &req, Duration::from_secs(20))
        .await
        .context("handshake")?;
    Ok((reply, rtt))
}

/// Largest round trip the accepted pair tolerates [s]: the client's master
/// side with the Accept's slave impedance and position filter, checked as the
/// server did (DESIGN §5). `None` if it fails even at T = 0 or cannot be checked.
pub fn tolerated_delay_s(cfg: &Config, a: &HandshakeAccept) -> Option<f64> {
    let mut c = cfg.clone();
    c.slave.desired.mass = a.slave.mass_kg;
    c.slave.desired.damping = a.slave.damping_n_s_per_m;
    c.slave.desired.stiffness = a.slave.stiffness_n_per_m;
    c.filters.position = a.position_filter;
    check_stability(&c.two_port(), a.certified_delay_s)
        .ok()?
        .max_delay_s
}

/// Why no handshake happened: nobody answered on the session key.
pub fn no_server(keys: &Keys, waited: Duration) -> String {
    format!(
        "no server answered on {} within {:.1} s: is teleop-server running for rig {:?}, \
         and does --connect reach it (with a secured Zenoh config: does the CA accept the \
         server's certificate, and the server this user and password)?",
        keys.session,
        waited.as_secs_f64(),
        keys.rig()
    )
}
