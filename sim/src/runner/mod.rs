//! The offline experiments: the whole teleoperator in one process on
//! virtual time, deterministic for a seed (issue 3).
//!
//! Where things live:
//! - [`scenario`]: the scenarios and their defaults, the `run.*` settings;
//! - [`teleop`]: the teleoperated loop (SimMaster + MasterSite, SimStage +
//!   SlaveSite, the link's delay lines);
//! - [`open_loop`]: the sweep and feedforward experiments;
//! - [`link`]: one direction of the link (sample-and-hold + delay);
//! - [`impaired`]: the link with the relay's jitter, delay steps and loss
//!   (`run.link.*`);
//! - [`identification`]: the PI model from the simulated sweeps, sweep CSVs;
//! - [`metrics`], [`summary`]: the figures and summary.json;
//! - [`figures`]: the PNG plots of a record.
//!
//! Use: [`RunRequest::prepare`] (config, `--set`, world, delays), then
//! [`PreparedRun::execute`], then [`RunOutput::write`]. Several runs of
//! one stage (the termination lab's grid) identify its model once:
//! [`PreparedRun::model_fit`], then [`PreparedRun::execute_with`].

pub mod clock;
mod cores;
pub mod figures;
pub mod identification;
pub mod impaired;
pub mod link;
pub mod metrics;
pub mod open_loop;
pub mod scenario;
pub mod session_record;
pub mod summary;
pub mod teleop;

pub use scenario::{RunSettings, Scenario, RUN_KEYS, SCENARIO_NAMES};
pub use summary::Summary;
pub use teleop::{ParkCache, Parked, Teleop, TeleopSample, TeleopSetup};

use crate::record::{record_buffer, write_csv, Row};
use crate::transparency::pct_of_peak;
use figures::Scales;
use identification::{identification_sweeps, identify_model, judge_model, ModelFit, SweepRecord};
use session_record::{PassivityColumns, SessionSample};
use std::path::{Path, PathBuf};
use summary::{
    pct_of_samples, Figures, HoldSummary, LinkSummary, PassivitySummary, StabilitySummary,
};
use teleop_common::config::{Config, ConfigError};
use teleop_common::control::ControlError;
use teleop_common::hysteresis::{HysteresisError, HysteresisModel, IdentifyOptions};
use teleop_common::protocol::handshake::Certification;
use teleop_common::stability::StabilityError;
use teleop_world::{WorldError, WorldParams};

/// Why a run could not be set up. Every message names the key or input.
#[derive(Debug, thiserror::Error)]
pub enum RunError {
    #[error("{0}")]
    Config(ConfigError),
    #[error("{context}: {error}")]
    World { context: String, error: WorldError },
    #[error("hysteresis model: {0}")]
    Model(HysteresisError),
    #[error("controller: {0}")]
    Control(ControlError),
    #[error("stability check: {0}")]
    Stability(StabilityError),
    #[error("`{key}`: {why}")]
    Setting { key: String, why: String },
    /// The slave site held or never came to rest while parking, before
    /// any session (`run.park_s`): nothing to run.
    #[error("`run.park_s`: {why}")]
    NotParked {
        why: String,
        cause: Option<teleop_common::protocol::messages::HoldCause>,
    },
}

// Hand-written (not #[from]) so that the inner error is shown once, not
// again as a `source` in anyhow's chain.
impl From<ConfigError> for RunError {
    fn from(e: ConfigError) -> Self {
        RunError::Config(e)
    }
}
impl From<HysteresisError> for RunError {
    fn from(e: HysteresisError) -> Self {
        RunError::Model(e)
    }
}
impl From<ControlError> for RunError {
    fn from(e: ControlError) -> Self {
        RunError::Control(e)
    }
}
impl From<StabilityError> for RunError {
    fn from(e: StabilityError) -> Self {
        RunError::Stability(e)
    }
}

