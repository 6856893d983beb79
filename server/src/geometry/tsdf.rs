//! A sparse TSDF at the corners of one octree level, integrated from depth maps.
//!
//! Corners live where depth says a surface is near: every valid depth pixel (subsampled
//! to about one per cell) marks the cells its ray crosses within 1.5 cells of the surface
//! (or the truncation, if shorter).
//! Each corner is then updated from every view by projection: `sdf = D(pi(x)) - z(x)`,
//! skipped when `sdf < -truncation` (occluded), else `phi += clamp(sdf / truncation,
//! -1, 1)` with weight 1 per view. `phi = sum / weight`; a corner no view saw is NaN.

use glam::DVec3;
use rayon::prelude::*;

use crate::scene_io::{DepthMap, Frame};

/// Integer corner (or cell) coordinates of one level.
pub type Corner = [i32; 3];

pub struct TsdfGrid {
    /// Edge of one cell, metres.
    pub voxel_size: f64,
    /// Truncation distance, metres.
    pub truncation: f64,
    origin: DVec3,
    /// Morton keys of the cells marked by `allocate`, turned into corners at the first
    /// `integrate`.
    marked: Vec<u64>,
    /// Length of `marked` after its last deduplication.
    marked_unique: usize,
    /// In Morton order, so that each run of `CHUNK` corners is a compact box that a
    /// frame can skip at once when it cannot see it.
    corners: Vec<Corner>,
    /// Bounds (metres) of each run of `CHUNK` corners.
    chunk_bounds: Vec<(DVec3, DVec3)>,
    phi_sum: Vec<f32>,
    weight: Vec<f32>,
}

/// Corners per culling box and per parallel work item.
const CHUNK: usize = 2048;

/// `items` sorted by Morton key without repeats: equal cells end up adjacent, and runs
/// of corners come out spatially compact. Sorts the 8-byte keys, not the corners.
fn sorted_unique(items: Vec<Corner>) -> Vec<Corner> {
    let keys: Vec<u64> = items.into_par_iter().map(|c| morton(&c)).collect();
    unique_keys(keys).into_par_iter().map(unmorton).collect()
}

/// Sorted, without repeats.
fn unique_keys(mut keys: Vec<u64>) -> Vec<u64> {
    keys.par_sort_unstable();
    keys.dedup();
    keys
}

/// `corners` in Morton order without repeats, in place. Sorting the 8-byte keys is
/// several times faster than comparing coordinate triples, and the order keeps
/// neighbours close for the hash lookups that follow.
pub(crate) fn sort_dedup_corners(corners: &mut Vec<Corner>) {
    *corners = sorted_unique(std::mem::take(corners));
}

/// Corner coordinates are offset by this before interleaving, so that the few cells a
/// band reaches outside the root cube (negative indices) keep distinct keys. The finest
/// level has at most 2^18 cells per axis; 21 bits per axis leave room on both sides.
const MORTON_OFFSET: i32 = 1 << 19;

/// Interleaved bits of a corner.
fn morton(c: &Corner) -> u64 {
    fn spread(v: i32) -> u64 {
        let mut x = (v + MORTON_OFFSET).clamp(0, 0x1f_ffff) as u64;
        x = (x | (x << 32)) & 0x1f00000000ffff;
        x = (x | (x << 16)) & 0x1f0000ff0000ff;
        x = (x | (x << 8)) & 0x100f00f00f00f00f;
        x = (x | (x << 4)) & 0x10c30c30c30c30c3;
        (x | (x << 2)) & 0x1249249249249249
    }
    spread(c[0]) | (spread(c[1]) << 1) | (spread(c[2]) << 2)
}

/// Inverse of [`morton`].
fn unmorton(key: u64) -> Corner {
    fn compact(mut x: u64) -> i32 {
        x &= 0x1249249249249249;
        x = (x | (x >> 2)) & 0x10c30c30c30c30c3;
        x = (x | (x >> 4)) & 0x100f00f00f00f00f;
        x = (x | (x >> 8)) & 0x1f0000ff0000ff;
        x = (x | (x >> 16)) & 0x1f00000000ffff;
        x = (x | (x >> 32)) & 0x1f_ffff;
        x as i32 - MORTON_OFFSET
    }
    [compact(key), compact(key >> 1), compact(key >> 2)]
}

