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
//! Depends on `scene_io` (input) and `volume` (output).

mod frames;
pub mod gpu;
mod tiles;

use std::path::Path;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use glam::DVec3;
use half::f16;
use rayon::prelude::*;
use rustc_hash::FxHashSet;
use serde::Serialize;

pub use frames::FrameData;
use frames::{FrameStore, Scratch};
use lesv_geometry::{self as geometry, CellBox, GeometryOptions, GeometryReport};
use lesv_scene::{Scene, SceneError, raster_index};
use lesv_volume::{
    FeatureEncoding, FeatureRows, RootCube, ShardColumns, VolumeError, VolumeSpec, VolumeWriter,
    VoxelKey,
};

use crate::gpu::GpuFusion;
use lesv_gpu::ComputeDevice;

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
}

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

/// The stages of a fusion job, in the order they first run (the tile stages repeat per
/// tile). Progress consumers match on this, so a new or renamed stage is a compile error
/// wherever it is not handled.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Stage {
    /// Image-only frames through the image tower (jobs and `lesv extract`), before fusion.
    ExtractingFeatures,
    ReadingFrames,
    PlanningOctree,
    AllocatingVoxels,
    TsdfWeights,
    TsdfMarking,
    TsdfIntegrating,
    Meshing,
    RenderingMeshDepth,
    Fusing,
    Publishing,
}

impl Stage {
    /// What progress lines, job records and `stage_seconds` call it.
    pub const fn name(self) -> &'static str {
        match self {
            Stage::ExtractingFeatures => "extracting features",
            Stage::ReadingFrames => "reading frames",
            Stage::PlanningOctree => "planning octree",
            Stage::AllocatingVoxels => "allocating voxels",
            Stage::TsdfWeights => "tsdf: weights",
            Stage::TsdfMarking => "tsdf: marking",
            Stage::TsdfIntegrating => "tsdf: integrating",
            Stage::Meshing => "meshing",
            Stage::RenderingMeshDepth => "rendering mesh depth",
            Stage::Fusing => "fusing",
            Stage::Publishing => "publishing",
        }
    }
}

impl std::fmt::Display for Stage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

/// Where fusion is, for progress displays.
#[derive(Clone, Debug)]
pub struct Progress {
    pub stage: Stage,
    pub done: u64,
    pub total: u64,
    /// Voxels allocated so far (0 until the allocation pass ends).
    pub voxels: u64,
    /// The spatial tile being built, of `tiles` (0 of 1 outside the tile stages; the
    /// tile stages' `done` and `total` count within the tile).
    pub tile: u64,
    pub tiles: u64,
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
    /// Wall time per stage, seconds, in the order the stages first ran (tile stages
    /// summed over the tiles).
    pub stage_seconds: Vec<(String, f64)>,
    /// Spatial tiles the scene was built in (1: the whole scene at once).
    pub tiles: usize,
    /// Where the fusion step ran: "cpu" or the GPU's name.
    pub device: String,
}

/// Wall time per progress stage: a stage lasts from its first report to the next stage's,
/// summed over its runs (one per tile).
struct StageClock {
    /// Finished stages with their seconds, and the running one with its start.
    state: std::sync::Mutex<StageTimes>,
}

type StageTimes = (Vec<(String, f64)>, Option<(Stage, Instant)>);

impl StageClock {
    fn new() -> StageClock {
        StageClock {
            state: std::sync::Mutex::new((Vec::new(), None)),
        }
    }

    fn observe(&self, stage: Stage) {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let (done, current) = &mut *state;
        match current {
            Some((name, _)) if *name == stage => {}
            _ => {
                if let Some((name, since)) = current.take() {
                    add_stage(done, name.name(), since.elapsed().as_secs_f64());
                }
                *current = Some((stage, Instant::now()));
            }
        }
    }

    fn finish(&self) -> Vec<(String, f64)> {
        let mut state = self.state.lock().unwrap_or_else(|p| p.into_inner());
        let (done, current) = &mut *state;
        if let Some((name, since)) = current.take() {
            add_stage(done, name.name(), since.elapsed().as_secs_f64());
        }
        std::mem::take(done)
    }
}

