//! summary.json: the figures of one run. Definitions (also in
//! docs/SIMULATION.md "Figures", where each name means one thing in every
//! command):
//!
//! - tracking error = true needle position - the reference the slave
//!   followed at that sample (kp (theta + offset) as received, i.e. delayed
//!   by T1 and the exchange, after Fp; for the open-loop scenarios the
//!   desired position). Counted over engaged samples (teleoperated) or
//!   after the first cycle (open loop). `tracking_measured_*` uses the
//!   strain gauge instead (what the controller sees: 1 nm noise, one sample
//!   late; the live server's and the demo's `tracking_measured_rms_nm`).
//!   `tracking_vs_master_rms_nm` compares with the master's undelayed
//!   kp (theta_true + offset) instead.
//! - force tracking (`force_tracking_rms_pct`) = Fh (handle load cell) -
//!   kf Ff(Fe received) rendered, the same master sample (what the master's
//!   impedance adds, b̄m theta' + j̄m theta'' over Lm, and noise), RMS over
//!   engaged samples as % of the peak |rendered|; `force_reflection_rms_pct`
//!   = rendered - kf Fe as the needle load cell read it at the slave, the
//!   same instant (what T2, the exchange and Ff do), RMS over engaged
//!   samples as % of kf times the peak reading. Both null without contact
//!   (the true cell force never above 0). The demo's figures of the same
//!   names are the same definitions on wall time (`teleop_sim::transparency`).
//! - puncture_time_s, puncture_felt_s: null without a puncture.
//! - peak_force_n: the largest true cell force.
//! - voltage_saturated_pct: samples whose command the amplifier range or the
//!   slew limit clipped; master_torque_saturated_pct the same for the
//!   master's torque limit.
//! - needle_travel_after_puncture_um: the largest true needle position
//!   after the peak of the needle load cell's reading minus the position at
//!   the peak (`teleop_sim::transparency`'s overshoot, offline); null
//!   without a puncture.
//! - passivity (null with `passivity.mode = off`): the layer's figures
//!   (DESIGN §13) at the end of the session, energies in master units [J]:
//!   each port's cumulative input and output, the channel's observed
//!   energy (inputs minus outputs of both ports at the same instant), what
//!   each passivity controller dissipated, the deficit (what the bounded
//!   controllers could not dissipate) and its share of the input, and the
//!   slave reference's drift, at the end and its largest.
//! - link (absent on a constant-delay link): the `run.link.*` impairment
//!   (jitter, loss, proto, reorder, delay steps) and, per direction, the
//!   messages sent, lost, dropped as late (older than the newest received)
//!   and held back to keep their order.
//! - realtime_factor: simulated time / wall-clock time of the loop;
//!   realtime_factor_cpu: the same over the CPU time of the loop's threads
//!   (both, when the master's half runs on its own: waiting included, as
//!   it spins), which a loaded machine distorts less. Neither is
//!   deterministic; everything else is, for a seed, whatever loop_threads.
//! - loop_threads: threads the teleoperated loop ran on (`run.threads`;
//!   null open loop).

use super::identification::IdentificationReport;
use super::metrics::ErrorStats;
use crate::record::Row;
use serde::Serialize;
use teleop_common::control::passivity::{PassivityFigures, PassivityState};
use teleop_common::hysteresis::Compensator;
use teleop_common::protocol::link::PlayoutState;
use teleop_common::protocol::messages::HoldCause;
use teleop_common::site::master::MasterSite;
use teleop_common::site::slave::SlaveSite;
use teleop_common::stability::as_built::AsBuiltCheck;
use teleop_common::stability::StabilityReport;

/// The stability check of the run's delay, as a handshake would make it
/// (`teleop_common::protocol::handshake`, T1 + T2 taken as the measured
/// round trip).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StabilitySummary {
    /// T1 + T2 of the run [s].
    pub round_trip_s: f64,
    /// The round trip T the handshake would certify for it, and the check's
    /// delay: max(declared bound, T1 + T2 x margin) + exchange hold [s].
    pub certified_delay_s: f64,
    /// The round trip the two-port was checked at: T, or with the
    /// passivity layer the loops' own hold (DESIGN eq. 13.12) [s].
    pub checked_delay_s: f64,
    /// The exchange's worst-case sample-and-hold included in T [s].
    pub exchange_hold_s: f64,
    /// The ideal two-port and the loops as built both pass every delay in
    /// [0, T]: what a handshake accepts (DESIGN §12, §9).
    pub certified: bool,
    /// Largest T both pass [s]; None if no delay does.
    pub tolerated_delay_s: Option<f64>,
    /// The ideal two-port's check (DESIGN §5).
    #[serde(flatten)]
    pub report: StabilityReport,
    /// The loops as built (DESIGN §12).
    pub as_built: AsBuiltCheck,
}

