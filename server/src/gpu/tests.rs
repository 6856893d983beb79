//! GPU kernels against their CPU siblings, on whatever adapter exists (lavapipe in CI).
//! A test skips, saying so, only when there is no adapter at all; with
//! `LESV_REQUIRE_GPU=1` (set by .ci/run) a missing adapter fails instead.

use super::*;
use crate::fusion::{FusionOptions, fuse};
use crate::query::{Budget, SceneIndex, cosines};
use crate::scene_io::read_scene;
use crate::synthetic::{self, SyntheticOptions};
use crate::volume::{FeatureEncoding, Volume, write_random_volume_as};

fn gpu_or_skip(test: &str) -> Option<Arc<Gpu>> {
    match Gpu::shared() {
        Ok(gpu) => {
            eprintln!("{test}: on {}", gpu.name());
            Some(gpu)
        }
        Err(GpuError::NoAdapter) if std::env::var("LESV_REQUIRE_GPU").as_deref() != Ok("1") => {
            eprintln!("{test}: SKIPPED, no GPU adapter exists on this machine (not even lavapipe)");
            None
        }
        Err(e) => panic!("{test}: {e}"),
    }
}

fn unit_rows(count: usize, dim: usize, seed: usize) -> Vec<Vec<f32>> {
    (0..count)
        .map(|j| {
            let row: Vec<f32> = (0..dim)
                .map(|i| (((i + 3) * (j + seed + 7) * 7919) % 101) as f32 / 50.0 - 1.0)
                .collect();
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
            row.iter().map(|v| v / norm).collect()
        })
        .collect()
}

#[test]
fn gpu_scan_equals_the_cpu_scan_for_f16_and_int8_and_split_segments() {
    let Some(gpu) = gpu_or_skip("gpu scan") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for (dim, encoding) in [
        (64, FeatureEncoding::F16),
        (19, FeatureEncoding::F16),
        (64, FeatureEncoding::Int8),
        (21, FeatureEncoding::Int8),
    ] {
        let id = format!("v{dim}{encoding}");
        write_random_volume_as(dir.path(), &id, 5000, dim, 1700, 3, encoding).unwrap();
        let index = SceneIndex::build(Volume::open(&dir.path().join(&id)).unwrap());
        let parts = index.volume().feature_rows();
        // 9 queries: two dispatches (8 + 1).
        let queries = unit_rows(9, dim, dim);
        // The exact f32-query reference (the CPU's int8 kernel may quantise the query).
        let cpu: Vec<f32> = (0..index.volume().voxel_count())
            .flat_map(|g| {
                let row = index.feature(g);
                queries
                    .iter()
                    .map(move |q| row.iter().zip(q).map(|(a, b)| a * b).sum::<f32>())
                    .collect::<Vec<_>>()
            })
            .collect();
        if encoding == FeatureEncoding::F16 {
            let kernel = cosines(&index, &queries, &Budget::unlimited()).unwrap();
            assert!(kernel.iter().zip(&cpu).all(|(a, b)| (a - b).abs() < 1e-4));
        }
        for segment_bytes in [gpu.max_binding_bytes(), 64 * 1024] {
            let features = GpuFeatures::upload_split(gpu.clone(), &parts, segment_bytes).unwrap();
            assert_eq!(features.voxel_count(), 5000);
            let got = features.dots(&queries).unwrap();
            assert_eq!(got.len(), cpu.len());
            let worst = got
                .iter()
                .zip(&cpu)
                .map(|(a, b)| (a - b).abs())
                .fold(0f32, f32::max);
            eprintln!(
                "D={dim} {encoding} segments {} max diff {worst}",
                features.segment_count()
            );
            assert!(
                worst < 1e-4,
                "D={dim} {encoding}, segments of {segment_bytes} B: max |gpu - cpu| = {worst}"
            );
        }
    }
}

#[test]
fn gpu_fusion_equals_cpu_fusion_on_the_synthetic_room() {
    let Some(_gpu) = gpu_or_skip("gpu fusion") else {
        return;
    };
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 10,
            gt_density: 50.0,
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
        let report = fuse(&scene, data.path(), id, &options, &|_| {}).unwrap();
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

#[test]
fn devices_parse_and_cpu_resolves_to_none() {
    assert_eq!("GPU".parse::<ComputeDevice>(), Ok(ComputeDevice::Gpu));
    assert!(
        "tpu"
            .parse::<ComputeDevice>()
            .unwrap_err()
            .contains("auto, cpu or gpu")
    );
    assert!(ComputeDevice::Cpu.resolve().unwrap().is_none());
    // Auto never picks a software adapter.
    if let Some(gpu) = ComputeDevice::Auto.resolve().unwrap() {
        assert!(!gpu.is_software());
    }
}
