//! Slave control: sliding-mode impedance control with perturbation
//! estimation (SMCPE), DESIGN §4 clean form of eqs. 11-30. The inverse
//! hysteresis is whatever [`Compensator`] is plugged in.

use super::filter::{FilterSpec, LowPass, StateVariableFilter};
use super::sampled::{zero_order_hold, HeldSecondOrder};
use super::{check_finite, non_negative, positive, ControlError};
use crate::hysteresis::Compensator;
use nalgebra::Complex;

/// Parameters of the slave controller.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveParams {
    /// Identified stage mass ms [kg].
    pub plant_mass_kg: f64,
    /// Identified stage damping bs [N s/m].
    pub plant_damping_n_s_per_m: f64,
    /// Identified stage stiffness ks [N/m]; H_F = ks Hx.
    pub plant_stiffness_n_per_m: f64,
    /// Desired mass m̄s [kg].
    pub desired_mass_kg: f64,
    /// Desired damping b̄s [N s/m].
    pub desired_damping_n_s_per_m: f64,
    /// Desired stiffness k̄s [N/m].
    pub desired_stiffness_n_per_m: f64,
    /// Switching gain gamma [N]; must exceed |P - Pest|.
    pub gamma_n: f64,
    /// Boundary-layer width phi, in units of S [m/s].
    pub phi_m_per_s: f64,
    /// Linear gain lambda on S [N s/m].
    pub lambda_n_s_per_m: f64,
    /// Position scale kp: stage metres per handle radian [m/rad].
    pub position_scale_m_per_rad: f64,
    /// Fp, the low-pass on the received reference (the stability model's Fp),
    /// applied alike to xr, xr' and xr''.
    pub reference_filter: FilterSpec,
    /// Cutoff of the order-2 Butterworth estimator F run on xs, Fe, the past
    /// uF and the reference [Hz]. It must sit well above the sliding loop's
    /// bandwidth (gamma/phi + lambda) / (2 pi ms), ~370 Hz with the paper's
    /// gains: F's lag sits inside that loop. Linearised at 10 kHz, the
    /// smallest |1 + L(jw)| of the loop is 0.13 at 300 Hz (0.04 with a
    /// one-sample-late sensor: a 270 Hz ringing) against 0.59 (0.26) at
    /// 1 kHz; 1 nm of sensor noise then costs ~30 mV RMS of command and
    /// ~0.6 nm of stage motion. 1 kHz is the recommended value.
    pub estimator_cutoff_hz: f64,
    /// Lowest amplifier input [V].
    pub v_min_v: f64,
    /// Highest amplifier input [V].
    pub v_max_v: f64,
    /// Largest change of the command per second [V/s]; `f64::INFINITY` for none.
    pub slew_v_per_s: f64,
    /// Loop rate the filters are discretised at [Hz].
    pub sample_rate_hz: f64,
}

impl SlaveParams {
    /// Range checks; the error names the field.
    pub fn validate(&self) -> Result<(), ControlError> {
        positive("plant_mass_kg", self.plant_mass_kg)?;
        non_negative("plant_damping_n_s_per_m", self.plant_damping_n_s_per_m)?;
        positive("plant_stiffness_n_per_m", self.plant_stiffness_n_per_m)?;
        positive("desired_mass_kg", self.desired_mass_kg)?;
        non_negative("desired_damping_n_s_per_m", self.desired_damping_n_s_per_m)?;
        non_negative("desired_stiffness_n_per_m", self.desired_stiffness_n_per_m)?;
        non_negative("gamma_n", self.gamma_n)?;
        positive("phi_m_per_s", self.phi_m_per_s)?;
        non_negative("lambda_n_s_per_m", self.lambda_n_s_per_m)?;
        positive("position_scale_m_per_rad", self.position_scale_m_per_rad)?;
        positive("sample_rate_hz", self.sample_rate_hz)?;
        positive("estimator_cutoff_hz", self.estimator_cutoff_hz)?;
        check_finite("v_min_v", self.v_min_v)
            .map_err(|_| ControlError::bad("v_min_v", self.v_min_v, "must be a finite number"))?;
        check_finite("v_max_v", self.v_max_v)
            .map_err(|_| ControlError::bad("v_max_v", self.v_max_v, "must be a finite number"))?;
        if self.v_max_v <= self.v_min_v {
            return Err(ControlError::bad(
                "v_max_v",
                self.v_max_v,
                "must exceed v_min_v",
            ));
        }
        if self.slew_v_per_s.is_nan() || self.slew_v_per_s <= 0.0 {
            return Err(ControlError::bad(
                "slew_v_per_s",
                self.slew_v_per_s,
                "must be > 0 (infinity for no limit)",
            ));
        }
        Ok(())
    }
}

