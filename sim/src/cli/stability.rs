//! `teleop-sim stability`: Llewellyn's absolute stability of a config's
//! two-port at every round-trip delay up to one (DESIGN §5, eq. 5.15), ideal
//! and as built (§12), with what to change if it fails.

use super::{ConfigSource, DEFAULT_PRESET};
use serde::Serialize;
use std::io::Write;
use teleop_common::fmt::num;
use teleop_common::stability::as_built::{AsBuiltCheck, LEFT_OUT};
use teleop_common::stability::{check_stability, suggest, StabilityReport, Suggestion};

/// Exit status when the gains do not pass at T (the project's "refused").
pub const EXIT_NOT_STABLE: i32 = 3;

#[derive(clap::Args, Debug)]
#[command(after_long_help = "\
Exit status:
  0  absolutely stable at every round trip in [0, T], the ideal two-port and
     the loops as built (what a handshake certifies)
  2  bad input (unknown preset, bad --set, negative --delay, ...)
  3  NOT absolutely stable at some round trip in [0, T], ideal or as built
     (the report, and what to change, still print)")]
pub struct Args {
    #[command(flatten)]
    pub source: ConfigSource,
    /// Config override, KEY=VALUE (repeatable), as for `run` and `demo`
    /// (smcpe.gamma=300, master.bm=4e4); unknown keys are refused.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub set: Vec<String>,
    /// Round-trip delay T1 + T2 to check [s], as given. Default: the config's
    /// link.delay_bound_s.
    #[arg(long, value_name = "SECONDS", allow_negative_numbers = true)]
    pub delay: Option<f64>,
    /// Print one JSON document on stdout (the text goes to stderr).
    #[arg(long)]
    pub json: bool,
}

#[derive(Serialize)]
struct Output<'a> {
    #[serde(flatten)]
    report: &'a StabilityReport,
    /// The round trip the handshake would certify with this config and no
    /// measurement: delay_bound_s plus the exchange's sample-and-hold [s].
    handshake_delay_s: f64,
    suggestions: Vec<Suggestion>,
    /// The loops as built at the same delay (DESIGN §12).
    as_built: AsBuiltCheck,
    /// Largest round trip the loops as built tolerate [s].
    as_built_max_delay_s: Option<f64>,
    /// Both pass: what a handshake at this T accepts.
    certified: bool,
    /// What the as-built two-port leaves out (the termination lab runs it).
    as_built_left_out: &'static [&'static str],
}

pub fn run(a: Args) -> anyhow::Result<i32> {
    let cfg = a.source.load(DEFAULT_PRESET)?.with_overrides(&a.set)?;
    let delay_s = a.delay.unwrap_or(cfg.link.delay_bound_s);
    if !(delay_s.is_finite() && delay_s >= 0.0) {
        anyhow::bail!(
            "--delay {}: must be a finite number of seconds >= 0",
            num(delay_s)
        );
    }
    let tp = cfg.two_port();
    let report = check_stability(&tp, delay_s)?;
    let suggestions = suggest(&tp, delay_s)?;
    let (as_built, as_built_max_delay_s) = cfg.pair().as_built()?.check_and_max_delay(delay_s)?;
    let out = Output {
        report: &report,
        handshake_delay_s: cfg.certified_delay_s(None),
        suggestions,
        certified: report.absolutely_stable && as_built.passes,
        as_built,
        as_built_max_delay_s,
        as_built_left_out: &LEFT_OUT,
    };
    if a.json {
        print_text(&out, &cfg, &mut std::io::stderr())?;
        println!("{}", serde_json::to_string(&out)?);
    } else {
        print_text(&out, &cfg, &mut std::io::stdout())?;
    }
    Ok(exit_code(out.certified))
}

/// 0 when the gains pass at T (ideal and as built), else [`EXIT_NOT_STABLE`].
fn exit_code(certified: bool) -> i32 {
    if certified {
        0
    } else {
        EXIT_NOT_STABLE
    }
}

