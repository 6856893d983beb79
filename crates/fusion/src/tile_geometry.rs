//! The geometry stage, tile by tile: a multi-level TSDF integrated from the frames that
//! see the tile and its margin, blended (with the scene's `tau` when there are several
//! tiles), meshed by surface nets; the mesh's rendered depth gives fusion its
//! confidence. [`GeometryTally`] sums the tiles into the report and joins their meshes.

use std::path::Path;
use std::time::Instant;

use glam::DVec3;
use lesv_geometry::{self as geometry, CellBox, GeometryOptions, GeometryReport};
use lesv_volume::{RootCube, VolumeWriter};

use crate::frames::{Depth, FrameStore, Scratch};
use crate::mesh_spill::MeshSpill;
use crate::octree::Grid;
use crate::progress::{Progress, Stage, TileAt};
use crate::tiles::{Ownership, Tile};
use crate::{FusionError, FusionOptions, Run};

/// What one tile's geometry hands to fusion.
pub(crate) struct TileGeometry {
    /// The blended TSDF at the finest level, exact over the tile's cells.
    pub field: geometry::Field,
    /// The mesh of the tile and its margin (owned triangles first).
    pub mesh: geometry::Mesh,
    /// TSDF corners per level, finest first (with the margin's).
    pub corners: Vec<usize>,
}

/// Cells (finest level) around a tile whose TSDF is built with it, so that the blended
/// field is exact over the tile and the cells its mesh needs: a corner's value depends
/// on its own cells and on the next coarser level about one of that level's cells away
/// (interpolation, surface cells), which sums to under two of the coarsest level's cells.
/// (The tiling test finds the field exact even with a margin of one cell.)
fn tile_margin(options: &GeometryOptions) -> i32 {
    2 * (1i32 << (options.levels - 1)) + 2
}

/// Finest cells beyond a tile whose mesh is rendered with it: a view's nearest surface
/// near the border may be a neighbour's, and the depth weight reaches about three voxels.
/// Also how far a tile owns cells of nodes without voxels.
pub(crate) const RENDER_REACH: i32 = 4;

/// The frames that may see the box `(lo, hi)`.
fn frames_seeing(store: &FrameStore, (lo, hi): (DVec3, DVec3)) -> Vec<usize> {
    let frames = &store.scene().frames;
    (0..frames.len())
        .filter(|&k| frames[k].may_see_box(lo, hi))
        .collect()
}

/// Reports a TSDF stage at frame `k` of the scene (of a tile's, with `at`; without, as
/// the multi-tile first pass's one stage, [`Stage::TsdfWeights`]).
fn tsdf_progress(run: &Run, at: Option<TileAt>, stage: Stage, k: usize, frames: usize) {
    (run.progress)(Progress {
        stage: if at.is_none() {
            Stage::TsdfWeights
        } else {
            stage
        },
        done: k as u64,
        total: frames as u64,
        voxels: at.map_or(0, |a| a.voxels),
        tile: at.map_or(0, |a| a.index as u64),
        tiles: at.map_or(1, |a| a.count as u64),
        training: None,
    })
}

/// Views marked or integrated together: with their depth maps in memory at once, one
/// parallel pass takes them all (see [`geometry::integrate_views`]).
const VIEWS_PER_PASS: usize = 8;
/// And at most this many of their depth pixels (4 MiB), so that large frames hold
/// little more memory than one does.
const PIXELS_PER_PASS: usize = 1 << 20;

/// Calls `views(store, group)` for the frames of `seen` in order, a group of up to
/// [`VIEWS_PER_PASS`] at a time with their depth maps, reporting `stage` and checking
/// for cancellation before reading each.
fn each_view_group(
    store: &mut FrameStore,
    seen: &[usize],
    (stage, at): (Stage, Option<TileAt>),
    run: &Run,
    mut views: impl FnMut(&mut FrameStore, &[(usize, Depth)]) -> Result<(), FusionError>,
) -> Result<(), FusionError> {
    let frames = store.scene().frames.len();
    let mut group = Vec::with_capacity(VIEWS_PER_PASS);
    let mut pixels = 0;
    for (n, &k) in seen.iter().enumerate() {
        run.check_cancelled()?;
        tsdf_progress(run, at, stage, k, frames);
        let depth = store.depth(k)?;
        pixels += depth.data.len();
        group.push((k, depth));
        if group.len() == VIEWS_PER_PASS || pixels >= PIXELS_PER_PASS || n + 1 == seen.len() {
            views(store, &group)?;
            group.clear();
            pixels = 0;
        }
    }
    Ok(())
}

