//! Render benchmark: `cargo bench -p lesv-server --bench render`.
//!
//! Milliseconds per megapixel of `lesv_render::SceneRenderer` (what the Render RPC runs
//! per band), on the synthetic room fused two ways, measured in this run:
//! - with depth (`lesv demo-scene`): the voxels' fused surface (TSDF);
//! - with depth withheld and a short reconstruction (`--no-depth`, 500 iterations): the
//!   volume's radiance columns, composited front to back.
//!
//! Each renders frame 0 at its own size and at 1024 x 768, colour and depth alone and
//! with a score layer and a label layer, best of 3; the renderer's one-time set-up (the
//! octree index) is timed too.

use std::time::Instant;

use lesv_render::{Camera, SceneRenderer, VoxelLayers};
use lesv_volume::Volume;

mod common;

use common::lesv;

fn best_of(runs: usize, mut f: impl FnMut()) -> f64 {
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn bench(name: &str, scene: &std::path::Path, volume: &std::path::Path) {
    let volume = Volume::open(volume).unwrap();
    let n = volume.voxel_count();
    let mut renderer = None;
    let setup = best_of(1, || renderer = Some(SceneRenderer::new(&volume)));
    let renderer = renderer.unwrap();
    println!(
        "{name}: {n} voxels, geometry {}, set-up {:.1} ms",
        renderer.geometry().name(),
        setup * 1e3
    );
    let frame = &lesv_scene::read_scene(scene).unwrap().frames[0];
    let native = Camera::new(frame.intrinsics, frame.cam_to_world).unwrap();
    let scores: Vec<f32> = (0..n).map(|v| (v % 97) as f32 / 97.0).collect();
    let labels: Vec<i32> = (0..n).map(|v| (v % 12) as i32).collect();
    let layered = VoxelLayers {
        scores: Some(&scores),
        labels: Some(&labels),
        visible: None,
    };
    for camera in [native, native.resized(1024, 768).unwrap()] {
        let mp = camera.width() as f64 * camera.height() as f64 / 1e6;
        for (what, layers) in [
            ("colour + depth", VoxelLayers::default()),
            ("+ scores + labels", layered),
        ] {
            let s = best_of(3, || {
                renderer.render(&camera, &layers).unwrap();
            });
            println!(
                "  {} x {} {what:<18} {:8.1} ms  {:7.1} ms/MP",
                camera.width(),
                camera.height(),
                s * 1e3,
                s * 1e3 / mp
            );
        }
    }
}

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    let (scene, data) = (tmp.path().join("room"), tmp.path().join("data"));
    let (s, d) = (scene.to_str().unwrap(), data.to_str().unwrap());
    lesv(&["demo-scene", "--out", s]);
    lesv(&["fuse", s, "--data", d, "--scene-id", "room"]);
    let free = tmp.path().join("free");
    let f = free.to_str().unwrap();
    lesv(&[
        "demo-scene",
        "--out",
        f,
        "--no-depth",
        "--frames",
        "48",
        "--width",
        "160",
        "--height",
        "120",
    ]);
    lesv(&[
        "fuse",
        f,
        "--data",
        d,
        "--scene-id",
        "free",
        "--iterations",
        "500",
        "--device",
        "cpu",
    ]);
    println!("render, on {} threads", rayon::current_num_threads());
    bench("room, depth given", &scene, &data.join("scenes/room"));
    bench("room, reconstructed", &free, &data.join("scenes/free"));
}
