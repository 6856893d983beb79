//! Fitting a [`Field`] to posed images, after SVRaster's `train.py` and `src/config.py`:
//!
//! - each iteration renders random `patch x patch` pixel patches of random views;
//! - loss: photometric (mean squared error, SVRaster's default, or L1) +
//!   `ssim_weight * (1 - SSIM)` per patch
//!   (one window per patch; SVRaster's fused SSIM slides an 11 x 11 Gaussian) +
//!   `inside_weight * T^2` (SVRaster's `lambda_T_inside`, 0.01 in its indoor setting:
//!   every ray of a real capture ends on some surface) + the distortion loss and the
//!   ascending-density regulariser (`lambda_dist`, `lambda_ascending`, both 0.01 there);
//! - Adam with SVRaster's rates and betas, sparse (only parameters a ray reached this
//!   iteration move), rates cut tenfold for the last 5 % (`lr_decay_ckpt`);
//! - SH degree raised by one every adaptation period, up to the field's;
//! - every `adapt_every` iterations: voxels whose largest blending weight stayed under a
//!   threshold (rising from 1e-4 to 0.05) are pruned, and the 5 % with the largest
//!   subdivision priority (`sum |dL/dalpha alpha|`) are split, unless already finer than
//!   a pixel's footprint; Adam starts afresh, as SVRaster re-creates its optimiser.
//!
//! With a monocular depth prior (a target's `prior`), `depth_prior_weight` times the
//! prior's depth loss and `normal_prior_weight` times its normal loss ([`crate::prior`])
//! join from `depth_prior_from` of the iterations on,
//! its weight decaying to `depth_prior_end_mult` of itself by the end (SVRaster's
//! `lambda_depthanythingv2`, `depthanythingv2_from`, `_end_mult`).
//!
//! One difference: SVRaster takes the pruning and footprint statistics from rendering
//! every training view; here they are the maxima and minima seen by the training rays
//! since the last adaptation (about as many rays as all views' pixels, by default).
//!
//! Every iteration's rays come from a generator seeded by `(seed, iteration)`, and the
//! optimiser restarts at each adaptation, so training resumed from a checkpoint taken
//! there ([`Trainer::iteration`], [`Trainer::field`]) continues exactly as if it had
//! never stopped.

use glam::Vec3;
use lesv_scene::Frame;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::field::Field;
use crate::image::pixel_ray;
use crate::octree::LeafIndex;
use crate::prior::{self, Alignment};
use crate::render::{HitGrad, OutputGrad, RayOutput, RenderVoxel, clip_near, trace};
use crate::sh;

/// One view to fit: its camera and its colours at the camera's resolution (row-major,
/// `width x height`, 8-bit as the images are: a quarter of the memory of floats).
pub struct Target<'a> {
    pub frame: &'a Frame,
    pub rgb: &'a [[u8; 3]],
    /// A monocular depth prior at the same resolution: relative inverse depth of any
    /// scale and shift, 0 or NaN where there is no prediction.
    pub prior: Option<&'a [f32]>,
}

