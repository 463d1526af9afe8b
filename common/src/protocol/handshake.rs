//! The one model of the handshake (DESIGN §9), pure (no I/O, no clock): what the client
//! asks for, the two-port the pair forms, the round trip T it is certified
//! for, and the decision. The server, the client (its tolerated delay), the
//! offline runner and the tests all call it; the sites only add the I/O
//! (busy check, liveliness, probes, replying, engaging).
//!
//! - [`MasterSide`]: what the client runs (its config, or its request).
//! - [`SlaveSide`]: what the server runs (its config).
//! - [`Pair`]: the two together: the combined two-port (DESIGN §5) and the
//!   certified round trip [`Pair::certified_delay_s`], the one formula.
//! - [`loop_delay_s`]: the delay a network round trip makes in the loops,
//!   the one quantity compared with T, by the certificate and by the
//!   supervisor in session.
//! - [`evaluate`]: version, scaling, then the absolute-stability check of
//!   the pair at every delay up to T: [`Decision::Accept`] with a
//!   [`Certificate`], or [`Decision::Refuse`] with the reason and the
//!   suggested gain changes.
//! - [`tolerated_delay_s`]: the client's side of the certificate, from its
//!   own master side and the Accept.

use super::auth::{Authenticator, KeyShare};
use super::codec::{encode_to_vec, CodecError};
use super::messages::{
    ConfigDifference, Guarantee, HandshakeAccept, HandshakeRequest, MasterImpedance, MasterPlant,
    PassivityMode, Refusal, SessionProof, SlaveImpedance, MAX_SUGGESTIONS, MAX_TEXT_LEN,
    PROTOCOL_VERSION,
};
use crate::control::filter::FilterSpec;
use crate::control::master::MasterParams;
use crate::control::smcpe::SlaveParams;
use crate::site::master::MasterSiteParams;
use crate::stability::as_built::{AsBuiltCheck, AsBuiltFailure, AsBuiltTwoPort};
use crate::stability::{
    check_stability, max_delay_s, suggest, FailedCondition, StabilityError, StabilityReport,
    TwoPortParams,
};

/// Relative difference of two scales that still counts as equal (they are
/// written in decimal in two config files).
const SCALE_REL_TOL: f64 = 1e-9;

/// The client's side of the two-port and of the exchange.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterSide {
    /// j̄m, b̄m, k̄m and Lm (DESIGN §2).
    pub impedance: MasterImpedance,
    /// jm, bm, km: the motor the impedance is realised on (DESIGN §12).
    pub plant: MasterPlant,
    /// Cutoff of the theta' / theta'' estimator [Hz].
    pub velocity_cutoff_hz: f64,
    /// kp the client multiplies its angle with [m/rad] (DESIGN §1).
    pub position_scale_m_per_rad: f64,
    /// kf [-] (DESIGN §1).
    pub force_scale: f64,
    /// Ff, on the received force at the master.
    pub force_filter: FilterSpec,
    /// Master loop rate [Hz].
    pub master_rate_hz: f64,
    /// Rate the master sends its state at [Hz].
    pub link_rate_hz: f64,
    /// Round trip T1 + T2 the operator declares [s].
    pub declared_delay_bound_s: f64,
    /// The channel the client runs (`passivity.mode`, DESIGN §13).
    pub passivity_mode: PassivityMode,
}

impl MasterSide {
    /// The master side a request states.
    pub fn from_request(req: &HandshakeRequest) -> MasterSide {
        MasterSide {
            impedance: req.master,
            plant: req.plant,
            velocity_cutoff_hz: req.velocity_cutoff_hz,
            position_scale_m_per_rad: req.position_scale_m_per_rad,
            force_scale: req.force_scale,
            force_filter: req.force_filter,
            master_rate_hz: req.master_rate_hz,
            link_rate_hz: req.link_rate_hz,
            declared_delay_bound_s: req.declared_delay_bound_s,
            passivity_mode: req.passivity_mode,
        }
    }

