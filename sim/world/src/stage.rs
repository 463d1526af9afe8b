//! Piezo stage truth (PI P-611.1S class, 100 um, E-500/E-501 amplifier).
//!
//! DESIGN §3/§6: ms xs'' + bs xs' + ks xs = ks (d v_p - h + c) - Fe, where
//! - v_p is the piezo voltage: amplifier input clamped to its range, times
//!   the amplifier gain, slew-rate limited;
//! - h is Bouc-Wen hysteresis (NOT Prandtl-Ishlinskii: the controller uses
//!   PI, so the truth must not), integrated in the voltage domain because
//!   the law is rate independent:
//!   h' = alpha d v' - beta |v'| h |h|^(n-1) - gamma v' |h|^n;
//! - c is creep, a sum of first-order (Kelvin-Voigt) elements
//!   tau_i c_i' = g_i (d v_p - h) - c_i, which approximates logarithmic creep
//!   when the tau_i are spread over decades;
//! - ms, bs, ks are deliberately off the controller's nominal Table 1 values
//!   (mass +20%, damping -18%, stiffness +15%).
//!
//! The mechanics are integrated with the trapezoidal rule (A-stable, 2nd
//! order; the 58 Hz mode is resolved at any control rate), the hysteresis
//! with midpoint substeps no larger than `max_hysteresis_substep_v`.
//! The sensors (strain gauge, needle load cell) are at the end of the file.

use super::integrate::Trapezoid2;
use super::sensor::{Adc, DelayLine, FirstOrderLag, MAX_DELAY_SAMPLES};
use super::{check_finite, check_non_negative, check_positive, invalid, WorldError};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

/// The stage the controller assumes: Table 1 of the paper, as the `paper`
/// preset states it (`slave.plant`: ms [kg], bs [N s/m], ks [N/m]); the
/// truth's defaults are set off it.
pub fn nominal_plant() -> teleop_common::config::LinearImpedance {
    crate::table1().slave.plant
}
/// Most creep elements a stage has.
pub const MAX_CREEP_ELEMENTS: usize = 4;

/// Parameters of the stage truth and its sensors. SI units throughout.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StageParams {
    /// Moving mass [kg]. Default 2.604 = nominal 2.17 x 1.20.
    pub mass_kg: f64,
    /// Viscous damping [N s/m]. Default 883.96 = nominal 1078 x 0.82.
    pub damping_n_s_per_m: f64,
    /// Stiffness [N/m]. Default 3.45e5 = nominal 3e5 x 1.15.
    pub stiffness_n_per_m: f64,
    /// Nominal travel [m], for limits and % of travel. Default 100e-6.
    pub travel_m: f64,
    /// Piezo gain d: quasi-static displacement per piezo volt before
    /// hysteresis [m/V]. Default 1.27e-6 (a 0..100 V loop spans 99.6 um).
    pub piezo_gain_m_per_v: f64,
    /// Bouc-Wen alpha [-]: share of d v that the hysteresis state follows.
    /// Default 0.30.
    pub bouc_wen_alpha: f64,
    /// Bouc-Wen beta [1/V^n] (the law is written for H = h/d in volts).
    /// Default 0.014.
    pub bouc_wen_beta_per_v: f64,
    /// Bouc-Wen gamma [1/V^n]. Default 0.006.
    pub bouc_wen_gamma_per_v: f64,
    /// Bouc-Wen exponent n [-], >= 1. Default 1 (fast path; other n cost a
    /// `powf` per substep).
    pub bouc_wen_n: f64,
    /// Largest piezo-voltage increment of one hysteresis substep [V].
    /// Default 0.5.
    pub max_hysteresis_substep_v: f64,
    /// Creep element gains g_i [-] (fraction of d v - h each adds at
    /// steady state). Default [0.01, 0.01, 0.01].
    pub creep_gains: Vec<f64>,
    /// Creep element time constants tau_i [s], same length as
    /// `creep_gains`. Default [0.1, 1, 10] (about 1% per decade).
    pub creep_time_constants_s: Vec<f64>,
    /// Lowest amplifier input voltage [V]. Default -2 (E-501).
    pub input_min_v: f64,
    /// Highest amplifier input voltage [V]. Default 12 (E-501).
    pub input_max_v: f64,
    /// Amplifier gain, piezo volts per input volt [V/V]. Default 10.
    pub amplifier_gain: f64,
    /// Slew-rate limit of the piezo voltage [V/s]. Default 5e4 (a small
    /// amplifier into 1.5 uF; 140 V takes 2.8 ms).
    pub slew_rate_v_per_s: f64,
    /// Strain-gauge white noise [m RMS]. Default 1e-9.
    pub position_noise_m: f64,
    /// Position ADC resolution [bits]; 0 = no quantisation. Default 16.
    pub position_adc_bits: u32,
    /// Lower end of the position ADC range [m]. Default -10e-6.
    pub position_adc_min_m: f64,
    /// Upper end of the position ADC range [m]. Default 110e-6 (LSB 1.83 nm).
    pub position_adc_max_m: f64,
    /// Latency of the position reading [samples], 0..=7. Default 1.
    pub position_delay_samples: usize,
    /// Needle load-cell white noise [N RMS]. Default 10e-6.
    pub force_noise_n: f64,
    /// Needle load-cell first-order bandwidth [Hz]; 0 = unfiltered.
    /// Default 1000.
    pub force_bandwidth_hz: f64,
    /// Latency of the force reading [samples], 0..=7. Default 0.
    pub force_delay_samples: usize,
}

