use super::*;
use crate::image::render_view;
use glam::DVec3;
use lesv_volume::{RootCube, VoxelKey};

/// The octree of the test scene: level-4 leaves are 0.1 m.
const ROOT: RootCube = RootCube {
    origin: DVec3::new(-0.5, -0.5, 0.0),
    root_size: 1.6,
};

/// Level-3 leaves (0.2 m) over [-0.5, 0.7]^2 x [0, 0.4]: training splits them.
fn coarse_keys() -> Vec<VoxelKey> {
    let mut keys = Vec::new();
    for i in 0..6 {
        for j in 0..6 {
            for k in 0..2 {
                keys.push(VoxelKey::new(3, i, j, k).unwrap());
            }
        }
    }
    keys
}

/// The truth at level 4: a checkered floor one voxel thick, and a 0.3 m tall box on it.
fn truth() -> Vec<RenderVoxel> {
    let mut voxels = Vec::new();
    for i in 0..10 {
        for j in 0..10 {
            for k in 0..4 {
                let key = VoxelKey::new(4, i, j, k).unwrap();
                let in_box = (3..6).contains(&i) && (4..7).contains(&j) && k <= 2;
                let solid = k == 0 || in_box;
                let checker = (i + j + k) % 2 == 0;
                let rgb = match (in_box, checker) {
                    (true, true) => [0.9, 0.2, 0.1],
                    (true, false) => [0.6, 0.1, 0.1],
                    (false, true) => [0.9, 0.9, 0.9],
                    (false, false) => [0.2, 0.3, 0.6],
                };
                voxels.push(RenderVoxel {
                    centre: ROOT.centre_f32(key),
                    size: ROOT.voxel_size(4) as f32,
                    density: [if solid { 4.0 } else { -10.0 }; 8],
                    rgb,
                });
            }
        }
    }
    voxels
}

/// Nine views from above, on a 3 x 3 grid: parallax is the only depth cue.
fn frames() -> Vec<Frame> {
    (0..9)
        .map(|n| {
            let (x, y) = ((n % 3) as f64 * 0.4 - 0.4, (n / 3) as f64 * 0.4 - 0.4);
            Frame::looking_down_for_tests(DVec3::new(x, y, 1.6), 48, 48, 40.0)
        })
        .collect()
}

fn targets<'a>(frames: &'a [Frame], images: &'a [Vec<[u8; 3]>]) -> Vec<Target<'a>> {
    frames
        .iter()
        .zip(images)
        .map(|(frame, rgb)| Target {
            frame,
            rgb,
            prior: None,
        })
        .collect()
}

/// A rendering's colours as 8-bit pixels, as training takes them.
fn pixels(colour: &[[f32; 3]]) -> Vec<[u8; 3]> {
    colour
        .iter()
        .map(|c| c.map(|v| (v * 255.0).round().clamp(0.0, 255.0) as u8))
        .collect()
}

fn images(frames: &[Frame]) -> Vec<Vec<[u8; 3]>> {
    let truth = truth();
    frames
        .iter()
        .map(|f| pixels(&render_view(&truth, f, 3, [0.0; 3]).colour))
        .collect()
}

#[test]
fn fitting_views_of_a_box_on_a_floor_recovers_its_depth_and_splits_voxels_where_it_matters() {
    let frames = frames();
    let images = images(&frames);
    let targets = targets(&frames, &images);
    let mut field = Field::new(ROOT, coarse_keys(), 1, crate::field::DENSITY_INIT);
    let options = TrainOptions {
        iterations: 1000,
        patches: 32,
        adapt_every: 100,
        subdivide_share: 0.3,
        // Rays that miss the floor see the background: no surface ends them. The other
        // regularisers are weighed for whole rooms (tests/reconstruction.rs); this checks
        // the photometric fit alone.
        inside_weight: 0.0,
        distortion_weight: 0.0,
        ascending_weight: 0.0,
        ..Default::default()
    };
    let mut statuses = Vec::new();
    let last = train(&mut field, &targets, &options, |s| statuses.push(s)).unwrap();
    assert_eq!(last.iteration, options.iterations);
    assert!(
        last.loss < 0.3 * statuses[0].loss,
        "loss {} -> {}",
        statuses[0].loss,
        last.loss
    );
    // Subdivision reached the finer level, and pruning removed empty voxels.
    let levels: Vec<usize> = (0..8)
        .map(|l| field.keys.iter().filter(|k| k.level == l).count())
        .collect();
    // The centre view's depth where the truth is opaque: within a voxel, mostly.
    let centre = &frames[4];
    let want = render_view(&truth(), centre, 3, [0.0; 3]);
    let got = crate::depth::FieldRenderer::new(&field, &options)
        .depth_map(centre, centre.intrinsics.width);
    let mut errors: Vec<f32> = (0..want.depth.len())
        .filter(|&p| want.transmittance[p] < 0.01 && got.data[p].is_finite())
        .map(|p| (got.data[p] - want.depth[p] / (1.0 - want.transmittance[p])).abs())
        .collect();
    let opaque = want.transmittance.iter().filter(|&&t| t < 0.01).count();
    errors.sort_by(f32::total_cmp);
    let median = errors[errors.len() / 2];
    eprintln!(
        "levels {levels:?}; depth error: median {median:.3} m over {} of {opaque} opaque pixels; loss {} -> {}; PSNR {:.1} dB; {} voxels",
        errors.len(),
        statuses[0].loss,
        last.loss,
        last.psnr,
        field.len()
    );
    let split = field.keys.iter().filter(|k| k.level > 3).count();
    assert!(
        split as f32 > 0.9 * field.len() as f32,
        "few voxels were split: {levels:?}"
    );
    assert!(last.psnr > 25.0, "PSNR {}", last.psnr);
    assert!(
        errors.len() as f32 > 0.9 * opaque as f32,
        "{} of {opaque} pixels have a depth",
        errors.len()
    );
    assert!(median < 0.03, "median depth error {median} m");
}

