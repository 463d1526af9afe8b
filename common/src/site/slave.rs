//! The slave site's sample: stage sensors and the latest master state in,
//! the amplifier voltage out, under the safety supervisor.
//!
//! - Idle: the voltage is held where it is; nothing follows the master.
//! - Engaged: SMCPE (DESIGN §4) follows xr = kp (theta + offset), where the
//!   offset, fixed at engagement, makes the reference start at the stage's
//!   position (a bumpless start whatever the handle's angle).
//! - Hold: SMCPE follows a ramp from where the stage is to the safe position
//!   at `hold_ramp_m_per_s`. The voltage stays slew-limited, so no state
//!   change is ever a voltage step.

use crate::control::smcpe::{SlaveInputs, SlaveParams, Smcpe};
use crate::control::ControlError;
use crate::device::StageSensors;
use crate::hysteresis::Compensator;
use crate::protocol::messages::{HoldCause, ServerState};
use crate::safety::{Supervisor, SupervisorInputs, SupervisorParams};

/// Slave-site parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveSiteParams {
    pub controller: SlaveParams,
    /// Where Hold takes the needle [m].
    pub hold_position_m: f64,
    /// Speed of that ramp [m/s].
    pub hold_ramp_m_per_s: f64,
    /// Limits before the first handshake certifies a delay.
    pub supervisor: SupervisorParams,
}

/// The master's state as last received (held between arrivals).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct MasterSample {
    pub theta_rad: f64,
    pub theta_dot_rad_s: f64,
    pub theta_ddot_desired_rad_s2: f64,
}

/// Everything one slave sample looks at.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveCycleInputs {
    pub now_s: f64,
    pub sensors: StageSensors,
    /// Latest master state received, if any.
    pub master: Option<MasterSample>,
    /// When it arrived [s].
    pub last_master_rx_s: Option<f64>,
    /// The client's liveliness token is present.
    pub peer_alive: bool,
    /// Latest round-trip measurement [s].
    pub rtt_s: Option<f64>,
}

/// What one slave sample produced.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SlaveCycleOutputs {
    /// Amplifier input voltage to apply [V], within range and slew.
    pub voltage_v: f64,
    /// Reference followed this sample [m].
    pub reference_m: f64,
    /// Measured position minus reference [m].
    pub error_m: f64,
    pub s_m_per_s: f64,
    pub pest_n: f64,
    pub uf_n: f64,
    pub saturated: bool,
    pub state: ServerState,
    pub cause: Option<HoldCause>,
}

pub struct SlaveSite<C: Compensator> {
    p: SlaveSiteParams,
    smcpe: Smcpe<C>,
    supervisor: Supervisor,
    /// theta offset that aligns the reference with the stage at engagement [rad].
    offset_rad: f64,
    /// Current point of the Hold ramp [m].
    hold_ref_m: f64,
    last_master: MasterSample,
    refused: u64,
}

impl<C: Compensator> SlaveSite<C> {
    pub fn new(p: SlaveSiteParams, compensator: C) -> Result<SlaveSite<C>, ControlError> {
        if !(p.hold_ramp_m_per_s.is_finite() && p.hold_ramp_m_per_s > 0.0) {
            return Err(ControlError::BadParameter {
                name: "hold_ramp_m_per_s",
                value: p.hold_ramp_m_per_s,
                why: "must be finite and > 0",
            });
        }
        Ok(SlaveSite {
            smcpe: Smcpe::new(p.controller, compensator)?,
            supervisor: Supervisor::new(p.supervisor),
            p,
            offset_rad: 0.0,
            hold_ref_m: p.hold_position_m,
            last_master: MasterSample::default(),
            refused: 0,
        })
    }

    pub fn state(&self) -> ServerState {
        self.supervisor.state()
    }
    pub fn cause(&self) -> Option<HoldCause> {
        self.supervisor.cause()
    }
    pub fn supervisor(&self) -> &Supervisor {
        &self.supervisor
    }
    pub fn smcpe(&self) -> &Smcpe<C> {
        &self.smcpe
    }
    /// Samples whose inputs the controller refused (NaN, inf).
    pub fn refused(&self) -> u64 {
        self.refused
    }
    /// The applied voltage of the last sample [V].
    pub fn voltage_v(&self) -> f64 {
        self.smcpe.last_voltage_v()
    }