impl Default for StageParams {
    fn default() -> Self {
        let nominal = nominal_plant();
        Self {
            mass_kg: nominal.mass * 1.20,
            damping_n_s_per_m: nominal.damping * 0.82,
            stiffness_n_per_m: nominal.stiffness * 1.15,
            travel_m: 100e-6,
            piezo_gain_m_per_v: 1.27e-6,
            bouc_wen_alpha: 0.30,
            bouc_wen_beta_per_v: 0.014,
            bouc_wen_gamma_per_v: 0.006,
            bouc_wen_n: 1.0,
            max_hysteresis_substep_v: 0.5,
            creep_gains: vec![0.01, 0.01, 0.01],
            creep_time_constants_s: vec![0.1, 1.0, 10.0],
            input_min_v: -2.0,
            input_max_v: 12.0,
            amplifier_gain: 10.0,
            slew_rate_v_per_s: 5e4,
            position_noise_m: 1e-9,
            position_adc_bits: 16,
            position_adc_min_m: -10e-6,
            position_adc_max_m: 110e-6,
            position_delay_samples: 1,
            force_noise_n: 10e-6,
            force_bandwidth_hz: 1000.0,
            force_delay_samples: 0,
        }
    }
}

impl StageParams {
    /// Check every field; the error names the bad key (`stage.<field>`).
    pub fn validate(&self) -> Result<(), WorldError> {
        check_positive("stage.mass_kg", self.mass_kg)?;
        check_positive("stage.damping_n_s_per_m", self.damping_n_s_per_m)?;
        check_positive("stage.stiffness_n_per_m", self.stiffness_n_per_m)?;
        check_positive("stage.travel_m", self.travel_m)?;
        check_positive("stage.piezo_gain_m_per_v", self.piezo_gain_m_per_v)?;
        check_non_negative("stage.bouc_wen_alpha", self.bouc_wen_alpha)?;
        if self.bouc_wen_alpha >= 1.0 {
            return Err(invalid(
                "stage.bouc_wen_alpha",
                format!(
                    "must be < 1 or the loop inverts (got {})",
                    self.bouc_wen_alpha
                ),
            ));
        }
        check_non_negative("stage.bouc_wen_beta_per_v", self.bouc_wen_beta_per_v)?;
        check_finite("stage.bouc_wen_gamma_per_v", self.bouc_wen_gamma_per_v)?;
        if self.bouc_wen_beta_per_v + self.bouc_wen_gamma_per_v <= 0.0 && self.bouc_wen_alpha > 0.0
        {
            return Err(invalid(
                "stage.bouc_wen_gamma_per_v",
                "beta + gamma must be > 0 or the hysteresis state is unbounded",
            ));
        }
        if !(self.bouc_wen_n.is_finite() && self.bouc_wen_n >= 1.0) {
            return Err(invalid(
                "stage.bouc_wen_n",
                format!("must be finite and >= 1 (got {})", self.bouc_wen_n),
            ));
        }
        check_positive(
            "stage.max_hysteresis_substep_v",
            self.max_hysteresis_substep_v,
        )?;
        if self.creep_gains.len() != self.creep_time_constants_s.len() {
            return Err(invalid(
                "stage.creep_time_constants_s",
                format!(
                    "needs one entry per creep gain ({} gains, {} time constants)",
                    self.creep_gains.len(),
                    self.creep_time_constants_s.len()
                ),
            ));
        }
        if self.creep_gains.len() > MAX_CREEP_ELEMENTS {
            return Err(invalid(
                "stage.creep_gains",
                format!("at most {MAX_CREEP_ELEMENTS} creep elements"),
            ));
        }
        for &g in &self.creep_gains {
            check_non_negative("stage.creep_gains", g)?;
        }
        for &tau in &self.creep_time_constants_s {
            check_positive("stage.creep_time_constants_s", tau)?;
        }
        check_finite("stage.input_min_v", self.input_min_v)?;
        check_finite("stage.input_max_v", self.input_max_v)?;
        if self.input_min_v >= self.input_max_v {
            return Err(invalid(
                "stage.input_max_v",
                format!(
                    "must be > input_min_v ({} >= {})",
                    self.input_min_v, self.input_max_v
                ),
            ));
        }
        check_positive("stage.amplifier_gain", self.amplifier_gain)?;
        check_positive("stage.slew_rate_v_per_s", self.slew_rate_v_per_s)?;
        check_non_negative("stage.position_noise_m", self.position_noise_m)?;
        if self.position_adc_bits > 32 {
            return Err(invalid("stage.position_adc_bits", "must be <= 32"));
        }
        check_finite("stage.position_adc_min_m", self.position_adc_min_m)?;
        check_finite("stage.position_adc_max_m", self.position_adc_max_m)?;
        if self.position_adc_min_m >= self.position_adc_max_m {
            return Err(invalid(
                "stage.position_adc_max_m",
                "must be > position_adc_min_m",
            ));
        }
        if self.position_delay_samples > MAX_DELAY_SAMPLES {
            return Err(invalid(
                "stage.position_delay_samples",
                format!("must be <= {MAX_DELAY_SAMPLES}"),
            ));
        }
        check_non_negative("stage.force_noise_n", self.force_noise_n)?;
        check_non_negative("stage.force_bandwidth_hz", self.force_bandwidth_hz)?;
        if self.force_delay_samples > MAX_DELAY_SAMPLES {
            return Err(invalid(
                "stage.force_delay_samples",
                format!("must be <= {MAX_DELAY_SAMPLES}"),
            ));
        }
        Ok(())
    }
}

