//! Sensor building blocks shared by the stage and the master: a first-order
//! lag (sensor bandwidth), an ADC (quantisation and range), a fixed delay
//! line (samples of latency). No allocation; coefficients are cached per dt.

/// floor(x) without a libm call (see [`Adc::convert`]); |x| < 2^63.
#[inline]
pub fn fast_floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// Longest sensor delay a [`DelayLine`] holds [samples].
pub const MAX_DELAY_SAMPLES: usize = 7;

/// First-order low-pass y' = 2 pi fc (u - y), discretised exactly for a
/// held input: y += (1 - exp(-2 pi fc dt)) (u - y).
#[derive(Debug, Clone, Copy)]
pub struct FirstOrderLag {
    bandwidth_hz: f64,
    y: f64,
    cached_dt_s: f64,
    gain: f64,
}

impl FirstOrderLag {
    /// `bandwidth_hz` <= 0 or infinite means no lag (output = input).
    pub fn new(bandwidth_hz: f64, initial: f64) -> Self {
        Self {
            bandwidth_hz,
            y: initial,
            cached_dt_s: f64::NAN,
            gain: 1.0,
        }
    }

    #[inline]
    pub fn step(&mut self, u: f64, dt_s: f64) -> f64 {
        if !(self.bandwidth_hz > 0.0 && self.bandwidth_hz.is_finite()) {
            self.y = u;
            return u;
        }
        if dt_s != self.cached_dt_s {
            self.cached_dt_s = dt_s;
            self.gain = 1.0 - (-2.0 * std::f64::consts::PI * self.bandwidth_hz * dt_s).exp();
        }
        self.y += self.gain * (u - self.y);
        self.y
    }

    pub fn value(&self) -> f64 {
        self.y
    }
}

/// Mid-tread ADC over [min, max] with `bits` of resolution; saturates at
/// the ends of its range like real converters do.
#[derive(Debug, Clone, Copy)]
pub struct Adc {
    min: f64,
    lsb: f64,
    max_code: f64,
}

impl Adc {
    /// `bits` = 0 means no quantisation (infinite resolution, no range).
    pub fn new(min: f64, max: f64, bits: u32) -> Self {
        if bits == 0 {
            return Self {
                min: 0.0,
                lsb: 0.0,
                max_code: 0.0,
            };
        }
        let codes = 2f64.powi(bits as i32);
        Self {
            min,
            lsb: (max - min) / codes,
            max_code: codes - 1.0,
        }
    }

    /// One code [unit of the input].
    pub fn lsb(&self) -> f64 {
        self.lsb
    }

    #[inline]
    pub fn convert(&self, x: f64) -> f64 {
        if self.lsb == 0.0 {
            return x;
        }
        // Round half up without `f64::round`: on the baseline x86-64 target
        // it is a libm call, and this runs every sample.
        let c = (x - self.min) / self.lsb + 0.5;
        let code = if c.is_nan() || c <= 0.0 {
            0.0
        } else if c >= self.max_code {
            self.max_code
        } else {
            c as u64 as f64
        };
        self.min + code * self.lsb
    }
}

/// Returns what was pushed `delay` pushes ago (`delay` = 0: the value just
/// pushed). Starts filled with the initial value.
#[derive(Debug, Clone, Copy)]
pub struct DelayLine {
    buf: [f64; MAX_DELAY_SAMPLES + 1],
    head: usize,
    delay: usize,
}

impl DelayLine {
    /// `delay` is clamped to [`MAX_DELAY_SAMPLES`] (params validate it).
    pub fn new(delay: usize, initial: f64) -> Self {
        Self {
            buf: [initial; MAX_DELAY_SAMPLES + 1],
            head: 0,
            delay: delay.min(MAX_DELAY_SAMPLES),
        }
    }

    #[inline]
    pub fn push(&mut self, x: f64) {
        self.head = (self.head + 1) % self.buf.len();
        self.buf[self.head] = x;
    }

    #[inline]
    pub fn output(&self) -> f64 {
        let n = self.buf.len();
        self.buf[(self.head + n - self.delay) % n]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adc_rounds_to_codes_and_saturates() {
        let adc = Adc::new(0.0, 1.0, 2); // codes of 0.25
        assert_eq!(adc.convert(0.3), 0.25);
        assert_eq!(adc.convert(0.4), 0.5);
        assert_eq!(adc.convert(2.0), 0.75);
        assert_eq!(adc.convert(-1.0), 0.0);
    }

    #[test]
    fn fast_floor_matches_floor() {
        for x in [-2.5, -2.0, -0.1, 0.0, 0.1, 1.0, 1.9, 1e12 + 0.5] {
            assert_eq!(fast_floor(x), x.floor(), "{x}");
        }
    }

    #[test]
    fn delay_line_delays_by_n() {
        let mut d = DelayLine::new(2, 0.0);
        d.push(1.0);
        assert_eq!(d.output(), 0.0);
        d.push(2.0);
        assert_eq!(d.output(), 0.0);
        d.push(3.0);
        assert_eq!(d.output(), 1.0);
    }

    #[test]
    fn lag_reaches_63_percent_after_one_time_constant() {
        let fc = 100.0;
        let dt = 1e-5;
        let mut lag = FirstOrderLag::new(fc, 0.0);
        let n = (1.0 / (2.0 * std::f64::consts::PI * fc) / dt).round() as usize;
        for _ in 0..n {
            lag.step(1.0, dt);
        }
        assert!((lag.value() - (1.0 - (-1.0f64).exp())).abs() < 2e-3);
    }
}
