//! Running `cargo build` from a program that cargo itself started (the demo
//! under `cargo run`, the integration tests under `cargo test`).

use std::process::Command;

/// Remove from `cmd` the variables cargo sets for the running program: a
/// build script that watches one (ring watches CARGO_MANIFEST_DIR) would see
/// a change and rebuild half the tree (zenoh included) on every run.
pub fn remove_inherited_cargo_env(cmd: &mut Command) {
    for (k, _) in std::env::vars_os() {
        let k = k.to_string_lossy().into_owned();
        if k.starts_with("CARGO_PKG_")
            || k.starts_with("CARGO_BIN_")
            || matches!(
                k.as_str(),
                "CARGO_MANIFEST_DIR"
                    | "CARGO_MANIFEST_PATH"
                    | "CARGO_CRATE_NAME"
                    | "CARGO_PRIMARY_PACKAGE"
                    | "CARGO_TARGET_TMPDIR"
                    | "OUT_DIR"
            )
        {
            cmd.env_remove(&k);
        }
    }
}