/// What the user asked for.
#[derive(Debug, Clone)]
pub struct RunRequest {
    pub scenario: Scenario,
    /// The config as loaded (preset or file), before `sets`.
    pub config: Config,
    /// "preset NAME" or the file's path, for the summary.
    pub config_label: String,
    pub preset: Option<String>,
    /// `key=value`: config keys, `world.*` and `run.*`.
    pub sets: Vec<String>,
    pub t1_s: Option<f64>,
    pub t2_s: Option<f64>,
    pub seed: Option<u64>,
    /// A model file (model, its path) instead of identifying one.
    pub model: Option<(HysteresisModel, String)>,
}

/// A run with every setting resolved and validated.
#[derive(Debug, Clone)]
pub struct PreparedRun {
    pub scenario: Scenario,
    pub config: Config,
    pub config_label: String,
    pub preset: Option<String>,
    pub world: WorldParams,
    pub settings: RunSettings,
    pub t1_s: f64,
    pub t2_s: f64,
    pub model: Option<(HysteresisModel, String)>,
}

/// Flatten a TOML table into (dotted key, value text) pairs: a config's
/// `[world]` as the `WorldParams::set` keys it sets.
pub fn flatten(prefix: &str, table: &toml::Table, out: &mut Vec<(String, String)>) {
    for (k, v) in table {
        let key = if prefix.is_empty() {
            k.clone()
        } else {
            format!("{prefix}.{k}")
        };
        match v {
            toml::Value::Table(t) => flatten(&key, t, out),
            other => out.push((key, other.to_string())),
        }
    }
}

impl RunRequest {
    /// A request for `scenario` on built-in preset `name`, with `sets` and
    /// the delays given, as `teleop-sim run --preset NAME` makes it.
    pub fn preset(
        scenario: Scenario,
        name: &str,
        sets: &[&str],
        t1_s: f64,
        t2_s: f64,
    ) -> Result<RunRequest, RunError> {
        Ok(RunRequest {
            scenario,
            config: Config::preset(name)?,
            config_label: format!("preset {name}"),
            preset: Some(name.into()),
            sets: sets.iter().map(|s| s.to_string()).collect(),
            t1_s: Some(t1_s),
            t2_s: Some(t2_s),
            seed: None,
            model: None,
        })
    }

    /// Resolve the config (`--set` config and `world.*` keys), the world
    /// (scenario defaults, then the config's `[world]`, then `--seed`), the
    /// `run.*` settings and the delays. Unknown keys are refused by name.
    pub fn prepare(self) -> Result<PreparedRun, RunError> {
        let mut settings = RunSettings::defaults(self.scenario);
        let mut config_sets = Vec::new();
        for set in &self.sets {
            let Some((key, value)) = set.split_once('=') else {
                return Err(RunError::Setting {
                    key: set.clone(),
                    why: "expected key=value".into(),
                });
            };
            let key = key.trim();
            if key.starts_with("run.") {
                settings.set(key, value.trim())?;
            } else {
                config_sets.push(set.clone());
            }
        }
        settings.check(self.scenario)?;
        let config = self.config.with_overrides(&config_sets)?;
        let mut world = WorldParams::default();
        for (k, v) in self.scenario.world_defaults(&config) {
            world.set(&k, &v).map_err(|e| RunError::World {
                context: format!("scenario default world.{k}={v}"),
                error: e,
            })?;
        }
        let mut given = Vec::new();
        flatten("", &config.world, &mut given);
        for (k, v) in given {
            world.set(&k, &v).map_err(|e| RunError::World {
                context: format!("`world.{k}={v}`"),
                error: e,
            })?;
        }
        if let Some(seed) = self.seed {
            world
                .set("seed", &seed.to_string())
                .map_err(|e| RunError::World {
                    context: "--seed".into(),
                    error: e,
                })?;
        }
        let (d1, d2) = self.scenario.default_delays_s();
        let (t1_s, t2_s) = (self.t1_s.unwrap_or(d1), self.t2_s.unwrap_or(d2));
        for (name, d) in [("--t1", t1_s), ("--t2", t2_s)] {
            if !(d.is_finite() && (0.0..=10.0).contains(&d)) {
                return Err(RunError::Setting {
                    key: name.into(),
                    why: format!("{d} s: must be a delay in [0, 10] s"),
                });
            }
        }
        if !self.scenario.is_teleoperated() && (t1_s > 0.0 || t2_s > 0.0) {
            return Err(RunError::Setting {
                key: "--t1/--t2".into(),
                why: format!("the {} scenario has no link", self.scenario.name()),
            });
        }
        Ok(PreparedRun {
            scenario: self.scenario,
            config,
            config_label: self.config_label,
            preset: self.preset,
            world,
            settings,
            t1_s,
            t2_s,
            model: self.model,
        })
    }
}

