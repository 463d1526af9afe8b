//! The handshake decision, pure: a client's request, the server's config and
//! the measured round trip in, Accept or Refuse out. The async side adds the
//! I/O (busy check against the live session, probes, replying, engaging).
//!
//! Order of the checks: protocol version, the scaling the slave runs (the
//! position scale kp of the client must be the server's, since the slave
//! turns the received angle into its reference with its own kp), then the
//! absolute-stability check (DESIGN §5) of the combined two-port: the
//! client's master impedance, lever arm, force scale and force filter with
//! the server's slave impedance and position filter, at
//! T = max(declared bounds, measured p99 x margin) + the sample-and-hold of
//! both exchange rates and both loops (`Config::certified_delay_s`).

use teleop_common::config::Config;
use teleop_common::protocol::{
    HandshakeAccept, HandshakeRequest, Refusal, SlaveImpedance, MAX_SUGGESTIONS, MAX_TEXT_LEN,
    PROTOCOL_VERSION,
};
use teleop_common::stability::{check_stability, suggest, FailedCondition, StabilityReport};

/// Relative difference of two scales that still counts as equal (they are
/// written in decimal in two config files).
const SCALE_REL_TOL: f64 = 1e-9;

/// The handshake's outcome, before a token is issued.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    Accept(Box<Certificate>),
    Refuse(Refusal),
}

/// What an accepted handshake certified.
#[derive(Debug, Clone, PartialEq)]
pub struct Certificate {
    /// The server's config with the client's master side filled in: what the
    /// two sites run together.
    pub combined: Config,
    /// Round trip T the check passed (or was overridden) at [s].
    pub certified_delay_s: f64,
    pub report: StabilityReport,
    /// Measured round-trip p99 that entered T [s].
    pub measured_rtt_p99_s: Option<f64>,
    /// The gains fail the check and were accepted only because the server
    /// runs with --allow-unstable.
    pub unstable_override: bool,
}

impl Certificate {
    /// The Accept message for `token`.
    pub fn accept(&self, token: u64) -> HandshakeAccept {
        let c = &self.combined;
        HandshakeAccept {
            session_token: token,
            slave: SlaveImpedance {
                mass_kg: c.slave.desired.mass,
                damping_n_s_per_m: c.slave.desired.damping,
                stiffness_n_per_m: c.slave.desired.stiffness,
            },
            position_filter: c.filters.position,
            slave_rate_hz: c.slave.rate_hz,
            link_rate_hz: c.link.rate_hz,
            certified_delay_s: self.certified_delay_s,
            eta_min: self.report.eta_min,
            measured_rtt_p99_s: self.measured_rtt_p99_s,
        }
    }
}

/// Refusal for the version, checked before anything else.
pub fn check_version(client_version: u16) -> Result<(), Refusal> {
    if client_version == PROTOCOL_VERSION {
        Ok(())
    } else {
        Err(Refusal::VersionMismatch {
            server: PROTOCOL_VERSION,
            client: client_version,
        })
    }
}

/// The position scale the client multiplies its angle with must be the one
/// the slave uses; the refusal names the config key.
pub fn check_scaling(server: &Config, req: &HandshakeRequest) -> Result<(), Refusal> {
    let ours = server.scaling.position;
    let theirs = req.position_scale_m_per_rad;
    if ((theirs - ours) / ours).abs() > SCALE_REL_TOL {
        return Err(Refusal::BadRequest(format!(
            "scaling.position differs: the client uses kp = {theirs:e} m/rad, the server {ours:e} m/rad; \
             load the same config (or preset) on both sides"
        )));
    }
    Ok(())
}

/// The server's config with the client's side of the two-port and its
/// rates: the stability model and the certificate of the pair.
pub fn combine(server: &Config, req: &HandshakeRequest) -> Config {
    let mut c = server.clone();
    c.master.desired.inertia = req.master.inertia_kg_m2;
    c.master.desired.damping = req.master.damping_n_m_s_per_rad;
    c.master.desired.stiffness = req.master.stiffness_n_m_per_rad;
    c.master.lever_arm = req.master.lever_arm_m;
    c.master.rate_hz = req.master_rate_hz;
    c.scaling.force = req.force_scale;
    c.filters.force = req.force_filter;
    // The slower exchange bounds the sample-and-hold in both directions
    // (conservative when the two rates differ), the larger declared bound wins.
    c.link.rate_hz = server.link.rate_hz.min(req.link_rate_hz);
    c.link.delay_bound_s = server.link.delay_bound_s.max(req.declared_delay_bound_s);
    c
}

