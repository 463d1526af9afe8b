//! What the two sites report when they end: the exit summaries that
//! `teleop-server --json` and `teleop-client --json` print, as plain data
//! (Serialize + Deserialize). Defined once here, so that the sites write
//! them and the demo and the tests read them typed, without linking the
//! sites. Building them and printing them as text stay with each site.
//!
//! Times are loop time: seconds since the site's loop's first tick.

use crate::control::passivity::PassivityState;
use crate::hysteresis::FitReport;
use crate::protocol::link::{LinkSummary, LoopTimingSummary};
use crate::protocol::messages::ConfigDifference;
use crate::protocol::{HoldCause, PublicAccept};
use serde::{Deserialize, Serialize};

pub use crate::site::figures::HoldEvent;
use std::path::PathBuf;

/// The record file's fate (`--record`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordInfo {
    pub path: PathBuf,
    /// Rows in the file, every one whole.
    pub rows_written: u64,
    /// Rows lost because the writer fell behind the loop (queue full).
    pub rows_dropped: u64,
    /// Rows the loop produced after the recording stopped on an error.
    #[serde(default)]
    pub rows_unrecorded: u64,
    /// Why the recording stopped before the end (a full disk, a file-size
    /// limit); the control went on without it.
    #[serde(default)]
    pub error: Option<String>,
}

/// Where the server's hysteresis model came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case", tag = "source")]
pub enum ModelOrigin {
    /// Read from a model file.
    File { path: String },
    /// Identified at start from the simulated stage.
    Identified {
        /// Fit on the training sweep [% of range].
        training: FitReport,
        /// Fit on the held-out sweep [% of range].
        held_out: FitReport,
    },
}

/// One session the server accepted.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SessionRecord {
    pub client_id: String,
    pub token: u64,
    pub certified_delay_s: f64,
    pub eta_min: f64,
    pub client_rtt_p99_s: Option<f64>,
    pub server_rtt_p99_s: Option<f64>,
    pub unstable_override: bool,
}

/// The server's handshake counters.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct HandshakeCounts {
    pub accepted: u64,
    pub refused: u64,
    /// Requests that did not decode or validate (also counted as refused).
    pub bad_requests: u64,
    /// Refused because a session was engaged or its holder alive and the
    /// request did not prove that session's key (DESIGN §8.4), whatever
    /// client id it claimed; replayed proofs included.
    #[serde(default)]
    pub unproven: u64,
    /// Refused at once: every handshake slot was busy.
    #[serde(default)]
    pub overloaded: u64,
    /// Cut off at the server's per-handshake deadline.
    #[serde(default)]
    pub timed_out: u64,
    /// Repeats of the accepted request (its Accept lost on the way),
    /// answered with the same Accept (DESIGN §8.4); not counted accepted.
    #[serde(default)]
    pub repeated: u64,
    /// The last refusal, in words.
    pub last_refusal: Option<String>,
}

/// Payloads the server counted and ignored.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Rejected {
    /// Master-state payloads that did not decode or validate.
    pub master_state: u64,
    /// Valid master states of another session.
    pub master_state_foreign: u64,
    /// Handshake queries that did not decode or validate.
    pub session_queries: u64,
    /// Probe queries that did not decode.
    pub probe_queries: u64,
    /// Master-state payloads not tagged with the session's key.
    #[serde(default)]
    pub master_state_forged: u64,
    /// Master states further ahead in sequence than the client can count.
    #[serde(default)]
    pub master_state_too_far_ahead: u64,
    /// Master states seen before (replays, network duplicates).
    #[serde(default)]
    pub master_state_duplicate: u64,
    /// Operator commands not tagged with the session's key.
    #[serde(default)]
    pub commands_forged: u64,
    /// Operator commands of a `seq` already applied (replays).
    #[serde(default)]
    pub commands_replayed: u64,
    /// Loop samples whose inputs the controller refused (NaN, inf).
    pub refused_samples: u64,
}

