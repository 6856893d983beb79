//! The geometry stage's backends: TSDF integration and mesh-depth rendering.
//! [`CpuGeometry`] runs `lesv-geometry`'s own code (rayon); [`GpuGeometry`]
//! (`gpu_geometry.rs`, wgpu) is its sibling, checked against it. Marking, the blend and
//! meshing stay on the CPU for both. Chosen once per run by [`geometry_backend`], from
//! the same [`ComputeDevice`] as the fusion backend.

use lesv_geometry::{Mesh, MeshRaster, TsdfGrid, Window};
use lesv_gpu::ComputeDevice;
use lesv_scene::{DepthMap, Frame};
use rayon::prelude::*;

use crate::FusionError;
pub use crate::gpu_geometry::GpuGeometry;

/// Where the geometry stage's per-view work runs.
pub trait GeometryBackend: Sync {
    /// "cpu" or the GPU's name.
    fn name(&self) -> String;
    /// Starts integrating views into `levels`, whose cells are marked (and prepared):
    /// every corner of every level is updated from each view, in the order added.
    fn begin_tsdf<'a>(
        &'a self,
        levels: &'a mut [TsdfGrid],
    ) -> Result<Box<dyn TsdfBatch + 'a>, FusionError>;
    /// `mesh` made ready to be rendered into many views.
    fn mesh_depth<'a>(&'a self, mesh: &'a Mesh) -> Result<Box<dyn MeshDepth + 'a>, FusionError>;
}

/// Views integrated into a tile's levels: added in order, a group at a time, then the
/// sums are in the levels once [`finish`](Self::finish) returns.
pub trait TsdfBatch {
    fn add_views(&mut self, views: &[(&Frame, &DepthMap)]) -> Result<(), FusionError>;
    fn finish(self: Box<Self>) -> Result<(), FusionError>;
}

/// One view to render: the `window` of a `width x height` raster of `frame`.
#[derive(Clone, Copy)]
pub struct RasterView<'a> {
    pub frame: &'a Frame,
    pub width: u32,
    pub height: u32,
    pub window: Window,
}

/// What [`MeshRaster::render`] gives per view: depth over the window (NaN where no
/// triangle covers a pixel) and, when asked for, the incidence.
pub type Rendered = (Vec<f32>, Option<Vec<f32>>);

/// A mesh rendered into views, several at once (a GPU queues them all, then reads back).
pub trait MeshDepth: Sync {
    fn render(
        &self,
        views: &[RasterView<'_>],
        with_incidence: bool,
    ) -> Result<Vec<Rendered>, FusionError>;
}

/// The geometry backend for `device`, chosen once per fusion run.
pub fn geometry_backend(device: ComputeDevice) -> Result<Box<dyn GeometryBackend>, FusionError> {
    Ok(match device.resolve()? {
        Some(gpu) => Box::new(GpuGeometry::new(gpu)),
        None => Box::new(CpuGeometry),
    })
}

/// The geometry stage on the CPU: [`lesv_geometry::integrate_views`] and [`MeshRaster`].
pub struct CpuGeometry;

impl GeometryBackend for CpuGeometry {
    fn name(&self) -> String {
        "cpu".into()
    }

    fn begin_tsdf<'a>(
        &'a self,
        levels: &'a mut [TsdfGrid],
    ) -> Result<Box<dyn TsdfBatch + 'a>, FusionError> {
        Ok(Box::new(CpuTsdf(levels)))
    }

    fn mesh_depth<'a>(&'a self, mesh: &'a Mesh) -> Result<Box<dyn MeshDepth + 'a>, FusionError> {
        Ok(Box::new(CpuMeshDepth(MeshRaster::new(mesh))))
    }
}

struct CpuTsdf<'a>(&'a mut [TsdfGrid]);

impl TsdfBatch for CpuTsdf<'_> {
    fn add_views(&mut self, views: &[(&Frame, &DepthMap)]) -> Result<(), FusionError> {
        lesv_geometry::integrate_views(self.0, views);
        Ok(())
    }

    fn finish(self: Box<Self>) -> Result<(), FusionError> {
        Ok(())
    }
}

struct CpuMeshDepth(MeshRaster);

impl MeshDepth for CpuMeshDepth {
    fn render(
        &self,
        views: &[RasterView<'_>],
        with_incidence: bool,
    ) -> Result<Vec<Rendered>, FusionError> {
        Ok(views
            .par_iter()
            .map(|v| {
                self.0
                    .render(v.frame, v.width, v.height, v.window, with_incidence)
            })
            .collect())
    }
}
