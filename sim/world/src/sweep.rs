//! Open-loop amplifier-input voltage sequences for hysteresis identification
//! (DESIGN §3: fit on decaying minor loops, judge on a different, held-out
//! sweep) and for the hysteresis-width checks (triangles). All start at 0 V,
//! where a fresh [`SimStage`](super::SimStage) rests, and stay inside
//! 0..2c (c the centre), i.e. 0..10 V by default.

use super::{check_finite, check_non_negative, check_positive, invalid, WorldError};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::f64::consts::PI;

/// A voltage sequence v(t) [V at the amplifier input].
#[derive(Debug, Clone, PartialEq)]
pub enum Sweep {
    /// v = c - A(t) cos(2 pi f t), A going linearly from `start_amplitude_v`
    /// to `end_amplitude_v` over `cycles` periods: nested, decaying minor
    /// loops around c.
    DecayingSine {
        center_v: f64,
        start_amplitude_v: f64,
        end_amplitude_v: f64,
        frequency_hz: f64,
        cycles: u32,
    },
    /// Held-out shape: v = c(t) - A(t) (0.6 cos(2 pi f1 t) + 0.4 cos(2 pi f2
    /// t)), A = A0 exp(-t / (T / 2.5)), and a centre drifting by up to 0.2
    /// (A0 - A) at `drift_hz`; stays inside c0 +- A0.
    TwoToneDrift {
        center_v: f64,
        amplitude_v: f64,
        f1_hz: f64,
        f2_hz: f64,
        drift_hz: f64,
        duration_s: f64,
    },
    /// A ramp from 0 V to `low_v` over `lead_in_s` (0: a jump, which the
    /// slew limit turns into a ramp), then `cycles` triangles
    /// low -> high -> low of `period_s` each.
    Triangle {
        low_v: f64,
        high_v: f64,
        period_s: f64,
        cycles: u32,
        lead_in_s: f64,
    },
    /// Ramps at `rate_v_per_s` from 0 V through the reversal points
    /// `points_v` in turn (no other history shape: minor loops of random
    /// size, nested or not, wherever the points fall). Built by
    /// [`Sweep::random_ramps`].
    Ramps {
        points_v: Vec<f64>,
        rate_v_per_s: f64,
    },
}

impl Sweep {
    /// Identification (training) sweep: 0..10 V, 1 Hz, amplitude 5 V
    /// decaying to 0.25 V over 12 cycles (12 s).
    pub fn training() -> Self {
        Sweep::DecayingSine {
            center_v: 5.0,
            start_amplitude_v: 5.0,
            end_amplitude_v: 0.25,
            frequency_hz: 1.0,
            cycles: 12,
        }
    }

    /// Held-out validation sweep, a different history from
    /// [`training`](Self::training): two tones (0.7 and 1.9 Hz), drifting
    /// centre, exponential decay, 12 s.
    pub fn held_out() -> Self {
        Sweep::TwoToneDrift {
            center_v: 5.0,
            amplitude_v: 5.0,
            f1_hz: 0.7,
            f2_hz: 1.9,
            drift_hz: 0.13,
            duration_s: 12.0,
        }
    }

    /// Full stroke: 0..10 V input (0..100 V piezo), 2 s period, 3 cycles.
    pub fn full_stroke_triangle() -> Self {
        Sweep::Triangle {
            low_v: 0.0,
            high_v: 10.0,
            period_s: 2.0,
            cycles: 3,
            lead_in_s: 0.0,
        }
    }

    /// Small amplitude: 4.5..5.5 V input (10% of the stroke) around mid
    /// travel, 0.5 s period, 3 cycles after a 1 s lead-in.
    pub fn small_triangle() -> Self {
        Sweep::Triangle {
            low_v: 4.5,
            high_v: 5.5,
            period_s: 0.5,
            cycles: 3,
            lead_in_s: 1.0,
        }
    }

    /// Ramps between `reversals` random reversal points in `low_v..high_v`
    /// at `rate_v_per_s`, alternately up and down (each point uniform
    /// between the last one and the end of the range it heads for), from
    /// 0 V; the same `seed`, the same points.
    pub fn random_ramps(
        low_v: f64,
        high_v: f64,
        rate_v_per_s: f64,
        reversals: usize,
        seed: u64,
    ) -> Result<Self, WorldError> {
        check_finite("sweep.low_v", low_v)?;
        check_finite("sweep.high_v", high_v)?;
        if low_v >= high_v {
            return Err(invalid("sweep.high_v", "must be > low_v"));
        }
        check_positive("sweep.rate_v_per_s", rate_v_per_s)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut cur = 0.0f64.clamp(low_v, high_v);
        let mut points_v = Vec::with_capacity(reversals);
        for k in 0..reversals {
            let (a, b) = if k % 2 == 0 {
                (cur, high_v)
            } else {
                (low_v, cur)
            };
            cur = a + (b - a) * rng.random::<f64>();
            points_v.push(cur);
        }
        let s = Sweep::Ramps {
            points_v,
            rate_v_per_s,
        };
        s.validate()?;
        Ok(s)
    }

