//! The open-loop experiments: the stage driven without feedback.
//!
//! - `sweep`: a full-stroke voltage triangle (0..10 V, 2 s period), no
//!   compensation. The reference is the chord of the last loop, the straight
//!   line an uncompensated controller would assume; the loop's width is the
//!   hysteresis (DESIGN §7: 10-15% of travel at full stroke). A second,
//!   small-signal triangle (4.5..5.5 V) gives the ~2% figure.
//! - `feedforward`: the inverse PI model alone on a desired displacement
//!   triangle 5..95 um (2 s period) after a 1 s lead-in.
//!
//! Each sample: read the sensors at t, then apply the voltage over [t, t+dt]
//! (the order of the teleoperated loop). Figures are taken after the first
//! cycle, which wipes out the unknown initial state of the hysteresis.

use super::clock::Stopwatch;
use super::metrics::loop_width;
use super::RunError;
use crate::record::Row;
use teleop_common::config::Config;
use teleop_common::device::StageDriver;
use teleop_common::hysteresis::{Compensator, HysteresisModel};
use teleop_common::site::ramp::Conditioning;
use teleop_world::{SimStage, Sweep, WorldParams};

/// Sweep triangle: 0..10 V input, period [s].
pub const SWEEP_PERIOD_S: f64 = 2.0;
pub const SWEEP_HIGH_V: f64 = 10.0;
/// Feedforward desired triangle [m] and period [s], after a lead-in [s]:
/// inside both the allowed travel and the positions the identification
/// sweep (0..10 V, whose steady loop spans about 15..113 um on the
/// simulated stage) covered.
pub const FF_LOW_M: f64 = 20e-6;
pub const FF_HIGH_M: f64 = 90e-6;
pub const FF_PERIOD_S: f64 = 2.0;
pub const FF_LEAD_IN_S: f64 = 1.0;

/// An open-loop run: the record and its figures.
#[derive(Debug, Clone)]
pub struct OpenLoopRun {
    pub rows: Vec<Row>,
    /// First row counted in the figures.
    pub window_start: usize,
    /// Loop width of the last cycle: position against voltage (sweep) or
    /// against the desired position (feedforward) [m].
    pub loop_width_m: f64,
    /// Width of the small-signal loop (sweep only) [m].
    pub small_signal_width_m: Option<f64>,
    /// Samples whose command was clipped (range or slew).
    pub saturated: u64,
    /// Wall-clock and CPU time of the loop [s].
    pub wall_s: f64,
    pub cpu_s: f64,
}

fn cycles(duration_s: f64, lead_in_s: f64, period_s: f64) -> Result<u32, RunError> {
    let c = ((duration_s - lead_in_s) / period_s + 1e-9).floor();
    if c < 2.0 {
        return Err(RunError::Setting {
            key: "run.duration_s".into(),
            why: format!(
                "{duration_s} s is less than the lead-in ({lead_in_s} s) plus two cycles of {period_s} s"
            ),
        });
    }
    Ok(c as u32)
}

fn stage_of(world: &WorldParams) -> Result<SimStage, RunError> {
    SimStage::new(&world.stage, &world.cell, world.seed).map_err(|e| RunError::World {
        context: "world".into(),
        error: e,
    })
}

fn drive_triangle(
    world: &WorldParams,
    sweep: &Sweep,
    dt_s: f64,
    n: usize,
) -> Result<Vec<(f64, f64, f64, f64)>, RunError> {
    let mut stage = stage_of(world)?;
    let mut out = Vec::with_capacity(n);
    for k in 0..n {
        let t = k as f64 * dt_s;
        let s = stage.read(t);
        let x_true = stage.truth().position_m;
        let applied = stage.write_voltage(sweep.voltage_at(t), dt_s);
        out.push((t, applied, s.position_m, x_true));
    }
    Ok(out)
}

