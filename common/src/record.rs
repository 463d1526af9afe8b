//! The record row shared by the simulator, the server and the client: one
//! CSV row per loop sample, SI units in every column name. A side that does
//! not know a value (the client knows no voltage) writes it empty. Only the
//! schema lives here; files are written by teleop-net (live) and teleop-sim
//! (offline).

use serde::{Deserialize, Serialize};

/// One row of `run.csv` (simulator), `server.csv` or `client.csv`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, Default)]
pub struct Row {
    /// Time since the start of the run [s].
    pub t_s: f64,
    /// Wall-clock (UNIX) time of the sample [s], on the live sides: aligns
    /// the server's and the client's records (exactly on one host, to the
    /// clock synchronisation between hosts). Empty in offline runs.
    #[serde(default)]
    pub unix_s: Option<f64>,
    /// Master handle angle theta [rad].
    pub master_angle_rad: Option<f64>,
    /// Slave reference xr = kp * theta as used by the slave (delayed, filtered) [m].
    pub slave_reference_m: Option<f64>,
    /// Slave position as measured by the strain gauge [m].
    pub slave_position_m: Option<f64>,
    /// Amplifier input voltage applied [V].
    pub voltage_v: Option<f64>,
    /// Needle/cell force Fe as measured at the slave [N].
    pub fe_n: Option<f64>,
    /// Operator force on the handle Fh [N].
    pub fh_n: Option<f64>,
    /// Force reflected to the operator, kf * Fe as received and filtered [N].
    pub kf_fe_received_n: Option<f64>,
    /// The force the handle is commanded to render [N]: kf_fe_received_n
    /// times the link gain (eq. 10.12), so 0 once a lost slave stream has
    /// faded out. Master side only; absent in records made before it.
    #[serde(default)]
    pub rendered_force_n: Option<f64>,
    /// Sliding variable S [m/s].
    pub s_m_per_s: Option<f64>,
    /// Perturbation estimate Pest [N].
    pub pest_n: Option<f64>,
    /// Server state code: 0 idle, 1 engaged, 2 hold.
    pub state: Option<u8>,
    /// True stage position (simulation only) [m].
    pub true_position_m: Option<f64>,
    /// The passivity layer (DESIGN §13; empty with it off, and in records
    /// made before it): this side's port energies, in and out of the
    /// channel, since the session began [J, master units] (eq. 13.4).
    #[serde(default)]
    pub energy_in_j: Option<f64>,
    #[serde(default)]
    pub energy_out_j: Option<f64>,
    /// The peer's port energies as this side holds them (eq. 13.5) [J].
    #[serde(default)]
    pub peer_energy_in_j: Option<f64>,
    #[serde(default)]
    pub peer_energy_out_j: Option<f64>,
    /// Dissipated by this side's passivity controller [J] (eqs. 13.7, 13.11).
    #[serde(default)]
    pub dissipated_j: Option<f64>,
    /// The slave reference's drift (slave only) [m] (eq. 13.9).
    #[serde(default)]
    pub drift_m: Option<f64>,
}

impl Row {
    /// This row with a side's passivity columns filled from `p` (None: the
    /// layer is off, the columns stay empty).
    #[inline]
    pub fn with_passivity(self, p: Option<&crate::control::passivity::PassivityState>) -> Row {
        match p {
            None => self,
            Some(p) => Row {
                energy_in_j: Some(p.figures.own.in_j),
                energy_out_j: Some(p.figures.own.out_j),
                peer_energy_in_j: Some(p.figures.peer.in_j),
                peer_energy_out_j: Some(p.figures.peer.out_j),
                dissipated_j: Some(p.figures.dissipated_j),
                drift_m: p.drift_m,
                ..self
            },
        }
    }
}

pub const STATE_IDLE: u8 = 0;
pub const STATE_ENGAGED: u8 = 1;
pub const STATE_HOLD: u8 = 2;
