//! teleop-sim: the offline experiments on virtual time (driving the
//! simulated world of teleop-world through the same device traits and site
//! code as the live processes), and the tools: identification, stability
//! check, termination lab, plots, the delay relay and the loopback demo.
//!
//! "DESIGN §N" in these docs means section N of `docs/DESIGN.md` at the
//! repository's root.

pub mod cargo_env;
pub mod plot;
pub mod record;
pub mod relay;
pub mod runner;
pub mod terminations;
pub mod transparency;
