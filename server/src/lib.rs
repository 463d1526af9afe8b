//! teleop-server: the slave site. The binary (`main.rs`) is a thin wrapper
//! around [`node::run`]; the pieces are here so that they are tested alone
//! and reused:
//! - [`cli`]: the command line;
//! - [`drivers`]: the stage drivers, chosen at start with `--driver NAME`
//!   (`sim`: the simulated stage of teleop-world);
//! - [`model`]: the hysteresis model (a file, or identified by the driver at start);
//! - [`handshake`]: the pure Accept/Refuse decision (version, scaling, Llewellyn);
//! - [`slave_loop`]: the loop body (parking, sessions, Hold, shutdown ramp);
//! - [`node`]: the Zenoh side around the loop thread, and the exit summary;
//! - [`status_view`]: the compact status view on stderr (live or plain lines).
pub mod cli;
pub mod drivers;
pub mod handshake;
pub mod model;
pub mod node;
pub mod slave_loop;
pub mod status_view;
