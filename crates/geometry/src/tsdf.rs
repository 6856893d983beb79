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
use rustc_hash::FxHashMap;

use super::CellBox;
use crate::marks::{BrickBits, Marks, merge_bricks};
use crate::project::{RasterProjector, corner_point};
use crate::rays::RayWalk;
use lesv_scene::{DepthMap, Frame};

/// Integer corner (or cell) coordinates of one level.
pub type Corner = [i32; 3];

pub struct TsdfGrid {
    /// Edge of one cell, metres.
    pub voxel_size: f64,
    /// Truncation distance, metres.
    pub truncation: f64,
    origin: DVec3,
    /// Only cells inside it are marked (a tile and its margin, in this level's cells).
    region: CellBox,
    /// A finite box (metres) holding every cell that can be marked: lets `allocate` skip
    /// the pixels of a view that cannot reach the region.
    limit: Option<(DVec3, DVec3)>,
    /// Cells marked by `allocate` (bit masks of bricks; setting bits costs a fraction of
    /// sorting every hit). Turned into corners at the first `integrate`.
    marks: Marks,
    /// Cells were marked since the corners were last built.
    marked_changed: bool,
    /// In Morton order, so that each run of `CULL` corners is a compact box that a
    /// frame can skip at once when it cannot see it.
    corners: Vec<Corner>,
    /// Bounds (metres) of each run of `CULL` corners.
    cull_bounds: Vec<(DVec3, DVec3)>,
    phi_sum: Vec<f32>,
    weight: Vec<f32>,
}

/// Corners per parallel work item.
const CHUNK: usize = 2048;

/// Corners per culling box: a run of corners far smaller than a work item, as a Morton
/// run of sparse surface corners spans much more space than its count suggests. On the
/// room, boxes of 2048 corners let 18 M of 32 M corner projections through (6 M hit);
/// the box test costs 8 projections, 3% of a run of 256.
const CULL: usize = 256;
const _: () = assert!(CHUNK.is_multiple_of(CULL));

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
pub(crate) fn morton(c: &Corner) -> u64 {
    let spread =
        |v: i32| lesv_volume::morton::spread3((v + MORTON_OFFSET).clamp(0, 0x1f_ffff) as u64);
    spread(c[0]) | (spread(c[1]) << 1) | (spread(c[2]) << 2)
}

/// Inverse of [`morton`].
pub(crate) fn unmorton(key: u64) -> Corner {
    let compact = |x: u64| lesv_volume::morton::compact3(x) as i32 - MORTON_OFFSET;
    [compact(key), compact(key >> 1), compact(key >> 2)]
}

/// Depth-map columns and rows that can show the box `[lo, hi]`: its corners' image
/// bounds when the box is finite and wholly in front of the camera, else everything.
fn pixel_window(
    frame: &Frame,
    lo: DVec3,
    hi: DVec3,
    width: u32,
    height: u32,
    sx: f64,
    sy: f64,
) -> (std::ops::Range<u32>, std::ops::Range<u32>) {
    let all = (0..width, 0..height);
    if !(lo.is_finite() && hi.is_finite()) {
        return all;
    }
    if lo.cmpgt(hi).any() {
        return (0..0, 0..0);
    }
    let Some((u0, u1, v0, v1)) = frame.box_image_bounds(lo, hi) else {
        return all;
    };
    let (u0, u1, v0, v1) = (u0 / sx, u1 / sx, v0 / sy, v1 / sy);
    let clamp = |x: f64, n: u32| x.clamp(0.0, n as f64) as u32;
    (
        clamp(u0.floor() - 1.0, width)..clamp(u1.ceil() + 1.0, width),
        clamp(v0.floor() - 1.0, height)..clamp(v1.ceil() + 1.0, height),
    )
}

/// The median of a depth map's finite values (`None` when it has none): what
/// [`TsdfGrid::allocate`] sets its pixel stride by.
pub fn median_depth(depth: &DepthMap) -> Option<f64> {
    let mut depths: Vec<f32> = depth
        .data
        .iter()
        .copied()
        .filter(|d| d.is_finite())
        .collect();
    if depths.is_empty() {
        return None;
    }
    let mid = depths.len() / 2;
    Some(*depths.select_nth_unstable_by(mid, f32::total_cmp).1 as f64)
}

