//! The build pipeline, scene in, published volume out: features for image-only frames
//! through the image tower (when given), then fusion, which publishes. `lesv fuse` and the
//! job worker both run [`build`], and [`JobOptions::fusion_options`] is the one place a
//! build's options become [`FusionOptions`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use lesv_fusion::{self as fusion, FusionError, FusionOptions, FusionReport, Progress, Stage};
use lesv_gpu::ComputeDevice;
use lesv_models::depth::DepthTower;
use lesv_models::features::{self, ExtractionReport, FeatureError, ImageTower};
use lesv_radiance::{MonoDepth, ReconstructError, ReconstructReport, Reconstructed, reconstruct};
use lesv_scene::{DepthMap, Frame, Scene};
use serde::Serialize;

use crate::JobOptions;

/// Where and how a build runs, beyond its [`JobOptions`].
pub struct BuildContext<'a> {
    /// Volumes go to `scenes_root/<scene_id>`.
    pub scenes_root: &'a Path,
    pub scene_id: &'a str,
    pub device: ComputeDevice,
    /// Computes features for frames without a feature file; without one such scenes fail.
    pub image_tower: Option<&'a ImageTower>,
    /// Predicts the monocular depth prior for depth-free frames without their own.
    pub depth_tower: Option<&'a DepthTower>,
    /// Where feature maps go when the scene directory is not writable (`None`: beside
    /// the frames only).
    pub feature_cache: Option<&'a Path>,
    /// Set from another thread to stop between frames; nothing is published then.
    pub cancel: Option<Arc<AtomicBool>>,
    /// Recorded in the manifest (the extraction report is added to it).
    pub provenance: serde_json::Value,
    /// Also write the scene's mesh here (binary PLY).
    pub mesh_out: Option<PathBuf>,
    /// Where reconstruction keeps its checkpoint, field and rendered depth (`None`:
    /// `reconstruction/<scene_id>` beside `scenes_root`). It must be readable under the
    /// scene's access rules.
    pub work_dir: Option<PathBuf>,
}

/// What a build did.
#[derive(Clone, Debug, Serialize)]
pub struct BuildReport {
    #[serde(flatten)]
    pub fusion: FusionReport,
    /// Present when frames needed features computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub features: Option<ExtractionReport>,
    /// Present when frames needed depth reconstructed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub reconstruction: Option<ReconstructReport>,
}

impl JobOptions {
    /// The fusion options these stand for (`None` fields take the fusion defaults).
    pub fn fusion_options(&self) -> FusionOptions {
        let d = FusionOptions::default();
        let g = lesv_geometry::GeometryOptions::default();
        FusionOptions {
            voxel_size: self.voxel_size,
            beta: self.beta,
            depth_weight: !self.no_depth_weight,
            embedding_space: self.embedding_space.clone(),
            replace: self.replace,
            batch_voxels: self.batch_voxels.unwrap_or(d.batch_voxels),
            octree_levels: self.octree_levels.unwrap_or(d.octree_levels),
            footprint_scale: self.footprint_scale.unwrap_or(d.footprint_scale),
            confidence: !self.no_confidence,
            geometry: lesv_geometry::GeometryOptions {
                levels: self.tsdf_levels.unwrap_or(g.levels),
                tau_q: self.tau_q.unwrap_or(g.tau_q),
                temperature: self.temperature.unwrap_or(g.temperature),
                truncation_voxels: self.truncation_voxels.unwrap_or(g.truncation_voxels),
                sigma: self.sigma,
            },
            feature_encoding: self.feature_encoding,
            refinements: lesv_fusion::Refinements {
                edge_aware_taps: !self.no_edge_taps,
                fit_depth_scale: !self.no_depth_fit,
                residual_sigma: self.residual_sigma,
                incidence_weight: !self.no_incidence_weight,
                distance_weight: !self.no_distance_weight,
            },
            refine_share: self.refine_share.unwrap_or(d.refine_share),
            ..d
        }
    }
}

/// The frame that needs features computed but cannot have them: no tower was given.
pub fn missing_tower_message(scene: &Scene, what_to_do: &str) -> String {
    let frame = scene.frames.iter().find(|f| f.feature_path.is_none());
    format!(
        "frame {:?} has no feature_file_path and there is no image tower to compute features from the images; {what_to_do} (deploy/models/README.md)",
        frame.map(|f| f.name.as_str()).unwrap_or_default()
    )
}

