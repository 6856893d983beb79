//! Sparse-voxel radiance fields after SVRaster (Sun et al., CVPR 2025), the method's
//! source of geometry for scenes captured without depth (issue 17): density at each
//! voxel's corners, volume rendering front to back through the octree's leaves, and the
//! gradient that trains them.
//!
//! Now, on the CPU:
//! - `render`: one ray through voxels, and its exact gradient;
//! - `image`: whole views through voxels binned to tiles;
//! - `octree`: the leaves along a ray, by walking the octree;
//! - `train`: fitting an octree's leaves to posed images (photometric loss, Adam), each
//!   random ray walking the octree;
//! - `sh`: spherical-harmonic colour (not yet used by the renderer).
//!
//! To come: corner densities shared between neighbours, SH colour in rendering and
//! training, D-SSIM, subdivision and pruning, the wgpu kernels, and the rendered depth
//! handed to fusion. Depends on `lesv-scene` (cameras) and `lesv-volume` (octree keys).

pub mod image;
pub mod octree;
pub mod render;
pub mod sh;
pub mod train;

pub use image::{TileBins, View, pixel_ray, render_view, tile_bins};
pub use octree::LeafIndex;
pub use train::{Target, TrainOptions, train};

pub use render::{
    Hit, OutputGrad, Ray, RayOutput, RenderVoxel, VoxelGrads, backward, exp_linear_11, hits,
    render, trilinear_weights,
};