/// The corners set in `bricks` (Morton key >> 6 -> bit mask of its low 6 bits), in Morton
/// order: bricks in key order, bits in ascending order.
fn corners_of_bricks(bricks: FxHashMap<u64, u64>) -> Vec<Corner> {
    let mut bricks: Vec<(u64, u64)> = bricks.into_iter().collect();
    bricks.par_sort_unstable_by_key(|&(b, _)| b);
    bricks
        .par_iter()
        .flat_map_iter(|&(brick, mut mask)| {
            std::iter::from_fn(move || {
                (mask != 0).then(|| {
                    let bit = mask.trailing_zeros() as u64;
                    mask &= mask - 1;
                    unmorton((brick << 6) | bit)
                })
            })
        })
        .collect()
}

/// Every corner `base + [0, side)^3` of every `base`, in Morton order without repeats.
/// Blocks overlap heavily (the blend's 3^3 fine corners per coarse cell share faces), so
/// the set is kept as brick bit masks, a few bytes per distinct brick, rather than as a
/// list of every repeat to sort (20 bytes per repeat, the peak of a tile's blend).
pub(crate) fn corner_blocks(bases: &[Corner], side: i32) -> Vec<Corner> {
    let bricks = bases
        .par_chunks(1 << 12)
        .fold(FxHashMap::default, |mut out: FxHashMap<u64, u64>, chunk| {
            let mut bits = BrickBits::default();
            for base in chunk {
                for dz in 0..side {
                    for dy in 0..side {
                        for dx in 0..side {
                            let key = morton(&[base[0] + dx, base[1] + dy, base[2] + dz]);
                            bits.set(key, &mut out);
                        }
                    }
                }
            }
            bits.flush(&mut out);
            out
        })
        .reduce(FxHashMap::default, merge_bricks);
    corners_of_bricks(bricks)
}

/// Bit `x + 4y + 16z` of a brick's cell for bit `morton(x, y, z)` (2 bits per axis):
/// the reference [`to_linear`] is tested against.
#[cfg(test)]
const MORTON_TO_LINEAR: [u8; 64] = {
    let mut table = [0u8; 64];
    let mut m = 0;
    while m < 64 {
        let x = (m & 1) | ((m >> 2) & 2);
        let y = ((m >> 1) & 1) | ((m >> 3) & 2);
        let z = ((m >> 2) & 1) | ((m >> 4) & 2);
        table[m] = (x + 4 * y + 16 * z) as u8;
        m += 1;
    }
    table
};

/// Exchanging index bits `i < j` of a 64-bit mask's positions: the lower positions of
/// the pairs (bit `i` set, `j` clear) and how far above them their partners lie.
struct IndexSwap {
    lower: u64,
    delta: u32,
}

impl IndexSwap {
    const fn new(i: u32, j: u32) -> IndexSwap {
        let mut lower = 0u64;
        let mut p = 0;
        while p < 64 {
            if (p >> i) & 1 == 1 && (p >> j) & 1 == 0 {
                lower |= 1 << p;
            }
            p += 1;
        }
        IndexSwap {
            lower,
            delta: (1 << j) - (1 << i),
        }
    }

    /// One delta swap.
    #[inline]
    fn apply(&self, mask: u64) -> u64 {
        let t = ((mask >> self.delta) ^ mask) & self.lower;
        mask ^ t ^ (t << self.delta)
    }
}

const SWAP_1_3: IndexSwap = IndexSwap::new(1, 3);
const SWAP_2_3: IndexSwap = IndexSwap::new(2, 3);
const SWAP_3_4: IndexSwap = IndexSwap::new(3, 4);

/// A brick's mask from Morton layout (index bits x0 y0 z0 x1 y1 z1) to linear layout
/// (x0 x1 y0 y1 z0 z1, bit `x + 4y + 16z`): three exchanges of index bits, a few
/// instructions where walking the set bits through a table took up to 64 steps
/// (building a tile's corners spent most of its time there).
#[inline]
fn to_linear(mask: u64) -> u64 {
    SWAP_3_4.apply(SWAP_2_3.apply(SWAP_1_3.apply(mask)))
}

/// The inverse of [`to_linear`].
#[inline]
fn to_morton(mask: u64) -> u64 {
    SWAP_1_3.apply(SWAP_2_3.apply(SWAP_3_4.apply(mask)))
}

