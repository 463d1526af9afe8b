//! The server's exit summary: how it is built from what the tasks and the
//! loop leave behind, and the text for a person. The types are data in
//! [`teleop_common::report`], where the demo and the tests read them too.

use crate::shared::{lock, Shared};
use crate::slave_loop::FinalReport;
use std::io::{self, Write};
use std::sync::atomic::Ordering;
use teleop_common::protocol::link::LoopTimingSummary;
pub use teleop_common::report::{
    HandshakeCounts, ModelOrigin, RecordInfo, Rejected, ServerSummary, SessionRecord,
};
use teleop_net::summary_text::{link_line, loop_line, opt, passivity_line, record_line};

/// What the wiring hands over at the end, beside the shared state (whose
/// `latest` holds the loop's last snapshot by then).
pub struct Ending {
    pub cfg_name: String,
    pub model_origin: ModelOrigin,
    /// Why the server stopped: "SIGINT", "SIGTERM", "duration", "loop ended".
    pub stop_reason: String,
    /// The loop's final report (None if it never sent one).
    pub fin: Option<FinalReport>,
    /// The loop thread's timing, from its join.
    pub timing: LoopTimingSummary,
    pub slave_states_sent: u64,
    pub record: Option<RecordInfo>,
    /// The loop's panic, if it had one (its safe stop ran).
    pub loop_panic: Option<String>,
}

/// The summary from the shared state and the loop's ending.
pub fn build(sh: &Shared, end: Ending) -> ServerSummary {
    let Ending {
        cfg_name,
        model_origin,
        stop_reason,
        fin,
        timing,
        slave_states_sent,
        record,
        loop_panic,
    } = end;
    let last = *lock(&sh.latest);
    let link = sh.subscriber.summary(sh.clock.now_s());
    let counts = lock(&sh.counts).clone();
    let sessions = lock(&sh.sessions).clone();
    ServerSummary {
        rig: sh.keys.rig().to_string(),
        config: cfg_name,
        driver: sh.driver.clone(),
        model: model_origin,
        stop_reason,
        state_final: last.map_or("idle".into(), |s| s.state.to_string()),
        hold_cause_final: last.and_then(|s| s.cause),
        handshakes: counts.clone(),
        sessions,
        holds: fin.as_ref().map(|f| f.holds.clone()).unwrap_or_default(),
        slave_rate_hz: fin
            .as_ref()
            .filter(|f| f.elapsed_s > 0.0)
            .map(|f| (f.ticks - 1) as f64 / f.elapsed_s),
        slave_loop: timing,
        link_rate_to_slave_hz: last.and_then(|s| s.session.master_rate_hz()),
        link_to_slave: link.clone(),
        slave_states_sent,
        rejected: Rejected {
            master_state: link.rejected,
            master_state_foreign: link.foreign,
            session_queries: counts.bad_requests,
            probe_queries: sh.bad_probes.load(Ordering::Relaxed),
            master_state_forged: link.forged,
            master_state_too_far_ahead: link.too_far_ahead,
            master_state_duplicate: link.duplicate,
            commands_forged: sh.commands_forged.load(Ordering::Relaxed),
            commands_replayed: sh.commands_replayed.load(Ordering::Relaxed),
            refused_samples: last.map_or(0, |s| s.refused_samples),
        },
        engaged_at_s: last.and_then(|s| s.session.engaged_at_s),
        tracking_rms_nm: last
            .and_then(|s| s.session.tracking_rms_m())
            .map(|m| m * 1e9),
        peak_force_n: last.and_then(|s| s.session.peak_force_n()),
        puncture_time_s: last.and_then(|s| s.session.puncture_after_engagement_s()),
        ramped_down: fin.as_ref().is_some_and(|f| f.ramped_down),
        hold_alarms: last.map_or(0, |s| s.hold_alarms),
        passivity: last.and_then(|s| s.passivity),
        loop_panic,
        record,
    }
}

/// The summary as text, for a person.
pub fn print_text(s: &ServerSummary, out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "teleop-server summary (rig {}, {}, driver {})",
        s.rig, s.config, s.driver
    )?;
    writeln!(
        out,
        "  stopped by: {}; final state: {}{}",
        s.stop_reason,
        s.state_final,
        s.hold_cause_final
            .map_or(String::new(), |c| format!(" ({c})"))
    )?;
    writeln!(
        out,
        "  handshakes: {} accepted, {} refused ({} unusable requests), {} repeats of an \
         accepted request answered again",
        s.handshakes.accepted,
        s.handshakes.refused,
        s.handshakes.bad_requests,
        s.handshakes.repeated
    )?;
    if let Some(r) = &s.handshakes.last_refusal {
        writeln!(out, "  last refusal: {r}")?;
    }
    for h in &s.holds {
        writeln!(
            out,
            "  hold at {:.3} s: {}{}",
            h.at_s,
            h.cause.map_or("?".to_string(), |c| c.to_string()),
            h.since_last_master_s.map_or(String::new(), |d| format!(
                " ({:.1} ms after the last master message)",
                d * 1e3
            ))
        )?;
    }
    writeln!(
        out,
        "{}",
        loop_line("slave", s.slave_rate_hz, &s.slave_loop)
    )?;
    writeln!(
        out,
        "{}",
        link_line("master->slave", s.link_rate_to_slave_hz, &s.link_to_slave)
    )?;
    writeln!(
        out,
        "  session: tracking rms {}, peak |Fe| {}, puncture {}",
        opt(s.tracking_rms_nm, 1.0, "nm"),
        opt(s.peak_force_n, 1e3, "mN"),
        opt(s.puncture_time_s, 1.0, "s after engagement")
    )?;
    writeln!(
        out,
        "  rejected payloads: master_state {}, session {}, probe {}; refused samples {}",
        s.rejected.master_state,
        s.rejected.session_queries,
        s.rejected.probe_queries,
        s.rejected.refused_samples
    )?;
    if let Some(p) = &s.passivity {
        writeln!(out, "{}", passivity_line(p))?;
    }
    if let Some(r) = &s.record {
        writeln!(out, "{}", record_line(r))?;
    }
    writeln!(
        out,
        "  stage ramped down: {}",
        if s.ramped_down { "yes" } else { "NO" }
    )?;
    Ok(())
}