/// Extracts what the scene lacks, fuses it and publishes the volume. `progress` hears
/// [`Stage::ExtractingFeatures`] first when frames need features, then
/// [`Stage::Reconstructing`] when frames need depth, then fusion's stages.
pub fn build(
    scene: Scene,
    options: &JobOptions,
    context: BuildContext,
    progress: &(dyn Fn(Progress) + Sync),
) -> Result<BuildReport, FusionError> {
    let mut fusion_options = FusionOptions {
        device: context.device,
        cancel: context.cancel.clone(),
        provenance: context.provenance,
        mesh_out: context.mesh_out,
        ..options.fusion_options()
    };
    let (scene, features) = if features::needs_extraction(&scene) {
        let tower = context.image_tower.ok_or_else(|| {
            FusionError::Invalid(missing_tower_message(
                &scene,
                "give one with --image-model DIR",
            ))
        })?;
        let cancel = context.cancel.clone();
        let (scene, report) = features::extract_scene(
            &scene,
            tower,
            &options.features.clone().unwrap_or_default(),
            context.feature_cache,
            &|done, total| {
                progress(Progress {
                    stage: Stage::ExtractingFeatures,
                    done: done as u64,
                    total: total as u64,
                    voxels: 0,
                    tile: 0,
                    tiles: 1,
                    training: None,
                })
            },
            &|| cancel.as_ref().is_some_and(|c| c.load(Ordering::Relaxed)),
        )
        .map_err(|e| match e {
            FeatureError::Cancelled => FusionError::Cancelled,
            FeatureError::Scene(e) => FusionError::Scene(e),
            other => FusionError::Invalid(other.to_string()),
        })?;
        fusion_options.provenance["features"] =
            serde_json::to_value(&report).expect("serialisable");
        (scene, Some(report))
    } else {
        (scene, None)
    };
    let (scene, reconstruction) = if lesv_radiance::needs_reconstruction(&scene) {
        let work_dir = context.work_dir.clone().unwrap_or_else(|| {
            let data = context.scenes_root.parent().unwrap_or(context.scenes_root);
            data.join("reconstruction").join(context.scene_id)
        });
        let cancel = context.cancel.clone();
        let tower = context.depth_tower.map(TowerPrior);
        let mono = tower.as_ref().map(|t| t as &dyn MonoDepth);
        let done = reconstruct_depth(
            &scene,
            options,
            context.device,
            mono,
            &work_dir,
            progress,
            &|| cancel.as_ref().is_some_and(|c| c.load(Ordering::Relaxed)),
        )?;
        fusion_options.provenance["reconstruction"] =
            serde_json::to_value(&done.report).expect("serialisable");
        (done.scene, Some((done.report, done.field)))
    } else {
        (scene, None)
    };
    let (reconstruction, field) = reconstruction.unzip();
    // The field depth came from goes into the volume as its radiance columns.
    let sampler = field.as_ref().map(lesv_radiance::FieldSampler::new);
    let fusion = fusion::fuse(
        &scene,
        context.scenes_root,
        context.scene_id,
        &fusion_options,
        sampler
            .as_ref()
            .map(|s| s as &dyn lesv_volume::RadianceSampler),
        progress,
    )?;
    Ok(BuildReport {
        fusion,
        features,
        reconstruction,
    })
}

/// Depth for the frames without it: rendered from the field `options.svraster` names,
/// or from one trained on the scene's colours (its rays composited on `device`).
fn reconstruct_depth(
    scene: &Scene,
    options: &JobOptions,
    device: ComputeDevice,
    mono: Option<&dyn MonoDepth>,
    work_dir: &Path,
    progress: &(dyn Fn(Progress) + Sync),
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<Reconstructed, FusionError> {
    let reconstruction = lesv_radiance::ReconstructOptions {
        device,
        ..options.reconstruction.clone().unwrap_or_default()
    };
    let map = |e: ReconstructError| match e {
        ReconstructError::Cancelled => FusionError::Cancelled,
        ReconstructError::Scene(e) => FusionError::Scene(e),
        other => FusionError::Invalid(format!("reconstruction: {other}")),
    };
    if let Some(dir) = &options.svraster {
        return lesv_radiance::reconstruct::from_field(scene, dir, &reconstruction, mono, work_dir)
            .map_err(map);
    }
    let on_iteration = |s: lesv_radiance::TrainStatus| {
        progress(Progress {
            stage: Stage::Reconstructing,
            done: s.iteration as u64,
            total: s.iterations as u64,
            voxels: s.voxels as u64,
            tile: 0,
            tiles: 1,
            training: Some(fusion::Training {
                loss: s.loss,
                psnr: s.psnr,
            }),
        })
    };
    reconstruct(
        scene,
        &reconstruction,
        mono,
        work_dir,
        &on_iteration,
        cancelled,
    )
    .map_err(map)
}

/// The depth tower as reconstruction's prior: each frame's colour image through it.
struct TowerPrior<'a>(&'a DepthTower);

impl MonoDepth for TowerPrior<'_> {
    fn disparity(&self, frame: &Frame) -> Result<DepthMap, String> {
        let image = frame.load_rgb().map_err(|e| e.to_string())?;
        self.0.predict(&image).map_err(|e| e.to_string())
    }

    fn fingerprint(&self) -> String {
        self.0.fingerprint().to_string()
    }
}
