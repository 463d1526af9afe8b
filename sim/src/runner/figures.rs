//! The PNG figures of a record (run.csv, server.csv, client.csv): position
//! tracking and force tracking as in the paper's Figs 8-11, the hysteresis
//! loop before and after compensation, and the controller's internals.
//! Built from the rows alone; a column a record lacks is left out. With
//! [`Scales`] (the offline runner knows kp, kf and the engagement offset)
//! the master's scaled position and the scaled cell force are drawn too.

use crate::plot::{plot_charts, Chart, Panel, Series, YAxis, SERVER_STATES};
use crate::record::Row;
use crate::runner::identification::SweepRecord;
use std::path::{Path, PathBuf};

/// What turns master and slave quantities into each other's units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scales {
    /// kp [m/rad].
    pub kp_m_per_rad: f64,
    /// xr = kp theta + offset [m], fixed at engagement.
    pub offset_m: f64,
    /// kf [-].
    pub kf: f64,
}

/// The undelayed master position kp theta_true + offset per row, when the
/// caller has it (the offline runner) [m].
pub type MasterTrace<'a> = Option<&'a [f64]>;

fn series(
    label: &str,
    rows: &[Row],
    f: impl Fn(&Row) -> Option<f64>,
    scale: f64,
    x: impl Fn(&Row) -> Option<f64>,
) -> Series {
    Series::new(
        label,
        rows.iter()
            .filter_map(|r| Some((x(r)?, f(r)? * scale)))
            .collect(),
    )
}

fn t(r: &Row) -> Option<f64> {
    Some(r.t_s)
}

fn keep(v: Vec<Series>) -> Vec<Series> {
    v.into_iter().filter(|s| !s.points.is_empty()).collect()
}

fn panel(title: &str, x: &str, y: &str, s: Vec<Series>) -> Option<Chart> {
    axis_panel(title, x, y, s, YAxis::Full)
}

fn axis_panel(title: &str, x: &str, y: &str, s: Vec<Series>, axis: YAxis) -> Option<Chart> {
    let s = keep(s);
    (!s.is_empty()).then(|| {
        Panel {
            title: title.into(),
            x_label: x.into(),
            y_label: y.into(),
            series: s,
        }
        .with_y_axis(axis)
    })
}

/// The same points, drawn as what the others should follow.
fn reference(s: Series) -> Series {
    Series::reference(s.label, s.points)
}

fn master_undelayed(rows: &[Row], m: &[f64]) -> Series {
    Series::reference(
        "master kp*theta (undelayed)",
        rows.iter().zip(m).map(|(r, &x)| (r.t_s, x * 1e6)).collect(),
    )
}

fn slave_reference(rows: &[Row]) -> Series {
    reference(series(
        "slave reference (as received)",
        rows,
        |r| r.slave_reference_m,
        1e6,
        t,
    ))
}

/// The operator's force, the force rendered at the handle, and (with
/// scales) the slave's scaled force they should follow.
fn handle_forces(rows: &[Row], scales: Option<Scales>) -> Vec<Series> {
    let mut v = vec![
        series("Fh, operator (handle load cell)", rows, |r| r.fh_n, 1.0, t),
        series(
            "kf*Fe as received and rendered",
            rows,
            |r| r.kf_fe_received_n,
            1.0,
            t,
        ),
    ];
    if let Some(sc) = scales {
        v.push(reference(series(
            "kf*Fe at the slave (undelayed)",
            rows,
            |r| r.fe_n,
            sc.kf,
            t,
        )));
    }
    v
}

