//! Where a batch of rays is rendered and backpropagated: [`CpuKernel`] (rayon over rays,
//! [`render`](crate::render)'s exact code) and [`GpuKernel`](crate::gpu::GpuKernel) (wgpu,
//! `shaders/radiance_*.wgsl`) are siblings behind [`RayKernel`]; [`kernel`] picks one per
//! training run from the [`ComputeDevice`], and the trainer does not know which it got.
//!
//! The split of work: the caller finds each ray's voxels (the octree walk) and the colour
//! each shows it (spherical harmonics), both cheap next to compositing; the kernel
//! composites the rays and, given the loss's gradient at their outputs, returns each
//! hit's gradient ([`HitGrad`]), which the caller scatters onto the field.

use lesv_gpu::{ComputeDevice, GpuError};
use rayon::prelude::*;

use crate::gpu::GpuKernel;
use crate::render::{Hit, HitGrad, OutputGrad, Ray, RayOutput, RenderVoxel, Trace, trace};

/// Rays and the voxels each crosses, front to back: ray `r`'s hits are
/// `hits[offsets[r]..offsets[r + 1]]`, hit `n` showing colour `colours[n]`.
#[derive(Clone, Debug, Default)]
pub struct RayBatch {
    pub rays: Vec<Ray>,
    pub offsets: Vec<u32>,
    pub hits: Vec<Hit>,
    pub colours: Vec<[f32; 3]>,
}

impl RayBatch {
    pub fn new() -> RayBatch {
        RayBatch {
            offsets: vec![0],
            ..Default::default()
        }
    }

    /// Appends a ray with its hits (front to back) and their colours.
    pub fn push(&mut self, ray: Ray, hits: &[Hit], colours: &[[f32; 3]]) {
        assert_eq!(hits.len(), colours.len(), "one colour per hit");
        self.rays.push(ray);
        self.hits.extend_from_slice(hits);
        self.colours.extend_from_slice(colours);
        self.offsets.push(self.hits.len() as u32);
    }

    /// Appends `other`'s rays after this batch's.
    pub fn append(&mut self, other: &RayBatch) {
        let base = self.hits.len() as u32;
        self.rays.extend_from_slice(&other.rays);
        self.hits.extend_from_slice(&other.hits);
        self.colours.extend_from_slice(&other.colours);
        self.offsets
            .extend(other.offsets.iter().skip(1).map(|o| o + base));
    }

    pub fn len(&self) -> usize {
        self.rays.len()
    }

    pub fn is_empty(&self) -> bool {
        self.rays.is_empty()
    }

    /// The hit indices of ray `r`.
    pub fn range(&self, r: usize) -> std::ops::Range<usize> {
        self.offsets[r] as usize..self.offsets[r + 1] as usize
    }

    /// Whether the batch is well formed for `voxels`: offsets rising from 0 to the hit
    /// count, every hit naming a voxel, one colour per hit. Kernels refuse batches that
    /// are not (a GPU kernel would otherwise read out of bounds).
    pub fn check(&self, voxels: usize) -> Result<(), KernelError> {
        let fail = |what: &str| Err(KernelError::Invalid(what.to_string()));
        if self.offsets.len() != self.rays.len() + 1 || self.offsets.first() != Some(&0) {
            return fail("offsets must start at 0 and hold one entry more than the rays");
        }
        if self.offsets.windows(2).any(|w| w[0] > w[1])
            || *self.offsets.last().unwrap() as usize != self.hits.len()
        {
            return fail("offsets must rise to the number of hits");
        }
        if self.colours.len() != self.hits.len() {
            return fail("one colour per hit");
        }
        if self.hits.iter().any(|h| h.voxel >= voxels) {
            return fail("a hit names a voxel that does not exist");
        }
        Ok(())
    }
}

impl RayBatch {
    /// Whether `grads` holds one output gradient per ray.
    pub fn check_grads(&self, grads: &[OutputGrad]) -> Result<(), KernelError> {
        if grads.len() == self.len() {
            return Ok(());
        }
        Err(KernelError::Invalid(format!(
            "{} output gradients for {} rays",
            grads.len(),
            self.len()
        )))
    }
}

/// What the forward pass gives: one output per ray, and each hit's largest blending
/// weight along its ray (SVRaster's `max_w`, the pruning statistic).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Forward {
    pub outputs: Vec<RayOutput>,
    pub max_weight: Vec<f32>,
}

#[derive(Debug, thiserror::Error)]
pub enum KernelError {
    #[error(transparent)]
    Gpu(#[from] GpuError),
    #[error("invalid ray batch: {0}")]
    Invalid(String),
}

/// Where rays are composited.
pub trait RayKernel: Send + Sync {
    /// "cpu" or the GPU's name, for reports.
    fn name(&self) -> String;
    /// Composites every ray of `batch` through `voxels` with `samples` density samples
    /// per chord, over `background`.
    fn trace<'a>(
        &'a self,
        voxels: &'a [RenderVoxel],
        batch: &'a RayBatch,
        samples: usize,
        background: [f32; 3],
    ) -> Result<Box<dyn TracedBatch + 'a>, KernelError>;
}

