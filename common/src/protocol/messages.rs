//! Messages exchanged between teleop-client (master: handle) and
//! teleop-server (slave: piezo stage).
//!
//! The state streams carry a [`Header`] whose echo fields let each side
//! measure the round trip continuously without synchronised clocks
//! (DESIGN §8): `rtt = now - echo_peer_sent_at_s - echo_hold_s`, all of it on
//! the receiver's own clock. Only the sum T1 + T2 is observable that way, and
//! only the sum enters the stability condition (DESIGN §5).
//!
//! Every message implements [`Validate`]; the codec runs it after decoding
//! and before encoding. The limits there are wire sanity limits (a value
//! outside them is corruption or a bug), not the safety limits of the rig.

use super::auth::{Domain, KeyShare, TAG_BYTES};
use super::keys::validate_name;
use super::validate::{finite, in_range, optional, positive, text, Validate, ValidationError};
use crate::control::filter::FilterSpec;
use crate::fmt::Sig;
use serde::{Deserialize, Serialize};
use std::fmt;

pub use super::keys::PROTOCOL_VERSION;
pub use super::link::header::Header;
pub use super::validate::{MAX_DELAY_S, MAX_RATE_HZ};
pub use crate::control::passivity::{PassivityMode, PassivityState, PortEnergy};

/// Longest free-text field (failed condition, suggestion, status message) [bytes].
pub const MAX_TEXT_LEN: usize = 512;
/// Most suggestions a refusal may carry.
pub const MAX_SUGGESTIONS: usize = 16;

/// Common access to the two state streams.
pub trait StateMessage {
    /// What the stream's tag is made for (DESIGN §8.4).
    const DOMAIN: Domain;
    fn header(&self) -> &Header;
    /// Token the server handed out in [`HandshakeAccept`]: the session's
    /// public name. It tells which key a message is tagged with; it is no
    /// credential (every listener sees it), the tag is.
    fn session_token(&self) -> u64;
}

/// Master -> slave, every link period: handle state and the desired
/// acceleration of DESIGN §2, so the slave gets xr, xr', xr'' without
/// differentiating a delayed, noisy signal (eq. 30).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MasterState {
    pub header: Header,
    pub session_token: u64,
    /// Handle angle theta [rad].
    pub theta_rad: f64,
    /// theta' [rad/s].
    pub theta_dot_rad_s: f64,
    /// theta''_d = (Lm (Fh - kf Fe_d) - b̄m theta' - k̄m theta) / j̄m [rad/s^2] (DESIGN §2).
    pub theta_ddot_rad_s2: f64,
    /// Operator force Fh on the handle [N].
    pub operator_force_n: f64,
    /// The handle port's cumulative energies, master units (DESIGN eq.
    /// 13.4; zero with the passivity layer off). Since protocol 4.
    pub energy: PortEnergy,
}

impl StateMessage for MasterState {
    const DOMAIN: Domain = Domain::MasterState;
    fn header(&self) -> &Header {
        &self.header
    }
    fn session_token(&self) -> u64 {
        self.session_token
    }
}

impl Validate for MasterState {
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        in_range("theta_rad", self.theta_rad, -1e4, 1e4)?;
        in_range("theta_dot_rad_s", self.theta_dot_rad_s, -1e5, 1e5)?;
        in_range("theta_ddot_rad_s2", self.theta_ddot_rad_s2, -1e8, 1e8)?;
        in_range("operator_force_n", self.operator_force_n, -1e4, 1e4)?;
        energy_valid(&self.energy)
    }
}

/// A port's energies are finite, >= 0 and below 1e12 J: cumulative, they
/// only grow from 0 (DESIGN eq. 13.4).
fn energy_valid(e: &PortEnergy) -> Result<(), ValidationError> {
    in_range("energy.in_j", e.in_j, 0.0, 1e12)?;
    in_range("energy.out_j", e.out_j, 0.0, 1e12)
}

/// What the server is doing with the stage.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum ServerState {
    /// No session: stage parked, no master reference followed.
    Idle,
    /// Following the master reference and reflecting force.
    Engaged,
    /// Session kept, stage held at its last safe position; see [`HoldCause`].
    Hold,
}

impl fmt::Display for ServerState {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ServerState::Idle => "idle",
            ServerState::Engaged => "engaged",
            ServerState::Hold => "hold",
        })
    }
}

/// Why a side stopped following its peer.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum HoldCause {
    /// No fresh peer message within the watchdog time.
    Watchdog,
    /// The peer's liveliness token disappeared.
    PeerLost,
    /// Measured round trip above the delay the handshake certified.
    DelayAboveCertified,
    /// Measured force above its limit.
    ForceLimit,
    /// Position or reference outside the travel.
    PositionLimit,
    /// The operator asked for it.
    OperatorRequest,
    /// The process is stopping.
    Shutdown,
    /// A received or measured value was unusable (NaN, out of range).
    BadInput,
    /// The device reported a fault.
    DeviceFault,
    /// The master's messages still arrive but echo no slave message newer
    /// than the watchdog time: the master no longer hears the slave (a
    /// one-way outage), and the force it renders is old (DESIGN §10).
    EchoStale,
}

