//! Scene geometry (README.md, "Formats", **Fusion** steps 2-3): a sparse TSDF at the corners of several
//! octree levels, their multi-level blend, the mesh of its zero level set, and that
//! mesh's depth rendered into each view, which gives every pixel its confidence.
//!
//! Depends on `scene_io` only (frames and depth maps in); `fusion` drives it.

mod avx;
mod blend;
mod bricks;
mod marks;
mod mesh;
mod project;
mod raster_corners;
mod rays;
mod render;
mod tsdf;
mod window;

use glam::DVec3;
use serde::Serialize;

pub use blend::{
    Field, FieldReader, WeightHistogram, blend_levels, blend_levels_with, blend_value, level_tau,
    quantile, single_level,
};
pub use mesh::{
    EdgeTally, IndexedPart, Mesh, MeshBoundary, OwnedPart, surface_nets, surface_nets_in,
};
pub use project::{RasterHit, RasterProjector, corner_point};
pub use render::{
    DepthFit, MIN_FIT_PIXELS, MeshRaster, confidence, fit_depth, fit_depth_in, render_depth,
    render_depth_incidence, valid_pixels,
};
pub use tsdf::{Corner, TsdfGrid, integrate_views, mark_views, median_depth};
pub use window::{ImageBounds, PointRuns, Window, Within};

/// Knobs of the geometry stage; defaults in [`Default`].
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct GeometryOptions {
    /// TSDF levels: the finest (cells of the finest voxel size) and `levels - 1`
    /// coarser ones, each twice the previous. 1 = the finest level alone.
    pub levels: u32,
    /// Truncation distance in cells of each level.
    pub truncation_voxels: f64,
    /// Quantile of the finest level's corner weights that sets `tau`.
    pub tau_q: f64,
    /// Temperature `T` of the blend's sigmoid (relative to `tau`).
    pub temperature: f64,
    /// `sigma` of the confidence `exp(-|D_mesh - D| / (2 sigma))`, metres; `None` = half
    /// the finest voxel size (confidence falls by e per voxel of disagreement). On the
    /// noisy synthetic room that beat sigma = one voxel (e.g. mIoU 85.3 vs 84.2, seed 0).
    pub sigma: Option<f64>,
}

impl Default for GeometryOptions {
    fn default() -> Self {
        GeometryOptions {
            levels: 3,
            truncation_voxels: 3.0,
            tau_q: 0.3,
            temperature: 0.5,
            sigma: None,
        }
    }
}

impl GeometryOptions {
    pub fn validate(&self) -> Result<(), String> {
        if !(1..=6).contains(&self.levels) {
            return Err(format!("levels {} must be between 1 and 6", self.levels));
        }
        if !(self.truncation_voxels.is_finite() && self.truncation_voxels >= 1.0) {
            return Err(format!(
                "truncation of {} cells must be at least 1",
                self.truncation_voxels
            ));
        }
        if !(0.0..=1.0).contains(&self.tau_q) {
            return Err(format!("tau_q {} must be in [0, 1]", self.tau_q));
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(format!(
                "temperature T {} must be positive",
                self.temperature
            ));
        }
        if let Some(s) = self.sigma.filter(|s| !(s.is_finite() && *s > 0.0)) {
            return Err(format!("sigma {s} must be a positive number of metres"));
        }
        Ok(())
    }
}

/// Empty TSDF grids for `options.levels` levels, finest first, each marking only the
/// cells of `region` (finest-level cells; every level takes the cells that overlap it)
/// inside `limit` (metres; a finite box lets marking skip pixels that cannot reach it).
pub fn tsdf_levels(
    origin: DVec3,
    finest_voxel_size: f64,
    options: &GeometryOptions,
    region: CellBox,
    limit: Option<(DVec3, DVec3)>,
) -> Vec<TsdfGrid> {
    (0..options.levels)
        .map(|l| {
            let size = finest_voxel_size * f64::from(1u32 << l);
            TsdfGrid::new(origin, size, size * options.truncation_voxels)
                .with_region(region.coarser(l), limit)
        })
        .collect()
}

/// A box of cells `[lo, hi)` of one level; `i32::MIN` / `i32::MAX` leave a side open.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct CellBox {
    pub lo: [i32; 3],
    pub hi: [i32; 3],
}

impl CellBox {
    /// Every cell.
    pub const ALL: CellBox = CellBox {
        lo: [i32::MIN; 3],
        hi: [i32::MAX; 3],
    };

