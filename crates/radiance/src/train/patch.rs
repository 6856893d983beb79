//! One patch of an iteration: its rays, and the loss over what they rendered (photometric,
//! D-SSIM, inside, and the priors), as output gradients for the ray kernel's backward
//! pass. See `train.rs` for the terms and their sources.

use glam::Vec3;
use lesv_scene::Frame;

use super::{Photometric, Target, TrainOptions};
use crate::field::Field;
use crate::image::pixel_ray;
use crate::kernel::RayBatch;
use crate::octree::LeafIndex;
use crate::prior::{self, Alignment};
use crate::render::{OutputGrad, RayOutput, RenderVoxel, clip_near};
use crate::sh;

/// What every patch of one iteration shares.
pub(super) struct PatchContext<'a> {
    pub(super) voxels: &'a [RenderVoxel],
    pub(super) field: &'a Field,
    pub(super) leaves: &'a LeafIndex,
    pub(super) targets: &'a [Target<'a>],
    pub(super) options: &'a TrainOptions,
    pub(super) degree: usize,
    /// Pixels and patches in the whole iteration (the loss is a mean over them).
    pub(super) pixels: usize,
    /// The distortion weight in force this iteration.
    pub(super) distortion: f32,
    pub(super) patch_count: usize,
    pub(super) alignment: &'a [Option<Alignment>],
    /// [`Trainer::prior_schedule`] this iteration.
    pub(super) prior_schedule: f32,
}

const SSIM_C1: f64 = 0.01 * 0.01;
const SSIM_C2: f64 = 0.03 * 0.03;

/// SSIM of one window of `x` against `y`, and its gradient with respect to each `x_i`.
pub fn ssim_with_grad(x: &[f32], y: &[f32]) -> (f64, Vec<f64>) {
    let n = x.len() as f64;
    let mean = |v: &[f32]| v.iter().map(|&a| a as f64).sum::<f64>() / n;
    let (mx, my) = (mean(x), mean(y));
    let (mut sxx, mut syy, mut sxy) = (0.0, 0.0, 0.0);
    for (&a, &b) in x.iter().zip(y) {
        let (a, b) = (a as f64 - mx, b as f64 - my);
        sxx += a * a;
        syy += b * b;
        sxy += a * b;
    }
    (sxx, syy, sxy) = (sxx / n, syy / n, sxy / n);
    let (a1, a2) = (2.0 * mx * my + SSIM_C1, 2.0 * sxy + SSIM_C2);
    let (b1, b2) = (mx * mx + my * my + SSIM_C1, sxx + syy + SSIM_C2);
    let s = a1 * a2 / (b1 * b2);
    let grad = x
        .iter()
        .zip(y)
        .map(|(&a, &b)| {
            let (da1, da2) = (2.0 * my / n, 2.0 * (b as f64 - my) / n);
            let (db1, db2) = (2.0 * mx / n, 2.0 * (a as f64 - mx) / n);
            s * (da1 / a1 + da2 / a2 - db1 / b1 - db2 / b2)
        })
        .collect();
    (s, grad)
}

/// One patch: its view, first column and row, and edge in pixels.
pub(super) type Patch = (usize, u32, u32, u32);