/// The raw hysteresis loops (no compensation).
pub fn run_sweep(
    world: &WorldParams,
    cfg: &Config,
    duration_s: f64,
) -> Result<OpenLoopRun, RunError> {
    let dt_s = 1.0 / cfg.slave.rate_hz;
    let n_cycles = cycles(duration_s, 0.0, SWEEP_PERIOD_S)?;
    let sweep = Sweep::Triangle {
        low_v: 0.0,
        high_v: SWEEP_HIGH_V,
        period_s: SWEEP_PERIOD_S,
        cycles: n_cycles,
        lead_in_s: 0.0,
    };
    let n = (duration_s / dt_s).round() as usize;
    let watch = Stopwatch::start();
    let samples = drive_triangle(world, &sweep, dt_s, n)?;
    let (wall_s, cpu_s) = watch.elapsed();
    // The chord of the last whole loop.
    let per = (SWEEP_PERIOD_S / dt_s).round() as usize;
    let last_end = (n_cycles as usize * per).min(n);
    let last = &samples[last_end.saturating_sub(per)..last_end];
    let (lo, hi) = last.iter().fold((last[0], last[0]), |(lo, hi), s| {
        (
            if s.1 < lo.1 { *s } else { lo },
            if s.1 > hi.1 { *s } else { hi },
        )
    });
    let slope = (hi.3 - lo.3) / (hi.1 - lo.1);
    let rows = samples
        .iter()
        .map(|&(t, v, x, xt)| Row {
            t_s: t,
            slave_reference_m: Some(lo.3 + slope * (v - lo.1)),
            slave_position_m: Some(x),
            voltage_v: Some(v),
            true_position_m: Some(xt),
            ..Row::default()
        })
        .collect();
    let width = loop_width(&last.iter().map(|s| (s.1, s.3)).collect::<Vec<_>>());

    // Small signal: 10% of the stroke around mid travel.
    let small = Sweep::small_triangle();
    let ns = (small.duration_s() / dt_s).round() as usize;
    let sm = drive_triangle(world, &small, dt_s, ns)?;
    let Sweep::Triangle { period_s, .. } = small else {
        unreachable!("small_triangle is a triangle")
    };
    let sper = (period_s / dt_s).round() as usize;
    let small_last: Vec<(f64, f64)> = sm[ns.saturating_sub(sper)..]
        .iter()
        .map(|s| (s.1, s.3))
        .collect();
    Ok(OpenLoopRun {
        rows,
        window_start: per.min(n),
        loop_width_m: width,
        small_signal_width_m: Some(loop_width(&small_last)),
        saturated: 0,
        wall_s,
        cpu_s,
    })
}

/// Length of the conditioning cycle [s].
pub const CONDITIONING_S: f64 = 1.0;
/// Its peak voltage [V]: the top of the identification sweep.
pub const CONDITIONING_PEAK_V: f64 = 10.0;

/// The conditioning cycle with `peak_v` (the site's, see
/// [`Conditioning`]): applied to the stage and told to the compensator
/// before feedforward and teleoperated runs.
pub fn conditioning(peak_v: f64) -> Conditioning {
    Conditioning {
        peak_v,
        duration_s: CONDITIONING_S,
    }
}

/// The conditioning cycle at `t_s`: a raised cosine 0 -> `peak_v` -> 0 V.
pub fn conditioning_voltage_v(t_s: f64, peak_v: f64) -> f64 {
    conditioning(peak_v).voltage_v(t_s)
}

/// The conditioning peak: [`CONDITIONING_PEAK_V`], or with a cell in
/// front of the needle the voltage at which the model's loading curve
/// (from its reset state) comes within 10 um of the membrane, so that
/// conditioning never touches the cell. The plays above half that peak are
/// then not wiped out; the closed loop absorbs what they leave.
pub fn conditioning_peak_v(model: &HysteresisModel, world: &WorldParams) -> Result<f64, RunError> {
    if !world.cell.enabled {
        return Ok(CONDITIONING_PEAK_V);
    }
    let limit = world.cell.surface_position_m - 10e-6;
    let mut m = model.build()?;
    let mut v = 0.0;
    if m.step(v) >= limit {
        return Ok(0.0);
    }
    while v < CONDITIONING_PEAK_V {
        if m.step(v + 0.05) >= limit {
            break;
        }
        v += 0.05;
    }
    Ok(v)
}