/// A traced batch: its forward pass, and the backward pass of any loss over it.
pub trait TracedBatch: Send {
    fn forward(&self) -> &Forward;
    /// Each hit's gradient (in the batch's hit order) of a loss whose gradient at ray
    /// `r`'s outputs is `grads[r]`.
    fn backward(&self, grads: &[OutputGrad]) -> Result<Vec<HitGrad>, KernelError>;
}

/// The kernel for `device`, chosen once per training run.
pub fn kernel(device: ComputeDevice) -> Result<Box<dyn RayKernel>, KernelError> {
    Ok(match device.resolve()? {
        Some(gpu) => Box::new(GpuKernel::new(gpu)),
        None => Box::new(CpuKernel),
    })
}

/// Rays in parallel on the CPU, each by [`trace`] and [`Trace::backward`].
pub struct CpuKernel;

struct CpuTraced<'a> {
    batch: &'a RayBatch,
    traces: Vec<Trace>,
    forward: Forward,
    background: [f32; 3],
}

impl RayKernel for CpuKernel {
    fn name(&self) -> String {
        "cpu".into()
    }

    fn trace<'a>(
        &'a self,
        voxels: &'a [RenderVoxel],
        batch: &'a RayBatch,
        samples: usize,
        background: [f32; 3],
    ) -> Result<Box<dyn TracedBatch + 'a>, KernelError> {
        batch.check(voxels.len())?;
        let per_ray: Vec<(Trace, RayOutput, Vec<f32>)> = (0..batch.len())
            .into_par_iter()
            .map(|r| {
                let range = batch.range(r);
                let traced = trace(voxels, &batch.hits[range.clone()], &batch.rays[r], samples);
                let mut weights = vec![0.0f32; range.len()];
                let output = traced.render(&batch.colours[range], background, Some(&mut weights));
                (traced, output, weights)
            })
            .collect();
        let mut forward = Forward {
            outputs: Vec::with_capacity(batch.len()),
            max_weight: Vec::with_capacity(batch.hits.len()),
        };
        let mut traces = Vec::with_capacity(batch.len());
        for (traced, output, weights) in per_ray {
            traces.push(traced);
            forward.outputs.push(output);
            forward.max_weight.extend(weights);
        }
        Ok(Box::new(CpuTraced {
            batch,
            traces,
            forward,
            background,
        }))
    }
}

impl TracedBatch for CpuTraced<'_> {
    fn forward(&self) -> &Forward {
        &self.forward
    }

    fn backward(&self, grads: &[OutputGrad]) -> Result<Vec<HitGrad>, KernelError> {
        self.batch.check_grads(grads)?;
        let per_ray: Vec<Vec<HitGrad>> = (0..self.batch.len())
            .into_par_iter()
            .map(|r| {
                let mut out = Vec::new();
                self.traces[r].backward(
                    &self.batch.colours[self.batch.range(r)],
                    self.background,
                    &grads[r],
                    &mut out,
                );
                out
            })
            .collect();
        Ok(per_ray.into_iter().flatten().collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    fn ray(x: f32) -> Ray {
        Ray {
            origin: Vec3::new(x, 0.0, 0.0),
            dir: Vec3::Z,
            depth_scale: 1.0,
        }
    }

    fn hit(voxel: usize) -> Hit {
        Hit {
            voxel,
            a: voxel as f32,
            b: voxel as f32 + 0.5,
        }
    }

    #[test]
    fn appended_batches_are_the_batch_of_all_their_rays() {
        let (mut first, mut second, mut whole) =
            (RayBatch::new(), RayBatch::new(), RayBatch::new());
        let rays: [(f32, Vec<Hit>); 4] = [
            (0.0, vec![hit(0), hit(2)]),
            (1.0, vec![]),
            (2.0, vec![hit(1)]),
            (3.0, vec![hit(3), hit(0), hit(2)]),
        ];
        for (n, (x, hits)) in rays.iter().enumerate() {
            let colours = vec![[*x; 3]; hits.len()];
            whole.push(ray(*x), hits, &colours);
            let half = if n < 2 { &mut first } else { &mut second };
            half.push(ray(*x), hits, &colours);
        }
        let mut appended = first.clone();
        appended.append(&second);
        assert_eq!(appended.offsets, [0, 2, 2, 3, 6]);
        assert_eq!(appended.offsets, whole.offsets);
        assert_eq!(appended.hits, whole.hits);
        assert_eq!(appended.colours, whole.colours);
        assert_eq!(appended.range(3), 3..6);
        appended.check(4).unwrap();
        // A hit past the voxels is refused.
        assert!(appended.check(3).is_err());
        // Appending an empty batch changes nothing.
        let before = appended.offsets.clone();
        appended.append(&RayBatch::new());
        assert_eq!(appended.offsets, before);
    }
}
