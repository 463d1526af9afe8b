//! The server's compact status view: on a terminal, four lines redrawn in
//! place at the bottom of stderr (log lines scroll above them); otherwise
//! one plain `status:` line per refresh (logs, CI, pipes), or nothing.
//!
//! Shown: the state and why (hold cause), who holds the rig; the loop rate,
//! overruns and period p99; the link's round trip, rate and losses, and the
//! certified delay; the stage position, reference, force Fe and voltage;
//! with the passivity layer (DESIGN §13) a fifth line: the ports' energies,
//! what the admittance dissipated and the reference's drift.
//!
//! Log lines and the view share stderr: [`StatusView`] is also the
//! `tracing` writer, so a log line first erases the view, is written, and
//! the view is drawn again below it.

use crate::slave_loop::Snapshot;
use std::io::Write;
use std::sync::{Arc, Mutex};
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::ServerState;

/// How the view is shown.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ViewMode {
    /// `live` when stderr is a terminal, `lines` otherwise.
    Auto,
    /// A few lines redrawn in place (needs a terminal on stderr).
    Live,
    /// One plain `status:` line per refresh.
    Lines,
    /// No status view (logs and the summary only).
    Off,
}

impl ViewMode {
    /// `Auto` resolved for a stderr that is (or is not) a terminal.
    pub fn resolve(self, stderr_tty: bool) -> ViewMode {
        match self {
            ViewMode::Auto if stderr_tty => ViewMode::Live,
            ViewMode::Auto => ViewMode::Lines,
            ViewMode::Live if !stderr_tty => ViewMode::Lines,
            m => m,
        }
    }
}

/// What the view shows, gathered by the monitor.
#[derive(Debug, Clone, Copy)]
pub struct ViewInputs<'a> {
    pub rig: &'a str,
    pub snap: Option<&'a Snapshot>,
    pub timing: &'a LoopTimingSummary,
    pub link: &'a LinkSummary,
    pub holder: Option<&'a str>,
    pub certified_delay_s: Option<f64>,
}

fn opt(v: Option<f64>, scale: f64, decimals: usize, unit: &str) -> String {
    v.filter(|x| x.is_finite()).map_or("-".to_string(), |x| {
        format!("{:.*} {unit}", decimals, x * scale)
    })
}

/// The view's lines (pure: tested without a terminal).
pub fn format_view(i: &ViewInputs) -> Vec<String> {
    let state = match i.snap {
        None => "starting".to_string(),
        Some(s) => match (s.state, s.cause) {
            (ServerState::Idle, _) if s.ready => "idle (parked, ready)".into(),
            (ServerState::Idle, _) => "idle (parking)".into(),
            (ServerState::Engaged, _) => format!("ENGAGED with {}", i.holder.unwrap_or("?")),
            (ServerState::Hold, Some(c)) => format!("HOLD: {c}"),
            (ServerState::Hold, None) => "HOLD".into(),
        },
    };
    let t = i.timing;
    let rate = t.period_p50_s.filter(|p| *p > 0.0).map(|p| 1.0 / p);
    let l = i.link;
    let (t_s, xs, xr, fe, v) = match i.snap {
        Some(s) => (
            Some(s.t_s),
            Some(s.position_m),
            Some(s.reference_m),
            Some(s.force_n),
            Some(s.voltage_v),
        ),
        None => (None, None, None, None, None),
    };
    let mut lines = vec![
        format!(
            "teleop-server rig {} t {}: {state}",
            i.rig,
            opt(t_s, 1.0, 1, "s")
        ),
        format!(
            "  loop {} overruns {} period p99 {} max {}",
            opt(rate, 1e-3, 2, "kHz"),
            t.overruns,
            opt(t.period_p99_s, 1e6, 1, "us"),
            opt(t.period_max_s, 1e6, 1, "us"),
        ),
        format!(
            "  link rtt {} p99 {} rate {} lost {} rejected {} | certified T {}",
            opt(l.rtt_last_s, 1e6, 0, "us"),
            opt(l.rtt_p99_s, 1e6, 0, "us"),
            opt(l.rate_hz, 1.0, 0, "Hz"),
            l.lost,
            l.rejected,
            opt(i.certified_delay_s, 1e3, 3, "ms"),
        ),
        format!(
            "  stage xs {} xr {} Fe {} v {}",
            opt(xs, 1e6, 3, "um"),
            opt(xr, 1e6, 3, "um"),
            opt(fe, 1e3, 3, "mN"),
            opt(v, 1.0, 2, "V"),
        ),
    ];
    if let Some(p) = i.snap.and_then(|s| s.passivity) {
        let f = &p.figures;
        lines.push(format!(
            "  tdpa in {:.3e} out {:.3e} J | master in {:.3e} out {:.3e} J | dissipated {:.3e} J | drift {} (peak {})",
            f.own.in_j,
            f.own.out_j,
            f.peer.in_j,
            f.peer.out_j,
            f.dissipated_j,
            opt(p.drift_m, 1e6, 3, "um"),
            opt(p.drift_peak_m, 1e6, 3, "um"),
        ));
    }
    lines
}

