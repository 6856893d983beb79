//! Volume rendering of sparse voxels along one ray, and its gradient, as SVRaster does it
//! (its `cuda/src/forward.cu` and `backward.cu` are the reference for every formula):
//!
//! - a voxel's density at a point is `exp_linear_11` of the trilinear interpolation of
//!   the raw parameters at its 8 corners;
//! - the ray's chord `[a, b]` through the voxel is cut into `samples` equal steps, each
//!   sampled at its middle; step `k` has optical depth `v_k = STEP_SZ_SCALE * step *
//!   density_k` and alpha `1 - exp(-v_k)`;
//! - voxels are composited front to back (ordered by where the ray enters them, which is
//!   the ray order for disjoint leaves): `C = sum T_s alpha_s c_s + T bg`, expected depth
//!   `D = sum T_s alpha_s t_s` (at the steps' middles), until `T < EARLY_STOP_T`.
//!
//! SVRaster composites a voxel's steps as one alpha (`1 - exp(-sum v_k)`, clamped to
//! `MAX_ALPHA`) and weights its depth by the steps' own alphas; compositing the steps one
//! after another, as here, gives the same colour, transmittance and depth, and one code
//! path for any number of samples. A voxel whose whole alpha is under `MIN_ALPHA` is
//! skipped, as there.
//!
//! Everything is f32, as on a GPU; the gradient is checked against finite differences in
//! the tests.

use glam::Vec3;

/// Optical depth per metre of density 1 (SVRaster's `STEP_SZ_SCALE`).
pub const STEP_SZ_SCALE: f32 = 100.0;
/// Largest alpha of one step (SVRaster's `MAX_ALPHA`, there per voxel).
pub const MAX_ALPHA: f32 = 0.99999;
/// A voxel contributing less alpha than this is skipped (SVRaster's `MIN_ALPHA`).
pub const MIN_ALPHA: f32 = 0.00001;
/// Compositing stops once the transmittance falls below this (SVRaster's `EARLY_STOP_T`).
pub const EARLY_STOP_T: f32 = 0.0001;

/// SVRaster's density activation: `x` above 1.1, else `exp(x / 1.1 - 0.9047)`, which
/// meets the line there with the same value and slope.
#[inline]
pub fn exp_linear_11(x: f32) -> f32 {
    if x > 1.1 {
        x
    } else {
        (0.909_090_9 * x - 0.904_689_8).exp()
    }
}

/// The derivative of [`exp_linear_11`].
#[inline]
pub fn exp_linear_11_grad(x: f32) -> f32 {
    if x > 1.1 {
        1.0
    } else {
        0.909_090_9 * (0.909_090_9 * x - 0.904_689_8).exp()
    }
}

/// Trilinear weights of the 8 corners at `q` (the point in the voxel's unit cube), corner
/// `i` at `(i >> 2 & 1, i >> 1 & 1, i & 1)` as in SVRaster's `tri_interp_weight`.
#[inline]
pub fn trilinear_weights(q: Vec3) -> [f32; 8] {
    let (wx, wy, wz) = ([1.0 - q.x, q.x], [1.0 - q.y, q.y], [1.0 - q.z, q.z]);
    std::array::from_fn(|i| wx[(i >> 2) & 1] * wy[(i >> 1) & 1] * wz[i & 1])
}

/// One voxel as the renderer sees it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RenderVoxel {
    pub centre: Vec3,
    /// Edge length.
    pub size: f32,
    /// Raw density parameters at the 8 corners (before `exp_linear_11`).
    pub density: [f32; 8],
    /// Colour (view-independent part; spherical harmonics come on top later).
    pub rgb: [f32; 3],
}

/// A camera ray: `origin + t * dir` with `dir` of unit length; `depth_scale` turns the
/// distance `t` into the depth the output reports (`1 / |d|` for the camera-space
/// direction `d` with z = 1, so depth is z-depth, as SVRaster's `rd_norm_inv`).
#[derive(Clone, Copy, Debug)]
pub struct Ray {
    pub origin: Vec3,
    pub dir: Vec3,
    pub depth_scale: f32,
}

