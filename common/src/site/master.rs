//! The master site's sample: encoder and load cell in, motor torque and the
//! state message's content out (DESIGN §2).

use crate::control::filter::StateVariableFilter;
use crate::control::master::{MasterController, MasterInputs, MasterParams};
use crate::control::passivity::{
    MasterPassivity, PassivityFigures, PassivityParams, PassivityState, PortEnergy,
};
use crate::control::sampled::zero_order_hold;
use crate::control::ControlError;
use crate::device::{MasterDevice, MasterSensors};
use crate::protocol::link::Playout;
use nalgebra::Complex;

/// Master-site parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterSiteParams {
    pub controller: MasterParams,
    /// Cutoff of the filter that estimates theta' from the encoder [Hz].
    pub velocity_cutoff_hz: f64,
    /// The safe mode's damping on theta' [N m s/rad] (link lost).
    pub safe_damping_n_m_s_per_rad: f64,
    /// The time-domain passivity layer (DESIGN §13); None: off.
    pub passivity: Option<PassivityParams>,
}

/// What the master sends and applies after one sample.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterCycleOutputs {
    /// Motor torque applied [N m] (0 after a refused input: an unpowered
    /// handle is the master's safe state).
    pub torque_nm: f64,
    /// Encoder angle theta [rad], as measured.
    pub theta_rad: f64,
    /// Estimated theta' [rad/s].
    pub theta_dot_rad_s: f64,
    /// Estimated theta'' [rad/s^2], from the same filter as theta': the
    /// slave's xr'' (eq. 4.1). Not the desired model's acceleration, which
    /// differs from the handle's whenever the master does not realise its
    /// impedance (saturation, a stiff grip, the sample-and-hold) and would
    /// couple the cell force back into the reference (DESIGN §12).
    pub theta_ddot_rad_s2: f64,
    /// Operator force Fh [N].
    pub operator_force_n: f64,
    /// The received cell force as the link delivers it, kf * Ff(Fe
    /// received), plus the passivity layer's damping force [N].
    pub reflected_force_n: f64,
    /// The passivity layer's damping force in it [N] (DESIGN eq. 13.7).
    pub passivity_force_n: f64,
    /// The force the handle is commanded to render [N]: the reflected
    /// force times the link gain (eq. 10.12; faded out when the slave
    /// stream is lost), 0 after a refused sample.
    pub rendered_force_n: f64,
    pub saturated: bool,
    /// The sample's inputs were refused (NaN, inf): torque set to 0.
    pub refused: bool,
}

pub struct MasterSite {
    ctrl: MasterController,
    velocity: StateVariableFilter,
    safe_damping_n_m_s_per_rad: f64,
    passivity: Option<MasterPassivity>,
    /// The slave's force played at a constant delay (DESIGN eq. 13.16; off
    /// unless `passivity.playout_s` > 0).
    playout: Playout<f64>,
    started: bool,
    refused: u64,
}

impl MasterSite {
    pub fn new(p: MasterSiteParams) -> Result<MasterSite, ControlError> {
        Ok(MasterSite {
            ctrl: MasterController::new(p.controller)?,
            velocity: StateVariableFilter::new(p.velocity_cutoff_hz, p.controller.sample_rate_hz)?,
            safe_damping_n_m_s_per_rad: p.safe_damping_n_m_s_per_rad,
            passivity: p.passivity.map(MasterPassivity::new).transpose()?,
            playout: Playout::new(
                p.passivity.map_or(0.0, |pv| pv.playout_s),
                p.controller.sample_rate_hz,
            ),
            started: false,
            refused: 0,
        })
    }

    /// Samples refused for non-finite inputs so far.
    pub fn refused(&self) -> u64 {
        self.refused
    }

    /// The slave port's energies a state message reported (DESIGN eq.
    /// 13.5); ignored with the passivity layer off.
    pub fn receive_energy(&mut self, slave_port: PortEnergy) {
        if let Some(pc) = &mut self.passivity {
            pc.receive(slave_port);
        }
    }

