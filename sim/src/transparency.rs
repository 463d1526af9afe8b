//! What the link did to the operator's task, from the two records of a live
//! session (server.csv and client.csv): position tracking, force tracking
//! and the operator's feel, on the wall-clock time (`unix_s`) the two sides
//! share (exactly on one host; to the clock synchronisation across hosts).
//!
//! - Position: the master's command in stage units, `kp (theta + offset)`
//!   at the master at time t, against the stage position xs at the slave at
//!   the same t. This includes the delay T1 (what a transparent system would
//!   not show), unlike the slave's own tracking of its delayed reference.
//! - Force reflection: what the handle renders, `kf Ff(Fe received)` at the
//!   master at time t, against `kf Fe(t)` at the slave: delay T2 plus the
//!   filter lag (`force_reflection_*`, the same definition as `teleop-sim
//!   run`'s). Force tracking: the handle load cell Fh against the rendered
//!   force at the same sample (`force_tracking_*`, as `run`'s): what the
//!   master's impedance adds. Both only after contact.
//! - Feel, only when the membrane broke: how late the puncture reaches the
//!   hand (the felt puncture lag:
//!   from the cell force falling through half its peak at the slave to the
//!   rendered force falling through half its peak at the handle; an edge,
//!   unlike the peak's instant, is not moved by sensor noise on a plateau),
//!   how much of the peak force arrives (felt/true peak), and how far the
//!   needle goes on after the puncture before the operator's retraction
//!   (the delay lets the operator push on: the risk to the cell).
//!
//! A figure whose event did not happen (contact, puncture) is `None`, never
//! a number computed from noise or from the end of the record.

use crate::record::{Row, STATE_ENGAGED};
use teleop_common::site::figures::ErrorStats;

/// A live session has no true cell force: the needle touched the cell when
/// its load cell read at least this much while engaged [N]. Twenty times
/// the simulated load cell's 10 uN of noise (whose largest sample over a
/// 15 s session at 10 kHz is about 5 sigma), a fifteenth of the membrane's
/// 3 mN.
pub const CONTACT_FORCE_N: f64 = 0.2e-3;

/// Whether the session's events happened (what the server knows).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct Events {
    /// The membrane broke (the server's `puncture_time_s` is set).
    pub punctured: bool,
}

/// Metrics of one session; `None` where the records do not allow them.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct SessionMetrics {
    /// Engaged time covered by both records [s].
    pub engaged_s: f64,
    /// RMS of kp (theta + offset) at the master - xs at the slave [m].
    pub position_error_rms_m: Option<f64>,
    /// Largest |kp (theta + offset) - xs| [m].
    pub position_error_max_m: Option<f64>,
    /// RMS of kf Ff(Fe received) at the master - kf Fe at the slave, at
    /// the same wall time [N]; None without contact.
    pub force_reflection_rms_n: Option<f64>,
    /// RMS of Fh (handle load cell) - kf Ff(Fe received), the same sample
    /// of the master [N]; None without contact.
    pub force_tracking_rms_n: Option<f64>,
    /// kf times the peak measured cell force [N]: the scale of
    /// `force_reflection_rms_pct`; None without contact.
    pub force_peak_scaled_n: Option<f64>,
    /// Peak |kf Ff(Fe received)| at the master [N]: the scale of
    /// `force_tracking_rms_pct`; None without contact.
    pub force_peak_rendered_n: Option<f64>,
    /// Peak force rendered at the handle / (kf peak Fe) [-]; None without
    /// a puncture.
    pub felt_peak_ratio: Option<f64>,
    /// Wall time the rendered force falls through half its peak after it -
    /// the same for the cell force at the slave [s]; None without a
    /// puncture.
    pub felt_puncture_lag_s: Option<f64>,
    /// Largest xs after the force peak (the puncture) - xs at the peak [m];
    /// None without a puncture.
    pub overshoot_after_puncture_m: Option<f64>,
    /// Largest operator force on the handle [N].
    pub operator_force_peak_n: Option<f64>,
}

impl SessionMetrics {
    /// `force_reflection_rms_n` in percent of `force_peak_scaled_n`.
    pub fn force_reflection_rms_pct(&self) -> Option<f64> {
        pct_of_peak(self.force_reflection_rms_n?, self.force_peak_scaled_n?)
    }
    /// `force_tracking_rms_n` in percent of `force_peak_rendered_n`.
    pub fn force_tracking_rms_pct(&self) -> Option<f64> {
        pct_of_peak(self.force_tracking_rms_n?, self.force_peak_rendered_n?)
    }
}

/// `rms` in % of `peak`, or None when there was no force to speak of: the
/// one formula of the force figures, offline and live.
pub fn pct_of_peak(rms: f64, peak: f64) -> Option<f64> {
    (peak > 0.0 && rms.is_finite()).then(|| 100.0 * rms / peak)
}

