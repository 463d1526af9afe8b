//! The relay's control language: one command per line (on the standard
//! input of `teleop-sim link`).
//!
//! ```text
//! t1 0.2              set the client -> server delay to 0.2 s
//! t2 0.05 jitter 0.001   several settings at once, applied together
//! loss 0.1            UDP only, both directions
//! loss_s2c 1          one direction only (server -> client; or loss_c2s):
//!                     1 is a one-way outage; `loss` again clears both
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
        loss_c2s: Option<f64>,
        loss_s2c: Option<f64>,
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
                loss_c2s,
                loss_s2c,
            } => {
                // `loss` sets both directions: it clears the one-way settings
                // the same line does not give.
                let keep = |one_way: Option<f64>, old: Option<f64>| {
                    one_way.or(if loss.is_some() { None } else { old })
                };
                LinkParams {
                    t1_s: t1_s.unwrap_or(p.t1_s),
                    t2_s: t2_s.unwrap_or(p.t2_s),
                    jitter_s: jitter_s.unwrap_or(p.jitter_s),
                    loss: loss.unwrap_or(p.loss),
                    loss_c2s: keep(loss_c2s, p.loss_c2s),
                    loss_s2c: keep(loss_s2c, p.loss_s2c),
                }
            }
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
            "`{line}`: expected `KEY VALUE` pairs (keys {KEYS}), `stats` or `quit`"
        ));
    }
    let (mut t1_s, mut t2_s, mut jitter_s, mut loss) = (None, None, None, None);
    let (mut loss_c2s, mut loss_s2c) = (None, None);
    for pair in words.chunks(2) {
        let value: f64 = pair[1]
            .parse()
            .map_err(|_| format!("`{} {}`: not a number", pair[0], pair[1]))?;
        let slot = match pair[0] {
            "t1" => &mut t1_s,
            "t2" => &mut t2_s,
            "jitter" => &mut jitter_s,
            "loss" => &mut loss,
            "loss_c2s" => &mut loss_c2s,
            "loss_s2c" => &mut loss_s2c,
            k => return Err(format!("unknown key `{k}` (keys: {KEYS})")),
        };
        *slot = Some(value);
    }
    Ok(ControlCommand::Set {
        t1_s,
        t2_s,
        jitter_s,
        loss,
        loss_c2s,
        loss_s2c,
    })
}

const KEYS: &str = "t1, t2, jitter, loss, loss_c2s, loss_s2c";

#[cfg(test)]
mod tests {
    use super::*;
    use crate::relay::impair::Dir;

    #[test]
    fn one_way_loss_overrides_one_direction_and_loss_clears_it() {
        let base = LinkParams {
            loss: 0.02,
            ..LinkParams::default()
        };
        let out = parse_command("loss_s2c 1").unwrap().apply_to(base);
        assert_eq!(out.loss_for(Dir::S2c), 1.0);
        assert_eq!(out.loss_for(Dir::C2s), 0.02);
        // Other settings keep it.
        let out = parse_command("t1 0.1").unwrap().apply_to(out);
        assert_eq!(out.loss_for(Dir::S2c), 1.0);
        // `loss` sets both ways again.
        let back = parse_command("loss 0").unwrap().apply_to(out);
        assert_eq!(back.loss_for(Dir::S2c), 0.0);
        assert_eq!(back.loss_for(Dir::C2s), 0.0);
        assert!(parse_command("loss_c2s 1 loss_s2c 0.5")
            .unwrap()
            .apply_to(base)
            .validate()
            .is_ok());
        let bad = parse_command("loss_c2s 1.5").unwrap().apply_to(base);
        assert!(bad.validate().is_err());
    }

    #[test]
    fn parses_settings_and_keeps_the_rest() {
        let base = LinkParams {
            t1_s: 0.1,
            t2_s: 0.2,
            jitter_s: 0.0,
            loss: 0.0,
            ..LinkParams::default()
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
