//! The demo's summary: typed, from the two sites' typed summaries and what
//! the demo knows about the link it made; as text for a person, and as the
//! one JSON document of `--json` (`teleop-sim delay-effects` reads it too).

use super::delay_agrees;
use serde::{Deserialize, Serialize};
use std::io::{self, Write};
use std::path::Path;
use teleop_common::control::passivity::PassivityState;
use teleop_common::protocol::link::LoopTimingSummary;
use teleop_common::report::{ClientSummary, HandshakeOutcome, HoldEvent, ServerSummary};
use teleop_sim::record::read_csv;
use teleop_sim::relay::{LinkParams, Proto, RelayStats};
use teleop_sim::runner::summary::PassivitySummary;
use teleop_sim::transparency::{session_metrics, Events, SessionMetrics};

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
    /// The new loss, when the step set one.
    #[serde(default)]
    pub loss: Option<f64>,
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

/// Position and force tracking and the operator's feel, from the records
/// (definitions: docs/SIMULATION.md "Figures"). None where the event a
/// figure needs (contact, puncture) did not happen.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Transparency {
    #[serde(flatten)]
    pub metrics: SessionMetrics,
    /// `force_reflection_rms_n` in % of kf times the peak cell force: the
    /// same definition as `teleop-sim run`'s `force_reflection_rms_pct`.
    pub force_reflection_rms_pct: Option<f64>,
    /// `force_tracking_rms_n` in % of the peak rendered force: the same
    /// definition as `teleop-sim run`'s `force_tracking_rms_pct`.
    pub force_tracking_rms_pct: Option<f64>,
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
    /// The server's: RMS of the strain gauge - the reference while engaged
    /// (`run`'s `tracking_measured_rms_nm`; the live server has no true
    /// position) [nm].
    pub tracking_measured_rms_nm: Option<f64>,
    pub server_engaged_at_s: Option<f64>,
    /// The server's: largest |Fe| the needle load cell read while engaged
    /// (not `run`'s `peak_force_n`, the largest true cell force) [N].
    pub peak_measured_force_n: Option<f64>,
    /// The membrane broke this long after engagement [s]; None: no puncture.
    pub puncture_time_s: Option<f64>,
    /// When the simulated hand felt it [s, the client's time]; None
    /// without a puncture.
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
    /// The passivity layer at the end of the last session (DESIGN §13),
    /// from both sites' summaries, as `run` reports it: each port's
    /// energies, what each controller dissipated, the deficit, the drift
    /// at the end and its largest. Null with `passivity.mode = off`, or
    /// without the server's summary.
    pub passivity: Option<PassivitySummary>,
}

impl DemoSummary {
    pub fn accepted(&self) -> bool {
        self.handshake == Handshake::Accepted
    }
}

/// Position and force tracking and the operator's feel, from the records
/// (`teleop_sim::transparency`); `events`: what the server says happened.
pub fn transparency_of(
    server_csv: &Path,
    client_csv: &Path,
    kp: f64,
    kf: f64,
    events: Events,
) -> anyhow::Result<Transparency> {
    let metrics = session_metrics(
        &read_csv(server_csv)?,
        &read_csv(client_csv)?,
        kp,
        kf,
        events,
    )?;
    Ok(Transparency::of(metrics))
}

impl Transparency {
    pub fn of(metrics: SessionMetrics) -> Transparency {
        Transparency {
            metrics,
            force_reflection_rms_pct: metrics.force_reflection_rms_pct(),
            force_tracking_rms_pct: metrics.force_tracking_rms_pct(),
        }
    }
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
        tracking_measured_rms_nm: s.and_then(|s| s.tracking_rms_nm),
        server_engaged_at_s: s.and_then(|s| s.engaged_at_s),
        peak_measured_force_n: s.and_then(|s| s.peak_force_n),
        puncture_time_s: s.and_then(|s| s.puncture_time_s),
        puncture_felt_s: felt_puncture(s.map(|s| s.puncture_time_s), c.puncture_felt_s),
        server_state_final: c.server_state_final.clone(),
        server_holds: s.map(|s| s.holds.clone()),
        server_ramped_down: s.map(|s| s.ramped_down),
        out_dir: p.out_dir.display().to_string(),
        plots: p.plots,
        delays: delay_figures(p.link, c, s),
        transparency: p.transparency,
        passivity: passivity_of(c.passivity, s.and_then(|s| s.passivity)),
    }
}

