//! (cos, sin) of a phase quadratic in time, sampled at equal steps, by one
//! complex product a step instead of a sincos: the free-motion chirp's two
//! sincos a master sample were a twentieth of an offline run's step
//! (docs/SIMULATION.md, Speed).
//!
//! For phi(t) = phi0 + phi1 t + phi2 t^2 / 2 and a step h, the phase
//! advances by d(t) = phi1 h + phi2 (t h + h^2 / 2), and d by phi2 h^2 a
//! step: z <- z e^{i d}, e^{i d} <- e^{i d} e^{i phi2 h^2}. The products
//! drift by rounding only, and the phasor is set
//! exactly again every [`RESYNC_STEPS`] steps and whenever time does not
//! advance by the step it was set for (the first call, a jump, a new step).

/// Steps between exact evaluations. The rounding of e^{i d} grows the
/// phase error with the square of the steps: 256 keep it near 1e-12 rad.
pub const RESYNC_STEPS: u32 = 256;

/// A quadratic phase [rad]: phi0 + phi1 t + phi2 t^2 / 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct QuadraticPhase {
    pub phi0_rad: f64,
    pub phi1_rad_s: f64,
    pub phi2_rad_s2: f64,
}

impl QuadraticPhase {
    #[inline]
    pub fn at(&self, t_s: f64) -> f64 {
        self.phi0_rad + t_s * (self.phi1_rad_s + 0.5 * self.phi2_rad_s2 * t_s)
    }
}

#[derive(Debug, Clone, Copy, PartialEq)]
struct Set {
    phase: QuadraticPhase,
    t_s: f64,
    step_s: f64,
    /// e^{i phi(t)}.
    z: (f64, f64),
    /// e^{i d(t)}.
    r: (f64, f64),
    /// e^{i phi2 h^2}.
    q: (f64, f64),
    steps: u32,
}

/// (cos, sin) of a [`QuadraticPhase`] at increasing, equally spaced times.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Phasor {
    set: Option<Set>,
}

#[inline]
fn mul(a: (f64, f64), b: (f64, f64)) -> (f64, f64) {
    (a.0 * b.0 - a.1 * b.1, a.0 * b.1 + a.1 * b.0)
}

#[inline]
fn cis(x: f64) -> (f64, f64) {
    let (s, c) = x.sin_cos();
    (c, s)
}

impl Phasor {
    /// (cos phi(t), sin phi(t)). `step_s` is the spacing the caller samples
    /// at: a call at the previous time plus `step_s` (to a part in 1e9) with
    /// the same phase advances the phasor; any other call evaluates exactly.
    #[inline]
    pub fn cos_sin(&mut self, phase: QuadraticPhase, t_s: f64, step_s: f64) -> (f64, f64) {
        if let Some(s) = &mut self.set {
            let next_s = s.t_s + s.step_s;
            if s.phase == phase
                && s.step_s == step_s
                && s.steps < RESYNC_STEPS
                && (t_s - next_s).abs() <= 1e-9 * step_s
            {
                s.z = mul(s.z, s.r);
                s.r = mul(s.r, s.q);
                s.t_s = t_s;
                s.steps += 1;
                return s.z;
            }
        }
        let z = cis(phase.at(t_s));
        // d(t) from its formula, not as a difference of two large phases.
        let d = step_s * (phase.phi1_rad_s + phase.phi2_rad_s2 * (t_s + 0.5 * step_s));
        self.set = Some(Set {
            phase,
            t_s,
            step_s,
            z,
            r: cis(d),
            q: cis(phase.phi2_rad_s2 * step_s * step_s),
            steps: 0,
        });
        z
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_phasor_follows_the_exact_chirp_and_recovers_from_jumps() {
        let phase = QuadraticPhase {
            phi0_rad: 0.3,
            phi1_rad_s: 2.0 * std::f64::consts::PI * 0.2,
            phi2_rad_s2: 2.0 * std::f64::consts::PI * 1.8 / 20.0,
        };
        let h = 1e-4;
        let mut p = Phasor::default();
        let mut worst: f64 = 0.0;
        for k in 0..200_000u64 {
            // A jump back and one forward: exact again at once.
            let t = match k {
                150_000 => 3.0,
                150_001..=150_010 => 3.0 + (k - 150_000) as f64 * h,
                _ => k as f64 * h,
            };
            let (c, s) = p.cos_sin(phase, t, h);
            let x = phase.at(t);
            worst = worst.max((c - x.cos()).abs()).max((s - x.sin()).abs());
        }
        assert!(worst < 1e-11, "{worst:e}");
        // It does advance by products (else this test proves nothing).
        assert!(p.set.unwrap().steps > 0);
    }
}
