//! Finer where it matters: after the octree's leaves are allocated, some finest voxels
//! are split once into their eight children (edge `voxel_size / 2`), within a budget.
//!
//! A voxel is split where both the depth and the features are sharp enough to say more
//! than one voxel can: its samples come from pixels whose footprint is at most a child's
//! edge (the view resolves the children), that lie on a depth edge (a jump of more than
//! [`EDGE_JUMP_BETAS`] beta to a neighbouring pixel: a silhouette, a thin part, a small
//! thing before a larger one) and whose feature cell differs from a neighbouring cell
//! more than the view's cells usually do (an object boundary, not a fold of one
//! surface). Such samples are counted per finest voxel; the voxels with the most (at
//! least [`MIN_SHARP_SAMPLES`]) are split, at most `share` of the finest voxels, and each
//! keeps only the children depth samples land in, as allocation does everywhere.
//!
//! The TSDF, tiles and ownership stay on the finest level of the grid: a child lies in
//! its parent's cell, so every stage after this one places it by that cell, and its
//! geometry column samples the blended field at its own centre.

use half::f16;
use lesv_scene::{DepthMap, FeatureMap, Frame};
use lesv_volume::{MAX_LEVEL, VoxelKey};
use rayon::prelude::*;

use crate::frames::FrameStore;
use crate::octree::Grid;
use crate::progress::Stage;
use crate::{FusionError, Run};

/// A depth edge is a jump between neighbouring pixels of more than this many beta.
pub const EDGE_JUMP_BETAS: f64 = 2.0;
/// A feature cell is on a feature edge when its largest `1 - cos` to a neighbouring cell
/// is more than this many times the view's median.
pub const FEATURE_EDGE_RATIO: f32 = 1.5;
/// Sharp samples (pixel, view) a voxel needs before it may be split.
pub const MIN_SHARP_SAMPLES: u32 = 3;

/// What splitting did.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct RefineReport {
    /// Finest voxels split, and the children they became.
    pub split: u64,
    pub children: u64,
}

/// Splits the sharpest finest voxels of `keys` (sorted leaves) into the children depth
/// lands in; returns the new sorted leaves. `share` caps the split voxels as a share of
/// the finest ones (0: nothing is split).
pub(crate) fn split_sharp(
    store: &mut FrameStore,
    grid: &Grid,
    keys: Vec<u64>,
    share: f64,
    run: &Run,
) -> Result<(Vec<u64>, RefineReport), FusionError> {
    if !(0.0..=1.0).contains(&share) {
        return Err(FusionError::Invalid(format!(
            "the refine share {share} must be between 0 and 1 (a share of the finest voxels)"
        )));
    }
    let finest = grid.level;
    if share == 0.0 || finest >= MAX_LEVEL {
        return Ok((keys, RefineReport::default()));
    }
    let finest_count = keys
        .iter()
        .filter(|&&k| VoxelKey::decode(k).is_some_and(|v| v.level == finest))
        .count();
    let budget = ((finest_count as f64) * share).floor() as usize;
    if budget == 0 {
        return Ok((keys, RefineReport::default()));
    }
    // Per leaf: which children samples land in (a bit each) and its sharp samples.
    let mut children = vec![0u8; keys.len()];
    let mut sharp = vec![0u32; keys.len()];
    let frames = &store.scene().frames;
    for (k, frame) in frames.iter().enumerate() {
        crate::octree::frame_progress(run, Stage::AllocatingVoxels, k, frames.len())?;
        let data = store.get(k)?;
        for (leaf, child, is_sharp) in
            frame_samples(frame, &data.depth, &data.features, grid, &keys)
        {
            children[leaf] |= 1 << child;
            sharp[leaf] += u32::from(is_sharp);
        }
    }
    // The sharpest first; ties in key order, so runs are deterministic.
    let mut candidates: Vec<usize> = (0..keys.len())
        .filter(|&i| sharp[i] >= MIN_SHARP_SAMPLES && children[i] != 0)
        .collect();
    candidates.sort_by(|&a, &b| sharp[b].cmp(&sharp[a]).then(a.cmp(&b)));
    candidates.truncate(budget);
    let mut split = vec![false; keys.len()];
    candidates.iter().for_each(|&i| split[i] = true);
    let mut report = RefineReport {
        split: candidates.len() as u64,
        children: 0,
    };
    let mut out = Vec::with_capacity(keys.len() + 7 * candidates.len());
    for (i, &raw) in keys.iter().enumerate() {
        if !split[i] {
            out.push(raw);
            continue;
        }
        let v = VoxelKey::decode(raw).expect("keys made here");
        // Child d = x | y << 1 | z << 2 is also Morton order, so `out` stays sorted.
        for d in 0..8u32 {
            if children[i] & (1 << d) != 0 {
                let child = VoxelKey::new(
                    finest + 1,
                    v.i * 2 + (d & 1),
                    v.j * 2 + ((d >> 1) & 1),
                    v.k * 2 + ((d >> 2) & 1),
                )
                .expect("a child of a voxel inside the root");
                out.push(child.encode());
                report.children += 1;
            }
        }
    }
    Ok((out, report))
}