impl PatchContext<'_> {
    /// The rays of `patch`, row by row, with the voxels each crosses and the colour each
    /// voxel shows it.
    pub(super) fn rays(&self, (view, col0, row0, edge): Patch) -> RayBatch {
        let frame = self.targets[view].frame;
        let mut batch = RayBatch::new();
        for row in row0..row0 + edge {
            for col in col0..col0 + edge {
                let ray = pixel_ray(frame, col, row);
                let mut hits = self.leaves.hits(self.voxels, &ray);
                clip_near(&mut hits, self.options.near);
                let colours: Vec<[f32; 3]> = hits
                    .iter()
                    .map(|h| sh::colour(self.degree, self.field.coefficients(h.voxel), ray.dir))
                    .collect();
                batch.push(ray, &hits, &colours);
            }
        }
        batch
    }

    /// The loss over one patch whose rays (from [`PatchContext::rays`]) rendered
    /// `outputs`: each ray's output gradient, the patch's share of the loss, and its
    /// summed squared error.
    pub(super) fn loss(
        &self,
        (view, col0, row0, edge): Patch,
        outputs: &[RayOutput],
    ) -> (Vec<OutputGrad>, f64, f64) {
        let target = &self.targets[view];
        let frame = target.frame;
        let width = frame.intrinsics.width;
        let options = self.options;
        let pixels: Vec<usize> = (row0..row0 + edge)
            .flat_map(|row| (col0..col0 + edge).map(move |col| (row * width + col) as usize))
            .collect();
        let truths: Vec<[f32; 3]> = pixels
            .iter()
            .map(|&p| target.rgb[p].map(|c| c as f32 / 255.0))
            .collect();
        let total = (3 * self.pixels) as f64;
        let (mut loss, mut squared) = (0.0f64, 0.0f64);
        let mut grads = vec![OutputGrad::default(); outputs.len()];
        for ((g, rendered), truth) in grads.iter_mut().zip(outputs).zip(&truths) {
            for (c, (&got, &want)) in rendered.colour.iter().zip(truth).enumerate() {
                let error = (got - want) as f64;
                squared += error * error;
                let (l, d) = match options.photometric {
                    Photometric::L1 => (error.abs(), error.signum()),
                    Photometric::Mse => (error * error, 2.0 * error),
                };
                loss += l / total;
                g.colour[c] = (d / total) as f32;
            }
            g.distortion = self.distortion / self.pixels as f32;
            g.ascending = options.ascending_weight / self.pixels as f32;
            let t = rendered.transmittance as f64;
            loss += options.inside_weight as f64 * t * t / self.pixels as f64;
            g.transmittance = (2.0 * options.inside_weight as f64 * t / self.pixels as f64) as f32;
        }
        if options.ssim_weight > 0.0 {
            let windows = (3 * self.patch_count) as f64;
            for c in 0..3 {
                let x: Vec<f32> = outputs.iter().map(|o| o.colour[c]).collect();
                let y: Vec<f32> = truths.iter().map(|t| t[c]).collect();
                let (s, d) = ssim_with_grad(&x, &y);
                loss += options.ssim_weight as f64 * (1.0 - s) / windows;
                for (g, d) in grads.iter_mut().zip(d) {
                    g.colour[c] -= (options.ssim_weight as f64 * d / windows) as f32;
                }
            }
        }
        if let (Some(prior), Some(alignment), true) = (
            target.prior,
            self.alignment[view],
            self.prior_schedule > 0.0,
        ) {
            let outputs: Vec<(RayOutput, f32)> = outputs
                .iter()
                .zip(&pixels)
                .map(|(o, &p)| (*o, prior.get(p).copied().unwrap_or(f32::NAN)))
                .collect();
            loss += self.prior_term(&outputs, &alignment, &mut grads);
            if options.normal_prior_weight > 0.0 {
                loss +=
                    self.normal_term(frame, (col0, row0, edge), &outputs, &alignment, &mut grads);
            }
        }
        (grads, loss, squared)
    }
}

/// See [`prior::NEAR_SHARE`].
pub(super) fn prior_near(options: &TrainOptions, field: &Field) -> f32 {
    options
        .near
        .max(prior::NEAR_SHARE * field.root.root_size as f32)
}

