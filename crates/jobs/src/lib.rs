//! Fusion jobs: a durable queue (the [`JobQueue`] seam: SQLite under `DATA_DIR/jobs.db`
//! by default, or PostgreSQL shared by many processes) and background workers that run
//! `fusion::fuse` and publish volumes the catalog then serves.
//!
//! Guarantees: a submitted job is stored before `submit` returns; a job that was running
//! when its process died is re-run (SQLite: at the next start; PostgreSQL: by any worker
//! once its lease runs out), or, when its volume had already been published, marked
//! succeeded after checking that volume; a job is reported succeeded only after its
//! volume is published, and only by the worker holding it; a cancelled or failed job
//! leaves no volume (fusion writes into a staging directory that is removed unless
//! published).
//!
//! Depends on `lesv-scene`, `lesv-models` (features), `lesv-fusion` and `lesv-volume`.
//! Knows nothing of gRPC. The build itself (extract, fuse, publish) is `pipeline`'s,
//! shared with `lesv fuse`.

pub mod pipeline;
mod postgres;
mod queue;
mod sqlite;
mod worker;

pub use pipeline::{BuildContext, BuildReport, build};
pub use postgres::PostgresQueue;
pub use queue::{JobQueue, Lease, QueueLocation, open_queue, redact_url};
pub use sqlite::SqliteQueue;

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Condvar, Mutex};

use dashmap::DashMap;
use serde::{Deserialize, Serialize};
use tokio::sync::broadcast;

use lesv_models::depth::DepthTower;
use lesv_models::features::{self, ExtractOptions, ImageTower};
use lesv_scene as scene_io;
use lesv_volume as volume;

/// File name of the job database inside the data directory.
pub const DB_FILE: &str = "jobs.db";
/// Most jobs one list call returns.
pub const MAX_LIST: usize = 10_000;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JobState {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

impl JobState {
    pub fn name(self) -> &'static str {
        match self {
            JobState::Queued => "queued",
            JobState::Running => "running",
            JobState::Succeeded => "succeeded",
            JobState::Failed => "failed",
            JobState::Cancelled => "cancelled",
        }
    }

    pub fn parse(name: &str) -> Option<JobState> {
        [
            JobState::Queued,
            JobState::Running,
            JobState::Succeeded,
            JobState::Failed,
            JobState::Cancelled,
        ]
        .into_iter()
        .find(|s| s.name() == name)
    }

    pub fn is_final(self) -> bool {
        matches!(
            self,
            JobState::Succeeded | JobState::Failed | JobState::Cancelled
        )
    }
}

/// Fusion options a build carries (a job's, or `lesv fuse`'s); `None` = the fusion
/// default. [`JobOptions::fusion_options`] maps them.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct JobOptions {
    pub voxel_size: Option<f64>,
    pub beta: Option<f64>,
    pub embedding_space: Option<String>,
    pub replace: bool,
    pub batch_voxels: Option<usize>,
    #[serde(default)]
    pub no_confidence: bool,
    #[serde(default)]
    pub sigma: Option<f64>,
    #[serde(default)]
    pub tsdf_levels: Option<u32>,
    #[serde(default)]
    pub tau_q: Option<f64>,
    #[serde(default)]
    pub temperature: Option<f64>,
    #[serde(default)]
    pub octree_levels: Option<u32>,
    /// How features are extracted for frames without a feature file (`None`: defaults).
    #[serde(default)]
    pub features: Option<ExtractOptions>,
    /// How the volume stores features (f16 unless asked).
    #[serde(default)]
    pub feature_encoding: lesv_volume::FeatureEncoding,
    /// Voxel edge a depth sample asks for, in pixel footprints `z / f`.
    #[serde(default)]
    pub footprint_scale: Option<f64>,
    /// TSDF truncation, in cells of each level.
    #[serde(default)]
    pub truncation_voxels: Option<f64>,
    /// Ablation: every view weighs 1 instead of by depth agreement.
    #[serde(default)]
    pub no_depth_weight: bool,
    /// Ablations of the fusion's refinements (`lesv_fusion::Refinements`): edge-aware
    /// taps and the depth-scale fit are on unless switched off here; the per-view sigma
    /// is off unless `residual_sigma` asks.
    #[serde(default)]
    pub no_edge_taps: bool,
    #[serde(default)]
    pub no_depth_fit: bool,
    #[serde(default)]
    pub residual_sigma: bool,
    #[serde(default)]
    pub no_incidence_weight: bool,
    #[serde(default)]
    pub no_distance_weight: bool,
    /// Share of the finest voxels that may be split below the voxel size where the scene
    /// is sharp (`None`: the fusion's default; 0: never).
    #[serde(default)]
    pub refine_share: Option<f64>,
    /// How frames without depth are reconstructed (`None`: the defaults).
    #[serde(default)]
    pub reconstruction: Option<lesv_radiance::ReconstructOptions>,
    /// Render depth for frames without it from this trained field (the layout of
    /// `lesv_radiance::store`, e.g. from `deploy/models/export_svraster.py`) instead of
    /// training one.
    #[serde(default)]
    pub svraster: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct JobSpec {
    pub scene_id: String,
    /// Scene directory, canonical (absolute, no symlinks) once submitted.
    pub source: PathBuf,
    pub options: JobOptions,
}

