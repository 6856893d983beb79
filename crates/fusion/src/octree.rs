//! Passes 1 and 2 of a run, over every frame's depth: the scene's extent and pixel
//! footprint, which fix the [`Grid`] (voxel size, beta, root cube), then the octree's
//! leaves, allocated where depth samples land at the level their footprint asks for.

use glam::DVec3;
use itertools::{EitherOrBoth, Itertools};
use lesv_scene::{DepthMap, Frame};
use lesv_volume::{RootCube, VoxelKey};
use rayon::prelude::*;
use rustc_hash::FxHashSet;

use crate::frames::{Depth, FrameStore};
use crate::progress::{Progress, Stage};
use crate::{FusionError, FusionOptions, Run};

/// The voxel grid of a run.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Grid {
    pub root: RootCube,
    /// The finest octree level (edge `voxel_size`).
    pub level: u32,
    /// Metres.
    pub voxel_size: f64,
    /// Depth tolerance of the fusion weight, metres.
    pub beta: f64,
    /// Bounds (metres) of the back-projected depth: where the scene's surfaces are.
    pub points: (DVec3, DVec3),
}

/// What pass 1 learns: the bounds of the back-projected depth, each frame's median pixel
/// footprint (metres per pixel at its median depth), and the feature width.
pub(crate) struct Extent {
    lo: DVec3,
    hi: DVec3,
    footprints: Vec<f64>,
    pub dim: usize,
}

/// Pass 1: bounds of the back-projected depth, the pixel footprint, and D.
pub(crate) fn measure(store: &mut FrameStore, run: &Run) -> Result<Extent, FusionError> {
    let frame_count = store.scene().frames.len();
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    let mut footprints = Vec::with_capacity(frame_count);
    // Bounds and the median do not depend on the order of the pixels.
    let measured = map_frame_depths(store, Stage::ReadingFrames, run, |frame, depth| {
        let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        let mut depths = Vec::with_capacity(depth.data.len());
        let columns = PixelRays::new(frame, depth);
        for row in 0..depth.height {
            for_each_point_in_row(frame, depth, &columns, row, |p, z| {
                lo = lo.min(p);
                hi = hi.max(p);
                depths.push(z);
            });
        }
        let footprint = (!depths.is_empty()).then(|| {
            let mid = depths.len() / 2;
            let median = *depths.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
            median / frame.intrinsics.fx.max(frame.intrinsics.fy)
        });
        (lo, hi, footprint)
    })?;
    for (frame_lo, frame_hi, footprint) in measured {
        lo = lo.min(frame_lo);
        hi = hi.max(frame_hi);
        footprints.extend(footprint);
    }
    let dim = store
        .feature_dim()
        .ok_or_else(|| FusionError::Invalid("the scene has no frames".into()))?;
    if footprints.is_empty() {
        return Err(FusionError::Invalid(format!(
            "{}: no frame has any valid depth; check depth_file_path and depth_unit_scale_factor",
            store.scene().dir.display()
        )));
    }
    Ok(Extent {
        lo,
        hi,
        footprints,
        dim,
    })
}

/// `x.log2().floor().max(0.0) as u32`, read from `x`'s exponent bits where that is sure
/// to agree (a finite `x >= 1` more than 2^-40 below the next power of two, where log2's
/// rounding cannot reach it), else that formula itself: log2 ran for every depth pixel
/// of both octree passes, a tenth of their time.
fn floor_log2_at_least_0(x: f64) -> u32 {
    const MANTISSA: u64 = (1 << 52) - 1;
    if x >= 1.0 && x.is_finite() {
        let bits = x.to_bits();
        if bits & MANTISSA < MANTISSA - (1 << 12) {
            return ((bits >> 52) as u32) - 1023;
        }
    }
    x.log2().floor().max(0.0) as u32
}

impl Grid {
    /// The voxel size (given, or twice the median footprint), beta, and the root cube.
    pub fn choose(extent: Extent, options: &FusionOptions) -> Result<Grid, FusionError> {
        let Extent {
            lo,
            hi,
            mut footprints,
            ..
        } = extent;
        let voxel_size = match options.voxel_size {
            Some(v) if v.is_finite() && v > 0.0 => v,
            Some(v) => {
                return Err(FusionError::Invalid(format!(
                    "voxel size {v} must be a positive number of metres"
                )));
            }
            None => {
                let mid = footprints.len() / 2;
                let median = *footprints.select_nth_unstable_by(mid, f64::total_cmp).1;
                ((2.0 * median * 1000.0).round() / 1000.0).max(0.001)
            }
        };
        let beta = options.beta.unwrap_or(voxel_size);
        if !(beta.is_finite() && beta > 0.0) {
            return Err(FusionError::Invalid(format!(
                "beta {beta} must be a positive number of metres"
            )));
        }
        let (root, level) = RootCube::covering(lo, hi, voxel_size).ok_or_else(|| {
            FusionError::Invalid(format!(
                "a voxel size of {voxel_size} m is too fine for a scene {:.1} m across (at most 2^18 voxels per axis)",
                (hi - lo).max_element()
            ))
        })?;

        Ok(Grid {
            root,
            level,
            voxel_size,
            beta,
            points: (lo, hi),
        })
    }
}