    /// Idle only (ignored otherwise): the amplifier was driven to
    /// `applied_voltage_v` by someone else, e.g. a startup ramp that parks
    /// the needle inside the allowed travel (at 0 V the stage rests below
    /// `travel_min_m`, so engaging there would hold at once). Idle then holds
    /// this voltage, engagement slews from it (bumpless), and the
    /// compensator hears it, so its history stays the stage's. Call it for
    /// every sample of such a ramp; non-finite voltages are ignored.
    pub fn adopt_voltage(&mut self, sensors: &StageSensors, applied_voltage_v: f64) {
        if self.supervisor.state() != ServerState::Idle || !applied_voltage_v.is_finite() {
            return;
        }
        self.smcpe.compensator_mut().applied(applied_voltage_v);
        let inputs = self.inputs(sensors, self.last_master, self.offset_rad);
        self.smcpe.reset(&inputs, applied_voltage_v);
    }

    /// A handshake was accepted: follow the master from here, with the
    /// limits it certified.
    pub fn engage(
        &mut self,
        now_s: f64,
        limits: SupervisorParams,
        sensors: &StageSensors,
        master: MasterSample,
    ) {
        let kp = self.p.controller.position_scale_m_per_rad;
        let xs = if sensors.position_m.is_finite() {
            sensors.position_m
        } else {
            self.hold_ref_m
        };
        self.offset_rad = xs / kp - master.theta_rad;
        self.last_master = master;
        let inputs = self.inputs(sensors, master, self.offset_rad);
        if self.supervisor.state() == ServerState::Idle {
            // Not running: start every filter at rest here.
            let v = self.smcpe.last_voltage_v();
            self.smcpe.reset(&inputs, v);
        } else {
            // Running (a new session after Hold, or a server's own parking
            // reference): keep what Pest has learned, or the command would
            // step toward the bare model inverse and the stage dip.
            self.smcpe.retarget(&inputs);
        }
        self.supervisor.engage(now_s, limits);
    }

    /// Hold for an outside reason (operator request, lost token, shutdown).
    pub fn hold(&mut self, now_s: f64, cause: HoldCause, sensors: &StageSensors) {
        if self.supervisor.state() == ServerState::Engaged {
            self.start_hold_ramp(sensors);
        }
        self.supervisor.hold(now_s, cause);
    }

    /// One sample.
    pub fn step(&mut self, i: &SlaveCycleInputs, dt_s: f64) -> SlaveCycleOutputs {
        if let Some(m) = i.master {
            self.last_master = m;
        }
        match self.supervisor.state() {
            ServerState::Idle => self.idle(i),
            ServerState::Engaged => {
                let inputs = self.inputs(&i.sensors, self.last_master, self.offset_rad);
                let out = self.control(&inputs, i, dt_s);
                let sup = SupervisorInputs {
                    now_s: i.now_s,
                    last_master_rx_s: i.last_master_rx_s,
                    peer_alive: i.peer_alive,
                    rtt_s: i.rtt_s,
                    force_n: i.sensors.force_n,
                    position_m: i.sensors.position_m,
                    reference_m: out.reference_m,
                };
                if self.supervisor.step(&sup) == ServerState::Hold {
                    self.start_hold_ramp(&i.sensors);
                }
                SlaveCycleOutputs {
                    state: self.supervisor.state(),
                    cause: self.supervisor.cause(),
                    ..out
                }
            }
            ServerState::Hold => {
                // The ramp toward the safe position, at a bounded speed.
                let kp = self.p.controller.position_scale_m_per_rad;
                let to_go = self.p.hold_position_m - self.hold_ref_m;
                let step = self.p.hold_ramp_m_per_s * dt_s;
                let v_ref = if to_go.abs() <= step {
                    self.hold_ref_m = self.p.hold_position_m;
                    0.0
                } else {
                    self.hold_ref_m += step.copysign(to_go);
                    self.p.hold_ramp_m_per_s.copysign(to_go)
                };
                let ramp = MasterSample {
                    theta_rad: self.hold_ref_m / kp,
                    theta_dot_rad_s: v_ref / kp,
                    theta_ddot_desired_rad_s2: 0.0,
                };
                let inputs = self.inputs(&i.sensors, ramp, 0.0);
                self.control(&inputs, i, dt_s)
            }
        }
    }

