//! teleop-sim: the simulated world (piezo stage truth, cell, master motor,
//! operator's hand) behind the same device interfaces as real hardware, the
//! offline experiments on virtual time, and the tools (identification,
//! stability check, plots, the loopback demo).

pub mod cargo_env;
pub mod plot;
pub mod record;
pub mod relay;
pub mod runner;
pub mod transparency;
pub mod world;