/// Where a ray crosses one voxel: entry and exit distances, `a <= b`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    pub voxel: usize,
    pub a: f32,
    pub b: f32,
}

/// The slab test of SVRaster's `ray_aabb`: entry and exit distances, `None` when the
/// ray misses the cube or it lies behind the origin.
#[inline]
pub fn ray_box(ray: &Ray, centre: Vec3, size: f32) -> Option<(f32, f32)> {
    let inv = ray.dir.recip();
    let r = 0.5 * size;
    let to = centre - ray.origin;
    let t0 = (to - r) * inv;
    let t1 = (to + r) * inv;
    let (lo, hi) = (t0.min(t1), t0.max(t1));
    let a = lo.max_element().max(0.0);
    let b = hi.min_element();
    (a < b).then_some((a, b))
}

/// The voxels of `candidates` that `ray` crosses, front to back.
pub fn hits(
    voxels: &[RenderVoxel],
    candidates: impl IntoIterator<Item = usize>,
    ray: &Ray,
) -> Vec<Hit> {
    let mut out: Vec<Hit> = candidates
        .into_iter()
        .filter_map(|v| {
            let voxel = &voxels[v];
            ray_box(ray, voxel.centre, voxel.size).map(|(a, b)| Hit { voxel: v, a, b })
        })
        .collect();
    out.sort_by(|x, y| x.a.total_cmp(&y.a).then(x.voxel.cmp(&y.voxel)));
    out
}

/// `hits` without what lies nearer than `near` along the ray (a camera's near plane: a
/// voxel the ray crosses there starts at `near`).
pub fn clip_near(hits: &mut Vec<Hit>, near: f32) {
    hits.retain(|h| h.b > near);
    for h in hits.iter_mut() {
        h.a = h.a.max(near);
    }
}

/// What one ray renders to.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayOutput {
    pub colour: [f32; 3],
    /// Expected depth (the steps' alpha-weighted depths, not normalised by opacity).
    pub depth: f32,
    /// Depth of the step where the opacity first reaches one half (SVRaster's median
    /// depth); `f32::INFINITY` where it never does.
    pub median_depth: f32,
    /// What is left after the voxels: the background's weight.
    pub transmittance: f32,
}

/// One composited step: which hit, where its density was sampled, its alpha.
#[derive(Clone, Copy, Debug)]
struct Step {
    /// Index into the ray's hits.
    hit: usize,
    /// Trilinear weights of the sample point.
    weights: [f32; 8],
    /// Interpolated raw density.
    raw: f32,
    /// `STEP_SZ_SCALE * step length`.
    scale: f32,
    alpha: f32,
    /// Whether `alpha` was clamped to `MAX_ALPHA` (no gradient then).
    clamped: bool,
    /// Reported depth of the sample.
    depth: f32,
    /// Distance of the sample along the ray, and the step's length (metres).
    t: f32,
    length: f32,
}

/// Where a ray enters and leaves one voxel: the trilinear weights there and the raw
/// densities (for SVRaster's ascending-density regulariser).
#[derive(Clone, Copy, Debug)]
struct Chord {
    hit: usize,
    entry: [f32; 8],
    exit: [f32; 8],
    raw_entry: f32,
    raw_exit: f32,
}

