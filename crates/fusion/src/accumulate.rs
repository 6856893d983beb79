//! The fusion stage of one tile: its voxels go through the chosen
//! [`FusionBackend`] in sub-batches of bounded memory, each fed every frame that may see
//! it, with the confidence maps of the tile's mesh rendered once per frame beforehand.

use glam::DVec3;
use lesv_geometry as geometry;
use lesv_volume::{RootCube, VoxelKey};
use rayon::prelude::*;

use crate::backend::{BatchSums, FusionBackend, Weighting};
use crate::frames::{Depth, FrameStore, Scratch};
use crate::geometry_backend::RasterView;
use crate::octree::Grid;
use crate::progress::{Stage, TileAt};
use crate::{FusionError, Run};

/// Receives each sub-batch's keys and sums.
pub(crate) type EmitSums<'a> = dyn FnMut(&[u64], BatchSums) -> Result<(), FusionError> + 'a;

/// Bytes of feature sums fused at once: a tile's voxels go through in sub-batches of
/// this size, so the sums never need more than this. Every sub-batch reads each frame
/// that sees it again (from the scratch file, past the frame cache), so larger is
/// faster: at 8 MiB the 200-view, D = 256 room spent 7.1 s fusing against 5.6 s at
/// 64 MiB, which holds a whole tile of 2^17 voxels up to D = 124 (two sub-batches at
/// D = 256); peak RSS rose from about 90 to 150 MiB there.
const SUMS_BYTES: usize = 64 << 20;

/// Most frames handed to the backend at once, and about the most bytes of their decoded
/// data: each voxel takes a group's frames in turn while its row of sums is in cache
/// (`backend::fuse_frames`), so a group of four moves a quarter of the sums' bytes a
/// single frame would. The group's frames are held in memory meanwhile. On the
/// 200-view, D = 256 room (2 cores) fusing took 3.8-4.1 s with groups of 1, 3.8 s with
/// 4 and 4.0-4.2 s with 8 on a quiet host; with the other core busy streaming memory,
/// groups of 8 cut it from 8.0-8.7 to 6.3-6.9 s.
const FRAME_GROUP: usize = 4;
const FRAME_GROUP_BYTES: usize = 32 << 20;

/// Frames whose mesh depth is rendered at once, per thread: views take unequal times (how
/// much of the mesh each sees), and with 2 a thread one core idled for part of each
/// group. 8 hold up to 8 x 9 bytes a depth pixel per thread (depth, incidence and
/// confidence): 22 MiB a thread at 640 x 480.
const RENDER_FRAMES_PER_THREAD: usize = 8;

/// Voxels fused at once: [`SUMS_BYTES`] of sums.
pub(crate) fn sub_batch_voxels(dim: usize) -> usize {
    (SUMS_BYTES / (4 * (dim + 4))).max(1024)
}

/// Bounds (metres) of the voxels of `keys`, grown by the coarsest one's edge.
fn voxel_bounds(root: &RootCube, keys: &[u64], centres: &[DVec3]) -> (DVec3, DVec3) {
    let coarsest = keys
        .iter()
        .map(|&k| VoxelKey::decode(k).expect("keys made here").level)
        .min();
    let half = coarsest.map_or(0.0, |l| root.voxel_size(l));
    let lo = centres
        .iter()
        .fold(DVec3::splat(f64::INFINITY), |a, &c| a.min(c))
        - half;
    let hi = centres
        .iter()
        .fold(DVec3::splat(f64::NEG_INFINITY), |a, &c| a.max(c))
        + half;
    (lo, hi)
}

