//! Configurations more than one test file checks.

use teleop_common::config::Config;

/// `loopback`'s operator feel with the ideal two-port of a lighter, softer
/// slave (m̄s = 0.8 kg, b̄s = 220 N s/m, k̄s = 1500 N/m), kf = 100, no Fp
/// and a 32 Hz force filter: it passes the ideal check at 30 ms alone, not
/// at 15 ms (tests/stability.rs has the two-port, tests/handshake.rs the
/// refusal).
pub fn passes_at_t_not_below() -> Config {
    Config::preset("loopback")
        .unwrap()
        .with_overrides(&[
            "slave.desired.mass=0.8".into(),
            "scaling.force=100".into(),
            "filters.position.order=0".into(),
            "slave.desired.damping=220".into(),
            "slave.desired.stiffness=1500".into(),
            "filters.force.cutoff_hz=32".into(),
        ])
        .unwrap()
}
