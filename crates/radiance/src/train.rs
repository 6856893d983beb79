//! Fitting voxels to posed images: random rays from every view, SVRaster's default
//! photometric loss (mean squared colour error), and Adam with SVRaster's settings
//! (`src/config.py`: density lr 0.025, colour lr 0.01, betas 0.1 / 0.99, eps 1e-15).
//!
//! What SVRaster adds on top and this does not do yet: corner densities shared between
//! neighbouring voxels (here each voxel owns its 8), spherical-harmonic colour, D-SSIM,
//! subdivision and pruning, and the learning-rate decay.

use lesv_scene::Frame;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::image::pixel_ray;
use crate::octree::LeafIndex;
use crate::render::{OutputGrad, RenderVoxel, VoxelGrads, backward, render};

/// One view to fit: its camera and its colours (row-major, `width x height`, in 0..1).
pub struct Target<'a> {
    pub frame: &'a Frame,
    pub rgb: &'a [[f32; 3]],
}

#[derive(Clone, Debug)]
pub struct TrainOptions {
    pub iterations: usize,
    pub rays_per_iteration: usize,
    /// Density samples per voxel chord.
    pub samples: usize,
    pub density_lr: f32,
    pub colour_lr: f32,
    pub background: [f32; 3],
    /// Seeds the ray sampling: the same options give the same field.
    pub seed: u64,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            iterations: 500,
            rays_per_iteration: 4096,
            samples: 3,
            density_lr: 0.025,
            colour_lr: 0.01,
            background: [0.0; 3],
            seed: 0,
        }
    }
}

/// Adam over a flat parameter vector.
struct Adam {
    lr: f32,
    m: Vec<f32>,
    v: Vec<f32>,
    step: i32,
}

const BETA1: f32 = 0.1;
const BETA2: f32 = 0.99;
const EPS: f32 = 1e-15;

impl Adam {
    fn new(lr: f32, len: usize) -> Adam {
        Adam {
            lr,
            m: vec![0.0; len],
            v: vec![0.0; len],
            step: 0,
        }
    }

    fn update<'a>(&mut self, params: impl Iterator<Item = &'a mut f32>, grads: &[f32]) {
        self.step += 1;
        let (c1, c2) = (1.0 - BETA1.powi(self.step), 1.0 - BETA2.powi(self.step));
        for (((p, &g), m), v) in params.zip(grads).zip(&mut self.m).zip(&mut self.v) {
            *m = BETA1 * *m + (1.0 - BETA1) * g;
            *v = BETA2 * *v + (1.0 - BETA2) * g * g;
            *p -= self.lr * (*m / c1) / ((*v / c2).sqrt() + EPS);
        }
    }
}

