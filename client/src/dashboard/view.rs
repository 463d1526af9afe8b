//! Pure rendering of the dashboard from a [`ViewState`]: no terminal, no
//! clock, no I/O, so it is tested on ratatui's `TestBackend`.
//!
//! Layout, top to bottom: who and the server's state (and why); the two
//! plots (master kp theta beside slave xs in um; operator force Fh beside
//! the reflected force kf Ff(Fe) in N); the link, the stability certificate
//! and the master loop; the newest events; the keys.

use super::history::History;
use super::keys;
use crate::master_loop::ClientSnapshot;
use ratatui::layout::{Constraint, Layout, Rect};
use ratatui::style::{Color, Modifier, Style};
use ratatui::symbols::Marker;
use ratatui::text::{Line, Span};
use ratatui::widgets::{Axis, Block, Chart, Dataset, GraphType, Paragraph, Wrap};
use ratatui::Frame;
use teleop_common::protocol::link::{LinkSummary, LoopTimingSummary};
use teleop_common::protocol::{Guarantee, PublicAccept, ServerState};

/// What does not change during a run.
#[derive(Debug, Clone, PartialEq)]
pub struct DashInfo {
    pub client_id: String,
    pub rig: String,
    pub config: String,
    /// kp [m/rad] (DESIGN §1): the master plot shows kp theta.
    pub kp_m_per_rad: f64,
    /// kf [-] (DESIGN §1).
    pub kf: f64,
    /// The keyboard drives the hand (`--keyboard`).
    pub keyboard: bool,
}

/// The newest values from the loop and the link.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct LiveFrame {
    pub snap: ClientSnapshot,
    pub timing: LoopTimingSummary,
    pub link: LinkSummary,
}

/// The accepted session's certificate.
#[derive(Debug, Clone, PartialEq)]
pub struct SessionInfo {
    /// The session in force (never its key).
    pub accept: PublicAccept,
    /// Largest round trip these gains tolerate [s], computed on the client
    /// from the Accept's slave side and its own master side (None: not even
    /// at T = 0, or not computed).
    pub max_delay_s: Option<f64>,
}

/// Everything the view shows.
#[derive(Debug, Clone)]
pub struct ViewState {
    pub info: DashInfo,
    pub live: LiveFrame,
    pub history: History,
    pub session: Option<SessionInfo>,
    /// A handshake is under way.
    pub handshaking: bool,
    /// The last refusal or failure, in words.
    pub last_refusal: Option<String>,
    /// Newest events, oldest first.
    pub events: Vec<String>,
    /// The keyboard target [rad], with `--keyboard`.
    pub keyboard_target_rad: Option<f64>,
    /// Quit was asked for; the session is ending.
    pub quitting: bool,
}

impl ViewState {
    pub fn new(info: DashInfo) -> Self {
        Self {
            info,
            live: LiveFrame::default(),
            history: History::new(super::history::DEFAULT_WINDOW_S),
            session: None,
            handshaking: false,
            last_refusal: None,
            events: Vec::new(),
            keyboard_target_rad: None,
            quitting: false,
        }
    }

    /// Take a new frame: newest values and one plot point.
    pub fn push(&mut self, frame: LiveFrame) {
        self.history
            .push_snapshot(&frame.snap, self.info.kp_m_per_rad);
        self.live = frame;
    }
}

fn opt(v: Option<f64>, scale: f64, decimals: usize, unit: &str) -> String {
    v.filter(|x| x.is_finite()).map_or("-".to_string(), |x| {
        format!("{:.*} {unit}", decimals, x * scale)
    })
}

/// The server's state and why, in words, with its colour.
pub fn server_state_text(s: &ClientSnapshot) -> (String, Color) {
    if let Some(l) = s.link_lost {
        return (l.why(), Color::Red);
    }
    match (s.server_state, s.hold_cause) {
        (Some(ServerState::Engaged), _) => ("ENGAGED".into(), Color::Green),
        (Some(ServerState::Hold), Some(c)) => (format!("HOLD: {c}"), Color::Red),
        (Some(ServerState::Hold), None) => ("HOLD".into(), Color::Red),
        (Some(ServerState::Idle), _) => ("idle".into(), Color::Yellow),
        (None, _) => ("no state received yet".into(), Color::Yellow),
    }
}