/// A linear-layout brick mask dilated by one step along +x, +y and +z: the eight
/// (brick offset, mask) parts, offset 0 being the brick itself.
fn dilate(mask: u64) -> [([i32; 3], u64); 8] {
    // Bits at the last x, y or z layer of the brick, and how far a step moves a bit.
    const LAST: [u64; 3] = [
        0x8888_8888_8888_8888,
        0xf000_f000_f000_f000,
        0xffff_0000_0000_0000,
    ];
    const STEP: [u32; 3] = [1, 4, 16];
    let mut parts = [([0i32; 3], 0u64); 8];
    parts[0].1 = mask;
    let mut count = 1;
    for axis in 0..3 {
        for p in 0..count {
            let (offset, m) = parts[p];
            let inside = (m & !LAST[axis]) << STEP[axis];
            let across = (m & LAST[axis]) >> (3 * STEP[axis]);
            parts[p].1 = m | inside;
            let mut next = offset;
            next[axis] += 1;
            parts[count + p] = (next, across);
        }
        count *= 2;
    }
    parts
}

impl TsdfGrid {
    pub fn new(origin: DVec3, voxel_size: f64, truncation: f64) -> TsdfGrid {
        TsdfGrid {
            voxel_size,
            truncation,
            origin,
            region: CellBox::ALL,
            limit: None,
            marks: Marks::default(),
            marked_changed: false,
            corners: Vec::new(),
            cull_bounds: Vec::new(),
            phi_sum: Vec::new(),
            weight: Vec::new(),
        }
    }

    /// Marks only cells of `region` (this level's cells) within `limit` (metres).
    pub fn with_region(mut self, region: CellBox, limit: Option<(DVec3, DVec3)>) -> TsdfGrid {
        self.region = region;
        self.limit = limit;
        self
    }

    /// Keeps the marks of the cells within `[lo, hi]` (metres) in a dense array of brick
    /// masks when that takes at most 16 MiB: marking then sets bits in place there, from
    /// every thread, instead of gathering them in maps to merge (the band's cells are hit
    /// by many rays of many views). Cells outside go to the map: what is marked is the
    /// same either way. Call before marking.
    pub fn with_dense_marks(mut self, lo: DVec3, hi: DVec3) -> TsdfGrid {
        assert!(
            self.marks.bricks().is_empty(),
            "TsdfGrid::with_dense_marks after marking"
        );
        let cell = |p: DVec3, round: fn(f64) -> f64| {
            let q = (p - self.origin) / self.voxel_size;
            [q.x, q.y, q.z].map(|v| round(v).clamp(-1e9, 1e9) as i32)
        };
        if lo.is_finite() && hi.is_finite() {
            let (mut lo, mut hi) = (cell(lo, f64::floor), cell(hi, f64::ceil));
            for a in 0..3 {
                lo[a] = lo[a].max(self.region.lo[a]);
                hi[a] = hi[a].min(self.region.hi[a]);
            }
            self.marks = Marks::with_dense_box(lo, hi);
        }
        self
    }

    pub fn origin(&self) -> DVec3 {
        self.origin
    }

    pub fn position(&self, c: Corner) -> DVec3 {
        corner_point(self.origin, self.voxel_size, &c)
    }

    /// Marks the cells that the rays of `depth` cross within the band.
    pub fn allocate(&mut self, frame: &Frame, depth: &DepthMap) {
        if let Some(median) = median_depth(depth) {
            self.allocate_with_median(frame, depth, median);
        }
    }

    /// [`allocate`](Self::allocate) with the depth map's [`median_depth`] known (it sets
    /// the pixel stride, and a scene fused in tiles would otherwise find it again for
    /// every tile and level).
    pub fn allocate_with_median(&mut self, frame: &Frame, depth: &DepthMap, median: f64) {
        mark_views(std::slice::from_mut(self), &[(frame, depth, median)]);
    }

