//! One sample of each site, the same code in the offline simulator and on
//! the wire: sensors and the latest received peer state in, the command out.
//!
//! - [`slave`]: the slave's lifecycle (conditioning, parking, engaged,
//!   Hold, shutdown): SMCPE (DESIGN §4) under the safety supervisor, on the
//!   master's reference or the site's own bounded [`ramp`].
//! - [`figures`]: the session figures (tracking, peaks, holds), accumulated
//!   sample by sample, the same live and offline.
//! - [`master`]: impedance control (DESIGN §2) with the velocity estimate.
//! - [`stream_watch`]: the master's watchdog on the slave stream (DESIGN
//!   §10): the link gain that fades the force out of a silent link.
//!
//! Neither waits on anything: what arrives from the network is handed in as
//! a value that the caller holds between arrivals (sample-and-hold).

pub mod figures;
pub mod master;
pub mod ramp;
pub mod slave;
pub mod stream_watch;