/// Inputs of one plant step.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StagePlantInputs {
    /// Commanded amplifier input voltage [V]; NaN holds the last voltage.
    pub input_voltage_v: f64,
    /// Force the cell exerts against the needle, Fe [N], held over the step.
    pub external_force_n: f64,
}

/// The plant's true state (for records and plots).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StagePlantState {
    /// True stage (needle) position [m].
    pub position_m: f64,
    /// True stage velocity [m/s].
    pub velocity_m_s: f64,
    /// Amplifier input voltage actually applied, after clamp and slew [V].
    pub input_voltage_v: f64,
    /// Voltage at the piezo [V].
    pub piezo_voltage_v: f64,
    /// Bouc-Wen state h [m].
    pub hysteresis_m: f64,
    /// Sum of the creep elements [m].
    pub creep_m: f64,
    /// Quasi-static drive d v_p - h + creep [m] (position the stage settles
    /// to without load).
    pub drive_m: f64,
}

/// The stage's physics: amplifier, Bouc-Wen hysteresis, creep, mechanics.
#[derive(Debug, Clone)]
pub struct StagePlant {
    p: StageParams,
    n_creep: usize,
    creep_gain: [f64; MAX_CREEP_ELEMENTS],
    creep_tau_s: [f64; MAX_CREEP_ELEMENTS],
    creep: [f64; MAX_CREEP_ELEMENTS],
    /// Cached per dt: creep update gains and the trapezoid step.
    cached_dt_s: f64,
    creep_coef: [f64; MAX_CREEP_ELEMENTS],
    mechanics: Trapezoid2,
    state: StagePlantState,
}