/// A finished run.
#[derive(Debug, Clone)]
pub struct RunOutput {
    pub summary: Summary,
    /// One row per slave sample (run.csv).
    pub rows: Vec<Row>,
    /// What clipped each row's commands (teleoperated runs): the flags
    /// the summary's saturation percentages count.
    pub clipped: Option<Vec<Clipped>>,
    /// kp theta_true + offset per row (teleoperated runs) [m].
    pub master_scaled_m: Option<Vec<f64>>,
    pub scales: Option<Scales>,
    /// The model the run used (model.toml).
    pub model: HysteresisModel,
    /// The identification sweeps (train.csv, test.csv) of the sweep scenario.
    pub sweeps: Option<(SweepRecord, SweepRecord)>,
    /// Set when the gains are not absolutely stable at the run's delay.
    pub stability_warning: Option<String>,
    /// Set when the stage did not park at rest before the session.
    pub parking_warning: Option<String>,
}

/// Which limits clipped one teleoperated sample's commands.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Clipped {
    /// The amplifier range or the slew limit (`voltage_saturated_pct`).
    pub voltage: bool,
    /// The master's torque limit (`master_torque_saturated_pct`).
    pub torque: bool,
}

impl PreparedRun {
    fn identification_options(&self) -> IdentifyOptions {
        IdentifyOptions {
            n_operators: self.settings.operators,
            modified: self.settings.modified,
            ..IdentifyOptions::default()
        }
    }

    /// The model and its report: loaded, or identified on this world's
    /// training sweep; judged on its held-out sweep either way.
    pub fn model_fit(&self) -> Result<(ModelFit, SweepRecord, SweepRecord), RunError> {
        let dt = 1.0 / self.config.slave.rate_hz;
        let (train, test) = identification_sweeps(&self.world, dt)?;
        let fit = match &self.model {
            Some((m, path)) => judge_model(m.clone(), path.clone(), &test)?,
            None => identify_model(&train, &test, &self.identification_options())?,
        };
        Ok((fit, train, test))
    }

    /// Run the scenario.
    pub fn execute(&self) -> Result<RunOutput, RunError> {
        let (fit, train, test) = self.model_fit()?;
        let mut out = self.execute_with(&fit)?;
        if self.scenario == Scenario::Sweep {
            out.sweeps = Some((train, test));
        }
        Ok(out)
    }

    /// Run the scenario with a model already fitted by [`model_fit`] of a
    /// run on the same stage (`world.stage`, `world.seed`, `slave.rate_hz`:
    /// what the identification sweeps depend on). No sweep files.
    ///
    /// [`model_fit`]: PreparedRun::model_fit
    pub fn execute_with(&self, fit: &ModelFit) -> Result<RunOutput, RunError> {
        if self.scenario.is_teleoperated() {
            self.execute_teleop(fit, &self.certificate()?, None)
        } else {
            self.execute_open_loop(fit)
        }
    }

    /// The handshake's certificate for T1 + T2 as the measured round trip
    /// (`teleop_common::protocol::handshake`): the T a live server would
    /// certify, and its check. It depends on the config and the round trip
    /// only; the termination lab, a hundred runs of one config at two round
    /// trips, spent 70% of its time recomputing it, so it computes it once
    /// per round trip and runs each case with [`execute_certified`].
    ///
    /// [`execute_certified`]: PreparedRun::execute_certified
    pub fn certificate(&self) -> Result<Certification, RunError> {
        Ok(self.config.certify(Some(self.round_trip_s()))?)
    }

    /// The round trip the session is certified for: T1 + T2, or with an
    /// impaired link the largest it can take (`run.link.*`) [s].
    pub fn round_trip_s(&self) -> f64 {
        self.settings.link.worst_round_trip_s(self.t1_s, self.t2_s)
    }