/// What the slave loop measures or receives each sample.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SlaveInputs {
    /// Measured stage position xs [m].
    pub xs_m: f64,
    /// Measured needle/cell force Fe [N].
    pub fe_n: f64,
    /// Master angle theta as received [rad].
    pub theta_rad: f64,
    /// Master rate theta' as received [rad/s].
    pub theta_dot_rad_s: f64,
    /// Master's desired acceleration theta''_d as received [rad/s^2].
    pub theta_ddot_rad_s2: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SlaveOutputs {
    /// Amplifier input, saturated to v_min..v_max and slew-limited [V].
    pub voltage_v: f64,
    /// Force command uF before the inverse hysteresis [N].
    pub uf_n: f64,
    /// Sliding variable S [m/s].
    pub s_m_per_s: f64,
    /// Perturbation estimate Pest [N].
    pub pest_n: f64,
    /// Tracking error e = xs - xr (measured xs, filtered reference) [m].
    pub error_m: f64,
    /// Position reference xr = Fp(kp theta) [m].
    pub reference_m: f64,
    /// The voltage was clipped (range or slew) this sample.
    pub saturated: bool,
}

/// SMCPE slave controller with inverse-hysteresis compensator `C`.
///
/// Signal flow per sample, all with the one estimator filter F (order-2
/// Butterworth at `estimator_cutoff_hz`) wherever a measured signal meets a
/// model term:
/// - Pest = ms F[xs]'' + bs F[xs]' + ks F[xs] + F[Fe] - F[uF(t - d)]
///   (eqs. 17-18 corrected): a disturbance observer with Q-filter F;
/// - e = F[xs] - F[xr], e' = F[xs]' - F[xr']: the error compares filtered
///   position with the equally filtered reference, so the filter's lag does
///   not become a tracking error (comparing F[xs] with raw xr makes the stage
///   lead the reference by the filter's group delay, 0.23 ms at 1 kHz: 55 nm
///   of error on a 2 Hz, 20 um sine instead of 0.5 nm);
/// - S = e' + (b̄s e + integral(k̄s e + F[Fe]) dt) / m̄s (eq. 19): S = F[S_true],
///   so S -> 0 realises the desired impedance on the true error;
/// - uF = ms xr'' + bs F[xs]' + ks F[xs] + Fe - (ms/m̄s)(b̄s e' + k̄s e + Fe)
///   minus Pest, gamma sat(S/phi) and lambda S (eq. 21/30 corrected), with
///   the measured Fe where it cancels the plant's -Fe directly.
#[derive(Debug, Clone)]
pub struct Smcpe<C: Compensator> {
    p: SlaveParams,
    compensator: C,
    /// Fp on xr, xr', xr'': one spec, three signals.
    ref_x: LowPass,
    ref_v: LowPass,
    ref_a: LowPass,
    /// The estimator F on xs (with its derivatives), Fe, the past uF, and on
    /// xr and xr' for the error.
    est_x: StateVariableFilter,
    est_fe: StateVariableFilter,
    est_u: StateVariableFilter,
    est_xr: StateVariableFilter,
    est_vr: StateVariableFilter,
    /// integral of (k̄s e + F[Fe]) dt [N s]; S = e' + (b̄s e + this) / m̄s.
    integral_n_s: f64,
    /// The force believed applied over the last sample, for Pest [N].
    uf_applied_n: f64,
    /// Last voltage commanded [V].
    voltage_v: f64,
}