/// Version, scaling and stability. `measured_rtt_p99_s` is the larger of the
/// client's and the server's probe p99.
pub fn evaluate(
    server: &Config,
    req: &HandshakeRequest,
    measured_rtt_p99_s: Option<f64>,
    allow_unstable: bool,
) -> Decision {
    if let Err(r) = check_version(req.protocol_version) {
        return Decision::Refuse(r);
    }
    if let Err(r) = check_scaling(server, req) {
        return Decision::Refuse(r);
    }
    let combined = combine(server, req);
    let t = combined.certified_delay_s(measured_rtt_p99_s);
    let tp = combined.two_port();
    let report = match check_stability(&tp, t) {
        Ok(r) => r,
        Err(e) => {
            return Decision::Refuse(Refusal::BadRequest(clip(&format!(
                "the combined two-port cannot be checked: {e}"
            ))))
        }
    };
    if !report.absolutely_stable && !allow_unstable {
        let suggestions = suggest(&tp, t)
            .map(|list| {
                list.iter()
                    .take(MAX_SUGGESTIONS)
                    .map(|s| {
                        let to = s.required.map_or_else(
                            || "no value in the searched range passes".to_string(),
                            |v| format!("{v:.4e}"),
                        );
                        let mut line =
                            format!("{}: {:.4e} -> {to} ({})", s.parameter, s.current, s.note);
                        for also in &s.requires_also {
                            line.push_str(&format!(", with {} = {}", also.key, also.value));
                        }
                        clip(&line)
                    })
                    .collect()
            })
            .unwrap_or_default();
        return Decision::Refuse(Refusal::Unstable {
            eta_min: report.eta_min,
            omega_at_min_rad_s: report.omega_at_min_rad_s,
            max_delay_s: report.max_delay_s,
            certified_delay_s: t,
            failed_condition: describe(report.failed_condition),
            suggestions,
        });
    }
    Decision::Accept(Box::new(Certificate {
        unstable_override: !report.absolutely_stable,
        combined,
        certified_delay_s: t,
        report,
        measured_rtt_p99_s,
    }))
}

/// The failed Llewellyn condition in words.
pub fn describe(c: Option<FailedCondition>) -> String {
    match c {
        None => "none".into(),
        Some(FailedCondition::EtaBelowOne) => "eta(w) >= 1 for all w > 0 does not hold".into(),
        Some(FailedCondition::H11Poles) => {
            "h11 must have no right-half-plane poles (master stiffness < 0)".into()
        }
        Some(FailedCondition::H22Poles) => {
            "h22 must have no right-half-plane poles (slave damping or stiffness < 0)".into()
        }
        Some(FailedCondition::ReH11Negative) => "Re h11 >= 0 does not hold".into(),
        Some(FailedCondition::ReH22Negative) => "Re h22 >= 0 does not hold".into(),
    }
}