/// Draw the whole dashboard.
pub fn render(f: &mut Frame, v: &ViewState) {
    let help_rows = if v.info.keyboard { 3 } else { 1 };
    let rows = Layout::vertical([
        Constraint::Length(4),
        Constraint::Min(8),
        // Eight lines: the master panel's four, its hand, and with the
        // passivity layer its three energies.
        Constraint::Length(10),
        Constraint::Length(5),
        Constraint::Length(help_rows),
    ])
    .split(f.area());
    header(f, rows[0], v);
    let plots =
        Layout::horizontal([Constraint::Percentage(50), Constraint::Percentage(50)]).split(rows[1]);
    position_plot(f, plots[0], v);
    force_plot(f, plots[1], v);
    let panels = Layout::horizontal([
        Constraint::Percentage(33),
        Constraint::Percentage(34),
        Constraint::Percentage(33),
    ])
    .split(rows[2]);
    link_panel(f, panels[0], v);
    stability_panel(f, panels[1], v);
    master_panel(f, panels[2], v);
    events_panel(f, rows[3], v);
    help(f, rows[4], v);
}

fn header(f: &mut Frame, area: Rect, v: &ViewState) {
    let s = &v.live.snap;
    let (state, colour) = server_state_text(s);
    let mut second = vec![
        Span::raw("server: "),
        Span::styled(
            state,
            Style::default().fg(colour).add_modifier(Modifier::BOLD),
        ),
    ];
    if v.handshaking {
        second.push(Span::styled(
            "   handshaking (new session)...",
            Style::default().fg(Color::Yellow),
        ));
    } else if v.quitting {
        second.push(Span::styled(
            "   quitting...",
            Style::default().fg(Color::Yellow),
        ));
    } else if let Some(r) = &v.last_refusal {
        second.push(Span::styled(
            format!("   last handshake: {r}"),
            Style::default().fg(Color::Red),
        ));
    }
    let lines = vec![
        Line::from(format!(
            "operator {}  rig {}  config {}  t = {:.1} s",
            v.info.client_id, v.info.rig, v.info.config, s.t_s
        )),
        Line::from(second),
    ];
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(" teleop-client ")),
        area,
    );
}

/// Axis bounds around `values`, at least `min_span` wide.
fn bounds(values: impl Iterator<Item = f64>, min_span: f64) -> [f64; 2] {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in values.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return [-min_span / 2.0, min_span / 2.0];
    }
    let pad = ((hi - lo) * 0.1).max((min_span - (hi - lo)).max(0.0) / 2.0);
    [lo - pad, hi + pad]
}

fn labels(b: [f64; 2], decimals: usize) -> Vec<Line<'static>> {
    let mid = 0.5 * (b[0] + b[1]);
    [b[0], mid, b[1]]
        .iter()
        .map(|x| Line::from(format!("{x:.decimals$}")))
        .collect()
}

fn time_axis(v: &ViewState) -> Axis<'static> {
    let t = v.history.time_bounds();
    Axis::default()
        .bounds(t)
        .labels(labels(t, 0))
        .style(Style::default().fg(Color::Gray))
}

#[allow(clippy::too_many_arguments)]
fn plot(
    f: &mut Frame,
    area: Rect,
    v: &ViewState,
    title: String,
    a: (&str, Vec<(f64, f64)>, Color),
    b: (&str, Vec<(f64, f64)>, Color),
    min_span: f64,
    decimals: usize,
) {
    let y = bounds(a.1.iter().chain(b.1.iter()).map(|p| p.1), min_span);
    let datasets = vec![
        Dataset::default()
            .name(a.0.to_string())
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::default().fg(a.2))
            .data(&a.1),
        Dataset::default()
            .name(b.0.to_string())
            .marker(Marker::Braille)
            .graph_type(GraphType::Line)
            .style(Style::default().fg(b.2))
            .data(&b.1),
    ];
    let chart = Chart::new(datasets)
        .block(Block::bordered().title(title))
        .x_axis(time_axis(v))
        .y_axis(
            Axis::default()
                .bounds(y)
                .labels(labels(y, decimals))
                .style(Style::default().fg(Color::Gray)),
        );
    f.render_widget(chart, area);
}

