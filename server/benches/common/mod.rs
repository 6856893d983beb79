//! Helpers shared by the benchmarks that drive the real `lesv` binary.

use std::process::Command;

pub const LESV: &str = env!("CARGO_BIN_EXE_lesv");

/// Runs `lesv args`, panicking with its stderr when it fails; returns its stdout.
pub fn lesv(args: &[&str]) -> String {
    let out = Command::new(LESV)
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run lesv");
    assert!(
        out.status.success(),
        "lesv {args:?}: {}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}