/// The steps of every voxel of `hits` the renderer composites, in order, with the
/// transmittance before each, up to the early stop.
fn steps(
    voxels: &[RenderVoxel],
    hits: &[Hit],
    ray: &Ray,
    samples: usize,
) -> (Vec<(Step, f32)>, Vec<Chord>) {
    let samples = samples.max(1);
    let mut out = Vec::new();
    let mut chords = Vec::new();
    let mut local = Vec::with_capacity(samples);
    let mut t = 1.0f32;
    for (index, hit) in hits.iter().enumerate() {
        if t < EARLY_STOP_T {
            break;
        }
        let voxel = &voxels[hit.voxel];
        let step = (hit.b - hit.a) / samples as f32;
        let corner = voxel.centre - Vec3::splat(0.5 * voxel.size);
        local.clear();
        let mut optical = 0.0;
        for k in 0..samples {
            let at = hit.a + (k as f32 + 0.5) * step;
            let q = (ray.origin + at * ray.dir - corner) / voxel.size;
            let weights = trilinear_weights(q);
            let raw: f32 = weights.iter().zip(&voxel.density).map(|(w, d)| w * d).sum();
            let scale = STEP_SZ_SCALE * step;
            let v = scale * exp_linear_11(raw);
            optical += v;
            let alpha = 1.0 - (-v).exp();
            local.push(Step {
                hit: index,
                weights,
                raw,
                scale,
                alpha: alpha.min(MAX_ALPHA),
                clamped: alpha > MAX_ALPHA,
                depth: at * ray.depth_scale,
                t: at,
                length: step,
            });
        }
        if 1.0 - (-optical).exp() < MIN_ALPHA {
            continue;
        }
        let at = |t: f32| {
            let weights = trilinear_weights((ray.origin + t * ray.dir - corner) / voxel.size);
            let raw = weights.iter().zip(&voxel.density).map(|(w, d)| w * d).sum();
            (weights, raw)
        };
        let ((entry, raw_entry), (exit, raw_exit)) = (at(hit.a), at(hit.b));
        chords.push(Chord {
            hit: index,
            entry,
            exit,
            raw_entry,
            raw_exit,
        });
        for s in &local {
            out.push((*s, t));
            t *= 1.0 - s.alpha;
        }
    }
    (out, chords)
}

/// Renders `ray` through `hits` (front to back, from [`hits`]) over `background`, each
/// voxel in its own `rgb`.
pub fn render(
    voxels: &[RenderVoxel],
    hits: &[Hit],
    ray: &Ray,
    samples: usize,
    background: [f32; 3],
) -> RayOutput {
    let colours: Vec<[f32; 3]> = hits.iter().map(|h| voxels[h.voxel].rgb).collect();
    render_lit(voxels, hits, &colours, ray, samples, background, None)
}

/// [`render`] with the colour of hit `n` given as `colours[n]` (view-dependent colour
/// evaluated for this ray). With `max_weight`, each hit's largest blending weight
/// `T alpha` along the ray is written to `max_weight[n]` (SVRaster's `max_w`, the
/// pruning statistic).
pub fn render_lit(
    voxels: &[RenderVoxel],
    hits: &[Hit],
    colours: &[[f32; 3]],
    ray: &Ray,
    samples: usize,
    background: [f32; 3],
    max_weight: Option<&mut [f32]>,
) -> RayOutput {
    trace(voxels, hits, ray, samples).render(colours, background, max_weight)
}

/// The steps a ray composites, computed once for both [`Trace::render`] and
/// [`Trace::backward`].
pub struct Trace {
    steps: Vec<(Step, f32)>,
    chords: Vec<Chord>,
    hits: usize,
}

/// Traces `ray` through `hits` with `samples` density samples per voxel chord.
pub fn trace(voxels: &[RenderVoxel], hits: &[Hit], ray: &Ray, samples: usize) -> Trace {
    let (steps, chords) = steps(voxels, hits, ray, samples);
    Trace {
        steps,
        chords,
        hits: hits.len(),
    }
}

impl Trace {
    /// See [`render_lit`].
    pub fn render(
        &self,
        colours: &[[f32; 3]],
        background: [f32; 3],
        mut max_weight: Option<&mut [f32]>,
    ) -> RayOutput {
        let steps = &self.steps;
        let mut colour = [0.0f32; 3];
        let mut depth = 0.0;
        let mut median_depth = f32::INFINITY;
        let mut t = 1.0;
        for (s, before) in steps {
            let w = before * s.alpha;
            for (out, c) in colour.iter_mut().zip(colours[s.hit]) {
                *out += w * c;
            }
            depth += w * s.depth;
            if let Some(max) = max_weight.as_deref_mut() {
                max[s.hit] = max[s.hit].max(w);
            }
            t = before * (1.0 - s.alpha);
            if t <= 0.5 && median_depth == f32::INFINITY {
                median_depth = s.depth;
            }
        }
        for (out, c) in colour.iter_mut().zip(background) {
            *out += t * c;
        }
        RayOutput {
            colour,
            depth,
            median_depth,
            transmittance: t,
        }
    }
}