fn position_plot(f: &mut Frame, area: Rect, v: &ViewState) {
    let s = &v.live.snap;
    let title = format!(
        " position [um]: master kp*theta {}  slave xs {} ",
        opt(Some(s.theta_rad * v.info.kp_m_per_rad), 1e6, 2, ""),
        opt(s.slave_position_m, 1e6, 2, ""),
    );
    let h = &v.history;
    plot(
        f,
        area,
        v,
        title,
        (
            "master kp*theta",
            h.points(|p| Some(p.master_um)),
            Color::Cyan,
        ),
        ("slave xs", h.points(|p| p.slave_um), Color::Magenta),
        1.0,
        1,
    );
}

fn force_plot(f: &mut Frame, area: Rect, v: &ViewState) {
    let s = &v.live.snap;
    let title = format!(
        " force [N]: operator Fh {}  reflected kf*Fe {}  rendered {} ",
        opt(Some(s.operator_force_n), 1.0, 3, ""),
        opt(Some(s.reflected_force_n), 1.0, 3, ""),
        opt(Some(s.rendered_force_n), 1.0, 3, ""),
    );
    let h = &v.history;
    plot(
        f,
        area,
        v,
        title,
        ("operator Fh", h.points(|p| Some(p.fh_n)), Color::Yellow),
        ("reflected kf*Fe", h.points(|p| Some(p.kf_fe_n)), Color::Red),
        0.05,
        2,
    );
}

fn panel(f: &mut Frame, area: Rect, title: &str, lines: Vec<Line<'static>>) {
    f.render_widget(
        Paragraph::new(lines).block(Block::bordered().title(format!(" {title} "))),
        area,
    );
}

fn link_panel(f: &mut Frame, area: Rect, v: &ViewState) {
    let l = &v.live.link;
    let lines = vec![
        Line::from(format!(
            "round trip {}",
            opt(l.rtt_last_s.or(v.live.snap.rtt_s), 1e6, 0, "us")
        )),
        Line::from(format!(
            "  p50 {}  p99 {}",
            opt(l.rtt_p50_s, 1e6, 0, "us"),
            opt(l.rtt_p99_s, 1e6, 0, "us")
        )),
        // Measured from the slave's wall-clock stamps when they come (one
        // host, or synchronised clocks); rtt/2 otherwise.
        Line::from(match l.one_way_p50_s {
            Some(d) => format!("one-way {} (measured p50)", opt(Some(d), 1e6, 0, "us")),
            None => format!(
                "one-way ~{} (estimate)",
                opt(l.one_way_estimate_s, 1e6, 0, "us")
            ),
        }),
        Line::from(format!(
            "rate {}  lost {}",
            opt(l.rate_hz, 1.0, 0, "Hz"),
            l.lost
        )),
        Line::from(format!(
            "late {}  rejected {}  foreign {}",
            l.late, l.rejected, l.foreign
        )),
    ];
    panel(f, area, "link slave->master", lines);
}

fn stability_panel(f: &mut Frame, area: Rect, v: &ViewState) {
    let lines = match &v.session {
        None => vec![Line::from("no session yet")],
        Some(si) => {
            let a = &si.accept;
            let margin = si.max_delay_s.map(|m| m - a.certified_delay_s);
            let mut lines = vec![
                Line::from(format!(
                    "certified T {}",
                    opt(Some(a.certified_delay_s), 1e3, 3, "ms")
                )),
                Line::from(format!("eta_min {:.4} (>= 1 stable)", a.eta_min)),
                Line::from(format!(
                    "tolerates T <= {}",
                    opt(si.max_delay_s, 1e3, 3, "ms")
                )),
                Line::from(format!("margin {}", opt(margin, 1e3, 3, "ms"))),
                Line::from(format!("session {:016x}", a.session_token)),
            ];
            // What the stability rests on (DESIGN §9, §13).
            match a.guarantee {
                Guarantee::Llewellyn => lines.push(Line::from("guarantee: Llewellyn up to T")),
                Guarantee::PassivityLayer => {
                    lines.push(Line::from("guarantee: passivity layer (tdpa)"));
                    lines.push(Line::from(format!(
                        "  + Llewellyn at T_loc {}",
                        opt(Some(a.checked_delay_s), 1e3, 3, "ms")
                    )));
                }
            }
            lines
        }
    };
    panel(f, area, "stability", lines);
}

