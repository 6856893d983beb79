//! Sparse-voxel radiance fields after SVRaster (Sun et al., CVPR 2025), the method's
//! source of geometry for scenes captured without depth (issue 17): density at each
//! voxel's corners, volume rendering front to back through the octree's leaves, and the
//! gradient that trains them.
//!
//! Now, on the CPU: the rendering of one ray and its exact gradient (`render`), whole
//! views through tile-binned voxels (`image`), and fitting voxels to posed images with
//! the photometric loss and Adam (`train`). To come: shared corner densities,
//! spherical-harmonic colour, D-SSIM, subdivision and pruning, the wgpu kernels, and the
//! rendered depth handed to fusion. Depends on `lesv-scene` (cameras) only.

pub mod image;
pub mod render;
pub mod train;

pub use image::{TileBins, View, pixel_ray, render_view, tile_bins};
pub use train::{Target, TrainOptions, train};

pub use render::{
    Hit, OutputGrad, Ray, RayOutput, RenderVoxel, VoxelGrads, backward, exp_linear_11, hits,
    render, trilinear_weights,
};
