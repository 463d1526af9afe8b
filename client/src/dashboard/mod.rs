//! The operator's live terminal dashboard (ratatui on crossterm).
//!
//! It runs on its own thread, which owns the terminal: it drains the
//! [`UiUpdate`]s the async side sends (a frame every 50 ms, the session's
//! certificate, handshake progress), reads the keys, and redraws. Keys that
//! concern the session become [`UiCommand`]s for the async side (which talks
//! to the server); the keyboard target of `--keyboard` is set directly (one
//! atomic the master loop reads). Neither side ever waits for the other and
//! the master loop never sees the dashboard at all.
//!
//! - [`view`]: pure rendering from a [`view::ViewState`] (tested on a
//!   `TestBackend`);
//! - [`keys`]: the key table and the help line;
//! - [`history`]: the plots' sliding window.
//!
//! The terminal is restored (raw mode off, main screen back, cursor shown)
//! when the dashboard ends, on error, on drop, and on a panic (a hook).
//! While it runs, log lines go to the events panel ([`crate::logs`]).

pub mod history;
pub mod keys;
pub mod view;

use crate::hand::KeyboardTarget;
use crate::logs::LogRouter;
use anyhow::{anyhow, Context};
use crossterm::event::{self, Event};
use crossterm::terminal::{
    disable_raw_mode, enable_raw_mode, EnterAlternateScreen, LeaveAlternateScreen,
};
use keys::Action;
use ratatui::backend::CrosstermBackend;
use ratatui::Terminal;
use std::io::Stdout;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::mpsc;
use std::sync::Once;
use std::time::{Duration, Instant};
use tokio::sync::mpsc::{unbounded_channel, UnboundedReceiver, UnboundedSender};
use tracing::{info, warn};
use view::{DashInfo, LiveFrame, SessionInfo, ViewState};

/// Redraw period of the dashboard.
pub const FRAME_PERIOD: Duration = Duration::from_millis(50);
/// Lines of the events panel kept from the log.
const EVENT_LINES: usize = 20;

/// Async side -> dashboard.
#[derive(Debug, Clone)]
pub enum UiUpdate {
    Frame(Box<LiveFrame>),
    /// A session was accepted (the first, or a new handshake's).
    Session(Box<SessionInfo>),
    /// The certificate's tolerated delay, computed after the Accept, for
    /// the session with this token.
    MaxDelay {
        token: u64,
        max_delay_s: Option<f64>,
    },
    /// A handshake started (true) or ended (false).
    Handshaking(bool),
    /// The last handshake failed or was refused, in words.
    Refused(String),
}

/// Dashboard -> async side: what the operator asked for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum UiCommand {
    /// Run a fresh handshake (new session).
    Engage,
    /// Ask the server to hold (cause: operator request).
    Hold,
    /// End the session.
    Quit,
}

/// Whether this process's terminal is in dashboard mode (for the panic hook).
static ACTIVE: AtomicBool = AtomicBool::new(false);
static HOOK: Once = Once::new();

/// Raw mode off, main screen back, cursor shown; harmless if already done.
pub fn restore_terminal() {
    if ACTIVE.swap(false, Ordering::SeqCst) {
        let _ = disable_raw_mode();
        let _ = crossterm::execute!(
            std::io::stdout(),
            LeaveAlternateScreen,
            crossterm::cursor::Show
        );
    }
}

fn install_panic_hook() {
    HOOK.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            restore_terminal();
            previous(info);
        }));
    });
}

/// The running dashboard (see the module docs).
pub struct Dashboard {
    updates: Option<mpsc::Sender<UiUpdate>>,
    thread: Option<std::thread::JoinHandle<anyhow::Result<()>>>,
    logs: LogRouter,
}

