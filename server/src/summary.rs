//! The server's exit summary: its types, how it is built from what the
//! tasks and the loop leave behind, and the text for a person.

use crate::model::ModelOrigin;
use crate::shared::{lock, Shared};
use crate::slave_loop::{FinalReport, HoldEvent};
use serde::Serialize;
use std::path::PathBuf;
use std::sync::atomic::Ordering;
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::HoldCause;
use teleop_common::record::Row;
use teleop_net::record::Recorder;
use teleop_net::summary_text::{link_line, loop_line, opt};

/// One accepted session, for the summary.
#[derive(Debug, Clone, Serialize)]
pub struct SessionRecord {
    pub client_id: String,
    pub token: u64,
    pub certified_delay_s: f64,
    pub eta_min: f64,
    pub client_rtt_p99_s: Option<f64>,
    pub server_rtt_p99_s: Option<f64>,
    pub unstable_override: bool,
}

/// Handshake counters.
#[derive(Debug, Clone, Default, Serialize)]
pub struct HandshakeCounts {
    pub accepted: u64,
    pub refused: u64,
    /// Requests that did not decode or validate (also counted as refused).
    pub bad_requests: u64,
    /// The last refusal, in words.
    pub last_refusal: Option<String>,
}

/// Payloads that were counted and ignored.
#[derive(Debug, Clone, Default, Serialize)]
pub struct Rejected {
    /// Master-state payloads that did not decode or validate.
    pub master_state: u64,
    /// Valid master states of another session.
    pub master_state_foreign: u64,
    /// Handshake queries that did not decode or validate.
    pub session_queries: u64,
    /// Probe queries that did not decode.
    pub probe_queries: u64,
    /// Loop samples whose inputs the controller refused (NaN, inf).
    pub refused_samples: u64,
}

/// The record file's fate.
#[derive(Debug, Clone, Serialize)]
pub struct RecordInfo {
    pub path: PathBuf,
    pub rows_written: u64,
    pub rows_dropped: u64,
}

/// The exit summary (printed as text, or as JSON with --json). Times are
/// loop time: seconds since the loop's first tick.
#[derive(Debug, Clone, Serialize)]
pub struct ServerSummary {
    pub rig: String,
    pub config: String,
    /// The stage driver's name (`StageDriver::name`).
    pub driver: String,
    pub model: ModelOrigin,
    /// Why the server stopped: "SIGINT", "SIGTERM", "duration", "loop ended".
    pub stop_reason: String,
    pub state_final: String,
    pub hold_cause_final: Option<HoldCause>,
    pub handshakes: HandshakeCounts,
    pub sessions: Vec<SessionRecord>,
    pub holds: Vec<HoldEvent>,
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
    /// The stage reached the safe position and 0 V before the loop ended.
    pub ramped_down: bool,
    pub record: Option<RecordInfo>,
}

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
            refused_samples: last.map_or(0, |s| s.refused_samples),
        },
        engaged_at_s: last.and_then(|s| s.session.engaged_at_s),
        tracking_rms_nm: last
            .and_then(|s| s.session.tracking_rms_m())
            .map(|m| m * 1e9),
        peak_force_n: last
            .filter(|s| s.session.engaged_samples > 0)
            .map(|s| s.session.peak_force_n),
        puncture_time_s: last
            .and_then(|s| Some(s.session.puncture_at_s? - s.session.engaged_at_s?)),
        ramped_down: fin.as_ref().is_some_and(|f| f.ramped_down),
        record,
    }
}

/// The summary as text, for a person.
pub fn print_text(s: &ServerSummary) {
    println!(
        "teleop-server summary (rig {}, {}, driver {})",
        s.rig, s.config, s.driver
    );
    println!(
        "  stopped by: {}; final state: {}{}",
        s.stop_reason,
        s.state_final,
        s.hold_cause_final
            .map_or(String::new(), |c| format!(" ({c})"))
    );
    println!(
        "  handshakes: {} accepted, {} refused ({} unusable requests)",
        s.handshakes.accepted, s.handshakes.refused, s.handshakes.bad_requests
    );
    if let Some(r) = &s.handshakes.last_refusal {
        println!("  last refusal: {r}");
    }
    for h in &s.holds {
        println!(
            "  hold at {:.3} s: {}{}",
            h.at_s,
            h.cause.map_or("?".to_string(), |c| c.to_string()),
            h.since_last_master_s.map_or(String::new(), |d| format!(
                " ({:.1} ms after the last master message)",
                d * 1e3
            ))
        );
    }
    println!("{}", loop_line("slave", s.slave_rate_hz, &s.slave_loop));
    println!(
        "{}",
        link_line("master->slave", s.link_rate_to_slave_hz, &s.link_to_slave)
    );
    println!(
        "  session: tracking rms {}, peak |Fe| {}, puncture {}",
        opt(s.tracking_rms_nm, 1.0, "nm"),
        opt(s.peak_force_n, 1e3, "mN"),
        opt(s.puncture_time_s, 1.0, "s after engagement")
    );
    println!(
        "  rejected payloads: master_state {}, session {}, probe {}; refused samples {}",
        s.rejected.master_state,
        s.rejected.session_queries,
        s.rejected.probe_queries,
        s.rejected.refused_samples
    );
    if let Some(r) = &s.record {
        println!(
            "  record: {} ({} rows, {} dropped)",
            r.path.display(),
            r.rows_written,
            r.rows_dropped
        );
    }
    println!(
        "  stage ramped down: {}",
        if s.ramped_down { "yes" } else { "NO" }
    );
}
