//! The client's exit summary: its types, the exit status it calls for, and
//! the text for a person.

use crate::cli::Args;
use crate::master_loop::ClientSnapshot;
use serde::Serialize;
use std::path::PathBuf;
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::{HandshakeAccept, HoldCause};
use teleop_common::record::Row;
use teleop_net::record::Recorder;
use teleop_net::summary_text::{link_line, loop_line, opt};

/// How the handshake went.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HandshakeOutcome {
    Accepted,
    Refused,
    /// No server answered.
    NoServer,
}

#[derive(Debug, Clone, Serialize)]
pub struct RecordInfo {
    pub path: PathBuf,
    pub rows_written: u64,
    pub rows_dropped: u64,
}

/// The exit summary (text, or JSON with --json). Times are loop time.
#[derive(Debug, Clone, Serialize)]
pub struct ClientSummary {
    pub client_id: String,
    pub rig: String,
    pub config: String,
    /// The master device's name (`MasterDevice::name`).
    pub driver: String,
    pub handshake: HandshakeOutcome,
    /// The refusal (or why no server answered), in words.
    pub refusal: Option<String>,
    pub accept: Option<HandshakeAccept>,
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
    pub record: Option<RecordInfo>,
}

impl ClientSummary {
    /// The process exit status this summary calls for.
    pub fn exit_code(&self) -> i32 {
        match self.handshake {
            HandshakeOutcome::Accepted if self.stop_reason == "server lost" => 4,
            HandshakeOutcome::Accepted => 0,
            HandshakeOutcome::Refused => 3,
            HandshakeOutcome::NoServer => 4,
        }
    }

    /// The session's end: the loop's last snapshot and timing, the
    /// slave-state stream as the subscriber saw it.
    pub fn ended(
        &mut self,
        stop_reason: String,
        snap: &ClientSnapshot,
        timing: LoopTimingSummary,
        link: LinkSummary,
        master_states_sent: u64,
    ) {
        self.stop_reason = stop_reason;
        self.master_rate_hz = (snap.t_s > 0.0).then(|| (snap.ticks - 1) as f64 / snap.t_s);
        self.master_loop = Some(timing);
        self.link_rate_to_master_hz = snap.slave_rate_hz();
        self.rtt_p50_us = link.rtt_p50_s.map(|r| r * 1e6);
        self.rtt_p99_us = link.rtt_p99_s.map(|r| r * 1e6);
        self.link_to_master = link;
        self.master_states_sent = master_states_sent;
        self.server_state_final = snap.server_state.map(|s| s.to_string());
        self.server_hold_cause_final = snap.hold_cause;
        self.puncture_felt_s = snap.puncture_felt_s;
        self.task_done = snap.task_done;
        self.refused_samples = snap.refused_samples;
    }

    /// Nothing happened yet: no server, no session.
    pub fn empty(args: &Args, cfg_name: &str, driver: &str) -> Self {
        ClientSummary {
            client_id: args.client_id.clone(),
            rig: args.rig.clone(),
            config: cfg_name.to_string(),
            driver: driver.to_string(),
            handshake: HandshakeOutcome::NoServer,
            refusal: None,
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
            record: None,
        }
    }
}

/// Flush and close the record file, if there is one.
pub fn finish_record(recorder: Option<Recorder<Row>>) -> anyhow::Result<Option<RecordInfo>> {
    let Some(r) = recorder else {
        return Ok(None);
    };
    let s = r.finish()?;
    Ok(Some(RecordInfo {
        path: s.path,
        rows_written: s.rows_written,
        rows_dropped: s.rows_dropped,
    }))
}

/// The summary as text, for a person.
pub fn print_text(s: &ClientSummary) {
    println!(
        "teleop-client summary (client {}, rig {}, {}, driver {})",
        s.client_id, s.rig, s.config, s.driver
    );
    match (&s.handshake, &s.accept) {
        (HandshakeOutcome::Accepted, Some(a)) => println!(
            "  handshake: accepted, T = {:.3} ms certified, eta_min = {:.4} (probes: rtt p50 {} p99 {})",
            a.certified_delay_s * 1e3,
            a.eta_min,
            opt(s.probe_rtt_p50_s, 1e6, "us"),
            opt(s.probe_rtt_p99_s, 1e6, "us")
        ),
        (HandshakeOutcome::Refused, _) => println!(
            "  handshake: REFUSED: {}",
            s.refusal.as_deref().unwrap_or("?")
        ),
        _ => println!(
            "  handshake: no server: {}",
            s.refusal.as_deref().unwrap_or("?")
        ),
    }
    if s.handshake != HandshakeOutcome::Accepted {
        return;
    }
    println!(
        "  stopped by: {}; server state at the end: {}{}",
        s.stop_reason,
        s.server_state_final.as_deref().unwrap_or("-"),
        s.server_hold_cause_final
            .map_or(String::new(), |c| format!(" ({c})"))
    );
    println!(
        "  sessions accepted: {}; hold commands: {} sent, {} applied",
        s.sessions_accepted, s.hold_commands, s.hold_commands_applied
    );
    if let Some(t) = &s.master_loop {
        println!("{}", loop_line("master", s.master_rate_hz, t));
    }
    println!(
        "{}",
        link_line("slave->master", s.link_rate_to_master_hz, &s.link_to_master)
    );
    println!(
        "  master states sent: {}; operator felt the puncture: {}",
        s.master_states_sent,
        opt(s.puncture_felt_s, 1.0, "s")
    );
    if let Some(r) = &s.record {
        println!(
            "  record: {} ({} rows, {} dropped)",
            r.path.display(),
            r.rows_written,
            r.rows_dropped
        );
    }
}