/// The photometric term of the loss.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Photometric {
    L1,
    Mse,
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default)]
pub struct TrainOptions {
    pub iterations: usize,
    /// Patches rendered per iteration.
    pub patches: usize,
    /// Patch edge in pixels.
    pub patch: u32,
    /// Density samples per voxel chord.
    pub samples: usize,
    pub density_lr: f32,
    /// Rate of the view-independent colour term (SVRaster's `sh0_lr`).
    pub sh0_lr: f32,
    /// Rate of the higher SH terms (`shs_lr`).
    pub shs_lr: f32,
    pub photometric: Photometric,
    pub ssim_weight: f32,
    pub inside_weight: f32,
    /// Distortion loss weight (SVRaster's `lambda_dist`), from `distortion_from` of the
    /// iterations on.
    pub distortion_weight: f32,
    pub distortion_from: f32,
    /// Ascending-density weight (SVRaster's `lambda_ascending`).
    pub ascending_weight: f32,
    /// Weight of the monocular depth prior, where a target has one. SVRaster suggests 0.1
    /// over 20 000 whole images; over this CPU budget, on the synthetic room and corridor
    /// (README "Reconstruction"), 0.3 gives the best depth and the best mIoU over both.
    pub depth_prior_weight: f32,
    /// Share of the iterations after which the prior joins.
    pub depth_prior_from: f32,
    /// The prior's weight decays exponentially to this share of itself by the end.
    pub depth_prior_end_mult: f32,
    /// Weight of the normal prior: the rendered depth's surface normals against those of
    /// the aligned monocular depth, where a target has a prior (0: off). 0.05 took the
    /// synthetic room from 5.5 % to 4.1 % median depth error and mIoU 55.4 to 61.2, the
    /// corridor from 12.3 % to 8.7 % and 62.2 to 68.2 (README "Reconstruction").
    pub normal_prior_weight: f32,
    /// Shift the prior to each patch's own medians (true) instead of the whole view's
    /// (false, as SVRaster's whole-image loss; on the synthetic room 7.8 % median depth
    /// error against 16.2 % patch-wise); the scale is the view's either way.
    pub depth_prior_patchwise: bool,
    pub adapt_every: usize,
    /// Pruning stops after this share of the iterations, subdivision after `subdivide_until`.
    pub prune_until: f32,
    pub subdivide_until: f32,
    /// Share of voxels split at each adaptation.
    pub subdivide_share: f32,
    /// No voxel is split once the field has this many.
    pub max_voxels: usize,
    pub background: [f32; 3],
    /// Nothing nearer a camera than this (metres) is rendered: the near plane.
    pub near: f32,
    /// Seeds the ray sampling: the same options give the same field.
    pub seed: u64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            iterations: 4000,
            patches: 64,
            patch: 8,
            samples: 2,
            density_lr: 0.025,
            sh0_lr: 0.01,
            shs_lr: 0.00025,
            photometric: Photometric::Mse,
            ssim_weight: 0.02,
            inside_weight: 0.01,
            distortion_weight: 0.01,
            distortion_from: 0.15,
            ascending_weight: 0.01,
            depth_prior_weight: 0.3,
            depth_prior_from: 0.15,
            depth_prior_end_mult: 0.1,
            normal_prior_weight: 0.05,
            depth_prior_patchwise: false,
            adapt_every: 500,
            prune_until: 0.9,
            subdivide_until: 0.75,
            subdivide_share: 0.05,
            max_voxels: 2_000_000,
            background: [0.0; 3],
            near: 0.0,
            seed: 3721,
        }
    }
}

/// Where training is, for progress displays.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrainStatus {
    /// Iterations done.
    pub iteration: usize,
    pub iterations: usize,
    /// The iteration's loss (all terms).
    pub loss: f32,
    /// PSNR of the iteration's rays, in dB.
    pub psnr: f32,
    pub voxels: usize,
}

/// Adam over a flat parameter vector, updating only the entries it is given.
struct Adam {
    m: Vec<f32>,
    v: Vec<f32>,
    step: i32,
}

const BETA1: f32 = 0.1;
const BETA2: f32 = 0.99;
const EPS: f32 = 1e-15;

impl Adam {
    fn new(len: usize) -> Adam {
        Adam {
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
        }
    }

    /// One step on `params[i]` for each `i` of `touched`, with `lr(i)`; zeroes the
    /// gradients it used.
    fn update(
        &mut self,
        params: &mut [f32],
        grads: &mut [f32],
        touched: &[u32],
        lr: impl Fn(usize) -> f32,
    ) {
        self.step += 1;
        let (c1, c2) = (1.0 - BETA1.powi(self.step), 1.0 - BETA2.powi(self.step));
        for &i in touched {
            let i = i as usize;
            let g = std::mem::take(&mut grads[i]);
            let (m, v) = (&mut self.m[i], &mut self.v[i]);
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            params[i] -= lr(i) * (*m / c1) / ((*v / c2).sqrt() + EPS);
        }
    }
}

/// What one ray left for the scatter: its hit's gradient and statistics.
struct HitRecord {
    voxel: u32,
    grad: HitGrad,
    dir: Vec3,
    max_weight: f32,
    /// Pixel footprint where the ray enters the voxel (distance / focal length).
    footprint: f32,
}

