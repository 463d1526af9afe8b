//! teleop-common: the mathematics and the protocol of the micro-teleoperation
//! system, shared by the simulator, the slave server and the master client.
//!
//! No I/O and no threads live here: every controller is a plain struct with a
//! pure `step`, every time is passed in, so all of it is testable alone.
//! Equation numbers (eq. N) are those of Zareinejad et al., "Development of a
//! piezo-actuated micro-teleoperation system for cell manipulation", Int J
//! Med Robotics Comput Assist Surg 2009; 5: 66-76. The forms the code runs,
//! their units and the corrections to the paper are in `docs/DESIGN.md` at
//! the repository's root: a comment "DESIGN §N" means section N of that file.

pub mod clock;
pub mod config;
pub mod control;
pub mod device;
pub mod fmt;
pub mod hysteresis;
pub mod protocol;
pub mod record;
pub mod report;
pub mod safety;
pub mod site;
pub mod stability;