    fn inputs(&self, s: &StageSensors, m: MasterSample, offset_rad: f64) -> SlaveInputs {
        SlaveInputs {
            xs_m: s.position_m,
            fe_n: s.force_n,
            theta_rad: m.theta_rad + offset_rad,
            theta_dot_rad_s: m.theta_dot_rad_s,
            theta_ddot_desired_rad_s2: m.theta_ddot_desired_rad_s2,
        }
    }

    fn start_hold_ramp(&mut self, s: &StageSensors) {
        // From where the stage is (clamped into the allowed travel), not from
        // the reference, which may be what tripped the limit.
        let lim = self.supervisor.params();
        self.hold_ref_m = if s.position_m.is_finite() {
            s.position_m.clamp(lim.travel_min_m, lim.travel_max_m)
        } else {
            self.p.hold_position_m
        };
    }

    fn idle(&self, i: &SlaveCycleInputs) -> SlaveCycleOutputs {
        SlaveCycleOutputs {
            voltage_v: self.smcpe.last_voltage_v(),
            reference_m: i.sensors.position_m,
            error_m: 0.0,
            s_m_per_s: 0.0,
            pest_n: 0.0,
            uf_n: 0.0,
            saturated: false,
            state: ServerState::Idle,
            cause: self.supervisor.cause(),
        }
    }