#[test]
fn training_resumed_at_an_adaptation_continues_exactly() {
    let frames = frames();
    let images = images(&frames);
    let targets = targets(&frames, &images);
    let options = TrainOptions {
        iterations: 60,
        patches: 8,
        adapt_every: 20,
        subdivide_share: 0.3,
        // Rays that miss the floor see the background: no surface ends them.
        inside_weight: 0.0,
        ..Default::default()
    };
    let start = Field::new(ROOT, coarse_keys(), 1, crate::field::DENSITY_INIT);
    let mut whole = start.clone();
    train(&mut whole, &targets, &options, |_| {});
    // Stop after 40 iterations (an adaptation), keep only the field, start again.
    let mut first = Trainer::new(start, &targets, options.clone(), 0);
    while first.iteration() < 40 {
        first.step().unwrap();
    }
    assert!(first.at_adaptation());
    let checkpoint = first.into_field();
    let mut second = Trainer::new(checkpoint, &targets, options, 40);
    while !second.is_done() {
        second.step().unwrap();
    }
    assert_eq!(second.into_field(), whole);
}

#[test]
fn the_ssim_gradient_matches_finite_differences() {
    let x: Vec<f32> = (0..16).map(|i| 0.3 + 0.04 * ((i * 7) % 5) as f32).collect();
    let y: Vec<f32> = (0..16).map(|i| 0.5 + 0.03 * ((i * 3) % 7) as f32).collect();
    let (s, grad) = ssim_with_grad(&x, &y);
    assert!(s < 1.0 && s > -1.0);
    assert!((ssim_with_grad(&y, &y).0 - 1.0).abs() < 1e-9);
    for i in 0..16 {
        let h = 1e-3;
        let (mut plus, mut minus) = (x.clone(), x.clone());
        plus[i] += h;
        minus[i] -= h;
        let fd = (ssim_with_grad(&plus, &y).0 - ssim_with_grad(&minus, &y).0) / (2.0 * h as f64);
        assert!(
            (fd - grad[i]).abs() < 1e-3 * fd.abs().max(1e-2),
            "{i}: {fd} vs {}",
            grad[i]
        );
    }
}

/// The box on a floor that fills every view below, all in one flat grey: colour says
/// nothing about depth.
fn textureless() -> Vec<RenderVoxel> {
    let mut voxels = Vec::new();
    for i in 0..16 {
        for j in 0..16 {
            for k in 0..4 {
                let key = VoxelKey::new(4, i, j, k).unwrap();
                let in_box = (6..10).contains(&i) && (6..10).contains(&j) && k <= 2;
                voxels.push(RenderVoxel {
                    centre: ROOT.centre_f32(key),
                    size: ROOT.voxel_size(4) as f32,
                    density: [if k == 0 || in_box { 4.0 } else { -10.0 }; 8],
                    rgb: [0.5; 3],
                });
            }
        }
    }
    voxels
}