impl<C: Compensator> Smcpe<C> {
    /// Build at rest at xs = 0, Fe = 0, theta = 0, 0 V; call
    /// [`Smcpe::reset`] before engaging on a real stage.
    pub fn new(p: SlaveParams, compensator: C) -> Result<Smcpe<C>, ControlError> {
        p.validate()?;
        let fp = LowPass::new(p.reference_filter, p.sample_rate_hz)
            .map_err(|e| e.prefixed("reference_filter.order", "reference_filter.cutoff_hz"))?;
        let est = StateVariableFilter::new(p.estimator_cutoff_hz, p.sample_rate_hz)
            .map_err(|e| e.prefixed("estimator_cutoff_hz", "estimator_cutoff_hz"))?;
        let mut c = Smcpe {
            p,
            compensator,
            ref_x: fp,
            ref_v: fp,
            ref_a: fp,
            est_x: est,
            est_fe: est,
            est_u: est,
            est_xr: est,
            est_vr: est,
            integral_n_s: 0.0,
            uf_applied_n: 0.0,
            voltage_v: 0.0,
        };
        c.reset(&SlaveInputs::default(), 0.0);
        Ok(c)
    }

    pub fn params(&self) -> &SlaveParams {
        &self.p
    }
    pub fn compensator(&self) -> &C {
        &self.compensator
    }
    pub fn compensator_mut(&mut self) -> &mut C {
        &mut self.compensator
    }
    /// The last voltage commanded: what to hold if a step is refused [V].
    pub fn last_voltage_v(&self) -> f64 {
        self.voltage_v
    }

    /// Engage from where the stage is, without a jump: every filter at rest
    /// at its present input, S = 0. The force believed applied is ks Hx(v)
    /// for the voltage on the amplifier when the compensator predicts its
    /// displacement ([`Compensator::predicted_displacement_m`]; Pest then
    /// starts at the model's error, and with the reference at xs and Fe = 0
    /// the first command is the voltage already applied, even where the
    /// model is off), else the holding force ks xs + Fe (Pest = 0; the first
    /// command asks the compensator for xs). Otherwise the error then follows
    /// the desired impedance from rest. `applied_voltage_v` is the voltage on
    /// the amplifier now (the slew limit starts from it). Non-finite values
    /// are taken as 0. The compensator's own state is the caller's business:
    /// it must have been told that voltage.
    pub fn reset(&mut self, i: &SlaveInputs, applied_voltage_v: f64) {
        let f = |v: f64| if v.is_finite() { v } else { 0.0 };
        let kp = self.p.position_scale_m_per_rad;
        let (xs, fe) = (f(i.xs_m), f(i.fe_n));
        let xr = kp * f(i.theta_rad);
        let vr = kp * f(i.theta_dot_rad_s);
        self.ref_x.reset(xr);
        self.ref_v.reset(vr);
        self.ref_a.reset(kp * f(i.theta_ddot_rad_s2));
        self.est_x.reset(xs);
        self.est_fe.reset(fe);
        self.est_xr.reset(xr);
        self.est_vr.reset(vr);
        // The force believed applied: what the model says the voltage on
        // the amplifier does (H_F = ks Hx, eq. 4) when the compensator knows
        // it, else the holding force ks xs + Fe. With the former, Pest starts
        // at the model's error here and the first command is that voltage.
        self.uf_applied_n = match self.compensator.predicted_displacement_m() {
            Some(x) if x.is_finite() => self.p.plant_stiffness_n_per_m * x,
            _ => self.p.plant_stiffness_n_per_m * xs + fe,
        };
        self.est_u.reset(self.uf_applied_n);
        // S = e' + (b̄s e + I)/m̄s = 0 with e' = 0 - xr'.
        self.integral_n_s =
            self.p.desired_mass_kg * vr - self.p.desired_damping_n_s_per_m * (xs - xr);
        self.voltage_v = f(applied_voltage_v).clamp(self.p.v_min_v, self.p.v_max_v);
    }