/// Pass 2: the octree's leaves, sorted (Morton order).
pub(crate) fn allocate_leaves(
    store: &mut FrameStore,
    grid: &Grid,
    run: &Run,
) -> Result<Vec<u64>, FusionError> {
    let options = run.options;
    let Grid {
        root,
        level,
        voxel_size,
        ..
    } = *grid;
    // Pass 2: allocate leaves of the octree. Each depth sample asks for the level whose
    // voxel edge matches its pixel footprint (`footprint_scale * z / f`, clamped to the
    // octree's levels); a voxel that would contain finer voxels asked for elsewhere is
    // split instead (its samples go down to the first level with no finer voxel inside),
    // so the leaves are disjoint.
    if !(1..=8).contains(&options.octree_levels) {
        return Err(FusionError::Invalid(format!(
            "octree levels {} must be between 1 and 8",
            options.octree_levels
        )));
    }
    let min_level = level.saturating_sub(options.octree_levels - 1);
    let wanted_level = |z: f32, frame: &Frame| -> u32 {
        let footprint =
            options.footprint_scale * z as f64 / frame.intrinsics.fx.max(frame.intrinsics.fy);
        let levels_up = floor_log2_at_least_0(footprint / voxel_size);
        level.saturating_sub(levels_up).max(min_level)
    };
    // One pass over the frames finds every depth sample's finest cell and the level it
    // asks for (deduplicated: a sample key, see `sample_key`); the voxels asked for
    // block their ancestors as they come. The leaves then follow from the sample keys
    // alone: a second pass over the frames would project every pixel again to get the
    // same cells (`locate` at a coarser level is the finest cell shifted, exactly: the
    // levels' edges differ by powers of two).
    // The sample keys are one sorted, distinct list that each group of frames' own
    // (sorted, distinct) keys merge into: a stream through memory, where a hash set of
    // them missed the cache on nearly every insert (room-200: 7.3 M keys offered, 740 k
    // distinct, 0.39 s of the pass on one core).
    // FxHash for the blocked ancestors: the keys are already well-mixed integers, and
    // SipHash was most of this pass.
    let mut samples: Vec<u64> = Vec::new();
    let mut merged: Vec<u64> = Vec::new();
    let mut blocked: FxHashSet<u64> = FxHashSet::default();
    let sample = |frame: &Frame, p: DVec3, z: f32| {
        root.locate(p, level)
            .map(|cell| sample_key(cell, wanted_level(z, frame)))
    };
    for_each_frame_keys(store, Stage::PlanningOctree, run, sample, |found| {
        merged.clear();
        merged.reserve(samples.len() + found.len());
        for entry in samples.iter().merge_join_by(&found, |a, b| a.cmp(b)) {
            let key = match entry {
                EitherOrBoth::Left(&key) | EitherOrBoth::Both(&key, _) => {
                    merged.push(key);
                    continue;
                }
                EitherOrBoth::Right(&key) => key,
            };
            merged.push(key);
            let (cell, wanted) = split_sample_key(key, level);
            // Every strict ancestor of a wanted voxel must not be a leaf. Walk up from
            // the parent; an ancestor already blocked has its own ancestors blocked too
            // (they were added with it), so stop there.
            for up in (min_level..wanted).rev() {
                if !blocked.insert(coarser(cell, up).encode()) {
                    break;
                }
            }
        }
        std::mem::swap(&mut samples, &mut merged);
    })?;
    frame_progress(run, Stage::AllocatingVoxels, 0, 1)?;
    // A sample's leaf: the voxel it asks for, or the first finer one not blocked.
    let leaf = |key: &u64| {
        let (cell, mut at) = split_sample_key(*key, level);
        while at < level && blocked.contains(&coarser(cell, at).encode()) {
            at += 1;
        }
        coarser(cell, at).encode()
    };
    drop(merged);
    let mut keys: Vec<u64> = samples.par_iter().map(leaf).collect();
    drop((samples, blocked));
    keys.par_sort_unstable();
    keys.dedup();

    Ok(keys)
}

