//! Master impedance control (DESIGN §2, eqs. 1, 9, 10): the motorised handle
//! is made to feel like the desired impedance j̄m, b̄m, k̄m driven by the
//! operator's force and the reflected, scaled cell force.

use super::filter::{FilterSpec, LowPass};
use super::{check_finite, non_negative, positive, ControlError};

/// Parameters of the master controller. Rotational quantities are about the
/// motor axis; forces act at the lever arm.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MasterParams {
    /// Identified motor inertia jm [kg m^2].
    pub plant_inertia_kg_m2: f64,
    /// Identified motor damping bm [N m s/rad].
    pub plant_damping_n_m_s_per_rad: f64,
    /// Identified motor stiffness km [N m/rad].
    pub plant_stiffness_n_m_per_rad: f64,
    /// Desired inertia j̄m [kg m^2].
    pub desired_inertia_kg_m2: f64,
    /// Desired damping b̄m [N m s/rad].
    pub desired_damping_n_m_s_per_rad: f64,
    /// Desired stiffness k̄m [N m/rad].
    pub desired_stiffness_n_m_per_rad: f64,
    /// Lever arm Lm from the axis to the handle's load cell [m].
    pub lever_arm_m: f64,
    /// Force scale kf: handle newtons per cell newton [-].
    pub force_scale: f64,
    /// Ff, the low-pass on the received cell force (the stability model's Ff).
    pub force_filter: FilterSpec,
    /// The motor torque command is clamped to +- this [N m].
    pub torque_limit_nm: f64,
    /// Loop rate the force filter is discretised at [Hz].
    pub sample_rate_hz: f64,
}

impl MasterParams {
    /// Range checks; the error names the field.
    pub fn validate(&self) -> Result<(), ControlError> {
        positive("plant_inertia_kg_m2", self.plant_inertia_kg_m2)?;
        non_negative(
            "plant_damping_n_m_s_per_rad",
            self.plant_damping_n_m_s_per_rad,
        )?;
        non_negative(
            "plant_stiffness_n_m_per_rad",
            self.plant_stiffness_n_m_per_rad,
        )?;
        positive("desired_inertia_kg_m2", self.desired_inertia_kg_m2)?;
        non_negative(
            "desired_damping_n_m_s_per_rad",
            self.desired_damping_n_m_s_per_rad,
        )?;
        non_negative(
            "desired_stiffness_n_m_per_rad",
            self.desired_stiffness_n_m_per_rad,
        )?;
        positive("lever_arm_m", self.lever_arm_m)?;
        crate::config::ScalingConfig::check_force_scale(self.force_scale)
            .map_err(|why| ControlError::bad("force_scale", self.force_scale, why))?;
        positive("torque_limit_nm", self.torque_limit_nm)?;
        positive("sample_rate_hz", self.sample_rate_hz)?;
        Ok(())
    }
}

/// What the master loop measures or receives each sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MasterInputs {
    /// Handle angle theta [rad].
    pub theta_rad: f64,
    /// Its rate theta' [rad/s] (e.g. from a [`super::filter::StateVariableFilter`]).
    pub theta_dot_rad_s: f64,
    /// Operator force Fh from the handle's load cell [N].
    pub operator_force_n: f64,
    /// Cell force as received from the slave, Fe(t - T2), before Ff [N].
    pub fe_received_n: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct MasterOutputs {
    /// Motor torque command um, clamped to the limit [N m].
    pub torque_nm: f64,
    /// The force the operator should feel, kf Ff(Fe) [N].
    pub reflected_force_n: f64,
    /// The torque limit clipped the command: the handle does not feel the
    /// desired impedance this sample.
    pub saturated: bool,
}

/// Master impedance controller.
#[derive(Debug, Clone)]
pub struct MasterController {
    p: MasterParams,
    force_filter: LowPass,
}

impl MasterController {
    pub fn new(p: MasterParams) -> Result<MasterController, ControlError> {
        p.validate()?;
        let force_filter = LowPass::new(p.force_filter, p.sample_rate_hz)
            .map_err(|e| e.prefixed("force_filter.order", "force_filter.cutoff_hz"))?;
        Ok(MasterController { p, force_filter })
    }

    pub fn params(&self) -> &MasterParams {
        &self.p
    }

    /// Ff as the loop runs it (for the as-built two-port, DESIGN §12).
    pub fn force_filter(&self) -> &LowPass {
        &self.force_filter
    }

    /// Start with the force filter at rest at `fe_received_n`.
    pub fn reset(&mut self, fe_received_n: f64) {
        self.force_filter.reset(if fe_received_n.is_finite() {
            fe_received_n
        } else {
            0.0
        });
    }

    /// One sample. A non-finite input or `dt_s` is refused and leaves the
    /// state as it was; the caller holds its last torque or stops. `dt_s`
    /// only has to be a positive number: the law is static apart from Ff,
    /// which runs at `sample_rate_hz`.
    pub fn step(&mut self, i: &MasterInputs, dt_s: f64) -> Result<MasterOutputs, ControlError> {
        self.step_shaped(i, dt_s, |_| 0.0)
    }

    /// [`MasterController::step`] with a force added to the reflected one
    /// before the law: `extra` gets kf Ff(Fe received) [N] and returns the
    /// force to add [N] (the passivity layer's damper, DESIGN eq. 13.7). It
    /// is called only for an input the law takes.
    pub fn step_shaped(
        &mut self,
        i: &MasterInputs,
        dt_s: f64,
        extra: impl FnOnce(f64) -> f64,
    ) -> Result<MasterOutputs, ControlError> {
        check_finite("theta_rad", i.theta_rad)?;
        check_finite("theta_dot_rad_s", i.theta_dot_rad_s)?;
        check_finite("operator_force_n", i.operator_force_n)?;
        check_finite("fe_received_n", i.fe_received_n)?;
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(ControlError::NonFinite {
                name: "dt_s",
                value: dt_s,
            });
        }
        let p = &self.p;
        let (jm, bm, km) = (
            p.plant_inertia_kg_m2,
            p.plant_damping_n_m_s_per_rad,
            p.plant_stiffness_n_m_per_rad,
        );
        let (jd, bd, kd) = (
            p.desired_inertia_kg_m2,
            p.desired_damping_n_m_s_per_rad,
            p.desired_stiffness_n_m_per_rad,
        );
        let lm = p.lever_arm_m;
        // Ff on the received force: what the operator feels and what the
        // stability model's h12 contains.
        let filtered = p.force_scale * self.force_filter.step(i.fe_received_n);
        let added = extra(filtered);
        let reflected = filtered + if added.is_finite() { added } else { 0.0 };
        let r = jm / jd;
        // eq. 10 (DESIGN §2): substitute theta'' of eq. 9 into eq. 1.
        let um = (bm - r * bd) * i.theta_dot_rad_s
            + (km - r * kd) * i.theta_rad
            + (r - 1.0) * lm * i.operator_force_n
            - r * lm * reflected;
        let torque = um.clamp(-p.torque_limit_nm, p.torque_limit_nm);
        Ok(MasterOutputs {
            torque_nm: torque,
            reflected_force_n: reflected,
            saturated: torque != um,
        })
    }
}