impl StagePlant {
    /// At rest at 0 V, no hysteresis or creep. Params must be valid.
    pub fn new(params: &StageParams) -> Self {
        let n_creep = params.creep_gains.len().min(MAX_CREEP_ELEMENTS);
        let mut creep_gain = [0.0; MAX_CREEP_ELEMENTS];
        let mut creep_tau_s = [1.0; MAX_CREEP_ELEMENTS];
        creep_gain[..n_creep].copy_from_slice(&params.creep_gains[..n_creep]);
        creep_tau_s[..n_creep].copy_from_slice(&params.creep_time_constants_s[..n_creep]);
        Self {
            p: params.clone(),
            n_creep,
            creep_gain,
            creep_tau_s,
            creep: [0.0; MAX_CREEP_ELEMENTS],
            cached_dt_s: f64::NAN,
            creep_coef: [0.0; MAX_CREEP_ELEMENTS],
            mechanics: Trapezoid2::identity(),
            state: StagePlantState::default(),
        }
    }

    pub fn params(&self) -> &StageParams {
        &self.p
    }

    pub fn state(&self) -> &StagePlantState {
        &self.state
    }

    /// Recompute the per-dt coefficients (only when dt changes).
    fn cache(&mut self, dt_s: f64) {
        if dt_s == self.cached_dt_s {
            return;
        }
        self.cached_dt_s = dt_s;
        for i in 0..self.n_creep {
            self.creep_coef[i] = 1.0 - (-dt_s / self.creep_tau_s[i]).exp();
        }
        self.mechanics = Trapezoid2::new(
            self.p.mass_kg,
            self.p.damping_n_s_per_m,
            self.p.stiffness_n_per_m,
            dt_s,
        );
    }

    /// Bouc-Wen increment of h for a piezo-voltage increment dv [V].
    #[inline]
    fn bouc_wen_dh(&self, h: f64, dv: f64) -> f64 {
        let p = &self.p;
        let ah = h.abs();
        if p.bouc_wen_n == 1.0 {
            p.bouc_wen_alpha * p.piezo_gain_m_per_v * dv
                - p.bouc_wen_beta_per_v * dv.abs() * h
                - p.bouc_wen_gamma_per_v * dv * ah
        } else {
            // |h|^n with h in m is tiny; the law is written for h in the
            // units of d v, so scale to volts and back.
            let hv = h / p.piezo_gain_m_per_v;
            let ahv = hv.abs();
            let an1 = ahv.powf(p.bouc_wen_n - 1.0);
            p.piezo_gain_m_per_v
                * (p.bouc_wen_alpha * dv
                    - p.bouc_wen_beta_per_v * dv.abs() * hv * an1
                    - p.bouc_wen_gamma_per_v * dv * ahv * an1)
        }
    }