fn print_text(
    o: &Output,
    cfg: &teleop_common::config::Config,
    out: &mut dyn Write,
) -> std::io::Result<()> {
    let r = o.report;
    writeln!(out, "round-trip delay T = {} s", num(r.delay_s))?;
    writeln!(
        out,
        "absolutely stable at every round trip in [0, T]: {}",
        if r.absolutely_stable { "yes" } else { "NO" }
    )?;
    let at = match r.omega_at_min_rad_s {
        Some(0.0) => "in the limit omega -> 0".to_string(),
        Some(w) => format!(
            "at omega = {w:.6} rad/s ({:.4} Hz)",
            w / std::f64::consts::TAU
        ),
        None => "approached as omega -> infinity".to_string(),
    };
    let delay = if r.delay_at_min_s < r.delay_s {
        format!(", at a round trip of {:.6e} s", r.delay_at_min_s)
    } else {
        String::new()
    };
    writeln!(out, "eta_min = {:.6} {at}{delay}", r.eta_min)?;
    if let Some(c) = &r.failed_condition {
        writeln!(out, "failed condition: {c}")?;
    }
    match r.max_delay_s {
        Some(t) => writeln!(out, "largest round trip these gains tolerate: {t:.6e} s")?,
        None => writeln!(
            out,
            "largest round trip these gains tolerate: none (unstable even at T = 0)"
        )?,
    }
    if let Some(b) = r.low_frequency_delay_bound_s {
        writeln!(
            out,
            "low-frequency bound sqrt(4 bm bs / (Lm kp kf ks^2)) - filter lag: {b:.6} s"
        )?;
    }
    writeln!(
        out,
        "a handshake adds the exchange's sample-and-hold ({:.4} s): it would certify T = {:.6} s, {}",
        cfg.pair().exchange_hold_delay_s(),
        o.handshake_delay_s,
        match r.max_delay_s {
            Some(t) if t >= o.handshake_delay_s => "which these gains cover",
            _ => "which these gains do NOT cover",
        }
    )?;
    let b = &o.as_built;
    writeln!(
        out,
        "as built (filters, rates, holds; to {:.0} Hz): {}",
        b.checked_to_rad_s / std::f64::consts::TAU,
        match b.failed {
            None => "passes at every round trip in [0, T]".to_string(),
            Some(f) => format!("FAILS: {}", f.describe()),
        }
    )?;
    writeln!(
        out,
        "  eta_min {:.6} at {:.2} Hz; min Re h11 {:.4e} N s/m at {:.2} Hz; min Re h22 {:.4e} m/(N s) at {:.2} Hz",
        b.eta_min,
        b.omega_at_eta_min_rad_s / std::f64::consts::TAU,
        b.re_h11_min_ns_per_m,
        b.omega_at_re_h11_min_rad_s / std::f64::consts::TAU,
        b.re_h22_min_m_per_ns,
        b.omega_at_re_h22_min_rad_s / std::f64::consts::TAU,
    )?;
    writeln!(
        out,
        "  master load-cell loop pole {:.4}; slave closed-loop poles outside the unit circle: {}",
        b.master_force_loop_pole, b.slave_unstable_poles
    )?;
    writeln!(
        out,
        "  largest round trip as built: {}",
        o.as_built_max_delay_s
            .map_or("none (unstable even at T = 0)".to_string(), |t| format!(
                "{t:.6e} s"
            ))
    )?;
    writeln!(
        out,
        "  left out of the model (the termination lab runs them):"
    )?;
    for l in o.as_built_left_out {
        writeln!(out, "    - {l}")?;
    }
    if !o.suggestions.is_empty() {
        writeln!(
            out,
            "each alone, the rest fixed, for every round trip up to T = {} s (the ideal two-port: \
             check the loops as built again after a change):",
            num(r.delay_s)
        )?;
        for s in &o.suggestions {
            let req = s
                .required
                .map_or("no value in the searched range passes".to_string(), |v| {
                    format!("{v:.6e}")
                });
            writeln!(
                out,
                "  {:<28} now {:.6e} -> {req}  ({})",
                s.parameter, s.current, s.note
            )?;
            for also in &s.requires_also {
                writeln!(out, "  {:<28} with {} = {}", "", also.key, num(also.value))?;
            }
        }
    }
    writeln!(
        out,
        "exit {}: {}",
        exit_code(o.certified),
        if o.certified {
            "absolutely stable at every round trip in [0, T], ideal and as built"
        } else {
            "NOT absolutely stable at every round trip in [0, T] (ideal or as built): a handshake would refuse"
        }
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_a_pass_exits_0() {
        assert_eq!(exit_code(true), 0);
        assert_eq!(exit_code(false), EXIT_NOT_STABLE);
    }
}