    /// Length of the sequence [s].
    pub fn duration_s(&self) -> f64 {
        match *self {
            Sweep::Ramps {
                ref points_v,
                rate_v_per_s,
            } => {
                let mut prev = 0.0;
                let mut path_v = 0.0;
                for &p in points_v {
                    path_v += (p - prev).abs();
                    prev = p;
                }
                path_v / rate_v_per_s
            }
            Sweep::DecayingSine {
                frequency_hz,
                cycles,
                ..
            } => cycles as f64 / frequency_hz,
            Sweep::TwoToneDrift { duration_s, .. } => duration_s,
            Sweep::Triangle {
                period_s,
                cycles,
                lead_in_s,
                ..
            } => lead_in_s + period_s * cycles as f64,
        }
    }

    /// Voltage at `t_s`; holds the last value after the end.
    pub fn voltage_at(&self, t_s: f64) -> f64 {
        let t = t_s.clamp(0.0, self.duration_s());
        match *self {
            Sweep::Ramps {
                ref points_v,
                rate_v_per_s,
            } => {
                // Walk the path: volts travelled by t, segment by segment.
                let mut left_v = t * rate_v_per_s;
                let mut prev = 0.0;
                for &p in points_v {
                    let d = (p - prev).abs();
                    if left_v <= d {
                        return prev + (p - prev).signum() * left_v;
                    }
                    left_v -= d;
                    prev = p;
                }
                prev
            }
            Sweep::DecayingSine {
                center_v,
                start_amplitude_v,
                end_amplitude_v,
                frequency_hz,
                cycles,
            } => {
                let frac = t * frequency_hz / cycles as f64;
                let a = start_amplitude_v + (end_amplitude_v - start_amplitude_v) * frac;
                center_v - a * (2.0 * PI * frequency_hz * t).cos()
            }
            Sweep::TwoToneDrift {
                center_v,
                amplitude_v,
                f1_hz,
                f2_hz,
                drift_hz,
                duration_s,
            } => {
                let a = amplitude_v * (-t / (duration_s / 2.5)).exp();
                let c = center_v + 0.2 * (amplitude_v - a) * (2.0 * PI * drift_hz * t).sin();
                c - a * (0.6 * (2.0 * PI * f1_hz * t).cos() + 0.4 * (2.0 * PI * f2_hz * t).cos())
            }
            Sweep::Triangle {
                low_v,
                high_v,
                period_s,
                lead_in_s,
                ..
            } => {
                if t < lead_in_s {
                    return low_v * t / lead_in_s;
                }
                let phase = ((t - lead_in_s) / period_s).fract();
                let tri = if phase < 0.5 {
                    2.0 * phase
                } else {
                    2.0 - 2.0 * phase
                };
                // The last sample (phase wraps to 0 at the end) is back at low.
                low_v + (high_v - low_v) * tri
            }
        }
    }

    /// Check the shape's numbers; the error names the bad field.
    pub fn validate(&self) -> Result<(), WorldError> {
        match *self {
            Sweep::Ramps {
                ref points_v,
                rate_v_per_s,
            } => {
                for &p in points_v {
                    check_finite("sweep.points_v", p)?;
                }
                check_positive("sweep.rate_v_per_s", rate_v_per_s)?;
            }
            Sweep::DecayingSine {
                center_v,
                start_amplitude_v,
                end_amplitude_v,
                frequency_hz,
                cycles,
            } => {
                check_finite("sweep.center_v", center_v)?;
                check_non_negative("sweep.start_amplitude_v", start_amplitude_v)?;
                check_non_negative("sweep.end_amplitude_v", end_amplitude_v)?;
                check_positive("sweep.frequency_hz", frequency_hz)?;
                if cycles == 0 {
                    return Err(invalid("sweep.cycles", "must be >= 1"));
                }
            }
            Sweep::TwoToneDrift {
                center_v,
                amplitude_v,
                f1_hz,
                f2_hz,
                drift_hz,
                duration_s,
            } => {
                check_finite("sweep.center_v", center_v)?;
                check_non_negative("sweep.amplitude_v", amplitude_v)?;
                check_non_negative("sweep.f1_hz", f1_hz)?;
                check_non_negative("sweep.f2_hz", f2_hz)?;
                check_non_negative("sweep.drift_hz", drift_hz)?;
                check_positive("sweep.duration_s", duration_s)?;
            }
            Sweep::Triangle {
                low_v,
                high_v,
                period_s,
                cycles,
                lead_in_s,
            } => {
                check_finite("sweep.low_v", low_v)?;
                check_finite("sweep.high_v", high_v)?;
                check_positive("sweep.period_s", period_s)?;
                check_non_negative("sweep.lead_in_s", lead_in_s)?;
                if cycles == 0 {
                    return Err(invalid("sweep.cycles", "must be >= 1"));
                }
            }
        }
        Ok(())
    }

    /// The sequence sampled every `dt_s` from 0 to the end, inclusive.
    pub fn samples(&self, dt_s: f64) -> Result<Vec<f64>, WorldError> {
        self.validate()?;
        check_positive("sweep.dt_s", dt_s)?;
        let n = (self.duration_s() / dt_s).round();
        if n > 1e9 {
            return Err(invalid(
                "sweep.dt_s",
                format!("{n} samples is too many (duration / dt)"),
            ));
        }
        Ok((0..=n as usize)
            .map(|k| self.voltage_at(k as f64 * dt_s))
            .collect())
    }
}