impl Dashboard {
    /// Take the terminal and start the dashboard thread. Returns the
    /// dashboard and the receiver of the operator's commands.
    pub fn start(
        info: DashInfo,
        keyboard: Option<KeyboardTarget>,
        logs: LogRouter,
    ) -> anyhow::Result<(Dashboard, UnboundedReceiver<UiCommand>)> {
        install_panic_hook();
        enable_raw_mode().context("cannot put the terminal in raw mode")?;
        ACTIVE.store(true, Ordering::SeqCst);
        let setup = crossterm::execute!(
            std::io::stdout(),
            EnterAlternateScreen,
            crossterm::cursor::Hide
        )
        .context("cannot switch to the alternate screen")
        .and_then(|_| {
            Terminal::new(CrosstermBackend::new(std::io::stdout()))
                .context("cannot start the terminal backend")
        });
        let terminal = match setup {
            Ok(t) => t,
            Err(e) => {
                restore_terminal();
                return Err(e);
            }
        };
        logs.capture();
        let (tx, rx) = mpsc::channel();
        let (cmd_tx, cmd_rx) = unbounded_channel();
        let l = logs.clone();
        let thread = std::thread::Builder::new()
            .name("dashboard".into())
            .spawn(move || ui_thread(terminal, info, keyboard, l, rx, cmd_tx))
            .map_err(|e| {
                restore_terminal();
                logs.release();
                anyhow!("cannot start the dashboard thread: {e}")
            })?;
        Ok((
            Dashboard {
                updates: Some(tx),
                thread: Some(thread),
                logs,
            },
            cmd_rx,
        ))
    }

    /// Hand the dashboard an update; never blocks (a gone dashboard drops it).
    pub fn send(&self, u: UiUpdate) {
        if let Some(tx) = &self.updates {
            let _ = tx.send(u);
        }
    }

    /// Stop the dashboard, give the terminal back, and write the log lines
    /// it showed to stderr. Returns the dashboard thread's error, if any.
    pub fn finish(mut self) -> anyhow::Result<()> {
        self.shutdown()
    }

    fn shutdown(&mut self) -> anyhow::Result<()> {
        self.updates = None;
        let r = match self.thread.take() {
            Some(t) => t
                .join()
                .map_err(|_| anyhow!("the dashboard thread panicked"))
                .and_then(|r| r),
            None => Ok(()),
        };
        restore_terminal();
        let (lines, dropped) = self.logs.release();
        if dropped > 0 {
            eprintln!("({dropped} older log lines of the dashboard were dropped)");
        }
        for l in lines {
            eprintln!("{l}");
        }
        r
    }
}

impl Drop for Dashboard {
    fn drop(&mut self) {
        if self.thread.is_some() {
            let _ = self.shutdown();
        }
    }
}

type Term = Terminal<CrosstermBackend<Stdout>>;

fn ui_thread(
    mut terminal: Term,
    info: DashInfo,
    keyboard: Option<KeyboardTarget>,
    logs: LogRouter,
    updates: mpsc::Receiver<UiUpdate>,
    commands: UnboundedSender<UiCommand>,
) -> anyhow::Result<()> {
    let mut state = ViewState::new(info);
    let mut last_draw: Option<Instant> = None;
    loop {
        loop {
            match updates.try_recv() {
                Ok(u) => apply(&mut state, u),
                Err(mpsc::TryRecvError::Empty) => break,
                // The async side is done: leave.
                Err(mpsc::TryRecvError::Disconnected) => return Ok(()),
            }
        }
        if event::poll(Duration::from_millis(20)).context("reading the terminal")? {
            match event::read().context("reading the terminal")? {
                Event::Key(k) => on_key(&mut state, &k, keyboard.as_ref(), &commands),
                Event::Resize(..) => last_draw = None,
                _ => {}
            }
        }
        if last_draw.is_none_or(|t| t.elapsed() >= FRAME_PERIOD) {
            state.events = logs
                .tail(EVENT_LINES)
                .iter()
                .map(|l| short_log(l))
                .collect();
            state.keyboard_target_rad = keyboard.as_ref().map(KeyboardTarget::get);
            terminal
                .draw(|f| view::render(f, &state))
                .context("drawing the dashboard")?;
            last_draw = Some(Instant::now());
        }
    }
}