/// A job as stored, plus what the worker knows about it.
#[derive(Clone, Debug, PartialEq)]
pub struct JobRecord {
    pub id: String,
    pub spec: JobSpec,
    pub state: JobState,
    pub stage: String,
    pub fraction: f64,
    pub voxels: u64,
    pub message: String,
    /// The fusion report of a succeeded job.
    pub result: Option<serde_json::Value>,
    pub attempts: u32,
    pub cancel_requested: bool,
    pub created_at: f64,
    pub started_at: Option<f64>,
    pub finished_at: Option<f64>,
    /// The last training iteration's numbers, once a reconstruction has run.
    pub training: Option<TrainingProgress>,
}

/// Where a running job is, as its worker records it.
#[derive(Clone, Debug, PartialEq)]
pub struct JobProgress {
    pub stage: String,
    pub fraction: f64,
    pub voxels: u64,
    /// While reconstructing.
    pub training: Option<TrainingProgress>,
}

/// One training iteration of a reconstruction, for watchers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainingProgress {
    pub iteration: u64,
    pub iterations: u64,
    pub loss: f32,
    /// dB, on the iteration's rays.
    pub psnr: f32,
}

impl JobRecord {
    /// Seconds left, extrapolated from the time and fraction so far; `None` when unknown.
    pub fn eta_seconds(&self) -> Option<f64> {
        if self.state != JobState::Running || self.fraction <= 0.01 {
            return None;
        }
        let elapsed = now() - self.started_at?;
        Some((elapsed / self.fraction * (1.0 - self.fraction)).max(0.0))
    }
}

#[derive(Debug, thiserror::Error)]
pub enum JobError {
    /// The submission cannot run as given; nothing was queued.
    #[error("{0}")]
    InvalidArgument(String),
    #[error("no job {0:?}")]
    NotFound(String),
    #[error("job store: {0}")]
    Store(String),
}

/// Unix time in seconds.
pub fn now() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

pub struct JobsConfig {
    /// Directories submissions may read scenes from (canonicalised on start).
    pub allowed_roots: Vec<PathBuf>,
    /// Jobs this process runs at once; 0 runs none (`serve --no-workers` on a shared
    /// queue: it takes submissions, `lesv worker` processes run them).
    pub concurrency: usize,
    /// Computes features for frames that have none (image-only scenes); without it such
    /// scenes are refused at submission.
    pub image_tower: Option<Arc<ImageTower>>,
    /// Predicts monocular depth, the reconstruction's prior, for depth-free frames that
    /// bring none of their own (`mono_depth_file_path`).
    pub depth_tower: Option<Arc<DepthTower>>,
    /// Where the fusion step runs.
    pub device: lesv_gpu::ComputeDevice,
    /// Starts a job gets before a worker death ends it FAILED.
    pub max_attempts: u32,
    /// Largest image (colour, depth, feature map) a job decodes, in pixels.
    pub max_image_pixels: u64,
}