/// The server's exit summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ServerSummary {
    pub rig: String,
    pub config: String,
    /// The stage driver `--driver` opened (`StageDriver::name`).
    pub driver: String,
    pub model: ModelOrigin,
    /// Why the server stopped: "SIGINT", "SIGTERM", "duration", "loop ended".
    pub stop_reason: String,
    pub state_final: String,
    pub hold_cause_final: Option<HoldCause>,
    pub handshakes: HandshakeCounts,
    pub sessions: Vec<SessionRecord>,
    pub holds: Vec<HoldEvent>,
    /// Checks that started to trip while holding (DESIGN eq. 10.13).
    #[serde(default)]
    pub hold_alarms: u64,
    /// Achieved loop rate: ticks / elapsed [Hz].
    pub slave_rate_hz: Option<f64>,
    pub slave_loop: LoopTimingSummary,
    /// Master states the loop took per second over the last session [Hz].
    pub link_rate_to_slave_hz: Option<f64>,
    /// The master-state stream, as the subscriber saw it.
    pub link_to_slave: LinkSummary,
    pub slave_states_sent: u64,
    pub rejected: Rejected,
    /// Last session: when it engaged [s, loop time].
    pub engaged_at_s: Option<f64>,
    /// Last session: RMS of xs - xr while engaged [nm].
    pub tracking_rms_nm: Option<f64>,
    /// Last session: largest |Fe| while engaged [N].
    pub peak_force_n: Option<f64>,
    /// Last session: the simulated membrane broke this long after engagement [s].
    pub puncture_time_s: Option<f64>,
    /// Last session: the passivity layer at its end (DESIGN §13): the
    /// slave port's energies, the master's as received, what the
    /// admittance dissipated, the drift now and at its largest. None with
    /// `passivity.mode = off` (never zeros that look measured).
    #[serde(default)]
    pub passivity: Option<PassivityState>,
    /// The stage reached the safe position and 0 V before the loop ended.
    pub ramped_down: bool,
    /// The slave loop panicked with this message; its safe stop ramped the
    /// voltage down (exit status 70).
    #[serde(default)]
    pub loop_panic: Option<String>,
    pub record: Option<RecordInfo>,
}

/// The exit statuses of every binary (the README's table): a script can
/// tell what happened without reading the text.
pub mod exit {
    /// It ran and did what was asked.
    pub const OK: i32 = 0;
    /// A failure at run time that is not the input's: a Zenoh session that
    /// broke, a thread that could not start; `terminations`: an accepted
    /// case that is not bounded.
    pub const FAILURE: i32 = 1;
    /// Bad input: an option, a config, a file, an address; nothing moved.
    pub const BAD_INPUT: i32 = 2;
    /// Refused: the handshake (or `stability`: not absolutely stable;
    /// `terminations`: the certificate refuses T).
    pub const REFUSED: i32 = 3;
    /// No peer: no server answered, or the server was lost.
    pub const NO_PEER: i32 = 4;
    /// The session ran, but ended held by a fault (watchdog, limits, a
    /// stale echo, a lost link): the task did not run on a following stage.
    pub const HELD: i32 = 5;
    /// A loop panicked; its safe stop ran (EX_SOFTWARE).
    pub const LOOP_PANIC: i32 = 70;
    /// The third Ctrl-C: out at once, without the summary.
    pub const INTERRUPTED: i32 = 130;
}

/// An error that calls for its own exit status (see [`exit`]); the
/// binaries look for it in an error's chain.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct ExitError {
    pub code: i32,
    pub message: String,
}

impl ExitError {
    pub fn bad_input(message: impl Into<String>) -> Self {
        ExitError {
            code: exit::BAD_INPUT,
            message: message.into(),
        }
    }
    pub fn no_peer(message: impl Into<String>) -> Self {
        ExitError {
            code: exit::NO_PEER,
            message: message.into(),
        }
    }
}

/// The exit status of a process whose loop panicked (EX_SOFTWARE).
pub const EXIT_LOOP_PANIC: i32 = exit::LOOP_PANIC;

impl ServerSummary {
    /// The process exit status this summary calls for: 0, or
    /// [`EXIT_LOOP_PANIC`].
    pub fn exit_code(&self) -> i32 {
        if self.loop_panic.is_some() {
            EXIT_LOOP_PANIC
        } else {
            0
        }
    }
}

/// How the client's handshake went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HandshakeOutcome {
    Accepted,
    Refused,
    /// No server answered.
    NoServer,
}

/// The client's exit summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClientSummary {
    pub client_id: String,
    pub rig: String,
    pub config: String,
    /// The master device `--driver` opened (`MasterDevice::name`).
    pub driver: String,
    pub handshake: HandshakeOutcome,
    /// The refusal (or why no server answered), in words.
    pub refusal: Option<String>,
    /// A refusal for configs that differ: each key, the client's value and
    /// the server's.
    #[serde(default)]
    pub config_differences: Vec<ConfigDifference>,
    /// The last accepted session, without its key.
    pub accept: Option<PublicAccept>,
    /// Round trip the client's probes measured before the handshake [s].
    pub probe_rtt_p50_s: Option<f64>,
    pub probe_rtt_p99_s: Option<f64>,
    /// Sessions the server accepted: the first handshake and every new one
    /// (engage key). `accept` is the last.
    pub sessions_accepted: u64,
    /// Hold commands sent (hold key), and those the server applied.
    pub hold_commands: u64,
    pub hold_commands_applied: u64,
    pub stop_reason: String,
    /// Achieved master loop rate: ticks / elapsed [Hz].
    pub master_rate_hz: Option<f64>,
    pub master_loop: Option<LoopTimingSummary>,
    /// Slave states the loop took per second [Hz].
    pub link_rate_to_master_hz: Option<f64>,
    /// The slave-state stream, as the subscriber saw it.
    pub link_to_master: LinkSummary,
    pub master_states_sent: u64,
    /// Round trip from the state headers' echoes [us].
    pub rtt_p50_us: Option<f64>,
    pub rtt_p99_us: Option<f64>,
    pub server_state_final: Option<String>,
    pub server_hold_cause_final: Option<HoldCause>,
    /// When the simulated operator felt the puncture [s after engagement].
    pub puncture_felt_s: Option<f64>,
    pub task_done: bool,
    pub refused_samples: u64,
    /// Sessions whose slave stream the client lost (DESIGN eq. 10.11).
    #[serde(default)]
    pub link_losses: u64,
    /// The last loss, in words.
    #[serde(default)]
    pub link_lost: Option<String>,
    /// The last session ended held by a fault or with its link lost, in
    /// words (exit status 5); None if it ended engaged or held on request.
    #[serde(default)]
    pub ended_held: Option<String>,
    /// The master loop panicked with this message; its safe stop unpowered
    /// the motor (exit status 70).
    #[serde(default)]
    pub loop_panic: Option<String>,
    /// Last session: the passivity layer at its end (DESIGN §13): the
    /// handle port's energies, the slave's as received, what the damper
    /// dissipated. None with `passivity.mode = off`.
    #[serde(default)]
    pub passivity: Option<PassivityState>,
    pub record: Option<RecordInfo>,
}