/// When and why the slave first left Engaged.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct HoldSummary {
    pub t_s: f64,
    pub cause: HoldCause,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub scenario: String,
    /// "preset NAME" or the config file.
    pub config: String,
    /// The preset's name, when the config is one.
    pub preset: Option<String>,
    pub seed: u64,
    pub t1_s: f64,
    pub t2_s: f64,
    pub duration_s: f64,
    /// Slave samples simulated (each with its master and link events).
    pub steps: u64,
    pub tracking_rms_nm: f64,
    pub tracking_max_nm: f64,
    pub tracking_rms_pct_travel: f64,
    pub tracking_max_pct_travel: f64,
    pub tracking_measured_rms_nm: f64,
    pub tracking_vs_master_rms_nm: Option<f64>,
    /// RMS of Fh - rendered over engaged samples, % of the peak |rendered|;
    /// None without contact.
    pub force_tracking_rms_pct: Option<f64>,
    /// RMS of rendered - kf Fe (needle load cell) over engaged samples, %
    /// of kf times the peak |Fe|; None without contact.
    pub force_reflection_rms_pct: Option<f64>,
    /// When the membrane broke (run time) [s]; None: no puncture.
    pub puncture_time_s: Option<f64>,
    /// When the simulated hand felt it (run time) [s]; None without a
    /// puncture.
    pub puncture_felt_s: Option<f64>,
    pub peak_force_n: f64,
    pub voltage_saturated_pct: f64,
    /// Slave samples at which the master's torque command was clipped by
    /// its limit (teleoperated) [%].
    pub master_torque_saturated_pct: Option<f64>,
    /// Loop width of the last cycle (open loop) [% of travel]: position
    /// against voltage (sweep) or against the desired position (feedforward).
    pub hysteresis_width_pct_travel: Option<f64>,
    /// The same for a 10%-of-stroke triangle (sweep).
    pub small_signal_width_pct_travel: Option<f64>,
    /// Share of samples engaged (teleoperated) [%].
    pub engaged_pct: Option<f64>,
    pub hold: Option<HoldSummary>,
    /// Samples the sites refused for non-finite input (slave + master).
    pub refused_samples: u64,
    /// After the run, the slave's shutdown (Hold, the safe position, 0 V)
    /// finished within its bound (teleoperated).
    pub shutdown_ramped_down: Option<bool>,
    /// Before the session, the stage parked at rest at its start position
    /// (teleoperated). `false`: it was still moving at its bound, and the
    /// session engaged from where it was (a live server would refuse).
    pub parked_settled: Option<bool>,
    pub identification: IdentificationReport,
    pub stability: Option<StabilitySummary>,
    /// How far the needle went on after the puncture [um]; None without.
    pub needle_travel_after_puncture_um: Option<f64>,
    /// The passivity layer (DESIGN §13); None when off.
    pub passivity: Option<PassivitySummary>,
    /// The impaired link and what it did; absent on a constant line.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub link: Option<LinkSummary>,
    pub realtime_factor: f64,
    pub realtime_factor_cpu: f64,
    pub loop_threads: Option<usize>,
}

/// Error statistics of a run, before they become a [`Summary`].
#[derive(Debug, Clone, Copy, Default)]
pub struct Figures {
    pub tracking: ErrorStats,
    pub measured: ErrorStats,
    pub vs_master: ErrorStats,
    pub force: ErrorStats,
    pub reflection: ErrorStats,
    pub peak_rendered_n: f64,
    pub peak_scaled_cell_n: f64,
    pub peak_force_n: f64,
    pub saturated: u64,
    pub master_saturated: u64,
    pub samples: u64,
    pub engaged: u64,
}

/// `count` of `samples` in % (0 without samples): the one formula of the
/// saturation and engagement shares, over a run or part of one.
pub fn pct_of_samples(count: u64, samples: u64) -> f64 {
    if samples > 0 {
        100.0 * count as f64 / samples as f64
    } else {
        0.0
    }
}