    /// Advance by `dt_s`; returns the state at the end of the step.
    /// `dt_s` <= 0 or non-finite leaves the state untouched.
    #[inline]
    pub fn step(&mut self, inputs: StagePlantInputs, dt_s: f64) -> StagePlantState {
        if !(dt_s > 0.0 && dt_s.is_finite()) {
            return self.state;
        }
        self.cache(dt_s);
        let p = &self.p;
        let s = self.state;

        // Amplifier: clamp, gain, slew limit (NaN holds the last voltage).
        let input = if inputs.input_voltage_v.is_nan() {
            s.input_voltage_v
        } else {
            inputs.input_voltage_v.clamp(p.input_min_v, p.input_max_v)
        };
        let max_dv = p.slew_rate_v_per_s * dt_s;
        let dv_total = (input * p.amplifier_gain - s.piezo_voltage_v).clamp(-max_dv, max_dv);
        let v_end = s.piezo_voltage_v + dv_total;

        // Bouc-Wen in the voltage domain, midpoint substeps.
        let mut h = s.hysteresis_m;
        if dv_total.abs() <= p.max_hysteresis_substep_v {
            // The usual case at 10 kHz: one substep, no division.
            if dv_total != 0.0 {
                let h_mid = h + self.bouc_wen_dh(h, 0.5 * dv_total);
                h += self.bouc_wen_dh(h_mid, dv_total);
            }
        } else {
            // Truncation + 1 (at most one more than ceil) avoids a libm
            // `ceil` call on the baseline x86-64 target.
            let n_sub = ((dv_total.abs() / p.max_hysteresis_substep_v) as u32)
                .saturating_add(1)
                .min(100_000);
            let dv = dv_total / n_sub as f64;
            for _ in 0..n_sub {
                let h_mid = h + self.bouc_wen_dh(h, 0.5 * dv);
                h += self.bouc_wen_dh(h_mid, dv);
            }
        }
        let x_lin = p.piezo_gain_m_per_v * v_end - h;

        // Creep: exact first-order update with x_lin held over the step.
        let mut creep = 0.0;
        for i in 0..self.n_creep {
            self.creep[i] += self.creep_coef[i] * (self.creep_gain[i] * x_lin - self.creep[i]);
            creep += self.creep[i];
        }
        let drive = x_lin + creep;

        // Mechanics (eq. 6 with the truth's parameters): trapezoid, drive
        // averaged over the step, Fe held.
        let u = p.stiffness_n_per_m * 0.5 * (s.drive_m + drive) - inputs.external_force_n;
        let u = if u.is_finite() {
            u
        } else {
            p.stiffness_n_per_m * drive
        };
        let (x, v) = self.mechanics.step(s.position_m, s.velocity_m_s, u);

        self.state = StagePlantState {
            position_m: x,
            velocity_m_s: v,
            input_voltage_v: v_end / p.amplifier_gain,
            piezo_voltage_v: v_end,
            hysteresis_m: h,
            creep_m: creep,
            drive_m: drive,
        };
        self.state
    }
}

/// One sample of the slave's sensors, before the delay line.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct StageSample {
    /// Strain-gauge reading [m].
    pub position_m: f64,
    /// Needle load-cell reading [N].
    pub force_n: f64,
}

/// Strain gauge (white noise, ADC, delay) and needle load cell (first-order
/// bandwidth, white noise, delay).
#[derive(Debug, Clone)]
pub struct StageSensorModel {
    position_noise_m: f64,
    force_noise_n: f64,
    adc: Adc,
    force_lag: FirstOrderLag,
    position_delay: DelayLine,
    force_delay: DelayLine,
}

impl StageSensorModel {
    /// Sensors reading a stage at rest at `position_m` with no force.
    pub fn new(p: &StageParams, position_m: f64) -> Self {
        let adc = Adc::new(
            p.position_adc_min_m,
            p.position_adc_max_m,
            p.position_adc_bits,
        );
        let x0 = adc.convert(position_m);
        Self {
            position_noise_m: p.position_noise_m,
            force_noise_n: p.force_noise_n,
            adc,
            force_lag: FirstOrderLag::new(p.force_bandwidth_hz, 0.0),
            position_delay: DelayLine::new(p.position_delay_samples, x0),
            force_delay: DelayLine::new(p.force_delay_samples, 0.0),
        }
    }

    /// Position ADC code size [m].
    pub fn position_lsb_m(&self) -> f64 {
        self.adc.lsb()
    }

    /// Take one sample of the true position and force at the end of a step.
    #[inline]
    pub fn sample(&mut self, position_m: f64, force_n: f64, dt_s: f64, rng: &mut ChaCha8Rng) {
        let nx: f64 = StandardNormal.sample(rng);
        let nf: f64 = StandardNormal.sample(rng);
        self.position_delay
            .push(self.adc.convert(position_m + self.position_noise_m * nx));
        let f = self.force_lag.step(force_n, dt_s);
        self.force_delay.push(f + self.force_noise_n * nf);
    }

    /// The reading the controller sees now (after the delays).
    #[inline]
    pub fn output(&self) -> StageSample {
        StageSample {
            position_m: self.position_delay.output(),
            force_n: self.force_delay.output(),
        }
    }
}