/// Fits `voxels`' densities and colours to `targets`; `leaves` finds the voxels along
/// each ray (its leaf `n` is `voxels[n]`). `progress(iteration, loss)` hears each
/// iteration's mean squared error. Returns the last iteration's loss.
pub fn train(
    voxels: &mut [RenderVoxel],
    leaves: &LeafIndex,
    targets: &[Target],
    options: &TrainOptions,
    mut progress: impl FnMut(usize, f32),
) -> f32 {
    let pixels: Vec<usize> = targets
        .iter()
        .map(|t| (t.frame.intrinsics.width * t.frame.intrinsics.height) as usize)
        .collect();
    let total: usize = pixels.iter().sum();
    let mut density = Adam::new(options.density_lr, voxels.len() * 8);
    let mut colour = Adam::new(options.colour_lr, voxels.len() * 3);
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed);
    let mut loss = 0.0;
    let rays = options.rays_per_iteration.max(1);
    for iteration in 0..options.iterations {
        // (view, pixel) of each ray, uniform over all pixels of all views.
        let picks: Vec<(usize, usize)> = (0..rays)
            .map(|_| {
                let mut at = rng.random_range(0..total);
                let mut view = 0;
                while at >= pixels[view] {
                    at -= pixels[view];
                    view += 1;
                }
                (view, at)
            })
            .collect();
        let frozen: &[RenderVoxel] = voxels;
        let (grads, squared) = picks
            .par_chunks(256)
            .map(|chunk| {
                let mut grads = VoxelGrads::zeros(frozen.len());
                let mut squared = 0.0f32;
                for &(view, pixel) in chunk {
                    let target = &targets[view];
                    let width = target.frame.intrinsics.width;
                    let (col, row) = (pixel as u32 % width, pixel as u32 / width);
                    let ray = pixel_ray(target.frame, col, row);
                    let ray_hits = leaves.hits(frozen, &ray);
                    let out = render(frozen, &ray_hits, &ray, options.samples, options.background);
                    let mut grad = OutputGrad::default();
                    for c in 0..3 {
                        let error = out.colour[c] - target.rgb[pixel][c];
                        squared += error * error;
                        grad.colour[c] = 2.0 * error / (3 * rays) as f32;
                    }
                    backward(
                        frozen,
                        &ray_hits,
                        &ray,
                        options.samples,
                        options.background,
                        &grad,
                        &mut grads,
                    );
                }
                (grads, squared)
            })
            .reduce(
                || (VoxelGrads::zeros(frozen.len()), 0.0),
                |(mut a, sa), (b, sb)| {
                    for (x, y) in a.density.iter_mut().zip(&b.density) {
                        x.iter_mut().zip(y).for_each(|(x, y)| *x += y);
                    }
                    for (x, y) in a.rgb.iter_mut().zip(&b.rgb) {
                        x.iter_mut().zip(y).for_each(|(x, y)| *x += y);
                    }
                    (a, sa + sb)
                },
            );
        let flat_density: Vec<f32> = grads.density.iter().flatten().copied().collect();
        let flat_rgb: Vec<f32> = grads.rgb.iter().flatten().copied().collect();
        density.update(
            voxels.iter_mut().flat_map(|v| v.density.iter_mut()),
            &flat_density,
        );
        colour.update(voxels.iter_mut().flat_map(|v| v.rgb.iter_mut()), &flat_rgb);
        for v in voxels.iter_mut() {
            v.rgb.iter_mut().for_each(|c| *c = c.clamp(0.0, 1.0));
        }
        loss = squared / (3 * rays) as f32;
        progress(iteration, loss);
    }
    loss
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::render_view;
    use glam::DVec3;
    use lesv_volume::{RootCube, VoxelKey};

    /// The octree of the test scene: level-4 leaves are 0.1 m.
    const ROOT: RootCube = RootCube {
        origin: DVec3::new(-0.5, -0.5, 0.0),
        root_size: 1.6,
    };

    /// The level-4 leaves over [-0.5, 0.5]^2 x [0, 0.4] (the rest of the root is empty).
    fn keys() -> Vec<VoxelKey> {
        let mut keys = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                for k in 0..4 {
                    keys.push(VoxelKey::new(4, i, j, k).unwrap());
                }
            }
        }
        keys
    }

    /// The leaves' voxels, with densities and colours from `f(i, j, k)`.
    fn grid(f: impl Fn(i32, i32, i32) -> ([f32; 8], [f32; 3])) -> Vec<RenderVoxel> {
        keys()
            .iter()
            .map(|key| {
                let (density, rgb) = f(key.i as i32, key.j as i32, key.k as i32);
                RenderVoxel {
                    centre: ROOT.centre_f32(*key),
                    size: ROOT.voxel_size(key.level) as f32,
                    density,
                    rgb,
                }
            })
            .collect()
    }

    /// A checkered floor one voxel thick, and a 0.3 m tall box on it.
    fn truth() -> Vec<RenderVoxel> {
        grid(|i, j, k| {
            let in_box = (3..6).contains(&i) && (4..7).contains(&j) && k <= 2;
            let solid = k == 0 || in_box;
            let checker = (i + j + k) % 2 == 0;
            let rgb = match (in_box, checker) {
                (true, true) => [0.9, 0.2, 0.1],
                (true, false) => [0.6, 0.1, 0.1],
                (false, true) => [0.9, 0.9, 0.9],
                (false, false) => [0.2, 0.3, 0.6],
            };
            ([if solid { 4.0 } else { -10.0 }; 8], rgb)
        })
    }

    #[test]
    fn fitting_views_of_a_box_on_a_floor_recovers_its_depth() {
        let truth = truth();
        // Nine views from above, on a 3 x 3 grid: parallax is the only depth cue.
        let frames: Vec<Frame> = (0..9)
            .map(|n| {
                let (x, y) = ((n % 3) as f64 * 0.4 - 0.4, (n / 3) as f64 * 0.4 - 0.4);
                Frame::looking_down_for_tests(DVec3::new(x, y, 1.6), 48, 48, 40.0)
            })
            .collect();
        let images: Vec<Vec<[f32; 3]>> = frames
            .iter()
            .map(|f| render_view(&truth, f, 3, [0.0; 3]).colour)
            .collect();
        let targets: Vec<Target> = frames
            .iter()
            .zip(&images)
            .map(|(frame, rgb)| Target { frame, rgb })
            .collect();
        // SVRaster's initialisation: empty space (density -10), grey.
        let mut field = grid(|_, _, _| ([-10.0; 8], [0.5; 3]));
        let options = TrainOptions {
            iterations: 600,
            rays_per_iteration: 2048,
            ..Default::default()
        };
        let mut losses = Vec::new();
        let leaves = LeafIndex::new(ROOT, &keys());
        let last = train(&mut field, &leaves, &targets, &options, |_, l| {
            losses.push(l)
        });
        assert!(last < 0.2 * losses[0], "loss {} -> {last}", losses[0]);
        // The centre view's depth where the truth is opaque: within a voxel, mostly.
        let centre = &frames[4];
        let want = render_view(&truth, centre, 3, [0.0; 3]);
        let got = render_view(&field, centre, 3, [0.0; 3]);
        let mut errors: Vec<f32> = (0..want.depth.len())
            .filter(|&p| want.transmittance[p] < 0.01 && got.transmittance[p] < 0.5)
            .map(|p| {
                let d = |v: &crate::image::View| v.depth[p] / (1.0 - v.transmittance[p]);
                (d(&got) - d(&want)).abs()
            })
            .collect();
        let opaque = want.transmittance.iter().filter(|&&t| t < 0.01).count();
        errors.sort_by(f32::total_cmp);
        let median = errors[errors.len() / 2];
        eprintln!(
            "depth error: median {median:.3} m over {} of {opaque} opaque pixels; loss {} -> {last}",
            errors.len(),
            losses[0]
        );
        assert!(
            errors.len() as f32 > 0.9 * opaque as f32,
            "{} of {opaque} pixels became opaque",
            errors.len()
        );
        assert!(median < 0.05, "median depth error {median} m");
    }
}