    /// Follow a new reference while running, without a bump: the plant side
    /// (the estimator filter on xs, Fe and the past uF) keeps its state, so
    /// Pest keeps what it has learned (a hysteresis-model offset, say) and
    /// the command does not move; only the reference filters restart at rest
    /// at the new reference, and the integral is set so that S = 0. This is
    /// how a running controller takes a new session (after parking or
    /// Hold); [`Smcpe::reset`] is for one that was not running, and would
    /// here forget Pest and step the command toward the bare model inverse.
    /// Non-finite values are taken as 0.
    pub fn retarget(&mut self, i: &SlaveInputs) {
        let f = |v: f64| if v.is_finite() { v } else { 0.0 };
        let kp = self.p.position_scale_m_per_rad;
        let xr = kp * f(i.theta_rad);
        let vr = kp * f(i.theta_dot_rad_s);
        self.ref_x.reset(xr);
        self.ref_v.reset(vr);
        self.ref_a.reset(kp * f(i.theta_ddot_rad_s2));
        self.est_xr.reset(xr);
        self.est_vr.reset(vr);
        // S = e' + (b̄s e + I)/m̄s = 0 with e = F[xs] - xr, e' = F[xs]' - xr'.
        let x = self.est_x.state();
        self.integral_n_s =
            self.p.desired_mass_kg * (vr - x.dx) - self.p.desired_damping_n_s_per_m * (x.x - xr);
    }

    /// One sample (DESIGN §4). `dt_s` is the time since the last sample: it
    /// integrates S and scales the slew limit; the filters run at
    /// `sample_rate_hz`.
    ///
    /// A non-finite input or `dt_s` is refused with
    /// [`ControlError::NonFinite`] and the state is left as it was: the
    /// caller holds [`Smcpe::last_voltage_v`] (or goes safe). If the
    /// compensator returns a non-finite voltage the step is refused the same
    /// way (the filters have then advanced; the compensator is told the held
    /// voltage). No NaN ever reaches `voltage_v`.
    pub fn step(&mut self, i: &SlaveInputs, dt_s: f64) -> Result<SlaveOutputs, ControlError> {
        self.step_shaped(i, dt_s, |_| (0.0, 0.0))
    }

