//! The relay's control language: one command per line (on the standard
//! input of `teleop-sim link`).
//!
//! ```text
//! t1 0.2              set the client -> server delay to 0.2 s
//! t2 0.05 jitter 0.001   several settings at once, applied together
//! loss 0.1            UDP only
//! stats               print the counters now
//! quit                stop, print the final counters, exit 0
//! ```
//! Blank lines and lines starting with `#` are ignored.

use super::LinkParams;

/// A parsed control line.
#[derive(Debug, Clone, PartialEq)]
pub enum ControlCommand {
    /// Change the settings given (the others stay).
    Set {
        t1_s: Option<f64>,
        t2_s: Option<f64>,
        jitter_s: Option<f64>,
        loss: Option<f64>,
    },
    Stats,
    Quit,
    /// Blank line or comment.
    Nothing,
}

impl ControlCommand {
    /// The settings after this command (not yet validated).
    pub fn apply_to(&self, p: LinkParams) -> LinkParams {
        match *self {
            ControlCommand::Set {
                t1_s,
                t2_s,
                jitter_s,
                loss,
            } => LinkParams {
                t1_s: t1_s.unwrap_or(p.t1_s),
                t2_s: t2_s.unwrap_or(p.t2_s),
                jitter_s: jitter_s.unwrap_or(p.jitter_s),
                loss: loss.unwrap_or(p.loss),
            },
            _ => p,
        }
    }
}

/// Parse one line; the error says what is wrong with it.
pub fn parse_command(line: &str) -> Result<ControlCommand, String> {
    let line = line.trim();
    if line.is_empty() || line.starts_with('#') {
        return Ok(ControlCommand::Nothing);
    }
    let words: Vec<&str> = line.split_whitespace().collect();
    match words.as_slice() {
        ["stats"] => return Ok(ControlCommand::Stats),
        ["quit"] | ["exit"] => return Ok(ControlCommand::Quit),
        _ => {}
    }
    if !words.len().is_multiple_of(2) {
        return Err(format!(
            "`{line}`: expected `KEY VALUE` pairs (keys t1, t2, jitter, loss), `stats` or `quit`"
        ));
    }
    let (mut t1_s, mut t2_s, mut jitter_s, mut loss) = (None, None, None, None);
    for pair in words.chunks(2) {
        let value: f64 = pair[1]
            .parse()
            .map_err(|_| format!("`{} {}`: not a number", pair[0], pair[1]))?;
        let slot = match pair[0] {
            "t1" => &mut t1_s,
            "t2" => &mut t2_s,
            "jitter" => &mut jitter_s,
            "loss" => &mut loss,
            k => return Err(format!("unknown key `{k}` (keys: t1, t2, jitter, loss)")),
        };
        *slot = Some(value);
    }
    Ok(ControlCommand::Set {
        t1_s,
        t2_s,
        jitter_s,
        loss,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_settings_and_keeps_the_rest() {
        let base = LinkParams {
            t1_s: 0.1,
            t2_s: 0.2,
            jitter_s: 0.0,
            loss: 0.0,
        };
        let c = parse_command("  t1 0.3 jitter 1e-3 ").unwrap();
        assert_eq!(
            c.apply_to(base),
            LinkParams {
                t1_s: 0.3,
                jitter_s: 1e-3,
                ..base
            }
        );
        assert_eq!(parse_command("stats").unwrap(), ControlCommand::Stats);
        assert_eq!(parse_command("quit").unwrap(), ControlCommand::Quit);
        assert_eq!(parse_command("# x").unwrap(), ControlCommand::Nothing);
        assert_eq!(parse_command("").unwrap(), ControlCommand::Nothing);
    }

    #[test]
    fn rejects_what_it_does_not_understand() {
        assert!(parse_command("t1").unwrap_err().contains("pairs"));
        assert!(parse_command("t1 abc")
            .unwrap_err()
            .contains("not a number"));
        assert!(parse_command("t3 0.1").unwrap_err().contains("t3"));
    }
}
