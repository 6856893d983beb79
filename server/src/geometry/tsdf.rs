//! A sparse TSDF at the corners of one octree level, integrated from depth maps.
//!
//! Corners live where depth says a surface is near: every valid depth pixel (subsampled
//! to about one per cell) marks the cells its ray crosses within the truncation band.
//! Each corner is then updated from every view by projection: `sdf = D(pi(x)) - z(x)`,
//! skipped when `sdf < -truncation` (occluded), else `phi += clamp(sdf / truncation,
//! -1, 1)` with weight 1 per view. `phi = sum / weight`; a corner no view saw is NaN.

use glam::DVec3;
use rayon::prelude::*;
use rustc_hash::FxHashMap;

use crate::scene_io::{DepthMap, Frame};

/// Integer corner (or cell) coordinates of one level.
pub type Corner = [i32; 3];

pub struct TsdfGrid {
    /// Edge of one cell, metres.
    pub voxel_size: f64,
    /// Truncation distance, metres.
    pub truncation: f64,
    origin: DVec3,
    index: FxHashMap<Corner, u32>,
    corners: Vec<Corner>,
    phi_sum: Vec<f32>,
    weight: Vec<f32>,
}

impl TsdfGrid {
    pub fn new(origin: DVec3, voxel_size: f64, truncation: f64) -> TsdfGrid {
        TsdfGrid {
            voxel_size,
            truncation,
            origin,
            index: FxHashMap::default(),
            corners: Vec::new(),
            phi_sum: Vec::new(),
            weight: Vec::new(),
        }
    }

    pub fn origin(&self) -> DVec3 {
        self.origin
    }

    pub fn position(&self, c: Corner) -> DVec3 {
        self.origin + DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) * self.voxel_size
    }

    fn cell_of(&self, p: DVec3) -> Corner {
        let q = ((p - self.origin) / self.voxel_size).floor();
        [q.x as i32, q.y as i32, q.z as i32]
    }

    fn add_corner(&mut self, c: Corner) {
        if !self.index.contains_key(&c) {
            self.index.insert(c, self.corners.len() as u32);
            self.corners.push(c);
            self.phi_sum.push(0.0);
            self.weight.push(0.0);
        }
    }

    /// Marks the corners of the cells that the rays of `depth` cross within the band.
    pub fn allocate(&mut self, frame: &Frame, depth: &DepthMap) {
        let k = frame.intrinsics;
        let (sx, sy) = (k.width as f64 / depth.width as f64, k.height as f64 / depth.height as f64);
        let focal = k.fx.max(k.fy) / sx.max(sy);
        let eye = frame.position();
        let mut cells: Vec<Corner> = Vec::new();
        // Pixels are visited on a grid whose pitch is about one cell at the median depth.
        let mut depths: Vec<f32> = depth.data.iter().copied().filter(|d| d.is_finite()).collect();
        if depths.is_empty() {
            return;
        }
        let mid = depths.len() / 2;
        let median = *depths.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
        let stride = ((self.voxel_size * focal / median / 1.5).floor() as u32).max(1);
        let steps = (2.0 * self.truncation / (self.voxel_size * 0.5)).ceil() as i32;
        for row in (0..depth.height).step_by(stride as usize) {
            for col in (0..depth.width).step_by(stride as usize) {
                let z = depth.data[(row * depth.width + col) as usize];
                if !z.is_finite() {
                    continue;
                }
                let (u, v) = ((col as f64 + 0.5) * sx, (row as f64 + 0.5) * sy);
                let surface = frame.unproject(u, v, z as f64);
                let direction = (surface - eye).normalize_or_zero();
                for s in 0..=steps {
                    let t = -self.truncation + s as f64 * (2.0 * self.truncation / steps as f64);
                    cells.push(self.cell_of(surface + direction * t));
                }
            }
        }
        cells.sort_unstable();
        cells.dedup();
        for c in cells {
            for d in 0..8 {
                self.add_corner([c[0] + (d & 1), c[1] + ((d >> 1) & 1), c[2] + ((d >> 2) & 1)]);
            }
        }
    }

    /// Updates every corner from one view.
    pub fn integrate(&mut self, frame: &Frame, depth: &DepthMap) {
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let truncation = self.truncation;
        let (origin, size) = (self.origin, self.voxel_size);
        self.corners
            .par_iter()
            .zip(self.phi_sum.par_iter_mut())
            .zip(self.weight.par_iter_mut())
            .with_min_len(4096)
            .for_each(|((c, phi), weight)| {
                let p = origin + DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) * size;
                let Some((u, v, z)) = frame.project(p) else {
                    return;
                };
                if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                    return;
                }
                let d = depth.at_image_pixel(u, v, w, h) as f64;
                if !d.is_finite() {
                    return;
                }
                let sdf = d - z;
                if sdf < -truncation {
                    return;
                }
                *phi += (sdf / truncation).clamp(-1.0, 1.0) as f32;
                *weight += 1.0;
            });
    }

    pub fn len(&self) -> usize {
        self.corners.len()
    }

    pub fn is_empty(&self) -> bool {
        self.corners.is_empty()
    }

    pub fn corners(&self) -> &[Corner] {
        &self.corners
    }

    /// `(phi, weight)` at a corner: phi NaN when no view saw it (or it was never marked).
    pub fn get(&self, c: Corner) -> (f32, f32) {
        match self.index.get(&c) {
            Some(&i) => {
                let w = self.weight[i as usize];
                (if w > 0.0 { self.phi_sum[i as usize] / w } else { f32::NAN }, w)
            }
            None => (f32::NAN, 0.0),
        }
    }
}
