//! teleop-common: the mathematics and the protocol of the micro-teleoperation
//! system, shared by the simulator, the slave server and the master client.
//!
//! No I/O and no threads live here: every controller is a plain struct with a
//! pure `step`, every time is passed in, so all of it is testable alone.
//! Equation numbers (eq. N) are those of Zareinejad et al. 2009; the corrected
//! forms are in `shared/DESIGN.md`, whose section numbers appear as "DESIGN §N".

pub mod clock;
pub mod config;
pub mod control;
pub mod device;
pub mod hysteresis;
pub mod protocol;
pub mod record;
pub mod safety;
pub mod site;
pub mod stability;