    /// The handle port's energies, for the state message (zero when off).
    pub fn port_energy(&self) -> PortEnergy {
        self.passivity
            .as_ref()
            .map_or_else(PortEnergy::default, |pc| pc.figures().own)
    }

    /// The passivity layer's figures; None when off.
    pub fn passivity(&self) -> Option<&PassivityFigures> {
        self.passivity.as_ref().map(|pc| pc.figures())
    }

    /// The layer's figures as a status or summary shows them; None when off.
    pub fn passivity_state(&self) -> Option<PassivityState> {
        self.passivity().map(|f| PassivityState {
            figures: *f,
            drift_m: None,
            drift_peak_m: None,
            playout: self.playout.state(),
        })
    }

    /// A new session (a new Accept): the handle port's energies and the
    /// slave's as received count from zero (DESIGN §13, per session).
    pub fn begin_session(&mut self) {
        if let Some(pc) = &mut self.passivity {
            pc.begin_session();
        }
        self.playout.reset();
    }

    /// A cell force the slave sent at `sent_at_s` (its clock, the header's
    /// `sent_at_s`) and this site took in at `received_at_s` (its own), for
    /// the playout (DESIGN eq. 13.16), in any order. Ignored with the
    /// playout off (the held force is all that counts then).
    pub fn receive_force(&mut self, sent_at_s: f64, received_at_s: f64, fe_n: f64) {
        if self.playout.is_on() {
            self.playout.offer(sent_at_s, received_at_s, fe_n);
        }
    }

    /// The cell force to render at `now_s`: with the playout on, the
    /// received forces played at a constant delay; off, `held_n` (the
    /// latest received, as the loop holds it).
    pub fn played_force(&mut self, now_s: f64, held_n: Option<f64>) -> Option<f64> {
        if self.playout.is_on() {
            self.playout.at(now_s)
        } else {
            held_n
        }
    }

    /// One sample. `fe_received_n` is the latest cell force received from the
    /// slave (held between arrivals), or None before the first one.
    pub fn step(
        &mut self,
        sensors: &MasterSensors,
        fe_received_n: Option<f64>,
        dt_s: f64,
    ) -> MasterCycleOutputs {
        self.step_linked(sensors, fe_received_n, 1.0, dt_s)
    }

    /// One sample with the link gain g in [0, 1] (eq. 10.12): the torque
    /// is g times the impedance law's plus (1 - g) times the safe mode's
    /// (damping only), and the rendered force g times the reflected one.
    /// g = 1 is [`MasterSite::step`]; g = 0 is the safe mode, whatever the
    /// link delivers.
    pub fn step_linked(
        &mut self,
        sensors: &MasterSensors,
        fe_received_n: Option<f64>,
        link_gain: f64,
        dt_s: f64,
    ) -> MasterCycleOutputs {
        let g = if link_gain.is_finite() {
            link_gain.clamp(0.0, 1.0)
        } else {
            0.0
        };
        if !self.started && sensors.angle_rad.is_finite() {
            // Start the estimator at rest at the first angle: no velocity spike.
            self.velocity.reset(sensors.angle_rad);
            self.ctrl.reset(fe_received_n.unwrap_or(0.0));
            self.started = true;
        }
        let est = if sensors.angle_rad.is_finite() {
            self.velocity.step(sensors.angle_rad)
        } else {
            self.velocity.state()
        };
        let inputs = MasterInputs {
            theta_rad: sensors.angle_rad,
            theta_dot_rad_s: est.dx,
            operator_force_n: sensors.operator_force_n,
            fe_received_n: fe_received_n.unwrap_or(0.0),
        };
        let lm = self.ctrl.params().lever_arm_m;
        let mut damper_n = 0.0;
        let pc = &mut self.passivity;
        // DESIGN eq. 13.1: the handle port is the force the handle renders,
        // g times the reflected one, against vm = Lm theta'.
        let shaped = self.ctrl.step_shaped(&inputs, dt_s, |reflected| match pc {
            Some(pc) if g > 0.0 => {
                damper_n = pc.step(g * reflected, lm * est.dx, dt_s);
                damper_n / g
            }
            _ => 0.0,
        });
        match shaped {
            Ok(o) => {
                let limit = self.ctrl.params().torque_limit_nm;
                let safe_nm = (-self.safe_damping_n_m_s_per_rad * est.dx).clamp(-limit, limit);
                MasterCycleOutputs {
                    torque_nm: g * o.torque_nm + (1.0 - g) * safe_nm,
                    theta_rad: sensors.angle_rad,
                    theta_dot_rad_s: est.dx,
                    theta_ddot_rad_s2: est.ddx,
                    operator_force_n: sensors.operator_force_n,
                    reflected_force_n: o.reflected_force_n,
                    passivity_force_n: damper_n,
                    rendered_force_n: g * o.reflected_force_n,
                    saturated: o.saturated && g > 0.0,
                    refused: false,
                }
            }
            Err(_) => {
                self.refused += 1;
                MasterCycleOutputs {
                    theta_rad: est.x,
                    refused: true,
                    ..Default::default()
                }
            }
        }
    }
}