impl fmt::Display for HoldCause {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            HoldCause::Watchdog => "no fresh message from the peer within the watchdog time",
            HoldCause::PeerLost => "the peer disappeared",
            HoldCause::DelayAboveCertified => "round-trip delay above the certified bound",
            HoldCause::ForceLimit => "force limit reached",
            HoldCause::PositionLimit => "position limit reached",
            HoldCause::OperatorRequest => "held by the operator",
            HoldCause::Shutdown => "shutting down",
            HoldCause::BadInput => "unusable input value",
            HoldCause::DeviceFault => "device fault",
            HoldCause::EchoStale => {
                "the client's echo is older than the watchdog time: it hears the slave late or not at all"
            }
        })
    }
}

/// Slave -> master, every link period.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SlaveState {
    pub header: Header,
    pub session_token: u64,
    /// Measured stage position xs [m].
    pub position_m: f64,
    /// Reference xr = kp theta the controller is following [m].
    pub reference_m: f64,
    /// Measured needle force Fe [N]; the master reflects kf Fe (DESIGN §1).
    pub force_n: f64,
    /// Amplifier command v [V].
    pub voltage_v: f64,
    /// Sliding variable S of DESIGN §4 [m/s].
    pub sliding_s: f64,
    /// Perturbation estimate Pest of DESIGN §4 [N].
    pub pest_n: f64,
    pub server_state: ServerState,
    /// Set when `server_state` is `Hold`.
    pub hold_cause: Option<HoldCause>,
    /// The needle port's cumulative energies, master units (DESIGN eq.
    /// 13.4; zero with the passivity layer off). Since protocol 4.
    pub energy: PortEnergy,
}

impl StateMessage for SlaveState {
    const DOMAIN: Domain = Domain::SlaveState;
    fn header(&self) -> &Header {
        &self.header
    }
    fn session_token(&self) -> u64 {
        self.session_token
    }
}

impl Validate for SlaveState {
    fn validate(&self) -> Result<(), ValidationError> {
        self.header.validate()?;
        in_range("position_m", self.position_m, -1.0, 1.0)?;
        in_range("reference_m", self.reference_m, -1.0, 1.0)?;
        in_range("force_n", self.force_n, -1e4, 1e4)?;
        in_range("voltage_v", self.voltage_v, -1e4, 1e4)?;
        in_range("sliding_s", self.sliding_s, -1e6, 1e6)?;
        in_range("pest_n", self.pest_n, -1e9, 1e9)?;
        energy_valid(&self.energy)
    }
}

/// Desired impedance of the master, DESIGN §2 (the barred parameters).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MasterImpedance {
    /// j̄m [kg m^2].
    pub inertia_kg_m2: f64,
    /// b̄m [N m s/rad].
    pub damping_n_m_s_per_rad: f64,
    /// k̄m [N m/rad].
    pub stiffness_n_m_per_rad: f64,
    /// Lm: lever arm of the operator force on the handle [m].
    pub lever_arm_m: f64,
}

impl Validate for MasterImpedance {
    fn validate(&self) -> Result<(), ValidationError> {
        positive("master.inertia_kg_m2", self.inertia_kg_m2, 1e3)?;
        in_range(
            "master.damping_n_m_s_per_rad",
            self.damping_n_m_s_per_rad,
            0.0,
            1e6,
        )?;
        in_range(
            "master.stiffness_n_m_per_rad",
            self.stiffness_n_m_per_rad,
            0.0,
            1e9,
        )?;
        positive("master.lever_arm_m", self.lever_arm_m, 10.0)
    }
}

/// The motor as identified (DESIGN §2: jm, bm, km). The as-built check
/// (DESIGN §12) needs it: the master realises its impedance by cancelling
/// this plant through a velocity filter and a held torque.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct MasterPlant {
    /// jm [kg m^2].
    pub inertia_kg_m2: f64,
    /// bm [N m s/rad].
    pub damping_n_m_s_per_rad: f64,
    /// km [N m/rad].
    pub stiffness_n_m_per_rad: f64,
}

impl Validate for MasterPlant {
    fn validate(&self) -> Result<(), ValidationError> {
        positive("master.plant.inertia_kg_m2", self.inertia_kg_m2, 1e3)?;
        in_range(
            "master.plant.damping_n_m_s_per_rad",
            self.damping_n_m_s_per_rad,
            0.0,
            1e6,
        )?;
        in_range(
            "master.plant.stiffness_n_m_per_rad",
            self.stiffness_n_m_per_rad,
            0.0,
            1e9,
        )
    }
}

