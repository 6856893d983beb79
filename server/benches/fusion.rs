//! Fusion benchmark: `cargo bench -p lesv-server --bench fusion`.
//!
//! Fuses the synthetic room at 1x and about 8x the voxels (the same room from 96 frames
//! of 384 x 288 at a voxel edge 1/sqrt(8) as long) with the real `lesv fuse` binary, and
//! prints, measured in this run: voxel-view samples per second, wall time per stage, and
//! peak RSS, with the 8x / 1x ratios.

mod common;

use common::lesv;

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    let small = tmp.path().join("small");
    let large = tmp.path().join("large");
    eprintln!("building the scenes ...");
    lesv(&["demo-scene", "--out", small.to_str().unwrap()]);
    lesv(&[
        "demo-scene",
        "--out",
        large.to_str().unwrap(),
        "--frames",
        "96",
        "--width",
        "384",
        "--height",
        "288",
    ]);
    let data = tmp.path().join("data");
    let run = |scene: &std::path::Path, id: &str, voxel: &str| -> serde_json::Value {
        eprintln!("fusing {id} ...");
        let out = lesv(&[
            "fuse",
            scene.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--scene-id",
            id,
            "--voxel-size",
            voxel,
            "--json",
        ]);
        serde_json::from_str(&out).unwrap()
    };
    let base = 0.026f64;
    let one = run(&small, "x1", &base.to_string());
    let eight = run(&large, "x8", &format!("{:.4}", base / 8f64.sqrt()));
    let n = |r: &serde_json::Value, k: &str| r[k].as_f64().unwrap();
    println!("fusion of the synthetic room (D = 64), this machine, one run:");
    println!("{:>26} {:>14} {:>14} {:>8}", "", "1x", "8x", "8x/1x");
    let row = |name: &str, a: f64, b: f64, unit: &str| {
        println!(
            "{name:>26} {:>11.3}{unit:>3} {:>11.3}{unit:>3} {:>8.2}",
            a,
            b,
            b / a
        );
    };
    row(
        "voxels",
        n(&one, "voxel_count") / 1e6,
        n(&eight, "voxel_count") / 1e6,
        "M",
    );
    row(
        "voxel-view samples",
        n(&one, "samples") / 1e6,
        n(&eight, "samples") / 1e6,
        "M",
    );
    row("wall time", n(&one, "seconds"), n(&eight, "seconds"), "s");
    let stage = |r: &serde_json::Value, name: &str| {
        r["stage_seconds"]
            .as_array()
            .unwrap()
            .iter()
            .find(|s| s[0] == name)
            .map_or(0.0, |s| s[1].as_f64().unwrap())
    };
    let fusing = |r: &serde_json::Value| stage(r, "fusing");
    row(
        "samples / s (fusing)",
        n(&one, "samples") / fusing(&one) / 1e6,
        n(&eight, "samples") / fusing(&eight) / 1e6,
        "M",
    );
    for s in one["stage_seconds"].as_array().unwrap() {
        let name = s[0].as_str().unwrap();
        row(
            &format!("stage: {name}"),
            stage(&one, name),
            stage(&eight, name),
            "s",
        );
    }
    row(
        "peak RSS",
        n(&one, "peak_rss_bytes") / 1048576.0,
        n(&eight, "peak_rss_bytes") / 1048576.0,
        "MiB",
    );
    for (name, r) in [("1x", &one), ("8x", &eight)] {
        let g = &r["geometry"];
        println!(
            "{name}: TSDF corners {:?}, mesh {} triangles, {} holes",
            g["corners"], g["mesh_triangles"], g["mesh_boundary"]["holes"]
        );
    }
}
