//! GPU kernels against their CPU siblings, on whatever adapter exists (lavapipe in CI).
//! A test skips, saying so, only when there is no adapter at all; with
//! `LESV_REQUIRE_GPU=1` (set by .ci/run) a missing adapter fails instead.

use crate::{FusionOptions, fuse};
use lesv_gpu::{ComputeDevice, adapter_for_test};
use lesv_query::SceneIndex;
use lesv_scene::read_scene;
use lesv_synthetic::{self as synthetic, SyntheticOptions};
use lesv_volume::Volume;

#[test]
fn gpu_fusion_equals_cpu_fusion_on_the_synthetic_room() {
    let Some(_gpu) = adapter_for_test("gpu fusion") else {
        return;
    };
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 10,
            gt_density: 50.0,
            // Each view's depth off by its own scale: the fitted scales differ from 1, so
            // the kernel's scaled depth and edge-aware taps are checked too.
            depth_faults: synthetic::DepthFaults {
                scale_error: 0.03,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap();
    let scene = read_scene(scene_dir.path()).unwrap();
    let run = |id: &str, device: ComputeDevice| {
        let options = FusionOptions {
            batch_voxels: 6000,
            device,
            ..Default::default()
        };
        let report = fuse(&scene, data.path(), id, &options, None, &|_| {}).unwrap();
        (report, Volume::open(&data.path().join(id)).unwrap())
    };
    let (cpu_report, cpu) = run("cpu", ComputeDevice::Cpu);
    let (gpu_report, gpu) = run("gpu", ComputeDevice::Gpu);
    assert_eq!(cpu_report.device, "cpu");
    assert_ne!(gpu_report.device, "cpu");
    assert!(cpu.shards().len() > 1, "several batches");
    // Projection runs in f32 on the GPU and f64 on the CPU: a sample whose pixel lies on
    // a raster boundary may land one pixel over, so a few voxels may differ in detail.
    let samples = (cpu_report.samples as f64, gpu_report.samples as f64);
    assert!(
        (samples.0 - samples.1).abs() <= samples.0 * 1e-3,
        "samples {samples:?}"
    );
    let (mut voxels, mut close) = (0usize, 0usize);
    let cpu_keys: Vec<u64> = cpu
        .shards()
        .iter()
        .flat_map(|s| s.keys().to_vec())
        .collect();
    let gpu_keys: Vec<u64> = gpu
        .shards()
        .iter()
        .flat_map(|s| s.keys().to_vec())
        .collect();
    let shared = cpu_keys
        .iter()
        .filter(|k| gpu_keys.binary_search(k).is_ok())
        .count();
    assert!(
        shared as f64 >= cpu_keys.len() as f64 * 0.999,
        "{shared} of {} voxels in both",
        cpu_keys.len()
    );
    let gpu_index = SceneIndex::build(gpu);
    let cpu_index = SceneIndex::build(cpu);
    for (g, key) in cpu_keys.iter().enumerate() {
        let Ok(h) = gpu_keys.binary_search(key) else {
            continue;
        };
        voxels += 1;
        let (a, b) = (cpu_index.feature(g), gpu_index.feature(h));
        // f16 storage: half an ulp at 1 is 2.4e-4; allow a few.
        if a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 2e-3) {
            close += 1;
        }
    }
    eprintln!("{close} of {voxels} voxels agree to f16 tolerance; samples {samples:?}");
    assert!(
        close as f64 >= voxels as f64 * 0.999,
        "{close} of {voxels} voxels agree to f16 tolerance"
    );
}