/// Desired impedance of the slave, DESIGN §4 (m̄s, b̄s, k̄s).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct SlaveImpedance {
    /// m̄s [kg].
    pub mass_kg: f64,
    /// b̄s [N s/m].
    pub damping_n_s_per_m: f64,
    /// k̄s [N/m].
    pub stiffness_n_per_m: f64,
}

impl Validate for SlaveImpedance {
    fn validate(&self) -> Result<(), ValidationError> {
        positive("slave.mass_kg", self.mass_kg, 1e6)?;
        in_range("slave.damping_n_s_per_m", self.damping_n_s_per_m, 0.0, 1e9)?;
        in_range("slave.stiffness_n_per_m", self.stiffness_n_per_m, 0.0, 1e12)
    }
}

/// A filter must be runnable at `rate_hz`: order 0..=2 and, if it filters,
/// a cutoff strictly between 0 and the Nyquist frequency.
fn validate_filter(field: &str, f: &FilterSpec, rate_hz: f64) -> Result<(), ValidationError> {
    if f.order > 2 {
        return Err(ValidationError::new(
            format!("{field}.order"),
            format!("= {} but only 0, 1 and 2 are implemented", f.order),
        ));
    }
    if f.order > 0 {
        let nyquist = 0.5 * rate_hz;
        finite(&format!("{field}.cutoff_hz"), f.cutoff_hz)?;
        if f.cutoff_hz <= 0.0 || f.cutoff_hz >= nyquist {
            return Err(ValidationError::new(
                format!("{field}.cutoff_hz"),
                format!(
                    "= {} must be > 0 and below the Nyquist frequency {nyquist} Hz",
                    f.cutoff_hz
                ),
            ));
        }
    }
    Ok(())
}

/// Client -> server on the session queryable: what the master will run.
/// The server checks the two-port stability (DESIGN §5) with these values and
/// its own before accepting.
///
/// `protocol_version` is the first field so that a server can read it even
/// from a request of another layout (see `codec::peek_protocol_version`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HandshakeRequest {
    pub protocol_version: u16,
    /// Who asks; a key-expression chunk (it names the liveliness token).
    pub client_id: String,
    pub master: MasterImpedance,
    /// The motor the impedance is realised on (DESIGN §12).
    pub plant: MasterPlant,
    /// Cutoff of the filter that estimates theta' and theta'' [Hz].
    pub velocity_cutoff_hz: f64,
    /// kp: slave reference per handle angle [m/rad] (DESIGN §1).
    pub position_scale_m_per_rad: f64,
    /// kf: reflected force per measured force [-] (DESIGN §1).
    pub force_scale: f64,
    /// Ff: filter the master applies to the received force (DESIGN §5).
    pub force_filter: FilterSpec,
    /// Rate the master sends MasterState at [Hz].
    pub link_rate_hz: f64,
    /// Rate of the master control loop [Hz].
    pub master_rate_hz: f64,
    /// Largest round-trip delay T1 + T2 the operator expects [s].
    pub declared_delay_bound_s: f64,
    /// p99 of the round trip the client measured with probes [s], if any.
    pub measured_rtt_p99_s: Option<f64>,
    /// Accept gains that fail the stability check (explicit operator override).
    pub allow_unstable: bool,
    /// While a session is engaged or its holder alive, a new handshake is
    /// refused unless it proves that session's key (DESIGN §8.4).
    pub session_proof: Option<SessionProof>,
    /// The channel the client runs (`passivity.mode`, DESIGN §13): the
    /// server refuses one that is not its own. Since protocol 5.
    pub passivity_mode: PassivityMode,
    /// The client's half of the session key's agreement (eq. 8.6), drawn
    /// for this request: a retry of it is the same request. Since
    /// protocol 6.
    pub key_share: KeyShare,
}

/// Proof that a handshake comes from the holder of the session `token`:
/// the tag, under that session's key, of the request as encoded with
/// `session_proof: None`, preceded by `counter` (little endian). The
/// server takes each counter once per session and only increasing, so a
/// captured proof cannot be replayed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct SessionProof {
    pub token: u64,
    pub counter: u64,
    pub tag: [u8; TAG_BYTES],
}

impl SessionProof {
    /// The bytes the proof's tag covers: `counter` then the request
    /// without its proof, as the codec encodes it.
    pub fn signed_bytes(counter: u64, request_without_proof: &[u8]) -> Vec<u8> {
        let mut v = Vec::with_capacity(8 + request_without_proof.len());
        v.extend_from_slice(&counter.to_le_bytes());
        v.extend_from_slice(request_without_proof);
        v
    }

    pub const DOMAIN: Domain = Domain::HandshakeProof;
}

