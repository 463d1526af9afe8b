//! `delay-effects.png`: stage position and handle force of every accepted
//! case against time from the engagement, then the figures against the
//! measured round trip, one line per gains and passivity mode.

use super::{Outcome, Transparency};
use std::path::{Path, PathBuf};
use teleop_common::config::PassivityMode;
use teleop_sim::plot::{plot_panels, Panel, Series};
use teleop_sim::record::read_csv;

/// The line a case belongs to on the panels against the round trip: its
/// gains and mode; None for a case that is not the injection on a constant
/// link (jitter, loss, a step, another world) and has no place on them.
fn line_of(o: &Outcome) -> Option<String> {
    let c = &o.case;
    let plain = c.jitter_s == 0.0
        && c.loss == 0.0
        && c.steps.is_empty()
        && !c.sets.iter().any(|s| s.trim_start().starts_with("world."));
    plain.then(|| match o.passivity {
        PassivityMode::Tdpa => format!("{} + tdpa", o.gains),
        PassivityMode::Off => o.gains.clone(),
    })
}

/// One series per line: `figure` against the measured round trip [ms].
fn versus(
    outcomes: &[Outcome],
    name: &str,
    figure: fn(&Transparency) -> Option<f64>,
    scale: f64,
) -> Vec<Series> {
    let mut lines: Vec<String> = outcomes.iter().filter_map(line_of).collect();
    lines.sort();
    lines.dedup();
    lines
        .into_iter()
        .filter_map(|line| {
            let points: Vec<(f64, f64)> = outcomes
                .iter()
                .filter(|o| line_of(o).as_deref() == Some(line.as_str()))
                .filter_map(|o| {
                    let rtt_s = o.summary.as_ref()?.delays.rtt_measured_s?;
                    Some((rtt_s * 1e3, o.tr(figure)? * scale))
                })
                .collect();
            // A line whose sessions all failed has no place in the legend.
            (!points.is_empty()).then(|| Series::new(format!("{name} ({line})"), points))
        })
        .collect()
}

pub fn plot(path: &Path, outcomes: &[Outcome]) -> anyhow::Result<()> {
    let mut position = Vec::new();
    let mut force = Vec::new();
    for o in outcomes.iter().filter(|o| o.accepted()) {
        let Some(s) = &o.summary else { continue };
        let dir = PathBuf::from(&s.out_dir);
        let srv = read_csv(&dir.join("server.csv"))?;
        let cli = read_csv(&dir.join("client.csv"))?;
        let t0 = s.server_engaged_at_s.unwrap_or(0.0);
        // Every 10th sample: 1 kHz is plenty for a 1600 px wide figure.
        position.push(Series::new(
            o.label.clone(),
            srv.iter()
                .step_by(10)
                .filter(|r| r.t_s >= t0)
                .filter_map(|r| Some((r.t_s - t0, r.slave_position_m? * 1e6)))
                .collect(),
        ));
        force.push(Series::new(
            o.label.clone(),
            cli.iter()
                .step_by(10)
                .filter_map(|r| Some((r.t_s, r.kf_fe_received_n?)))
                .collect(),
        ));
    }
    let mut travel = versus(
        outcomes,
        "position error rms",
        |t| t.metrics.position_error_rms_m,
        1e6,
    );
    travel.extend(versus(
        outcomes,
        "needle travel after the puncture",
        |t| t.metrics.overshoot_after_puncture_m,
        1e6,
    ));
    let mut feel = versus(
        outcomes,
        "felt puncture lag [ms]",
        |t| t.metrics.felt_puncture_lag_s,
        1e3,
    );
    feel.extend(versus(
        outcomes,
        "force reflection rms [% of kf peak Fe]",
        |t| t.force_reflection_rms_pct,
        1.0,
    ));
    plot_panels(
        path,
        "What the link does: injection task through the relay",
        &[
            Panel {
                title: "needle (stage) position".into(),
                x_label: "time since engagement [s]".into(),
                y_label: "xs [um]".into(),
                series: position,
            },
            Panel {
                title: "force felt at the handle".into(),
                x_label: "time since engagement [s]".into(),
                y_label: "kf Ff(Fe) rendered [N]".into(),
                series: force,
            },
            Panel {
                title: "position error and needle travel after the puncture".into(),
                x_label: "measured round trip [ms]".into(),
                y_label: "[um]".into(),
                series: travel,
            },
            Panel {
                title: "the operator's feel".into(),
                x_label: "measured round trip [ms]".into(),
                y_label: "[ms] / [% of peak]".into(),
                series: feel,
            },
        ],
    )
}