/// Training state; [`Trainer::step`] runs one iteration.
pub struct Trainer<'a> {
    field: Field,
    targets: &'a [Target<'a>],
    options: TrainOptions,
    iteration: usize,
    // Derived from the field, rebuilt at each adaptation (the voxels' densities also
    // after every update).
    leaves: LeafIndex,
    voxels: Vec<RenderVoxel>,
    density_adam: Adam,
    sh_adam: Adam,
    grid_grad: Vec<f32>,
    sh_grad: Vec<f32>,
    /// Each target's prior alignment, from the field at the last adaptation.
    alignment: Vec<Option<Alignment>>,
    // Statistics since the last adaptation.
    max_weight: Vec<f32>,
    priority: Vec<f32>,
    footprint: Vec<f32>,
}

impl<'a> Trainer<'a> {
    /// Starts (or resumes, at `iteration`) fitting `field` to `targets`.
    pub fn new(
        field: Field,
        targets: &'a [Target<'a>],
        options: TrainOptions,
        iteration: usize,
    ) -> Trainer<'a> {
        let mut trainer = Trainer {
            leaves: field.leaf_index(),
            voxels: Vec::new(),
            field,
            targets,
            options,
            iteration,
            density_adam: Adam::new(0),
            sh_adam: Adam::new(0),
            grid_grad: Vec::new(),
            sh_grad: Vec::new(),
            max_weight: Vec::new(),
            priority: Vec::new(),
            footprint: Vec::new(),
            alignment: Vec::new(),
        };
        trainer.restart();
        trainer
    }

    pub fn field(&self) -> &Field {
        &self.field
    }

    pub fn into_field(self) -> Field {
        self.field
    }

    /// Iterations done.
    pub fn iteration(&self) -> usize {
        self.iteration
    }

    pub fn is_done(&self) -> bool {
        self.iteration >= self.options.iterations
    }

    /// Whether the last step ended an adaptation period: a checkpoint taken now resumes
    /// exactly.
    pub fn at_adaptation(&self) -> bool {
        self.iteration
            .is_multiple_of(self.options.adapt_every.max(1))
    }

    /// The priors' schedule this iteration: 0 before `depth_prior_from`, then from 1
    /// down to `depth_prior_end_mult` at the end; each prior's weight is scaled by it.
    fn prior_schedule(&self) -> f32 {
        let o = &self.options;
        let (n, from) = (
            o.iterations as f32,
            o.depth_prior_from * o.iterations as f32,
        );
        let it = self.iteration as f32;
        if it < from || !uses_priors(o) {
            return 0.0;
        }
        let ratio = ((it - from) / (n - from).max(1.0)).clamp(0.0, 1.0);
        o.depth_prior_end_mult.powf(ratio)
    }

    /// The SH degree in use at `iteration`: one more per adaptation period.
    fn active_degree(&self) -> usize {
        (self.iteration / self.options.adapt_every.max(1)).min(self.field.sh_degree)
    }

    /// Fresh optimiser and statistics for the current field.
    fn restart(&mut self) {
        let (grid, sh) = (self.field.grid.len(), self.field.sh.len() * 3);
        self.leaves = self.field.leaf_index();
        self.voxels = self.field.render_voxels();
        self.density_adam = Adam::new(grid);
        self.sh_adam = Adam::new(sh);
        self.grid_grad = vec![0.0; grid];
        self.sh_grad = vec![0.0; sh];
        self.max_weight = vec![0.0; self.field.len()];
        self.priority = vec![0.0; self.field.len()];
        self.footprint = vec![f32::INFINITY; self.field.len()];
        self.alignment = self
            .targets
            .iter()
            .map(|target| target.prior.and_then(|p| self.align(target.frame, p)))
            .collect();
    }

    /// How `prior` maps onto the field's inverse median depth in `frame`, from a grid of
    /// about 1 024 of its pixels.
    fn align(&self, frame: &Frame, prior: &[f32]) -> Option<Alignment> {
        // The field at the start says nothing yet.
        if !uses_priors(&self.options) || self.iteration == 0 {
            return None;
        }
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let stride = ((w as f64 * h as f64 / 1024.0).sqrt() as u32).max(1);
        let near = prior_near(&self.options, &self.field);
        let pixels: Vec<(u32, u32)> = (0..h)
            .step_by(stride as usize)
            .flat_map(|row| (0..w).step_by(stride as usize).map(move |col| (col, row)))
            .collect();
        let pairs: Vec<(f32, f32)> = pixels
            .par_iter()
            .filter_map(|&(col, row)| {
                let y = *prior.get((row * w + col) as usize)?;
                if !prior::is_prediction(y) {
                    return None;
                }
                let ray = pixel_ray(frame, col, row);
                let median = self.median_depth(&ray, near);
                (median.is_finite() && median > 0.0).then(|| (1.0 / median, y))
            })
            .collect();
        Alignment::fit(&pairs)
    }

    fn median_depth(&self, ray: &crate::render::Ray, near: f32) -> f32 {
        let mut hits = self.leaves.hits(&self.voxels, ray);
        clip_near(&mut hits, near);
        let colours = vec![[0.0f32; 3]; hits.len()];
        trace(&self.voxels, &hits, ray, self.options.samples)
            .render(&colours, self.options.background, None)
            .median_depth
    }

    /// One iteration: render, backpropagate, update; then adapt the voxels at the end of
    /// an adaptation period.
    pub fn step(&mut self) -> TrainStatus {
        let options = &self.options;
        let mut rng = ChaCha8Rng::seed_from_u64(
            options.seed ^ (self.iteration as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let patches: Vec<(usize, u32, u32, u32)> = (0..options.patches.max(1))
            .map(|_| {
                let view = rng.random_range(0..self.targets.len());
                let i = &self.targets[view].frame.intrinsics;
                let edge = options.patch.max(1).min(i.width).min(i.height);
                let col = rng.random_range(0..=i.width - edge);
                let row = rng.random_range(0..=i.height - edge);
                (view, col, row, edge)
            })
            .collect();
        let voxels = &self.voxels;
        let degree = self.active_degree();
        let pixels: usize = patches.iter().map(|p| (p.3 * p.3) as usize).sum();
        let context = PatchContext {
            voxels,
            field: &self.field,
            leaves: &self.leaves,
            targets: self.targets,
            options,
            degree,
            pixels,
            distortion: if self.iteration as f32
                >= options.distortion_from * options.iterations as f32
            {
                options.distortion_weight
            } else {
                0.0
            },
            patch_count: patches.len(),
            alignment: &self.alignment,
            prior_schedule: self.prior_schedule(),
        };
        let results: Vec<(Vec<HitRecord>, f64, f64)> = patches
            .par_chunks(4)
            .map(|chunk| {
                let mut records = Vec::new();
                let (mut loss, mut squared) = (0.0, 0.0);
                for &patch in chunk {
                    let (l, s) = context.patch(patch, &mut records);
                    loss += l;
                    squared += s;
                }
                (records, loss, squared)
            })
            .collect();
        // Scatter in a fixed order: the same options give the same field on any number
        // of threads.
        let per = self.field.sh_per_voxel();
        let used = sh::coefficients(degree);
        let mut grid_touched = Vec::new();
        let mut sh_touched = Vec::new();
        let mut voxel_seen = vec![false; self.field.len()];
        let (mut loss, mut squared) = (0.0, 0.0);
        for (records, l, s) in &results {
            loss += l;
            squared += s;
            for r in records {
                let v = r.voxel as usize;
                for (c, g) in r.grad.density.iter().enumerate() {
                    let point = self.field.corners[v][c] as usize;
                    if self.grid_grad[point] == 0.0 && *g != 0.0 {
                        grid_touched.push(point as u32);
                    }
                    self.grid_grad[point] += g;
                }
                let basis = sh::basis(degree, r.dir);
                for (i, b) in basis[..used].iter().enumerate() {
                    for c in 0..3 {
                        self.sh_grad[(v * per + i) * 3 + c] += b * r.grad.colour[c];
                    }
                }
                if !voxel_seen[v] {
                    voxel_seen[v] = true;
                    for i in 0..used * 3 {
                        sh_touched.push((v * per * 3 + i) as u32);
                    }
                }
                self.priority[v] += r.grad.priority;
                self.max_weight[v] = self.max_weight[v].max(r.max_weight);
                self.footprint[v] = self.footprint[v].min(r.footprint);
            }
        }
        grid_touched.sort_unstable();
        grid_touched.dedup();
        let decay = if self.iteration as f32 >= 0.95 * options.iterations as f32 {
            0.1
        } else {
            1.0
        };
        let (density_lr, sh0_lr, shs_lr) = (
            options.density_lr * decay,
            options.sh0_lr * decay,
            options.shs_lr * decay,
        );
        self.density_adam.update(
            &mut self.field.grid,
            &mut self.grid_grad,
            &grid_touched,
            |_| density_lr,
        );
        let flat_sh: &mut [f32] = self.field.sh.as_flattened_mut();
        self.sh_adam
            .update(flat_sh, &mut self.sh_grad, &sh_touched, |i| {
                if (i / 3) % per == 0 { sh0_lr } else { shs_lr }
            });
        for (n, voxel) in self.voxels.iter_mut().enumerate() {
            voxel.density = self.field.corners[n].map(|g| self.field.grid[g as usize]);
        }
        self.iteration += 1;
        let mse = squared / (3 * pixels) as f64;
        let status = TrainStatus {
            iteration: self.iteration,
            iterations: self.options.iterations,
            loss: loss as f32,
            psnr: (-10.0 * mse.max(1e-12).log10()) as f32,
            voxels: self.field.len(),
        };
        if self.at_adaptation() && !self.is_done() {
            self.adapt();
        }
        status
    }

    /// Pruning and subdivision at the end of an adaptation period.
    fn adapt(&mut self) {
        let progress = self.iteration as f32 / self.options.iterations.max(1) as f32;
        let (prune_until, subdivide_until) =
            (self.options.prune_until, self.options.subdivide_until);
        if progress <= prune_until {
            // The threshold rises linearly from 1e-4 at the first adaptation to 0.05 at
            // the last (SVRaster's prune_thres_init and _final).
            let first = self.options.adapt_every as f32 / self.options.iterations.max(1) as f32;
            let ramp = ((progress - first) / (prune_until - first).max(1e-6)).clamp(0.0, 1.0);
            let threshold = 1e-4 + ramp * (0.05 - 1e-4);
            let keep: Vec<bool> = self.max_weight.iter().map(|&w| w >= threshold).collect();
            if keep.iter().any(|&k| k) && keep.iter().any(|&k| !k) {
                let kept = |v: &[f32]| -> Vec<f32> {
                    v.iter()
                        .zip(&keep)
                        .filter(|(_, k)| **k)
                        .map(|(x, _)| *x)
                        .collect()
                };
                let (priority, footprint) = (kept(&self.priority), kept(&self.footprint));
                self.field.retain(&keep);
                self.priority = priority;
                self.footprint = footprint;
            }
        }
        if progress <= subdivide_until && self.field.len() < self.options.max_voxels {
            // Only voxels whose halves stay coarser than a pixel's footprint.
            let candidates: Vec<(usize, f32)> = (0..self.field.len())
                .filter(|&n| {
                    let size = self.field.root.voxel_size(self.field.keys[n].level) as f32;
                    0.5 * size > self.footprint[n]
                        && self.field.keys[n].level < lesv_volume::MAX_LEVEL
                })
                .map(|n| (n, self.priority[n]))
                .filter(|(_, p)| *p > 0.0)
                .collect();
            let room = (self.options.max_voxels - self.field.len()) / 7;
            let want = ((self.field.len() as f32 * self.options.subdivide_share) as usize)
                .min(room)
                .min(candidates.len());
            if want > 0 {
                let mut by_priority = candidates;
                by_priority.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
                let mut split = vec![false; self.field.len()];
                for (n, _) in &by_priority[..want] {
                    split[*n] = true;
                }
                self.field.subdivide(&split);
            }
        }
        self.restart();
    }
}

/// What every patch of one iteration shares.
struct PatchContext<'a> {
    voxels: &'a [RenderVoxel],
    field: &'a Field,
    leaves: &'a LeafIndex,
    targets: &'a [Target<'a>],
    options: &'a TrainOptions,
    degree: usize,
    /// Pixels and patches in the whole iteration (the loss is a mean over them).
    pixels: usize,
    /// The distortion weight in force this iteration.
    distortion: f32,
    patch_count: usize,
    alignment: &'a [Option<Alignment>],
    /// [`Trainer::prior_schedule`] this iteration.
    prior_schedule: f32,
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

