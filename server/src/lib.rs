//! teleop-server: the slave site. The binary (`main.rs`) is a thin wrapper
//! around [`node::run`]; the pieces are here so that they are tested alone
//! and reused:
//! - [`cli`]: the command line;
//! - [`model`]: the hysteresis model (a file, or identified from the simulated stage);
//! - [`slave_loop`]: the loop body (parking, sessions, Hold, shutdown ramp);
//! - [`node`]: the Zenoh side around the loop thread, and the exit summary;
//! - [`status_view`]: the compact status view on stderr (live or plain lines);
//! - [`world`]: the simulated world's parameters from the config.
//!
//! "DESIGN §N" in these docs means section N of `docs/DESIGN.md` at the
//! repository's root.
pub mod cli;
pub mod model;
pub mod node;
pub mod slave_loop;
pub mod status_view;
pub mod world;