/// Why the metrics cannot be computed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MetricsError {
    #[error("the {0} record has no wall-clock column (unix_s): it is not from a live session")]
    NoWallClock(&'static str),
    #[error("the server record has no engaged sample")]
    NeverEngaged,
    #[error("kp = {0} m/rad: the position scale must be finite and > 0")]
    BadScale(f64),
}

/// Samples of one record on wall time, sorted (the loops write in order;
/// sorting guards against a stepped clock).
fn on_wall_time(rows: &[Row], f: impl Fn(&Row) -> Option<f64>) -> Vec<(f64, f64)> {
    let mut v: Vec<(f64, f64)> = rows
        .iter()
        .filter_map(|r| Some((r.unix_s?, f(r)?)))
        .filter(|(t, y)| t.is_finite() && y.is_finite())
        .collect();
    v.sort_by(|a, b| a.0.total_cmp(&b.0));
    v
}

/// Linear interpolation in `v` (sorted by time) at `t`; `None` outside.
fn interp(v: &[(f64, f64)], t: f64) -> Option<f64> {
    let i = v.partition_point(|(ti, _)| *ti < t);
    if i == 0 {
        return (v.first()?.0 == t).then(|| v[0].1);
    }
    let (t1, y1) = *v.get(i)?;
    let (t0, y0) = v[i - 1];
    if t1 == t0 {
        return Some(y1);
    }
    Some(y0 + (y1 - y0) * (t - t0) / (t1 - t0))
}

fn median(mut v: Vec<f64>) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(v[v.len() / 2])
}

fn peak(v: &[(f64, f64)]) -> Option<(f64, f64)> {
    v.iter().copied().max_by(|a, b| a.1.total_cmp(&b.1))
}

/// The first time after the peak at `t_peak` that `v` falls through half of
/// `peak` (linearly interpolated between samples).
fn half_drop(v: &[(f64, f64)], t_peak: f64, peak: f64) -> Option<f64> {
    let half = 0.5 * peak;
    let start = v.partition_point(|(t, _)| *t < t_peak);
    v[start..].windows(2).find_map(|w| {
        let ((t0, y0), (t1, y1)) = (w[0], w[1]);
        (y0 >= half && y1 < half).then(|| t0 + (t1 - t0) * (y0 - half) / (y0 - y1))
    })
}