    /// The master site this side runs, for the as-built two-port (DESIGN
    /// §12). The torque limit is no part of the linear model (clipping is
    /// in `stability::as_built::LEFT_OUT`), so it is left unbounded here.
    pub fn site_params(&self) -> MasterSiteParams {
        MasterSiteParams {
            controller: MasterParams {
                plant_inertia_kg_m2: self.plant.inertia_kg_m2,
                plant_damping_n_m_s_per_rad: self.plant.damping_n_m_s_per_rad,
                plant_stiffness_n_m_per_rad: self.plant.stiffness_n_m_per_rad,
                desired_inertia_kg_m2: self.impedance.inertia_kg_m2,
                desired_damping_n_m_s_per_rad: self.impedance.damping_n_m_s_per_rad,
                desired_stiffness_n_m_per_rad: self.impedance.stiffness_n_m_per_rad,
                lever_arm_m: self.impedance.lever_arm_m,
                force_scale: self.force_scale,
                force_filter: self.force_filter,
                torque_limit_nm: f64::MAX,
                sample_rate_hz: self.master_rate_hz,
            },
            velocity_cutoff_hz: self.velocity_cutoff_hz,
            // The model is of the linked handle (link gain 1); the safe
            // mode is cut off from the link (DESIGN §10).
            safe_damping_n_m_s_per_rad: 0.0,
            // The linear model is of the loops without the passivity
            // layer, which only ever dissipates (DESIGN §13).
            passivity: None,
        }
    }

    /// The handshake request for this side, with the p99 of the round trip
    /// the client's probes measured.
    pub fn request(&self, client_id: &str, measured_rtt_p99_s: Option<f64>) -> HandshakeRequest {
        HandshakeRequest {
            protocol_version: PROTOCOL_VERSION,
            client_id: client_id.to_string(),
            master: self.impedance,
            plant: self.plant,
            velocity_cutoff_hz: self.velocity_cutoff_hz,
            position_scale_m_per_rad: self.position_scale_m_per_rad,
            force_scale: self.force_scale,
            force_filter: self.force_filter,
            link_rate_hz: self.link_rate_hz,
            master_rate_hz: self.master_rate_hz,
            declared_delay_bound_s: self.declared_delay_bound_s,
            measured_rtt_p99_s,
            allow_unstable: false,
            session_proof: None,
            passivity_mode: self.passivity_mode,
            // The client draws its share for each request (eq. 8.6); a
            // request that keeps this one is refused as unusable.
            key_share: KeyShare::default(),
        }
    }
}

/// `req` with a proof that its sender holds the key of session `token`
/// (DESIGN §8.4): what a client sends to engage again while its session
/// lasts. `counter` must grow from one proof to the next.
pub fn prove_session(
    mut req: HandshakeRequest,
    token: u64,
    counter: u64,
    auth: &Authenticator,
) -> Result<HandshakeRequest, CodecError> {
    req.session_proof = None;
    let bytes = encode_to_vec(&req)?;
    let tag = auth.tag(
        SessionProof::DOMAIN,
        &SessionProof::signed_bytes(counter, &bytes),
    );
    req.session_proof = Some(SessionProof {
        token,
        counter,
        tag,
    });
    Ok(req)
}

/// Whether `req`'s proof checks out under `auth` (the key of the session
/// its proof names); the caller checks the token and the counter.
pub fn proof_checks(req: &HandshakeRequest, auth: &Authenticator) -> bool {
    let Some(proof) = req.session_proof else {
        return false;
    };
    let mut bare = req.clone();
    bare.session_proof = None;
    let Ok(bytes) = encode_to_vec(&bare) else {
        return false;
    };
    auth.verify(
        SessionProof::DOMAIN,
        &SessionProof::signed_bytes(proof.counter, &bytes),
        &proof.tag,
    )
}