/// Marks the cells of `levels` that the rays of frames `seen` cross near their surface.
/// Marking stays on the CPU (a hash set of cells).
fn mark_tsdf(
    store: &mut FrameStore,
    levels: &mut [geometry::TsdfGrid],
    seen: &[usize],
    at: Option<TileAt>,
    run: &Run,
) -> Result<(), FusionError> {
    let scene = store.scene();
    each_view_group(
        store,
        seen,
        (Stage::TsdfMarking, at),
        run,
        |store, group| {
            let maps: Vec<(usize, &lesv_scene::DepthMap)> =
                group.iter().map(|(k, depth)| (*k, &**depth)).collect();
            let medians = store.median_depths(&maps);
            let views: Vec<_> = maps
                .iter()
                .zip(medians)
                .filter_map(|(&(k, depth), median)| Some((&scene.frames[k], depth, median?)))
                .collect();
            geometry::mark_views(levels, &views);
            Ok(())
        },
    )
}

/// Integrates the marked `levels` from frames `seen`, on the geometry backend.
fn integrate_tsdf(
    store: &mut FrameStore,
    levels: &mut [geometry::TsdfGrid],
    seen: &[usize],
    at: Option<TileAt>,
    run: &Run,
) -> Result<(), FusionError> {
    levels.iter_mut().for_each(|l| l.prepare());
    let mut batch = run.geometry.begin_tsdf(levels)?;
    let scene = store.scene();
    each_view_group(
        store,
        seen,
        (Stage::TsdfIntegrating, at),
        run,
        |_, group| {
            let views: Vec<_> = group
                .iter()
                .map(|(k, depth)| (&scene.frames[*k], &**depth))
                .collect();
            batch.add_views(&views)
        },
    )?;
    batch.finish()
}

/// The region (metres) a TSDF over `cells` covers, clamped to the scene's root cube
/// grown by the tile margin.
fn tsdf_bounds(grid: &Grid, cells: CellBox, g: &GeometryOptions) -> (DVec3, DVec3) {
    let Grid {
        root, voxel_size, ..
    } = grid;
    let margin = voxel_size * f64::from(tile_margin(g));
    let (lo, hi) = cells.metres(root.origin, *voxel_size);
    let (root_lo, root_hi) = (
        root.origin - DVec3::splat(margin),
        root.origin + DVec3::splat(root.root_size + margin),
    );
    (lo.max(root_lo), hi.min(root_hi))
}

/// First pass over a scene of several tiles: integrates each tile's TSDF once, keeps
/// its levels in `spill` for the tile pass, and counts the weights of the corners each
/// tile owns, which gives the blend's `tau` per fine level over the whole scene.
pub(crate) fn integrate_tiles(
    store: &mut FrameStore,
    grid: &Grid,
    tiles: &[Tile],
    ownership: &Ownership,
    spill: &mut Scratch,
    run: &Run,
) -> Result<(Vec<f32>, Vec<SavedTsdf>), FusionError> {
    let g = &run.options.geometry;
    let fine_levels = (g.levels - 1) as usize;
    let mut histograms = vec![geometry::WeightHistogram::default(); fine_levels];
    let mut saved = Vec::with_capacity(tiles.len());
    // Every view marks the scene's cells once; each tile takes its part (marking tile
    // by tile walked the rays into each tile's margin again, and read every view's depth
    // once more per tile: on the 200-view room, 2.9 of its 4.3 s of TSDF).
    let scene_bounds = tsdf_bounds(grid, CellBox::ALL, g);
    let mut scene = dense_marks(
        geometry::tsdf_levels(
            grid.root.origin,
            grid.voxel_size,
            g,
            CellBox::ALL,
            Some(scene_bounds),
        ),
        dense_box(grid, scene_bounds, g),
    );
    let seen = frames_seeing(store, scene_bounds);
    mark_tsdf(store, &mut scene, &seen, None, run)?;
    for (t, tile) in tiles.iter().enumerate() {
        let (region, bounds) = tile_region(grid, tile, g);
        let mut levels =
            geometry::tsdf_levels(grid.root.origin, grid.voxel_size, g, region, Some(bounds));
        for (level, scene_level) in levels.iter_mut().zip(&scene) {
            level.mark_from(scene_level);
        }
        integrate_tsdf(store, &mut levels, &frames_seeing(store, bounds), None, run)?;
        for (l, (grid, histogram)) in levels.iter().zip(&mut histograms).enumerate() {
            let step = 1i32 << l;
            for (c, &w) in grid.corners().iter().zip(grid.weights()) {
                if ownership.owns(t, [c[0] * step, c[1] * step, c[2] * step]) {
                    histogram.add(w);
                }
            }
        }
        // Kept in the scratch file (the page cache), so each tile is integrated once.
        let mut tile_levels = Vec::with_capacity(levels.len());
        for grid in &levels {
            let (corners, phi, weight) = grid.parts();
            let offset = spill.append(&[
                bytemuck::cast_slice(corners),
                bytemuck::cast_slice(phi),
                bytemuck::cast_slice(weight),
            ])?;
            tile_levels.push((offset, corners.len()));
        }
        saved.push(SavedTsdf {
            levels: tile_levels,
        });
    }
    Ok((histograms.iter().map(|h| h.tau(g.tau_q)).collect(), saved))
}

