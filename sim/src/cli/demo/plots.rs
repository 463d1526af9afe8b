//! The demo's figures: position tracking and forces against session time,
//! every panel of a figure on one time range (`plot_panels` shares it
//! between panels of one x label).

use std::path::{Path, PathBuf};
use teleop_sim::plot::{plot_panels, Panel, Series};
use teleop_sim::record::{read_csv, Row};

fn series(rows: &[Row], t0: f64, f: impl Fn(&Row) -> Option<f64>) -> Vec<(f64, f64)> {
    rows.iter()
        .filter_map(|r| f(r).map(|y| (r.t_s - t0, y)))
        .collect()
}

/// Position tracking and forces, on session time (server rows shifted by
/// its engagement time; the client's loop starts at engagement).
pub fn write_plots(
    out: &Path,
    server_csv: &Path,
    client_csv: &Path,
    server_engaged_at_s: Option<f64>,
) -> anyhow::Result<Vec<PathBuf>> {
    let srv = read_csv(server_csv)?;
    let cli = read_csv(client_csv)?;
    let t0 = server_engaged_at_s.unwrap_or(0.0);
    let um = |v: Option<f64>| v.map(|x| x * 1e6);
    let tracking = out.join("tracking.png");
    plot_panels(
        &tracking,
        "Loopback demo: position tracking at the slave",
        &[
            Panel {
                title: "stage position".into(),
                x_label: "session time [s]".into(),
                y_label: "position [um]".into(),
                // The reference last and dashed: the noisy position
                // would hide it.
                series: vec![
                    Series::new(
                        "position xs (strain gauge)",
                        series(&srv, t0, |r| um(r.slave_position_m)),
                    ),
                    Series::reference(
                        "reference xr (from the master)",
                        series(&srv, t0, |r| um(r.slave_reference_m)),
                    ),
                ],
            },
            Panel {
                title: "tracking error".into(),
                x_label: "session time [s]".into(),
                y_label: "xs - xr [nm]".into(),
                series: vec![Series::new(
                    "error",
                    series(&srv, t0, |r| {
                        Some((r.slave_position_m? - r.slave_reference_m?) * 1e9)
                            .filter(|_| r.state == Some(teleop_sim::record::STATE_ENGAGED))
                    }),
                )],
            },
            Panel {
                title: "amplifier input".into(),
                x_label: "session time [s]".into(),
                y_label: "voltage [V]".into(),
                series: vec![Series::new("v", series(&srv, t0, |r| r.voltage_v))],
            },
        ],
    )?;
    let forces = out.join("forces.png");
    plot_panels(
        &forces,
        "Loopback demo: forces",
        &[
            Panel {
                title: "needle force at the slave".into(),
                x_label: "session time [s]".into(),
                y_label: "Fe [mN]".into(),
                series: vec![Series::new(
                    "Fe (load cell)",
                    series(&srv, t0, |r| r.fe_n.map(|f| f * 1e3)),
                )],
            },
            Panel {
                title: "forces at the master handle".into(),
                x_label: "session time [s]".into(),
                y_label: "force [N]".into(),
                series: vec![
                    Series::new("operator Fh", series(&cli, 0.0, |r| r.fh_n)),
                    Series::new(
                        "reflected kf Fe (received, filtered)",
                        series(&cli, 0.0, |r| r.kf_fe_received_n),
                    ),
                ],
            },
            Panel {
                title: "handle angle".into(),
                x_label: "session time [s]".into(),
                y_label: "theta [rad]".into(),
                series: vec![Series::new(
                    "theta",
                    series(&cli, 0.0, |r| r.master_angle_rad),
                )],
            },
        ],
    )?;
    Ok(vec![tracking, forces])
}
