//! Controllers: master impedance control (DESIGN §2), slave SMCPE (DESIGN §4)
//! and the discrete filters both use.

pub mod filter;