/// Where a tile's integrated TSDF levels lie in the scratch file: (offset, corners).
pub(crate) struct SavedTsdf {
    levels: Vec<(u64, usize)>,
}

/// Where marks of a TSDF over `bounds` are kept dense: those bounds around the scene's
/// surfaces (grown by the tile margin, which holds the coarsest level's band).
fn dense_box(grid: &Grid, (lo, hi): (DVec3, DVec3), g: &GeometryOptions) -> (DVec3, DVec3) {
    let margin = DVec3::splat(grid.voxel_size * f64::from(tile_margin(g)));
    let (points_lo, points_hi) = grid.points;
    (lo.max(points_lo - margin), hi.min(points_hi + margin))
}

/// `levels`, marking the cells within `(lo, hi)` (metres) in place
/// ([`geometry::TsdfGrid::with_dense_marks`]).
fn dense_marks(
    levels: Vec<geometry::TsdfGrid>,
    (lo, hi): (DVec3, DVec3),
) -> Vec<geometry::TsdfGrid> {
    levels
        .into_iter()
        .map(|l| l.with_dense_marks(lo, hi))
        .collect()
}

/// A tile's cells (with its margin) and the region (metres) they cover.
fn tile_region(grid: &Grid, tile: &Tile, g: &GeometryOptions) -> (CellBox, (DVec3, DVec3)) {
    let region = tile.core.grown(tile_margin(g));
    (region, tsdf_bounds(grid, region, g))
}

/// A tile's TSDF levels, marked and integrated from the frames that see its region.
fn tile_tsdf(
    store: &mut FrameStore,
    grid: &Grid,
    tile: &Tile,
    at: TileAt,
    run: &Run,
) -> Result<Vec<geometry::TsdfGrid>, FusionError> {
    let g = &run.options.geometry;
    let (region, bounds) = tile_region(grid, tile, g);
    // A single tile marks everything, as the whole-scene method does.
    let limit = (region != CellBox::ALL).then_some(bounds);
    let levels = geometry::tsdf_levels(grid.root.origin, grid.voxel_size, g, region, limit);
    let mut levels = dense_marks(levels, dense_box(grid, bounds, g));
    let seen = frames_seeing(store, bounds);
    mark_tsdf(store, &mut levels, &seen, Some(at), run)?;
    integrate_tsdf(store, &mut levels, &seen, Some(at), run)?;
    Ok(levels)
}

/// Reads back the levels [`integrate_tiles`] kept.
fn load_tsdf(
    spill: &Scratch,
    saved: &SavedTsdf,
    root: &RootCube,
    voxel_size: f64,
    options: &GeometryOptions,
) -> Result<Vec<geometry::TsdfGrid>, FusionError> {
    let mut levels = Vec::with_capacity(saved.levels.len());
    for (l, &(offset, n)) in saved.levels.iter().enumerate() {
        let mut corners = vec![[0i32; 3]; n];
        let mut phi = vec![0f32; n];
        let mut weight = vec![0f32; n];
        let mut at = offset;
        spill.read(at, bytemuck::cast_slice_mut(&mut corners))?;
        at += n as u64 * 12;
        spill.read(at, bytemuck::cast_slice_mut(&mut phi))?;
        at += n as u64 * 4;
        spill.read(at, bytemuck::cast_slice_mut(&mut weight))?;
        let size = voxel_size * f64::from(1u32 << l);
        levels.push(geometry::TsdfGrid::from_parts(
            root.origin,
            size,
            size * options.truncation_voxels,
            corners,
            phi,
            weight,
        ));
    }
    Ok(levels)
}

