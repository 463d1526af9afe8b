//! Where the client's log lines go: stderr, or (while the dashboard owns
//! the terminal) a small buffer the dashboard shows, so that a warning never
//! scribbles over the screen. Lines captured while the dashboard ran are
//! written to stderr when it ends, so nothing is lost.

use std::collections::VecDeque;
use std::io::Write;
use std::sync::{Arc, Mutex};

/// Most lines kept while capturing.
pub const MAX_CAPTURED_LINES: usize = 500;

#[derive(Debug, Default)]
struct State {
    capturing: bool,
    lines: VecDeque<String>,
    /// Lines dropped from the front while capturing.
    dropped: u64,
    /// A partial line (a writer may write a line in pieces).
    partial: String,
    /// Inside an ANSI escape sequence (colours): skipped up to its final letter.
    in_escape: bool,
}

/// A `tracing_subscriber` writer that can be switched to capture. Cloning
/// shares the same router.
#[derive(Debug, Clone, Default)]
pub struct LogRouter {
    state: Arc<Mutex<State>>,
}

impl LogRouter {
    pub fn new() -> Self {
        Self::default()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// From now on keep the lines instead of writing them to stderr.
    pub fn capture(&self) {
        self.lock().capturing = true;
    }

    /// Back to stderr; returns the lines captured meanwhile (and how many
    /// older ones were dropped).
    pub fn release(&self) -> (Vec<String>, u64) {
        let mut s = self.lock();
        s.capturing = false;
        let mut lines: Vec<String> = s.lines.drain(..).collect();
        if !s.partial.is_empty() {
            lines.push(std::mem::take(&mut s.partial));
        }
        (lines, std::mem::take(&mut s.dropped))
    }

    /// The newest `n` captured lines, oldest first.
    pub fn tail(&self, n: usize) -> Vec<String> {
        let s = self.lock();
        let skip = s.lines.len().saturating_sub(n);
        s.lines.iter().skip(skip).cloned().collect()
    }

    fn write_bytes(&self, buf: &[u8]) -> std::io::Result<()> {
        let mut s = self.lock();
        if !s.capturing {
            drop(s);
            let mut e = std::io::stderr().lock();
            return e.write_all(buf);
        }
        let text = String::from_utf8_lossy(buf);
        for ch in text.chars() {
            if s.in_escape {
                s.in_escape = !ch.is_ascii_alphabetic();
                continue;
            }
            if ch == '\x1b' {
                s.in_escape = true;
            } else if ch == '\n' {
                let line = std::mem::take(&mut s.partial);
                s.lines.push_back(line);
                if s.lines.len() > MAX_CAPTURED_LINES {
                    s.lines.pop_front();
                    s.dropped += 1;
                }
            } else if !ch.is_control() || ch == '\t' {
                s.partial.push(ch);
            }
        }
        Ok(())
    }
}

/// One writer handed out per event by [`LogRouter`].
pub struct RouterWriter(LogRouter);

impl Write for RouterWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.write_bytes(buf)?;
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        Ok(())
    }
}

impl<'a> tracing_subscriber::fmt::MakeWriter<'a> for LogRouter {
    type Writer = RouterWriter;
    fn make_writer(&'a self) -> Self::Writer {
        RouterWriter(self.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn captured_lines_come_back_whole_and_bounded() {
        let r = LogRouter::new();
        r.capture();
        let mut w = RouterWriter(r.clone());
        w.write_all(b"first li").unwrap();
        w.write_all(b"ne\nsecond\x1b[31m line\n").unwrap();
        assert_eq!(r.tail(5), vec!["first line", "second line"]);
        for k in 0..MAX_CAPTURED_LINES + 3 {
            writeln!(w, "l{k}").unwrap();
        }
        assert_eq!(r.tail(1), vec![format!("l{}", MAX_CAPTURED_LINES + 2)]);
        let (lines, dropped) = r.release();
        assert_eq!(lines.len(), MAX_CAPTURED_LINES);
        assert_eq!(dropped, 5);
    }
}
