//! Scripted trajectory files for `--script FILE`: what the simulated hand
//! intends, instead of the injection task.
//!
//! Format: CSV, one `time_s,angle_rad` point per line: time since the
//! session started [s], strictly increasing, and the handle angle the hand
//! pulls toward [rad] (kp = 1e-4/pi m/rad: 1 rad is 31.8 um of stage).
//! Linearly interpolated; held before the first and after the last point.
//! A header line `time_s,angle_rad`, blank lines and lines starting with `#`
//! are skipped. Example:
//!
//! ```text
//! time_s,angle_rad
//! 0.0,0.0
//! 2.0,0.9
//! 4.0,0.9
//! 6.0,0.0
//! ```

/// Most points a script may have.
pub const MAX_POINTS: usize = 1_000_000;

/// Parse a script; errors name the line.
pub fn parse_script(text: &str) -> Result<Vec<[f64; 2]>, String> {
    let mut points: Vec<[f64; 2]> = Vec::new();
    // The line of the last point, for the time check's message.
    let mut last_line: Option<usize> = None;
    for (i, raw) in text.lines().enumerate() {
        let line = raw.trim();
        let n = i + 1;
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        if points.is_empty() && line.replace(' ', "") == "time_s,angle_rad" {
            continue;
        }
        let fields: Vec<&str> = line.split(',').map(str::trim).collect();
        if fields.len() != 2 {
            return Err(format!(
                "line {n}: expected `time_s,angle_rad`, got {} fields: {line:?}",
                fields.len()
            ));
        }
        let num = |s: &str, what: &str| -> Result<f64, String> {
            let v: f64 = s
                .parse()
                .map_err(|_| format!("line {n}: {what} {s:?} is not a number"))?;
            if v.is_finite() {
                Ok(v)
            } else {
                Err(format!("line {n}: {what} {s:?} is not finite"))
            }
        };
        let t = num(fields[0], "time_s")?;
        let a = num(fields[1], "angle_rad")?;
        if t < 0.0 {
            return Err(format!("line {n}: time_s {t} is negative"));
        }
        if let Some((last, last_line)) = points.last().zip(last_line) {
            if t <= last[0] {
                // The wording of `teleop-sim identify`'s time check.
                return Err(format!(
                    "line {n}: time_s {t} does not increase (line {last_line} has {})",
                    last[0]
                ));
            }
        }
        last_line = Some(n);
        if a.abs() > 100.0 {
            return Err(format!("line {n}: angle_rad {a} is beyond +-100 rad"));
        }
        points.push([t, a]);
        if points.len() > MAX_POINTS {
            return Err(format!("more than {MAX_POINTS} points"));
        }
    }
    if points.is_empty() {
        return Err("the script has no points".into());
    }
    Ok(points)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_points_with_header_comments_and_blanks() {
        let p = parse_script("time_s,angle_rad\n# approach\n0,0\n\n2.0, 0.9\n4,0.9\n").unwrap();
        assert_eq!(p, vec![[0.0, 0.0], [2.0, 0.9], [4.0, 0.9]]);
    }

    #[test]
    fn errors_name_the_line() {
        for (text, want) in [
            ("0,0\n1\n", "line 2"),
            (
                "0,0\n0,1\n",
                "line 2: time_s 0 does not increase (line 1 has 0)",
            ),
            ("0,x\n", "angle_rad \"x\" is not a number"),
            ("0,inf\n", "not finite"),
            ("-1,0\n", "negative"),
            ("", "no points"),
            ("0,500\n", "beyond"),
        ] {
            let e = parse_script(text).unwrap_err();
            assert!(e.contains(want), "{text:?}: {e}");
        }
    }
}