/// A depth sample as one `u64`: its finest cell's key with the level bits holding the
/// level the sample asks for instead (`wanted <= cell.level`).
fn sample_key(cell: VoxelKey, wanted: u32) -> u64 {
    debug_assert!(wanted <= cell.level);
    (cell.encode() & !LEVEL_MASK) | wanted as u64
}

/// Inverse of [`sample_key`], given the finest level: the cell and the wanted level.
fn split_sample_key(key: u64, finest: u32) -> (VoxelKey, u32) {
    let cell = VoxelKey::decode((key & !LEVEL_MASK) | finest as u64).expect("keys made here");
    (cell, (key & LEVEL_MASK) as u32)
}

/// The low bits of an encoded key that hold its level (see lesv_volume's key layout).
const LEVEL_MASK: u64 = 0x1f;

/// The voxel of `level` (no finer than `cell`'s) that contains `cell`.
fn coarser(cell: VoxelKey, level: u32) -> VoxelKey {
    let shift = cell.level - level;
    VoxelKey {
        level,
        i: cell.i >> shift,
        j: cell.j >> shift,
        k: cell.k >> shift,
    }
}

/// Between frames of a pass over the scene: stops if cancelled, else reports `stage` at
/// frame `k` of `total`.
pub(crate) fn frame_progress(
    run: &Run,
    stage: Stage,
    k: usize,
    total: usize,
) -> Result<(), FusionError> {
    run.check_cancelled()?;
    (run.progress)(Progress {
        stage,
        done: k as u64,
        total: total as u64,
        voxels: 0,
        tile: 0,
        tiles: 1,
        training: None,
    });
    Ok(())
}

/// `key(frame, world point, z)` of every valid depth pixel of every frame
/// ([`depth_point_keys`]), handed to `consume` a group of frames at a time, in order, as
/// one sorted list without repeats. `consume` is serial: the next group's keys are
/// found and merged (a frame a core) while it takes the last group's.
fn for_each_frame_keys(
    store: &mut FrameStore,
    stage: Stage,
    run: &Run,
    key: impl Fn(&Frame, DVec3, f32) -> Option<u64> + Sync,
    mut consume: impl FnMut(Vec<u64>) + Send,
) -> Result<(), FusionError> {
    let mut pending: Option<Vec<u64>> = None;
    for_each_frame_group(store, stage, run, |frames, depths| {
        let last = pending.take();
        let (keys, ()) = rayon::join(
            || {
                (frames.par_iter().zip(depths))
                    .map(|(frame, depth)| depth_point_keys(frame, depth, |p, z| key(frame, p, z)))
                    .reduce(Vec::new, |a, b| a.into_iter().merge(b).dedup().collect())
            },
            || last.into_iter().for_each(&mut consume),
        );
        pending = Some(keys);
    })?;
    pending.into_iter().for_each(consume);
    Ok(())
}

/// `measure(frame, depth)` of every frame, in order, the frames of a group on every core.
fn map_frame_depths<T: Send>(
    store: &mut FrameStore,
    stage: Stage,
    run: &Run,
    measure: impl Fn(&Frame, &DepthMap) -> T + Sync,
) -> Result<Vec<T>, FusionError> {
    let mut out = Vec::with_capacity(store.scene().frames.len());
    for_each_frame_group(store, stage, run, |frames, depths| {
        let measured: Vec<T> = (frames.par_iter().zip(depths))
            .map(|(frame, depth)| measure(frame, depth))
            .collect();
        out.extend(measured);
    })?;
    Ok(out)
}

/// Loads the frames a few at a time, in order (reporting `stage` progress), and hands
/// each group's frames and depth maps to `visit`. A group is decoded on every core (four
/// frames a core, as frames take unequal times to decode), and its frames are worked on
/// a frame a core too: one frame's depth is too little work to split by rows.
fn for_each_frame_group(
    store: &mut FrameStore,
    stage: Stage,
    run: &Run,
    mut visit: impl FnMut(&[Frame], &[Depth]),
) -> Result<(), FusionError> {
    let frames = &store.scene().frames;
    let ahead = 4 * rayon::current_num_threads().max(1);
    for start in (0..frames.len()).step_by(ahead) {
        let group = start..(start + ahead).min(frames.len());
        frame_progress(run, stage, start, frames.len())?;
        store.load_ahead(group.clone())?;
        let depths = (group.clone())
            .map(|k| store.depth(k))
            .collect::<Result<Vec<_>, _>>()?;
        visit(&frames[group], &depths);
    }
    Ok(())
}

