//! What the offline session's loop keeps of each slave sample, at half a
//! record row's size.
//!
//! A [`Row`] is 13 optional values (an `Option<f64>` takes 16 bytes), so a
//! row, its clipping flags and the master's true position took 218 bytes a
//! sample: 22 MB for a 10 s run, written into fresh memory, and the kernel's
//! zeroing of that memory was a seventh of the loop's time
//! (docs/SIMULATION.md, Speed). Offline every value but the UNIX time is
//! present, so [`SessionSample`] keeps them bare, 112 bytes, and turns back
//! into the same rows after the loop.

use super::Clipped;
use crate::record::Row;

/// The passivity layer's columns of a record row: the slave site's, as
/// server.csv has them (DESIGN §13; the master's handle figures are in
/// the summary). Kept apart from [`SessionSample`], which stays half a
/// row: only a run with the layer has them, all of its rows.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PassivityColumns {
    pub energy_in_j: f64,
    pub energy_out_j: f64,
    pub peer_energy_in_j: f64,
    pub peer_energy_out_j: f64,
    pub dissipated_j: f64,
    pub drift_m: f64,
}

impl PassivityColumns {
    /// A row's columns; None when it has none (the layer is off).
    #[inline]
    pub fn of_row(r: &Row) -> Option<Self> {
        Some(PassivityColumns {
            energy_in_j: r.energy_in_j?,
            energy_out_j: r.energy_out_j?,
            peer_energy_in_j: r.peer_energy_in_j?,
            peer_energy_out_j: r.peer_energy_out_j?,
            dissipated_j: r.dissipated_j?,
            drift_m: r.drift_m.unwrap_or(f64::NAN),
        })
    }

    /// `r` with these columns filled.
    pub fn fill(self, r: Row) -> Row {
        Row {
            energy_in_j: Some(self.energy_in_j),
            energy_out_j: Some(self.energy_out_j),
            peer_energy_in_j: Some(self.peer_energy_in_j),
            peer_energy_out_j: Some(self.peer_energy_out_j),
            dissipated_j: Some(self.dissipated_j),
            drift_m: Some(self.drift_m),
            ..r
        }
    }
}

/// One teleoperated slave sample as the loop records it: [`Row`]'s values
/// (all present offline; `unix_s` never is), the clipping flags the summary
/// counts and kp theta_true + offset.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SessionSample {
    pub t_s: f64,
    pub master_angle_rad: f64,
    pub slave_reference_m: f64,
    pub slave_position_m: f64,
    pub voltage_v: f64,
    pub fe_n: f64,
    pub fh_n: f64,
    pub kf_fe_received_n: f64,
    pub rendered_force_n: f64,
    pub s_m_per_s: f64,
    pub pest_n: f64,
    pub true_position_m: f64,
    /// kp theta_true + offset [m].
    pub master_scaled_m: f64,
    pub state: u8,
    pub clipped: Clipped,
}

impl SessionSample {
    /// From the row the loop made, which has every offline value. A value
    /// the row lacks (none does offline) reads back as NaN, never as absent
    /// data passed off as a measurement of 0.
    #[inline]
    pub fn new(r: &Row, clipped: Clipped, master_scaled_m: f64) -> Self {
        let v = |x: Option<f64>| x.unwrap_or(f64::NAN);
        SessionSample {
            t_s: r.t_s,
            master_angle_rad: v(r.master_angle_rad),
            slave_reference_m: v(r.slave_reference_m),
            slave_position_m: v(r.slave_position_m),
            voltage_v: v(r.voltage_v),
            fe_n: v(r.fe_n),
            fh_n: v(r.fh_n),
            kf_fe_received_n: v(r.kf_fe_received_n),
            rendered_force_n: v(r.rendered_force_n),
            s_m_per_s: v(r.s_m_per_s),
            pest_n: v(r.pest_n),
            true_position_m: v(r.true_position_m),
            master_scaled_m,
            state: r.state.unwrap_or(u8::MAX),
            clipped,
        }
    }

    /// The record row (run.csv).
    pub fn row(&self) -> Row {
        Row {
            t_s: self.t_s,
            unix_s: None,
            master_angle_rad: Some(self.master_angle_rad),
            slave_reference_m: Some(self.slave_reference_m),
            slave_position_m: Some(self.slave_position_m),
            voltage_v: Some(self.voltage_v),
            fe_n: Some(self.fe_n),
            fh_n: Some(self.fh_n),
            kf_fe_received_n: Some(self.kf_fe_received_n),
            rendered_force_n: Some(self.rendered_force_n),
            s_m_per_s: Some(self.s_m_per_s),
            pest_n: Some(self.pest_n),
            state: (self.state != u8::MAX).then_some(self.state),
            true_position_m: Some(self.true_position_m),
            ..Row::default()
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_sample_is_half_a_row_and_gives_the_row_back() {
        assert!(std::mem::size_of::<SessionSample>() <= 112);
        assert!(
            std::mem::size_of::<Row>() + std::mem::size_of::<Clipped>() + 8
                >= 2 * std::mem::size_of::<SessionSample>() - 8
        );
        let row = Row {
            t_s: 0.25,
            unix_s: None,
            master_angle_rad: Some(0.1),
            slave_reference_m: Some(2e-5),
            slave_position_m: Some(2.1e-5),
            voltage_v: Some(4.5),
            fe_n: Some(-1e-4),
            fh_n: Some(0.3),
            kf_fe_received_n: Some(0.04),
            rendered_force_n: Some(0.039),
            s_m_per_s: Some(1e-3),
            pest_n: Some(-0.2),
            state: Some(1),
            true_position_m: Some(2.05e-5),
            ..Row::default()
        };
        let c = Clipped {
            voltage: true,
            torque: false,
        };
        let s = SessionSample::new(&row, c, 2.2e-5);
        assert_eq!(s.row(), row);
        assert_eq!((s.clipped, s.master_scaled_m), (c, 2.2e-5));
        // The layer's columns go apart and come back.
        assert_eq!(PassivityColumns::of_row(&row), None);
        let with = Row {
            energy_in_j: Some(1e-3),
            energy_out_j: Some(2e-4),
            peer_energy_in_j: Some(9e-4),
            peer_energy_out_j: Some(1e-4),
            dissipated_j: Some(3e-6),
            drift_m: Some(-1.5e-7),
            ..row
        };
        let p = PassivityColumns::of_row(&with).unwrap();
        assert_eq!(p.fill(SessionSample::new(&with, c, 2.2e-5).row()), with);
    }
}
