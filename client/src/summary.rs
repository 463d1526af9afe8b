//! The client's exit summary: what the session's end puts in it, and the
//! text for a person. The types (and the exit status a summary calls for)
//! are data in [`teleop_common::report`], where the demo and the tests read
//! them too.

use crate::master_loop::ClientSnapshot;
use std::io::{self, Write};
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::{HoldCause, ServerState};
pub use teleop_common::report::{ClientSummary, HandshakeOutcome, RecordInfo};
use teleop_net::summary_text::{link_line, loop_line, opt, passivity_line, record_line};

/// The session's end into the summary: the loop's last snapshot and
/// timing, the slave-state stream as the subscriber saw it.
pub fn ended(
    s: &mut ClientSummary,
    stop_reason: String,
    snap: &ClientSnapshot,
    timing: LoopTimingSummary,
    link: LinkSummary,
    master_states_sent: u64,
) {
    s.stop_reason = stop_reason;
    s.master_rate_hz = (snap.t_s > 0.0).then(|| (snap.ticks - 1) as f64 / snap.t_s);
    s.master_loop = Some(timing);
    s.link_rate_to_master_hz = snap.slave_rate_hz();
    s.rtt_p50_us = link.rtt_p50_s.map(|r| r * 1e6);
    s.rtt_p99_us = link.rtt_p99_s.map(|r| r * 1e6);
    s.link_to_master = link;
    s.master_states_sent = master_states_sent;
    s.server_state_final = snap.server_state.map(|s| s.to_string());
    s.server_hold_cause_final = snap.hold_cause;
    s.puncture_felt_s = snap.puncture_felt_s;
    s.task_done = snap.task_done;
    s.refused_samples = snap.refused_samples;
    s.passivity = snap.passivity;
    s.ended_held = ended_held(snap);
}

/// Whether the last session ended held by a fault or with its link lost,
/// in words: then the task did not run on a following stage, and the exit
/// status says so (5). A hold the operator asked for, or the stop's own,
/// is not a fault.
pub fn ended_held(snap: &ClientSnapshot) -> Option<String> {
    if let Some(lost) = &snap.link_lost {
        return Some(format!("LINK LOST: {}", lost.why()));
    }
    match (snap.server_state, snap.hold_cause) {
        (Some(ServerState::Hold), Some(HoldCause::OperatorRequest | HoldCause::Shutdown)) => None,
        (Some(ServerState::Hold), cause) => Some(format!(
            "the server held the stage: {}",
            cause.map_or_else(|| "cause unknown".to_string(), |c| c.to_string())
        )),
        _ => None,
    }
}

/// The summary as text, for a person.
pub fn print_text(s: &ClientSummary, out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "teleop-client summary (client {}, rig {}, {}, driver {})",
        s.client_id, s.rig, s.config, s.driver
    )?;
    match (&s.handshake, &s.accept) {
        (HandshakeOutcome::Accepted, Some(a)) => writeln!(
            out,
            "  handshake: accepted, T = {:.3} ms certified, eta_min = {:.4} (probes: rtt p50 {} p99 {})",
            a.certified_delay_s * 1e3,
            a.eta_min,
            opt(s.probe_rtt_p50_s, 1e6, "us"),
            opt(s.probe_rtt_p99_s, 1e6, "us")
        )
        .and_then(|()| writeln!(out, "  guarantee: {}", a.guarantee_text()))?,
        (HandshakeOutcome::Refused, _) => writeln!(
            out,
            "  handshake: REFUSED: {}",
            s.refusal
                .as_deref()
                .map_or("?", |r| r.strip_prefix("refused: ").unwrap_or(r))
        )?,
        _ => writeln!(
            out,
            "  handshake: no server: {}",
            s.refusal.as_deref().unwrap_or("?")
        )?,
    }
    if s.handshake != HandshakeOutcome::Accepted {
        return Ok(());
    }
    writeln!(
        out,
        "  stopped by: {}; server state at the end: {}{}",
        s.stop_reason,
        s.server_state_final.as_deref().unwrap_or("-"),
        s.server_hold_cause_final
            .map_or(String::new(), |c| format!(" ({c})"))
    )?;
    writeln!(
        out,
        "  sessions accepted: {}; hold commands: {} sent, {} applied",
        s.sessions_accepted, s.hold_commands, s.hold_commands_applied
    )?;
    if let Some(t) = &s.master_loop {
        writeln!(out, "{}", loop_line("master", s.master_rate_hz, t))?;
    }
    writeln!(
        out,
        "{}",
        link_line("slave->master", s.link_rate_to_master_hz, &s.link_to_master)
    )?;
    writeln!(
        out,
        "  master states sent: {}; operator felt the puncture: {}",
        s.master_states_sent,
        opt(s.puncture_felt_s, 1.0, "s")
    )?;
    if let Some(l) = &s.link_lost {
        writeln!(
            out,
            "  slave stream lost in {} session(s); last: {l}",
            s.link_losses
        )?;
    }
    if let Some(p) = &s.passivity {
        writeln!(out, "{}", passivity_line(p))?;
    }
    if let Some(r) = &s.record {
        writeln!(out, "{}", record_line(r))?;
    }
    if let Some(h) = &s.ended_held {
        writeln!(
            out,
            "  the session ENDED HELD ({h}): the task did not run on a following stage (exit 5)"
        )?;
    }
    Ok(())
}