/// The window of each view a tile renders, weighs and keeps: the pixels its voxels take
/// samples at, and those its `mesh` covers, within the window of its bounds `[lo, hi]`
/// (what a view of it showed before: the same pixels, so the same maps and fits, from a
/// window that no longer spans the whole view where the box reaches behind the camera).
fn tile_windows(
    centres: &[DVec3],
    mesh: &geometry::Mesh,
    lo: DVec3,
    hi: DVec3,
) -> impl Fn(&lesv_scene::Frame, u32, u32) -> geometry::Window + Sync + use<> {
    use geometry::{PointRuns, Window, Within};
    let voxels = PointRuns::new(centres.to_vec());
    let vertices = PointRuns::new(
        mesh.vertices
            .iter()
            .map(|v| DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect(),
    );
    move |frame, width, height| {
        let Some(whole) = Window::of_box(frame, width, height, lo, hi) else {
            return Window::EMPTY;
        };
        let seen = voxels
            .image_bounds(frame, Within::Image)
            .union(vertices.image_bounds(frame, Within::Front));
        Window::of_bounds(frame, width, height, seen).map_or(Window::EMPTY, |w| w.intersect(&whole))
    }
}

/// Multiplies a view's confidence map by how good a look each pixel is: the incidence
/// (|cos| of normal and ray, at least 0.1; no mesh there: 1) and, with
/// `(metres of a feature cell per metre of depth, voxel size)`, the distance weight
/// `min(1, (DISTANCE_CELL_VOXELS * voxel / cell)^2)` (see [`crate::Refinements`]).
fn view_quality(
    map: &mut [u8],
    incidence: Option<&[f32]>,
    depth: &lesv_scene::DepthMap,
    cell: Option<(f64, f64)>,
) {
    if incidence.is_none() && cell.is_none() {
        return;
    }
    for (i, c) in map.iter_mut().enumerate() {
        let mut w = 1.0f32;
        if let Some(cos) = incidence.map(|inc| inc[i]).filter(|c| c.is_finite()) {
            w *= cos.clamp(0.1, 1.0);
        }
        if let Some((per_metre, voxel)) = cell {
            let z = depth.data[i] as f64;
            if z.is_finite() && z > 0.0 {
                let ratio = crate::DISTANCE_CELL_VOXELS * voxel / (z * per_metre);
                w *= ratio.min(1.0).powi(2) as f32;
            }
        }
        *c = (*c as f32 * w).round() as u8;
    }
}

/// What fusing a tile did.
pub(crate) struct TileFused {
    /// (voxel, view) samples taken.
    pub samples: u64,
    /// The fitted depth scale of each view that had one.
    pub depth_scales: Vec<f32>,
}

/// Fuses the voxels of one tile from every frame that can see them, handing each
/// sub-batch's sums to `emit(keys, sums)` in key order. With a mesh, each frame's
/// confidence comes from that mesh's depth, rendered once per frame for the tile.
#[allow(clippy::too_many_arguments)]
pub(crate) fn fuse_tile(
    store: &mut FrameStore,
    grid: &Grid,
    keys: &[u64],
    dim: usize,
    confidence: Option<(&geometry::Mesh, f64)>,
    backend: &dyn FusionBackend,
    at: TileAt,
    run: &Run,
    scratch: &mut Scratch,
    emit: &mut EmitSums<'_>,
) -> Result<TileFused, FusionError> {
    let mut fused = TileFused {
        samples: 0,
        depth_scales: Vec::new(),
    };
    if keys.is_empty() {
        return Ok(fused);
    }
    let root = &grid.root;
    let frames = &store.scene().frames;
    let progress = |stage: Stage, k: usize| {
        (run.progress)(at.progress(stage, k as u64, frames.len() as u64));
    };
    let refinements = run.options.refinements;
    let weighting = Weighting {
        depth_weight: run.options.depth_weight,
        inv_two_beta_sq: 1.0 / (2.0 * grid.beta * grid.beta),
        depth_scale: 1.0,
        edge_aware_taps: refinements.edge_aware_taps,
    };
    let centres: Vec<DVec3> = keys
        .iter()
        .map(|&k| root.centre(VoxelKey::decode(k).expect("keys made here")))
        .collect();
    // The tile's bounds let frames that cannot see it be skipped without reading them.
    let (lo, hi) = voxel_bounds(root, keys, &centres);
    let seen: Vec<usize> = (0..frames.len())
        .filter(|&k| frames[k].may_see_box(lo, hi))
        .collect();
    // Confidence maps of the seen frames (one byte per depth pixel), rendered a few
    // frames at a time in parallel, wait in the scratch file for every sub-batch, with
    // each view's fitted depth scale.
    // Each map covers the window of its view that the tile's voxels project into.
    let mut maps: Vec<(u64, geometry::Window, f32)> = Vec::new();
    scratch.clear();
    if let Some((mesh, sigma)) = confidence {
        let raster = run.geometry.mesh_depth(mesh)?;
        let window_of = tile_windows(&centres, mesh, lo, hi);
        let chunk_frames = RENDER_FRAMES_PER_THREAD * rayon::current_num_threads();
        for (c, chunk) in seen.chunks(chunk_frames).enumerate() {
            // Counted over the frames that see the tile, scaled to the scene's frames
            // as every stage of a tile is.
            progress(
                Stage::RenderingMeshDepth,
                c * chunk_frames * frames.len() / seen.len(),
            );
            // Depth alone: a spilled frame's features are not read for its confidence.
            let data: Vec<Depth> = chunk
                .iter()
                .map(|&k| store.depth(k))
                .collect::<Result<_, _>>()?;
            let views: Vec<RasterView<'_>> = chunk
                .par_iter()
                .zip(&data)
                .map(|(&k, full)| RasterView {
                    frame: &frames[k],
                    width: full.width,
                    height: full.height,
                    window: window_of(&frames[k], full.width, full.height),
                })
                .collect();
            let depths = raster.render(&views, refinements.incidence_weight)?;
            let rendered: Vec<(Vec<u8>, geometry::Window, Option<f32>)> = chunk
                .par_iter()
                .zip(&data)
                .zip(views.par_iter().zip(depths))
                .map(|((&k, full), (view, (mesh_depth, incidence)))| {
                    let window = view.window;
                    let depth = &lesv_scene::DepthMap {
                        width: window.width,
                        height: window.height,
                        data: window.crop(&full.data, full.width),
                    };
                    let fit = (refinements.fit_depth_scale || refinements.residual_sigma)
                        .then(|| geometry::fit_depth_in(&mesh_depth, depth, full.valid_pixels()))
                        .flatten();
                    let scale = fit.filter(|_| refinements.fit_depth_scale).map(|f| f.scale);
                    let sigma = match fit.filter(|_| refinements.residual_sigma) {
                        Some(f) => sigma.max(1.4826 * f.residual),
                        None => sigma,
                    };
                    let mut map =
                        geometry::confidence(&mesh_depth, depth, scale.unwrap_or(1.0), sigma);
                    let metres_per_cell = refinements.distance_weight.then(|| {
                        frames[k].intrinsics.width as f64
                            / full.feature_width() as f64
                            / frames[k].intrinsics.fx
                    });
                    view_quality(
                        &mut map,
                        incidence.as_deref(),
                        depth,
                        metres_per_cell.map(|m| (m, grid.voxel_size)),
                    );
                    (map, window, scale)
                })
                .collect();
            for (map, window, scale) in rendered {
                fused.depth_scales.extend(scale);
                maps.push((scratch.append(&[&map])?, window, scale.unwrap_or(1.0)));
            }
        }
    }
    // The rendered views are gone: their heap goes back before the sums and frames of
    // fusing, the tile's peak, are allocated.
    crate::memory::release_freed_memory();
    let per_batch = sub_batch_voxels(dim);
    // Frames go to the backend in groups (see FRAME_GROUP_BYTES), each with its own
    // confidence map read back from the scratch file.
    let mut group: Vec<(usize, std::sync::Arc<crate::FrameData>, Vec<u8>)> = Vec::new();
    let mut spare_maps: Vec<Vec<u8>> = Vec::new();
    for (b, (sub_keys, sub_centres)) in keys
        .chunks(per_batch)
        .zip(centres.chunks(per_batch))
        .enumerate()
    {
        let (sub_lo, sub_hi) = voxel_bounds(root, sub_keys, sub_centres);
        let mut batch = backend.begin(sub_centres, dim)?;
        let seeing: Vec<usize> = (0..seen.len())
            .filter(|&i| frames[seen[i]].may_see_box(sub_lo, sub_hi))
            .collect();
        for (n, &i) in seeing.iter().enumerate() {
            let k = seen[i];
            progress(
                Stage::Fusing,
                (b * seen.len() + i) * frames.len()
                    / (keys.len().div_ceil(per_batch) * seen.len()).max(1),
            );
            let data = store.get(k)?;
            let mut map = spare_maps.pop().unwrap_or_default();
            if confidence.is_some() {
                let (offset, window, _) = maps[i];
                map.resize(window.len(), 0);
                if !map.is_empty() {
                    scratch.read(offset, &mut map)?;
                }
            }
            group.push((i, data, map));
            let group_bytes: usize = group.iter().map(|(_, d, m)| d.bytes() + m.len()).sum();
            if group_bytes < FRAME_GROUP_BYTES && group.len() < FRAME_GROUP && n + 1 < seeing.len()
            {
                continue;
            }
            let inputs: Vec<crate::FrameInput<'_>> = group
                .iter()
                .map(|(i, data, map)| {
                    let (frame_confidence, depth_scale) = match confidence {
                        Some(_) => {
                            let (_, window, scale) = maps[*i];
                            let confidence = crate::Confidence {
                                map: map.as_slice(),
                                window,
                            };
                            (Some(confidence), scale)
                        }
                        None => (None, 1.0),
                    };
                    crate::FrameInput {
                        frame: &frames[seen[*i]],
                        data,
                        confidence: frame_confidence,
                        weighting: Weighting {
                            depth_scale,
                            ..weighting
                        },
                    }
                })
                .collect();
            batch.add_frames(&inputs)?;
            drop(inputs);
            for (_, data, map) in group.drain(..) {
                store.recycle(data);
                spare_maps.push(map);
            }
        }
        let (sums, taken) = batch.finish()?;
        fused.samples += taken;
        emit(sub_keys, sums)?;
    }
    store.release_spare();
    Ok(fused)
}
