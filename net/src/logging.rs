//! The log of the server, the client and the router: one set-up.
//!
//! Lines go to the program's writer (stderr, the dashboard or the status
//! view) with colour only on a terminal; Zenoh speaks at `warn` and above
//! unless `RUST_LOG` says otherwise. Two things a person cannot act on
//! are kept out: the source locations of Zenoh's errors (a file of a
//! dependency on the machine that built the binary), and the lines
//! [`is_noise`] names.

use std::io::Write;
use tracing::field::{Field, Visit};
use tracing::{Event, Subscriber};
use tracing_subscriber::filter::{EnvFilter, FilterExt};
use tracing_subscriber::fmt::MakeWriter;
use tracing_subscriber::layer::{Context, Filter, SubscriberExt};
use tracing_subscriber::util::SubscriberInitExt;
use tracing_subscriber::Layer;

use crate::zenoh_opts::without_source_paths;

/// The filter without `RUST_LOG`.
pub const DEFAULT_FILTER: &str = "info,zenoh=warn";

/// Zenoh lines that say nothing to the user of these programs:
/// - "Received Data for unknown expr_id": logged at ERROR when a peer's
///   data arrive for a key expression this session has just undeclared,
///   as a refused or stopping client closes while the server publishes;
/// - "Scouting delay elapsed before start conditions are met": the
///   session opened before a `--connect` endpoint answered; the client
///   says what it waits for itself.
pub fn is_noise(target: &str, message: &str) -> bool {
    target.starts_with("zenoh")
        && (message.starts_with("Received Data for unknown expr_id")
            || message.starts_with("Scouting delay elapsed before start conditions"))
}

/// Install the global subscriber writing to `writer`.
pub fn init<W>(writer: W, ansi: bool)
where
    W: for<'a> MakeWriter<'a> + Send + Sync + 'static,
{
    let env = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new(DEFAULT_FILTER));
    let layer = tracing_subscriber::fmt::layer()
        .with_ansi(ansi)
        .with_writer(CleanWriter(writer))
        .with_filter(env.and(NoiseFilter));
    // A second init (a test that runs two mains) keeps the first.
    let _ = tracing_subscriber::registry().with(layer).try_init();
}

/// Drops the events [`is_noise`] names.
struct NoiseFilter;

impl<S: Subscriber> Filter<S> for NoiseFilter {
    fn enabled(&self, _meta: &tracing::Metadata<'_>, _cx: &Context<'_, S>) -> bool {
        true
    }

    fn event_enabled(&self, event: &Event<'_>, _cx: &Context<'_, S>) -> bool {
        let target = event.metadata().target();
        if !target.starts_with("zenoh") {
            return true;
        }
        let mut message = MessageText(String::new());
        event.record(&mut message);
        !is_noise(target, &message.0)
    }
}

/// The `message` field of an event, as text.
struct MessageText(String);

impl Visit for MessageText {
    fn record_debug(&mut self, field: &Field, value: &dyn std::fmt::Debug) {
        if field.name() == "message" {
            self.0 = format!("{value:?}");
        }
    }
    fn record_str(&mut self, field: &Field, value: &str) {
        if field.name() == "message" {
            self.0 = value.to_string();
        }
    }
}

/// The writer with Zenoh's source locations cut out of each line.
struct CleanWriter<W>(W);

impl<'a, W: MakeWriter<'a>> MakeWriter<'a> for CleanWriter<W> {
    type Writer = CleanLine<W::Writer>;
    fn make_writer(&'a self) -> Self::Writer {
        CleanLine(self.0.make_writer())
    }
}

/// One formatted event (the fmt layer writes each in one call).
struct CleanLine<W>(W);

impl<W: Write> Write for CleanLine<W> {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match std::str::from_utf8(buf) {
            Ok(text) if text.contains(".rs:") => {
                self.0.write_all(without_source_paths(text).as_bytes())?;
            }
            _ => self.0.write_all(buf)?,
        }
        Ok(buf.len())
    }
    fn flush(&mut self) -> std::io::Result<()> {
        self.0.flush()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zenohs_close_race_and_scouting_note_are_noise_nothing_else() {
        assert!(is_noise(
            "zenoh::api::session",
            "Received Data for unknown expr_id: 3"
        ));
        assert!(is_noise(
            "zenoh::net::runtime::orchestrator",
            "Scouting delay elapsed before start conditions are met."
        ));
        assert!(!is_noise("zenoh::api::session", "Unable to open listener"));
        assert!(!is_noise(
            "teleop_client::node",
            "Received Data for unknown expr_id: 3"
        ));
    }

    #[test]
    fn a_line_loses_its_source_location_and_keeps_the_rest() {
        let mut out = Vec::new();
        CleanLine(&mut out)
            .write_all(b"WARN zenoh: cannot bind (os error 99) at /r/x/unicast.rs:338.\n")
            .unwrap();
        assert_eq!(
            String::from_utf8(out).unwrap(),
            "WARN zenoh: cannot bind (os error 99).\n"
        );
    }
}