/// The metrics of a session from its server and client records.
/// `kp_m_per_rad` and `kf` are the config's `scaling.position` and
/// `scaling.force`; `events` what the server says happened.
pub fn session_metrics(
    server: &[Row],
    client: &[Row],
    kp_m_per_rad: f64,
    kf: f64,
    events: Events,
) -> Result<SessionMetrics, MetricsError> {
    if !(kp_m_per_rad.is_finite() && kp_m_per_rad > 0.0) {
        return Err(MetricsError::BadScale(kp_m_per_rad));
    }
    if !server.iter().any(|r| r.unix_s.is_some()) {
        return Err(MetricsError::NoWallClock("server"));
    }
    if !client.iter().any(|r| r.unix_s.is_some()) {
        return Err(MetricsError::NoWallClock("client"));
    }
    let engaged = |r: &Row| r.state == Some(STATE_ENGAGED);
    let srv: Vec<Row> = server.iter().copied().filter(engaged).collect();
    if srv.is_empty() {
        return Err(MetricsError::NeverEngaged);
    }
    // The engagement offset (DESIGN §4 reference, slave site): xr / kp -
    // theta received, constant in a session; the median ignores the filter
    // lag during motion.
    let offset_rad = median(
        srv.iter()
            .filter_map(|r| Some(r.slave_reference_m? / kp_m_per_rad - r.master_angle_rad?))
            .collect(),
    )
    .unwrap_or(0.0);
    let xs = on_wall_time(&srv, |r| r.slave_position_m);
    let fe = on_wall_time(&srv, |r| r.fe_n);
    let (t_first, t_last) = match (xs.first(), xs.last()) {
        (Some(a), Some(b)) => (a.0, b.0),
        _ => return Err(MetricsError::NeverEngaged),
    };
    let cli: Vec<&Row> = client
        .iter()
        .filter(|r| r.unix_s.is_some_and(|t| (t_first..=t_last).contains(&t)))
        .collect();

    let mut m = SessionMetrics::default();
    let mut position = ErrorStats::default();
    let mut reflection = ErrorStats::default();
    let mut tracking = ErrorStats::default();
    let mut peak_rendered = 0.0f64;
    let (mut t_min, mut t_max) = (f64::INFINITY, f64::NEG_INFINITY);
    for r in &cli {
        let t = r.unix_s.unwrap_or(f64::NAN);
        if let (Some(theta), Some(x)) = (r.master_angle_rad, interp(&xs, t)) {
            let e = kp_m_per_rad * (theta + offset_rad) - x;
            if e.is_finite() {
                position.push(e);
                t_min = t_min.min(t);
                t_max = t_max.max(t);
            }
        }
        if let (Some(rendered), Some(f)) = (r.kf_fe_received_n, interp(&fe, t)) {
            reflection.push(rendered - kf * f);
        }
        if let (Some(rendered), Some(fh)) = (r.kf_fe_received_n, r.fh_n) {
            tracking.push(fh - rendered);
            if rendered.is_finite() {
                peak_rendered = peak_rendered.max(rendered.abs());
            }
        }
    }
    if position.count() > 0 {
        m.engaged_s = t_max - t_min;
    }
    m.position_error_rms_m = position.rms_opt();
    m.position_error_max_m = position.max_abs_opt();
    let rendered: Vec<(f64, f64)> = cli
        .iter()
        .filter_map(|r| Some((r.unix_s?, r.kf_fe_received_n?)))
        .collect();
    let contact = peak(&fe).is_some_and(|(_, f)| f >= CONTACT_FORCE_N);
    if !contact {
        m.operator_force_peak_n = operator_force_peak(&cli);
        return Ok(m);
    }
    m.force_reflection_rms_n = reflection.rms_opt();
    m.force_tracking_rms_n = tracking.rms_opt();
    m.force_peak_rendered_n = (tracking.count() > 0).then_some(peak_rendered);
    if let (Some((t_fe, fe_peak)), Some((t_felt, felt_peak))) = (peak(&fe), peak(&rendered)) {
        m.force_peak_scaled_n = Some(kf * fe_peak);
        // The feel is the puncture's: without one, the peak is wherever the
        // record ended, and what follows it is not a puncture's.
        if events.punctured && fe_peak > 0.0 && kf > 0.0 {
            m.felt_peak_ratio = Some(felt_peak / (kf * fe_peak));
            if let (Some(a), Some(b)) = (
                half_drop(&fe, t_fe, fe_peak),
                half_drop(&rendered, t_felt, felt_peak),
            ) {
                m.felt_puncture_lag_s = Some(b - a);
            }
            if let Some(x_at) = interp(&xs, t_fe) {
                let after = xs
                    .iter()
                    .filter(|(t, _)| *t >= t_fe)
                    .map(|(_, x)| *x)
                    .fold(f64::NEG_INFINITY, f64::max);
                m.overshoot_after_puncture_m = after.is_finite().then(|| (after - x_at).max(0.0));
            }
        }
    }
    m.operator_force_peak_n = operator_force_peak(&cli);
    Ok(m)
}

/// Largest operator force on the handle over the client samples [N].
fn operator_force_peak(cli: &[&Row]) -> Option<f64> {
    cli.iter()
        .filter_map(|r| r.fh_n)
        .filter(|f| f.is_finite())
        .fold(None, |a: Option<f64>, f| Some(a.map_or(f, |a| a.max(f))))
}

#[cfg(test)]
mod tests {
    use super::*;

    const KP: f64 = 40e-6;
    const KF: f64 = 100.0;
    const PUNCTURED: Events = Events { punctured: true };

    /// A session where the slave follows the master exactly, `t1` late, and
    /// the master feels the slave's force exactly, `t2` late; a force bump
    /// peaking at 3 s, then a puncture: the force drops to 0 at 3.1 s.
    fn session(t1: f64, t2: f64, offset_rad: f64) -> (Vec<Row>, Vec<Row>) {
        let theta = |t: f64| 0.5 * (1.0 + (2.0 * t).sin());
        let fe = |t: f64| {
            if t < 3.1 {
                3e-3 * (-((t - 3.0) / 0.2).powi(2)).exp()
            } else {
                0.0
            }
        };
        let unix0 = 1.8e9;
        let dt = 1e-3;
        let mut srv = Vec::new();
        let mut cli = Vec::new();
        for k in 0..6000 {
            let t = k as f64 * dt;
            srv.push(Row {
                t_s: t,
                unix_s: Some(unix0 + t),
                master_angle_rad: Some(theta(t - t1)),
                slave_reference_m: Some(KP * (theta(t - t1) + offset_rad)),
                slave_position_m: Some(KP * (theta(t - t1) + offset_rad)),
                fe_n: Some(fe(t)),
                state: Some(STATE_ENGAGED),
                ..Row::default()
            });
            cli.push(Row {
                t_s: t,
                unix_s: Some(unix0 + t),
                master_angle_rad: Some(theta(t)),
                kf_fe_received_n: Some(KF * fe(t - t2)),
                rendered_force_n: Some(KF * fe(t - t2)),
                fh_n: Some(0.2),
                state: Some(STATE_ENGAGED),
                ..Row::default()
            });
        }
        (srv, cli)
    }

