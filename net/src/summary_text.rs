//! The lines the server's and the client's text summaries share: a loop's
//! timing and an incoming state stream, in the same words on both sides.

use teleop_common::control::passivity::PassivityState;
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::report::RecordInfo;

/// `x * scale` with one decimal and its unit, or `-`.
pub fn opt(v: Option<f64>, scale: f64, unit: &str) -> String {
    v.map_or("-".to_string(), |x| format!("{:.1} {unit}", x * scale))
}

/// `  record: <path> (<rows> rows, <dropped> dropped)`, and on a second
/// line, loud, why the recording stopped if it did.
pub fn record_line(r: &RecordInfo) -> String {
    let line = format!(
        "  record: {} ({} rows, {} dropped)",
        r.path.display(),
        r.rows_written,
        r.rows_dropped
    );
    match &r.error {
        Some(e) => format!(
            "{line}\n  RECORD INCOMPLETE: {e}; {} rows after it not recorded",
            r.rows_unrecorded
        ),
        None => line,
    }
}

/// `  <name> loop: <rate> at <ticks> ticks; period p50 .. max; overruns`.
pub fn loop_line(name: &str, rate_hz: Option<f64>, t: &LoopTimingSummary) -> String {
    format!(
        "  {name} loop: {} at {} ticks; period p50 {} p99 {} p99.9 {} max {}; overruns {} (missed {})",
        opt(rate_hz, 1.0, "Hz"),
        t.ticks,
        opt(t.period_p50_s, 1e6, "us"),
        opt(t.period_p99_s, 1e6, "us"),
        opt(t.period_p999_s, 1e6, "us"),
        opt(t.period_max_s, 1e6, "us"),
        t.overruns,
        t.missed_ticks
    )
}

/// `  link <direction>: ...`: rate taken, round trip, the one-way delay
/// measured from the wall-clock stamps (or rtt/2 without them), losses.
pub fn link_line(direction: &str, rate_hz: Option<f64>, l: &LinkSummary) -> String {
    let one_way = match l.one_way_p50_s {
        Some(d) => format!("one-way p50 {}", opt(Some(d), 1e6, "us")),
        None => format!("one-way ~{} (rtt/2)", opt(l.one_way_estimate_s, 1e6, "us")),
    };
    format!(
        "  link {direction}: {} received; rtt p50 {} p99 {}; {one_way}; lost {}, late {}, rejected {}, foreign {}",
        opt(rate_hz, 1.0, "Hz"),
        opt(l.rtt_p50_s, 1e6, "us"),
        opt(l.rtt_p99_s, 1e6, "us"),
        l.lost,
        l.late,
        l.rejected,
        l.foreign
    )
}

/// `  passivity layer: port in/out, peer in/out, dissipated, deficit[, drift
/// now and peak]` (DESIGN §13), energies in master units [J].
pub fn passivity_line(p: &PassivityState) -> String {
    let f = &p.figures;
    let mut line = format!(
        "  passivity layer (tdpa): port in {:.3e} J out {:.3e} J; peer in {:.3e} J out {:.3e} J; \
         dissipated {:.3e} J, deficit {:.3e} J ({} samples acted, {} at the bound)",
        f.own.in_j,
        f.own.out_j,
        f.peer.in_j,
        f.peer.out_j,
        f.dissipated_j,
        f.deficit_j,
        f.active_samples,
        f.bounded_samples
    );
    if let (Some(d), Some(peak)) = (p.drift_m, p.drift_peak_m) {
        line.push_str(&format!(
            "; drift {:.3} um (peak {:.3} um)",
            d * 1e6,
            peak * 1e6
        ));
    }
    if let Some(po) = &p.playout {
        let c = &po.counts;
        line.push_str(&format!(
            "; playout {} s: {} played, {} late, {} overflowed, {} dropped by the tap",
            po.delay_s, c.played, c.late, c.overflow, po.tap_dropped
        ));
    }
    line
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_measured_one_way_delay_is_shown_when_there_is_one() {
        let mut l = LinkSummary {
            rtt_p50_s: Some(400e-6),
            one_way_estimate_s: Some(200e-6),
            lost: 3,
            ..LinkSummary::default()
        };
        let line = link_line("slave->master", Some(1000.0), &l);
        assert!(line.contains("one-way ~200.0 us (rtt/2)"), "{line}");
        assert!(line.contains("lost 3"), "{line}");
        l.one_way_p50_s = Some(150e-6);
        let line = link_line("slave->master", Some(1000.0), &l);
        assert!(line.contains("one-way p50 150.0 us"), "{line}");
        assert_eq!(opt(None, 1.0, "Hz"), "-");
    }
}