    /// How this level marks from one view: the rows and columns of pixels to walk, and
    /// the walk ([`allocate_with_median`](Self::allocate_with_median)).
    /// `ray_x`: each depth column's [`Frame::ray_x`] (the same for every level).
    fn mark_plan<'a>(
        &self,
        (frame, depth, median): (&'a Frame, &'a DepthMap, f64),
        ray_x: &'a [f64],
    ) -> MarkPlan<'a> {
        let k = frame.intrinsics;
        let (sx, sy) = (
            k.width as f64 / depth.width as f64,
            k.height as f64 / depth.height as f64,
        );
        let focal = k.fx.max(k.fy) / sx.max(sy);
        let eye = frame.position();
        // Pixels are visited on a grid whose pitch is about one cell at the median depth.
        let stride = ((self.voxel_size * focal / median / 1.5).floor() as u32).max(1);
        // Cells within 1.5 cells of the surface along the ray (or the truncation, if
        // shorter), in steps of 3/4 of a cell: enough corners around the zero crossing for
        // the mesh; integration still updates every marked corner from every view.
        let reach = self.truncation.min(1.5 * self.voxel_size);
        let steps = (2.0 * reach / (self.voxel_size * 0.75)).ceil() as i32;
        let (origin, size) = (self.origin, self.voxel_size);
        let inv_size = 1.0 / size;
        let region = self.region;
        // A pixel whose surface point is farther than the band from the region marks
        // nothing there: skip it before walking its ray.
        let (near_lo, near_hi) = region.metres(origin, size);
        let margin = DVec3::splat(reach + size);
        let (mut near_lo, mut near_hi) = (near_lo - margin, near_hi + margin);
        if let Some((lo, hi)) = self.limit {
            (near_lo, near_hi) = (near_lo.max(lo - margin), near_hi.min(hi + margin));
        }
        // Only the pixels where that box can appear (its image's bounds), on the same
        // sampling grid as the whole image.
        let (cols, rows) = pixel_window(frame, near_lo, near_hi, depth.width, depth.height, sx, sy);
        let rows: Vec<u32> = (0..depth.height)
            .step_by(stride as usize)
            .filter(|r| rows.contains(r))
            .collect();
        let cols: Vec<u32> = (0..depth.width)
            .step_by(stride as usize)
            .filter(|c| cols.contains(c))
            .collect();
        let walk = RayWalk {
            frame,
            eye,
            origin,
            inv_size,
            reach,
            steps,
            region,
            near_lo,
            near_hi,
        };
        MarkPlan {
            walk,
            depth,
            rows,
            cols,
            ray_x,
            sy,
        }
    }

    /// Marks the cells of this grid's region that `scene` marked: `scene` is a grid of
    /// the same lattice whose region holds this one's (a whole scene, marked once from
    /// every view), so that a scene fused in tiles walks each view's rays once rather
    /// than once per tile. The cells are those this grid would have marked itself from
    /// the views `scene` was marked from, when its limit was `scene`'s or wider: a cell
    /// is marked by a pixel whose surface lies within the band of it, which the skip
    /// tests of [`allocate_with_median`](Self::allocate_with_median) never drop.
    pub fn mark_from(&mut self, scene: &TsdfGrid) {
        assert!(
            self.voxel_size == scene.voxel_size && self.origin == scene.origin,
            "TsdfGrid::mark_from: another lattice"
        );
        let region = self.region;
        let mut part = FxHashMap::default();
        for (brick, mask) in scene.marks.bricks() {
            // A brick is the 4 x 4 x 4 cells from `base`.
            let base = unmorton(brick << 6);
            let (lo, hi) = (base, base.map(|v| v + 4));
            if (0..3).any(|a| hi[a] <= region.lo[a] || lo[a] >= region.hi[a]) {
                continue;
            }
            let kept = if (0..3).all(|a| region.lo[a] <= lo[a] && hi[a] <= region.hi[a]) {
                mask
            } else {
                let mut kept = 0u64;
                let mut bits = mask;
                while bits != 0 {
                    let bit = bits.trailing_zeros() as u64;
                    bits &= bits - 1;
                    if region.contains(unmorton((brick << 6) | bit)) {
                        kept |= 1 << bit;
                    }
                }
                kept
            };
            if kept != 0 {
                *part.entry(brick).or_default() |= kept;
            }
        }
        self.marks.or_bricks(part);
        self.marked_changed = true;
    }

    /// Turns marked cells into corners; `integrate` calls it when needed.
    pub fn prepare(&mut self) {
        self.build_corners();
    }

    fn build_corners(&mut self) {
        if !self.marked_changed {
            return;
        }
        self.marked_changed = false;
        // (Re)built from scratch: marking after integration would lose sums, so refuse it.
        assert!(
            self.weight.iter().all(|&w| w == 0.0),
            "TsdfGrid: allocate after integrate"
        );
        // The corners of a cell are the cell plus one step along +x, +y, +z: dilate each
        // brick's mask by those steps (bits leaving the brick go to its neighbours).
        let cell_bricks = self.marks.bricks();
        let corners = cell_bricks
            .par_chunks(1 << 12)
            .fold(FxHashMap::default, |mut out: FxHashMap<u64, u64>, chunk| {
                for &(brick, cells) in chunk {
                    let base = unmorton(brick << 6);
                    for (offset, mask) in dilate(to_linear(cells)) {
                        if mask == 0 {
                            continue;
                        }
                        let c = [
                            base[0] + 4 * offset[0],
                            base[1] + 4 * offset[1],
                            base[2] + 4 * offset[2],
                        ];
                        *out.entry(morton(&c) >> 6).or_default() |= to_morton(mask);
                    }
                }
                out
            })
            .reduce(FxHashMap::default, merge_bricks);
        let corners = corners_of_bricks(corners);
        self.phi_sum = vec![0.0; corners.len()];
        self.weight = vec![0.0; corners.len()];
        self.cull_bounds = self.bounds_of(&corners);
        self.corners = corners;
    }

    /// Updates every corner from one view.
    pub fn integrate(&mut self, frame: &Frame, depth: &DepthMap) {
        integrate_views(std::slice::from_mut(self), &[(frame, depth)]);
    }

    pub fn len(&self) -> usize {
        self.corners.len()
    }

    /// The integrated state: corners (Morton order), phi sums and weights, for keeping
    /// a grid outside memory and bringing it back with [`from_parts`](Self::from_parts).
    pub fn parts(&self) -> (&[Corner], &[f32], &[f32]) {
        (&self.corners, &self.phi_sum, &self.weight)
    }

    /// The corners (Morton order) with their phi sums and weights open for writing, the
    /// corners built first if cells were marked since: for a backend that integrates
    /// views elsewhere (a GPU) and hands the sums back.
    pub fn sums_mut(&mut self) -> (&[Corner], &mut [f32], &mut [f32]) {
        self.build_corners();
        (&self.corners, &mut self.phi_sum, &mut self.weight)
    }

    /// A grid integrated elsewhere, from its [`parts`](Self::parts); marks no more cells.
    pub fn from_parts(
        origin: DVec3,
        voxel_size: f64,
        truncation: f64,
        corners: Vec<Corner>,
        phi_sum: Vec<f32>,
        weight: Vec<f32>,
    ) -> TsdfGrid {
        assert!(corners.len() == phi_sum.len() && corners.len() == weight.len());
        let mut grid = TsdfGrid::new(origin, voxel_size, truncation);
        grid.cull_bounds = grid.bounds_of(&corners);
        (grid.corners, grid.phi_sum, grid.weight) = (corners, phi_sum, weight);
        grid
    }

    fn bounds_of(&self, corners: &[Corner]) -> Vec<(DVec3, DVec3)> {
        corners
            .par_chunks(CULL)
            .map(|chunk| {
                chunk.iter().fold(
                    (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
                    |(lo, hi), &c| {
                        let p = self.position(c);
                        (lo.min(p), hi.max(p))
                    },
                )
            })
            .collect()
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
    /// A binary search over the Morton-ordered corners.
    pub fn get(&self, c: Corner) -> (f32, f32) {
        let key = morton(&c);
        match self.corners.binary_search_by_key(&key, morton) {
            Ok(i) => self.at(i),
            Err(_) => (f32::NAN, 0.0),
        }
    }
}

/// One level's marking from one view ([`TsdfGrid::mark_plan`]).
struct MarkPlan<'a> {
    walk: RayWalk<'a>,
    depth: &'a DepthMap,
    /// The pixel rows and columns walked.
    rows: Vec<u32>,
    cols: Vec<u32>,
    /// Each depth column's [`Frame::ray_x`], and the raster's row scale.
    ray_x: &'a [f64],
    sy: f64,
}

