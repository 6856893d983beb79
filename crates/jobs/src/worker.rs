//! The worker side of [`Jobs`]: claiming jobs, renewing their leases, running the build,
//! and recording how each ended. The overall fraction a watcher sees comes from here too.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use lesv_fusion::{self as fusion, FusionError, Stage};
use lesv_models::features;
use lesv_scene as scene_io;
use lesv_volume::{self as volume, Manifest};

use super::pipeline::{BuildContext, build};
use super::queue::Lease;
use super::{JobProgress, JobRecord, JobState, Jobs, TrainingProgress};

/// Share of the fusion each fusion stage covers, for one overall fraction. Extraction
/// comes before fusion and has its own share of the job (see `Jobs::fuse`).
fn stage_span(stage: Stage) -> (f64, f64) {
    match stage {
        Stage::ExtractingFeatures | Stage::Reconstructing => (0.0, 0.0),
        Stage::ReadingFrames => (0.0, 0.04),
        Stage::PlanningOctree => (0.04, 0.08),
        Stage::AllocatingVoxels => (0.08, 0.15),
        Stage::TsdfWeights => (0.15, 0.25),
        Stage::TsdfMarking => (0.25, 0.32),
        Stage::TsdfIntegrating => (0.32, 0.45),
        Stage::Meshing => (0.45, 0.55),
        // A tile renders its mesh into every frame that sees it, then fuses them.
        Stage::RenderingMeshDepth => (0.55, 0.70),
        Stage::Fusing => (0.70, 0.97),
        Stage::Publishing => (0.97, 1.0),
    }
}

/// How a job's fraction divides between the stages before fusion and fusion itself.
#[derive(Clone, Copy)]
struct PreFusionShares {
    extraction: f64,
    reconstruction: f64,
}

impl PreFusionShares {
    /// Reconstruction (training) dwarfs fusion; extraction is about as long as fusion.
    fn of(extracting: bool, reconstructing: bool) -> PreFusionShares {
        match (extracting, reconstructing) {
            (false, false) => PreFusionShares {
                extraction: 0.0,
                reconstruction: 0.0,
            },
            (true, false) => PreFusionShares {
                extraction: 0.5,
                reconstruction: 0.0,
            },
            (false, true) => PreFusionShares {
                extraction: 0.0,
                reconstruction: 0.8,
            },
            (true, true) => PreFusionShares {
                extraction: 0.15,
                reconstruction: 0.7,
            },
        }
    }

    fn fraction(&self, p: &fusion::Progress) -> f64 {
        let within = p.done as f64 / p.total.max(1) as f64;
        let before = self.extraction + self.reconstruction;
        match p.stage {
            Stage::ExtractingFeatures => self.extraction * within,
            Stage::Reconstructing => self.extraction + self.reconstruction * within,
            _ => before + (1.0 - before) * fusion_fraction(p),
        }
    }
}

/// The stages run once per spatial tile: together they cover `TILE_SPAN`.
const TILE_SPAN: (f64, f64) = (0.25, 0.97);

/// The overall fraction (0..1) of a fusion progress report.
fn fusion_fraction(p: &fusion::Progress) -> f64 {
    let (start, end) = stage_span(p.stage);
    let within = start + (end - start) * (p.done as f64 / p.total.max(1) as f64);
    let (first, last) = TILE_SPAN;
    if p.tiles <= 1 || !(first..last).contains(&start) {
        return within;
    }
    let in_tile = (within - first) / (last - first);
    first + (last - first) * (p.tile as f64 + in_tile) / p.tiles as f64
}

#[cfg(test)]
#[test]
fn the_stage_spans_cover_the_job_in_order() {
    let stages = [
        Stage::ReadingFrames,
        Stage::PlanningOctree,
        Stage::AllocatingVoxels,
        Stage::TsdfWeights,
        Stage::TsdfMarking,
        Stage::TsdfIntegrating,
        Stage::Meshing,
        Stage::RenderingMeshDepth,
        Stage::Fusing,
        Stage::Publishing,
    ];
    let mut end = 0.0;
    for stage in stages {
        let (a, b) = stage_span(stage);
        assert_eq!(
            a, end,
            "{stage} does not start where the previous stage ended"
        );
        assert!(b > a);
        end = b;
    }
    assert_eq!(end, 1.0);
    // Across tiles the fraction only grows: tile 0's fusing ends below tile 1's marking.
    let at = |stage: Stage, done: u64, tile: u64| {
        fusion_fraction(&fusion::Progress {
            stage,
            done,
            total: 10,
            voxels: 0,
            tile,
            tiles: 3,
            training: None,
        })
    };
    // Within a tile, rendering its mesh into every frame comes before fusing any.
    let order = [
        at(Stage::TsdfMarking, 0, 0),
        at(Stage::RenderingMeshDepth, 9, 0),
        at(Stage::Fusing, 0, 0),
        at(Stage::Fusing, 9, 0),
        at(Stage::TsdfMarking, 0, 1),
        at(Stage::Meshing, 0, 1),
        at(Stage::Fusing, 10, 2),
        at(Stage::Publishing, 5, 0),
    ];
    assert!(order.windows(2).all(|w| w[0] < w[1]), "{order:?}");
    assert!((order[6] - TILE_SPAN.1).abs() < 1e-9);
}