/// The server's side of the two-port and of the exchange.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveSide {
    /// m̄s, b̄s, k̄s (DESIGN §4).
    pub impedance: SlaveImpedance,
    /// kp the slave turns the received angle into its reference with [m/rad].
    pub position_scale_m_per_rad: f64,
    /// Fp, on the received reference at the slave.
    pub position_filter: FilterSpec,
    /// Slave loop rate [Hz].
    pub slave_rate_hz: f64,
    /// The SMCPE as the slave runs it (its gains, filters, identified
    /// stage), for the as-built two-port (DESIGN §12).
    pub controller: SlaveParams,
    /// Rate the slave sends its state at [Hz].
    pub link_rate_hz: f64,
    /// Round trip T1 + T2 the server's config declares [s].
    pub declared_delay_bound_s: f64,
    /// Margin on the measured round-trip p99 [-] (>= 1).
    pub rtt_margin: f64,
    /// Configured master watchdog [s]; 0 = derived (see [`watchdog_s`]).
    pub watchdog_s: f64,
    /// Largest delay bound or measured round trip a client may claim [s]
    /// ([`check_delay_claims`]).
    pub max_client_delay_s: f64,
    /// The channel the server runs (`passivity.mode`, DESIGN §13).
    pub passivity_mode: PassivityMode,
}

/// A master side and a slave side together: what the two sites run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pair {
    pub master: MasterSide,
    pub slave: SlaveSide,
}

/// The two-port of a master side with a slave's impedance and position
/// filter (DESIGN §5). kp is the master's: the pair is only checked once
/// the scales agree ([`check_scaling`]).
fn two_port_of(
    m: &MasterSide,
    slave: &SlaveImpedance,
    position_filter: FilterSpec,
) -> TwoPortParams {
    TwoPortParams {
        lever_arm_m: m.impedance.lever_arm_m,
        master_inertia_kg_m2: m.impedance.inertia_kg_m2,
        master_damping_nms_per_rad: m.impedance.damping_n_m_s_per_rad,
        master_stiffness_nm_per_rad: m.impedance.stiffness_n_m_per_rad,
        slave_mass_kg: slave.mass_kg,
        slave_damping_ns_per_m: slave.damping_n_s_per_m,
        slave_stiffness_n_per_m: slave.stiffness_n_per_m,
        position_scale_m_per_rad: m.position_scale_m_per_rad,
        force_scale: m.force_scale,
        force_filter: m.force_filter,
        position_filter,
    }
}

/// The round-trip delay the loops see for a network round trip [s] (DESIGN
/// §9, eq. 9.2): the transit (what the probes and the header echo measure,
/// eq. 8.1, without the peer's hold) plus the exchange's worst-case
/// sample-and-hold. The one quantity compared with T: the certificate
/// counts its bound this way, the supervisor its measurements.
pub fn loop_delay_s(network_round_trip_s: f64, exchange_hold_delay_s: f64) -> f64 {
    network_round_trip_s + exchange_hold_delay_s
}

/// The certified round trip T (DESIGN §9, eq. 9.2): [`loop_delay_s`] of the
/// larger of the declared bound and the measured p99 times the margin. The
/// one formula: handshake, config and offline runner all come here.
pub fn certified_delay_s(
    declared_delay_bound_s: f64,
    rtt_margin: f64,
    measured_rtt_p99_s: Option<f64>,
    exchange_hold_delay_s: f64,
) -> f64 {
    let measured = measured_rtt_p99_s.map_or(0.0, |r| r * rtt_margin);
    loop_delay_s(declared_delay_bound_s.max(measured), exchange_hold_delay_s)
}

/// The sample-and-hold delay the exchange adds to the round trip [s] (DESIGN
/// §9, eq. 9.3): a
/// value sent every link period and read by a loop waits at worst a whole
/// link period in each direction and a whole loop period at each reader.
/// The slower exchange bounds both directions (conservative when the two
/// sides' rates differ).
pub fn exchange_hold_delay_s(link_rate_hz: f64, master_rate_hz: f64, slave_rate_hz: f64) -> f64 {
    2.0 / link_rate_hz + 1.0 / master_rate_hz + 1.0 / slave_rate_hz
}

