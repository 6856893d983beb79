//! GPU kernels against their CPU siblings, on whatever adapter exists (lavapipe in CI).
//! A test skips, saying so, only when there is no adapter at all; with
//! `LESV_REQUIRE_GPU=1` (set by .ci/run) a missing adapter fails instead.

use super::GpuFeatures;
use crate::{Budget, SceneIndex, cosines};
use lesv_gpu::adapter_for_test;
use lesv_volume::{FeatureEncoding, Volume, write_random_volume_as};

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
    let Some(gpu) = adapter_for_test("gpu scan") else {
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