    /// [`execute_with`](PreparedRun::execute_with) with the certificate
    /// [`certificate`](PreparedRun::certificate) gave for a run of the same
    /// config; one made for another round trip is refused.
    pub fn execute_certified(
        &self,
        fit: &ModelFit,
        certificate: &Certification,
    ) -> Result<RunOutput, RunError> {
        self.check_certificate(certificate)?;
        if self.scenario.is_teleoperated() {
            self.execute_teleop(fit, certificate, None)
        } else {
            self.execute_open_loop(fit)
        }
    }

    /// [`Self::execute_certified`] as one of a batch of sessions (the
    /// termination lab's cases): the session starts from a parking kept in
    /// `parked` where one fits (the same session bit for bit), and the
    /// stage is not ramped down after it (no verdict looks at the ramp;
    /// the summary's `shutdown_ramped_down` is null).
    pub fn execute_in_batch(
        &self,
        fit: &ModelFit,
        certificate: &Certification,
        parked: &ParkCache,
    ) -> Result<RunOutput, RunError> {
        if !self.scenario.is_teleoperated() {
            return self.execute_certified(fit, certificate);
        }
        self.check_certificate(certificate)?;
        self.execute_teleop(fit, certificate, Some(parked))
    }

    fn check_certificate(&self, certificate: &Certification) -> Result<(), RunError> {
        let round_trip = self.round_trip_s();
        if certificate.measured_rtt_p99_s != Some(round_trip) {
            return Err(RunError::Setting {
                key: "--t1/--t2".into(),
                why: format!(
                    "the certificate given is for a round trip of {:?} s, the run's is {round_trip} s",
                    certificate.measured_rtt_p99_s
                ),
            });
        }
        Ok(())
    }

    fn base_summary(&self, fit: &ModelFit) -> Summary {
        Summary {
            scenario: self.scenario.name().into(),
            config: self.config_label.clone(),
            preset: self.preset.clone(),
            seed: self.world.seed,
            t1_s: self.t1_s,
            t2_s: self.t2_s,
            duration_s: self.settings.duration_s,
            steps: 0,
            tracking_rms_nm: f64::NAN,
            tracking_max_nm: f64::NAN,
            tracking_rms_pct_travel: f64::NAN,
            tracking_max_pct_travel: f64::NAN,
            tracking_measured_rms_nm: f64::NAN,
            tracking_vs_master_rms_nm: None,
            force_tracking_rms_pct: None,
            force_reflection_rms_pct: None,
            puncture_time_s: None,
            puncture_felt_s: None,
            peak_force_n: 0.0,
            voltage_saturated_pct: 0.0,
            master_torque_saturated_pct: None,
            hysteresis_width_pct_travel: None,
            small_signal_width_pct_travel: None,
            engaged_pct: None,
            hold: None,
            refused_samples: 0,
            shutdown_ramped_down: None,
            parked_settled: None,
            identification: fit.report.clone(),
            stability: None,
            needle_travel_after_puncture_um: None,
            passivity: None,
            link: None,
            realtime_factor: f64::NAN,
            realtime_factor_cpu: f64::NAN,
            loop_threads: None,
        }
    }

    fn fill_tracking(&self, s: &mut Summary, f: &Figures) {
        let travel = self.config.slave.travel_m;
        s.tracking_rms_nm = f.tracking.rms() * 1e9;
        s.tracking_max_nm = f.tracking.max_abs() * 1e9;
        s.tracking_rms_pct_travel = 100.0 * f.tracking.rms() / travel;
        s.tracking_max_pct_travel = 100.0 * f.tracking.max_abs() / travel;
        s.tracking_measured_rms_nm = f.measured.rms() * 1e9;
        s.voltage_saturated_pct = pct_of_samples(f.saturated, f.samples);
        s.peak_force_n = f.peak_force_n;
        s.steps = f.samples;
    }