#[allow(clippy::too_many_arguments)]
pub(crate) fn tile_geometry(
    store: &mut FrameStore,
    grid: &Grid,
    tile: &Tile,
    ownership: &Ownership,
    taus: Option<&[f32]>,
    saved: Option<(&Scratch, &SavedTsdf)>,
    at: TileAt,
    run: &Run,
) -> Result<TileGeometry, FusionError> {
    let g = &run.options.geometry;
    let root = &grid.root;
    let levels = match saved {
        Some((spill, saved)) => load_tsdf(spill, saved, root, grid.voxel_size, g)?,
        None => tile_tsdf(store, grid, tile, at, run)?,
    };
    (run.progress)(at.progress(Stage::Meshing, 0, 1));
    let field = match taus {
        Some(taus) => geometry::blend_levels_with(&levels, taus, g.temperature),
        None => geometry::blend_levels(&levels, g.tau_q, g.temperature),
    };
    let corners = levels.iter().map(|l| l.len()).collect();
    drop(levels);
    let mesh =
        geometry::surface_nets_in(&field, root.origin, tile.core.grown(RENDER_REACH), &|c| {
            ownership.owns(at.index, c)
        });
    Ok(TileGeometry {
        field,
        mesh,
        corners,
    })
}

/// The tiles' geometry summed into one report, and their meshes, joined at the end into
/// the scene's surface (stored with the volume, and written to `mesh_out` when asked).
pub(crate) struct GeometryTally {
    report: GeometryReport,
    edges: geometry::EdgeTally,
    seconds: f64,
    mesh: MeshSpill,
}

impl GeometryTally {
    /// For a scene of `tiles` tiles; `scratch_dir`: where the tiles' meshes wait to be
    /// joined (the system's temporary directory when `None`).
    pub fn new(
        options: &FusionOptions,
        sigma: f64,
        tiles: usize,
        scratch_dir: Option<&Path>,
    ) -> GeometryTally {
        GeometryTally {
            report: GeometryReport {
                levels: options.geometry.levels,
                corners: vec![0; options.geometry.levels as usize],
                sigma,
                ..Default::default()
            },
            edges: geometry::EdgeTally::default(),
            seconds: 0.0,
            mesh: MeshSpill::new(scratch_dir, tiles),
        }
    }

    /// Counts tile `t`'s corners, owned vertices and triangles, and its boundary edges;
    /// `started` is when its geometry began (for the report's seconds).
    pub fn add(
        &mut self,
        t: usize,
        tile: &Tile,
        g: &TileGeometry,
        ownership: &Ownership,
        started: Instant,
    ) {
        tracing::debug!(
            tile = t,
            voxels = tile.keys.len(),
            corners = ?g.corners,
            triangles = g.mesh.triangles.len(),
            "tile geometry"
        );
        let report = &mut self.report;
        for (total, n) in report.corners.iter_mut().zip(&g.corners) {
            *total += n;
        }
        report.mesh_vertices += g
            .mesh
            .cells
            .iter()
            .filter(|&&c| ownership.owns(t, c))
            .count();
        report.mesh_triangles += g.mesh.owned;
        self.edges.add(&g.mesh, tile.core);
        self.seconds += started.elapsed().as_secs_f64();
    }

    /// Sets tile `t`'s part of the scene's mesh aside.
    /// (In a scene of one tile, the scene's mesh: written into `writer` now.)
    pub fn keep_mesh(
        &mut self,
        t: usize,
        mesh: &geometry::Mesh,
        ownership: &Ownership,
        writer: &mut VolumeWriter,
    ) -> Result<(), FusionError> {
        self.mesh.add(mesh, |c| ownership.owns(t, c), writer)
    }

    /// The report, and the scene's mesh joined from the tiles' into `writer`.
    pub fn finish(mut self, writer: &mut VolumeWriter) -> Result<GeometryReport, FusionError> {
        self.report.mesh_boundary = self.edges.finish();
        self.report.seconds = self.seconds;
        self.mesh.write_into(writer)?;
        Ok(self.report)
    }
}
