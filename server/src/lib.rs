//! teleop-server: the slave site. The binary is a thin wrapper around
//! [`node::run`]; the pieces are here so that they are tested alone:
//! - [`model`]: the hysteresis model (a file, or identified from the simulated stage);
//! - [`handshake`]: the pure Accept/Refuse decision (version, scaling, Llewellyn);
//! - [`slave_loop`]: the 10 kHz loop body (parking, sessions, Hold, shutdown ramp).
pub mod handshake;
pub mod model;
pub mod slave_loop;