impl PatchContext<'_> {
    /// Renders one patch, appends its hits' gradients, and returns its share of the loss
    /// and its summed squared error.
    fn patch(
        &self,
        (view, col0, row0, edge): (usize, u32, u32, u32),
        out: &mut Vec<HitRecord>,
    ) -> (f64, f64) {
        let target = &self.targets[view];
        let frame = target.frame;
        let width = frame.intrinsics.width;
        let focal = frame.intrinsics.fx.max(frame.intrinsics.fy) as f32;
        let options = self.options;
        let mut rays = Vec::with_capacity((edge * edge) as usize);
        for row in row0..row0 + edge {
            for col in col0..col0 + edge {
                let ray = pixel_ray(frame, col, row);
                let mut hits = self.leaves.hits(self.voxels, &ray);
                clip_near(&mut hits, options.near);
                let colours: Vec<[f32; 3]> = hits
                    .iter()
                    .map(|h| sh::colour(self.degree, self.field.coefficients(h.voxel), ray.dir))
                    .collect();
                let mut weights = vec![0.0f32; hits.len()];
                let traced = trace(self.voxels, &hits, &ray, options.samples);
                let rendered = traced.render(&colours, options.background, Some(&mut weights));
                let pixel = (row * width + col) as usize;
                let truth = target.rgb[pixel].map(|c| c as f32 / 255.0);
                rays.push((ray, hits, colours, weights, rendered, truth, traced, pixel));
            }
        }
        let total = (3 * self.pixels) as f64;
        let (mut loss, mut squared) = (0.0f64, 0.0f64);
        let mut grads = vec![OutputGrad::default(); rays.len()];
        for (g, (_, _, _, _, rendered, truth, _, _)) in grads.iter_mut().zip(&rays) {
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
                let x: Vec<f32> = rays.iter().map(|r| r.4.colour[c]).collect();
                let y: Vec<f32> = rays.iter().map(|r| r.5[c]).collect();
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
            let outputs: Vec<(RayOutput, f32)> = rays
                .iter()
                .map(|r| (r.4, prior.get(r.7).copied().unwrap_or(f32::NAN)))
                .collect();
            loss += self.prior_term(&outputs, &alignment, &mut grads);
            if options.normal_prior_weight > 0.0 {
                loss +=
                    self.normal_term(frame, (col0, row0, edge), &outputs, &alignment, &mut grads);
            }
        }
        let mut per_hit = Vec::new();
        for ((ray, hits, colours, weights, _, _, traced, _), grad) in rays.iter().zip(&grads) {
            traced.backward(colours, options.background, grad, &mut per_hit);
            for ((hit, g), w) in hits.iter().zip(&per_hit).zip(weights) {
                out.push(HitRecord {
                    voxel: hit.voxel as u32,
                    grad: *g,
                    dir: ray.dir,
                    max_weight: *w,
                    footprint: hit.a.max(1e-3) / focal,
                });
            }
        }
        (loss, squared)
    }
}

/// See [`prior::NEAR_SHARE`].
fn prior_near(options: &TrainOptions, field: &Field) -> f32 {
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

/// Whether either prior is on.
fn uses_priors(options: &TrainOptions) -> bool {
    options.depth_prior_weight > 0.0 || options.normal_prior_weight > 0.0
}

/// Trains `field` on `targets` to the end, with `progress` after every iteration.
/// Returns the last iteration's status.
pub fn train(
    field: &mut Field,
    targets: &[Target],
    options: &TrainOptions,
    mut progress: impl FnMut(TrainStatus),
) -> Option<TrainStatus> {
    let mut trainer = Trainer::new(field.clone(), targets, options.clone(), 0);
    let mut last = None;
    while !trainer.is_done() {
        let status = trainer.step();
        progress(status);
        last = Some(status);
    }
    *field = trainer.into_field();
    last
}

#[cfg(test)]
mod tests;
