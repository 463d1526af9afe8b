//! teleop-server: the slave site. The binary (`main.rs`) is a thin wrapper
//! around [`node::run`]; the pieces are here so that they are tested alone
//! and reused:
//! - [`cli`]: the command line;
//! - [`drivers`]: the stage drivers, chosen at start with `--driver NAME`
//!   (`sim`: the simulated stage of teleop-world);
//! - [`model`]: the hysteresis model (a file, or identified by the driver at start);
//! - [`slave_loop`]: the loop body (parking, sessions, Hold, shutdown ramp);
//! - [`node`]: the wiring of the process: the Zenoh side around the loop thread;
//! - [`shared`]: the state the server's tasks share;
//! - [`handshake_task`]: the queryables (handshakes, probes, operator
//!   commands) and the clients' liveliness;
//! - [`monitor`]: parking, state logs, the status view and the status JSON;
//! - [`summary`]: the exit summary (types, building, text);
//! - [`status_view`]: the compact status view on stderr (live or plain lines).
//!
//! "DESIGN §N" in these docs means section N of `docs/DESIGN.md` at the
//! repository's root.
pub mod cli;
pub mod drivers;
pub mod handshake_task;
pub mod model;
pub mod monitor;
pub mod node;
pub mod shared;
pub mod slave_loop;
pub mod status_view;
pub mod summary;
