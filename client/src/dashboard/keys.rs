//! The dashboard's keys: what each one does, and the help line shown on
//! screen (one table, so the two cannot disagree).

use crossterm::event::{KeyCode, KeyEvent, KeyEventKind, KeyModifiers};

/// What a key asks for.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Action {
    /// Run a fresh handshake (a new session), so a held server engages again.
    Engage,
    /// Put the server in Hold (cause: operator request).
    Hold,
    /// Stop the session and leave.
    Quit,
    /// Move the keyboard target by this much [rad] (with `--keyboard`).
    MoveTarget(f64),
    /// Keyboard target back to the start angle.
    ResetTarget,
}

/// The help line of the dashboard.
pub const HELP: &str = "e engage (new handshake) | h hold | q quit";
/// The help line of the keyboard input (with `--keyboard`).
pub const KEYBOARD_HELP: &str =
    "no force is felt (see the force plot): Up/Right/+ Down/Left/- 0.05 rad, PgUp/PgDn 0.3 rad, 0 start";

/// The action of a key press, or `Err` with a message naming the key and the
/// keys that work. Key releases and repeats of the session keys are `Ok(None)`.
pub fn action_for(key: &KeyEvent) -> Result<Option<Action>, String> {
    if key.kind == KeyEventKind::Release {
        return Ok(None);
    }
    let repeat = key.kind == KeyEventKind::Repeat;
    let small = crate::hand::SMALL_STEP_RAD;
    let large = crate::hand::LARGE_STEP_RAD;
    let a = match key.code {
        // Raw mode: Ctrl-C arrives as a key, not as SIGINT.
        KeyCode::Char('c') if key.modifiers.contains(KeyModifiers::CONTROL) => Action::Quit,
        KeyCode::Char('q' | 'Q') | KeyCode::Esc => Action::Quit,
        KeyCode::Char('h' | 'H') | KeyCode::Char(' ') => Action::Hold,
        KeyCode::Char('e' | 'E') | KeyCode::Enter => Action::Engage,
        KeyCode::Up | KeyCode::Right | KeyCode::Char('+' | '=') => Action::MoveTarget(small),
        KeyCode::Down | KeyCode::Left | KeyCode::Char('-' | '_') => Action::MoveTarget(-small),
        KeyCode::PageUp => Action::MoveTarget(large),
        KeyCode::PageDown => Action::MoveTarget(-large),
        KeyCode::Char('0') => Action::ResetTarget,
        other => {
            return Err(format!(
                "the key {} does nothing here: {HELP}",
                describe(other)
            ))
        }
    };
    if repeat && matches!(a, Action::Engage | Action::Hold | Action::Quit) {
        return Ok(None);
    }
    Ok(Some(a))
}

fn describe(code: KeyCode) -> String {
    match code {
        KeyCode::Char(c) if !c.is_control() => format!("{c:?}"),
        other => format!("{other:?}"),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn press(code: KeyCode) -> KeyEvent {
        KeyEvent::new(code, KeyModifiers::NONE)
    }

    #[test]
    fn the_documented_keys_act_and_others_are_named() {
        assert_eq!(
            action_for(&press(KeyCode::Char('h'))),
            Ok(Some(Action::Hold))
        );
        assert_eq!(
            action_for(&press(KeyCode::Char('e'))),
            Ok(Some(Action::Engage))
        );
        assert_eq!(
            action_for(&press(KeyCode::Char('q'))),
            Ok(Some(Action::Quit))
        );
        assert_eq!(
            action_for(&KeyEvent::new(KeyCode::Char('c'), KeyModifiers::CONTROL)),
            Ok(Some(Action::Quit))
        );
        assert_eq!(
            action_for(&press(KeyCode::Up)),
            Ok(Some(Action::MoveTarget(0.05)))
        );
        assert_eq!(
            action_for(&press(KeyCode::PageDown)),
            Ok(Some(Action::MoveTarget(-0.3)))
        );
        let e = action_for(&press(KeyCode::Char('x'))).unwrap_err();
        assert!(e.contains("'x'") && e.contains("h hold"), "{e}");
        let e = action_for(&press(KeyCode::F(5))).unwrap_err();
        assert!(e.contains("F(5)"), "{e}");
        // A held-down hold key does not send a stream of commands.
        let mut rep = press(KeyCode::Char('h'));
        rep.kind = KeyEventKind::Repeat;
        assert_eq!(action_for(&rep), Ok(None));
        for help in [HELP, KEYBOARD_HELP] {
            assert!(!help.is_empty());
        }
        assert!(HELP.contains("e engage") && HELP.contains("q quit"));
    }
}