    pub fn contains(&self, c: Corner) -> bool {
        (0..3).all(|a| self.lo[a] <= c[a] && c[a] < self.hi[a])
    }

    /// Grown by `cells` on every closed side (negative: shrunk).
    pub fn grown(&self, cells: i32) -> CellBox {
        let side = |v: i32, by: i32| {
            if v == i32::MIN || v == i32::MAX {
                v
            } else {
                v.saturating_add(by)
            }
        };
        CellBox {
            lo: self.lo.map(|v| side(v, -cells)),
            hi: self.hi.map(|v| side(v, cells)),
        }
    }

    /// The cells of the level `level` steps coarser that overlap this box.
    pub fn coarser(&self, level: u32) -> CellBox {
        let up = |v: i32| {
            if v == i32::MAX {
                v
            } else {
                ((v as i64 + (1i64 << level) - 1) >> level) as i32
            }
        };
        CellBox {
            lo: self.lo.map(|v| if v == i32::MIN { v } else { v >> level }),
            hi: self.hi.map(up),
        }
    }

    /// The box in metres for cells of `voxel_size` from `origin`, open sides at infinity.
    pub fn metres(&self, origin: DVec3, voxel_size: f64) -> (DVec3, DVec3) {
        let at = |v: i32, open: f64| {
            if v == i32::MIN || v == i32::MAX {
                open
            } else {
                v as f64 * voxel_size
            }
        };
        let lo = self.lo.map(|v| at(v, f64::NEG_INFINITY));
        let hi = self.hi.map(|v| at(v, f64::INFINITY));
        (origin + DVec3::from(lo), origin + DVec3::from(hi))
    }
}

impl Field {
    /// Trilinear sample at world point `p` (corners at `origin + c * voxel_size`); NaN
    /// when a corner with weight is unknown.
    pub fn sample(&self, origin: DVec3, p: DVec3) -> f32 {
        self.reader().sample(origin, p)
    }
}

impl FieldReader<'_> {
    /// [`Field::sample`].
    pub fn sample(&mut self, origin: DVec3, p: DVec3) -> f32 {
        let q = (p - origin) / self.voxel_size;
        let base = q.floor();
        let f = q - base;
        let b = [base.x as i32, base.y as i32, base.z as i32];
        let mut sum = 0f64;
        for d in 0..8 {
            let step = [d & 1, (d >> 1) & 1, (d >> 2) & 1];
            let w = [f.x, f.y, f.z]
                .iter()
                .zip(step)
                .map(|(&t, s)| if s == 1 { t } else { 1.0 - t })
                .product::<f64>();
            if w == 0.0 {
                continue;
            }
            let v = self.get([b[0] + step[0], b[1] + step[1], b[2] + step[2]]);
            if v.is_nan() {
                return f32::NAN;
            }
            sum += w * v as f64;
        }
        sum as f32
    }
}

/// What the geometry stage made, for reports.
#[derive(Clone, Debug, Default, Serialize)]
pub struct GeometryReport {
    pub levels: u32,
    /// TSDF corners per level, finest first.
    pub corners: Vec<usize>,
    pub mesh_vertices: usize,
    pub mesh_triangles: usize,
    /// Open edges and holes of the mesh (compare `levels` 1, the finest level alone,
    /// with the multi-level blend).
    pub mesh_boundary: MeshBoundary,
    pub sigma: f64,
    pub seconds: f64,
}

/// Helpers the unit tests share.
#[cfg(test)]
pub(crate) mod test_util {
    use crate::Corner;
    use glam::{DMat4, DQuat, DVec3};
    use lesv_scene::{Frame, Intrinsics};

    /// A 320 x 240 camera, off-centre and not square, rotated and placed as given.
    pub fn frame(rotation: DQuat, position: DVec3) -> Frame {
        let intrinsics = Intrinsics {
            fx: 211.3,
            fy: 197.9,
            cx: 161.7,
            cy: 119.2,
            width: 320,
            height: 240,
        };
        Frame::posed(
            "test",
            intrinsics,
            DMat4::from_rotation_translation(rotation, position),
        )
    }

    /// `count` pseudo-random lattice points, each coordinate in `offset..offset + span`
    /// (a fixed linear congruential sequence from `seed`: the same points every run).
    pub fn random_lattice(count: usize, seed: u64, span: u64, offset: i32) -> Vec<Corner> {
        let mut state = seed;
        (0..count)
            .map(|_| {
                state = state
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                let c = |shift: u32| ((state >> shift) % span) as i32 + offset;
                [c(11), c(27), c(43)]
            })
            .collect()
    }
}