/// Marks every grid of `levels` from each of `views` (frame, depth, the depth's
/// [`median_depth`]): what [`TsdfGrid::allocate_with_median`] per view and level marks,
/// in one parallel pass over all their pixel rows (marks are a set: order does not
/// matter). One pass per view and level paid a pass's start and its map merge for a few
/// dozen rows.
pub fn mark_views(levels: &mut [TsdfGrid], views: &[(&Frame, &DepthMap, f64)]) {
    // Each column's ray factor once per view, not a division per pixel or per level.
    let ray_x: Vec<Vec<f64>> = views
        .iter()
        .map(|&(frame, depth, _)| {
            let sx = frame.intrinsics.width as f64 / depth.width as f64;
            (0..depth.width)
                .map(|col| frame.ray_x((col as f64 + 0.5) * sx))
                .collect()
        })
        .collect();
    let plans: Vec<(usize, MarkPlan)> = views
        .iter()
        .zip(&ray_x)
        .flat_map(|(&view, ray_x)| {
            levels
                .iter()
                .enumerate()
                .map(move |(l, level)| (l, level.mark_plan(view, ray_x)))
        })
        .collect();
    let rows: Vec<(usize, u32)> = plans
        .iter()
        .enumerate()
        .flat_map(|(p, (_, plan))| plan.rows.iter().map(move |&row| (p, row)))
        .collect();
    let dense: Vec<_> = levels.iter().map(|l| l.marks.dense()).collect();
    let empty = || vec![FxHashMap::default(); levels.len()];
    let marked = rows
        .par_iter()
        .fold(empty, |mut maps: Vec<FxHashMap<u64, u64>>, &(p, row)| {
            let (l, plan) = &plans[p];
            let (bricks, dense) = (&mut maps[*l], dense[*l]);
            let mut bits = BrickBits::default();
            let ray_y = plan.walk.frame.ray_y((row as f64 + 0.5) * plan.sy);
            let width = plan.depth.width as usize;
            let depths = &plan.depth.data[row as usize * width..][..width];
            plan.walk
                .row(&plan.cols, plan.ray_x, ray_y, depths, &mut |cell| {
                    if !dense.is_some_and(|d| d.set(cell)) {
                        bits.set(morton(&cell), bricks);
                    }
                });
            bits.flush(bricks);
            maps
        })
        .reduce(empty, |a, b| {
            a.into_iter()
                .zip(b)
                .map(|(a, b)| merge_bricks(a, b))
                .collect()
        });
    for (level, marked) in levels.iter_mut().zip(marked) {
        level.marks.or_bricks(marked);
        level.marked_changed = true;
    }
}