fn master_panel(f: &mut Frame, area: Rect, v: &ViewState) {
    let (s, t) = (&v.live.snap, &v.live.timing);
    let rate = t.period_p50_s.filter(|p| *p > 0.0).map(|p| 1.0 / p);
    let mut lines = vec![
        Line::from(format!(
            "loop {}  overruns {}",
            opt(rate, 1e-3, 2, "kHz"),
            t.overruns
        )),
        Line::from(format!("period p99 {}", opt(t.period_p99_s, 1e6, 1, "us"))),
        Line::from(format!(
            "theta {:.3} rad  u {:.2} mN m",
            s.theta_rad,
            s.torque_nm * 1e3
        )),
        Line::from(format!(
            "Fe {}  xr {}",
            opt(s.slave_force_n, 1e3, 2, "mN"),
            opt(s.slave_reference_m, 1e6, 2, "um")
        )),
    ];
    match v.keyboard_target_rad {
        Some(k) => lines.push(Line::from(Span::styled(
            format!(
                "target {k:.2} rad = {:.1} um",
                k * v.info.kp_m_per_rad * 1e6
            ),
            Style::default().fg(Color::Cyan),
        ))),
        None => lines.push(Line::from("hand: simulated task")),
    }
    // The passivity layer (DESIGN §13): the handle port's energies, the
    // slave's as received, what the damper dissipated [J, master units].
    if let Some(p) = &s.passivity {
        let f = &p.figures;
        lines.push(Line::from(format!(
            "tdpa in {:.3e} out {:.3e} J",
            f.own.in_j, f.own.out_j
        )));
        lines.push(Line::from(format!(
            "slave in {:.3e} out {:.3e} J",
            f.peer.in_j, f.peer.out_j
        )));
        lines.push(Line::from(format!(
            "damper dissipated {:.3e} J",
            f.dissipated_j
        )));
    }
    panel(f, area, "master", lines);
}

fn events_panel(f: &mut Frame, area: Rect, v: &ViewState) {
    let n = area.height.saturating_sub(2) as usize;
    let skip = v.events.len().saturating_sub(n);
    let lines: Vec<Line> = v.events[skip..]
        .iter()
        .map(|e| Line::from(e.clone()))
        .collect();
    f.render_widget(
        Paragraph::new(lines)
            .wrap(Wrap { trim: true })
            .block(Block::bordered().title(" events ")),
        area,
    );
}

fn help(f: &mut Frame, area: Rect, v: &ViewState) {
    let key_style = Style::default().add_modifier(Modifier::BOLD);
    let mut lines = vec![Line::from(Span::styled(
        format!("keys: {}", keys::HELP),
        key_style,
    ))];
    if v.info.keyboard {
        lines.push(Line::from(format!(
            "keyboard hand: {}",
            keys::KEYBOARD_HELP
        )));
    }
    f.render_widget(Paragraph::new(lines).wrap(Wrap { trim: true }), area);
}

#[cfg(test)]
mod tests {
    use super::*;
    use ratatui::backend::TestBackend;
    use ratatui::Terminal;
    use teleop_common::control::filter::FilterSpec;
    use teleop_common::protocol::{HoldCause, SlaveImpedance};

    fn info(keyboard: bool) -> DashInfo {
        DashInfo {
            client_id: "op-7".into(),
            rig: "bench".into(),
            config: "preset loopback".into(),
            kp_m_per_rad: 1e-4 / std::f64::consts::PI,
            kf: 20.0,
            keyboard,
        }
    }