    fn execute_open_loop(&self, fit: &ModelFit) -> Result<RunOutput, RunError> {
        let d = self.settings.duration_s;
        let r = match self.scenario {
            Scenario::Sweep => open_loop::run_sweep(&self.world, &self.config, d)?,
            _ => open_loop::run_feedforward(&self.world, &self.config, &fit.model, d)?,
        };
        let mut f = Figures {
            samples: r.rows.len() as u64,
            saturated: r.saturated,
            ..Figures::default()
        };
        for row in &r.rows[r.window_start..] {
            if let (Some(x), Some(xs), Some(xr)) = (
                row.true_position_m,
                row.slave_position_m,
                row.slave_reference_m,
            ) {
                f.tracking.push(x - xr);
                f.measured.push(xs - xr);
            }
        }
        let mut s = self.base_summary(fit);
        self.fill_tracking(&mut s, &f);
        let travel = self.config.slave.travel_m;
        s.hysteresis_width_pct_travel = Some(100.0 * r.loop_width_m / travel);
        s.small_signal_width_pct_travel = r.small_signal_width_m.map(|w| 100.0 * w / travel);
        s.realtime_factor = d / r.wall_s.max(1e-9);
        s.realtime_factor_cpu = d / r.cpu_s.max(1e-9);
        Ok(RunOutput {
            summary: s,
            rows: r.rows,
            clipped: None,
            master_scaled_m: None,
            scales: None,
            model: fit.model.clone(),
            sweeps: None,
            stability_warning: None,
            parking_warning: None,
        })
    }

    /// The teleoperated loop this run steps, built (the stage conditioned
    /// and parked) with `model` as its compensator's.
    pub fn teleop(&self, model: &HysteresisModel) -> Result<Teleop, RunError> {
        Teleop::new(&self.teleop_setup(model))
    }

    fn teleop_setup<'a>(&'a self, model: &'a HysteresisModel) -> TeleopSetup<'a> {
        TeleopSetup {
            config: &self.config,
            world: &self.world,
            model,
            t1_s: self.t1_s,
            t2_s: self.t2_s,
            start_position_m: self.settings.start_position_m,
            park_s: self.settings.park_s,
            link: &self.settings.link,
        }
    }

    /// Slave samples the session lasts.
    pub fn session_samples(&self) -> usize {
        (self.settings.duration_s * self.config.slave.rate_hz).round() as usize
    }

