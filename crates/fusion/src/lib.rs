//! Volume fusion: scene frames in, a fused voxel feature volume out.
//!
//! Implements the method's steps 2-4 (README.md, "Formats", **Fusion**): voxels are allocated from back-projected depth
//! at one octree level; the `geometry` stage integrates a multi-level TSDF, blends it,
//! extracts a mesh and renders its depth into every view, which gives each pixel a
//! confidence `w_conf = exp(-|D_mesh - D| / (2 sigma))`; then for every voxel `i` and view
//! `k` in which its centre projects inside the image onto valid depth,
//! `w = exp(-(z_ik - D_k(pi_k(x_i)))^2 / (2 beta^2)) * w_conf`,
//! `F_i = sum w f / (sum w + eps)` with `f` the bilinear feature sample, then L2-normalised.
//! The geometry column stores the blended TSDF at each voxel centre (NaN where unknown).
//! Voxels are independent, so fusion runs in spatial batches (one shard of Morton-ordered
//! voxels at a time, all frames streamed past it): memory is bounded by the batch.
//!
//! A run is a sequence of named stages ([`Stage`]), each its own module:
//! `octree` (passes 1-2: extent, grid, leaves), `tiles` (the spatial plan),
//! `tile_geometry` (TSDF, blend, mesh, per tile), `accumulate` (the fusion step through a
//! [`FusionBackend`], CPU or wgpu, chosen once per run), `shards` (columns and shards);
//! [`fuse`] strings them together. Depends on `lesv-scene` (input), `lesv-geometry`,
//! `lesv-gpu` (the device) and `lesv-volume` (output).

mod accumulate;
pub mod backend;
mod frames;
pub mod geometry_backend;
pub mod gpu;
mod gpu_geometry;
mod memory;
mod mesh_spill;
mod octree;
mod progress;
pub mod refine;
mod shards;
pub mod taps;
mod tile_geometry;
mod tiles;

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use lesv_geometry::{GeometryOptions, GeometryReport};
use lesv_gpu::ComputeDevice;
use lesv_scene::{Scene, SceneError};
use lesv_volume::{FeatureEncoding, VolumeError, VolumeSpec, VolumeWriter};
use serde::Serialize;

pub use backend::{
    BatchSums, Confidence, CpuFusion, FrameInput, FusionBackend, FusionBatch, Weighting, backend,
};
pub use frames::FrameData;
pub use geometry_backend::{
    CpuGeometry, GeometryBackend, GpuGeometry, MeshDepth, RasterView, TsdfBatch, geometry_backend,
};
pub use memory::{LargePages, tune_allocator};
pub use progress::{Progress, Stage, Training};

use frames::{FrameStore, Scratch};
use memory::release_freed_memory;
use octree::Grid;
use progress::{StageClock, TileAt};
use shards::ShardGatherer;
use tile_geometry::{GeometryTally, RENDER_REACH};

#[derive(Clone, Debug)]
pub struct FusionOptions {
    /// Voxel edge in metres; `None` picks twice the median pixel footprint `z / f`.
    pub voxel_size: Option<f64>,
    /// Depth tolerance of the fusion weight, metres; `None` uses the voxel size.
    pub beta: Option<f64>,
    /// Ablation switch: `false` replaces the depth weight by 1 (every view that sees the
    /// voxel's direction counts, occluded or not). Only for experiments and tests.
    pub depth_weight: bool,
    /// Most voxels per spatial tile (see `tiles`): fusion holds one tile's TSDF and mesh
    /// at a time, so this bounds its memory. Shards are written once half this many
    /// voxels have gathered (small neighbouring tiles share one).
    pub batch_voxels: usize,
    /// Octree levels the leaves may use: the finest (edge `voxel_size`) and up to
    /// `octree_levels - 1` coarser ones, each twice the edge. 1 = a uniform grid.
    pub octree_levels: u32,
    /// A depth sample asks for voxels `footprint_scale` times its pixel footprint `z / f`
    /// (finer near the cameras), clamped to the octree's levels.
    pub footprint_scale: f64,
    /// Decoded frames kept in memory, in bytes; frames beyond it go to a scratch file
    /// beside the volumes (in the page cache, not in this process) and are read back
    /// from it on every use. Small by default so that memory does not grow with the scene.
    pub frame_cache_bytes: usize,
    /// Embedding space recorded in the manifest; `None` takes the scene's, else "unknown".
    pub embedding_space: Option<String>,
    /// Replace an existing volume of the same id.
    pub replace: bool,
    /// Set from another thread to stop: fusion checks it between frames and batches,
    /// returns [`FusionError::Cancelled`] and publishes nothing.
    pub cancel: Option<Arc<AtomicBool>>,
    /// Recorded in the manifest's provenance (e.g. the job that made the volume).
    pub provenance: serde_json::Value,
    /// Multiply the depth weight by the mesh-depth confidence (`false`: `w_conf = 1`, for
    /// ablations; the TSDF and mesh are then only built when `mesh_out` asks).
    pub confidence: bool,
    pub geometry: GeometryOptions,
    /// Also write the scene's mesh here (binary PLY).
    pub mesh_out: Option<std::path::PathBuf>,
    /// How the volume stores features: f16 (default) or int8 with a per-voxel scale.
    pub feature_encoding: FeatureEncoding,
    /// Where the fusion step runs (`auto`: a real GPU when present, else the CPU).
    pub device: ComputeDevice,
    /// Corrections of each view's samples beyond the method's formulas.
    pub refinements: Refinements,
    /// Finer where it matters ([`refine`]): at most this share of the finest voxels is
    /// split once below `voxel_size` where depth and features are sharp (0: never).
    pub refine_share: f64,
}

