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

use lesv_scene::Frame;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::field::Field;
use crate::image::pixel_ray;
use crate::kernel::{CpuKernel, KernelError, RayBatch, RayKernel};
use crate::octree::LeafIndex;
use crate::prior::{self, Alignment};
use crate::render::{OutputGrad, RenderVoxel, clip_near, trace};
use crate::sh;

mod patch;
pub use patch::ssim_with_grad;
use patch::{Patch, PatchContext, prior_near};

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
    /// Where rays are composited.
    kernel: Box<dyn RayKernel>,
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
            kernel: Box::new(CpuKernel),
        };
        trainer.restart();
        trainer
    }

    /// Composites rays with `kernel` instead of the CPU's (the same field to rounding).
    pub fn with_kernel(mut self, kernel: Box<dyn RayKernel>) -> Trainer<'a> {
        self.kernel = kernel;
        self
    }

    /// Where rays are composited: "cpu" or the GPU's name.
    pub fn device(&self) -> String {
        self.kernel.name()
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
    /// an adaptation period. Fails only where the kernel does (a GPU's error).
    pub fn step(&mut self) -> Result<TrainStatus, KernelError> {
        let options = &self.options;
        let mut rng = ChaCha8Rng::seed_from_u64(
            options.seed ^ (self.iteration as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let patches: Vec<Patch> = (0..options.patches.max(1))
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
        // The rays of every patch in one batch, through the kernel forward; each patch's
        // loss; the whole batch backward.
        let per_patch: Vec<RayBatch> = patches.par_iter().map(|&p| context.rays(p)).collect();
        let mut batch = RayBatch::new();
        let mut starts = Vec::with_capacity(patches.len() + 1);
        for rays in &per_patch {
            starts.push(batch.len());
            batch.append(rays);
        }
        starts.push(batch.len());
        drop(per_patch);
        let traced = self
            .kernel
            .trace(voxels, &batch, options.samples, options.background)?;
        let forward = traced.forward();
        let losses: Vec<(Vec<OutputGrad>, f64, f64)> = patches
            .par_iter()
            .enumerate()
            .map(|(n, &p)| context.loss(p, &forward.outputs[starts[n]..starts[n + 1]]))
            .collect();
        let (mut loss, mut squared) = (0.0, 0.0);
        let mut grads = Vec::with_capacity(batch.len());
        for (g, l, s) in losses {
            grads.extend(g);
            loss += l;
            squared += s;
        }
        let per_hit = traced.backward(&grads)?;
        // Scatter in a fixed order: the same options give the same field on any number
        // of threads.
        let per = self.field.sh_per_voxel();
        let used = sh::coefficients(degree);
        let mut grid_touched = Vec::new();
        let mut sh_touched = Vec::new();
        let mut voxel_seen = vec![false; self.field.len()];
        for (n, &(view, ..)) in patches.iter().enumerate() {
            let k = &self.targets[view].frame.intrinsics;
            let focal = k.fx.max(k.fy) as f32;
            for r in starts[n]..starts[n + 1] {
                let dir = batch.rays[r].dir;
                let basis = sh::basis(degree, dir);
                for h in batch.range(r) {
                    let (hit, grad) = (&batch.hits[h], &per_hit[h]);
                    let v = hit.voxel;
                    for (c, g) in grad.density.iter().enumerate() {
                        let point = self.field.corners[v][c] as usize;
                        if self.grid_grad[point] == 0.0 && *g != 0.0 {
                            grid_touched.push(point as u32);
                        }
                        self.grid_grad[point] += g;
                    }
                    for (i, b) in basis[..used].iter().enumerate() {
                        for c in 0..3 {
                            self.sh_grad[(v * per + i) * 3 + c] += b * grad.colour[c];
                        }
                    }
                    if !voxel_seen[v] {
                        voxel_seen[v] = true;
                        for i in 0..used * 3 {
                            sh_touched.push((v * per * 3 + i) as u32);
                        }
                    }
                    self.priority[v] += grad.priority;
                    self.max_weight[v] = self.max_weight[v].max(forward.max_weight[h]);
                    // The pixel's footprint where the ray enters the voxel.
                    self.footprint[v] = self.footprint[v].min(hit.a.max(1e-3) / focal);
                }
            }
        }
        drop(traced);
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
        Ok(status)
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
        let status = trainer.step().expect(
            "the CPU kernel fails only on malformed batches, which the trainer never builds",
        );
        progress(status);
        last = Some(status);
    }
    *field = trainer.into_field();
    last
}

#[cfg(test)]
mod tests;