/// The master watchdog [s]: configured (> 0), or derived as ten link periods
/// plus the certified round trip.
pub fn watchdog_s(configured_s: f64, link_rate_hz: f64, certified_delay_s: f64) -> f64 {
    if configured_s > 0.0 {
        configured_s
    } else {
        10.0 / link_rate_hz + certified_delay_s
    }
}

/// The round trip T a pair is certified for and the check up to T.
#[derive(Debug, Clone, PartialEq)]
pub struct Certification {
    /// T [s] ([`Pair::certified_delay_s`]).
    pub certified_delay_s: f64,
    /// The measured round-trip p99 that entered T [s].
    pub measured_rtt_p99_s: Option<f64>,
    /// The round trip the two-port was checked at [s]: T, or with the
    /// passivity layer only the loops' own hold T_loc (DESIGN eq. 13.12).
    pub checked_delay_s: f64,
    /// Llewellyn's check of the pair's ideal two-port at every delay in
    /// [0, T] (DESIGN §5).
    pub report: StabilityReport,
    /// The same conditions on the loops as built (DESIGN §12).
    pub as_built: AsBuiltCheck,
    /// Largest T that both pass [s]; None if no delay does.
    pub max_delay_s: Option<f64>,
}

impl Certification {
    /// Both checks pass at every delay in [0, T].
    pub fn passes(&self) -> bool {
        self.report.absolutely_stable && self.as_built.passes
    }

    /// Largest tolerated T minus the certified T [s]; `None` if the gains
    /// tolerate no delay at all.
    pub fn margin_s(&self) -> Option<f64> {
        self.max_delay_s.map(|max| max - self.certified_delay_s)
    }
}

/// The smaller of two tolerated delays; None (no delay passes) wins.
fn smaller_tolerance(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    Some(a?.min(b?))
}

impl Pair {
    pub fn new(master: MasterSide, slave: SlaveSide) -> Pair {
        Pair { master, slave }
    }

    /// The combined two-port (DESIGN §5): the master's impedance, lever arm,
    /// scales and force filter with the slave's impedance and position filter.
    pub fn two_port(&self) -> TwoPortParams {
        two_port_of(
            &self.master,
            &self.slave.impedance,
            self.slave.position_filter,
        )
    }

    /// The pair's loops as built (DESIGN §12): the master site the client
    /// runs and the SMCPE the server runs.
    pub fn as_built(&self) -> Result<AsBuiltTwoPort, StabilityError> {
        AsBuiltTwoPort::new(self.master.site_params(), self.slave.controller)
    }

    /// The exchange's rate: the slower of the two sides' [Hz] (DESIGN §9, eq. 9.1).
    pub fn link_rate_hz(&self) -> f64 {
        self.master.link_rate_hz.min(self.slave.link_rate_hz)
    }

    /// The larger of the two declared round-trip bounds [s] (eq. 9.1).
    pub fn declared_delay_bound_s(&self) -> f64 {
        self.master
            .declared_delay_bound_s
            .max(self.slave.declared_delay_bound_s)
    }

    /// [`exchange_hold_delay_s`] of this pair [s].
    pub fn exchange_hold_delay_s(&self) -> f64 {
        exchange_hold_delay_s(
            self.link_rate_hz(),
            self.master.master_rate_hz,
            self.slave.slave_rate_hz,
        )
    }

    /// [`certified_delay_s`] of this pair [s].
    pub fn certified_delay_s(&self, measured_rtt_p99_s: Option<f64>) -> f64 {
        certified_delay_s(
            self.declared_delay_bound_s(),
            self.slave.rtt_margin,
            measured_rtt_p99_s,
            self.exchange_hold_delay_s(),
        )
    }