/// Stages run again for every tile: their times add up under one name.
fn add_stage(done: &mut Vec<(String, f64)>, name: &str, seconds: f64) {
    tracing::debug!(stage = name, seconds, "stage done");
    match done.iter_mut().find(|(n, _)| n == name) {
        Some((_, total)) => *total += seconds,
        None => done.push((name.to_string(), seconds)),
    }
}

/// Fuses `scene` into `scenes_root/<scene_id>`.
pub fn fuse(
    scene: &Scene,
    scenes_root: &Path,
    scene_id: &str,
    options: &FusionOptions,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<FusionReport, FusionError> {
    let started = Instant::now();
    lesv_volume::validate_scene_id(scene_id)?;
    let clock = StageClock::new();
    let outer_progress = progress;
    let progress = &|p: Progress| {
        clock.observe(p.stage);
        outer_progress(p)
    };
    let samples = std::sync::atomic::AtomicU64::new(0);
    let cancelled = || {
        options
            .cancel
            .as_ref()
            .is_some_and(|c| c.load(Ordering::Relaxed))
    };
    let frame_count = scene.frames.len();
    std::fs::create_dir_all(scenes_root).map_err(|e| SceneError::io(scenes_root, e))?;
    let mut store = FrameStore::new(scene, options.frame_cache_bytes, Some(scenes_root));
    let gpu = options.device.resolve()?.map(GpuFusion::new);
    let device = gpu.as_ref().map_or("cpu".to_string(), |g| g.gpu().name());

    // Pass 1: bounds of the back-projected depth, the pixel footprint, and D.
    let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
    let mut footprints = Vec::with_capacity(frame_count);
    for_each_frame_depth(
        &mut store,
        Stage::ReadingFrames,
        progress,
        &cancelled,
        |frame, depth| {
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
        },
    )?;
    let dim = store
        .feature_dim()
        .ok_or_else(|| FusionError::Invalid("the scene has no frames".into()))?;
    if footprints.is_empty() {
        return Err(FusionError::Invalid(format!(
            "{}: no frame has any valid depth; check depth_file_path and depth_unit_scale_factor",
            scene.dir.display()
        )));
    }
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
    let wanted_level = |z: f32, frame: &lesv_scene::Frame| -> u32 {
        let footprint =
            options.footprint_scale * z as f64 / frame.intrinsics.fx.max(frame.intrinsics.fy);
        let coarser = (footprint / voxel_size).log2().floor().max(0.0) as u32;
        level.saturating_sub(coarser).max(min_level)
    };
    // FxHash: the keys are already well-mixed integers, and SipHash was most of these passes.
    let mut blocked: FxHashSet<u64> = FxHashSet::default();
    if min_level < level {
        for_each_frame_depth(
            &mut store,
            Stage::PlanningOctree,
            progress,
            &cancelled,
            |frame, depth| {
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
                        let parent =
                            VoxelKey::new(up, key.i >> shift, key.j >> shift, key.k >> shift)
                                .expect("an ancestor of a voxel inside the root");
                        if !blocked.insert(parent.encode()) {
                            break;
                        }
                    }
                }
            },
        )?;
    }
    let mut leaves: FxHashSet<u64> = FxHashSet::default();
    for_each_frame_depth(
        &mut store,
        Stage::AllocatingVoxels,
        progress,
        &cancelled,
        |frame, depth| {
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
        },
    )?;
    drop(blocked);
    let mut keys: Vec<u64> = leaves.into_iter().collect();
    keys.par_sort_unstable();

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
        let (taus, saved) = integrate_tiles(
            &mut store,
            &root,
            voxel_size,
            options,
            &tiles,
            &ownership,
            &mut tsdf_spill,
            progress,
            &cancelled,
        )?;
        (Some(taus), saved)
    } else {
        (None, Vec::new())
    };

    // Pass 3: fuse batch by batch; each batch becomes one shard.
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
    };
    let mut writer = VolumeWriter::create(scenes_root, spec, options.replace)?;
    let mut unobserved = 0u64;
    let mut written = 0u64;
    let mut geometry_report = with_geometry.then(|| GeometryReport {
        levels: options.geometry.levels,
        corners: vec![0; options.geometry.levels as usize],
        sigma,
        ..Default::default()
    });
    let mut edges = geometry::EdgeTally::default();
    let mut mesh_parts: Vec<(usize, geometry::Mesh)> = Vec::new();
    let mut geometry_seconds = 0.0;
    let mut pending = FusedColumns::default();
    let mut scratch = Scratch::new(Some(scenes_root));
    for (t, tile) in tiles.iter().enumerate() {
        if cancelled() {
            return Err(FusionError::Cancelled); // the writer's drop removes the staging dir
        }
        // Voxels gathered from earlier tiles are written now, unless few, so that they
        // are not held through this tile's geometry (the peak of a tile's memory).
        if pending.keys.len() >= batch.div_ceil(8) {
            written += pending.write(&mut writer, dim)?;
        }
        release_freed_memory();
        let tile_keys = &*keys.get(tile.keys.clone())?;
        let at = TileAt {
            index: t,
            count: tiles.len(),
            voxels: keys.len() as u64,
        };
        let geometry = if with_geometry {
            let started = Instant::now();
            let g = tile_geometry(
                &mut store,
                &root,
                voxel_size,
                options,
                tile,
                &ownership,
                taus.as_deref(),
                saved.get(t).map(|s| (&tsdf_spill, s)),
                at,
                progress,
                &cancelled,
            )?;
            tracing::debug!(
                tile = t,
                voxels = tile_keys.len(),
                corners = ?g.corners,
                triangles = g.mesh.triangles.len(),
                "tile geometry"
            );
            let report = geometry_report.as_mut().expect("made with geometry");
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
            edges.add(&g.mesh, tile.core);
            geometry_seconds += started.elapsed().as_secs_f64();
            Some(g)
        } else {
            None
        };
        let mut emit = |sub_keys: &[u64], fused: BatchSums| -> Result<(), FusionError> {
            if pending.keys.is_empty() {
                // The most it holds before a write: no growth by doubling and copying.
                let most = batch.div_ceil(2).saturating_add(sub_batch_voxels(dim));
                pending.reserve(most.min(keys.len()), dim);
            }
            for (v, &key) in sub_keys.iter().enumerate() {
                let weight = fused.weight[v];
                let feature = &fused.feature[v * dim..(v + 1) * dim];
                let norm = feature.iter().map(|x| x * x).sum::<f32>().sqrt();
                if weight <= 1e-6 || norm <= 1e-12 {
                    unobserved += 1;
                    continue;
                }
                pending.keys.push(key);
                pending.geometry.push(match &geometry {
                    Some(g) => g.field.sample(
                        root.origin,
                        root.centre(VoxelKey::decode(key).expect("keys made here")),
                    ),
                    None => f32::NAN,
                });
                let c = &fused.colour[v * 3..v * 3 + 3];
                let channel = |x: f32| (x / weight).round().clamp(0.0, 255.0) as u8;
                pending
                    .colour
                    .push([channel(c[0]), channel(c[1]), channel(c[2]), 255]);
                pending
                    .feature
                    .extend(feature.iter().map(|x| f16::from_f32(x / norm)));
                pending.weight.push(weight);
            }
            // A shard is written once half a tile's worth has gathered (small tiles share
            // one; a tile never spans more than two).
            if pending.keys.len() >= batch.div_ceil(2) {
                written += pending.write(&mut writer, dim)?;
            }
            Ok(())
        };
        fuse_tile(
            &mut store,
            scene,
            &root,
            tile_keys,
            dim,
            beta,
            options.depth_weight,
            geometry
                .as_ref()
                .filter(|_| options.confidence)
                .map(|g| (&g.mesh, sigma)),
            &samples,
            gpu.as_ref(),
            &|stage, k| {
                progress(Progress {
                    stage,
                    done: k as u64,
                    total: frame_count as u64,
                    voxels: at.voxels,
                    tile: at.index as u64,
                    tiles: at.count as u64,
                })
            },
            &mut scratch,
            &mut emit,
        )?;
        if let Some(g) = geometry
            && options.mesh_out.is_some()
        {
            mesh_parts.push((t, g.mesh));
        }
    }
    written += pending.write(&mut writer, dim)?;
    if let Some(report) = geometry_report.as_mut() {
        report.mesh_boundary = edges.finish();
        report.seconds = geometry_seconds;
    }
    if let Some(path) = &options.mesh_out {
        let owned: Vec<Vec<bool>> = mesh_parts
            .iter()
            .map(|(t, mesh)| mesh.cells.iter().map(|&c| ownership.owns(*t, c)).collect())
            .collect();
        let meshes: Vec<geometry::Mesh> = mesh_parts.into_iter().map(|(_, m)| m).collect();
        let (vertices, triangles) = geometry::join_tiles(&meshes, &owned);
        lesv_scene::ply::write_mesh(path, &vertices, &triangles)?;
    }
    progress(Progress {
        stage: Stage::Publishing,
        done: 1,
        total: 1,
        voxels: written,
        tile: 0,
        tiles: 1,
    });
    let manifest = writer.finish()?;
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
        samples: samples.into_inner(),
        stage_seconds: clock.finish(),
        tiles: tiles.len(),
        device,
    })
}