/// The queue and its workers.
pub struct Jobs {
    store: Box<dyn JobQueue>,
    scenes_root: PathBuf,
    allowed_roots: Vec<PathBuf>,
    max_image_pixels: u64,
    image_tower: Option<Arc<ImageTower>>,
    depth_tower: Option<Arc<DepthTower>>,
    device: lesv_gpu::ComputeDevice,
    /// Where feature maps are cached when a scene directory is not writable.
    feature_cache: PathBuf,
    events: broadcast::Sender<JobRecord>,
    /// The jobs this process runs, each with the flag that stops it.
    cancels: DashMap<String, Arc<AtomicBool>>,
    wake: (Mutex<()>, Condvar),
    on_published: Box<OnPublished>,
    max_attempts: u32,
    /// Set by [`Jobs::stop`]: workers claim nothing more.
    stopping: AtomicBool,
}

/// What runs after each volume is published (an error fails the job).
type OnPublished = dyn Fn(&str) -> Result<(), String> + Send + Sync;

impl Jobs {
    /// Opens the SQLite queue under `data_dir`, requeues jobs a dead process left running,
    /// removes staging directories such a process left behind, and starts the workers.
    /// `on_published(scene_id)` runs after each volume is published here (a catalog
    /// refresh, an upload to the volume store); an error from it fails the job.
    pub fn start(
        data_dir: &Path,
        config: JobsConfig,
        on_published: impl Fn(&str) -> Result<(), String> + Send + Sync + 'static,
    ) -> Result<Arc<Jobs>, JobError> {
        let queue = SqliteQueue::open(&data_dir.join(DB_FILE))?;
        Jobs::start_with(Box::new(queue), data_dir, config, on_published)
    }

    /// [`Jobs::start`] on any queue (`data_dir` still holds the volumes and caches). On a
    /// queue with leases, a thread renews those of the jobs this process runs.
    pub fn start_with(
        store: Box<dyn JobQueue>,
        data_dir: &Path,
        config: JobsConfig,
        on_published: impl Fn(&str) -> Result<(), String> + Send + Sync + 'static,
    ) -> Result<Arc<Jobs>, JobError> {
        let requeued = store.recover(config.max_attempts.max(1))?;
        if !requeued.is_empty() {
            tracing::warn!(jobs = ?requeued, "re-running jobs interrupted by a restart");
        }
        let scenes_root = data_dir.join("scenes");
        std::fs::create_dir_all(&scenes_root).map_err(|e| {
            JobError::Store(format!("cannot create {}: {e}", scenes_root.display()))
        })?;
        volume::remove_dead_staging(&scenes_root, volume::STAGING_PREFIX);
        // Made now, so that a job's access rules can name it (a root must exist).
        let feature_cache = data_dir.join("feature-cache");
        std::fs::create_dir_all(&feature_cache).map_err(|e| {
            JobError::Store(format!("cannot create {}: {e}", feature_cache.display()))
        })?;
        let allowed_roots = config
            .allowed_roots
            .iter()
            .filter_map(|r| match r.canonicalize() {
                Ok(c) => Some(c),
                Err(e) => {
                    tracing::warn!(root = %r.display(), error = %e, "allowed root is not usable; ignoring it");
                    None
                }
            })
            .collect();
        let jobs = Arc::new(Jobs {
            store,
            scenes_root,
            allowed_roots,
            image_tower: config.image_tower,
            depth_tower: config.depth_tower,
            device: config.device,
            feature_cache,
            max_image_pixels: config.max_image_pixels,
            events: broadcast::channel(1024).0,
            cancels: DashMap::new(),
            wake: (Mutex::new(()), Condvar::new()),
            on_published: Box::new(on_published),
            max_attempts: config.max_attempts.max(1),
            stopping: AtomicBool::new(false),
        });
        let spawn = |name: String, body: Box<dyn FnOnce() + Send>| {
            std::thread::Builder::new()
                .name(name)
                .spawn(body)
                .map(drop)
                .map_err(|e| JobError::Store(format!("cannot start a worker: {e}")))
        };
        for worker in 0..config.concurrency {
            let jobs = jobs.clone();
            spawn(
                format!("lesv-job-worker-{worker}"),
                Box::new(move || jobs.work()),
            )?;
        }
        if let Some(every) = jobs
            .store
            .lease_renewal()
            .filter(|_| config.concurrency > 0)
        {
            let jobs = jobs.clone();
            spawn(
                "lesv-job-leases".into(),
                Box::new(move || jobs.renew_leases(every)),
            )?;
        }
        Ok(jobs)
    }