impl HandshakeRequest {
    /// This request with the client's key share (eq. 8.6).
    pub fn with_key_share(mut self, share: KeyShare) -> Self {
        self.key_share = share;
        self
    }
}

impl Validate for HandshakeRequest {
    fn validate(&self) -> Result<(), ValidationError> {
        validate_name("client id", &self.client_id)
            .map_err(|e| ValidationError::new("client_id", e.to_string()))?;
        self.master.validate()?;
        self.plant.validate()?;
        positive(
            "position_scale_m_per_rad",
            self.position_scale_m_per_rad,
            1.0,
        )?;
        // kf's rule is the config's (ScalingConfig::check_force_scale); the
        // handshake model applies it to the pair and names scaling.force.
        finite("force_scale", self.force_scale)?;
        positive("master_rate_hz", self.master_rate_hz, MAX_RATE_HZ)?;
        positive("link_rate_hz", self.link_rate_hz, MAX_RATE_HZ)?;
        validate_filter("force_filter", &self.force_filter, self.master_rate_hz)?;
        validate_filter(
            "velocity_filter",
            &FilterSpec {
                order: 2,
                cutoff_hz: self.velocity_cutoff_hz,
            },
            self.master_rate_hz,
        )?;
        in_range(
            "declared_delay_bound_s",
            self.declared_delay_bound_s,
            0.0,
            MAX_DELAY_S,
        )?;
        optional("measured_rtt_p99_s", self.measured_rtt_p99_s, |f, v| {
            in_range(f, v, 0.0, MAX_DELAY_S)
        })?;
        if self.key_share.is_zero() {
            return Err(ValidationError::new(
                "key_share",
                "is all zeros: the client drew no key share for this request",
            ));
        }
        Ok(())
    }
}

/// What the server runs, once it has accepted. It carries no secret: the
/// session's key is agreed from the two key shares (eq. 8.6), so the
/// server may send the same Accept again to a repeat of the request whose
/// Accept was lost, and a party that reads it learns no key.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct HandshakeAccept {
    /// Token every state message of this session carries.
    pub session_token: u64,
    /// The server's half of the agreement of this session's key (eq. 8.6).
    /// Since protocol 6 (before, the key itself).
    pub key_share: KeyShare,
    /// The accepting server's instance (its Zenoh id), for naming it.
    pub server_id: String,
    pub slave: SlaveImpedance,
    /// Fp: filter the slave applies to the received reference (DESIGN §5).
    pub position_filter: FilterSpec,
    /// Rate of the slave control loop [Hz].
    pub slave_rate_hz: f64,
    /// Rate the slave sends SlaveState at [Hz].
    pub link_rate_hz: f64,
    /// Round-trip delay T the stability check was passed for [s]; the
    /// server holds if the measured round trip exceeds it.
    pub certified_delay_s: f64,
    /// The server's watchdog T_wd for this session (eq. 10.7) [s]: the
    /// client watches the slave stream with the same time.
    pub watchdog_s: f64,
    /// min over w > 0 of Llewellyn's eta(w) at `certified_delay_s` (>= 1 is stable).
    pub eta_min: f64,
    /// Largest round trip the pair tolerates, the ideal and the as-built
    /// two-port both (DESIGN §12) [s]; None if no delay passes.
    pub max_delay_s: Option<f64>,
    /// Round-trip p99 the certificate took into account [s], if measured.
    pub measured_rtt_p99_s: Option<f64>,
    /// What keeps the session stable (DESIGN §9, §13). Since protocol 5.
    pub guarantee: Guarantee,
    /// The round trip Llewellyn's check was passed at [s]:
    /// `certified_delay_s` for [`Guarantee::Llewellyn`], the loops' own
    /// hold T_loc (eq. 13.12) for [`Guarantee::PassivityLayer`].
    pub checked_delay_s: f64,
}

/// Which argument an Accept rests on (DESIGN §9, §13).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Guarantee {
    /// `passivity.mode = off`: the two-port is absolutely stable
    /// (Llewellyn, ideal and as built) at every round trip up to T (eq. 9.4).
    Llewellyn,
    /// `passivity.mode = tdpa`: the passivity layer keeps the channel
    /// passive at any delay, and Llewellyn's check at the loops' own hold
    /// T_loc makes each site's closed loop passive (eq. 13.12).
    PassivityLayer,
}

impl Guarantee {
    /// The guarantee of a session on `mode`'s channel.
    pub fn of_mode(mode: PassivityMode) -> Guarantee {
        match mode {
            PassivityMode::Off => Guarantee::Llewellyn,
            PassivityMode::Tdpa => Guarantee::PassivityLayer,
        }
    }