/// The view's lines as one plain line.
pub fn plain_line(lines: &[String]) -> String {
    let parts: Vec<&str> = lines.iter().map(|l| l.trim()).collect();
    format!("status: {}", parts.join(" | "))
}

#[derive(Debug)]
struct Inner {
    mode: ViewMode,
    /// The live view's lines as last drawn (and how many are on screen).
    lines: Vec<String>,
    drawn: usize,
}

/// The view, and the `tracing` writer that keeps logs above it. Cloning
/// shares it.
#[derive(Debug, Clone)]
pub struct StatusView {
    inner: Arc<Mutex<Inner>>,
}

fn width() -> usize {
    crossterm::terminal::size().map_or(100, |(w, _)| w.max(20) as usize)
}

fn cut(s: &str, w: usize) -> &str {
    match s.char_indices().nth(w.saturating_sub(1)) {
        Some((i, _)) => &s[..i],
        None => s,
    }
}

impl Inner {
    fn erase(&mut self, out: &mut impl Write) {
        if self.drawn > 0 {
            // Up to the view's first line, column 0; clear to the end.
            let _ = write!(out, "\x1b[{}F\x1b[J", self.drawn);
            self.drawn = 0;
        }
    }

    fn draw(&mut self, out: &mut impl Write) {
        let w = width();
        for l in &self.lines {
            let _ = writeln!(out, "{}", cut(l, w));
        }
        self.drawn = self.lines.len();
        let _ = out.flush();
    }
}

