//! The periodic status line: one line rewritten in place on a terminal,
//! plain log lines otherwise (tests, CI, pipes). On stdout, or on stderr
//! when stdout carries the JSON summary.
//!
//! Format (the demo relays lines that start with `[`):
//! `[  3.20 s] ENGAGED theta 0.831 rad Fh 0.123 N rendered 0.045 N | xs 28.41 um Fe 0.45 mN | rtt 123 us | loop 10.00 kHz ovr 0 | rx 1000 Hz`

use crate::master_loop::ClientSnapshot;
use std::io::{IsTerminal, Write};
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::ServerState;

pub struct StatusLine {
    to_stderr: bool,
    tty: bool,
    shown: bool,
}

impl StatusLine {
    pub fn new(to_stderr: bool) -> Self {
        let tty = if to_stderr {
            std::io::stderr().is_terminal()
        } else {
            std::io::stdout().is_terminal()
        };
        Self {
            to_stderr,
            tty,
            shown: false,
        }
    }

    pub fn show(&mut self, s: &ClientSnapshot, t: &LoopTimingSummary, l: &LinkSummary) {
        let text = format_line(s, t, l);
        let out = if self.tty {
            format!("\r{text}\x1b[K")
        } else {
            format!("{text}\n")
        };
        if self.to_stderr {
            let mut e = std::io::stderr().lock();
            let _ = e.write_all(out.as_bytes());
            let _ = e.flush();
        } else {
            let mut o = std::io::stdout().lock();
            let _ = o.write_all(out.as_bytes());
            let _ = o.flush();
        }
        self.shown = true;
    }

    /// End the rewritten line so that what follows starts on its own.
    pub fn finish(&mut self) {
        if self.tty && self.shown {
            if self.to_stderr {
                eprintln!();
            } else {
                println!();
            }
        }
        self.shown = false;
    }
}

/// One status line.
pub fn format_line(s: &ClientSnapshot, t: &LoopTimingSummary, l: &LinkSummary) -> String {
    let state = match (s.server_state, s.hold_cause) {
        _ if s.link_lost.is_some() => "LINK LOST".to_string(),
        (Some(ServerState::Engaged), _) => "ENGAGED".to_string(),
        (Some(ServerState::Hold), Some(c)) => format!("HOLD ({c})"),
        (Some(ServerState::Hold), None) => "HOLD".to_string(),
        (Some(ServerState::Idle), _) => "idle".to_string(),
        (None, _) => "waiting for the server".to_string(),
    };
    let slave = match (s.slave_position_m, s.slave_force_n) {
        (Some(x), Some(f)) => format!("xs {:.2} um Fe {:.2} mN", x * 1e6, f * 1e3),
        _ => "xs - Fe -".to_string(),
    };
    let rate = t
        .period_p50_s
        .filter(|p| *p > 0.0)
        .map_or("-".to_string(), |p| format!("{:.2} kHz", 1e-3 / p));
    format!(
        "[{:7.2} s] {state} theta {:.3} rad Fh {:.3} N rendered {:.3} N | {slave} | rtt {} | loop {rate} ovr {} | rx {}",
        s.t_s,
        s.theta_rad,
        s.operator_force_n,
        s.rendered_force_n,
        l.rtt_last_s
            .map_or("-".to_string(), |r| format!("{:.0} us", r * 1e6)),
        t.overruns,
        l.rate_hz.map_or("-".to_string(), |r| format!("{r:.0} Hz")),
    )
}
