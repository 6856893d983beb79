//! Passes 1 and 2 of a run, over every frame's depth: the scene's extent and pixel
//! footprint, which fix the [`Grid`] (voxel size, beta, root cube), then the octree's
//! leaves, allocated where depth samples land at the level their footprint asks for.

use glam::DVec3;
use lesv_scene::{DepthMap, Frame};
use lesv_volume::{RootCube, VoxelKey};
use rayon::prelude::*;
use rustc_hash::FxHashSet;

use crate::frames::FrameStore;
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
    for_each_frame_depth(store, Stage::ReadingFrames, run, |frame, depth| {
        let mut depths: Vec<f32> = Vec::new();
        for_each_depth_point(frame, depth, |p, z| {
            lo = lo.min(p);
            hi = hi.max(p);
            depths.push(z);
        });
        if !depths.is_empty() {
            let mid = depths.len() / 2;
            let median = *depths.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
            footprints.push(median / frame.intrinsics.fx.max(frame.intrinsics.fy));
        }
    })?;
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
        let coarser = (footprint / voxel_size).log2().floor().max(0.0) as u32;
        level.saturating_sub(coarser).max(min_level)
    };
    // FxHash: the keys are already well-mixed integers, and SipHash was most of these passes.
    let mut blocked: FxHashSet<u64> = FxHashSet::default();
    if min_level < level {
        for_each_frame_depth(store, Stage::PlanningOctree, run, |frame, depth| {
            let wanted = depth_point_keys(frame, depth, |p, z| {
                root.locate(p, wanted_level(z, frame))
                    .map(|key| key.encode())
            });
            for key in wanted {
                let key = VoxelKey::decode(key).expect("keys made here");
                // Every strict ancestor of a wanted voxel must not be a leaf. Walk up
                // from the parent; an ancestor already blocked has its own ancestors
                // blocked too (they were added with it), so stop there.
                for up in (min_level..key.level).rev() {
                    let shift = key.level - up;
                    let parent = VoxelKey::new(up, key.i >> shift, key.j >> shift, key.k >> shift)
                        .expect("an ancestor of a voxel inside the root");
                    if !blocked.insert(parent.encode()) {
                        break;
                    }
                }
            }
        })?;
    }
    let mut leaves: FxHashSet<u64> = FxHashSet::default();
    for_each_frame_depth(store, Stage::AllocatingVoxels, run, |frame, depth| {
        leaves.extend(depth_point_keys(frame, depth, |p, z| {
            let mut at = wanted_level(z, frame);
            while let Some(key) = root.locate(p, at) {
                if at < level && blocked.contains(&key.encode()) {
                    at += 1;
                    continue;
                }
                return Some(key.encode());
            }
            None
        }));
    })?;
    drop(blocked);
    let mut keys: Vec<u64> = leaves.into_iter().collect();
    keys.par_sort_unstable();

    Ok(keys)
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

/// Loads every frame in turn (reporting `stage` progress) and hands its depth map to `visit`.
pub(crate) fn for_each_frame_depth(
    store: &mut FrameStore,
    stage: Stage,
    run: &Run,
    mut visit: impl FnMut(&Frame, &DepthMap),
) -> Result<(), FusionError> {
    let frames = &store.scene().frames;
    for (k, frame) in frames.iter().enumerate() {
        frame_progress(run, stage, k, frames.len())?;
        let depth = store.depth(k)?;
        visit(frame, &depth);
    }
    Ok(())
}

/// `key(world point, z)` of every valid depth pixel, without repeats within a row: rows
/// run in parallel, and neighbouring pixels mostly give the same voxel, so the caller's
/// set sees a fraction of the pixels.
fn depth_point_keys(
    frame: &Frame,
    depth: &DepthMap,
    key: impl Fn(DVec3, f32) -> Option<u64> + Sync,
) -> Vec<u64> {
    let k = frame.intrinsics;
    let (sx, sy) = (
        k.width as f64 / depth.width as f64,
        k.height as f64 / depth.height as f64,
    );
    (0..depth.height)
        .into_par_iter()
        .flat_map_iter(|row| {
            let mut out: Vec<u64> = (0..depth.width)
                .filter_map(|col| {
                    let z = depth.data[(row * depth.width + col) as usize];
                    if !z.is_finite() {
                        return None;
                    }
                    let (u, v) = ((col as f64 + 0.5) * sx, (row as f64 + 0.5) * sy);
                    key(frame.unproject(u, v, z as f64), z)
                })
                .collect();
            out.sort_unstable();
            out.dedup();
            out
        })
        .collect()
}

/// Calls `visit(world point, z)` for every valid depth pixel, at the pixel's centre.
fn for_each_depth_point(frame: &Frame, depth: &DepthMap, mut visit: impl FnMut(DVec3, f32)) {
    let k = frame.intrinsics;
    let (sx, sy) = (
        k.width as f64 / depth.width as f64,
        k.height as f64 / depth.height as f64,
    );
    for row in 0..depth.height {
        for col in 0..depth.width {
            let z = depth.data[(row * depth.width + col) as usize];
            if z.is_finite() {
                let (u, v) = ((col as f64 + 0.5) * sx, (row as f64 + 0.5) * sy);
                visit(frame.unproject(u, v, z as f64), z);
            }
        }
    }
}
