//! The demo's summary: typed, from the two sites' typed summaries and what
//! the demo knows about the link it made; as text for a person, and as the
//! one JSON document of `--json` (`teleop-sim delay-effects` reads it too).

use super::delay_agrees;
use serde::{Deserialize, Serialize};
use std::io::{self, Write};
use std::path::Path;
use teleop_common::protocol::link::LoopTimingSummary;
use teleop_common::report::{ClientSummary, HandshakeOutcome, HoldEvent, ServerSummary};
use teleop_sim::record::read_csv;
use teleop_sim::relay::{LinkParams, Proto, RelayStats};
use teleop_sim::transparency::{session_metrics, SessionMetrics};

/// Accepted, or not (refused, or no server answered).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Handshake {
    Accepted,
    Refused,
}

/// A delay step the relay applied.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AppliedStep {
    /// Seconds after the client started.
    pub at_s: f64,
    pub t1_s: f64,
    pub t2_s: f64,
}

/// What the demo knows about the link it made.
pub struct LinkReport {
    /// The relay's starting settings (all zero without a relay).
    pub configured: LinkParams,
    pub proto: Proto,
    pub steps: Vec<AppliedStep>,
    /// The relay's final counters (None without a relay).
    pub relay: Option<RelayStats>,
}

/// The configured and measured delays. The one-way figures are the medians
/// of what each receiver measured from the wall-clock stamps; the round
/// trip is the client's median from the header echoes (DESIGN §8).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DelayFigures {
    pub link_proto: Proto,
    pub t1_configured_s: f64,
    pub t2_configured_s: f64,
    pub jitter_configured_s: f64,
    pub loss_configured: f64,
    pub t1_measured_s: Option<f64>,
    pub t2_measured_s: Option<f64>,
    pub t1_measured_p99_s: Option<f64>,
    pub t2_measured_p99_s: Option<f64>,
    pub rtt_measured_s: Option<f64>,
    pub rtt_measured_p99_s: Option<f64>,
    /// Both measured one-way delays within 5 % or 1 ms of the configured
    /// ones; None when there is no verdict (delay steps, jitter, no figure).
    pub delays_agree: Option<bool>,
    pub lost_to_slave: Option<u64>,
    pub lost_to_master: u64,
    pub delay_steps: Vec<AppliedStep>,
    pub relay: Option<RelayStats>,
}

/// Position and force tracking and the operator's feel, from the records.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transparency {
    #[serde(flatten)]
    pub metrics: SessionMetrics,
    /// `force_error_rms_n` in percent of the scaled peak force.
    pub force_error_rms_pct: Option<f64>,
}

/// The demo's summary. Server figures are None when the server left no
/// summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoSummary {
    pub handshake: Handshake,
    /// Why not, when not accepted.
    pub refusal: Option<String>,
    pub config: String,
    pub duration_s: f64,
    pub certified_delay_s: Option<f64>,
    pub eta_min: Option<f64>,
    pub slave_rate_hz: Option<f64>,
    pub master_rate_hz: Option<f64>,
    pub link_rate_to_slave_hz: Option<f64>,
    pub link_rate_to_master_hz: Option<f64>,
    pub rtt_p50_us: Option<f64>,
    pub rtt_p99_us: Option<f64>,
    pub slave_period_p99_us: Option<f64>,
    pub master_period_p99_us: Option<f64>,
    pub slave_period_p999_us: Option<f64>,
    pub master_period_p999_us: Option<f64>,
    pub slave_period_max_us: Option<f64>,
    pub master_period_max_us: Option<f64>,
    pub slave_overruns: Option<u64>,
    pub master_overruns: Option<u64>,
    pub slave_missed_ticks: Option<u64>,
    pub master_missed_ticks: Option<u64>,
    pub tracking_rms_nm: Option<f64>,
    pub server_engaged_at_s: Option<f64>,
    pub peak_force_n: Option<f64>,
    pub puncture_time_s: Option<f64>,
    pub puncture_felt_s: Option<f64>,
    /// The server's state as the client last saw it, at the end of the
    /// session (the server then holds, and stops when the demo ends it).
    pub server_state_final: Option<String>,
    pub server_holds: Option<Vec<HoldEvent>>,
    pub server_ramped_down: Option<bool>,
    pub out_dir: String,
    pub plots: Vec<String>,
    #[serde(flatten)]
    pub delays: DelayFigures,
    pub transparency: Option<Transparency>,
}

impl DemoSummary {
    pub fn accepted(&self) -> bool {
        self.handshake == Handshake::Accepted
    }
}

/// Position and force tracking and the operator's feel, from the records
/// (`teleop_sim::transparency`).
pub fn transparency_of(
    server_csv: &Path,
    client_csv: &Path,
    kp: f64,
    kf: f64,
) -> anyhow::Result<Transparency> {
    let metrics = session_metrics(&read_csv(server_csv)?, &read_csv(client_csv)?, kp, kf)?;
    Ok(Transparency {
        metrics,
        force_error_rms_pct: metrics.force_error_rms_pct(),
    })
}