/// Updates every corner of every grid of `levels` from each of `views`, in order: the
/// sums [`TsdfGrid::integrate`] per view and level would give, bit for bit (each
/// corner's terms are added in view order). One parallel pass takes all the views: each
/// work item is a run of one level's corners, updated from every view while it is in
/// cache, rather than one pass per view and level that walks every run again for each
/// (on one thread, the 200-view room's TSDF took 3.09 s against 3.82 s).
pub fn integrate_views(levels: &mut [TsdfGrid], views: &[(&Frame, &DepthMap)]) {
    let projectors: Vec<RasterProjector> = views
        .iter()
        .map(|&(frame, depth)| RasterProjector::new(frame, depth.width, depth.height))
        .collect();
    let mut items = Vec::new();
    for level in levels.iter_mut() {
        level.build_corners();
        let TsdfGrid {
            truncation,
            origin,
            voxel_size,
            corners,
            cull_bounds,
            phi_sum,
            weight,
            ..
        } = level;
        let runs = corners
            .chunks(CHUNK)
            .zip(phi_sum.chunks_mut(CHUNK))
            .zip(weight.chunks_mut(CHUNK))
            .zip(cull_bounds.chunks(CHUNK / CULL));
        items.extend(runs.map(|(((corners, phi), weight), bounds)| {
            (
                *truncation,
                *origin,
                *voxel_size,
                corners,
                phi,
                weight,
                bounds,
            )
        }));
    }
    items
        .into_par_iter()
        .for_each(|(truncation, origin, size, corners, phi, weight, bounds)| {
            let runs = corners
                .chunks(CULL)
                .zip(phi.chunks_mut(CULL))
                .zip(weight.chunks_mut(CULL));
            for (((corners, phi), weight), &(lo, hi)) in runs.zip(bounds) {
                for (&(frame, depth), projector) in views.iter().zip(&projectors) {
                    if !frame.may_see_box(lo, hi) {
                        continue;
                    }
                    projector.for_each_hit(origin, size, corners, |i, pixel, z| {
                        let d = depth.data[pixel] as f64;
                        if !d.is_finite() {
                            return;
                        }
                        let sdf = d - z;
                        if sdf < -truncation {
                            return;
                        }
                        phi[i] += (sdf / truncation).clamp(-1.0, 1.0) as f32;
                        weight[i] += 1.0;
                    });
                }
            }
        });
}

#[cfg(test)]
mod tests;
