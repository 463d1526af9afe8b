//! teleop-client: the master site. The binary (`main.rs`) is a thin wrapper
//! around [`node::run`]; the pieces are here so that they are tested alone:
//! - [`cli`]: the command line;
//! - [`drivers`]: the master devices, chosen at start with `--driver NAME`
//!   (`sim`: the simulated handle and hand of teleop-world);
//! - [`script`]: scripted trajectory files (`--script`);
//! - [`hand`]: operator inputs (the simulated hand's task, or `--keyboard`);
//! - [`master_loop`]: the loop body;
//! - [`node`]: the wiring of the process: the Zenoh side around the loop thread;
//! - [`handshake`]: probes, the handshake request and the tolerated delay;
//! - [`session`]: the running session (dashboard or status line, status
//!   JSON, operator commands);
//! - [`summary`]: the exit summary (types, exit status, text);
//! - [`dashboard`]: the live terminal dashboard and its keys;
//! - [`status_line`]: the periodic status line (when not on a terminal);
//! - [`logs`]: log lines to stderr, or to the dashboard while it runs.
//!
//! "DESIGN §N" in these docs means section N of `docs/DESIGN.md` at the
//! repository's root.
pub mod cli;
pub mod dashboard;
pub mod drivers;
pub mod hand;
pub mod handshake;
pub mod join;
pub mod logs;
pub mod master_loop;
pub mod node;
pub mod script;
pub mod session;
pub mod status_line;
pub mod summary;