    /// The master watchdog of a session certified at `certified_delay_s` [s].
    pub fn watchdog_s(&self, certified_delay_s: f64) -> f64 {
        watchdog_s(
            self.slave.watchdog_s,
            self.link_rate_hz(),
            certified_delay_s,
        )
    }

    /// T for `measured_rtt_p99_s` and the check of the two-port at every
    /// delay in [0, T] (DESIGN §5, eq. 5.15).
    pub fn certify(
        &self,
        measured_rtt_p99_s: Option<f64>,
    ) -> Result<Certification, StabilityError> {
        let t = self.certified_delay_s(measured_rtt_p99_s);
        self.certify_at(t, t, measured_rtt_p99_s)
    }

    /// The loops' own sample-and-hold, which the passivity layer does not
    /// cover: T_loc = 1/f_m + 1/f_s [s] (DESIGN eq. 13.12).
    pub fn local_hold_delay_s(&self) -> f64 {
        1.0 / self.master.master_rate_hz + 1.0 / self.slave.slave_rate_hz
    }

    /// [`Pair::certify`] with the time-domain passivity layer on the
    /// channel (DESIGN §13): the two-port is checked at T_loc only (the
    /// layer keeps the channel passive at any network delay), and T stays
    /// (9.2) for the supervisor and the watchdog.
    pub fn certify_passive(
        &self,
        measured_rtt_p99_s: Option<f64>,
    ) -> Result<Certification, StabilityError> {
        let t = self.certified_delay_s(measured_rtt_p99_s);
        self.certify_at(t, self.local_hold_delay_s(), measured_rtt_p99_s)
    }

    /// The certificate of this pair's channel: [`Pair::certify`] with
    /// `passivity.mode = off`, [`Pair::certify_passive`] with the layer.
    /// The sides' modes must agree ([`check_same_passivity`]); the
    /// server's decides.
    pub fn certify_mode(
        &self,
        measured_rtt_p99_s: Option<f64>,
    ) -> Result<Certification, StabilityError> {
        match self.slave.passivity_mode {
            PassivityMode::Off => self.certify(measured_rtt_p99_s),
            PassivityMode::Tdpa => self.certify_passive(measured_rtt_p99_s),
        }
    }

    fn certify_at(
        &self,
        t: f64,
        checked: f64,
        measured_rtt_p99_s: Option<f64>,
    ) -> Result<Certification, StabilityError> {
        let report = check_stability(&self.two_port(), checked)?;
        let (as_built, built_max_s) = self.as_built()?.check_and_max_delay(checked)?;
        let max_delay_s = smaller_tolerance(report.max_delay_s, built_max_s);
        Ok(Certification {
            certified_delay_s: t,
            measured_rtt_p99_s,
            checked_delay_s: checked,
            report,
            as_built,
            max_delay_s,
        })
    }

