//! Sparse-voxel radiance fields after SVRaster (Sun et al., CVPR 2025), the method's
//! source of geometry for scenes captured without depth (issue 17): density on the grid
//! points of the octree's leaves, spherical-harmonic colour, volume rendering front to
//! back, the gradient that trains them, and the depth maps fusion takes from them.
//!
//! - `render`: one ray through voxels, and its exact gradient;
//! - `image`: whole views through voxels binned to tiles;
//! - `kernel`: batches of rays composited and backpropagated, on the CPU (rayon) or the
//!   GPU (`gpu`, wgpu; `shaders/radiance_*.wgsl`), behind one trait;
//! - `octree`: the leaves along a ray, by walking the octree;
//! - `field`: the trainable field (shared corner densities, SH), split and pruned;
//! - `prior`: the monocular depth prior's loss and alignment;
//! - `train`: fitting a field to posed images (L1 + D-SSIM, Adam, adaptive voxels);
//! - `columns`: a trained field as the volume's optional radiance columns;
//! - `depth`: a trained field made ready to render: depth maps, held-out colour;
//! - `reconstruct`: the build stage: train on a scene's frames, render depth for those
//!   without, checkpoint and resume;
//! - `store`: the field's layout on disk (checkpoints, `--svraster` imports);
//! - `sh`: spherical-harmonic colour.
//!
//! Depends on `lesv-scene` (cameras, depth maps) and `lesv-volume` (octree keys).

pub mod columns;
pub mod depth;
pub mod field;
pub mod gpu;
pub mod image;
pub mod kernel;
pub mod octree;
pub mod prior;
pub mod reconstruct;
pub mod render;
pub mod sh;
pub mod store;
pub mod train;

pub use columns::{FieldSampler, field_of_volume};
pub use depth::FieldRenderer;
pub use field::Field;
pub use image::{TileBins, View, image_ray, pixel_ray, render_view, tile_bins};
pub use kernel::{CpuKernel, Forward, KernelError, RayBatch, RayKernel, TracedBatch, kernel};
pub use octree::LeafIndex;
pub use reconstruct::{
    MonoDepth, ReconstructError, ReconstructOptions, ReconstructReport, Reconstructed,
    needs_reconstruction, reconstruct,
};
pub use train::{Photometric, Target, TrainOptions, TrainStatus, Trainer, train};

pub use render::{
    Hit, HitGrad, OutputGrad, Ray, RayOutput, RenderVoxel, Trace, backward, exp_linear_11, hits,
    render, render_lit, trace, trilinear_weights,
};