    fn accept() -> PublicAccept {
        PublicAccept {
            session_token: 0xBEEF,
            server_id: "5e1f".into(),
            slave: SlaveImpedance {
                mass_kg: 0.8,
                damping_n_s_per_m: 5.0,
                stiffness_n_per_m: 1e5,
            },
            position_filter: FilterSpec::NONE,
            slave_rate_hz: 10_000.0,
            link_rate_hz: 1000.0,
            certified_delay_s: 0.0102,
            watchdog_s: 0.0202,
            eta_min: 1.0123,
            max_delay_s: Some(0.05),
            measured_rtt_p99_s: Some(3e-4),
            guarantee: Guarantee::Llewellyn,
            checked_delay_s: 0.0102,
        }
    }

    fn frame(t: f64, theta: f64, state: ServerState, cause: Option<HoldCause>) -> LiveFrame {
        LiveFrame {
            snap: ClientSnapshot {
                t_s: t,
                ticks: (t * 1e4) as u64,
                theta_rad: theta,
                operator_force_n: 0.25 + 0.1 * t,
                reflected_force_n: 0.05 * t,
                server_state: Some(state),
                hold_cause: cause,
                slave_position_m: Some(theta * 1e-4 / std::f64::consts::PI - 1e-8),
                slave_reference_m: Some(theta * 1e-4 / std::f64::consts::PI),
                slave_force_n: Some(2.5e-3),
                rtt_s: Some(250e-6),
                ..ClientSnapshot::default()
            },
            timing: LoopTimingSummary {
                nominal_period_s: 1e-4,
                ticks: 100,
                period_p50_s: Some(1e-4),
                period_p99_s: Some(1.3e-4),
                overruns: 2,
                ..Default::default()
            },
            link: LinkSummary {
                accepted: 100,
                lost: 3,
                rtt_last_s: Some(251e-6),
                rtt_p50_s: Some(240e-6),
                rtt_p99_s: Some(400e-6),
                one_way_estimate_s: Some(125e-6),
                rate_hz: Some(1000.0),
                ..Default::default()
            },
        }
    }

    /// The screen as text, one string per row.
    fn draw(v: &ViewState, w: u16, h: u16) -> Vec<String> {
        let mut term = Terminal::new(TestBackend::new(w, h)).unwrap();
        term.draw(|f| render(f, v)).unwrap();
        let buf = term.backend().buffer();
        (0..h)
            .map(|y| {
                (0..w)
                    .map(|x| buf[(x, y)].symbol().to_string())
                    .collect::<String>()
            })
            .collect()
    }

    fn screen(rows: &[String]) -> String {
        rows.join("\n")
    }

    #[test]
    fn an_engaged_session_shows_live_values_certificate_and_keys() {
        let mut v = ViewState::new(info(false));
        v.session = Some(SessionInfo {
            accept: accept(),
            max_delay_s: Some(0.0123),
        });
        for k in 0..=40 {
            let t = k as f64 * 0.05;
            v.push(frame(t, 0.5 * t, ServerState::Engaged, None));
        }
        let s = screen(&draw(&v, 120, 36));
        for want in [
            "operator op-7",
            "rig bench",
            "server: ENGAGED",
            "t = 2.0 s",
            // kp theta = 1 rad * 31.83 um/rad
            "master kp*theta 31.83",
            "slave xs 31.82",
            "operator Fh 0.450",
            "reflected kf*Fe 0.100",
            "round trip 251 us",
            "one-way ~125 us",
            "rate 1000 Hz  lost 3",
            "certified T 10.200 ms",
            "eta_min 1.0123",
            "tolerates T <= 12.300 ms",
            "margin 2.100 ms",
            "guarantee: Llewellyn up to T",
            "loop 10.00 kHz  overruns 2",
            "Fe 2.50 mN",
            "e engage",
            "h hold",
            "q quit",
        ] {
            assert!(s.contains(want), "missing {want:?} in\n{s}");
        }
        // The plots drew something (braille dots) in the chart area.
        assert!(
            s.chars().any(|c| ('\u{2801}'..='\u{28FF}').contains(&c)),
            "no plot in\n{s}"
        );
    }