/// The loss's gradient with respect to a ray's outputs, and the weights of the
/// regularisers that act along it.
#[derive(Clone, Copy, Debug, Default)]
pub struct OutputGrad {
    pub colour: [f32; 3],
    pub depth: f32,
    pub transmittance: f32,
    /// Weight of the distortion loss (Mip-NeRF 360's, as SVRaster's `lambda_dist`):
    /// `sum_ij w_i w_j |t_i - t_j| + 1/3 sum_i w_i^2 len_i` over the steps, metres.
    pub distortion: f32,
    /// Weight of SVRaster's ascending regulariser: each voxel's blending weight times
    /// how much its density falls from where the ray enters to where it leaves
    /// (surfaces are solid behind), the weight held constant as there.
    pub ascending: f32,
}

impl Trace {
    /// The distortion loss of the ray (see [`OutputGrad::distortion`]).
    pub fn distortion(&self) -> f32 {
        let (mut prefix_w, mut prefix_wm, mut loss) = (0.0f32, 0.0f32, 0.0f32);
        for (s, before) in &self.steps {
            let w = before * s.alpha;
            // Pairs with every earlier step, counted twice (i, j and j, i).
            loss += 2.0 * w * (s.t * prefix_w - prefix_wm);
            loss += w * w * s.length / 3.0;
            prefix_w += w;
            prefix_wm += w * s.t;
        }
        loss
    }

    /// The ascending regulariser's value (see [`OutputGrad::ascending`]).
    pub fn ascending(&self) -> f32 {
        let weights = self.hit_weights();
        self.chords
            .iter()
            .map(|c| weights[c.hit] * (c.raw_entry - c.raw_exit).max(0.0))
            .sum()
    }

    /// Each hit's blending weight (its steps' together).
    fn hit_weights(&self) -> Vec<f32> {
        let mut weights = vec![0.0f32; self.hits];
        for (s, before) in &self.steps {
            weights[s.hit] += before * s.alpha;
        }
        weights
    }
}

/// The gradient reaching one hit of a ray.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct HitGrad {
    /// With respect to the voxel's 8 raw corner densities.
    pub density: [f32; 8],
    /// With respect to the colour the voxel showed this ray.
    pub colour: [f32; 3],
    /// `sum |dL/dalpha * alpha|` over its steps: SVRaster's subdivision priority.
    pub priority: f32,
}

/// The gradient of a loss whose gradient at this ray's outputs is `grad`, per hit (as
/// [`render_lit`] rendered it), by a backward sweep over the composited steps: with
/// `R_s` the colour composited behind step `s` (background included) and `RD_s` the
/// depth behind it, `dC/dalpha_s = T_s c_s - R_s / (1 - alpha_s)`, `dD/dalpha_s = T_s
/// t_s - RD_s / (1 - alpha_s)`, `dT/dalpha_s = -T / (1 - alpha_s)`; `dalpha/dv = 1 -
/// alpha`, and the optical depth `v` reaches the corner parameters through
/// `exp_linear_11` and the trilinear weights.
#[allow(clippy::too_many_arguments)]
pub fn backward(
    voxels: &[RenderVoxel],
    hits: &[Hit],
    colours: &[[f32; 3]],
    ray: &Ray,
    samples: usize,
    background: [f32; 3],
    grad: &OutputGrad,
    out: &mut Vec<HitGrad>,
) {
    trace(voxels, hits, ray, samples).backward(colours, background, grad, out)
}

