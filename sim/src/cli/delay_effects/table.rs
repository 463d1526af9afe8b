//! The sweep's table (markdown) and its CSV: one row per case, refused and
//! failed cases included.

use super::case::Expect;
use super::{ConfigSource, Outcome};
use std::fmt::Write as _;
use teleop_common::fmt::num;
use teleop_common::protocol::HoldCause;

/// A table cell: the figure, or "-" where it does not apply (the event it
/// needs did not happen, or the session was refused or failed).
fn cell(v: Option<f64>, scale: f64, digits: usize) -> String {
    v.map_or("-".into(), |x| format!("{:.*}", digits, x * scale))
}

/// The handshake as the table says it: accepted, refused (and whether the
/// certificate predicted it), or no session.
fn handshake(o: &Outcome) -> String {
    match (&o.summary, o.expected) {
        (None, _) => "failed".into(),
        (Some(s), _) if s.accepted() => "accepted".into(),
        (Some(_), Expect::Refuse) => "refused (as the certificate predicts)".into(),
        (Some(_), Expect::Either) => "refused (near the gains' tolerance)".into(),
        (Some(_), Expect::Accept) => "REFUSED".into(),
    }
}

/// Table columns: header, value.
type Column = (&'static str, fn(&Outcome) -> String);

const COLUMNS: [Column; 16] = [
    ("case", |o| o.label.clone()),
    ("handshake", handshake),
    ("RTT measured [ms]", |o| {
        cell(o.summary_field(|s| s.delays.rtt_measured_s), 1e3, 1)
    }),
    ("T1 / T2 measured [ms]", |o| {
        format!(
            "{} / {}",
            cell(o.summary_field(|s| s.delays.t1_measured_s), 1e3, 1),
            cell(o.summary_field(|s| s.delays.t2_measured_s), 1e3, 1)
        )
    }),
    ("certified T [ms]", |o| {
        cell(o.summary_field(|s| s.certified_delay_s), 1e3, 1)
    }),
    ("master-slave position error rms [um]", |o| {
        cell(o.tr(|t| t.metrics.position_error_rms_m), 1e6, 2)
    }),
    ("slave tracking (gauge) rms [nm]", |o| {
        cell(o.summary_field(|s| s.tracking_measured_rms_nm), 1.0, 0)
    }),
    ("force reflection rms [% of kf peak Fe]", |o| {
        cell(o.tr(|t| t.force_reflection_rms_pct), 1.0, 1)
    }),
    ("force tracking rms [% of peak rendered]", |o| {
        cell(o.tr(|t| t.force_tracking_rms_pct), 1.0, 1)
    }),
    ("felt puncture lag [ms]", |o| {
        cell(o.tr(|t| t.metrics.felt_puncture_lag_s), 1e3, 1)
    }),
    ("felt / true peak [%]", |o| {
        cell(o.tr(|t| t.metrics.felt_peak_ratio), 100.0, 0)
    }),
    ("needle travel after puncture [um]", |o| {
        cell(o.tr(|t| t.metrics.overshoot_after_puncture_m), 1e6, 2)
    }),
    ("dissipated handle / needle [mJ]", |o| {
        format!(
            "{} / {}",
            cell(
                o.summary_field(|s| Some(s.passivity.as_ref()?.master.dissipated_j)),
                1e3,
                3
            ),
            cell(
                o.summary_field(|s| Some(s.passivity.as_ref()?.slave.dissipated_j)),
                1e3,
                3
            )
        )
    }),
    ("drift at the end / largest [um]", |o| {
        format!(
            "{} / {}",
            cell(
                o.summary_field(|s| Some(s.passivity.as_ref()?.drift_final_um * 1e-6)),
                1e6,
                3
            ),
            cell(
                o.summary_field(|s| Some(s.passivity.as_ref()?.drift_peak_um * 1e-6)),
                1e6,
                2
            )
        )
    }),
    ("states lost to slave / master", |o| match &o.summary {
        None => "-".into(),
        Some(s) => format!(
            "{} / {}",
            s.delays
                .lost_to_slave
                .map_or("-".to_string(), |n| n.to_string()),
            s.delays.lost_to_master
        ),
    }),
    ("holds", |o| {
        if !o.accepted() {
            return "-".into();
        }
        let holds: Vec<String> = o
            .summary
            .iter()
            .flat_map(|s| s.server_holds.iter().flatten())
            .filter_map(|e| e.cause)
            // Every run ends in one of these, after the client's exit: the
            // server sees the peer go (PeerLost), or, when the client's
            // goodbye was late or lost (UDP loss), the demo's SIGTERM
            // (Shutdown) comes first.
            .filter(|c| !matches!(c, HoldCause::PeerLost | HoldCause::Shutdown))
            .map(|c| format!("{c:?}"))
            .collect();
        if holds.is_empty() {
            "none".into()
        } else {
            holds.join(" ")
        }
    }),
];

/// The table, then the failed cases and why.
pub fn markdown(
    outcomes: &[Outcome],
    default_preset: &str,
    source: &ConfigSource,
    duration_s: f64,
) -> String {
    let (sweep_gains, _) = source.label(default_preset);
    let mut s = String::new();
    let _ = writeln!(
        s,
        "Delay effects: {} s injection sessions, loopback through the relay; gains: {sweep_gains} \
         unless the case names its own (\"-\": the figure's event, contact or puncture, did not \
         happen, or the session was refused)\n",
        num(duration_s)
    );
    let _ = writeln!(
        s,
        "| {} |",
        COLUMNS.iter().map(|c| c.0).collect::<Vec<_>>().join(" | ")
    );
    let _ = writeln!(s, "|{}", " --- |".repeat(COLUMNS.len()));
    for o in outcomes {
        let _ = writeln!(
            s,
            "| {} |",
            COLUMNS
                .iter()
                .map(|c| (c.1)(o))
                .collect::<Vec<_>>()
                .join(" | ")
        );
    }
    let failed: Vec<&Outcome> = outcomes.iter().filter(|o| o.failure.is_some()).collect();
    if !failed.is_empty() {
        let _ = writeln!(s, "\nFailed cases:\n");
        for o in failed {
            let _ = writeln!(
                s,
                "- {}: {}",
                o.label,
                o.failure.as_deref().unwrap_or_default()
            );
        }
    }
    s
}

pub fn csv(outcomes: &[Outcome]) -> anyhow::Result<String> {
    let mut w = csv::Writer::from_writer(Vec::new());
    w.write_record([
        "case",
        "gains",
        "passivity",
        "link_proto",
        "t1_configured_s",
        "t2_configured_s",
        "jitter_configured_s",
        "loss_configured",
        "delay_steps",
        "expected",
        "handshake",
        "failure",
        "rtt_measured_s",
        "t1_measured_s",
        "t2_measured_s",
        "certified_delay_s",
        "position_error_rms_m",
        "position_error_max_m",
        "tracking_measured_rms_m",
        "force_reflection_rms_n",
        "force_reflection_rms_pct",
        "force_tracking_rms_n",
        "force_tracking_rms_pct",
        "felt_puncture_lag_s",
        "felt_peak_ratio",
        "overshoot_after_puncture_m",
        "operator_force_peak_n",
        "master_dissipated_j",
        "master_deficit_j",
        "slave_dissipated_j",
        "slave_deficit_j",
        "drift_final_m",
        "drift_peak_m",
    ])?;
    let o2s = |v: Option<f64>| v.map_or(String::new(), |x| x.to_string());
    for o in outcomes {
        let steps: Vec<String> = o
            .delay_steps
            .iter()
            .map(|st| {
                let loss = st.loss.map_or(String::new(), |l| format!(":{l}"));
                format!("{}:{}:{}{loss}", st.at_s, st.t1_s, st.t2_s)
            })
            .collect();
        w.write_record([
            o.label.clone(),
            o.gains.clone(),
            o.passivity.to_string(),
            o.link_proto.to_string(),
            o.t1_s.to_string(),
            o.t2_s.to_string(),
            o.jitter_s.to_string(),
            o.loss.to_string(),
            steps.join(" "),
            serde_json::to_value(o.expected)?
                .as_str()
                .unwrap_or_default()
                .to_string(),
            match &o.summary {
                None => "failed",
                Some(s) if s.accepted() => "accepted",
                Some(_) => "refused",
            }
            .to_string(),
            o.failure.clone().unwrap_or_default(),
            o2s(o.summary_field(|s| s.delays.rtt_measured_s)),
            o2s(o.summary_field(|s| s.delays.t1_measured_s)),
            o2s(o.summary_field(|s| s.delays.t2_measured_s)),
            o2s(o.summary_field(|s| s.certified_delay_s)),
            o2s(o.tr(|t| t.metrics.position_error_rms_m)),
            o2s(o.tr(|t| t.metrics.position_error_max_m)),
            o2s(o.summary_field(|s| s.tracking_measured_rms_nm.map(|x| x * 1e-9))),
            o2s(o.tr(|t| t.metrics.force_reflection_rms_n)),
            o2s(o.tr(|t| t.force_reflection_rms_pct)),
            o2s(o.tr(|t| t.metrics.force_tracking_rms_n)),
            o2s(o.tr(|t| t.force_tracking_rms_pct)),
            o2s(o.tr(|t| t.metrics.felt_puncture_lag_s)),
            o2s(o.tr(|t| t.metrics.felt_peak_ratio)),
            o2s(o.tr(|t| t.metrics.overshoot_after_puncture_m)),
            o2s(o.tr(|t| t.metrics.operator_force_peak_n)),
            o2s(o.summary_field(|s| Some(s.passivity.as_ref()?.master.dissipated_j))),
            o2s(o.summary_field(|s| Some(s.passivity.as_ref()?.master.deficit_j))),
            o2s(o.summary_field(|s| Some(s.passivity.as_ref()?.slave.dissipated_j))),
            o2s(o.summary_field(|s| Some(s.passivity.as_ref()?.slave.deficit_j))),
            o2s(o.summary_field(|s| Some(s.passivity.as_ref()?.drift_final_um * 1e-6))),
            o2s(o.summary_field(|s| Some(s.passivity.as_ref()?.drift_peak_um * 1e-6))),
        ])?;
    }
    Ok(String::from_utf8(w.into_inner()?)?)
}