impl TsdfGrid {
    pub fn new(origin: DVec3, voxel_size: f64, truncation: f64) -> TsdfGrid {
        TsdfGrid {
            voxel_size,
            truncation,
            origin,
            marked: Vec::new(),
            marked_unique: 0,
            corners: Vec::new(),
            chunk_bounds: Vec::new(),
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

    /// Marks the cells that the rays of `depth` cross within the band.
    pub fn allocate(&mut self, frame: &Frame, depth: &DepthMap) {
        let k = frame.intrinsics;
        let (sx, sy) = (
            k.width as f64 / depth.width as f64,
            k.height as f64 / depth.height as f64,
        );
        let focal = k.fx.max(k.fy) / sx.max(sy);
        let eye = frame.position();
        // Pixels are visited on a grid whose pitch is about one cell at the median depth.
        let mut depths: Vec<f32> = depth
            .data
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .collect();
        if depths.is_empty() {
            return;
        }
        let mid = depths.len() / 2;
        let median = *depths.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
        let stride = ((self.voxel_size * focal / median / 1.5).floor() as u32).max(1);
        // Cells within 1.5 cells of the surface along the ray (or the truncation, if
        // shorter), in steps of 3/4 of a cell: enough corners around the zero crossing for
        // the mesh; integration still updates every marked corner from every view.
        let reach = self.truncation.min(1.5 * self.voxel_size);
        let steps = (2.0 * reach / (self.voxel_size * 0.75)).ceil() as i32;
        let (origin, size) = (self.origin, self.voxel_size);
        let rows: Vec<u32> = (0..depth.height).step_by(stride as usize).collect();
        let cells: Vec<u64> = rows
            .par_iter()
            .flat_map_iter(|&row| {
                let mut out = Vec::new();
                for col in (0..depth.width).step_by(stride as usize) {
                    let z = depth.data[(row * depth.width + col) as usize];
                    if !z.is_finite() {
                        continue;
                    }
                    let (u, v) = ((col as f64 + 0.5) * sx, (row as f64 + 0.5) * sy);
                    let surface = frame.unproject(u, v, z as f64);
                    let direction = (surface - eye).normalize_or_zero();
                    for s in 0..=steps {
                        let t = -reach + s as f64 * (2.0 * reach / steps as f64);
                        let q = ((surface + direction * t - origin) / size).floor();
                        out.push(morton(&[q.x as i32, q.y as i32, q.z as i32]));
                    }
                }
                // Neighbouring pixels and steps of one row mostly land in the same cells:
                // drop those repeats here, in cache, so the frame-wide list (sorted again
                // later) is a fraction of the size.
                out.sort_unstable();
                out.dedup();
                out
            })
            .collect();
        self.marked.extend(cells);
        // Views overlap: most cells are marked by many frames. Deduplicate whenever the
        // list has doubled since the last pass, so memory stays near the unique count.
        if self.marked.len() > 2 * self.marked_unique.max(1 << 16) {
            self.marked = unique_keys(std::mem::take(&mut self.marked));
            self.marked_unique = self.marked.len();
        }
    }

    /// Turns marked cells into corners; `integrate` calls it when needed.
    pub fn prepare(&mut self) {
        self.build_corners();
    }

    fn build_corners(&mut self) {
        if self.marked.is_empty() {
            return;
        }
        let cells: Vec<Corner> = unique_keys(std::mem::take(&mut self.marked))
            .into_par_iter()
            .map(unmorton)
            .collect();
        // Expand cells to corners chunk by chunk: Morton-sorted cells share most corners
        // with their chunk's neighbours, so deduplicating each chunk first keeps the list
        // near the final size instead of 8 times it.
        let mut expanded: Vec<Corner> = cells
            .par_chunks(1 << 15)
            .flat_map_iter(|chunk| {
                let corners: Vec<Corner> = chunk
                    .iter()
                    .flat_map(|c| {
                        (0..8).map(move |d| {
                            [c[0] + (d & 1), c[1] + ((d >> 1) & 1), c[2] + ((d >> 2) & 1)]
                        })
                    })
                    .collect();
                let mut keys: Vec<u64> = corners.iter().map(morton).collect();
                keys.sort_unstable();
                keys.dedup();
                keys.into_iter().map(unmorton)
            })
            .collect();
        drop(cells);
        expanded.append(&mut self.corners);
        let corners = sorted_unique(expanded);
        // (Re)built from scratch: marking after integration would lose sums, so refuse it.
        assert!(
            self.weight.iter().all(|&w| w == 0.0),
            "TsdfGrid: allocate after integrate"
        );
        self.phi_sum = vec![0.0; corners.len()];
        self.weight = vec![0.0; corners.len()];
        self.chunk_bounds = corners
            .chunks(CHUNK)
            .map(|chunk| {
                let (lo, hi) = chunk.iter().fold(
                    (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
                    |(lo, hi), c| {
                        let p = self.origin
                            + DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) * self.voxel_size;
                        (lo.min(p), hi.max(p))
                    },
                );
                (lo, hi)
            })
            .collect();
        self.corners = corners;
    }

    /// Updates every corner from one view.
    pub fn integrate(&mut self, frame: &Frame, depth: &DepthMap) {
        self.build_corners();
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let truncation = self.truncation;
        let (origin, size) = (self.origin, self.voxel_size);
        self.corners
            .par_chunks(CHUNK)
            .zip(self.phi_sum.par_chunks_mut(CHUNK))
            .zip(self.weight.par_chunks_mut(CHUNK))
            .zip(self.chunk_bounds.par_iter())
            .for_each(|(((corners, phi), weight), &(lo, hi))| {
                if !frame.may_see_box(lo, hi) {
                    return;
                }
                for (i, c) in corners.iter().enumerate() {
                    let p = origin + DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) * size;
                    let Some((u, v, z)) = frame.project(p) else {
                        continue;
                    };
                    if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
                        continue;
                    }
                    let d = depth.at_image_pixel(u, v, w, h) as f64;
                    if !d.is_finite() {
                        continue;
                    }
                    let sdf = d - z;
                    if sdf < -truncation {
                        continue;
                    }
                    phi[i] += (sdf / truncation).clamp(-1.0, 1.0) as f32;
                    weight[i] += 1.0;
                }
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

    /// The weight of every corner, in `corners()` order (0 where no view saw it).
    pub fn weights(&self) -> &[f32] {
        &self.weight
    }

    /// `(phi, weight)` of corner number `i` (in `corners()` order).
    pub fn at(&self, i: usize) -> (f32, f32) {
        let w = self.weight[i];
        (
            if w > 0.0 {
                self.phi_sum[i] / w
            } else {
                f32::NAN
            },
            w,
        )
    }

    /// `(phi, weight)` at a corner: phi NaN when no view saw it (or it was never marked).
    /// A binary search over the Morton-ordered corners; for many lookups at once, see
    /// [`lookup_sorted`](Self::lookup_sorted).
    pub fn get(&self, c: Corner) -> (f32, f32) {
        let key = morton(&c);
        match self.corners.binary_search_by_key(&key, morton) {
            Ok(i) => self.at(i),
            Err(_) => (f32::NAN, 0.0),
        }
    }

    /// [`get`](Self::get) of every corner of `sorted` (Morton order, no repeats), by
    /// walking both sorted lists side by side: no hash map of the corners is needed.
    pub fn lookup_sorted(&self, sorted: &[Corner]) -> Vec<(f32, f32)> {
        sorted
            .par_chunks(1 << 15)
            .flat_map_iter(|chunk| {
                let first = morton(&chunk[0]);
                let mut i = self.corners.partition_point(|c| morton(c) < first);
                chunk.iter().map(move |c| {
                    let key = morton(c);
                    while i < self.corners.len() && morton(&self.corners[i]) < key {
                        i += 1;
                    }
                    if i < self.corners.len() && self.corners[i] == *c {
                        self.at(i)
                    } else {
                        (f32::NAN, 0.0)
                    }
                })
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn morton_keys_round_trip_and_order_without_collisions() {
        let corners: Vec<Corner> = vec![
            [0, 0, 0],
            [-3, 5, 7],
            [-1, -1, -1],
            [262_144, 1, 2],
            [5, -40, 9],
            [5, -40, 9],
        ];
        for c in &corners {
            assert_eq!(unmorton(morton(c)), *c);
        }
        let unique = sorted_unique(corners.clone());
        assert_eq!(
            unique.len(),
            5,
            "one duplicate removed, negatives kept apart"
        );
        let keys: Vec<u64> = unique.iter().map(morton).collect();
        assert!(keys.windows(2).all(|w| w[0] < w[1]));
    }
}
