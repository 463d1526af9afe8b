//! teleop-net: the wire side shared by the server and the client.
//!
//! - [`zenoh_opts`]: command-line Zenoh options and session opening;
//! - [`handoff`]: lock-free latest-value slot and queue between a loop
//!   thread and the async side;
//! - [`rt_loop`]: the periodic loop runner for the 10 kHz loop threads;
//! - [`session_keys`]: fresh session keys and the keys of the current and
//!   the previous session, shared by a site's publisher and subscriber;
//! - [`pubsub`]: state/status publishers and subscribers, liveliness;
//! - [`query`]: typed request/reply (handshake, round-trip probes);
//! - [`reach`]: whether a peer can be reached, progress lines while waiting;
//! - [`record`]: CSV recorder that never blocks the loop;
//! - [`config_file`]: the control config from a file or a preset, with overrides;
//! - [`clock`]: the monotonic clock the loop and the callbacks share;
//! - [`logging`]: the log set-up of the three programs (no Zenoh noise);
//! - [`summary_text`]: the loop and link lines of both sides' text summaries;
//! - [`alloc_count`]: the counting allocator of the no-allocation tests.
//!
//! Messages, keys and the codec are in `teleop_common::protocol`.
//!
//! "DESIGN §N" in these docs means section N of `docs/DESIGN.md` at the
//! repository's root.

pub mod alloc_count;
pub mod clock;
pub mod config_file;
pub mod handoff;
pub mod logging;
pub mod pubsub;
pub mod query;
pub mod reach;
pub mod record;
pub mod rt_loop;
pub mod session_keys;
pub mod summary_text;
pub mod zenoh_opts;

pub use clock::MonotonicClock;

/// The exit status an error calls for: an [`ExitError`] in its chain
/// says which (bad input, no peer); anything else is a run-time failure.
///
/// [`ExitError`]: teleop_common::report::ExitError
pub fn exit_code_of(e: &anyhow::Error) -> i32 {
    e.chain()
        .find_map(|c| c.downcast_ref::<teleop_common::report::ExitError>())
        .map_or(teleop_common::report::exit::FAILURE, |x| x.code)
}
pub use zenoh_opts::{open_session, ZenohArgs, ZenohMode};