/// Position tracking (Figs 8, 10): positions [um] and the error [nm].
pub fn position_figure(
    path: &Path,
    title: &str,
    rows: &[Row],
    scales: Option<Scales>,
    master: MasterTrace,
) -> anyhow::Result<bool> {
    // The noisy sensor first, the true position over it, the references
    // (dashed) on top of both.
    let mut top = vec![
        series(
            "slave position (sensor)",
            rows,
            |r| r.slave_position_m,
            1e6,
            t,
        ),
        series("slave position (true)", rows, |r| r.true_position_m, 1e6, t),
    ];
    if let Some(m) = master {
        top.push(master_undelayed(rows, m));
    } else if let Some(sc) = scales {
        top.push(reference(series(
            "master kp*theta (encoder)",
            rows,
            |r| {
                r.master_angle_rad
                    .map(|a| sc.kp_m_per_rad * a + sc.offset_m)
            },
            1e6,
            t,
        )));
    }
    top.push(slave_reference(rows));
    let err = vec![
        series(
            "sensor - reference",
            rows,
            |r| Some(r.slave_position_m? - r.slave_reference_m?),
            1e9,
            t,
        ),
        series(
            "true - reference",
            rows,
            |r| Some(r.true_position_m? - r.slave_reference_m?),
            1e9,
            t,
        ),
    ];
    let panels: Vec<Chart> = [
        panel("Position tracking", "t [s]", "position [um]", top),
        panel("Tracking error", "t [s]", "error [nm]", err),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

/// Force tracking (Figs 9, 11): the operator's force and the reflected
/// force [N], and the cell force [mN].
pub fn force_figure(
    path: &Path,
    title: &str,
    rows: &[Row],
    scales: Option<Scales>,
) -> anyhow::Result<bool> {
    let top = handle_forces(rows, scales);
    let bottom = vec![series("Fe, needle load cell", rows, |r| r.fe_n, 1e3, t)];
    let panels: Vec<Chart> = [
        panel("Force tracking", "t [s]", "force at the handle [N]", top),
        panel("Cell force", "t [s]", "Fe [mN]", bottom),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

/// The hysteresis loop: position against voltage (what the plant does),
/// and position against the reference (what compensation leaves).
pub fn hysteresis_figure(path: &Path, title: &str, rows: &[Row]) -> anyhow::Result<bool> {
    let pos = |r: &Row| r.true_position_m.or(r.slave_position_m);
    let panels: Vec<Chart> = [
        panel(
            "Position against amplifier voltage: the hysteresis before compensation",
            "voltage [V]",
            "position [um]",
            vec![series("stage", rows, pos, 1e6, |r| r.voltage_v)],
        ),
        panel(
            "Position against the reference: what compensation (if any) leaves",
            "reference [um]",
            "position [um]",
            vec![
                series("stage", rows, pos, 1e6, |r| {
                    r.slave_reference_m.map(|x| x * 1e6)
                }),
                reference(series(
                    "ideal",
                    rows,
                    |r| r.slave_reference_m,
                    1e6,
                    |r| r.slave_reference_m.map(|x| x * 1e6),
                )),
            ],
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

/// The paper's pair (Figs 8-9, 10-11) in one figure: master and slave
/// positions, then the operator's force against the reflected force.
pub fn teleop_figure(
    path: &Path,
    title: &str,
    rows: &[Row],
    scales: Scales,
    master: MasterTrace,
) -> anyhow::Result<bool> {
    let mut pos = vec![series(
        "slave position (true)",
        rows,
        |r| r.true_position_m,
        1e6,
        t,
    )];
    if let Some(m) = master {
        pos.push(master_undelayed(rows, m));
    }
    pos.push(slave_reference(rows));
    let force = handle_forces(rows, Some(scales));
    let panels: Vec<Chart> = [
        panel(
            "Master-slave position tracking",
            "t [s]",
            "position [um]",
            pos,
        ),
        panel(
            "Master-slave force tracking",
            "t [s]",
            "force at the handle [N]",
            force,
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

/// S, Pest and the voltage over time.
pub fn controller_figure(path: &Path, title: &str, rows: &[Row]) -> anyhow::Result<bool> {
    let panels: Vec<Chart> = [
        panel(
            "Amplifier input",
            "t [s]",
            "voltage [V]",
            vec![series("v", rows, |r| r.voltage_v, 1.0, t)],
        ),
        // S spikes by orders of magnitude at engagement and at a
        // puncture: the robust axis keeps the rest readable.
        axis_panel(
            "Sliding variable",
            "t [s]",
            "S [um/s]",
            vec![series("S", rows, |r| r.s_m_per_s, 1e6, t)],
            YAxis::Robust,
        ),
        axis_panel(
            "Perturbation estimate",
            "t [s]",
            "Pest [N]",
            vec![series("Pest", rows, |r| r.pest_n, 1.0, t)],
            YAxis::Robust,
        ),
        axis_panel(
            "Server state",
            "t [s]",
            "state",
            vec![series("state", rows, |r| r.state.map(f64::from), 1.0, t)],
            YAxis::States(SERVER_STATES),
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

/// An identification sweep (train.csv, test.csv): voltage and position
/// over time, then the hysteresis loop they make.
pub fn sweep_figure(path: &Path, title: &str, sweep: &SweepRecord) -> anyhow::Result<bool> {
    let over_time = |v: &[f64], scale: f64| -> Vec<(f64, f64)> {
        sweep
            .time_s
            .iter()
            .zip(v)
            .map(|(&t, &y)| (t, y * scale))
            .collect()
    };
    let panels: Vec<Chart> = [
        panel(
            "Amplifier voltage",
            "t [s]",
            "voltage [V]",
            vec![Series::new("v", over_time(&sweep.voltage_v, 1.0))],
        ),
        panel(
            "Stage position (strain gauge)",
            "t [s]",
            "position [um]",
            vec![Series::new("x", over_time(&sweep.position_m, 1e6))],
        ),
        panel(
            "Position against voltage: the hysteresis loop",
            "voltage [V]",
            "position [um]",
            vec![Series::new(
                "stage",
                sweep
                    .voltage_v
                    .iter()
                    .zip(&sweep.position_m)
                    .map(|(&v, &x)| (v, x * 1e6))
                    .collect(),
            )],
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

fn draw(path: &Path, title: &str, panels: &[Chart]) -> anyhow::Result<bool> {
    if panels.is_empty() {
        return Ok(false);
    }
    plot_charts(path, title, panels)?;
    Ok(true)
}

/// Every figure the rows support, into `dir`: position.png, force.png,
/// hysteresis.png, teleop.png (with scales), controller.png. Returns the
/// files written.
pub fn write_figures(
    dir: &Path,
    title: &str,
    rows: &[Row],
    scales: Option<Scales>,
    master: MasterTrace,
) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    let mut emit = |name: &str, ok: bool| {
        if ok {
            out.push(dir.join(name));
        }
    };
    let p = dir.join("position.png");
    emit(
        "position.png",
        position_figure(
            &p,
            &format!("{title}: position tracking"),
            rows,
            scales,
            master,
        )?,
    );
    let p = dir.join("force.png");
    let has_force = rows.iter().any(|r| r.fh_n.is_some() || r.fe_n.is_some());
    emit(
        "force.png",
        has_force && force_figure(&p, &format!("{title}: force tracking"), rows, scales)?,
    );
    let p = dir.join("hysteresis.png");
    emit(
        "hysteresis.png",
        hysteresis_figure(&p, &format!("{title}: hysteresis"), rows)?,
    );
    if let Some(sc) = scales {
        let p = dir.join("teleop.png");
        emit("teleop.png", teleop_figure(&p, title, rows, sc, master)?);
    }
    let p = dir.join("controller.png");
    let has_ctrl = rows
        .iter()
        .any(|r| r.voltage_v.is_some() || r.s_m_per_s.is_some() || r.state.is_some());
    emit(
        "controller.png",
        has_ctrl && controller_figure(&p, &format!("{title}: controller"), rows)?,
    );
    Ok(out)
}