impl Jobs {
    pub(crate) fn work(self: Arc<Self>) {
        while !self.stopping.load(Ordering::Relaxed) {
            match self.store.claim_next(self.max_attempts) {
                Ok(Some(job)) => self.run(job),
                Ok(None) => {
                    let guard = self.wake.0.lock().unwrap_or_else(|p| p.into_inner());
                    let _ = self.wake.1.wait_timeout(guard, Duration::from_secs(1));
                }
                Err(e) => {
                    tracing::error!(error = %e, "cannot read the job queue");
                    std::thread::sleep(Duration::from_secs(1));
                }
            }
        }
    }

    /// Every `every`, renews the leases of the jobs this process runs. A job whose lease
    /// was lost (another worker took it) or that was cancelled elsewhere is told to stop.
    pub(crate) fn renew_leases(self: Arc<Self>, every: Duration) {
        while !self.stopping.load(Ordering::Relaxed) {
            std::thread::sleep(every);
            let running: Vec<String> = self.cancels.iter().map(|e| e.key().clone()).collect();
            if running.is_empty() {
                continue;
            }
            match self.store.renew(&running) {
                Ok(leases) => {
                    for (id, lease) in leases {
                        let stop = match lease {
                            Lease::Held { cancel } => cancel,
                            Lease::Lost => {
                                tracing::warn!(job = %id, "lost the job's lease (another worker may run it now); stopping it here");
                                true
                            }
                        };
                        if let Some(flag) = self.cancels.get(&id).filter(|_| stop) {
                            flag.store(true, Ordering::Relaxed);
                        }
                    }
                }
                Err(e) => {
                    tracing::warn!(error = %e, "cannot renew the running jobs' leases; retrying")
                }
            }
        }
    }

    fn publish_event(&self, id: &str) {
        if let Ok(Some(job)) = self.store.get(id) {
            let _ = self.events.send(job);
        }
    }