    fn execute_teleop(
        &self,
        fit: &ModelFit,
        cert: &Certification,
        batch: Option<&ParkCache>,
    ) -> Result<RunOutput, RunError> {
        let cfg = &self.config;
        let hold_s = cfg.pair().exchange_hold_delay_s();
        let round_trip = self.round_trip_s();
        let cert = cert.clone();
        let certified = cert.passes();
        let tolerated_delay_s = cert.max_delay_s;
        let certified_delay_s = cert.certified_delay_s;
        let (report, as_built) = (cert.report, cert.as_built);
        let stability_warning = (!certified).then(|| {
            let why = match as_built.failed {
                Some(f) if report.absolutely_stable => format!(" as built: {}", f.describe()),
                _ => format!(" (eta_min = {:.3})", report.eta_min),
            };
            format!(
                "the gains of {} are NOT absolutely stable at every round trip up to the T a \
                 handshake would certify for T1 + T2 = {:.4} s: T = {:.4} s{why}; largest round trip they \
                 tolerate: {}; a live server would refuse this session. Running anyway to show \
                 what happens.",
                self.config_label,
                round_trip,
                certified_delay_s,
                tolerated_delay_s.map_or("none".to_string(), |t| format!("{t:.3e} s")),
            )
        });
        let mut lp = match batch {
            None => self.teleop(&fit.model)?,
            Some(parked) => parked.teleop(&self.teleop_setup(&fit.model))?,
        };
        let n = self.session_samples();
        let kf = cfg.scaling.force;
        let watch = clock::Stopwatch::start();
        let (
            Session {
                samples,
                passivity,
                figures: f,
            },
            master_cpu_s,
        ) = run_session(&mut lp, n, kf, self.settings.threads);
        let (wall_s, cpu_s) = watch.elapsed();
        let cpu_s = cpu_s + master_cpu_s;
        // The record is whole in `samples`; its rows for run.csv, the
        // figures and the API, spread out after the loop.
        let rows: Vec<Row> = if passivity.len() == samples.len() {
            samples
                .iter()
                .zip(&passivity)
                .map(|(s, p)| p.fill(s.row()))
                .collect()
        } else {
            samples.iter().map(SessionSample::row).collect()
        };
        let clipped: Vec<Clipped> = samples.iter().map(|s| s.clipped).collect();
        let master: Vec<f64> = samples.iter().map(|s| s.master_scaled_m).collect();
        drop((samples, passivity));
        let ramped_down = batch.is_none().then(|| lp.shut_down());
        let mut s = self.base_summary(fit);
        s.shutdown_ramped_down = ramped_down;
        s.parked_settled = Some(lp.parking() == Parked::Settled);
        let parking_warning = match lp.parking() {
            Parked::Settled => None,
            Parked::TimedOut {
                position_m,
                bound_s,
            } => Some(format!(
                "the stage did not settle at {:.3} um within {bound_s:.3} s (conditioning, ramp \
                 and run.park_s); a live server would refuse every handshake; the session \
                 engaged from {:.3} um",
                self.settings.start_position_m * 1e6,
                position_m * 1e6
            )),
        };
        self.fill_tracking(&mut s, &f);
        s.tracking_vs_master_rms_nm = Some(f.vs_master.rms() * 1e9);
        // Force tracking only means something if the needle touched a cell
        // (otherwise the peak is the load cell's noise).
        if f.peak_force_n > 0.0 {
            s.force_tracking_rms_pct = pct_of_peak(f.force.rms(), f.peak_rendered_n);
            s.force_reflection_rms_pct = pct_of_peak(f.reflection.rms(), f.peak_scaled_cell_n);
        }
        s.puncture_time_s = lp.punctured_at_s();
        // The simulated hand's drop detector also fires on a fade or a
        // hold: without a puncture it felt none.
        s.puncture_felt_s = s.puncture_time_s.and(lp.master().truth().puncture_felt_s);
        s.master_torque_saturated_pct = Some(pct_of_samples(f.master_saturated, f.samples));
        s.engaged_pct = Some(pct_of_samples(f.engaged, f.samples));
        s.hold = lp.hold().map(|(t_s, cause)| HoldSummary { t_s, cause });
        s.refused_samples = lp.slave_site().refused() + lp.master_site().refused();
        s.needle_travel_after_puncture_um =
            summary::needle_travel_after_puncture_um(&rows, s.puncture_time_s.is_some());
        s.passivity = PassivitySummary::of(lp.master_site(), lp.slave_site());
        s.link = lp.link_counts().map(|(m2s, s2m)| LinkSummary {
            settings: self.settings.link.clone(),
            m2s,
            s2m,
        });
        s.stability = Some(StabilitySummary {
            round_trip_s: round_trip,
            certified_delay_s,
            checked_delay_s: cert.checked_delay_s,
            exchange_hold_s: hold_s,
            certified,
            tolerated_delay_s,
            report,
            as_built,
        });
        s.realtime_factor = self.settings.duration_s / wall_s.max(1e-9);
        s.realtime_factor_cpu = self.settings.duration_s / cpu_s.max(1e-9);
        s.loop_threads = Some(self.settings.threads);
        Ok(RunOutput {
            summary: s,
            rows,
            clipped: Some(clipped),
            master_scaled_m: Some(master),
            scales: Some(Scales {
                kp_m_per_rad: lp.kp_m_per_rad(),
                offset_m: lp.offset_m(),
                kf,
            }),
            model: fit.model.clone(),
            sweeps: None,
            stability_warning,
            parking_warning,
        })
    }
}

/// What the session's loop recorded: one entry per slave sample.
struct Session {
    samples: Vec<SessionSample>,
    /// The passivity layer's columns of each sample; empty when it is off.
    passivity: Vec<PassivityColumns>,
    figures: Figures,
}