fn delay_figures(l: LinkReport, c: &ClientSummary, s: Option<&ServerSummary>) -> DelayFigures {
    let p = l.configured;
    let to_slave = s.map(|s| &s.link_to_slave);
    let to_master = &c.link_to_master;
    let t1_measured = to_slave.and_then(|k| k.one_way_p50_s);
    let t2_measured = to_master.one_way_p50_s;
    // With delay steps the medians mix several settings: no verdict. With
    // jitter neither: order is kept, so a message waits for the one before
    // it and the median delay lies above the configured one.
    let delays_agree = if l.steps.is_empty() && p.jitter_s == 0.0 {
        match (t1_measured, t2_measured) {
            (Some(m1), Some(m2)) => Some(delay_agrees(p.t1_s, m1) && delay_agrees(p.t2_s, m2)),
            _ => None,
        }
    } else {
        None
    };
    DelayFigures {
        link_proto: l.proto,
        t1_configured_s: p.t1_s,
        t2_configured_s: p.t2_s,
        jitter_configured_s: p.jitter_s,
        loss_configured: p.loss,
        t1_measured_s: t1_measured,
        t2_measured_s: t2_measured,
        t1_measured_p99_s: to_slave.and_then(|k| k.one_way_p99_s),
        t2_measured_p99_s: to_master.one_way_p99_s,
        rtt_measured_s: to_master.rtt_p50_s,
        rtt_measured_p99_s: to_master.rtt_p99_s,
        delays_agree,
        lost_to_slave: to_slave.map(|k| k.lost),
        lost_to_master: to_master.lost,
        delay_steps: l.steps,
        relay: l.relay,
    }
}

/// Everything the summary is made of.
pub struct Parts<'a> {
    pub config: String,
    pub duration_s: f64,
    pub out_dir: &'a Path,
    pub client: &'a ClientSummary,
    pub server: Option<&'a ServerSummary>,
    pub link: LinkReport,
    pub plots: Vec<String>,
    pub transparency: Option<Transparency>,
}

/// The demo's summary from its parts.
pub fn summarise(p: Parts) -> DemoSummary {
    let (c, s) = (p.client, p.server);
    let accepted = c.handshake == HandshakeOutcome::Accepted;
    let us = |v: Option<f64>| v.map(|x| x * 1e6);
    let slave_loop = s.map(|s| &s.slave_loop);
    let master_loop = c.master_loop.as_ref();
    let sl = |f: fn(&LoopTimingSummary) -> Option<f64>| us(slave_loop.and_then(f));
    let ml = |f: fn(&LoopTimingSummary) -> Option<f64>| us(master_loop.and_then(f));
    DemoSummary {
        handshake: if accepted {
            Handshake::Accepted
        } else {
            Handshake::Refused
        },
        refusal: if accepted { None } else { c.refusal.clone() },
        config: p.config,
        duration_s: p.duration_s,
        certified_delay_s: c.accept.as_ref().map(|a| a.certified_delay_s),
        eta_min: c.accept.as_ref().map(|a| a.eta_min),
        slave_rate_hz: s.and_then(|s| s.slave_rate_hz),
        master_rate_hz: c.master_rate_hz,
        link_rate_to_slave_hz: s.and_then(|s| s.link_rate_to_slave_hz),
        link_rate_to_master_hz: c.link_rate_to_master_hz,
        rtt_p50_us: c.rtt_p50_us,
        rtt_p99_us: c.rtt_p99_us,
        slave_period_p99_us: sl(|t| t.period_p99_s),
        master_period_p99_us: ml(|t| t.period_p99_s),
        slave_period_p999_us: sl(|t| t.period_p999_s),
        master_period_p999_us: ml(|t| t.period_p999_s),
        slave_period_max_us: sl(|t| t.period_max_s),
        master_period_max_us: ml(|t| t.period_max_s),
        slave_overruns: slave_loop.map(|t| t.overruns),
        master_overruns: master_loop.map(|t| t.overruns),
        slave_missed_ticks: slave_loop.map(|t| t.missed_ticks),
        master_missed_ticks: master_loop.map(|t| t.missed_ticks),
        tracking_rms_nm: s.and_then(|s| s.tracking_rms_nm),
        server_engaged_at_s: s.and_then(|s| s.engaged_at_s),
        peak_force_n: s.and_then(|s| s.peak_force_n),
        puncture_time_s: s.and_then(|s| s.puncture_time_s),
        puncture_felt_s: c.puncture_felt_s,
        server_state_final: c.server_state_final.clone(),
        server_holds: s.map(|s| s.holds.clone()),
        server_ramped_down: s.map(|s| s.ramped_down),
        out_dir: p.out_dir.display().to_string(),
        plots: p.plots,
        delays: delay_figures(p.link, c, s),
        transparency: p.transparency,
    }
}