/// The impaired link of a run (`run.link.*`) and what it did with each
/// direction's messages: nothing dropped goes uncounted.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct LinkSummary {
    pub settings: super::impaired::LinkImpairment,
    /// Master -> slave.
    pub m2s: super::impaired::LinkCounts,
    /// Slave -> master.
    pub s2m: super::impaired::LinkCounts,
}

/// The passivity layer's figures at the end of a session (DESIGN §13).
#[derive(Debug, Clone, PartialEq, Serialize, serde::Deserialize)]
pub struct PassivitySummary {
    /// The handle port: its energies, the damper's dissipation and deficit.
    pub master: PassivityFigures,
    /// The needle port: its energies, the admittance's dissipation and
    /// deficit.
    pub slave: PassivityFigures,
    /// Both ports' input energy [J, master units].
    pub input_j: f64,
    /// Both ports' output energy [J].
    pub output_j: f64,
    /// input - output: the channel's observed energy now (>= 0: passive) [J].
    pub channel_j: f64,
    /// Dissipated by the two controllers [J].
    pub dissipated_j: f64,
    /// Not dissipated for want of a larger bound [J].
    pub deficit_j: f64,
    /// deficit / input [%] (0 without input).
    pub deficit_pct_of_input: f64,
    /// The slave reference's drift at the end [um] and its largest |value|.
    pub drift_final_um: f64,
    pub drift_peak_um: f64,
    /// The playouts (DESIGN eq. 13.16) of the master's state at the slave
    /// and of the force at the master; None when off (or not reported).
    pub playout_at_slave: Option<PlayoutState>,
    pub playout_at_master: Option<PlayoutState>,
}

impl PassivitySummary {
    /// None when the layer is off.
    pub fn of<C: Compensator>(master: &MasterSite, slave: &SlaveSite<C>) -> Option<Self> {
        Self::from_states(master.passivity_state()?, slave.passivity_state()?)
    }

    /// Both sites' layers as their sites report them (offline, or the live
    /// sites' summaries); None without the slave's drift.
    pub fn from_states(master: PassivityState, slave: PassivityState) -> Option<Self> {
        Some(PassivitySummary {
            playout_at_slave: slave.playout,
            playout_at_master: master.playout,
            ..Self::from_figures(
                master.figures,
                slave.figures,
                slave.drift_m?,
                slave.drift_peak_m?,
            )
        })
    }

    /// From each site's figures and the slave's drift now and at its
    /// largest [m] (what the live sites' summaries carry).
    pub fn from_figures(m: PassivityFigures, s: PassivityFigures, drift: f64, peak: f64) -> Self {
        let input_j = m.own.in_j + s.own.in_j;
        let output_j = m.own.out_j + s.own.out_j;
        let deficit_j = m.deficit_j + s.deficit_j;
        PassivitySummary {
            master: m,
            slave: s,
            input_j,
            output_j,
            channel_j: input_j - output_j,
            dissipated_j: m.dissipated_j + s.dissipated_j,
            deficit_j,
            deficit_pct_of_input: pct_of(deficit_j, input_j),
            drift_final_um: drift * 1e6,
            drift_peak_um: peak * 1e6,
            playout_at_slave: None,
            playout_at_master: None,
        }
    }
}

fn pct_of(part: f64, whole: f64) -> f64 {
    if whole > 0.0 {
        100.0 * part / whole
    } else {
        0.0
    }
}

/// The largest true needle position after the peak of the needle load
/// cell's reading, minus the position at the peak [um]; None without a
/// puncture or a record of both.
pub fn needle_travel_after_puncture_um(rows: &[Row], punctured: bool) -> Option<f64> {
    if !punctured {
        return None;
    }
    let (k, _) = rows
        .iter()
        .enumerate()
        .filter_map(|(k, r)| r.fe_n.filter(|f| f.is_finite()).map(|f| (k, f)))
        .max_by(|a, b| a.1.total_cmp(&b.1))?;
    let at = rows[k].true_position_m?;
    let after = rows[k..]
        .iter()
        .filter_map(|r| r.true_position_m)
        .fold(f64::NEG_INFINITY, f64::max);
    after.is_finite().then(|| (after - at).max(0.0) * 1e6)
}