    /// Whether other processes share the queue (and run some of its jobs).
    pub fn is_shared(&self) -> bool {
        self.store.is_shared()
    }

    /// Stops taking jobs and gives the running ones back to the queue, for another worker
    /// to take now (a worker stopping on SIGTERM). Their builds are told to stop; what
    /// they still write is not recorded.
    pub fn stop(&self) {
        self.stopping.store(true, Ordering::Relaxed);
        let running: Vec<String> = self.cancels.iter().map(|e| e.key().clone()).collect();
        if running.is_empty() {
            return;
        }
        match self.store.release(&running) {
            Ok(()) => tracing::info!(jobs = ?running, "gave running jobs back to the queue"),
            Err(e) => {
                tracing::warn!(error = %e, "cannot give running jobs back; they run again once their leases run out")
            }
        }
        for entry in self.cancels.iter() {
            entry.value().store(true, Ordering::Relaxed);
        }
    }

    pub fn allowed_roots(&self) -> &[PathBuf] {
        &self.allowed_roots
    }

    /// Checks and queues a job. Refused (nothing queued) when the scene id is not valid,
    /// the source is missing, outside the allowed roots or not a readable scene, or the
    /// volume exists and `replace` is off.
    pub fn submit(&self, mut spec: JobSpec) -> Result<JobRecord, JobError> {
        let invalid = JobError::InvalidArgument;
        volume::validate_scene_id(&spec.scene_id).map_err(|e| invalid(e.to_string()))?;
        // One answer for "missing" and "outside": a caller learns nothing of paths it may
        // not read.
        let source = spec.source.canonicalize().ok().filter(|source| {
            self.allowed_roots
                .iter()
                .any(|root| source.starts_with(root))
        });
        let Some(source) = source else {
            return Err(invalid(format!(
                "source {} does not exist or is outside the directories this server may read ({}); start it with --allow-root DIR",
                spec.source.display(),
                if self.allowed_roots.is_empty() {
                    "none".to_string()
                } else {
                    self.allowed_roots
                        .iter()
                        .map(|r| r.display().to_string())
                        .collect::<Vec<_>>()
                        .join(", ")
                }
            )));
        };
        let scene = scene_io::read_scene_with(&source, &self.access_for(&source))
            .and_then(|scene| scene.check_files().map(|()| scene))
            .map_err(|e| invalid(format!("not a usable scene: {e}")))?;
        if features::needs_extraction(&scene) {
            let Some(tower) = &self.image_tower else {
                return Err(invalid(pipeline::missing_tower_message(
                    &scene,
                    "start the server with --image-model DIR",
                )));
            };
            let k = &scene.frames[0].intrinsics;
            tower
                .plan(
                    k.width as usize,
                    k.height as usize,
                    &spec.options.features.clone().unwrap_or_default(),
                )
                .map_err(|e| invalid(format!("feature extraction: {e}")))?;
        }
        if let Some(r) = &spec.options.reconstruction {
            r.validate().map_err(invalid)?;
        }
        if let Some(dir) = &spec.options.svraster {
            let field = dir
                .canonicalize()
                .ok()
                .filter(|d| self.allowed_roots.iter().any(|root| d.starts_with(root)));
            let Some(field) = field else {
                return Err(invalid(format!(
                    "svraster {} does not exist or is outside the directories this server may read",
                    dir.display()
                )));
            };
            lesv_radiance::store::load(&field).map_err(|e| invalid(format!("svraster: {e}")))?;
            spec.options.svraster = Some(field);
        }
        if !spec.options.replace && self.scenes_root.join(&spec.scene_id).exists() {
            return Err(invalid(format!(
                "scene {:?} already exists; set replace to overwrite it",
                spec.scene_id
            )));
        }
        if let Some(v) = spec
            .options
            .voxel_size
            .filter(|v| !(v.is_finite() && *v > 0.0))
        {
            return Err(invalid(format!(
                "voxel_size {v} must be a positive number of metres"
            )));
        }
        if let Some(b) = spec.options.beta.filter(|b| !(b.is_finite() && *b > 0.0)) {
            return Err(invalid(format!(
                "beta {b} must be a positive number of metres"
            )));
        }
        if spec.options.batch_voxels == Some(0) {
            return Err(invalid("batch_voxels must be at least 1".into()));
        }
        spec.options
            .fusion_options()
            .geometry
            .validate()
            .map_err(invalid)?;
        if let Some(l) = spec.options.octree_levels.filter(|l| !(1..=8).contains(l)) {
            return Err(invalid(format!(
                "octree_levels {l} must be between 1 and 8"
            )));
        }
        spec.source = source;
        let id = new_job_id();
        let job = self.store.insert(&id, &spec)?;
        tracing::info!(job = %id, scene = %spec.scene_id, source = %spec.source.display(), "job queued");
        let _ = self.events.send(job.clone());
        self.wake.1.notify_one();
        Ok(job)
    }