/// `x * scale` with `digits` decimals and the unit, or "-".
fn num(v: Option<f64>, scale: f64, unit: &str, digits: usize) -> String {
    v.map_or("-".to_string(), |x| {
        format!("{:.*} {unit}", digits, x * scale)
            .trim_end()
            .to_string()
    })
}

fn count(v: Option<u64>) -> String {
    v.map_or("-".to_string(), |n| n.to_string())
}

/// The summary as text, for a person.
pub fn print_text(v: &DemoSummary, out: &mut dyn Write) -> io::Result<()> {
    writeln!(out, "demo summary ({}, {:?} s)", v.config, v.duration_s)?;
    if !v.accepted() {
        return writeln!(
            out,
            "  handshake: REFUSED: {}",
            v.refusal.as_deref().unwrap_or("(no reason given)")
        );
    }
    writeln!(
        out,
        "  handshake: accepted, certified round trip T = {}, eta_min = {}",
        num(v.certified_delay_s, 1e3, "ms", 3),
        num(v.eta_min, 1.0, "", 4)
    )?;
    writeln!(
        out,
        "  loops: slave {} (period p99 {}, {} overruns), master {} (period p99 {}, {} overruns)",
        num(v.slave_rate_hz, 1.0, "Hz", 1),
        num(v.slave_period_p99_us, 1.0, "us", 1),
        count(v.slave_overruns),
        num(v.master_rate_hz, 1.0, "Hz", 1),
        num(v.master_period_p99_us, 1.0, "us", 1),
        count(v.master_overruns)
    )?;
    writeln!(
        out,
        "  fresh states taken by the loops: master->slave {}, slave->master {}; round trip p50 {} p99 {}",
        num(v.link_rate_to_slave_hz, 1.0, "Hz", 1),
        num(v.link_rate_to_master_hz, 1.0, "Hz", 1),
        num(v.rtt_p50_us, 1.0, "us", 0),
        num(v.rtt_p99_us, 1.0, "us", 0)
    )?;
    let d = &v.delays;
    writeln!(
        out,
        "  delays ({}): configured t1 {} t2 {} (jitter {}, loss {:?}); measured t1 {} t2 {}, round trip {}{}",
        d.link_proto,
        num(Some(d.t1_configured_s), 1e3, "ms", 3),
        num(Some(d.t2_configured_s), 1e3, "ms", 3),
        num(Some(d.jitter_configured_s), 1e3, "ms", 3),
        d.loss_configured,
        num(d.t1_measured_s, 1e3, "ms", 3),
        num(d.t2_measured_s, 1e3, "ms", 3),
        num(d.rtt_measured_s, 1e3, "ms", 3),
        match d.delays_agree {
            Some(true) => "; they agree (within 5 % or 1 ms)",
            Some(false) => "; they DO NOT agree within 5 % or 1 ms",
            None => "",
        }
    )?;
    for st in &d.delay_steps {
        writeln!(
            out,
            "  delay step at {:.2} s: t1 {:?} s, t2 {:?} s",
            st.at_s, st.t1_s, st.t2_s
        )?;
    }
    for h in v.server_holds.iter().flatten() {
        writeln!(
            out,
            "  server hold at {:.3} s: {}{}",
            h.at_s,
            h.cause.map_or("?".to_string(), |c| c.to_string()),
            h.since_last_master_s.map_or(String::new(), |d| format!(
                " ({:.1} ms after the last master message)",
                d * 1e3
            ))
        )?;
    }
    if let Some(t) = &v.transparency {
        let m = &t.metrics;
        writeln!(
            out,
            "  transparency: master-slave position error rms {} (max {}), force at the handle off by {} rms ({} % of peak), felt the puncture {} late, at {} of the peak force, needle went on {} after it",
            num(m.position_error_rms_m, 1e6, "um", 3),
            num(m.position_error_max_m, 1e6, "um", 3),
            num(m.force_error_rms_n, 1e3, "mN", 2),
            t.force_error_rms_pct.map_or("-".into(), |x| format!("{x:.1}")),
            num(m.felt_puncture_lag_s, 1e3, "ms", 1),
            m.felt_peak_ratio.map_or("-".into(), |x| format!("{:.0} %", 100.0 * x)),
            num(m.overshoot_after_puncture_m, 1e6, "um", 3),
        )?;
    }
    writeln!(
        out,
        "  tracking error rms {}, peak cell force {}",
        num(v.tracking_rms_nm, 1.0, "nm", 1),
        num(v.peak_force_n, 1e3, "mN", 3)
    )?;
    writeln!(
        out,
        "  puncture: {} after engagement (the operator felt it at {})",
        num(v.puncture_time_s, 1.0, "s", 3),
        num(v.puncture_felt_s, 1.0, "s", 3)
    )?;
    writeln!(
        out,
        "  server state at the end of the session: {}",
        v.server_state_final.as_deref().unwrap_or("-")
    )?;
    for p in &v.plots {
        writeln!(out, "  plot: {p}")?;
    }
    Ok(())
}