    /// In words, with the round trip the check was passed at.
    pub fn describe(&self, checked_delay_s: f64, certified_delay_s: f64) -> String {
        match self {
            Guarantee::Llewellyn => format!(
                "Llewellyn's absolute stability at every round trip up to T = {:.3} ms",
                certified_delay_s * 1e3
            ),
            Guarantee::PassivityLayer => format!(
                "passivity layer (tdpa) on the channel at any delay, with Llewellyn's absolute \
                 stability at the loops' own hold T_loc = {:.3} ms",
                checked_delay_s * 1e3
            ),
        }
    }
}

impl fmt::Display for Guarantee {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Guarantee::Llewellyn => "llewellyn",
            Guarantee::PassivityLayer => "passivity_layer",
        })
    }
}

impl Validate for HandshakeAccept {
    fn validate(&self) -> Result<(), ValidationError> {
        if self.session_token == 0 {
            return Err(ValidationError::new(
                "session_token",
                "is 0, which no session has",
            ));
        }
        if self.key_share.is_zero() {
            return Err(ValidationError::new(
                "key_share",
                "is all zeros: not a share drawn for this session",
            ));
        }
        text("server_id", &self.server_id, MAX_TEXT_LEN)?;
        self.slave.validate()?;
        positive("slave_rate_hz", self.slave_rate_hz, MAX_RATE_HZ)?;
        positive("link_rate_hz", self.link_rate_hz, MAX_RATE_HZ)?;
        validate_filter("position_filter", &self.position_filter, self.slave_rate_hz)?;
        in_range(
            "certified_delay_s",
            self.certified_delay_s,
            0.0,
            MAX_DELAY_S,
        )?;
        positive("watchdog_s", self.watchdog_s, MAX_DELAY_S)?;
        finite("eta_min", self.eta_min)?;
        optional("max_delay_s", self.max_delay_s, |f, v| {
            in_range(f, v, 0.0, 1e3)
        })?;
        optional("measured_rtt_p99_s", self.measured_rtt_p99_s, |f, v| {
            in_range(f, v, 0.0, MAX_DELAY_S)
        })?;
        in_range(
            "checked_delay_s",
            self.checked_delay_s,
            0.0,
            self.certified_delay_s,
        )
    }
}

/// What a summary, a record or a display of the session keeps of its
/// Accept (the key share is of use to nobody after the handshake).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PublicAccept {
    pub session_token: u64,
    pub server_id: String,
    pub slave: SlaveImpedance,
    pub position_filter: FilterSpec,
    pub slave_rate_hz: f64,
    pub link_rate_hz: f64,
    pub certified_delay_s: f64,
    pub watchdog_s: f64,
    pub eta_min: f64,
    pub max_delay_s: Option<f64>,
    pub measured_rtt_p99_s: Option<f64>,
    pub guarantee: Guarantee,
    pub checked_delay_s: f64,
}

impl PublicAccept {
    /// The guarantee in words (what the client prints and records).
    pub fn guarantee_text(&self) -> String {
        self.guarantee
            .describe(self.checked_delay_s, self.certified_delay_s)
    }
}

impl HandshakeAccept {
    /// Everything but the key.
    pub fn public(&self) -> PublicAccept {
        PublicAccept {
            session_token: self.session_token,
            server_id: self.server_id.clone(),
            slave: self.slave,
            position_filter: self.position_filter,
            slave_rate_hz: self.slave_rate_hz,
            link_rate_hz: self.link_rate_hz,
            certified_delay_s: self.certified_delay_s,
            watchdog_s: self.watchdog_s,
            eta_min: self.eta_min,
            max_delay_s: self.max_delay_s,
            measured_rtt_p99_s: self.measured_rtt_p99_s,
            guarantee: self.guarantee,
            checked_delay_s: self.checked_delay_s,
        }
    }
}

/// Why the server did not accept a handshake.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum Refusal {
    VersionMismatch {
        server: u16,
        client: u16,
    },
    /// Another client holds the rig.
    Busy {
        holder: String,
    },
    /// The requested gains fail the absolute-stability check (DESIGN §5).
    Unstable {
        /// min over w of eta(w) and over every delay up to `certified_delay_s`.
        eta_min: f64,
        /// Where the minimum is [rad/s], if it is at a finite frequency.
        omega_at_min_rad_s: Option<f64>,
        /// Largest round-trip delay these gains pass at [s], if any.
        max_delay_s: Option<f64>,
        /// Delay the check was run for [s].
        certified_delay_s: f64,
        /// The condition that failed, in words.
        failed_condition: String,
        /// What the operator can change.
        suggestions: Vec<String>,
    },
    BadRequest(String),
    /// The client's config and the server's differ in keys both sites read
    /// (DESIGN §9): named before any stability verdict, which would
    /// otherwise blame a gain for a file that was not the one meant.
    ConfigMismatch {
        differences: Vec<ConfigDifference>,
    },
    /// The two sites run different channels (`passivity.mode`, DESIGN
    /// §13): a layer on one side only would dissipate with no energy from
    /// the other, or guard nothing. Since protocol 5.
    PassivityMismatch {
        client: PassivityMode,
        server: PassivityMode,
    },
    /// The server does not see one of the client's declarations (its
    /// liveliness token, its probe queryable; `what` names it): Zenoh
    /// does not resend a declaration lost on a lossy transport (UDP). The
    /// client joins anew (a new Zenoh session, its declarations all sent
    /// again) and asks again. Since protocol 6.
    NotSeen {
        what: String,
    },
}

