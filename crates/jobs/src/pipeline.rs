//! The build pipeline, scene in, published volume out: features for image-only frames
//! through the image tower (when given), then fusion, which publishes. `lesv fuse` and the
//! job worker both run [`build`], and [`JobOptions::fusion_options`] is the one place a
//! build's options become [`FusionOptions`].

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

use lesv_fusion::{self as fusion, FusionError, FusionOptions, FusionReport, Progress, Stage};
use lesv_gpu::ComputeDevice;
use lesv_models::features::{self, ExtractionReport, FeatureError, ImageTower};
use lesv_scene::Scene;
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
    /// Where feature maps go when the scene directory is not writable (`None`: beside
    /// the frames only).
    pub feature_cache: Option<&'a Path>,
    /// Set from another thread to stop between frames; nothing is published then.
    pub cancel: Option<Arc<AtomicBool>>,
    /// Recorded in the manifest (the extraction report is added to it).
    pub provenance: serde_json::Value,
    /// Also write the scene's mesh here (binary PLY).
    pub mesh_out: Option<PathBuf>,
}

/// What a build did.
#[derive(Clone, Debug, Serialize)]
pub struct BuildReport {
    #[serde(flatten)]
    pub fusion: FusionReport,
    /// Present when frames needed features computed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub features: Option<ExtractionReport>,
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
/// [`Stage::ExtractingFeatures`] first when frames need features, then fusion's stages.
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
    let fusion = fusion::fuse(
        &scene,
        context.scenes_root,
        context.scene_id,
        &fusion_options,
        progress,
    )?;
    Ok(BuildReport { fusion, features })
}