    /// The stability part of the decision (DESIGN §9, eq. 9.4): Accept if the
    /// pair is absolutely stable at every delay in [0, T] (with the
    /// passivity layer: in [0, T_loc], eq. 13.12) (or `allow_unstable`),
    /// else Refuse with the failed condition, the delay where it fails,
    /// and what to change. The refusal names the delay checked.
    pub fn decide(&self, measured_rtt_p99_s: Option<f64>, allow_unstable: bool) -> Decision {
        let c = match self.certify_mode(measured_rtt_p99_s) {
            Ok(c) => c,
            Err(e) => {
                return Decision::Refuse(Refusal::BadRequest(clip(&format!(
                    "the combined two-port cannot be checked: {e}"
                ))))
            }
        };
        if !c.report.absolutely_stable && !allow_unstable {
            return Decision::Refuse(Refusal::Unstable {
                eta_min: c.report.eta_min,
                omega_at_min_rad_s: c.report.omega_at_min_rad_s,
                max_delay_s: c.max_delay_s,
                certified_delay_s: c.checked_delay_s,
                failed_condition: describe_at(c.report.failed_condition, c.report.delay_at_min_s),
                suggestions: suggestions(&self.two_port(), c.checked_delay_s),
            });
        }
        if let (Some(failed), false) = (c.as_built.failed, allow_unstable) {
            // The ideal two-port passes; the loops as built do not. The
            // designer's suggestions are for the ideal model, so none here:
            // the sentence says what to change.
            let a = &c.as_built;
            let at = match failed {
                AsBuiltFailure::ReH11Negative => a.omega_at_re_h11_min_rad_s,
                AsBuiltFailure::ReH22Negative => a.omega_at_re_h22_min_rad_s,
                _ => a.omega_at_eta_min_rad_s,
            };
            return Decision::Refuse(Refusal::Unstable {
                eta_min: a.eta_min,
                omega_at_min_rad_s: Some(at),
                max_delay_s: c.max_delay_s,
                certified_delay_s: c.checked_delay_s,
                failed_condition: clip(&format!(
                    "{} (at {:.1} Hz; the ideal two-port passes)",
                    failed.describe(),
                    at / std::f64::consts::TAU
                )),
                suggestions: Vec::new(),
            });
        }
        Decision::Accept(Box::new(Certificate {
            pair: *self,
            unstable_override: !c.passes(),
            certification: c,
        }))
    }
}

/// The handshake's outcome, before a token is issued.
#[derive(Debug, Clone, PartialEq)]
pub enum Decision {
    Accept(Box<Certificate>),
    Refuse(Refusal),
}

/// What an accepted handshake certified.
#[derive(Debug, Clone, PartialEq)]
pub struct Certificate {
    /// What the two sites run together.
    pub pair: Pair,
    /// T, the check up to T, and the largest tolerated T.
    pub certification: Certification,
    /// The gains fail the check and were accepted only because the server
    /// runs with --allow-unstable.
    pub unstable_override: bool,
}

impl Certificate {
    /// T [s].
    pub fn certified_delay_s(&self) -> f64 {
        self.certification.certified_delay_s
    }
    /// min over w > 0 and every delay in [0, T] of eta (>= 1 is stable).
    pub fn eta_min(&self) -> f64 {
        self.certification.report.eta_min
    }
    /// Largest round trip the pair tolerates, ideal and as built [s].
    pub fn max_delay_s(&self) -> Option<f64> {
        self.certification.max_delay_s
    }
    /// Largest tolerated T minus T [s].
    pub fn margin_s(&self) -> Option<f64> {
        self.certification.margin_s()
    }
    pub fn report(&self) -> &StabilityReport {
        &self.certification.report
    }
    /// The master watchdog of this session [s].
    pub fn watchdog_s(&self) -> f64 {
        self.pair.watchdog_s(self.certified_delay_s())
    }
    /// What the session's stability rests on (DESIGN §9, §13).
    pub fn guarantee(&self) -> Guarantee {
        Guarantee::of_mode(self.pair.slave.passivity_mode)
    }