/// Both sites' layers together (the client's, the server's); None with the
/// layer off or no server summary.
fn passivity_of(
    master: Option<PassivityState>,
    slave: Option<PassivityState>,
) -> Option<PassivitySummary> {
    PassivitySummary::from_states(master?, slave?)
}

/// The client's felt puncture, unless the server (when it left a summary:
/// `Some`) says the membrane did not break: the simulated hand's drop
/// detector also fires on a fade or a hold, which is no puncture.
fn felt_puncture(
    server_puncture_s: Option<Option<f64>>,
    client_felt_s: Option<f64>,
) -> Option<f64> {
    match server_puncture_s {
        Some(None) => None,
        _ => client_felt_s,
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

/// The transparency figures as text: each only where its event happened.
fn print_transparency(t: &Transparency, out: &mut dyn Write) -> io::Result<()> {
    let m = &t.metrics;
    let pct = |v: Option<f64>| v.map_or("-".to_string(), |x| format!("{x:.1} %"));
    writeln!(
        out,
        "  master-slave position error rms {} (max {})",
        num(m.position_error_rms_m, 1e6, "um", 3),
        num(m.position_error_max_m, 1e6, "um", 3),
    )?;
    if m.force_reflection_rms_n.is_none() && m.force_tracking_rms_n.is_none() {
        writeln!(out, "  force: no contact with the cell in this run")?;
    } else {
        writeln!(
            out,
            "  force reflection (rendered - kf Fe at the slave) rms {} ({} of kf peak Fe); \
             force tracking (Fh - rendered) rms {} ({} of peak rendered)",
            num(m.force_reflection_rms_n, 1e3, "mN", 2),
            pct(t.force_reflection_rms_pct),
            num(m.force_tracking_rms_n, 1e3, "mN", 2),
            pct(t.force_tracking_rms_pct),
        )?;
    }
    // Without a puncture the summary's puncture line says so, once.
    if m.felt_peak_ratio.is_some()
        || m.felt_puncture_lag_s.is_some()
        || m.overshoot_after_puncture_m.is_some()
    {
        writeln!(
            out,
            "  feel: the puncture reached the hand {} late, at {} of the peak force; the needle went on {} after it",
            num(m.felt_puncture_lag_s, 1e3, "ms", 1),
            m.felt_peak_ratio
                .map_or("-".into(), |x| format!("{:.0} %", 100.0 * x)),
            num(m.overshoot_after_puncture_m, 1e6, "um", 3),
        )?;
    }
    Ok(())
}

/// The summary as text, for a person.
pub fn print_text(v: &DemoSummary, out: &mut dyn Write) -> io::Result<()> {
    writeln!(
        out,
        "demo summary ({}, {} s)",
        v.config,
        teleop_common::fmt::num(v.duration_s)
    )?;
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
        "  delays ({}): configured t1 {} t2 {} (jitter {}, loss {}); measured t1 {} t2 {}, round trip {}{}",
        d.link_proto,
        num(Some(d.t1_configured_s), 1e3, "ms", 3),
        num(Some(d.t2_configured_s), 1e3, "ms", 3),
        num(Some(d.jitter_configured_s), 1e3, "ms", 3),
        teleop_common::fmt::num(d.loss_configured),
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
            "  delay step at {:.2} s: t1 {} s, t2 {} s{}",
            st.at_s,
            teleop_common::fmt::num(st.t1_s),
            teleop_common::fmt::num(st.t2_s),
            st.loss.map_or(String::new(), |l| format!(
                ", loss {}",
                teleop_common::fmt::num(l)
            ))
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
        print_transparency(t, out)?;
    }
    writeln!(
        out,
        "  slave tracking (strain gauge - reference) rms {}, peak measured cell force {}",
        num(v.tracking_measured_rms_nm, 1.0, "nm", 1),
        num(v.peak_measured_force_n, 1e3, "mN", 3)
    )?;
    match v.puncture_time_s {
        Some(_) => writeln!(
            out,
            "  puncture: {} after engagement (the operator felt it at {})",
            num(v.puncture_time_s, 1.0, "s", 3),
            num(v.puncture_felt_s, 1.0, "s", 3)
        )?,
        None if v.server_engaged_at_s.is_some() => {
            writeln!(out, "  puncture: no puncture in this run")?
        }
        None => {}
    }
    if let Some(p) = &v.passivity {
        writeln!(
            out,
            "  passivity layer: dissipated {:.3e} J (handle {:.3e} J, needle {:.3e} J), deficit \
             {:.3e} J ({:.2} % of the input {:.3e} J); drift at the end {:.3} um (peak {:.3} um)",
            p.dissipated_j,
            p.master.dissipated_j,
            p.slave.dissipated_j,
            p.deficit_j,
            p.deficit_pct_of_input,
            p.input_j,
            p.drift_final_um,
            p.drift_peak_um
        )?;
    }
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

#[cfg(test)]
mod tests {
    use super::*;
    use teleop_sim::record::Row;
    use teleop_sim::record::STATE_ENGAGED;

    /// Engaged records of 3 s, on one wall clock: the needle presses on the
    /// cell (the force rises to `peak_n`) and the session ends before the
    /// membrane breaks; the handle renders kf Fe, the hand pushes 0.2 N.
    fn records(peak_n: f64) -> (Vec<Row>, Vec<Row>) {
        let (kp, kf) = (40e-6, 25.0);
        let mut srv = Vec::new();
        let mut cli = Vec::new();
        for k in 0..3000 {
            let t = k as f64 * 1e-3;
            let theta = 0.3 * t;
            let fe = peak_n * t / 3.0;
            srv.push(Row {
                t_s: t,
                unix_s: Some(1.8e9 + t),
                master_angle_rad: Some(theta),
                slave_reference_m: Some(kp * theta),
                slave_position_m: Some(kp * theta),
                fe_n: Some(fe),
                state: Some(STATE_ENGAGED),
                ..Row::default()
            });
            cli.push(Row {
                t_s: t,
                unix_s: Some(1.8e9 + t),
                master_angle_rad: Some(theta),
                kf_fe_received_n: Some(kf * fe),
                fh_n: Some(0.2),
                state: Some(STATE_ENGAGED),
                ..Row::default()
            });
        }
        (srv, cli)
    }

    fn summary(transparency: Option<Transparency>, client_felt_s: Option<f64>) -> DemoSummary {
        let mut c = ClientSummary::new("demo-operator", "demo", "preset loopback", "sim");
        c.handshake = HandshakeOutcome::Accepted;
        c.puncture_felt_s = client_felt_s;
        summarise(Parts {
            config: "preset loopback".into(),
            duration_s: 3.0,
            out_dir: Path::new("demo-out"),
            client: &c,
            server: None,
            link: LinkReport {
                configured: LinkParams::default(),
                proto: Proto::Tcp,
                steps: Vec::new(),
                relay: None,
            },
            plots: Vec::new(),
            transparency,
        })
    }

    fn text_of(v: &DemoSummary) -> String {
        let mut out = Vec::new();
        print_text(v, &mut out).unwrap();
        String::from_utf8(out).unwrap()
    }

    #[test]
    fn a_session_without_a_puncture_reports_no_feel() {
        let (srv, cli) = records(2e-3);
        let m = session_metrics(&srv, &cli, 40e-6, 25.0, Events { punctured: false }).unwrap();
        let v = summary(Some(Transparency::of(m)), None);
        let json = serde_json::to_value(&v).unwrap();
        let t = &json["transparency"];
        for key in [
            "felt_peak_ratio",
            "felt_puncture_lag_s",
            "overshoot_after_puncture_m",
        ] {
            assert!(t[key].is_null(), "{key}: {t}");
        }
        // In contact: the force figures apply, under their own names.
        assert!(t["force_reflection_rms_pct"].is_number(), "{t}");
        assert!(t["force_tracking_rms_pct"].is_number(), "{t}");
        assert!(t.get("force_error_rms_pct").is_none(), "{t}");
        let text = text_of(&v);
        assert!(!text.contains("feel:"), "{text}");
        assert!(!text.contains("went on"), "{text}");
        assert!(text.contains("force reflection"), "{text}");
    }

    #[test]
    fn a_session_without_contact_reports_no_force_figures() {
        let (srv, cli) = records(0.0);
        let m = session_metrics(&srv, &cli, 40e-6, 25.0, Events { punctured: false }).unwrap();
        let v = summary(Some(Transparency::of(m)), None);
        let json = serde_json::to_value(&v).unwrap();
        let t = &json["transparency"];
        for key in [
            "force_reflection_rms_n",
            "force_reflection_rms_pct",
            "force_tracking_rms_n",
            "force_tracking_rms_pct",
            "force_peak_scaled_n",
        ] {
            assert!(t[key].is_null(), "{key}: {t}");
        }
        assert!(t["position_error_rms_m"].is_number(), "{t}");
        let text = text_of(&v);
        assert!(text.contains("force: no contact with the cell"), "{text}");
    }

    #[test]
    fn the_layer_is_reported_from_both_sites_and_null_when_off() {
        // Off: null, and no line that could read as a measured 0.
        let v = summary(None, None);
        assert!(serde_json::to_value(&v).unwrap()["passivity"].is_null());
        assert!(!text_of(&v).contains("passivity layer"));
        // On: the handle's and the needle's dissipation add up; the drift
        // is the server's.
        let mut m = PassivityState::default();
        m.figures.own.in_j = 4e-3;
        m.figures.dissipated_j = 1e-5;
        let mut s = m;
        s.figures.own.in_j = 1e-6;
        s.figures.dissipated_j = 2e-5;
        s.drift_m = Some(-0.5e-6);
        s.drift_peak_m = Some(3e-6);
        assert_eq!(passivity_of(Some(m), None), None, "no server summary");
        let p = passivity_of(Some(m), Some(s)).unwrap();
        assert!((p.dissipated_j - 3e-5).abs() < 1e-18, "{p:?}");
        assert!((p.drift_final_um + 0.5).abs() < 1e-9 && (p.drift_peak_um - 3.0).abs() < 1e-9);
        assert!((p.input_j - (4e-3 + 1e-6)).abs() < 1e-15);
    }

    #[test]
    fn the_demo_names_its_figures_as_run_does() {
        let v = serde_json::to_value(summary(None, None)).unwrap();
        assert!(v.get("tracking_measured_rms_nm").is_some(), "{v}");
        assert!(v.get("peak_measured_force_n").is_some(), "{v}");
        // run's `tracking_rms_nm` (true position) and `peak_force_n` (true
        // force) are other definitions: not under those names here.
        assert!(v.get("tracking_rms_nm").is_none(), "{v}");
        assert!(v.get("peak_force_n").is_none(), "{v}");
    }

    #[test]
    fn the_hand_felt_no_puncture_the_server_did_not_see() {
        assert_eq!(felt_puncture(Some(None), Some(4.2)), None);
        assert_eq!(felt_puncture(Some(Some(4.0)), Some(4.2)), Some(4.2));
        // No server summary: the client's word is all there is.
        assert_eq!(felt_puncture(None, Some(4.2)), Some(4.2));
    }
}