/// `key(world point, z)` of every valid depth pixel, sorted, without repeats:
/// neighbouring pixels (across rows too) mostly give the same voxel, so the caller's set
/// sees a fraction of the pixels.
fn depth_point_keys(
    frame: &Frame,
    depth: &DepthMap,
    key: impl Fn(DVec3, f32) -> Option<u64>,
) -> Vec<u64> {
    let columns = PixelRays::new(frame, depth);
    let mut out: Vec<u64> = Vec::new();
    for row in 0..depth.height {
        for_each_point_in_row(frame, depth, &columns, row, |p, z| {
            // A pixel mostly gives its left neighbour's voxel: skipped before the sort.
            if let Some(k) = key(p, z)
                && out.last() != Some(&k)
            {
                out.push(k);
            }
        });
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// Calls `visit(world point, z)` for every valid depth pixel of `row`, at the pixel's
/// centre.
fn for_each_point_in_row(
    frame: &Frame,
    depth: &DepthMap,
    columns: &PixelRays,
    row: u32,
    mut visit: impl FnMut(DVec3, f32),
) {
    let y = frame.ray_y((row as f64 + 0.5) * columns.sy);
    let values = &depth.data[(row * depth.width) as usize..][..depth.width as usize];
    for (&z, &x) in values.iter().zip(&columns.x) {
        if z.is_finite() {
            visit(frame.unproject_ray(x, y, z as f64), z);
        }
    }
}

/// [`Frame::ray_x`] of each depth column's centre, found once a frame (see
/// [`for_each_point_in_row`]), and the rows' pixel pitch in the image.
struct PixelRays {
    x: Vec<f64>,
    sy: f64,
}

impl PixelRays {
    fn new(frame: &Frame, depth: &DepthMap) -> PixelRays {
        let k = frame.intrinsics;
        let sx = k.width as f64 / depth.width as f64;
        PixelRays {
            x: (0..depth.width)
                .map(|col| frame.ray_x((col as f64 + 0.5) * sx))
                .collect(),
            sy: k.height as f64 / depth.height as f64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::{coarser, floor_log2_at_least_0, sample_key, split_sample_key};
    use glam::DVec3;
    use lesv_volume::RootCube;

    #[test]
    fn a_coarser_level_locates_the_finest_cell_shifted() {
        // The leaves are derived from finest cells alone; this is what makes that exact,
        // including points on and next to cell faces.
        let root = RootCube {
            origin: DVec3::new(-2.37, 0.11, -7.9),
            root_size: 13.312,
        };
        let finest = 9;
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut next = || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        let edge = root.voxel_size(finest);
        for n in 0..100_000 {
            let mut p = root.origin + DVec3::new(next(), next(), next()) * root.root_size;
            if n % 2 == 0 {
                // Snap to a face of the finest grid, then nudge by an ulp or two.
                p.x = root.origin.x + ((p.x - root.origin.x) / edge).round() * edge;
                p.x = match n % 6 {
                    0 => p.x.next_down(),
                    2 => p.x.next_up(),
                    _ => p.x,
                };
            }
            let Some(cell) = root.locate(p, finest) else {
                continue;
            };
            for level in 0..=finest {
                assert_eq!(
                    root.locate(p, level),
                    Some(coarser(cell, level)),
                    "{p:?} at {level}"
                );
                let (back, wanted) = split_sample_key(sample_key(cell, level), finest);
                assert_eq!((back, wanted), (cell, level));
            }
        }
    }

    #[test]
    fn the_exponent_gives_the_levels_log2_gives() {
        let formula = |x: f64| x.log2().floor().max(0.0) as u32;
        let mut values = vec![
            0.0,
            -1.0,
            0.5,
            1.0,
            f64::NAN,
            f64::INFINITY,
            f64::MIN_POSITIVE,
        ];
        // Powers of two and their neighbours a few ulps either side, where log2 rounds.
        for e in 0..60 {
            let p = 2f64.powi(e);
            let mut below = p;
            let mut above = p;
            for _ in 0..5000 {
                below = below.next_down();
                above = above.next_up();
                values.extend([below, above]);
            }
            values.push(p);
        }
        // And spread values (a cheap LCG), as footprints over voxel sizes come.
        let mut state = 0x9e37_79b9_7f4a_7c15u64;
        for _ in 0..200_000 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            values.push((state >> 11) as f64 / (1u64 << 53) as f64 * 300.0);
        }
        for x in values {
            assert_eq!(floor_log2_at_least_0(x), formula(x), "{x:e}");
        }
    }
}