fn apply(state: &mut ViewState, u: UiUpdate) {
    match u {
        UiUpdate::Frame(f) => state.push(*f),
        UiUpdate::Session(s) => {
            state.session = Some(*s);
            state.last_refusal = None;
        }
        UiUpdate::MaxDelay { token, max_delay_s } => {
            if let Some(s) = &mut state.session {
                if s.accept.session_token == token {
                    s.max_delay_s = max_delay_s;
                }
            }
        }
        UiUpdate::Handshaking(b) => state.handshaking = b,
        UiUpdate::Refused(r) => state.last_refusal = Some(r),
    }
}

fn on_key(
    state: &mut ViewState,
    key: &event::KeyEvent,
    keyboard: Option<&KeyboardTarget>,
    commands: &UnboundedSender<UiCommand>,
) {
    let send = |c: UiCommand| {
        if commands.send(c).is_err() {
            warn!("the session is already over");
        }
    };
    match keys::action_for(key) {
        Ok(None) => {}
        Ok(Some(Action::Quit)) => {
            state.quitting = true;
            send(UiCommand::Quit);
        }
        Ok(Some(Action::Hold)) => send(UiCommand::Hold),
        Ok(Some(Action::Engage)) => send(UiCommand::Engage),
        Ok(Some(a @ (Action::MoveTarget(_) | Action::ResetTarget))) => match keyboard {
            Some(k) => {
                let t = match a {
                    Action::MoveTarget(d) => k.nudge(d),
                    _ => k.reset(),
                };
                info!("keyboard target {t:.2} rad");
            }
            None => warn!(
                "the hand follows its simulated task: start with --keyboard to move it with keys"
            ),
        },
        Err(msg) => warn!("{msg}"),
    }
}

/// A log line of the default `tracing` format shortened for the events
/// panel: `HH:MM:SS LEVEL message` (the target and the date dropped).
pub fn short_log(line: &str) -> String {
    let Some((ts, after)) = line.split_once(char::is_whitespace) else {
        return line.to_string();
    };
    let Some(time) = ts
        .get(11..19)
        .filter(|_| ts.as_bytes().get(10) == Some(&b'T'))
    else {
        return line.to_string();
    };
    let after = after.trim_start();
    let (level, msg) = after.split_once(char::is_whitespace).unwrap_or((after, ""));
    let msg = msg.trim_start();
    let msg = match msg.split_once(": ") {
        Some((target, m)) if target.contains("::") => m,
        _ => msg,
    };
    format!("{time} {level} {msg}")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_lines_are_shortened_for_the_panel() {
        assert_eq!(
            short_log(
                "2026-12-12T14:00:01.123456Z  INFO teleop_client::node: handshake accepted: T = 10 ms"
            ),
            "14:00:01 INFO handshake accepted: T = 10 ms"
        );
        assert_eq!(
            short_log("2026-12-12T14:00:02.1Z  WARN hold #1: refused"),
            "14:00:02 WARN hold #1: refused"
        );
        assert_eq!(short_log("plain text"), "plain text");
        assert_eq!(short_log(""), "");
    }

    #[test]
    fn updates_reach_the_view_state() {
        let mut s = ViewState::new(DashInfo {
            client_id: "a".into(),
            rig: "r".into(),
            config: "c".into(),
            kp_m_per_rad: 1e-4,
            kf: 1.0,
            keyboard: false,
        });
        apply(&mut s, UiUpdate::Handshaking(true));
        assert!(s.handshaking);
        apply(&mut s, UiUpdate::Refused("busy".into()));
        assert_eq!(s.last_refusal.as_deref(), Some("busy"));
        let mut f = LiveFrame::default();
        f.snap.t_s = 1.0;
        apply(&mut s, UiUpdate::Frame(Box::new(f)));
        assert_eq!(s.history.len(), 1);
        // A tolerated delay of another session is not shown for this one.
        apply(
            &mut s,
            UiUpdate::MaxDelay {
                token: 5,
                max_delay_s: Some(1.0),
            },
        );
        assert!(s.session.is_none());
    }
}