/// The master site linearised at one frequency, the handle angle imposed
/// (DESIGN §12): the hybrid parameters of port 1 and what the site sends.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterResponse {
    /// h11 = Fh / vm with no received force [N s/m].
    pub h11: Complex<f64>,
    /// h12 = Fh / (-Fe) per received cell force, without the link [-].
    pub h12: Complex<f64>,
    /// theta, theta', theta'' sent per unit theta [1, 1/s, 1/s^2].
    pub sent: [Complex<f64>; 3],
}

impl MasterSite {
    /// The site as it runs (its velocity filter, its Ff, its rate) driving
    /// the identified motor through the torque's zero-order hold, at
    /// `omega_rad_s`, with theta imposed (DESIGN eqs. 12.3-12.5). The load
    /// cell reads Fh before the sample's torque is written, so the
    /// (r - 1) Lm Fh term of eq. 2.3 sees last sample's torque: a loop with
    /// its pole at z = 1 - r ([`MasterSite::force_loop_pole`]).
    pub fn linear_response(&self, omega_rad_s: f64) -> MasterResponse {
        let p = self.ctrl.params();
        let fs = p.sample_rate_hz;
        let z = Complex::from_polar(1.0, omega_rad_s / fs);
        let zi = z.inv();
        let s = Complex::new(0.0, omega_rad_s);
        let [_, v_dx, v_ddx] = self.velocity.response_z(z);
        let ff = self.ctrl.force_filter().response_z(z);
        let hold = zero_order_hold(omega_rad_s, fs);
        let r = p.plant_inertia_kg_m2 / p.desired_inertia_kg_m2;
        let a = p.plant_damping_n_m_s_per_rad - r * p.desired_damping_n_m_s_per_rad;
        let b = p.plant_stiffness_n_m_per_rad - r * p.desired_stiffness_n_m_per_rad;
        let c = r - 1.0;
        let lm = p.lever_arm_m;
        // Torque the motor needs per rad of imposed motion [N m/rad].
        let zm = s * s * p.plant_inertia_kg_m2
            + s * p.plant_damping_n_m_s_per_rad
            + p.plant_stiffness_n_m_per_rad;
        let loop_den = Complex::new(1.0, 0.0) + zi * c;
        // eq. 2.3 with Lm Fh_k = [zm theta]_k - um_{k-1}.
        let um_theta = (v_dx * a + b + zm * c) / loop_den;
        let fh_theta = (zm - hold * um_theta) / lm;
        let um_fe = -(ff * (r * lm * p.force_scale)) / loop_den;
        let fh_fe = -(hold * um_fe) / lm;
        MasterResponse {
            h11: fh_theta / (s * lm),
            h12: -fh_fe,
            sent: [Complex::new(1.0, 0.0), v_dx, v_ddx],
        }
    }

    /// The pole 1 - r of the load-cell term's loop (r = jm / j̄m): the
    /// handle's impedance with a rigid grip is stable only when |1 - r| < 1.
    pub fn force_loop_pole(&self) -> f64 {
        let p = self.ctrl.params();
        1.0 - p.plant_inertia_kg_m2 / p.desired_inertia_kg_m2
    }
}