    /// [`Smcpe::step`] with the reference shaped after Fp: `shape` gets
    /// xr = Fp(kp theta) [m] and returns what to add to xr [m] and to xr'
    /// [m/s] (the passivity layer's drift and its rate, DESIGN eq. 13.11).
    /// It is called only for an input the law takes.
    pub fn step_shaped(
        &mut self,
        i: &SlaveInputs,
        dt_s: f64,
        shape: impl FnOnce(f64) -> (f64, f64),
    ) -> Result<SlaveOutputs, ControlError> {
        check_finite("xs_m", i.xs_m)?;
        check_finite("fe_n", i.fe_n)?;
        check_finite("theta_rad", i.theta_rad)?;
        check_finite("theta_dot_rad_s", i.theta_dot_rad_s)?;
        check_finite("theta_ddot_rad_s2", i.theta_ddot_rad_s2)?;
        if !(dt_s.is_finite() && dt_s > 0.0) {
            return Err(ControlError::NonFinite {
                name: "dt_s",
                value: dt_s,
            });
        }
        let p = &self.p;
        let (ms, bs, ks) = (
            p.plant_mass_kg,
            p.plant_damping_n_s_per_m,
            p.plant_stiffness_n_per_m,
        );
        let (md, bd, kd) = (
            p.desired_mass_kg,
            p.desired_damping_n_s_per_m,
            p.desired_stiffness_n_per_m,
        );
        let kp = p.position_scale_m_per_rad;

        // Reference (DESIGN §4, eq. 30): xr = kp theta, xr' = kp theta',
        // xr'' = kp theta''_d, each through Fp.
        let xr = self.ref_x.step(kp * i.theta_rad);
        let vr = self.ref_v.step(kp * i.theta_dot_rad_s);
        let ar = self.ref_a.step(kp * i.theta_ddot_rad_s2);
        let (dx, dv) = shape(xr);
        let (xr, vr) = (xr + dx, vr + dv);

        // The one estimator filter F on everything measured.
        let x = self.est_x.step(i.xs_m);
        let fe_f = self.est_fe.step(i.fe_n).x;
        let u_f = self.est_u.step(self.uf_applied_n).x;
        // eqs. 17-18 corrected (DESIGN §4): Pest = ms xs'' + bs xs' + ks xs
        // + Fe - uF(t - d), every term through F.
        let pest = ms * x.ddx + bs * x.dx + ks * x.x + fe_f - u_f;

        // Error e = xs - xr, both through F.
        let e = x.x - self.est_xr.step(xr).x;
        let de = x.dx - self.est_vr.step(vr).x;
        // eq. 19 integrated by parts: S = (1/m̄s) integral(Ie) dt with
        // Ie = m̄s e'' + b̄s e' + k̄s e + Fe (eq. 20).
        let s = de + (bd * e + self.integral_n_s) / md;
        let sat = (s / p.phi_m_per_s).clamp(-1.0, 1.0);
        // eq. 21/30 corrected (DESIGN §4).
        let uf = ms * ar + bs * x.dx + ks * x.x + i.fe_n
            - (ms / md) * (bd * de + kd * e + i.fe_n)
            - pest
            - p.gamma_n * sat
            - p.lambda_n_s_per_m * s;

        // v = Hx^-1(uF / ks) (H_F = ks Hx, eq. 4), then the amplifier range
        // and the slew limit.
        let v_raw = self.compensator.invert(uf / ks);
        if !v_raw.is_finite() {
            self.compensator.applied(self.voltage_v);
            return Err(ControlError::NonFinite {
                name: "voltage_v",
                value: v_raw,
            });
        }
        let max_step = p.slew_v_per_s * dt_s;
        let v = v_raw
            .clamp(self.voltage_v - max_step, self.voltage_v + max_step)
            .clamp(p.v_min_v, p.v_max_v);
        let saturated = v != v_raw;
        let increment_n_s = (kd * e + fe_f) * dt_s;
        // Anti-windup by conditional integration: while the stage does not
        // get uF, integrate only in the direction that leads out of the
        // saturation (a larger integral lowers uF, so when v_raw is above v
        // only positive increments). Freezing it outright latches: in Hold,
        // an integral frozen at the wrong value can hold the command at an
        // amplifier limit for ever, far from the safe position.
        if !saturated || increment_n_s * (v_raw - v) > 0.0 {
            self.integral_n_s += increment_n_s;
        }
        // Every sample, saturated or not: a compensator with a forward model
        // (PiCompensator) steps it with what the stage really got, so its
        // state never falls out of step with the stage.
        self.compensator.applied(v);
        if !saturated {
            self.uf_applied_n = uf;
        }
        // Else keep feeding Pest the last force known to be applied: Pest's
        // filter loop integrates like the integral of S and would wind up by
        // ~1e5 N within 0.3 s on the unsaturated uF.
        self.voltage_v = v;
        Ok(SlaveOutputs {
            voltage_v: v,
            uf_n: uf,
            s_m_per_s: s,
            pest_n: pest,
            error_m: i.xs_m - xr,
            reference_m: xr,
            saturated,
        })
    }
}

/// The SMCPE linearised (DESIGN §12): inside the boundary layer
/// (|S| < phi, so gamma sat(S/phi) = (gamma/phi) S), no voltage clipping,
/// the hysteresis cancelled by the compensator (the stage gets uF), and the
/// stage equal to its identified model, driven through the command's
/// zero-order hold. Every filter is the controller's own.
pub struct SlaveLinearisation<'a, C: Compensator> {
    ctrl: &'a Smcpe<C>,
    plant: HeldSecondOrder,
}

/// uF (1 - F z^-1) = alpha xs_k + beta: the control law of one sample with
/// the sampled stage position xs_k still unknown.
struct LawTerms {
    alpha: Complex<f64>,
    beta: Complex<f64>,
    q: Complex<f64>,
}

impl<C: Compensator> Smcpe<C> {
    /// This controller linearised (see [`SlaveLinearisation`]).
    pub fn linearised(&self) -> SlaveLinearisation<'_, C> {
        let p = &self.p;
        SlaveLinearisation {
            ctrl: self,
            plant: HeldSecondOrder::new(
                p.plant_mass_kg,
                p.plant_damping_n_s_per_m,
                p.plant_stiffness_n_per_m,
                p.sample_rate_hz,
            ),
        }
    }
}