/// Cut a text to the protocol's limit, on a character boundary.
fn clip(s: &str) -> String {
    if s.len() <= MAX_TEXT_LEN {
        return s.to_string();
    }
    let mut end = MAX_TEXT_LEN - 3;
    while !s.is_char_boundary(end) {
        end -= 1;
    }
    format!("{}...", &s[..end])
}

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_common::protocol::{encode_to_vec, Validate};

    /// The request a client built from `cfg` sends (the client builds its own).
    fn request_from_config(
        cfg: &Config,
        client_id: &str,
        measured: Option<f64>,
    ) -> HandshakeRequest {
        HandshakeRequest {
            protocol_version: PROTOCOL_VERSION,
            client_id: client_id.to_string(),
            master: teleop_common::protocol::MasterImpedance {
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
            measured_rtt_p99_s: measured,
            allow_unstable: false,
        }
    }

    #[test]
    fn loopback_is_accepted_with_the_hold_delays_added() {
        let cfg = Config::preset("loopback").unwrap();
        let req = request_from_config(&cfg, "op", Some(300e-6));
        let Decision::Accept(c) = evaluate(&cfg, &req, Some(300e-6), false) else {
            panic!("refused")
        };
        // 8 ms declared (> 1.5 x 0.3 ms) + 2/1 kHz + 2/10 kHz = 10.2 ms.
        assert!(
            (c.certified_delay_s - 0.0102).abs() < 1e-12,
            "{}",
            c.certified_delay_s
        );
        assert!(c.report.absolutely_stable && !c.unstable_override);
        assert!(c.report.eta_min >= 1.0 - 1e-9);
        let a = c.accept(7);
        assert!(a.validate().is_ok());
        assert_eq!(a.slave.stiffness_n_per_m, cfg.slave.desired.stiffness);
    }

    #[test]
    fn a_measured_round_trip_above_the_bound_raises_t() {
        let cfg = Config::preset("loopback").unwrap();
        let req = request_from_config(&cfg, "op", None);
        // 7 ms x 1.5 = 10.5 ms > the 8 ms bound; + 2.2 ms = 12.7 ms: beyond
        // the 12.3 ms these gains tolerate.
        match evaluate(&cfg, &req, Some(7e-3), false) {
            Decision::Refuse(Refusal::Unstable {
                certified_delay_s,
                max_delay_s,
                ..
            }) => {
                assert!((certified_delay_s - 0.0127).abs() < 1e-12);
                assert!(max_delay_s.unwrap() < certified_delay_s);
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn paper_gains_are_refused_with_the_reason_and_suggestions() {
        let cfg = Config::preset("paper").unwrap();
        let req = request_from_config(&cfg, "op", Some(200e-6));
        let Decision::Refuse(r) = evaluate(&cfg, &req, Some(200e-6), false) else {
            panic!("accepted")
        };
        let Refusal::Unstable {
            eta_min,
            max_delay_s,
            suggestions,
            ..
        } = &r
        else {
            panic!("{r:?}")
        };
        assert!(*eta_min < 1.0);
        assert!(max_delay_s.unwrap() < 1e-4, "{max_delay_s:?}");
        assert!(!suggestions.is_empty());
        // It fits the wire and reads well.
        assert!(encode_to_vec(&teleop_common::protocol::HandshakeReply::Refuse(r.clone())).is_ok());
        let text = r.to_string();
        assert!(
            text.contains("not absolutely stable") && text.contains("eta_min"),
            "{text}"
        );
        // --allow-unstable accepts, flagged.
        let Decision::Accept(c) = evaluate(&cfg, &req, Some(200e-6), true) else {
            panic!("refused with override")
        };
        assert!(c.unstable_override);
    }

    #[test]
    fn a_different_position_scale_is_refused_naming_the_key() {
        let cfg = Config::preset("loopback").unwrap();
        let mut req = request_from_config(&cfg, "op", None);
        req.position_scale_m_per_rad *= 2.0;
        match evaluate(&cfg, &req, None, false) {
            Decision::Refuse(Refusal::BadRequest(why)) => {
                assert!(why.contains("scaling.position"), "{why}")
            }
            other => panic!("{other:?}"),
        }
    }

    #[test]
    fn another_protocol_version_is_refused() {
        let cfg = Config::preset("loopback").unwrap();
        let mut req = request_from_config(&cfg, "op", None);
        req.protocol_version = PROTOCOL_VERSION + 1;
        assert_eq!(
            evaluate(&cfg, &req, None, false),
            Decision::Refuse(Refusal::VersionMismatch {
                server: PROTOCOL_VERSION,
                client: PROTOCOL_VERSION + 1
            })
        );
    }

    #[test]
    fn the_clients_master_side_enters_the_check() {
        // The server runs loopback; a client with the paper's master damping
        // (and kf = 400) makes the pair unstable.
        let cfg = Config::preset("loopback").unwrap();
        let paper = Config::preset("paper").unwrap();
        let mut req = request_from_config(&cfg, "op", None);
        req.master.damping_n_m_s_per_rad = paper.master.desired.damping;
        req.force_scale = paper.scaling.force;
        assert!(matches!(
            evaluate(&cfg, &req, None, false),
            Decision::Refuse(Refusal::Unstable { .. })
        ));
    }
}