    pub(crate) fn run(&self, job: JobRecord) {
        let id = job.id.clone();
        // Every log line of the job (its stages included) carries the job and scene.
        let span = tracing::info_span!("job", job = %id, scene = %job.spec.scene_id);
        let _entered = span.enter();
        tracing::info!(job = %id, scene = %job.spec.scene_id, attempt = job.attempts, "job started");
        let cancel = Arc::new(AtomicBool::new(job.cancel_requested));
        self.cancels.insert(id.clone(), cancel.clone());
        self.publish_event(&id);
        let outcome = match self.already_published(&job) {
            Some(report) => Ok(report),
            None => {
                std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| self.fuse(&job, cancel)))
                    .unwrap_or_else(|panic| {
                        let what = panic
                            .downcast_ref::<String>()
                            .cloned()
                            .or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()))
                            .unwrap_or_default();
                        Err(FusionError::Invalid(format!(
                            "internal error (a bug; please report it): {what}"
                        )))
                    })
            }
        };
        self.cancels.remove(&id);
        let finished = match outcome {
            Ok(report) => match (self.on_published)(&job.spec.scene_id) {
                Ok(()) => self
                    .store
                    .finish(&id, JobState::Succeeded, "", Some(&report)),
                Err(e) => self.store.finish(
                    &id,
                    JobState::Failed,
                    &format!("the volume was built but could not be published: {e}"),
                    None,
                ),
            },
            Err(FusionError::Cancelled) => {
                self.store
                    .finish(&id, JobState::Cancelled, "cancelled while running", None)
            }
            Err(e) => self
                .store
                .finish(&id, JobState::Failed, &e.to_string(), None),
        };
        match finished {
            Ok(true) => {}
            Ok(false) => {
                tracing::warn!(job = %id, "this worker no longer holds the job (its lease ran out and another worker took it, or it was given back); its outcome here is not recorded")
            }
            Err(e) => tracing::error!(job = %id, error = %e, "cannot record the job's end"),
        }
        if let Ok(Some(done)) = self.store.get(&id) {
            tracing::info!(job = %id, state = done.state.name(), message = %done.message, "job finished");
            let _ = self.events.send(done);
        }
    }

    /// A job re-run after a crash whose volume had been published before the crash: the
    /// manifest names the job. Checked (every column's checksum) before it counts.
    fn already_published(&self, job: &JobRecord) -> Option<serde_json::Value> {
        if job.attempts <= 1 {
            return None;
        }
        let dir = self.scenes_root.join(&job.spec.scene_id);
        let manifest = Manifest::read(&dir).ok()?;
        if manifest.provenance["job"]["job_id"] != job.id.as_str() {
            return None;
        }
        let volume = volume::Volume::open(&dir).ok()?;
        tracing::info!(job = %job.id, "volume was published before the restart; verified it");
        Some(serde_json::json!({
            "scene_id": job.spec.scene_id, "voxel_count": volume.voxel_count(), "shard_count": volume.shards().len(),
            "feature_dim": volume.feature_dim(), "volume_dir": dir.display().to_string(),
            "frames": manifest.provenance["frames"], "voxel_size": manifest.provenance["voxel_size"],
            "beta": manifest.provenance["beta"], "seconds": 0.0,
        }))
    }

    fn fuse(
        &self,
        job: &JobRecord,
        cancel: Arc<AtomicBool>,
    ) -> Result<serde_json::Value, FusionError> {
        let scene =
            scene_io::read_scene_with(&job.spec.source, &self.access_for(&job.spec.source))?;
        let mut options = job.spec.options.clone();
        // A re-run replaces what an interrupted attempt may have left.
        options.replace |= job.attempts > 1;
        // Progress goes to watchers at most every 100 ms and to the database every 500 ms.
        let last = Mutex::new((
            Instant::now() - Duration::from_secs(1),
            Instant::now() - Duration::from_secs(1),
            None::<Stage>,
        ));
        // Extraction and reconstruction come first, each with its share of the job.
        let shares = PreFusionShares::of(
            features::needs_extraction(&scene),
            lesv_radiance::needs_reconstruction(&scene) || options.svraster.is_some(),
        );
        let progress = |p: fusion::Progress| {
            let fraction = shares.fraction(&p);
            let stage = p.describe();
            let training = p.training.map(|t| TrainingProgress {
                iteration: p.done,
                iterations: p.total,
                loss: t.loss,
                psnr: t.psnr,
            });
            let mut last = last.lock().unwrap_or_else(|e| e.into_inner());
            let stage_changed = last.2 != Some(p.stage);
            if stage_changed || last.0.elapsed() >= Duration::from_millis(100) {
                last.0 = Instant::now();
                let mut snapshot = job.clone();
                snapshot.state = JobState::Running;
                (snapshot.stage, snapshot.fraction, snapshot.voxels) =
                    (stage.clone(), fraction, p.voxels);
                snapshot.training = training.or(snapshot.training);
                if stage_changed || last.1.elapsed() >= Duration::from_millis(500) {
                    last.1 = Instant::now();
                    last.2 = Some(p.stage);
                    let progress = JobProgress {
                        stage: stage.clone(),
                        fraction,
                        voxels: p.voxels,
                        training,
                    };
                    let _ = self.store.progress(&job.id, &progress);
                }
                let _ = self.events.send(snapshot);
            }
        };
        let context = BuildContext {
            scenes_root: &self.scenes_root,
            scene_id: &job.spec.scene_id,
            device: self.device,
            image_tower: self.image_tower.as_deref(),
            depth_tower: self.depth_tower.as_deref(),
            feature_cache: Some(&self.feature_cache),
            cancel: Some(cancel),
            provenance: serde_json::json!({ "job_id": job.id, "attempt": job.attempts }),
            mesh_out: None,
            // Under the feature cache, which the job's access rules allow reading.
            work_dir: Some(
                self.feature_cache
                    .join("reconstruction")
                    .join(&job.spec.scene_id),
            ),
        };
        let report = build(scene, &options, context, &progress)?;
        let mut value = serde_json::to_value(&report).expect("serialisable");
        value["volume_dir"] = self
            .scenes_root
            .join(&job.spec.scene_id)
            .display()
            .to_string()
            .into();
        Ok(value)
    }
}