#[test]
fn a_monocular_prior_places_surfaces_that_colour_cannot() {
    // Nine narrow views from above, every ray ending on the floor or the box.
    let frames: Vec<Frame> = (0..9)
        .map(|n| {
            let (x, y) = ((n % 3) as f64 * 0.2 + 0.1, (n / 3) as f64 * 0.2 + 0.1);
            Frame::looking_down_for_tests(DVec3::new(x, y, 1.6), 48, 48, 80.0)
        })
        .collect();
    let grey = textureless();
    let views: Vec<_> = frames
        .iter()
        .map(|f| render_view(&grey, f, 3, [0.0; 3]))
        .collect();
    let images: Vec<Vec<[u8; 3]>> = views.iter().map(|v| pixels(&v.colour)).collect();
    // A monocular model's answer: the true disparity under its own scale and shift per
    // view.
    let priors: Vec<Vec<f32>> = views
        .iter()
        .enumerate()
        .map(|(n, v)| {
            v.depth
                .iter()
                .zip(&v.transmittance)
                .map(|(d, t)| (0.5 + 0.3 * n as f32) * (1.0 - t) / d + 0.2)
                .collect()
        })
        .collect();
    let options = TrainOptions {
        iterations: 800,
        patches: 32,
        adapt_every: 100,
        subdivide_share: 0.3,
        // Without texture, colour is fitted by a faint fog that pruning would tear:
        // this checks where the surfaces go, not which voxels survive.
        prune_until: 0.0,
        depth_prior_weight: 1.0,
        ..Default::default()
    };
    let coarse: Vec<VoxelKey> = (0..8)
        .flat_map(|i| (0..8).flat_map(move |j| (0..2).map(move |k| (i, j, k))))
        .map(|(i, j, k)| VoxelKey::new(3, i, j, k).unwrap())
        .collect();
    let centre = &frames[4];
    let want = &views[4];
    let depth_error = |with_prior: bool| {
        let targets: Vec<Target> = frames
            .iter()
            .zip(images.iter().zip(&priors))
            .map(|(frame, (rgb, prior))| Target {
                frame,
                rgb,
                prior: with_prior.then_some(prior.as_slice()),
            })
            .collect();
        let mut field = Field::new(ROOT, coarse.clone(), 1, -6.0);
        let last = train(&mut field, &targets, &options, |_| {}).unwrap();
        let got = crate::depth::FieldRenderer::new(&field, &options)
            .depth_map(centre, centre.intrinsics.width);
        eprintln!(
            "prior {with_prior}: PSNR {:.1} dB, {} voxels, {} of {} pixels with depth",
            last.psnr,
            field.len(),
            got.data.iter().filter(|d| d.is_finite()).count(),
            got.data.len()
        );
        let mut errors: Vec<f32> = (0..want.depth.len())
            .map(|p| {
                let truth = want.depth[p] / (1.0 - want.transmittance[p]);
                if got.data[p].is_finite() {
                    (got.data[p] - truth).abs()
                } else {
                    truth
                }
            })
            .collect();
        errors.sort_by(f32::total_cmp);
        errors[errors.len() / 2]
    };
    let (without, with) = (depth_error(false), depth_error(true));
    eprintln!("median depth error: {without:.3} m without the prior, {with:.3} m with it");
    assert!(with < 0.4 * without, "{with} vs {without}");
    assert!(with < 0.03, "{with}");
}

#[test]
fn training_through_the_gpu_kernel_follows_the_cpu() {
    let Some(gpu) = lesv_gpu::adapter_for_test("gpu training") else {
        return;
    };
    let frames = frames();
    let images = images(&frames);
    let targets = targets(&frames, &images);
    let options = TrainOptions {
        iterations: 300,
        patches: 32,
        adapt_every: 100,
        subdivide_share: 0.3,
        inside_weight: 0.0,
        ..Default::default()
    };
    let start = Field::new(ROOT, coarse_keys(), 1, crate::field::DENSITY_INIT);
    let run = |kernel: Box<dyn RayKernel>| {
        let mut trainer =
            Trainer::new(start.clone(), &targets, options.clone(), 0).with_kernel(kernel);
        let mut statuses = Vec::new();
        while !trainer.is_done() {
            statuses.push(trainer.step().unwrap());
        }
        (trainer.into_field(), statuses)
    };
    let (cpu, cpu_run) = run(Box::new(CpuKernel));
    let (on_gpu, gpu_run) = run(Box::new(crate::gpu::GpuKernel::new(gpu)));
    // The same rays; rounding apart, the same losses, the same adaptation, the same views.
    assert_eq!(
        cpu.keys, on_gpu.keys,
        "the adaptation split and pruned the same voxels"
    );
    for (i, (c, g)) in cpu_run.iter().zip(&gpu_run).enumerate() {
        assert!(
            (c.psnr - g.psnr).abs() < 0.05,
            "iteration {i}: PSNR {} on the CPU, {} on the GPU",
            c.psnr,
            g.psnr
        );
    }
    let mean = |s: &[TrainStatus]| s.iter().map(|s| s.loss).sum::<f32>() / s.len() as f32;
    let (first, last) = (mean(&cpu_run[..30]), mean(&cpu_run[270..]));
    assert!(
        last < 0.5 * first,
        "training fitted: loss {first}, then {last}"
    );
    for frame in &frames[..3] {
        let (a, b) = (
            render_view(&cpu.render_voxels(), frame, 3, [0.0; 3]),
            render_view(&on_gpu.render_voxels(), frame, 3, [0.0; 3]),
        );
        let diff = a
            .colour
            .iter()
            .zip(&b.colour)
            .map(|(x, y)| (0..3).map(|c| (x[c] - y[c]).abs()).sum::<f32>() / 3.0)
            .sum::<f32>()
            / a.colour.len() as f32;
        assert!(diff < 2e-3, "mean colour difference {diff}");
    }
}
