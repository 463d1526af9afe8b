//! The PNG figures of a record (run.csv, server.csv, client.csv): position
//! tracking and force tracking as in the paper's Figs 8-11, the hysteresis
//! loop before and after compensation, and the controller's internals.
//! Built from the rows alone; a column a record lacks is left out. With
//! [`Scales`] (the offline runner knows kp, kf and the engagement offset)
//! the master's scaled position and the scaled cell force are drawn too.

use crate::plot::{plot_panels, Panel, Series};
use crate::record::Row;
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

fn panel(title: &str, x: &str, y: &str, s: Vec<Series>) -> Option<Panel> {
    let s = keep(s);
    (!s.is_empty()).then(|| Panel {
        title: title.into(),
        x_label: x.into(),
        y_label: y.into(),
        series: s,
    })
}

/// Position tracking (Figs 8, 10): positions [um] and the error [nm].
pub fn position_figure(
    path: &Path,
    title: &str,
    rows: &[Row],
    scales: Option<Scales>,
    master: MasterTrace,
) -> anyhow::Result<bool> {
    let mut top = Vec::new();
    if let Some(m) = master {
        top.push(Series::new(
            "master kp*theta (undelayed)",
            rows.iter().zip(m).map(|(r, &x)| (r.t_s, x * 1e6)).collect(),
        ));
    } else if let Some(sc) = scales {
        top.push(series(
            "master kp*theta (encoder)",
            rows,
            |r| {
                r.master_angle_rad
                    .map(|a| sc.kp_m_per_rad * a + sc.offset_m)
            },
            1e6,
            t,
        ));
    }
    top.push(series(
        "slave reference (as received)",
        rows,
        |r| r.slave_reference_m,
        1e6,
        t,
    ));
    top.push(series(
        "slave position (true)",
        rows,
        |r| r.true_position_m,
        1e6,
        t,
    ));
    top.push(series(
        "slave position (sensor)",
        rows,
        |r| r.slave_position_m,
        1e6,
        t,
    ));
    let err = vec![
        series(
            "true - reference",
            rows,
            |r| Some(r.true_position_m? - r.slave_reference_m?),
            1e9,
            t,
        ),
        series(
            "sensor - reference",
            rows,
            |r| Some(r.slave_position_m? - r.slave_reference_m?),
            1e9,
            t,
        ),
    ];
    let panels: Vec<Panel> = [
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
    let mut top = vec![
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
        top.push(series(
            "kf*Fe at the slave (undelayed)",
            rows,
            |r| r.fe_n,
            sc.kf,
            t,
        ));
    }
    let bottom = vec![series("Fe, needle load cell", rows, |r| r.fe_n, 1e3, t)];
    let panels: Vec<Panel> = [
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
    let panels: Vec<Panel> = [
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
                series(
                    "ideal",
                    rows,
                    |r| r.slave_reference_m,
                    1e6,
                    |r| r.slave_reference_m.map(|x| x * 1e6),
                ),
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
    let mut pos = Vec::new();
    if let Some(m) = master {
        pos.push(Series::new(
            "master kp*theta (undelayed)",
            rows.iter().zip(m).map(|(r, &x)| (r.t_s, x * 1e6)).collect(),
        ));
    }
    pos.push(series(
        "slave reference (as received)",
        rows,
        |r| r.slave_reference_m,
        1e6,
        t,
    ));
    pos.push(series(
        "slave position (true)",
        rows,
        |r| r.true_position_m,
        1e6,
        t,
    ));
    let force = vec![
        series("Fh, operator (handle load cell)", rows, |r| r.fh_n, 1.0, t),
        series(
            "kf*Fe as received and rendered",
            rows,
            |r| r.kf_fe_received_n,
            1.0,
            t,
        ),
        series(
            "kf*Fe at the slave (undelayed)",
            rows,
            |r| r.fe_n,
            scales.kf,
            t,
        ),
    ];
    let panels: Vec<Panel> = [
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
    let panels: Vec<Panel> = [
        panel(
            "Amplifier input",
            "t [s]",
            "voltage [V]",
            vec![series("v", rows, |r| r.voltage_v, 1.0, t)],
        ),
        panel(
            "Sliding variable",
            "t [s]",
            "S [um/s]",
            vec![series("S", rows, |r| r.s_m_per_s, 1e6, t)],
        ),
        panel(
            "Perturbation estimate",
            "t [s]",
            "Pest [N]",
            vec![series("Pest", rows, |r| r.pest_n, 1.0, t)],
        ),
        panel(
            "Server state",
            "t [s]",
            "0 idle, 1 engaged, 2 hold",
            vec![series("state", rows, |r| r.state.map(f64::from), 1.0, t)],
        ),
    ]
    .into_iter()
    .flatten()
    .collect();
    draw(path, title, &panels)
}

fn draw(path: &Path, title: &str, panels: &[Panel]) -> anyhow::Result<bool> {
    if panels.is_empty() {
        return Ok(false);
    }
    plot_panels(path, title, panels)?;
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
