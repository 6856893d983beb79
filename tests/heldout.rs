//! The held-out accuracy suite (`scripts/heldout.py`) runs end to end on one scene, and its
//! plain numpy implementation of the method agrees with lesv run as the plain method
//! (one level, no confidence): two implementations written apart, one number.
//!
//! Needs `.tools/venv` with numpy and Pillow (`scripts/setup-tools`); without it the test
//! says so and skips, unless `LESV_REQUIRE_PYTHON=1` (CI) makes that a failure.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::LESV;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

#[test]
fn the_plain_numpy_method_and_lesv_as_the_plain_method_score_alike() {
    let python = repo().join(".tools/venv/bin/python");
    let ready = python.exists()
        && Command::new(&python)
            .args(["-c", "import numpy, PIL"])
            .status()
            .is_ok_and(|s| s.success());
    if !ready {
        assert!(
            std::env::var_os("LESV_REQUIRE_PYTHON").is_none(),
            "LESV_REQUIRE_PYTHON is set but {} cannot import numpy and PIL: run scripts/setup-tools",
            python.display()
        );
        eprintln!("skipped: no {} with numpy and Pillow", python.display());
        return;
    }
    let work = tempfile::tempdir().unwrap();
    let scores = work.path().join("scores.json");
    let run = Command::new(&python)
        .arg(repo().join("scripts/heldout.py"))
        .args(["--kinds", "cluttered", "--seeds", "1", "--configs"])
        .args(["lesv-plain,full", "--lesv", LESV, "--work"])
        .arg(work.path())
        .arg("--json")
        .arg(&scores)
        .env("XDG_RUNTIME_DIR", std::env::temp_dir())
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(
        run.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    // The table has the scene's row.
    assert!(stdout.contains("| cluttered | 1 |"), "{stdout}");
    let rows: serde_json::Value = serde_json::from_slice(&std::fs::read(&scores).unwrap()).unwrap();
    let row = &rows[0];
    let miou = |config: &str| row[config]["miou"].as_f64().unwrap();
    let (plain, lesv_plain, full) = (miou("plain"), miou("lesv-plain"), miou("full"));
    // Both implementations label the scene well, and within 2 points of each other
    // (their voxels differ only by the grid's origin).
    assert!(plain > 0.6 && lesv_plain > 0.6, "{row}");
    assert!((plain - lesv_plain).abs() < 0.02, "{row}");
    // The same voxel size, so voxel counts of one order: the plain method keeps every
    // cell a depth pixel lands in, lesv the cells of the samples it plans with (about
    // 0.7 of those here).
    let voxels = |config: &str| row[config]["voxels"].as_f64().unwrap();
    let ratio = voxels("plain") / voxels("lesv-plain");
    assert!((0.5..2.0).contains(&ratio), "{row}");
    assert!(full > 0.6, "{row}");
}