    #[test]
    fn no_delay_gives_no_error_and_no_lag() {
        let (s, c) = session(0.0, 0.0, 0.3);
        let m = session_metrics(&s, &c, KP, KF, PUNCTURED).unwrap();
        assert!(m.position_error_rms_m.unwrap() < 1e-15, "{m:?}");
        assert!(m.force_reflection_rms_n.unwrap() < 1e-12, "{m:?}");
        // Fh is the operator's steady 0.2 N against a rendered 0.3 N peak.
        assert!(m.force_tracking_rms_pct().unwrap() > 10.0, "{m:?}");
        assert!(m.felt_puncture_lag_s.unwrap().abs() < 1e-9, "{m:?}");
        assert!((m.felt_peak_ratio.unwrap() - 1.0).abs() < 1e-9);
        assert!((m.force_peak_scaled_n.unwrap() - KF * 3e-3).abs() < 1e-9);
        assert_eq!(m.operator_force_peak_n, Some(0.2));
    }

    #[test]
    fn delays_show_as_position_error_and_felt_lag() {
        let (s, c) = session(0.1, 0.05, -0.2);
        let m = session_metrics(&s, &c, KP, KF, PUNCTURED).unwrap();
        // theta(t) - theta(t - T1) for theta = 0.5 (1 + sin 2t): amplitude
        // 0.5 * 2 sin(T1) = sin(0.1); RMS of a sine: /sqrt 2.
        let expected = KP * (0.1f64).sin() / 2f64.sqrt();
        let got = m.position_error_rms_m.unwrap();
        assert!(
            (got - expected).abs() < 0.02 * expected,
            "{got} vs {expected}"
        );
        assert!(
            (m.felt_puncture_lag_s.unwrap() - 0.05).abs() < 1.5e-3,
            "{m:?}"
        );
        assert!(m.force_reflection_rms_pct().unwrap() > 5.0, "{m:?}");
        // More delay, more error.
        let (s2, c2) = session(0.2, 0.05, -0.2);
        let m2 = session_metrics(&s2, &c2, KP, KF, PUNCTURED).unwrap();
        assert!(m2.position_error_rms_m.unwrap() > 1.8 * got);
    }

    #[test]
    fn records_without_wall_time_or_engagement_are_named() {
        let (mut s, c) = session(0.0, 0.0, 0.0);
        let offline: Vec<Row> = s.iter().map(|r| Row { unix_s: None, ..*r }).collect();
        assert_eq!(
            session_metrics(&offline, &c, KP, KF, PUNCTURED),
            Err(MetricsError::NoWallClock("server"))
        );
        s.iter_mut()
            .for_each(|r| r.state = Some(crate::record::STATE_HOLD));
        assert_eq!(
            session_metrics(&s, &c, KP, KF, PUNCTURED),
            Err(MetricsError::NeverEngaged)
        );
        assert!(matches!(
            session_metrics(&s, &c, f64::NAN, KF, PUNCTURED),
            Err(MetricsError::BadScale(_))
        ));
    }

    #[test]
    fn without_a_puncture_the_feel_is_none_and_without_contact_the_force_too() {
        // The same records, the server saying the membrane did not break:
        // the peak is not a puncture's.
        let (s, c) = session(0.1, 0.05, 0.0);
        let m = session_metrics(&s, &c, KP, KF, Events { punctured: false }).unwrap();
        assert_eq!(m.felt_peak_ratio, None, "{m:?}");
        assert_eq!(m.felt_puncture_lag_s, None, "{m:?}");
        assert_eq!(m.overshoot_after_puncture_m, None, "{m:?}");
        assert!(m.force_reflection_rms_pct().is_some(), "contact: {m:?}");
        assert!(m.position_error_rms_m.is_some());
        // A session that ends before the needle reaches the cell: the load
        // cell reads only its noise, below the contact threshold.
        let quiet: Vec<Row> = s
            .iter()
            .map(|r| Row {
                fe_n: Some(0.5 * CONTACT_FORCE_N * (r.t_s * 7.0).sin()),
                ..*r
            })
            .collect();
        let m = session_metrics(&quiet, &c, KP, KF, Events { punctured: false }).unwrap();
        assert_eq!(m.force_reflection_rms_n, None, "{m:?}");
        assert_eq!(m.force_tracking_rms_n, None, "{m:?}");
        assert_eq!(m.force_peak_scaled_n, None, "{m:?}");
        assert_eq!(m.force_reflection_rms_pct(), None);
        assert_eq!(m.felt_peak_ratio, None);
        assert!(
            m.position_error_rms_m.is_some(),
            "engaged: position applies"
        );
        assert_eq!(m.operator_force_peak_n, Some(0.2));
    }
}