/// Hands memory freed so far back to the system (glibc keeps freed pages for reuse, so
/// a pass's hash sets or a tile's buffers would otherwise stay resident).
fn release_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free heap pages to the kernel.
    unsafe {
        libc::malloc_trim(0);
    }
}

/// Where a tile stands among all, for progress.
#[derive(Clone, Copy)]
struct TileAt {
    index: usize,
    count: usize,
    voxels: u64,
}

/// What one tile's geometry hands to fusion.
struct TileGeometry {
    /// The blended TSDF at the finest level, exact over the tile's cells.
    field: geometry::Field,
    /// The mesh of the tile and its margin (owned triangles first).
    mesh: geometry::Mesh,
    /// TSDF corners per level, finest first (with the margin's).
    corners: Vec<usize>,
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
const RENDER_REACH: i32 = 4;

/// Marks and integrates `levels` over the frames that can see them.
fn build_tsdf(
    store: &mut FrameStore,
    levels: &mut [geometry::TsdfGrid],
    region: (DVec3, DVec3),
    at: Option<TileAt>,
    progress: &(dyn Fn(Progress) + Sync),
    cancelled: &dyn Fn() -> bool,
) -> Result<(), FusionError> {
    let (lo, hi) = region;
    let frames = &store.scene().frames;
    let seen: Vec<usize> = (0..frames.len())
        .filter(|&k| frames[k].may_see_box(lo, hi))
        .collect();
    for (stage, integrate) in [(Stage::TsdfMarking, false), (Stage::TsdfIntegrating, true)] {
        for &k in &seen {
            if cancelled() {
                return Err(FusionError::Cancelled);
            }
            progress(Progress {
                stage: if at.is_none() {
                    Stage::TsdfWeights
                } else {
                    stage
                },
                done: k as u64,
                total: frames.len() as u64,
                voxels: at.map_or(0, |a| a.voxels),
                tile: at.map_or(0, |a| a.index as u64),
                tiles: at.map_or(1, |a| a.count as u64),
            });
            let data = store.get(k)?;
            let median = store.median_depth(k, &data.depth);
            let frame = &store.scene().frames[k];
            for l in levels.iter_mut() {
                if integrate {
                    l.integrate(frame, &data.depth);
                } else if let Some(median) = median {
                    l.allocate_with_median(frame, &data.depth, median);
                }
            }
        }
        if !integrate {
            levels.iter_mut().for_each(|l| l.prepare());
        }
    }
    Ok(())
}

/// The region (metres) a tile's TSDF covers, clamped to the scene's root cube and margin.
fn tile_bounds(root: &RootCube, voxel_size: f64, cells: CellBox, margin: f64) -> (DVec3, DVec3) {
    let (lo, hi) = cells.metres(root.origin, voxel_size);
    let (root_lo, root_hi) = (
        root.origin - DVec3::splat(margin),
        root.origin + DVec3::splat(root.root_size + margin),
    );
    (lo.max(root_lo), hi.min(root_hi))
}

/// First pass over a scene of several tiles: integrates each tile's TSDF once, keeps
/// its levels in `spill` for the tile pass, and counts the weights of the corners each
/// tile owns, which gives the blend's `tau` per fine level over the whole scene.
#[allow(clippy::too_many_arguments)]
fn integrate_tiles(
    store: &mut FrameStore,
    root: &RootCube,
    voxel_size: f64,
    options: &FusionOptions,
    tiles: &[tiles::Tile],
    ownership: &tiles::Ownership,
    spill: &mut Scratch,
    progress: &(dyn Fn(Progress) + Sync),
    cancelled: &dyn Fn() -> bool,
) -> Result<(Vec<f32>, Vec<SavedTsdf>), FusionError> {
    let g = &options.geometry;
    let fine_levels = (g.levels - 1) as usize;
    let mut histograms = vec![geometry::WeightHistogram::default(); fine_levels];
    let mut saved = Vec::with_capacity(tiles.len());
    for (t, tile) in tiles.iter().enumerate() {
        let levels = tile_tsdf(
            store, root, voxel_size, options, tile, None, progress, cancelled,
        )?;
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
struct SavedTsdf {
    levels: Vec<(u64, usize)>,
}

/// A tile's TSDF levels, marked and integrated from the frames that see its region.
#[allow(clippy::too_many_arguments)]
fn tile_tsdf(
    store: &mut FrameStore,
    root: &RootCube,
    voxel_size: f64,
    options: &FusionOptions,
    tile: &tiles::Tile,
    at: Option<TileAt>,
    progress: &(dyn Fn(Progress) + Sync),
    cancelled: &dyn Fn() -> bool,
) -> Result<Vec<geometry::TsdfGrid>, FusionError> {
    let g = &options.geometry;
    let margin = tile_margin(g);
    let region = tile.core.grown(margin);
    let bounds = tile_bounds(root, voxel_size, region, voxel_size * f64::from(margin));
    // A single tile marks everything, as the whole-scene method does.
    let limit = (region != CellBox::ALL).then_some(bounds);
    let mut levels = geometry::tsdf_levels(root.origin, voxel_size, g, region, limit);
    build_tsdf(store, &mut levels, bounds, at, progress, cancelled)?;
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
fn tile_geometry(
    store: &mut FrameStore,
    root: &RootCube,
    voxel_size: f64,
    options: &FusionOptions,
    tile: &tiles::Tile,
    ownership: &tiles::Ownership,
    taus: Option<&[f32]>,
    saved: Option<(&Scratch, &SavedTsdf)>,
    at: TileAt,
    progress: &(dyn Fn(Progress) + Sync),
    cancelled: &dyn Fn() -> bool,
) -> Result<TileGeometry, FusionError> {
    let g = &options.geometry;
    let levels = match saved {
        Some((spill, saved)) => load_tsdf(spill, saved, root, voxel_size, g)?,
        None => tile_tsdf(
            store,
            root,
            voxel_size,
            options,
            tile,
            Some(at),
            progress,
            cancelled,
        )?,
    };
    progress(Progress {
        stage: Stage::Meshing,
        done: 0,
        total: 1,
        voxels: at.voxels,
        tile: at.index as u64,
        tiles: at.count as u64,
    });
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

#[derive(Default)]
struct FusedColumns {
    keys: Vec<u64>,
    geometry: Vec<f32>,
    colour: Vec<[u8; 4]>,
    feature: Vec<f16>,
    weight: Vec<f32>,
}

impl FusedColumns {
    fn reserve(&mut self, voxels: usize, dim: usize) {
        self.keys.reserve_exact(voxels);
        self.geometry.reserve_exact(voxels);
        self.colour.reserve_exact(voxels);
        self.feature.reserve_exact(voxels * dim);
        self.weight.reserve_exact(voxels);
    }

    /// Writes the gathered voxels as one shard (none when empty) and starts again;
    /// returns how many it wrote.
    fn write(&mut self, writer: &mut VolumeWriter, dim: usize) -> Result<u64, FusionError> {
        if self.keys.is_empty() {
            return Ok(0);
        }
        let count = self.keys.len() as u64;
        writer.write_shard(&ShardColumns {
            keys: &self.keys,
            geometry: &self.geometry,
            colour: &self.colour,
            feature: FeatureRows::F16 {
                dim,
                values: &self.feature,
            },
            weight: &self.weight,
        })?;
        *self = FusedColumns::default();
        Ok(count)
    }
}

/// Weighted sums for one batch: `feature` is `sum w f` (n x D), `colour` `sum w rgb`
/// (n x 3), `weight` `sum w`.
struct BatchSums {
    feature: Vec<f32>,
    colour: Vec<f32>,
    weight: Vec<f32>,
}

/// Voxels handed to one rayon task: small enough to balance, large enough to amortise.
const VOXELS_PER_TASK: usize = 2048;

/// Receives each sub-batch's keys and sums.
type EmitSums<'a> = dyn FnMut(&[u64], BatchSums) -> Result<(), FusionError> + 'a;

/// Bytes of feature sums fused at once: a tile's voxels go through in sub-batches of
/// this size, so the sums never need a whole tile's worth of memory.
const SUMS_BYTES: usize = 8 << 20;

/// Voxels fused at once: [`SUMS_BYTES`] of sums.
fn sub_batch_voxels(dim: usize) -> usize {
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

/// Fuses the voxels of one tile from every frame that can see them, handing each
/// sub-batch's sums to `emit(keys, sums)` in key order. With a mesh, each frame's
/// confidence comes from that mesh's depth, rendered once per frame for the tile.
#[allow(clippy::too_many_arguments)]
fn fuse_tile(
    store: &mut FrameStore,
    scene: &Scene,
    root: &RootCube,
    keys: &[u64],
    dim: usize,
    beta: f64,
    depth_weight: bool,
    confidence: Option<(&geometry::Mesh, f64)>,
    samples: &std::sync::atomic::AtomicU64,
    gpu: Option<&GpuFusion>,
    progress: &dyn Fn(Stage, usize),
    scratch: &mut Scratch,
    emit: &mut EmitSums<'_>,
) -> Result<(), FusionError> {
    if keys.is_empty() {
        return Ok(());
    }
    let frames = &scene.frames;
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
    // frames at a time in parallel, wait in the scratch file for every sub-batch.
    let mut maps: Vec<(u64, usize)> = Vec::new();
    scratch.clear();
    if let Some((mesh, sigma)) = confidence {
        let chunk_frames = 2 * rayon::current_num_threads();
        for chunk in seen.chunks(chunk_frames) {
            progress(Stage::RenderingMeshDepth, chunk[0]);
            let data: Vec<Arc<FrameData>> = chunk
                .iter()
                .map(|&k| store.get(k))
                .collect::<Result<_, _>>()?;
            let rendered: Vec<Vec<u8>> = chunk
                .par_iter()
                .zip(&data)
                .map(|(&k, data)| {
                    let depth = &data.depth;
                    let mesh_depth =
                        geometry::render_depth(mesh, &frames[k], depth.width, depth.height);
                    geometry::confidence(&mesh_depth, depth, sigma)
                })
                .collect();
            for map in rendered {
                maps.push((scratch.append(&[&map])?, map.len()));
            }
        }
    }
    let mut map = Vec::new();
    let inv_two_beta_sq = 1.0 / (2.0 * beta * beta);
    let per_batch = sub_batch_voxels(dim);
    for (b, (sub_keys, sub_centres)) in keys
        .chunks(per_batch)
        .zip(centres.chunks(per_batch))
        .enumerate()
    {
        let n = sub_keys.len();
        let (sub_lo, sub_hi) = voxel_bounds(root, sub_keys, sub_centres);
        let mut sums = BatchSums {
            feature: vec![0.0; n * dim],
            colour: vec![0.0; n * 3],
            weight: vec![0.0; n],
        };
        let gpu_batch = match gpu {
            Some(gpu) => Some(gpu.begin(sub_centres, dim)?),
            None => None,
        };
        for (i, &k) in seen.iter().enumerate() {
            let frame = &frames[k];
            if !frame.may_see_box(sub_lo, sub_hi) {
                continue;
            }
            progress(
                Stage::Fusing,
                (b * seen.len() + i) * frames.len()
                    / (keys.len().div_ceil(per_batch) * seen.len()).max(1),
            );
            let data = store.get(k)?;
            let frame_confidence = match confidence {
                Some(_) => {
                    let (offset, len) = maps[i];
                    map.resize(len, 0);
                    scratch.read(offset, &mut map)?;
                    Some(map.as_slice())
                }
                None => None,
            };
            if let (Some(gpu), Some(batch)) = (gpu, gpu_batch.as_ref()) {
                gpu.add_frame(
                    batch,
                    frame,
                    &data,
                    frame_confidence,
                    depth_weight,
                    inv_two_beta_sq,
                )?;
                continue;
            }
            fuse_frame(
                frame,
                &data,
                frame_confidence,
                sub_centres,
                &mut sums,
                dim,
                depth_weight,
                inv_two_beta_sq,
                samples,
            );
        }
        if let (Some(gpu), Some(batch)) = (gpu, gpu_batch) {
            let totals = gpu.finish(batch)?;
            samples.fetch_add(totals.samples, Ordering::Relaxed);
            sums = BatchSums {
                feature: totals.feature,
                colour: totals.colour,
                weight: totals.weight,
            };
        }
        emit(sub_keys, sums)?;
    }
    Ok(())
}

/// Adds one frame's samples to every voxel of a batch on the CPU.
#[allow(clippy::too_many_arguments)]
fn fuse_frame(
    frame: &lesv_scene::Frame,
    data: &FrameData,
    frame_confidence: Option<&[u8]>,
    centres: &[DVec3],
    sums: &mut BatchSums,
    dim: usize,
    depth_weight: bool,
    inv_two_beta_sq: f64,
    samples: &std::sync::atomic::AtomicU64,
) {
    let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
    let (dw, dh) = (data.depth.width, data.depth.height);
    sums.feature
        .par_chunks_mut(VOXELS_PER_TASK * dim)
        .zip(sums.colour.par_chunks_mut(VOXELS_PER_TASK * 3))
        .zip(sums.weight.par_chunks_mut(VOXELS_PER_TASK))
        .zip(centres.par_chunks(VOXELS_PER_TASK))
        .for_each(|(((feature, colour), weight), centres)| {
            let mut sample = vec![0f32; dim];
            let mut taken = 0u64;
            for (v, &centre) in centres.iter().enumerate() {
                let Some((u, px_v, z)) = frame.project(centre) else {
                    continue;
                };
                if !(u >= 0.0 && px_v >= 0.0 && u < w as f64 && px_v < h as f64) {
                    continue;
                }
                let Some(pixel) = raster_index(u, px_v, w, h, dw, dh) else {
                    continue;
                };
                let surface = data.depth.data[pixel] as f64;
                if !surface.is_finite() {
                    continue;
                }
                let mut ws = if depth_weight {
                    (-(z - surface).powi(2) * inv_two_beta_sq).exp() as f32
                } else {
                    1.0
                };
                if let Some(conf) = frame_confidence {
                    ws *= conf[pixel] as f32 / 255.0;
                }
                if ws < 1e-8 {
                    continue;
                }
                data.features.sample_bilinear(u, px_v, w, h, &mut sample);
                for (acc, s) in feature[v * dim..(v + 1) * dim].iter_mut().zip(&sample) {
                    *acc += ws * s;
                }
                if let Some(rgb) = data.rgb.at_image_pixel(u, px_v, w, h) {
                    for c in 0..3 {
                        colour[v * 3 + c] += ws * rgb[c] as f32;
                    }
                }
                weight[v] += ws;
                taken += 1;
            }
            samples.fetch_add(taken, Ordering::Relaxed);
        });
}

/// Loads every frame in turn (reporting `stage` progress) and hands its depth map to `visit`.
fn for_each_frame_depth(
    store: &mut FrameStore,
    stage: Stage,
    progress: &(dyn Fn(Progress) + Sync),
    cancelled: &dyn Fn() -> bool,
    mut visit: impl FnMut(&lesv_scene::Frame, &lesv_scene::DepthMap),
) -> Result<(), FusionError> {
    let frames = &store.scene().frames;
    let total = frames.len() as u64;
    for (k, frame) in frames.iter().enumerate() {
        if cancelled() {
            return Err(FusionError::Cancelled);
        }
        progress(Progress {
            stage,
            done: k as u64,
            total,
            voxels: 0,
            tile: 0,
            tiles: 1,
        });
        let data = store.get(k)?;
        visit(frame, &data.depth);
    }
    Ok(())
}

/// `key(world point, z)` of every valid depth pixel, without repeats within a row: rows
/// run in parallel, and neighbouring pixels mostly give the same voxel, so the caller's
/// set sees a fraction of the pixels.
fn depth_point_keys(
    frame: &lesv_scene::Frame,
    depth: &lesv_scene::DepthMap,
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
fn for_each_depth_point(
    frame: &lesv_scene::Frame,
    depth: &lesv_scene::DepthMap,
    mut visit: impl FnMut(DVec3, f32),
) {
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

#[cfg(test)]
mod tests;