    pub fn get(&self, id: &str) -> Result<JobRecord, JobError> {
        self.store
            .get(id)?
            .ok_or_else(|| JobError::NotFound(id.into()))
    }

    /// Jobs per state, for metrics (empty when the database cannot be read).
    pub fn state_counts(&self) -> Vec<(String, u64)> {
        self.store.state_counts().unwrap_or_default()
    }

    pub fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, JobError> {
        self.store.list(state, limit.clamp(1, MAX_LIST))
    }

    /// Cancels a queued job at once and a running one at its next frame or batch.
    pub fn cancel(&self, id: &str) -> Result<JobRecord, JobError> {
        let job = self
            .store
            .request_cancel(id)?
            .ok_or_else(|| JobError::NotFound(id.into()))?;
        if let Some(flag) = self.cancels.get(id) {
            flag.store(true, Ordering::Relaxed);
        }
        if job.state == JobState::Cancelled {
            let _ = self.events.send(job.clone());
        }
        Ok(job)
    }

    /// The job now and a receiver of every later snapshot (of all jobs: filter by id).
    pub fn subscribe(
        &self,
        id: &str,
    ) -> Result<(JobRecord, broadcast::Receiver<JobRecord>), JobError> {
        let receiver = self.events.subscribe();
        Ok((self.get(id)?, receiver))
    }

    /// What a job reading `source` may touch: the allowed root it lies under (and the
    /// server's own feature cache), symlinks followed, and images up to the pixel cap.
    /// A source under no root (the roots changed since it was queued) reads nothing.
    fn access_for(&self, source: &Path) -> scene_io::Access {
        let mut roots: Vec<PathBuf> = self
            .allowed_roots
            .iter()
            .filter(|root| source.starts_with(root))
            .cloned()
            .collect();
        if !roots.is_empty() {
            roots.push(self.feature_cache.clone());
        }
        scene_io::Access::confined(&roots, self.max_image_pixels)
    }
}

/// `job-<unix ms>-<random>`: sortable by submission and unique without coordination.
fn new_job_id() -> String {
    use rand::Rng;
    let millis = (now() * 1000.0) as u64;
    format!(
        "job-{millis:x}-{:06x}",
        rand::rng().random_range(0..0x100_0000u32)
    )
}

#[cfg(test)]
mod tests;