/// Corrections of each view's samples beyond the method's formulas, each its own switch
/// for ablations (README, "Fusion accuracy"; scored by the held-out suite,
/// `scripts/heldout`). The two that need the mesh do nothing without confidence.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Refinements {
    /// Weight each bilinear feature tap by whether its cell's pixels can show the voxel's
    /// surface ([`taps`]): features stop bleeding across depth edges.
    pub edge_aware_taps: bool,
    /// Fit each view's depth scale to the mesh rendered into it (a robust median,
    /// [`lesv_geometry::fit_depth`]) and correct its depth before weighting its samples.
    pub fit_depth_scale: bool,
    /// The confidence's sigma per view: the larger of `sigma` and 1.4826 x the view's
    /// median residual against the mesh (its noise, as a standard deviation), so that a
    /// noisy view's ordinary pixels are not all treated as outliers. Off by default: on
    /// the noisy held-out scenes it cost 0.7 to 1.4 mIoU (a noisy view's samples should
    /// weigh less, and a fixed sigma does that).
    pub residual_sigma: bool,
    /// Weight each pixel by how squarely its view sees the mesh there (|cos| of the
    /// surface normal and the ray, at least 0.1): grazing looks count less.
    pub incidence_weight: bool,
    /// Weight each pixel by how fine its feature cell is against the voxels: 1 while a
    /// cell spans at most [`DISTANCE_CELL_VOXELS`] voxels at the pixel's depth, falling
    /// with the square beyond (a far view's cell blurs many voxels into one feature).
    pub distance_weight: bool,
}

/// Voxels a feature cell may span before [`Refinements::distance_weight`] counts its
/// view less: 4 is what a ViT patch of 8 pixels spans at the default voxel size (two
/// pixel footprints) at the median depth, so only views farther than usual lose weight.
pub const DISTANCE_CELL_VOXELS: f64 = 4.0;

impl Default for Refinements {
    fn default() -> Self {
        Refinements {
            edge_aware_taps: true,
            fit_depth_scale: true,
            residual_sigma: false,
            incidence_weight: true,
            distance_weight: true,
        }
    }
}

/// [`FusionOptions::refine_share`]'s default: off. Splitting up to 10 % of the finest
/// voxels changed the held-out tuning scenes by -0.6 to +0.5 mIoU, -0.03 on average
/// (README, "Fusion accuracy"): the features, a ViT patch per 8 pixels, are coarser
/// than the voxels already, so children mostly repeat their parent's feature.
pub const DEFAULT_REFINE_SHARE: f64 = 0.0;

impl Default for FusionOptions {
    fn default() -> Self {
        FusionOptions {
            voxel_size: None,
            beta: None,
            depth_weight: true,
            batch_voxels: 1 << 17,
            octree_levels: 3,
            footprint_scale: 2.0,
            frame_cache_bytes: 8 << 20,
            embedding_space: None,
            replace: false,
            cancel: None,
            provenance: serde_json::Value::Null,
            confidence: true,
            geometry: GeometryOptions::default(),
            mesh_out: None,
            feature_encoding: FeatureEncoding::F16,
            device: ComputeDevice::Auto,
            refinements: Refinements::default(),
            refine_share: DEFAULT_REFINE_SHARE,
        }
    }
}