impl ClientSummary {
    /// Nothing happened yet: no server, no session.
    pub fn new(client_id: &str, rig: &str, config: &str, driver: &str) -> Self {
        ClientSummary {
            client_id: client_id.to_string(),
            rig: rig.to_string(),
            config: config.to_string(),
            driver: driver.to_string(),
            handshake: HandshakeOutcome::NoServer,
            refusal: None,
            config_differences: Vec::new(),
            accept: None,
            probe_rtt_p50_s: None,
            probe_rtt_p99_s: None,
            sessions_accepted: 0,
            hold_commands: 0,
            hold_commands_applied: 0,
            stop_reason: String::new(),
            master_rate_hz: None,
            master_loop: None,
            link_rate_to_master_hz: None,
            link_to_master: LinkSummary::default(),
            master_states_sent: 0,
            rtt_p50_us: None,
            rtt_p99_us: None,
            server_state_final: None,
            server_hold_cause_final: None,
            puncture_felt_s: None,
            task_done: false,
            refused_samples: 0,
            link_losses: 0,
            link_lost: None,
            ended_held: None,
            loop_panic: None,
            passivity: None,
            record: None,
        }
    }

    /// The process exit status this summary calls for ([`exit`]): 0 a
    /// session ran and ended engaged (or held on request), 3 refused, 4 no
    /// server (or the server was lost), 5 the session ended held by a
    /// fault or with its link lost, 70 the loop panicked.
    pub fn exit_code(&self) -> i32 {
        if self.loop_panic.is_some() {
            return exit::LOOP_PANIC;
        }
        match self.handshake {
            HandshakeOutcome::Accepted if self.stop_reason == "server lost" => exit::NO_PEER,
            HandshakeOutcome::Accepted if self.ended_held.is_some() => exit::HELD,
            HandshakeOutcome::Accepted => exit::OK,
            HandshakeOutcome::Refused => exit::REFUSED,
            HandshakeOutcome::NoServer => exit::NO_PEER,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_client_summary_reads_back_as_written() {
        let mut s = ClientSummary::new("op", "rig", "preset loopback", "sim");
        s.refusal = Some("no server".into());
        s.record = Some(RecordInfo {
            path: "c.csv".into(),
            rows_written: 3,
            rows_dropped: 0,
            rows_unrecorded: 2,
            error: Some("cannot write c.csv: no space left on device".into()),
        });
        let text = serde_json::to_string(&s).unwrap();
        assert!(text.contains("\"handshake\":\"no_server\""), "{text}");
        let back: ClientSummary = serde_json::from_str(&text).unwrap();
        assert_eq!(back, s);
        assert_eq!(back.exit_code(), 4);
    }

    #[test]
    fn the_exit_code_follows_the_outcome() {
        let mut s = ClientSummary::new("op", "rig", "c", "sim");
        s.handshake = HandshakeOutcome::Accepted;
        s.stop_reason = "duration".into();
        assert_eq!(s.exit_code(), 0);
        s.ended_held = Some("held: no fresh message from the peer within the watchdog time".into());
        assert_eq!(s.exit_code(), 5);
        s.stop_reason = "server lost".into();
        assert_eq!(s.exit_code(), 4);
        s.handshake = HandshakeOutcome::Refused;
        assert_eq!(s.exit_code(), 3);
        s.handshake = HandshakeOutcome::NoServer;
        assert_eq!(s.exit_code(), 4);
        s.loop_panic = Some("boom".into());
        assert_eq!(s.exit_code(), 70);
    }

    #[test]
    fn a_model_origin_is_tagged_by_its_source() {
        let m = ModelOrigin::File {
            path: "m.toml".into(),
        };
        let text = serde_json::to_string(&m).unwrap();
        assert_eq!(text, r#"{"source":"file","path":"m.toml"}"#);
        assert_eq!(serde_json::from_str::<ModelOrigin>(&text).unwrap(), m);
    }
}