/// Desired position of the feedforward run at `t_s` [m]; `x0_m` where
/// the stage rests at t = 0.
pub fn feedforward_target_m(t_s: f64, x0_m: f64) -> f64 {
    if t_s < FF_LEAD_IN_S {
        let w = 0.5 - 0.5 * (std::f64::consts::PI * t_s / FF_LEAD_IN_S).cos();
        return x0_m + (FF_LOW_M - x0_m) * w;
    }
    let phase = ((t_s - FF_LEAD_IN_S) / FF_PERIOD_S).fract();
    let tri = if phase < 0.5 {
        2.0 * phase
    } else {
        2.0 - 2.0 * phase
    };
    FF_LOW_M + (FF_HIGH_M - FF_LOW_M) * tri
}

/// The inverse PI model alone, open loop.
pub fn run_feedforward(
    world: &WorldParams,
    cfg: &Config,
    model: &HysteresisModel,
    duration_s: f64,
) -> Result<OpenLoopRun, RunError> {
    let dt_s = 1.0 / cfg.slave.rate_hz;
    let n_cycles = cycles(duration_s, FF_LEAD_IN_S, FF_PERIOD_S)?;
    let amp = &cfg.slave.amplifier;
    let mut stage = stage_of(world)?;
    let mut comp = model.compensator(0.0)?;
    let peak = conditioning_peak_v(model, world)?;
    let nc = (CONDITIONING_S / dt_s).round() as usize;
    for k in 0..=nc {
        let applied = stage.write_voltage(conditioning_voltage_v(k as f64 * dt_s, peak), dt_s);
        comp.applied(applied);
    }
    let x0 = comp.predicted_displacement_m();
    let n = (duration_s / dt_s).round() as usize;
    let mut rows = crate::record::record_buffer(n);
    let mut saturated = 0u64;
    let mut v_last = 0.0f64;
    let step = amp.slew_v_per_s * dt_s;
    let watch = Stopwatch::start();
    for k in 0..n {
        let t = k as f64 * dt_s;
        let s = stage.read(t);
        let x_true = stage.truth().position_m;
        let xd = feedforward_target_m(t, x0);
        let v_raw = comp.invert(xd);
        let v = v_raw
            .clamp(v_last - step, v_last + step)
            .clamp(amp.min_v, amp.max_v);
        saturated += u64::from(v != v_raw);
        let applied = stage.write_voltage(v, dt_s);
        comp.applied(applied);
        v_last = applied;
        rows.push(Row {
            t_s: t,
            slave_reference_m: Some(xd),
            slave_position_m: Some(s.position_m),
            voltage_v: Some(applied),
            true_position_m: Some(x_true),
            ..Row::default()
        });
    }
    let (wall_s, cpu_s) = watch.elapsed();
    let per = (FF_PERIOD_S / dt_s).round() as usize;
    let lead = (FF_LEAD_IN_S / dt_s).round() as usize;
    let last_end = (lead + n_cycles as usize * per).min(n);
    let last: Vec<(f64, f64)> = rows[last_end.saturating_sub(per)..last_end]
        .iter()
        .map(|r| {
            (
                r.slave_reference_m.unwrap_or(f64::NAN),
                r.true_position_m.unwrap_or(f64::NAN),
            )
        })
        .collect();
    Ok(OpenLoopRun {
        window_start: (lead + per).min(n),
        loop_width_m: loop_width(&last),
        small_signal_width_m: None,
        saturated,
        wall_s,
        cpu_s,
        rows,
    })
}