    /// The Accept message for session `token`, with the server's key
    /// share `share` (eq. 8.6), from server instance `server_id`.
    pub fn accept(&self, token: u64, share: KeyShare, server_id: &str) -> HandshakeAccept {
        let s = &self.pair.slave;
        HandshakeAccept {
            session_token: token,
            key_share: share,
            server_id: server_id.to_string(),
            slave: s.impedance,
            position_filter: s.position_filter,
            slave_rate_hz: s.slave_rate_hz,
            link_rate_hz: s.link_rate_hz,
            certified_delay_s: self.certified_delay_s(),
            watchdog_s: self.watchdog_s(),
            eta_min: self.eta_min(),
            max_delay_s: self.max_delay_s(),
            measured_rtt_p99_s: self.certification.measured_rtt_p99_s,
            guarantee: self.guarantee(),
            checked_delay_s: self.certification.checked_delay_s,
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

impl MasterSide {
    /// Each value of this side that a site's config sets and both sites
    /// read, by its config key. The declared bound and the link rate are
    /// left out: the pair combines those by design (eq. 9.1: the larger
    /// bound, the slower rate).
    fn config_values(&self) -> [(&'static str, f64); 13] {
        let (i, p) = (&self.impedance, &self.plant);
        [
            ("master.desired.inertia", i.inertia_kg_m2),
            ("master.desired.damping", i.damping_n_m_s_per_rad),
            ("master.desired.stiffness", i.stiffness_n_m_per_rad),
            ("master.lever_arm", i.lever_arm_m),
            ("master.plant.inertia", p.inertia_kg_m2),
            ("master.plant.damping", p.damping_n_m_s_per_rad),
            ("master.plant.stiffness", p.stiffness_n_m_per_rad),
            ("master.velocity_cutoff_hz", self.velocity_cutoff_hz),
            ("master.rate_hz", self.master_rate_hz),
            ("scaling.position", self.position_scale_m_per_rad),
            ("scaling.force", self.force_scale),
            ("filters.force.order", f64::from(self.force_filter.order)),
            // The cutoff of a pass-through filter means nothing.
            (
                "filters.force.cutoff_hz",
                if self.force_filter.order == 0 {
                    0.0
                } else {
                    self.force_filter.cutoff_hz
                },
            ),
        ]
    }
}

/// The keys where the master side a request states differs from the one
/// the server's own config describes (`expected`), each side's value.
pub fn config_differences(expected: &MasterSide, req: &HandshakeRequest) -> Vec<ConfigDifference> {
    let client = MasterSide::from_request(req).config_values();
    expected
        .config_values()
        .iter()
        .zip(client.iter())
        .filter(|((_, server), (_, client))| !same_value(*server, *client))
        .map(|((key, server), (_, client))| ConfigDifference {
            key: (*key).to_string(),
            client: *client,
            server: *server,
        })
        .collect()
}

/// Equal as two decimal files that say the same number are.
fn same_value(a: f64, b: f64) -> bool {
    a == b || (a - b).abs() <= SCALE_REL_TOL * a.abs().max(b.abs())
}

/// Both sites must load the same config (DESIGN §9): a request whose master
/// side is not the one the server's config describes is refused with the
/// keys that differ, before the round trip is probed or anything checked.
pub fn check_same_config(expected: &MasterSide, req: &HandshakeRequest) -> Result<(), Refusal> {
    let differences = config_differences(expected, req);
    if differences.is_empty() {
        Ok(())
    } else {
        Err(Refusal::ConfigMismatch { differences })
    }
}

/// Both sites must run the same channel (DESIGN §13): the passivity layer
/// needs its observers and controllers at both ports, and a Llewellyn
/// certificate checked at T_loc covers nothing without them. Refused
/// naming both modes and the key, before any probe or check.
pub fn check_same_passivity(slave: &SlaveSide, req: &HandshakeRequest) -> Result<(), Refusal> {
    if req.passivity_mode == slave.passivity_mode {
        Ok(())
    } else {
        Err(Refusal::PassivityMismatch {
            client: req.passivity_mode,
            server: slave.passivity_mode,
        })
    }
}

/// The position scale the client multiplies its angle with must be the one
/// the slave uses (the slave turns the received angle into its reference
/// with its own kp); the refusal names the config key.
pub fn check_scaling(slave: &SlaveSide, req: &HandshakeRequest) -> Result<(), Refusal> {
    let ours = slave.position_scale_m_per_rad;
    let theirs = req.position_scale_m_per_rad;
    if ((theirs - ours) / ours).abs() > SCALE_REL_TOL {
        return Err(Refusal::BadRequest(format!(
            "scaling.position differs: the client uses kp = {theirs:e} m/rad, the server {ours:e} m/rad; \
             load the same config (or preset) on both sides"
        )));
    }
    Ok(())
}

/// The delay a client declares, and the round trip it says it measured,
/// set T and with it the server's watchdog: the server caps both
/// (`link.max_client_delay_s`), so no client can make the stage follow a
/// stream that may fall silent for a minute before the watchdog holds.
pub fn check_delay_claims(slave: &SlaveSide, req: &HandshakeRequest) -> Result<(), Refusal> {
    let cap = slave.max_client_delay_s;
    let claims = [
        ("declared delay bound", Some(req.declared_delay_bound_s)),
        ("measured round-trip p99", req.measured_rtt_p99_s),
    ];
    for (what, v) in claims {
        if let Some(v) = v.filter(|v| *v > cap) {
            return Err(Refusal::BadRequest(format!(
                "the client's {what} is {:.1} ms, above this server's cap of {:.1} ms \
                 (link.max_client_delay_s on the server)",
                v * 1e3,
                cap * 1e3
            )));
        }
    }
    Ok(())
}

/// The whole decision on a request: protocol version, scaling, then the
/// absolute-stability check of the pair at every delay up to T. `measured_rtt_p99_s` is the
/// larger of the client's and the server's probe p99.
pub fn evaluate(
    slave: &SlaveSide,
    req: &HandshakeRequest,
    measured_rtt_p99_s: Option<f64>,
    allow_unstable: bool,
) -> Decision {
    if let Err(r) = check_version(req.protocol_version) {
        return Decision::Refuse(r);
    }
    if let Err(r) = check_same_passivity(slave, req) {
        return Decision::Refuse(r);
    }
    if let Err(r) = check_scaling(slave, req) {
        return Decision::Refuse(r);
    }
    if let Err(r) = check_delay_claims(slave, req) {
        return Decision::Refuse(r);
    }
    Pair::new(MasterSide::from_request(req), *slave).decide(measured_rtt_p99_s, allow_unstable)
}

/// The larger of two optional p99s (the client's and the server's probes).
pub fn larger_p99(a: Option<f64>, b: Option<f64>) -> Option<f64> {
    match (a, b) {
        (Some(a), Some(b)) => Some(a.max(b)),
        (a, b) => a.or(b),
    }
}

/// Largest round trip the accepted pair tolerates [s], on the client: the
/// smaller of the server's figure (ideal and as built, DESIGN §12: only
/// the server knows its SMCPE) and the client's own check of the ideal
/// two-port of its master side with the Accept's slave impedance and
/// position filter. `None` if either says no delay passes.
pub fn tolerated_delay_s(master: &MasterSide, accept: &HandshakeAccept) -> Option<f64> {
    let ours = max_delay_s(&two_port_of(master, &accept.slave, accept.position_filter)).ok()?;
    smaller_tolerance(ours, accept.max_delay_s)
}

/// The suggested changes at T, one line each, fit for the wire.
fn suggestions(tp: &TwoPortParams, t: f64) -> Vec<String> {
    suggest(tp, t)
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
        .unwrap_or_default()
}

/// The failed Llewellyn condition in words, with the delay where eta is
/// smallest when that is not T itself.
fn describe_at(c: Option<FailedCondition>, delay_at_min_s: f64) -> String {
    match c {
        Some(FailedCondition::EtaBelowOneAtShorterDelay) => format!(
            "{} (eta is smallest at a round trip of {:.4} ms)",
            describe(c),
            delay_at_min_s * 1e3
        ),
        _ => describe(c),
    }
}

/// The failed Llewellyn condition in words.
pub fn describe(c: Option<FailedCondition>) -> String {
    match c {
        None => "none".into(),
        Some(FailedCondition::EtaBelowOne) => "eta(w) >= 1 for all w > 0 does not hold".into(),
        Some(FailedCondition::EtaBelowOneAtShorterDelay) => {
            "eta(w) >= 1 holds at T but not at every shorter round trip, which a link below T may have"
                .into()
        }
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