impl Trace {
    /// See [`backward`].
    pub fn backward(
        &self,
        colours: &[[f32; 3]],
        background: [f32; 3],
        grad: &OutputGrad,
        out: &mut Vec<HitGrad>,
    ) {
        out.clear();
        out.resize(self.hits, HitGrad::default());
        let steps = &self.steps;
        let t_end = steps
            .last()
            .map_or(1.0, |(s, before)| before * (1.0 - s.alpha));
        let mut behind = background.map(|c| t_end * c);
        let mut depth_behind = 0.0f32;
        // Distortion: dL/dw_i = 2 sum_j w_j |t_i - t_j| + 2/3 w_i len_i, from the sums
        // of the steps before and after i; it reaches the alphas as a colour would.
        let (total_w, total_wm) = steps.iter().fold((0.0f32, 0.0f32), |(w, wm), (s, b)| {
            (w + b * s.alpha, wm + b * s.alpha * s.t)
        });
        let (mut suffix_w, mut suffix_wm, mut distortion_behind) = (0.0f32, 0.0f32, 0.0f32);
        for (s, before) in steps.iter().rev() {
            let rgb = colours[s.hit];
            let w = before * s.alpha;
            let keep = 1.0 - s.alpha;
            let mut d_alpha = 0.0;
            if grad.distortion != 0.0 {
                let prefix_w = total_w - suffix_w - w;
                let prefix_wm = total_wm - suffix_wm - w * s.t;
                let d_w = grad.distortion
                    * (2.0 * (s.t * (prefix_w - suffix_w) - (prefix_wm - suffix_wm))
                        + 2.0 / 3.0 * w * s.length);
                d_alpha += before * d_w - distortion_behind / keep;
                distortion_behind += w * d_w;
                suffix_w += w;
                suffix_wm += w * s.t;
            }
            let g = &mut out[s.hit];
            for c in 0..3 {
                g.colour[c] += grad.colour[c] * w;
                d_alpha += grad.colour[c] * (before * rgb[c] - behind[c] / keep);
                behind[c] += w * rgb[c];
            }
            d_alpha += grad.depth * (before * s.depth - depth_behind / keep);
            d_alpha -= grad.transmittance * t_end / keep;
            g.priority += (d_alpha * s.alpha).abs();
            if !s.clamped {
                let d_v = d_alpha * keep;
                let d_raw = d_v * s.scale * exp_linear_11_grad(s.raw);
                for (d, w) in g.density.iter_mut().zip(&s.weights) {
                    *d += d_raw * w;
                }
            }
            depth_behind += w * s.depth;
        }
        if grad.ascending != 0.0 {
            let weights = self.hit_weights();
            for c in &self.chords {
                if c.raw_entry > c.raw_exit {
                    let scale = grad.ascending * weights[c.hit];
                    for (d, (a, b)) in out[c.hit]
                        .density
                        .iter_mut()
                        .zip(c.entry.iter().zip(&c.exit))
                    {
                        *d += scale * (a - b);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ray_x(y: f32, z: f32) -> Ray {
        Ray {
            origin: Vec3::new(-1.0, y, z),
            dir: Vec3::X,
            depth_scale: 1.0,
        }
    }

    fn cube(x: f32, density: f32, rgb: [f32; 3]) -> RenderVoxel {
        RenderVoxel {
            centre: Vec3::new(x, 0.0, 0.0),
            size: 0.1,
            density: [density; 8],
            rgb,
        }
    }

    #[test]
    fn the_activation_is_continuous_and_its_slope_matches() {
        for x in [-3.0f32, 0.0, 1.0, 1.0999, 1.1, 1.1001, 4.0] {
            let h = 1e-3;
            let fd = (exp_linear_11(x + h) - exp_linear_11(x - h)) / (2.0 * h);
            assert!(
                (fd - exp_linear_11_grad(x)).abs() < 2e-2,
                "x {x}: {fd} vs {}",
                exp_linear_11_grad(x)
            );
        }
        assert!(
            (exp_linear_11(1.1) - 1.1).abs() < 1e-3,
            "{}",
            exp_linear_11(1.1)
        );
    }

    #[test]
    fn a_uniform_voxel_transmits_exp_of_its_optical_depth_and_samples_agree() {
        let voxels = [cube(0.0, 0.0, [1.0, 0.5, 0.25])];
        let ray = ray_x(0.01, -0.02);
        let hits = hits(&voxels, 0..1, &ray);
        assert_eq!(hits.len(), 1);
        let (a, b) = (hits[0].a, hits[0].b);
        assert!(
            (a - 0.95).abs() < 1e-6 && (b - 1.05).abs() < 1e-6,
            "{a} {b}"
        );
        let expected_t = (-STEP_SZ_SCALE * (b - a) * exp_linear_11(0.0)).exp();
        for samples in [1, 3, 8] {
            let out = render(&voxels, &hits, &ray, samples, [0.0; 3]);
            assert!(
                (out.transmittance - expected_t).abs() < 1e-5,
                "{samples}: {out:?}"
            );
            let opacity = 1.0 - expected_t;
            assert!((out.colour[1] - 0.5 * opacity).abs() < 1e-5, "{out:?}");
        }
        // More samples place the expected depth nearer the entry of a dense voxel.
        let dense = [cube(0.0, 3.0, [1.0; 3])];
        let one = render(&dense, &hits, &ray, 1, [0.0; 3]).depth;
        let many = render(&dense, &hits, &ray, 16, [0.0; 3]).depth;
        assert!((one - 1.0).abs() < 1e-4, "{one}");
        assert!(many < 0.97 && many > 0.95, "{many}");
    }

    #[test]
    fn voxels_composite_front_to_back_whatever_their_order() {
        // An opaque red voxel in front of a green one: red, at the front voxel's depth.
        let voxels = [
            cube(0.5, 0.0, [0.0, 1.0, 0.0]),
            cube(0.0, 5.0, [1.0, 0.0, 0.0]),
        ];
        let ray = ray_x(0.0, 0.0);
        let hits = hits(&voxels, [0, 1], &ray);
        assert_eq!(hits.iter().map(|h| h.voxel).collect::<Vec<_>>(), [1, 0]);
        let out = render(&voxels, &hits, &ray, 3, [0.0, 0.0, 1.0]);
        assert!(
            out.colour[0] > 0.999 && out.colour[1] < 1e-3 && out.transmittance < 1e-3,
            "{out:?}"
        );
        assert!((out.depth - 0.96).abs() < 0.02, "{out:?}");
        // A ray that misses everything sees the background.
        let miss = ray_x(1.0, 1.0);
        let out = render(&voxels, &hits_of(&voxels, &miss), &miss, 3, [0.0, 0.0, 1.0]);
        assert_eq!(out.colour, [0.0, 0.0, 1.0]);
        assert_eq!(out.transmittance, 1.0);
    }

    fn hits_of(voxels: &[RenderVoxel], ray: &Ray) -> Vec<Hit> {
        hits(voxels, 0..voxels.len(), ray)
    }

    /// L = colour . wc + depth * wd + T * wt + distortion * wdist, for fixed weights.
    fn loss(voxels: &[RenderVoxel], ray: &Ray, samples: usize, g: &OutputGrad) -> f32 {
        let out = render(voxels, &hits_of(voxels, ray), ray, samples, [0.2, 0.3, 0.4]);
        let traced = trace(voxels, &hits_of(voxels, ray), ray, samples);
        (0..3).map(|c| out.colour[c] * g.colour[c]).sum::<f32>()
            + out.depth * g.depth
            + out.transmittance * g.transmittance
            + traced.distortion() * g.distortion
    }

    #[test]
    fn the_ascending_regulariser_raises_density_towards_the_exit() {
        // One voxel whose density falls along x: entry corners (x = 0) at 2, exit at 0.
        let mut voxel = cube(0.0, 0.0, [0.5; 3]);
        voxel.density = std::array::from_fn(|c| if c >> 2 == 0 { 2.0 } else { 0.0 });
        let voxels = [voxel];
        let ray = ray_x(0.0, 0.0);
        let hits = hits_of(&voxels, &ray);
        let traced = trace(&voxels, &hits, &ray, 2);
        assert!(traced.ascending() > 0.0);
        let g = OutputGrad {
            ascending: 1.0,
            ..Default::default()
        };
        let mut out = Vec::new();
        traced.backward(&[[0.5; 3]], [0.0; 3], &g, &mut out);
        // Descent lowers the entry corners and raises the exit ones.
        for c in 0..8 {
            let d = out[0].density[c];
            assert!(
                if c >> 2 == 0 { d > 0.0 } else { d < 0.0 },
                "corner {c}: {d}"
            );
        }
        // A voxel whose density rises along the ray is left alone.
        let mut rising = voxels;
        rising[0].density = std::array::from_fn(|c| if c >> 2 == 0 { 0.0 } else { 2.0 });
        let traced = trace(&rising, &hits, &ray, 2);
        assert_eq!(traced.ascending(), 0.0);
        traced.backward(&[[0.5; 3]], [0.0; 3], &g, &mut out);
        assert!(out[0].density.iter().all(|&d| d == 0.0));
    }

    #[test]
    fn the_gradient_matches_finite_differences() {
        // Three overlapping-in-depth voxels of varied corner densities, a slanted ray.
        let voxels: Vec<RenderVoxel> = (0..3)
            .map(|i| RenderVoxel {
                centre: Vec3::new(0.1 * i as f32, 0.0, 0.0),
                size: 0.1,
                density: std::array::from_fn(|k| -3.0 + 0.4 * ((k * 7 + i * 3) % 5) as f32),
                rgb: [0.2 + 0.3 * i as f32, 0.9 - 0.2 * i as f32, 0.5],
            })
            .collect();
        let ray = Ray {
            origin: Vec3::new(-0.5, 0.013, -0.021),
            dir: Vec3::new(1.0, 0.03, 0.05).normalize(),
            depth_scale: 0.9,
        };
        let g = OutputGrad {
            colour: [0.7, -0.4, 0.25],
            depth: 1.3,
            transmittance: -0.6,
            distortion: 2.5,
            ascending: 0.0,
        };
        for samples in [1, 3] {
            let hits = hits_of(&voxels, &ray);
            assert_eq!(hits.len(), 3);
            let colours: Vec<[f32; 3]> = hits.iter().map(|h| voxels[h.voxel].rgb).collect();
            let mut per_hit = Vec::new();
            backward(
                &voxels,
                &hits,
                &colours,
                &ray,
                samples,
                [0.2, 0.3, 0.4],
                &g,
                &mut per_hit,
            );
            // Hits are in ray order; the voxels are too (they line up along x).
            let grads: Vec<HitGrad> = (0..voxels.len())
                .map(|v| per_hit[hits.iter().position(|h| h.voxel == v).unwrap()])
                .collect();
            let h = 1e-2;
            let mut checked = 0;
            for v in 0..voxels.len() {
                // The central difference of the loss along one parameter of voxel v.
                let fd = |param: &dyn Fn(&mut RenderVoxel) -> &mut f32| {
                    let mut plus = voxels.clone();
                    *param(&mut plus[v]) += h;
                    let mut minus = voxels.clone();
                    *param(&mut minus[v]) -= h;
                    (loss(&plus, &ray, samples, &g) - loss(&minus, &ray, samples, &g)) / (2.0 * h)
                };
                for k in 0..8 {
                    let fd = fd(&|voxel| &mut voxel.density[k]);
                    let an = grads[v].density[k];
                    assert!(
                        (fd - an).abs() <= 2e-3 + 0.03 * fd.abs().max(an.abs()),
                        "samples {samples}, voxel {v} corner {k}: finite difference {fd}, gradient {an}"
                    );
                    checked += (an.abs() > 1e-3) as usize;
                }
                for c in 0..3 {
                    let fd = fd(&|voxel| &mut voxel.rgb[c]);
                    let an = grads[v].colour[c];
                    assert!(
                        (fd - an).abs() <= 1e-3 + 0.01 * fd.abs(),
                        "rgb {v}/{c}: {fd} vs {an}"
                    );
                }
            }
            assert!(
                checked >= 12,
                "only {checked} corner gradients were non-trivial"
            );
        }
    }
}