impl StatusView {
    /// A view in `mode` (resolve `Auto` first; `Auto` here counts as `Lines`).
    pub fn new(mode: ViewMode) -> Self {
        let mode = if mode == ViewMode::Auto {
            ViewMode::Lines
        } else {
            mode
        };
        Self {
            inner: Arc::new(Mutex::new(Inner {
                mode,
                lines: Vec::new(),
                drawn: 0,
            })),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, Inner> {
        self.inner.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn mode(&self) -> ViewMode {
        self.lock().mode
    }

    /// Show `lines`: redrawn in place (live), one plain line, or nothing.
    pub fn show(&self, lines: Vec<String>) {
        let mut g = self.lock();
        let mut e = std::io::stderr().lock();
        match g.mode {
            ViewMode::Live => {
                g.erase(&mut e);
                g.lines = lines;
                g.draw(&mut e);
            }
            ViewMode::Lines | ViewMode::Auto => {
                let _ = writeln!(e, "{}", plain_line(&lines));
            }
            ViewMode::Off => {}
        }
    }

    /// Take the live view off the screen for good (before the summary).
    pub fn finish(&self) {
        let mut g = self.lock();
        if g.mode == ViewMode::Live {
            let mut e = std::io::stderr().lock();
            g.erase(&mut e);
            g.lines.clear();
            let _ = e.flush();
        }
    }

    fn write_log(&self, buf: &[u8]) -> std::io::Result<()> {
        let mut g = self.lock();
        let mut e = std::io::stderr().lock();
        if g.mode != ViewMode::Live || g.lines.is_empty() {
            return e.write_all(buf);
        }
        g.erase(&mut e);
        e.write_all(buf)?;
        g.draw(&mut e);
        Ok(())
    }
}

/// One log event's writer (see [`StatusView`]).
pub struct ViewWriter(StatusView);

impl Write for ViewWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.write_log(buf)?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for StatusView {
    type Writer = ViewWriter;
    fn make_writer(&'a self) -> Self::Writer {
        ViewWriter(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::slave_loop::SessionFigures;
    use teleop_common::protocol::HoldCause;

    fn snap(state: ServerState, cause: Option<HoldCause>) -> Snapshot {
        Snapshot {
            t_s: 12.34,
            state,
            cause,
            token: Some(5),
            stopping: false,
            ready: true,
            position_m: 28.4123e-6,
            reference_m: 28.4e-6,
            force_n: 0.45e-3,
            voltage_v: 61.25,
            session: SessionFigures::default(),
            sessions: 1,
            hold_events: 0,
            hold_alarms: 0,
            refused_samples: 0,
            expired_engagements: 0,
            stale_messages: 0,
            passivity: None,
        }
    }

    #[test]
    fn the_view_names_state_cause_timing_link_and_stage() {
        let s = snap(ServerState::Hold, Some(HoldCause::OperatorRequest));
        let timing = LoopTimingSummary {
            nominal_period_s: 1e-4,
            ticks: 1000,
            overruns: 3,
            period_p50_s: Some(1e-4),
            period_p99_s: Some(1.5e-4),
            period_max_s: Some(2e-3),
            ..Default::default()
        };
        let link = LinkSummary {
            lost: 2,
            rtt_last_s: Some(210e-6),
            rtt_p99_s: Some(380e-6),
            rate_hz: Some(1000.0),
            ..Default::default()
        };
        let lines = format_view(&ViewInputs {
            rig: "bench",
            snap: Some(&s),
            timing: &timing,
            link: &link,
            holder: Some("op-1"),
            certified_delay_s: Some(0.0102),
        });
        let all = lines.join("\n");
        for want in [
            "rig bench t 12.3 s: HOLD: held by the operator",
            "loop 10.00 kHz overruns 3 period p99 150.0 us max 2000.0 us",
            "link rtt 210 us p99 380 us rate 1000 Hz lost 2 rejected 0 | certified T 10.200 ms",
            "stage xs 28.412 um xr 28.400 um Fe 0.450 mN v 61.25 V",
        ] {
            assert!(all.contains(want), "missing {want:?} in\n{all}");
        }
        let one = plain_line(&lines);
        assert!(one.starts_with("status: teleop-server rig bench"), "{one}");
        assert!(!one.contains('\n'), "{one}");
        let e = format_view(&ViewInputs {
            rig: "r",
            snap: Some(&snap(ServerState::Engaged, None)),
            timing: &LoopTimingSummary::default(),
            link: &LinkSummary::default(),
            holder: Some("op-1"),
            certified_delay_s: None,
        });
        assert!(e[0].contains("ENGAGED with op-1"), "{e:?}");
        assert!(e[1].contains("loop - overruns 0"), "{e:?}");
        let none = format_view(&ViewInputs {
            rig: "r",
            snap: None,
            timing: &LoopTimingSummary::default(),
            link: &LinkSummary::default(),
            holder: None,
            certified_delay_s: None,
        });
        assert!(none[0].contains("starting") && none[3].contains("xs -"));
        assert_eq!(none.len(), 4, "no layer line with the layer off");
    }

    #[test]
    fn with_the_passivity_layer_a_fifth_line_shows_energies_and_drift() {
        let mut layer = teleop_common::control::passivity::PassivityState {
            drift_m: Some(-1.25e-6),
            drift_peak_m: Some(3.5e-6),
            ..Default::default()
        };
        layer.figures.own.in_j = 2.5e-3;
        layer.figures.peer.in_j = 4e-3;
        layer.figures.dissipated_j = 1.5e-4;
        let s = Snapshot {
            passivity: Some(layer),
            ..snap(ServerState::Engaged, None)
        };
        let lines = format_view(&ViewInputs {
            rig: "r",
            snap: Some(&s),
            timing: &LoopTimingSummary::default(),
            link: &LinkSummary::default(),
            holder: Some("op-1"),
            certified_delay_s: None,
        });
        assert_eq!(lines.len(), 5, "{lines:?}");
        for want in [
            "tdpa in 2.500e-3 out 0.000e0 J",
            "master in 4.000e-3",
            "dissipated 1.500e-4 J",
            "drift -1.250 um (peak 3.500 um)",
        ] {
            assert!(lines[4].contains(want), "missing {want:?} in {}", lines[4]);
        }
    }

    #[test]
    fn auto_resolves_by_terminal_and_lines_are_cut_to_width() {
        assert_eq!(ViewMode::Auto.resolve(true), ViewMode::Live);
        assert_eq!(ViewMode::Auto.resolve(false), ViewMode::Lines);
        assert_eq!(ViewMode::Live.resolve(false), ViewMode::Lines);
        assert_eq!(ViewMode::Off.resolve(true), ViewMode::Off);
        assert_eq!(cut("abcdef", 4), "abc");
        assert_eq!(cut("ab", 4), "ab");
        assert_eq!(cut("äöüß", 3), "äö");
    }
}
