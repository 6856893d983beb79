//! The GPU ray kernel against the CPU one, on whatever adapter exists (lavapipe in CI).
//! A test skips, saying so, only when there is no adapter at all; with
//! `LESV_REQUIRE_GPU=1` (set by .ci/run) a missing adapter fails instead.

use glam::Vec3;
use lesv_gpu::adapter_for_test;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::GpuKernel;
use crate::kernel::{CpuKernel, RayBatch, RayKernel};
use crate::render::{OutputGrad, Ray, RenderVoxel, clip_near, hits};

/// A 6 x 6 x 6 block of 0.1 m voxels with densities from clear to beyond the alpha clamp,
/// and rays from all around it, some clipped by a near plane.
fn scene(rng: &mut ChaCha8Rng) -> (Vec<RenderVoxel>, RayBatch) {
    let mut voxels = Vec::new();
    for x in 0..6 {
        for y in 0..6 {
            for z in 0..6 {
                voxels.push(RenderVoxel {
                    centre: Vec3::new(x as f32, y as f32, z as f32) * 0.1 + Vec3::splat(0.05),
                    size: 0.1,
                    density: std::array::from_fn(|_| rng.random_range(-6.0..2.5)),
                    rgb: [0.0; 3],
                });
            }
        }
    }
    let mut batch = RayBatch::new();
    let centre = Vec3::splat(0.3);
    for n in 0..700 {
        let origin = centre
            + Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
            .normalize()
                * rng.random_range(0.6..1.5);
        let aim = centre
            + Vec3::new(
                rng.random_range(-0.35..0.35),
                rng.random_range(-0.35..0.35),
                rng.random_range(-0.35..0.35),
            );
        let ray = Ray {
            origin,
            dir: (aim - origin).normalize(),
            depth_scale: rng.random_range(0.8..1.0),
        };
        let mut found = hits(&voxels, 0..voxels.len(), &ray);
        if n % 3 == 0 {
            clip_near(&mut found, 0.7);
        }
        let colours: Vec<[f32; 3]> = found
            .iter()
            .map(|_| std::array::from_fn(|_| rng.random_range(0.0..1.0)))
            .collect();
        batch.push(ray, &found, &colours);
    }
    (voxels, batch)
}

fn grads(rng: &mut ChaCha8Rng, rays: usize) -> Vec<OutputGrad> {
    (0..rays)
        .map(|_| OutputGrad {
            colour: std::array::from_fn(|_| rng.random_range(-1.0..1.0)),
            depth: rng.random_range(-1.0..1.0),
            transmittance: rng.random_range(-1.0..1.0),
            distortion: rng.random_range(0.0..0.5),
            ascending: rng.random_range(0.0..0.5),
        })
        .collect()
}

/// `a` and `b` agree to `abs` plus `rel` of the larger.
fn close(a: f32, b: f32, abs: f32, rel: f32) -> bool {
    (a - b).abs() <= abs + rel * a.abs().max(b.abs())
}