/// `(leaf index, child bit, sharp)` of every valid depth pixel of one view that lands in
/// a finest leaf of `keys`, without repeats within a row.
fn frame_samples(
    frame: &Frame,
    depth: &DepthMap,
    features: &FeatureMap<f16>,
    grid: &Grid,
    keys: &[u64],
) -> Vec<(usize, u8, bool)> {
    let Grid {
        root,
        level,
        voxel_size,
        beta,
        ..
    } = *grid;
    let k = frame.intrinsics;
    let (w, h) = (depth.width as usize, depth.height as usize);
    let (sx, sy) = (k.width as f64 / w as f64, k.height as f64 / h as f64);
    // Metres per depth pixel per metre of depth.
    let per_metre = sx.max(sy) / k.fx.min(k.fy);
    let child_size = voxel_size / 2.0;
    let jump = (EDGE_JUMP_BETAS * beta) as f32;
    let edges = feature_edges(features);
    (0..h)
        .into_par_iter()
        .flat_map_iter(|row| {
            let z_at = |x: usize, y: usize| depth.data[y * w + x];
            let mut out: Vec<(usize, u8, bool)> = (0..w)
                .filter_map(|col| {
                    let z = z_at(col, row);
                    if !z.is_finite() {
                        return None;
                    }
                    let (u, v) = ((col as f64 + 0.5) * sx, (row as f64 + 0.5) * sy);
                    let p = frame.unproject(u, v, z as f64);
                    let child = root.locate(p, level + 1)?;
                    let parent =
                        VoxelKey::new(level, child.i >> 1, child.j >> 1, child.k >> 1)?.encode();
                    let leaf = keys.binary_search(&parent).ok()?;
                    let bit = ((child.i & 1) | ((child.j & 1) << 1) | ((child.k & 1) << 2)) as u8;
                    let resolved = z as f64 * per_metre <= child_size;
                    let on_depth_edge = || {
                        let mut near = [None; 4];
                        if col > 0 {
                            near[0] = Some(z_at(col - 1, row));
                        }
                        if col + 1 < w {
                            near[1] = Some(z_at(col + 1, row));
                        }
                        if row > 0 {
                            near[2] = Some(z_at(col, row - 1));
                        }
                        if row + 1 < h {
                            near[3] = Some(z_at(col, row + 1));
                        }
                        near.into_iter()
                            .flatten()
                            .any(|n| n.is_finite() && (n - z).abs() > jump)
                    };
                    let on_feature_edge = || {
                        let cx = (col * features.width / w).min(features.width - 1);
                        let cy = (row * features.height / h).min(features.height - 1);
                        edges[cy * features.width + cx]
                    };
                    let is_sharp = resolved && on_depth_edge() && on_feature_edge();
                    Some((leaf, bit, is_sharp))
                })
                .collect();
            out.sort_unstable();
            out.dedup();
            out
        })
        .collect()
}

/// Per feature cell: whether its largest `1 - cos` to a 4-neighbour is more than
/// [`FEATURE_EDGE_RATIO`] times the median over the map's cells.
fn feature_edges(features: &FeatureMap<f16>) -> Vec<bool> {
    let (w, h, d) = (features.width, features.height, features.dim);
    let norms: Vec<f32> = features
        .data
        .chunks_exact(d.max(1))
        .map(|c| {
            c.iter()
                .map(|v| v.to_f32() * v.to_f32())
                .sum::<f32>()
                .sqrt()
                .max(1e-12)
        })
        .collect();
    let cosine = |a: usize, b: usize| -> f32 {
        let (fa, fb) = (
            &features.data[a * d..(a + 1) * d],
            &features.data[b * d..(b + 1) * d],
        );
        fa.iter()
            .zip(fb)
            .map(|(x, y)| x.to_f32() * y.to_f32())
            .sum::<f32>()
            / (norms[a] * norms[b])
    };
    let contrast: Vec<f32> = (0..w * h)
        .map(|c| {
            let (x, y) = (c % w, c / w);
            let mut worst = 0.0f32;
            for (nx, ny) in [
                (x.wrapping_sub(1), y),
                (x + 1, y),
                (x, y.wrapping_sub(1)),
                (x, y + 1),
            ] {
                if nx < w && ny < h {
                    worst = worst.max(1.0 - cosine(c, ny * w + nx));
                }
            }
            worst
        })
        .collect();
    let mut sorted = contrast.clone();
    sorted.sort_by(f32::total_cmp);
    let median = sorted.get(sorted.len() / 2).copied().unwrap_or(0.0);
    contrast
        .iter()
        .map(|&c| c > FEATURE_EDGE_RATIO * median)
        .collect()
}