/// One master sample on a device, the same live and offline: read the
/// encoder and the load cell, step the site, then hand the device the force
/// it renders *before* writing the torque. The torque write is where a
/// simulated device advances its physics over the next `dt_s`, its hand
/// included: the hand must react during that interval to the force
/// rendered over it, as a real hand feels the motor while it pushes.
/// Hinting after the write would make the simulated hand feel every force
/// one sample late. Returns the site's outputs and the torque the device
/// applied [N m].
#[inline]
pub fn master_sample<D: MasterDevice + ?Sized>(
    site: &mut MasterSite,
    device: &mut D,
    now_s: f64,
    fe_received_n: Option<f64>,
    dt_s: f64,
) -> (MasterSensors, MasterCycleOutputs, f64) {
    master_sample_linked(site, device, now_s, fe_received_n, 1.0, dt_s)
}

/// [`master_sample`] with the link gain of [`MasterSite::step_linked`]:
/// the simulated hand feels the force the handle renders.
#[inline]
pub fn master_sample_linked<D: MasterDevice + ?Sized>(
    site: &mut MasterSite,
    device: &mut D,
    now_s: f64,
    fe_received_n: Option<f64>,
    link_gain: f64,
    dt_s: f64,
) -> (MasterSensors, MasterCycleOutputs, f64) {
    let sensors = device.read(now_s);
    let out = site.step_linked(&sensors, fe_received_n, link_gain, dt_s);
    device.reflected_force_hint(out.rendered_force_n);
    let torque = device.write_torque(out.torque_nm, dt_s);
    (sensors, out, torque)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    const DT: f64 = 1e-4;

    fn site() -> MasterSite {
        MasterSite::new(Config::preset("paper").unwrap().master_site_params()).unwrap()
    }

    fn sensors(angle_rad: f64, operator_force_n: f64) -> MasterSensors {
        MasterSensors {
            angle_rad,
            operator_force_n,
        }
    }

    #[test]
    fn refused_input_gives_zero_torque_and_is_counted() {
        let mut m = site();
        // A pushing operator: the controller commands a torque.
        let mut o = MasterCycleOutputs::default();
        for k in 0..100 {
            o = m.step(&sensors(0.001 * k as f64, 0.5), Some(1e-3), DT);
        }
        assert!(!o.refused);
        assert!(o.torque_nm.abs() > 1e-4, "torque {}", o.torque_nm);
        for (k, bad) in [
            sensors(f64::NAN, 0.5),
            sensors(0.1, f64::INFINITY),
            sensors(f64::NEG_INFINITY, f64::NAN),
        ]
        .iter()
        .enumerate()
        {
            let o = m.step(bad, Some(1e-3), DT);
            assert!(o.refused);
            assert_eq!(o.torque_nm, 0.0);
            assert!(o.theta_rad.is_finite() && o.theta_ddot_rad_s2.is_finite());
            assert_eq!(m.refused(), k as u64 + 1);
        }
        // A NaN force from the wire is refused the same way.
        let o = m.step(&sensors(0.1, 0.5), Some(f64::NAN), DT);
        assert!(o.refused && o.torque_nm == 0.0);
        assert_eq!(m.refused(), 4);
        // And good input works again.
        let o = m.step(&sensors(0.1, 0.5), Some(1e-3), DT);
        assert!(!o.refused && o.torque_nm != 0.0);
    }

    #[test]
    fn first_sample_starts_the_velocity_estimate_at_rest() {
        let mut m = site();
        // Far from 0 at the first sample: no velocity spike.
        let o = m.step(&sensors(2.5, 0.0), None, DT);
        assert_eq!(o.theta_dot_rad_s, 0.0);
        assert_eq!(o.reflected_force_n, 0.0);
        let o = m.step(&sensors(2.5, 0.0), None, DT);
        assert!(o.theta_dot_rad_s.abs() < 1e-12);
    }
}