#[test]
fn gpu_rays_equal_cpu_rays_forward_and_backward() {
    let Some(gpu) = adapter_for_test("gpu radiance") else {
        return;
    };
    let mut rng = ChaCha8Rng::seed_from_u64(17);
    let (voxels, batch) = scene(&mut rng);
    let total_hits = batch.hits.len();
    assert!(total_hits > 700 * 5, "{total_hits} hits");
    let output_grads = grads(&mut rng, batch.len());
    let background = [0.2, 0.5, 0.9];
    for (label, kernel) in [
        ("whole", GpuKernel::new(gpu.clone())),
        // A binding limit of 8 KiB splits the batch into dozens of parts.
        (
            "split",
            GpuKernel {
                binding_limit: 8192,
                ..GpuKernel::new(gpu.clone())
            },
        ),
    ] {
        for samples in [1, 2, 3] {
            let cpu = CpuKernel
                .trace(&voxels, &batch, samples, background)
                .unwrap();
            let on_gpu = kernel.trace(&voxels, &batch, samples, background).unwrap();
            let (want, got) = (cpu.forward(), on_gpu.forward());
            assert_eq!(want.outputs.len(), got.outputs.len());
            assert_eq!(want.max_weight.len(), got.max_weight.len());
            let mut medians_differ = 0;
            let mut opaque = 0;
            for (w, g) in want.outputs.iter().zip(&got.outputs) {
                for c in 0..3 {
                    assert!(
                        close(w.colour[c], g.colour[c], 1e-4, 1e-4),
                        "{label} {samples}: {w:?} vs {g:?}"
                    );
                }
                assert!(
                    close(w.depth, g.depth, 1e-4, 1e-4),
                    "{label} {samples}: {w:?} vs {g:?}"
                );
                assert!(
                    close(w.transmittance, g.transmittance, 1e-5, 1e-4),
                    "{w:?} vs {g:?}"
                );
                // The median is the step where T crosses 1/2: a T within rounding of 1/2
                // may cross one step later on one of them.
                if w.median_depth.is_finite() {
                    opaque += 1;
                }
                if !(w.median_depth == g.median_depth
                    || close(w.median_depth, g.median_depth, 1e-5, 1e-5))
                {
                    medians_differ += 1;
                }
            }
            assert!(opaque > 100, "{opaque} rays reach half opacity");
            assert!(
                medians_differ <= 2,
                "{label} {samples}: {medians_differ} medians differ"
            );
            for (w, g) in want.max_weight.iter().zip(&got.max_weight) {
                assert!(close(*w, *g, 1e-5, 1e-4), "max weight {w} vs {g}");
            }
            let want = cpu.backward(&output_grads).unwrap();
            let got = on_gpu.backward(&output_grads).unwrap();
            assert_eq!(want.len(), total_hits);
            assert_eq!(got.len(), total_hits);
            // Both sweep back to front in the same order; they differ by the GPU's exp and
            // fused arithmetic, so each gradient is compared against its ray's largest.
            let mut nonzero = 0;
            for r in 0..batch.len() {
                let range = batch.range(r);
                let scale = want[range.clone()]
                    .iter()
                    .flat_map(|g| g.density.iter().chain(&g.colour))
                    .fold(0.0f32, |m, x| m.max(x.abs()));
                let priority_scale = want[range.clone()]
                    .iter()
                    .fold(0.0f32, |m, g| m.max(g.priority));
                for n in range {
                    let (w, g) = (&want[n], &got[n]);
                    for k in 0..8 {
                        assert!(
                            close(w.density[k], g.density[k], 1e-5 * scale + 1e-7, 1e-4),
                            "{label} {samples}: ray {r} hit {n} corner {k}: {} vs {}",
                            w.density[k],
                            g.density[k]
                        );
                        nonzero += (w.density[k].abs() > 1e-3) as usize;
                    }
                    for c in 0..3 {
                        assert!(
                            close(w.colour[c], g.colour[c], 1e-6, 1e-4),
                            "{w:?} vs {g:?}"
                        );
                    }
                    assert!(
                        close(w.priority, g.priority, 1e-5 * priority_scale + 1e-7, 1e-4),
                        "{label} {samples}: priority {} vs {}",
                        w.priority,
                        g.priority
                    );
                }
            }
            assert!(
                nonzero > total_hits,
                "{nonzero} non-trivial corner gradients"
            );
        }
    }
}

#[test]
fn malformed_batches_are_refused_by_both_kernels() {
    let voxels = vec![
        RenderVoxel {
            centre: Vec3::ZERO,
            size: 1.0,
            density: [0.0; 8],
            rgb: [0.0; 3],
        };
        2
    ];
    let ray = Ray {
        origin: Vec3::new(-2.0, 0.0, 0.0),
        dir: Vec3::X,
        depth_scale: 1.0,
    };
    let mut batch = RayBatch::new();
    batch.push(ray, &hits(&voxels, 0..2, &ray), &[[0.0; 3]; 2]);
    let mut hostile = batch.clone();
    hostile.hits[1].voxel = 9;
    let mut short = batch.clone();
    short.offsets[1] = 5;
    let mut kernels: Vec<Box<dyn RayKernel>> = vec![Box::new(CpuKernel)];
    if let Some(gpu) = adapter_for_test("gpu radiance refusals") {
        kernels.push(Box::new(GpuKernel::new(gpu)));
    }
    for kernel in &kernels {
        for (bad, why) in [(&hostile, "does not exist"), (&short, "rise to the number")] {
            let err = kernel
                .trace(&voxels, bad, 2, [0.0; 3])
                .err()
                .unwrap()
                .to_string();
            assert!(err.contains(why), "{}: {err}", kernel.name());
        }
        let traced = kernel.trace(&voxels, &batch, 2, [0.0; 3]).unwrap();
        assert_eq!(traced.forward().outputs.len(), 1);
        let err = traced.backward(&[]).unwrap_err().to_string();
        assert!(err.contains("0 output gradients for 1 rays"), "{err}");
        // An empty batch is no work, not an error.
        let empty = RayBatch::new();
        assert!(
            kernel
                .trace(&voxels, &empty, 2, [0.0; 3])
                .unwrap()
                .forward()
                .outputs
                .is_empty()
        );
    }
}