/// Most differences a [`Refusal::ConfigMismatch`] carries (the master side
/// has 14 keys).
pub const MAX_CONFIG_DIFFERENCES: usize = 16;

/// One config key the two sites load with different values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ConfigDifference {
    /// The config key, as `--set` and the TOML files spell it.
    pub key: String,
    pub client: f64,
    pub server: f64,
}

impl Validate for Refusal {
    fn validate(&self) -> Result<(), ValidationError> {
        match self {
            Refusal::VersionMismatch { .. } => Ok(()),
            Refusal::Busy { holder } => text("holder", holder, MAX_TEXT_LEN),
            Refusal::Unstable {
                eta_min,
                omega_at_min_rad_s,
                max_delay_s,
                certified_delay_s,
                failed_condition,
                suggestions,
            } => {
                finite("eta_min", *eta_min)?;
                optional("omega_at_min_rad_s", *omega_at_min_rad_s, |f, v| {
                    in_range(f, v, 0.0, f64::MAX)
                })?;
                optional("max_delay_s", *max_delay_s, |f, v| {
                    in_range(f, v, 0.0, MAX_DELAY_S)
                })?;
                in_range("certified_delay_s", *certified_delay_s, 0.0, MAX_DELAY_S)?;
                text("failed_condition", failed_condition, MAX_TEXT_LEN)?;
                if suggestions.len() > MAX_SUGGESTIONS {
                    return Err(ValidationError::new(
                        "suggestions",
                        format!(
                            "has {} entries, at most {MAX_SUGGESTIONS} allowed",
                            suggestions.len()
                        ),
                    ));
                }
                for (i, s) in suggestions.iter().enumerate() {
                    text(&format!("suggestions[{i}]"), s, MAX_TEXT_LEN)?;
                }
                Ok(())
            }
            Refusal::BadRequest(why) => text("bad_request", why, MAX_TEXT_LEN),
            Refusal::PassivityMismatch { .. } => Ok(()),
            Refusal::NotSeen { what } => text("what", what, MAX_TEXT_LEN),
            Refusal::ConfigMismatch { differences } => {
                if differences.is_empty() || differences.len() > MAX_CONFIG_DIFFERENCES {
                    return Err(ValidationError::new(
                        "differences",
                        format!(
                            "has {} entries, 1 to {MAX_CONFIG_DIFFERENCES} allowed",
                            differences.len()
                        ),
                    ));
                }
                for (i, d) in differences.iter().enumerate() {
                    if let Err(e) = validate_name("config key", &d.key) {
                        return Err(ValidationError::new("differences", e.to_string()));
                    }
                    finite(&format!("differences[{i}].client"), d.client)?;
                    finite(&format!("differences[{i}].server"), d.server)?;
                }
                Ok(())
            }
        }
    }
}

impl fmt::Display for Refusal {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Refusal::VersionMismatch { server, client } => write!(
                f,
                "protocol version mismatch: the server speaks v{server}, this client v{client}; \
                 run the same release on both sides"
            ),
            Refusal::Busy { holder } => write!(
                f,
                "the rig is in use by client {holder:?}; wait until it disconnects"
            ),
            Refusal::Unstable {
                eta_min,
                omega_at_min_rad_s,
                max_delay_s,
                certified_delay_s,
                failed_condition,
                suggestions,
            } => {
                write!(
                    f,
                    "refused: these gains are not absolutely stable at every round-trip delay \
                     up to {:.3} ms: {failed_condition} (eta_min = {eta_min:.4}",
                    certified_delay_s * 1e3
                )?;
                if let Some(w) = omega_at_min_rad_s {
                    write!(
                        f,
                        " at {w:.4} rad/s = {:.4} Hz",
                        w / (2.0 * std::f64::consts::PI)
                    )?;
                }
                f.write_str(", needs >= 1)")?;
                match max_delay_s {
                    Some(t) => write!(
                        f,
                        "; they tolerate at most {:.3} ms of round-trip delay",
                        t * 1e3
                    )?,
                    None => f.write_str("; they are not stable even without delay")?,
                }
                for s in suggestions {
                    write!(f, "\n  - {s}")?;
                }
                Ok(())
            }
            Refusal::BadRequest(why) => write!(f, "refused: bad request: {why}"),
            Refusal::PassivityMismatch { client, server } => write!(
                f,
                "refused: the two sites run different channels: passivity.mode = {client} on \
                 the client, passivity.mode = {server} on the server; load the same config, \
                 with the same --set passivity.mode, on both sides (no stability check was made)"
            ),
            Refusal::NotSeen { what } => write!(
                f,
                "refused: the server does not see {what} (a declaration lost on the way?); \
                 the client joins anew and asks again"
            ),
            Refusal::ConfigMismatch { differences } => {
                let n = differences.len();
                write!(
                    f,
                    "refused: the two sites load different configs: {n} key{} differ{} \
                     (client / server):",
                    if n == 1 { "" } else { "s" },
                    if n == 1 { "s" } else { "" },
                )?;
                for d in differences {
                    let (c, s) = (
                        Sig {
                            x: d.client,
                            digits: 6,
                        },
                        Sig {
                            x: d.server,
                            digits: 6,
                        },
                    );
                    write!(f, "\n  - {}: {c} / {s}", d.key)?;
                }
                f.write_str(
                    "\nload the same config or preset, with the same --set, on both sides \
                     (no stability check was made)",
                )
            }
        }
    }
}