    fn control(
        &mut self,
        inputs: &SlaveInputs,
        i: &SlaveCycleInputs,
        dt_s: f64,
    ) -> SlaveCycleOutputs {
        match self.smcpe.step(inputs, dt_s) {
            Ok(o) => SlaveCycleOutputs {
                voltage_v: o.voltage_v,
                reference_m: o.reference_m,
                error_m: o.error_m,
                s_m_per_s: o.s_m_per_s,
                pest_n: o.pest_n,
                uf_n: o.uf_n,
                saturated: o.saturated,
                state: self.supervisor.state(),
                cause: self.supervisor.cause(),
            },
            Err(_) => {
                // A NaN from a sensor or the wire: keep the last voltage, count
                // it, and hold (the supervisor ignores this in Hold already).
                self.refused += 1;
                if self.supervisor.state() == ServerState::Engaged {
                    self.start_hold_ramp(&i.sensors);
                    self.supervisor.hold(i.now_s, HoldCause::BadInput);
                }
                SlaveCycleOutputs {
                    voltage_v: self.smcpe.last_voltage_v(),
                    reference_m: self.hold_ref_m,
                    error_m: 0.0,
                    s_m_per_s: 0.0,
                    pest_n: 0.0,
                    uf_n: 0.0,
                    saturated: false,
                    state: self.supervisor.state(),
                    cause: self.supervisor.cause(),
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;
    use crate::hysteresis::LinearCompensator;

    const DT: f64 = 1e-4;

    /// A linear compensator that also predicts its displacement, with a
    /// gain that may differ from the stage's (a model error).
    #[derive(Debug, Clone, Copy)]
    struct Predicting {
        gain_m_per_v: f64,
        applied_v: f64,
    }
    impl Compensator for Predicting {
        fn invert(&mut self, target_m: f64) -> f64 {
            target_m / self.gain_m_per_v
        }
        fn applied(&mut self, voltage_v: f64) {
            self.applied_v = voltage_v;
        }
        fn predicted_displacement_m(&self) -> Option<f64> {
            Some(self.gain_m_per_v * self.applied_v)
        }
    }

    /// The nominal stage, ms x'' + bs x' + ks x = ks g v (no hysteresis),
    /// integrated with 20 semi-implicit Euler substeps per sample.
    struct Stage {
        x: f64,
        v: f64,
        gain_m_per_v: f64,
    }
    impl Stage {
        fn at_rest(voltage_v: f64, gain_m_per_v: f64) -> Stage {
            Stage {
                x: gain_m_per_v * voltage_v,
                v: 0.0,
                gain_m_per_v,
            }
        }
        fn advance(&mut self, volt: f64) {
            let (ms, bs, ks) = (2.17, 1078.0, 3e5);
            let h = DT / 20.0;
            for _ in 0..20 {
                let a = (ks * self.gain_m_per_v * volt - bs * self.v - ks * self.x) / ms;
                self.v += a * h;
                self.x += self.v * h;
            }
        }
        fn sensors(&self) -> StageSensors {
            StageSensors {
                position_m: self.x,
                force_n: 0.0,
            }
        }
    }

    fn cfg() -> Config {
        Config::preset("loopback").unwrap()
    }

    fn site<C: Compensator>(comp: C) -> SlaveSite<C> {
        SlaveSite::new(cfg().slave_site_params(0.01), comp).unwrap()
    }

    fn inputs(now_s: f64, sensors: StageSensors, m: MasterSample) -> SlaveCycleInputs {
        SlaveCycleInputs {
            now_s,
            sensors,
            master: Some(m),
            last_master_rx_s: Some(now_s),
            peer_alive: true,
            rtt_s: Some(0.001),
        }
    }

    /// The master held at theta for the whole test.
    fn held(theta_rad: f64) -> MasterSample {
        MasterSample {
            theta_rad,
            theta_dot_rad_s: 0.0,
            theta_ddot_desired_rad_s2: 0.0,
        }
    }

    /// Park at `v0` (adopted), engage, and return the first voltages.
    fn first_voltages<C: Compensator>(comp: C, stage_gain: f64, v0: f64) -> Vec<f64> {
        let c = cfg();
        let mut s = site(comp);
        let mut stage = Stage::at_rest(v0, stage_gain);
        for _ in 0..10 {
            s.adopt_voltage(&stage.sensors(), v0);
            stage.advance(v0);
        }
        assert_eq!(s.state(), ServerState::Idle);
        assert_eq!(s.voltage_v(), v0, "Idle holds the adopted voltage");
        // The handle is anywhere: the offset makes the reference start at xs.
        s.engage(0.0, c.supervisor_params(0.01), &stage.sensors(), held(1.3));
        (0..20)
            .map(|k| {
                let o = s.step(&inputs(k as f64 * DT, stage.sensors(), held(1.3)), DT);
                assert_eq!(o.state, ServerState::Engaged);
                stage.advance(o.voltage_v);
                o.voltage_v
            })
            .collect()
    }

    #[test]
    fn engagement_is_bumpless() {
        let v0 = 4.0;
        // Exact model: the first command is the voltage already applied.
        let v = first_voltages(LinearCompensator { gain_m_per_v: 1e-5 }, 1e-5, v0);
        assert!((v[0] - v0).abs() < 1e-9, "first command {} vs {v0}", v[0]);
        assert!(v.iter().all(|x| (x - v0).abs() < 1e-6), "{v:?}");
        // A model 10% off that predicts its displacement: still no jump.
        let comp = Predicting {
            gain_m_per_v: 1.1e-5,
            applied_v: 0.0,
        };
        let v = first_voltages(comp, 1e-5, v0);
        assert!((v[0] - v0).abs() < 1e-9, "first command {} vs {v0}", v[0]);
        assert!(v.iter().all(|x| (x - v0).abs() < 1e-3), "{v:?}");
        // The same model without prediction asks for Hx^-1(xs): 10% less
        // voltage, bounded only by the slew limit. This is the bump the
        // prediction removes.
        let v = first_voltages(
            LinearCompensator {
                gain_m_per_v: 1.1e-5,
            },
            1e-5,
            v0,
        );
        let slew_step = cfg().slave.amplifier.slew_v_per_s * DT;
        assert!((v[0] - (v0 - slew_step)).abs() < 1e-9, "{}", v[0]);
    }

    #[test]
    fn adopt_voltage_is_ignored_once_engaged() {
        let mut s = site(LinearCompensator { gain_m_per_v: 1e-5 });
        let stage = Stage::at_rest(2.0, 1e-5);
        s.adopt_voltage(&stage.sensors(), 2.0);
        s.engage(
            0.0,
            cfg().supervisor_params(0.01),
            &stage.sensors(),
            held(0.0),
        );
        s.adopt_voltage(&stage.sensors(), 9.0);
        assert_eq!(s.voltage_v(), 2.0);
        s.adopt_voltage(&stage.sensors(), f64::NAN);
        assert_eq!(s.voltage_v(), 2.0);
    }

    #[test]
    fn hold_ramps_to_the_safe_position_within_speed_and_slew() {
        let c = cfg();
        let sf = &c.slave.safety;
        let slew_step = c.slave.amplifier.slew_v_per_s * DT;
        let gain = 1e-5;
        let v0 = 6.0; // 60 um
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        let mut stage = Stage::at_rest(v0, gain);
        s.adopt_voltage(&stage.sensors(), v0);
        s.engage(0.0, c.supervisor_params(0.01), &stage.sensors(), held(0.0));
        let mut t = 0.0;
        for _ in 0..100 {
            let o = s.step(&inputs(t, stage.sensors(), held(0.0)), DT);
            stage.advance(o.voltage_v);
            t += DT;
        }
        s.hold(t, HoldCause::OperatorRequest, &stage.sensors());
        assert_eq!(s.state(), ServerState::Hold);
        assert_eq!(s.cause(), Some(HoldCause::OperatorRequest));
        let (mut last_ref, mut last_v) = (stage.x, s.voltage_v());
        // 58 um at 20 um/s: 2.9 s, then settle.
        for k in 0..40_000 {
            // The master keeps sending; Hold ignores it.
            let o = s.step(&inputs(t, stage.sensors(), held(2.0)), DT);
            assert_eq!(o.state, ServerState::Hold);
            assert!(
                (o.reference_m - last_ref).abs()
                    <= sf.hold_ramp_m_per_s * DT * (1.0 + 1e-9) + 1e-15,
                "sample {k}: reference moved {} m",
                o.reference_m - last_ref
            );
            assert!(
                (o.voltage_v - last_v).abs() <= slew_step * (1.0 + 1e-12),
                "sample {k}: voltage step {}",
                o.voltage_v - last_v
            );
            stage.advance(o.voltage_v);
            last_ref = o.reference_m;
            last_v = o.voltage_v;
            t += DT;
        }
        assert_eq!(last_ref, sf.hold_position_m);
        assert!(
            (stage.x - sf.hold_position_m).abs() < 0.05e-6,
            "stage at {} m, safe position {} m",
            stage.x,
            sf.hold_position_m
        );
    }

    #[test]
    fn nan_sensor_input_is_refused_counted_and_holds() {
        let c = cfg();
        let gain = 1e-5;
        let mut s = site(LinearCompensator { gain_m_per_v: gain });
        let mut stage = Stage::at_rest(3.0, gain);
        s.adopt_voltage(&stage.sensors(), 3.0);
        s.engage(0.0, c.supervisor_params(0.01), &stage.sensors(), held(0.0));
        for k in 0..10 {
            let o = s.step(&inputs(k as f64 * DT, stage.sensors(), held(0.0)), DT);
            stage.advance(o.voltage_v);
        }
        let before = s.voltage_v();
        let bad = StageSensors {
            position_m: f64::NAN,
            force_n: 0.0,
        };
        let o = s.step(&inputs(10.0 * DT, bad, held(0.0)), DT);
        assert_eq!(s.refused(), 1);
        assert_eq!(o.state, ServerState::Hold);
        assert_eq!(o.cause, Some(HoldCause::BadInput));
        assert_eq!(o.voltage_v, before, "the last voltage is held");
        assert!(o.voltage_v.is_finite() && o.reference_m.is_finite());
        // An infinite force too; the count goes on and nothing non-finite
        // comes out.
        let bad = StageSensors {
            position_m: stage.x,
            force_n: f64::INFINITY,
        };
        let o = s.step(&inputs(11.0 * DT, bad, held(0.0)), DT);
        assert_eq!(s.refused(), 2);
        assert_eq!(o.state, ServerState::Hold);
        assert!(o.voltage_v.is_finite());
    }

    #[test]
    fn idle_follows_nothing() {
        let mut s = site(LinearCompensator { gain_m_per_v: 1e-5 });
        let stage = Stage::at_rest(0.0, 1e-5);
        for k in 0..10 {
            let o = s.step(&inputs(k as f64 * DT, stage.sensors(), held(2.0)), DT);
            assert_eq!(o.state, ServerState::Idle);
            assert_eq!(o.voltage_v, 0.0);
        }
    }
}
