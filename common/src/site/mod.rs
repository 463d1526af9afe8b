//! One sample of each site, the same code in the offline simulator and on
//! the wire: sensors and the latest received peer state in, the command out.
//!
//! - [`slave`]: SMCPE (DESIGN §4) under the safety supervisor, with the
//!   bounded ramp to the safe position in Hold.
//! - [`master`]: impedance control (DESIGN §2) with the velocity estimate.
//!
//! Neither waits on anything: what arrives from the network is handed in as
//! a value that the caller holds between arrivals (sample-and-hold).

pub mod master;
pub mod slave;