/// Server -> client on the session queryable.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum HandshakeReply {
    Accept(HandshakeAccept),
    Refuse(Refusal),
}

impl Validate for HandshakeReply {
    fn validate(&self) -> Result<(), ValidationError> {
        match self {
            HandshakeReply::Accept(a) => a.validate(),
            HandshakeReply::Refuse(r) => r.validate(),
        }
    }
}

/// Client -> server on the probe queryable, before the handshake, to
/// measure the round trip.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Probe {
    pub id: u64,
    /// Client clock at sending [s].
    pub sent_at_s: f64,
}

impl Validate for Probe {
    fn validate(&self) -> Result<(), ValidationError> {
        finite("sent_at_s", self.sent_at_s)
    }
}

/// Server -> client: the probe echoed; rtt = now - echo_sent_at_s on the client clock.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ProbeReply {
    pub id: u64,
    pub echo_sent_at_s: f64,
}

impl Validate for ProbeReply {
    fn validate(&self) -> Result<(), ValidationError> {
        finite("echo_sent_at_s", self.echo_sent_at_s)
    }
}

/// Which program publishes a [`Status`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum Side {
    Server,
    Client,
}

/// Coarse state of either side, for status displays.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum PeerState {
    Idle,
    /// Probing and handshaking.
    Connecting,
    Engaged,
    Hold,
    /// The client hears no slave state within the watchdog: the force
    /// fades out and the handle is only damped (the status's message says
    /// why).
    LinkLost,
    Stopped,
}

/// Periodic status of either side, published as JSON on the status keys at
/// a bulk priority. No NaN anywhere: absent values are `None` (JSON null).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Status {
    pub side: Side,
    /// Client id, or the server's name.
    pub id: String,
    /// Sender's monotonic clock [s].
    pub time_s: f64,
    pub state: PeerState,
    pub hold_cause: Option<HoldCause>,
    /// Client id of the session's peer (on the server) or the rig (on the client).
    pub peer: Option<String>,
    pub loop_timing: super::link::loop_timing::LoopTimingSummary,
    pub link: super::link::link_stats::LinkSummary,
    /// Round-trip delay certified at the handshake [s].
    pub certified_delay_s: Option<f64>,
    /// Name of the device driver the sender runs (`StageDriver::name` on
    /// the server, `MasterDevice::name` on the client). Added without a
    /// version change: the status travels as JSON, so a status without
    /// it reads as `None` and a reader that does not know it ignores it.
    #[serde(default)]
    pub driver: Option<String>,
    pub message: Option<String>,
    /// Why the sender's record (`--record`) stopped, if it did (a full
    /// disk): the control goes on without it. Added like `driver`.
    #[serde(default)]
    pub recording: Option<String>,
    /// The passivity layer of the sender's session (DESIGN §13): its port
    /// energies, the peer's as received, what its controller dissipated
    /// and (server) the drift. None with `passivity.mode = off`. Added
    /// like `driver`.
    #[serde(default)]
    pub passivity: Option<PassivityState>,
}