/// The session's `n` slave samples, recorded: what `realtime_factor`
/// times. With `threads` 2 the master's half runs on a second core
/// ([`Teleop::run_split`]), the same samples bit for bit. Never inlined, so
/// that a profile (perf, callgrind's `--toggle-collect=*run_session*`)
/// names the loop. Returns the session and the CPU time of any thread
/// beside the caller's [s].
#[inline(never)]
fn run_session(lp: &mut Teleop, n: usize, kf: f64, threads: usize) -> (Session, f64) {
    let mut samples = record_buffer(n);
    let mut passivity = Vec::new();
    let mut figures = Figures::default();
    let mut sink = |smp: &TeleopSample| {
        accumulate(&mut figures, smp, kf);
        let clipped = Clipped {
            voltage: smp.saturated,
            torque: smp.master_saturated,
        };
        samples.push(SessionSample::new(&smp.row, clipped, smp.master_scaled_m));
        if let Some(p) = PassivityColumns::of_row(&smp.row) {
            passivity.push(p);
        }
    };
    let other_cpu_s = if threads >= 2 {
        lp.run_split(n, &mut sink)
    } else {
        for _ in 0..n {
            sink(&lp.step());
        }
        0.0
    };
    (
        Session {
            samples,
            passivity,
            figures,
        },
        other_cpu_s,
    )
}

/// One teleoperated sample into the figures.
#[inline]
fn accumulate(f: &mut Figures, s: &TeleopSample, kf: f64) {
    let r = &s.row;
    f.samples += 1;
    f.saturated += u64::from(s.saturated);
    f.master_saturated += u64::from(s.master_saturated);
    f.peak_force_n = f.peak_force_n.max(s.cell_force_n);
    if !s.engaged {
        return;
    }
    f.engaged += 1;
    let (x, xs, xr) = (
        r.true_position_m.unwrap_or(f64::NAN),
        r.slave_position_m.unwrap_or(f64::NAN),
        r.slave_reference_m.unwrap_or(f64::NAN),
    );
    f.tracking.push(x - xr);
    f.measured.push(xs - xr);
    f.vs_master.push(x - s.master_scaled_m);
    let (fh, rendered) = (
        r.fh_n.unwrap_or(f64::NAN),
        r.kf_fe_received_n.unwrap_or(f64::NAN),
    );
    f.force.push(fh - rendered);
    // The needle load cell's reading, not the true force: what a live
    // session has, so that `force_reflection_*` means one thing offline and
    // live (`teleop_sim::transparency`).
    let fe = r.fe_n.unwrap_or(f64::NAN);
    f.reflection.push(rendered - kf * fe);
    if rendered.is_finite() {
        f.peak_rendered_n = f.peak_rendered_n.max(rendered.abs());
    }
    if fe.is_finite() {
        f.peak_scaled_cell_n = f.peak_scaled_cell_n.max((kf * fe).abs());
    }
}

impl RunOutput {
    /// run.csv, summary.json, model.toml, the PNGs, and for the sweep
    /// train.csv and test.csv, into `dir` (created). Returns the files.
    pub fn write(&self, dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
        std::fs::create_dir_all(dir)
            .map_err(|e| anyhow::anyhow!("cannot create {}: {e}", dir.display()))?;
        let mut files = Vec::new();
        let p = dir.join("run.csv");
        write_csv(&p, &self.rows)?;
        files.push(p);
        let p = dir.join("summary.json");
        std::fs::write(&p, serde_json::to_string_pretty(&self.summary)? + "\n")
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display()))?;
        files.push(p);
        let p = dir.join("model.toml");
        std::fs::write(&p, self.model.to_toml_string()?)
            .map_err(|e| anyhow::anyhow!("cannot write {}: {e}", p.display()))?;
        files.push(p);
        if let Some((train, test)) = &self.sweeps {
            for (name, rec) in [("train.csv", train), ("test.csv", test)] {
                let p = dir.join(name);
                identification::write_sweep_csv(&p, rec)?;
                files.push(p);
            }
        }
        let title = format!("{} ({})", self.summary.scenario, self.summary.config);
        files.extend(figures::write_figures(
            dir,
            &title,
            &self.rows,
            self.scales,
            self.master_scaled_m.as_deref(),
        )?);
        Ok(files)
    }
}
