//! teleop-client: the master site. The binary (`main.rs`) is a thin wrapper
//! around [`node::run`]; the pieces are here so that they are tested alone
//! and reused (the terminal dashboard will build on them):
//! - [`cli`]: the command line;
//! - [`script`]: scripted trajectory files (`--script`);
//! - [`master_loop`]: the loop body;
//! - [`node`]: the Zenoh side around the loop thread, and the exit summary;
//! - [`status_line`]: the periodic status line.
pub mod cli;
pub mod master_loop;
pub mod node;
pub mod script;
pub mod status_line;