impl Validate for Status {
    fn validate(&self) -> Result<(), ValidationError> {
        text("id", &self.id, MAX_TEXT_LEN)?;
        finite("time_s", self.time_s)?;
        if let Some(p) = &self.peer {
            text("peer", p, MAX_TEXT_LEN)?;
        }
        self.loop_timing
            .validate()
            .map_err(|e| e.within("loop_timing"))?;
        self.link.validate().map_err(|e| e.within("link"))?;
        optional("certified_delay_s", self.certified_delay_s, finite)?;
        if let Some(d) = &self.driver {
            text("driver", d, MAX_TEXT_LEN)?;
        }
        if let Some(m) = &self.message {
            text("message", m, MAX_TEXT_LEN)?;
        }
        if let Some(r) = &self.recording {
            text("recording", r, MAX_TEXT_LEN)?;
        }
        if self.passivity.is_some_and(|p| !p.is_valid()) {
            return Err(ValidationError::new(
                "passivity",
                "has a negative or non-finite figure",
            ));
        }
        Ok(())
    }
}

/// What an operator can ask of the server during a session, beside the
/// handshake (engaging again is a new handshake: a new session).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub enum OperatorAction {
    /// Hold the stage now (cause [`HoldCause::OperatorRequest`]): it ramps to
    /// the safe position as for any hold; only a new handshake engages again.
    Hold,
}

impl fmt::Display for OperatorAction {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            OperatorAction::Hold => "hold",
        })
    }
}

/// Client -> server on the command queryable (`Keys::command`): an operator
/// request for the session `session_token`, sent tagged with that
/// session's key ([`Domain::OperatorCommand`]). A command for another
/// session (an old token, another client's), with a bad tag, or with a
/// `seq` not above the last one applied is refused, never applied.
///
/// `protocol_version` is the first field, as in [`HandshakeRequest`], so a
/// server can name a version mismatch even when the rest does not decode.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OperatorCommand {
    pub protocol_version: u16,
    /// Who asks; a key-expression chunk, as in the handshake.
    pub client_id: String,
    /// Token of the session the command is for (from [`HandshakeAccept`]).
    pub session_token: u64,
    /// Per-client counter, +1 per command, for logs and duplicates.
    pub seq: u64,
    pub action: OperatorAction,
}

impl Validate for OperatorCommand {
    fn validate(&self) -> Result<(), ValidationError> {
        validate_name("client id", &self.client_id)
            .map_err(|e| ValidationError::new("client_id", e.to_string()))?;
        if self.session_token == 0 {
            return Err(ValidationError::new(
                "session_token",
                "is 0, which no session has",
            ));
        }
        Ok(())
    }
}

/// Server -> client: what became of an [`OperatorCommand`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub enum OperatorCommandReply {
    /// Handed to the slave loop; the state stream shows the effect.
    Applied { seq: u64 },
    /// Not applied, and why (stale session, version, shutting down, ...).
    Refused { seq: u64, reason: String },
}

impl Validate for OperatorCommandReply {
    fn validate(&self) -> Result<(), ValidationError> {
        match self {
            OperatorCommandReply::Applied { .. } => Ok(()),
            OperatorCommandReply::Refused { reason, .. } => text("reason", reason, MAX_TEXT_LEN),
        }
    }
}

#[cfg(test)]
mod operator_command_tests {
    use super::super::codec::{decode, encode_to_vec, peek_protocol_version, CodecError};
    use super::*;

    fn hold() -> OperatorCommand {
        OperatorCommand {
            protocol_version: PROTOCOL_VERSION,
            client_id: "op-1".into(),
            session_token: 0xABCD,
            seq: 3,
            action: OperatorAction::Hold,
        }
    }

    #[test]
    fn command_and_replies_round_trip() {
        let bytes = encode_to_vec(&hold()).unwrap();
        assert_eq!(decode::<OperatorCommand>(&bytes).unwrap(), hold());
        assert_eq!(peek_protocol_version(&bytes), Some(PROTOCOL_VERSION));
        for r in [
            OperatorCommandReply::Applied { seq: 3 },
            OperatorCommandReply::Refused {
                seq: 4,
                reason: "not the current session".into(),
            },
        ] {
            let b = encode_to_vec(&r).unwrap();
            assert_eq!(decode::<OperatorCommandReply>(&b).unwrap(), r);
        }
    }

    #[test]
    fn bad_commands_are_refused_naming_the_field() {
        let mut c = hold();
        c.client_id = "a/b".into();
        assert!(matches!(encode_to_vec(&c), Err(CodecError::Invalid(e)) if e.field == "client_id"));
        let mut c = hold();
        c.session_token = 0;
        assert!(
            matches!(encode_to_vec(&c), Err(CodecError::Invalid(e)) if e.field == "session_token")
        );
        let r = OperatorCommandReply::Refused {
            seq: 1,
            reason: "bad\nline".into(),
        };
        assert!(matches!(encode_to_vec(&r), Err(CodecError::Invalid(e)) if e.field == "reason"));
        // Truncations never decode.
        let bytes = encode_to_vec(&hold()).unwrap();
        for cut in 0..bytes.len() {
            assert!(decode::<OperatorCommand>(&bytes[..cut]).is_err(), "{cut}");
        }
    }
}