impl<C: Compensator> SlaveLinearisation<'_, C> {
    /// The law of [`Smcpe::step`] at `z` for a received (theta, theta',
    /// theta'') and a cell force `fe` (eqs. 4.1-4.9 in phasor form).
    fn law(&self, z: Complex<f64>, received: [Complex<f64>; 3], fe: Complex<f64>) -> LawTerms {
        let c = self.ctrl;
        let p = &c.p;
        let one = Complex::new(1.0, 0.0);
        let zi = z.inv();
        let ts = 1.0 / p.sample_rate_hz;
        let (ms, md, bd, kd) = (
            p.plant_mass_kg,
            p.desired_mass_kg,
            p.desired_damping_n_s_per_m,
            p.desired_stiffness_n_per_m,
        );
        let (bs, ks) = (p.plant_damping_n_s_per_m, p.plant_stiffness_n_per_m);
        let g = p.gamma_n / p.phi_m_per_s + p.lambda_n_s_per_m;
        let kp = p.position_scale_m_per_rad;
        let fp = c.ref_x.response_z(z);
        let (xr, vr, ar) = (
            fp * received[0] * kp,
            fp * received[1] * kp,
            fp * received[2] * kp,
        );
        let [fx, fdx, fddx] = c.est_x.response_z(z);
        // The integral of S sums the increments of earlier samples.
        let integ = zi * ts / (one - zi);
        let fe_f = fx * fe;
        // Affine in xs_k: (coefficient, constant).
        let e = (fx, -(fx * xr));
        let de = (fdx, -(fx * vr));
        let s_a = de.0 + (e.0 * bd + e.0 * kd * integ) / md;
        let s_b = de.1 + (e.1 * bd + (e.1 * kd + fe_f) * integ) / md;
        let pest_a = fddx * ms + fdx * bs + fx * ks;
        // uF = ms xr'' + bs F[xs]' + ks F[xs] + Fe - (ms/md)(bd e' + kd e + Fe)
        //      - (pest without its past-uF term) + F[uF z^-1] - G S.
        let alpha = fdx * bs + fx * ks - (de.0 * bd + e.0 * kd) * (ms / md) - pest_a - s_a * g;
        let beta = ar * ms + fe - (de.1 * bd + e.1 * kd + fe) * (ms / md) - fe_f - s_b * g;
        LawTerms {
            alpha,
            beta,
            q: one - fx * zi,
        }
    }

    /// The continuous stage position xs(j omega) [m] for the received
    /// (theta, theta', theta'') and the cell force `fe`, each a phasor.
    pub fn stage_position(
        &self,
        omega_rad_s: f64,
        received: [Complex<f64>; 3],
        fe: Complex<f64>,
    ) -> Complex<f64> {
        let fs = self.ctrl.p.sample_rate_hz;
        let z = Complex::from_polar(1.0, omega_rad_s / fs);
        let l = self.law(z, received, fe);
        let gd = self.plant.response_z(z);
        let gc = self.plant.continuous(omega_rad_s);
        // Sampled xs = Gd uF - Gc Fe (Fe taken band-limited), uF q = alpha xs + beta.
        let xs_k = (gd * l.beta - gc * fe * l.q) / (l.q - gd * l.alpha);
        let uf = (l.alpha * xs_k + l.beta) / l.q;
        gc * (zero_order_hold(omega_rad_s, fs) * uf - fe)
    }

    /// f(z) = (1 - F z^-1) - Gd(z) alpha(z): its zeros are the poles of the
    /// slave's closed loop, its poles those of the filters, the held plant
    /// and the two integrators at z = 1 (the integral of S and the
    /// perturbation estimate). f(inf) = 1.
    pub fn characteristic(&self, z: Complex<f64>) -> Complex<f64> {
        let zero = Complex::new(0.0, 0.0);
        let l = self.law(z, [zero; 3], zero);
        l.q - self.plant.response_z(z) * l.alpha
    }
}