impl PatchContext<'_> {
    /// The depth prior's loss over one patch's rays (`(output, prior value)`), its
    /// gradient added to `grads`.
    fn prior_term(
        &self,
        outputs: &[(RayOutput, f32)],
        alignment: &Alignment,
        grads: &mut [OutputGrad],
    ) -> f64 {
        let near = prior_near(self.options, self.field);
        let around = if self.options.depth_prior_patchwise {
            let pairs: Vec<(f32, f32)> = outputs
                .iter()
                .filter(|(o, y)| prior::is_prediction(*y) && o.median_depth.is_finite())
                .map(|(o, y)| (1.0 / o.median_depth.max(near), *y))
                .collect();
            if 2 * pairs.len() < outputs.len() {
                return 0.0;
            }
            let (mut xs, mut ys): (Vec<f32>, Vec<f32>) = pairs.into_iter().unzip();
            Some((prior::median(&mut xs), prior::median(&mut ys)))
        } else {
            None
        };
        let scale =
            (self.options.depth_prior_weight * self.prior_schedule) as f64 / self.pixels as f64;
        let mut loss = 0.0;
        for ((output, y), g) in outputs.iter().zip(grads) {
            if !prior::is_prediction(*y) {
                continue;
            }
            let target = match around {
                Some((x_median, y_median)) => alignment.target_around(*y, x_median, y_median),
                None => alignment.target(*y),
            };
            if let Some((l, d_depth, d_t)) =
                prior::pixel_loss(output.depth, output.transmittance, target, near)
            {
                loss += scale * l as f64;
                g.depth += (scale * d_depth as f64) as f32;
                g.transmittance += (scale * d_t as f64) as f32;
            }
        }
        loss
    }
}

impl PatchContext<'_> {
    /// The normal prior over one patch (`outputs` row-major, `edge` wide): at each pixel
    /// with a right and a lower neighbour in the patch, all three more than half opaque
    /// and with a usable prior, [`prior::normal_loss`] between the rendered depths'
    /// surface and the aligned prior's; gradients added to `grads`.
    fn normal_term(
        &self,
        frame: &Frame,
        (col0, row0, edge): (u32, u32, u32),
        outputs: &[(RayOutput, f32)],
        alignment: &Alignment,
        grads: &mut [OutputGrad],
    ) -> f64 {
        let near = prior_near(self.options, self.field);
        let k = &frame.intrinsics;
        let ray = |p: usize| {
            let (col, row) = (col0 + p as u32 % edge, row0 + p as u32 / edge);
            Vec3::new(
                ((col as f64 + 0.5 - k.cx) / k.fx) as f32,
                (-(row as f64 + 0.5 - k.cy) / k.fy) as f32,
                -1.0,
            )
        };
        // Each pixel's rendered depth (normalised by opacity) and the prior's.
        let depths: Vec<Option<(f32, f32)>> = outputs
            .iter()
            .map(|(o, y)| {
                let opacity = 1.0 - o.transmittance;
                let target = alignment.target(*y);
                let usable = prior::is_prediction(*y)
                    && opacity > 0.5
                    && target > prior::MIN_TARGET
                    && target < 1.0 / near;
                usable.then(|| (o.depth / opacity, 1.0 / target))
            })
            .collect();
        let scale =
            (self.options.normal_prior_weight * self.prior_schedule) as f64 / self.pixels as f64;
        let edge = edge as usize;
        let mut loss = 0.0;
        for p in 0..outputs.len() {
            if p % edge + 1 >= edge || p / edge + 1 >= edge {
                continue;
            }
            let at = [p, p + 1, p + edge];
            let (Some(a), Some(b), Some(c)) = (depths[at[0]], depths[at[1]], depths[at[2]]) else {
                continue;
            };
            let rays = at.map(ray);
            let Some((l, d_z)) = prior::normal_loss([a.0, b.0, c.0], rays, [a.1, b.1, c.1]) else {
                continue;
            };
            loss += scale * l as f64;
            for (&q, d) in at.iter().zip(d_z) {
                // z = D / (1 - T): dz/dD = 1 / (1 - T), dz/dT = D / (1 - T)^2.
                let (o, _) = &outputs[q];
                let opacity = 1.0 - o.transmittance;
                let d = (scale * d as f64) as f32;
                grads[q].depth += d / opacity;
                grads[q].transmittance += d * o.depth / (opacity * opacity);
            }
        }
        loss
    }
}