    #[test]
    fn a_tdpa_session_shows_its_guarantee_and_the_energies() {
        let mut v = ViewState::new(info(false));
        v.session = Some(SessionInfo {
            accept: PublicAccept {
                guarantee: Guarantee::PassivityLayer,
                checked_delay_s: 2e-4,
                ..accept()
            },
            max_delay_s: Some(0.0123),
        });
        let mut f = frame(1.0, 0.5, ServerState::Engaged, None);
        let mut layer = teleop_common::control::passivity::PassivityState::default();
        layer.figures.own.in_j = 4.5e-3;
        layer.figures.own.out_j = 4.2e-9;
        layer.figures.peer.in_j = 8.4e-7;
        layer.figures.peer.out_j = 4.2e-3;
        layer.figures.dissipated_j = 5.8e-6;
        f.snap.passivity = Some(layer);
        v.push(f);
        let s = screen(&draw(&v, 120, 36));
        for want in [
            "guarantee: passivity layer (tdpa)",
            "+ Llewellyn at T_loc 0.200 ms",
            "tdpa in 4.500e-3 out 4.200e-9 J",
            "slave in 8.400e-7 out 4.200e-3 J",
            "damper dissipated 5.800e-6 J",
        ] {
            assert!(s.contains(want), "missing {want:?} in\n{s}");
        }
    }

    #[test]
    fn a_hold_shows_its_cause_and_a_new_handshake_is_announced() {
        let mut v = ViewState::new(info(true));
        v.push(frame(
            3.0,
            0.4,
            ServerState::Hold,
            Some(HoldCause::OperatorRequest),
        ));
        v.handshaking = true;
        v.keyboard_target_rad = Some(0.5);
        v.events = (0..10).map(|k| format!("event {k}")).collect();
        let s = screen(&draw(&v, 100, 32));
        assert!(s.contains("server: HOLD: held by the operator"), "{s}");
        assert!(s.contains("handshaking (new session)"), "{s}");
        assert!(s.contains("no session yet"), "{s}");
        // 0.5 rad * 31.83 um/rad
        assert!(s.contains("target 0.50 rad = 15.9 um"), "{s}");
        assert!(s.contains("no force is felt"), "{s}");
        // The newest events fit; the oldest scrolled away.
        assert!(s.contains("event 9") && !s.contains("event 0"), "{s}");
    }

    #[test]
    fn a_lost_slave_stream_says_link_lost_and_why_above_the_servers_last_state() {
        let mut v = ViewState::new(info(false));
        let mut f = frame(4.0, 0.4, ServerState::Engaged, None);
        f.snap.link_lost = Some(crate::master_loop::LinkLost {
            at_s: 3.5,
            silent_s: 0.0203,
            watchdog_s: 0.0202,
        });
        v.push(f);
        let s = screen(&draw(&v, 160, 32));
        assert!(
            s.contains("server: LINK LOST: no slave state for 20.3 ms (watchdog 20.2 ms)"),
            "{s}"
        );
        assert!(!s.contains("server: ENGAGED"), "{s}");
    }

    #[test]
    fn tiny_terminals_and_empty_state_do_not_panic() {
        let v = ViewState::new(info(true));
        for (w, h) in [(1, 1), (20, 5), (80, 24), (300, 100)] {
            let rows = draw(&v, w, h);
            assert_eq!(rows.len(), h as usize);
        }
        let s = screen(&draw(&v, 100, 30));
        assert!(s.contains("no state received yet"), "{s}");
    }

    #[test]
    fn bounds_cover_the_data_and_a_minimum_span() {
        let b = bounds([1.0, 3.0].into_iter(), 0.5);
        assert!(b[0] < 1.0 && b[1] > 3.0);
        let b = bounds([2.0, 2.0].into_iter(), 1.0);
        assert!((b[1] - b[0] - 1.0).abs() < 1e-12 && b[0] < 2.0 && b[1] > 2.0);
        let b = bounds([f64::NAN].into_iter(), 1.0);
        assert_eq!(b, [-0.5, 0.5]);
    }
}