#[derive(Debug, thiserror::Error)]
pub enum FusionError {
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Volume(#[from] VolumeError),
    #[error("{0}")]
    Invalid(String),
    #[error("fusion was cancelled")]
    Cancelled,
    #[error(transparent)]
    Gpu(#[from] lesv_gpu::GpuError),
}

#[derive(Clone, Debug, Serialize)]
pub struct FusionReport {
    pub scene_id: String,
    pub frames: usize,
    pub feature_dim: usize,
    pub voxel_size: f64,
    pub beta: f64,
    pub level: u32,
    pub voxel_count: u64,
    /// Voxels dropped because no view gave them weight.
    pub unobserved_voxels: u64,
    pub shard_count: usize,
    pub seconds: f64,
    pub confidence: bool,
    /// The TSDF and mesh, when built.
    pub geometry: Option<GeometryReport>,
    /// (voxel, view) pairs that contributed a feature sample.
    pub samples: u64,
    /// The views' fitted depth scales, when fitted (`Refinements::fit_depth_scale`).
    pub depth_fit: Option<DepthFitReport>,
    /// Finest voxels split below `voxel_size` ([`refine`]).
    pub refined: refine::RefineReport,
    /// Wall time per stage, seconds, in the order the stages first ran (tile stages
    /// summed over the tiles).
    pub stage_seconds: Vec<(String, f64)>,
    /// Spatial tiles the scene was built in (1: the whole scene at once).
    pub tiles: usize,
    /// Where the fusion step ran: "cpu" or the GPU's name.
    pub device: String,
}

/// What every stage of one run reads: the options, and where progress goes.
struct Run<'a> {
    options: &'a FusionOptions,
    progress: &'a (dyn Fn(Progress) + Sync),
    /// Where TSDF integration and mesh-depth rendering run.
    geometry: &'a dyn GeometryBackend,
}

impl Run<'_> {
    /// Fusion checks between frames and batches; nothing is published after a cancel
    /// (the writer's drop removes the staging directory).
    fn check_cancelled(&self) -> Result<(), FusionError> {
        let cancelled = self
            .options
            .cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed));
        if cancelled {
            Err(FusionError::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// Fuses `scene` into `scenes_root/<scene_id>`; with `radiance`, the volume also holds
/// the radiance columns it samples at every voxel (the field depth came from).
pub fn fuse(
    scene: &Scene,
    scenes_root: &Path,
    scene_id: &str,
    options: &FusionOptions,
    radiance: Option<&dyn lesv_volume::RadianceSampler>,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<FusionReport, FusionError> {
    let started = Instant::now();
    lesv_volume::validate_scene_id(scene_id)?;
    let clock = StageClock::new();
    let geometry_backend = geometry_backend(options.device)?;
    let run = Run {
        options,
        progress: &|p: Progress| {
            clock.observe(p.stage);
            progress(p)
        },
        geometry: geometry_backend.as_ref(),
    };
    let frame_count = scene.frames.len();
    std::fs::create_dir_all(scenes_root).map_err(|e| SceneError::io(scenes_root, e))?;
    let mut store = FrameStore::new(scene, options.frame_cache_bytes, Some(scenes_root));
    let backend = backend(options.device)?;
    let device = backend.name();

    // Passes 1 and 2: the grid, then the octree's leaves.
    let extent = octree::measure(&mut store, &run)?;
    let dim = extent.dim;
    let grid = Grid::choose(extent, options)?;
    let Grid {
        root,
        level,
        voxel_size,
        beta,
        ..
    } = grid;
    let keys = octree::allocate_leaves(&mut store, &grid, &run)?;
    let (keys, refined) = refine::split_sharp(&mut store, &grid, keys, options.refine_share, &run)?;

    // Geometry and fusion run tile by tile (see `tiles`); a scene within one batch of
    // voxels is a single tile.
    options.geometry.validate().map_err(FusionError::Invalid)?;
    let batch = options.batch_voxels.max(1);
    let tiles = tiles::plan(&keys, level, batch);
    let keys = tiles::TileKeys::new(keys, tiles.len(), scenes_root)?;
    let ownership = tiles::Ownership::new(&tiles, RENDER_REACH);
    let with_geometry = options.confidence || options.mesh_out.is_some();
    let sigma = options.geometry.sigma.unwrap_or(voxel_size / 2.0);
    release_freed_memory();
    let mut tsdf_spill = Scratch::new(Some(scenes_root));
    let (taus, saved) = if with_geometry && tiles.len() > 1 {
        let (taus, saved) = tile_geometry::integrate_tiles(
            &mut store,
            &grid,
            &tiles,
            &ownership,
            &mut tsdf_spill,
            &run,
        )?;
        (Some(taus), saved)
    } else {
        (None, Vec::new())
    };

    // Pass 3: fuse tile by tile into shards.
    let embedding_space = options
        .embedding_space
        .clone()
        .or_else(|| scene.embedding_space.clone())
        .unwrap_or_else(|| "unknown".into());
    let spec = VolumeSpec {
        scene_id: scene_id.into(),
        feature_dim: dim,
        feature_encoding: options.feature_encoding,
        embedding_space,
        root,
        provenance: serde_json::json!({
            "tool": format!("lesv {}", env!("CARGO_PKG_VERSION")),
            "source": scene.dir.display().to_string(),
            "frames": frame_count,
            "voxel_size": voxel_size,
            "beta": beta,
            "depth_weight": options.depth_weight,
            "feature_encoding": options.feature_encoding.name(),
            "device": device,
            "confidence": if options.confidence { serde_json::to_value(&options.geometry).unwrap() } else { "off (w_conf = 1)".into() },
            "job": options.provenance,
        }),
        radiance_sh_degree: radiance.map(|r| r.sh_degree()),
        base_level: Some(level),
    };
    let writer = VolumeWriter::create(scenes_root, spec, options.replace)?;
    let mut shards = ShardGatherer::new(writer, radiance, dim, batch, keys.len());
    let mut tally =
        with_geometry.then(|| GeometryTally::new(options, sigma, tiles.len(), Some(scenes_root)));
    let mut samples = 0u64;
    let mut depth_scales: Vec<f32> = Vec::new();
    let mut scratch = Scratch::new(Some(scenes_root));
    for (t, tile) in tiles.iter().enumerate() {
        run.check_cancelled()?;
        shards.write_before_tile()?;
        release_freed_memory();
        let tile_keys = &*keys.get(tile.keys.clone())?;
        let at = TileAt {
            index: t,
            count: tiles.len(),
            voxels: keys.len() as u64,
        };
        let geometry = match &mut tally {
            Some(tally) => {
                let started = Instant::now();
                let g = tile_geometry::tile_geometry(
                    &mut store,
                    &grid,
                    tile,
                    &ownership,
                    taus.as_deref(),
                    saved.get(t).map(|s| (&tsdf_spill, s)),
                    at,
                    &run,
                )?;
                tally.add(t, tile, &g, &ownership, started);
                tally.keep_mesh(t, &g.mesh, &ownership, shards.writer())?;
                Some(g)
            }
            None => None,
        };
        let fused = accumulate::fuse_tile(
            &mut store,
            &grid,
            tile_keys,
            dim,
            geometry
                .as_ref()
                .filter(|_| options.confidence)
                .map(|g| (&g.mesh, sigma)),
            backend.as_ref(),
            at,
            &run,
            &mut scratch,
            &mut |sub_keys, sums| {
                shards.add(sub_keys, sums, geometry.as_ref().map(|g| &g.field), &root)
            },
        )?;
        samples += fused.samples;
        depth_scales.extend(fused.depth_scales);
    }
    shards.write_rest()?;
    // The last tile's buffers go back before the scene's mesh is joined.
    release_freed_memory();
    let geometry_report = tally.map(|t| t.finish(shards.writer())).transpose()?;
    (run.progress)(Progress {
        stage: Stage::Publishing,
        done: 1,
        total: 1,
        voxels: shards.written,
        tile: 0,
        tiles: 1,
        training: None,
    });
    let (written, unobserved) = (shards.written, shards.unobserved);
    let manifest = shards.finish()?;
    if let (Some(path), Some(mesh)) = (&options.mesh_out, &manifest.mesh) {
        // The stored mesh is a plain binary PLY: `mesh_out` is a copy of it.
        let stored = scenes_root.join(scene_id).join(&mesh.file);
        std::fs::copy(&stored, path).map_err(|e| lesv_scene::SceneError::io(path, e))?;
    }
    Ok(FusionReport {
        scene_id: scene_id.into(),
        frames: frame_count,
        feature_dim: dim,
        voxel_size,
        beta,
        level,
        voxel_count: written,
        unobserved_voxels: unobserved,
        shard_count: manifest.shards.len(),
        seconds: started.elapsed().as_secs_f64(),
        confidence: options.confidence,
        geometry: geometry_report,
        samples,
        depth_fit: DepthFitReport::of(&mut depth_scales),
        refined,
        stage_seconds: clock.finish(),
        tiles: tiles.len(),
        device,
    })
}

/// How far the fitted depth scales moved the views (each tile fits the views that see
/// it, so a view seen by several tiles counts once per tile).
#[derive(Clone, Debug, Serialize)]
pub struct DepthFitReport {
    /// (tile, view) pairs whose scale was fitted.
    pub fits: usize,
    /// Median and largest `|scale - 1|` over them.
    pub median_correction: f64,
    pub max_correction: f64,
}

impl DepthFitReport {
    fn of(scales: &mut [f32]) -> Option<DepthFitReport> {
        if scales.is_empty() {
            return None;
        }
        let mut corrections: Vec<f64> = scales.iter().map(|s| (*s as f64 - 1.0).abs()).collect();
        corrections.sort_by(f64::total_cmp);
        Some(DepthFitReport {
            fits: corrections.len(),
            median_correction: corrections[corrections.len() / 2],
            max_correction: *corrections.last().unwrap(),
        })
    }
}

#[cfg(test)]
mod tests;
