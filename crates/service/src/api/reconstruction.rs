//! `lesv.v1.Reconstruction`: fusion jobs.

use std::pin::Pin;
use std::sync::Arc;

use futures::Stream;
use lesv_proto::v1::{self as pb, reconstruction_server::Reconstruction};
use tokio::sync::broadcast::error::RecvError;
use tonic::{Request, Response, Status};

use lesv_jobs::{JobError, JobOptions, JobRecord, JobSpec, JobState, Jobs};
use lesv_models::features::ExtractOptions;
use lesv_volume::FeatureEncoding;

pub struct ReconstructionService {
    jobs: Arc<Jobs>,
}

impl ReconstructionService {
    pub fn new(jobs: Arc<Jobs>) -> Self {
        ReconstructionService { jobs }
    }
}

fn status(e: JobError) -> Status {
    match e {
        JobError::InvalidArgument(m) => Status::invalid_argument(m),
        JobError::NotFound(_) => Status::not_found(format!("{e}; ListJobs shows the known jobs")),
        JobError::Store(m) => Status::internal(m),
    }
}

fn pb_state(state: JobState) -> pb::JobState {
    match state {
        JobState::Queued => pb::JobState::Queued,
        JobState::Running => pb::JobState::Running,
        JobState::Succeeded => pb::JobState::Succeeded,
        JobState::Failed => pb::JobState::Failed,
        JobState::Cancelled => pb::JobState::Cancelled,
    }
}

fn pb_job(job: &JobRecord) -> pb::Job {
    let o = &job.spec.options;
    let r = job.result.as_ref();
    let num = |key: &str| r.and_then(|r| r[key].as_f64()).unwrap_or(0.0);
    pb::Job {
        id: job.id.clone(),
        scene_id: job.spec.scene_id.clone(),
        source: job.spec.source.display().to_string(),
        state: pb_state(job.state) as i32,
        stage: job.stage.clone(),
        fraction: job.fraction as f32,
        voxels: job.voxels,
        eta_seconds: job.eta_seconds().unwrap_or(0.0) as f32,
        message: job.message.clone(),
        result: r.map(|r| pb::FusionResult {
            voxel_count: num("voxel_count") as u64,
            shard_count: num("shard_count") as u32,
            frames: num("frames") as u32,
            feature_dim: num("feature_dim") as u32,
            voxel_size: num("voxel_size") as f32,
            beta: num("beta") as f32,
            seconds: num("seconds"),
            volume_dir: r["volume_dir"].as_str().unwrap_or_default().into(),
        }),
        created_at: job.created_at,
        started_at: job.started_at.unwrap_or(0.0),
        finished_at: job.finished_at.unwrap_or(0.0),
        attempts: job.attempts,
        training: job.training.map(|t| pb::Training {
            iteration: t.iteration,
            iterations: t.iterations,
            loss: t.loss,
            psnr: t.psnr,
        }),
        options: Some(pb::FusionOptions {
            voxel_size: o.voxel_size.map(|v| v as f32),
            beta: o.beta.map(|v| v as f32),
            embedding_space: o.embedding_space.clone().unwrap_or_default(),
            replace: o.replace,
            batch_voxels: o.batch_voxels.map(|v| v as u32),
            no_confidence: o.no_confidence,
            sigma: o.sigma.map(|v| v as f32),
            tsdf_levels: o.tsdf_levels,
            tau_q: o.tau_q.map(|v| v as f32),
            temperature: o.temperature.map(|v| v as f32),
            octree_levels: o.octree_levels,
            features: o.features.as_ref().map(pb_features),
            feature_encoding: match o.feature_encoding {
                FeatureEncoding::F16 => String::new(),
                other => other.name().into(),
            },
            reconstruction: o.reconstruction.as_ref().map(pb_reconstruction),
            svraster: o
                .svraster
                .as_ref()
                .map(|p| p.display().to_string())
                .unwrap_or_default(),
        }),
    }
}

/// Reconstruction options in their request form.
pub fn pb_reconstruction(o: &lesv_radiance::ReconstructOptions) -> pb::ReconstructionOptions {
    pb::ReconstructionOptions {
        iterations: Some(o.train.iterations as u32),
        sh_degree: Some(o.sh_degree as u32),
        ssim_weight: Some(o.train.ssim_weight),
        inside_weight: Some(o.train.inside_weight),
        photometric: match o.train.photometric {
            lesv_radiance::Photometric::Mse => "mse".into(),
            lesv_radiance::Photometric::L1 => "l1".into(),
        },
        init_level: Some(o.init_level),
        patches: Some(o.train.patches as u32),
        checkpoint_every: Some(o.checkpoint_every as u32),
        max_voxels: Some(o.train.max_voxels as u32),
        adapt_every: Some(o.train.adapt_every as u32),
        distortion_weight: Some(o.train.distortion_weight),
        ascending_weight: Some(o.train.ascending_weight),
        near: Some(o.train.near),
        density_init: Some(o.density_init),
        depth_prior_weight: Some(o.train.depth_prior_weight),
        depth_prior_from: Some(o.train.depth_prior_from),
        depth_prior_patchwise: o.train.depth_prior_patchwise,
        hold_out_every: Some(o.hold_out_every as u32),
        normal_prior_weight: Some(o.train.normal_prior_weight),
        no_depth_from_prior: !o.depth_from_prior,
    }
}

/// Extraction options in their request form (defaults left unset).
pub fn pb_features(o: &ExtractOptions) -> pb::FeatureExtraction {
    let d = ExtractOptions::default();
    pb::FeatureExtraction {
        resolution: Some(o.resolution as u32).filter(|&r| r as usize != d.resolution),
        crop_height: o.crop.map(|c| c[0] as u32),
        crop_width: o.crop.map(|c| c[1] as u32),
        stride_height: o.stride.map(|s| s[0] as u32),
        stride_width: o.stride.map(|s| s[1] as u32),
        sigma: o.sigma.map(|s| s as f32),
        uniform: o.uniform,
        no_scga: !o.scga,
        scga_scale: Some(o.scga_scale).filter(|&s| s != d.scga_scale),
    }
}

/// Request options to extraction options; a crop or stride needs both sides.
fn extract_options(pb: pb::FeatureExtraction) -> Result<ExtractOptions, Status> {
    let d = ExtractOptions::default();
    let pair = |name: &str, h: Option<u32>, w: Option<u32>| match (h, w) {
        (None, None) => Ok(None),
        (Some(h), Some(w)) => Ok(Some([h as usize, w as usize])),
        _ => Err(Status::invalid_argument(format!(
            "features.{name}_height and features.{name}_width go together"
        ))),
    };
    Ok(ExtractOptions {
        resolution: pb.resolution.map_or(d.resolution, |r| r as usize),
        crop: pair("crop", pb.crop_height, pb.crop_width)?,
        stride: pair("stride", pb.stride_height, pb.stride_width)?,
        sigma: pb.sigma.map(f64::from),
        uniform: pb.uniform,
        scga: !pb.no_scga,
        scga_scale: pb.scga_scale.unwrap_or(d.scga_scale),
    })
}

/// The wire's reconstruction options; unset fields take the defaults. Ranges are the
/// jobs layer's to check.
fn reconstruct_options(
    pb: pb::ReconstructionOptions,
) -> Result<lesv_radiance::ReconstructOptions, Status> {
    let d = lesv_radiance::ReconstructOptions::default();
    let photometric = match pb.photometric.as_str() {
        "" | "mse" => lesv_radiance::Photometric::Mse,
        "l1" => lesv_radiance::Photometric::L1,
        other => {
            return Err(Status::invalid_argument(format!(
                "photometric {other:?} must be \"mse\" or \"l1\""
            )));
        }
    };
    Ok(lesv_radiance::ReconstructOptions {
        train: lesv_radiance::TrainOptions {
            iterations: pb.iterations.map_or(d.train.iterations, |v| v as usize),
            ssim_weight: pb.ssim_weight.unwrap_or(d.train.ssim_weight),
            inside_weight: pb.inside_weight.unwrap_or(d.train.inside_weight),
            photometric,
            patches: pb.patches.map_or(d.train.patches, |v| v as usize),
            max_voxels: pb.max_voxels.map_or(d.train.max_voxels, |v| v as usize),
            adapt_every: pb.adapt_every.map_or(d.train.adapt_every, |v| v as usize),
            distortion_weight: pb.distortion_weight.unwrap_or(d.train.distortion_weight),
            ascending_weight: pb.ascending_weight.unwrap_or(d.train.ascending_weight),
            near: pb.near.unwrap_or(d.train.near),
            depth_prior_weight: pb.depth_prior_weight.unwrap_or(d.train.depth_prior_weight),
            depth_prior_from: pb.depth_prior_from.unwrap_or(d.train.depth_prior_from),
            depth_prior_patchwise: pb.depth_prior_patchwise,
            normal_prior_weight: pb
                .normal_prior_weight
                .unwrap_or(d.train.normal_prior_weight),
            ..d.train
        },
        density_init: pb.density_init.unwrap_or(d.density_init),
        hold_out_every: pb.hold_out_every.map_or(d.hold_out_every, |v| v as usize),
        depth_from_prior: !pb.no_depth_from_prior,
        sh_degree: pb.sh_degree.map_or(d.sh_degree, |v| v as usize),
        init_level: pb.init_level.unwrap_or(d.init_level),
        checkpoint_every: pb
            .checkpoint_every
            .map_or(d.checkpoint_every, |v| v as usize),
        ..d
    })
}

fn job_id(id: &str) -> Result<&str, Status> {
    if id.is_empty() {
        return Err(Status::invalid_argument(
            "id is empty: name the job (ListJobs shows them)",
        ));
    }
    Ok(id)
}

/// How often a watcher reads a job from a shared queue (workers record progress every
/// 500 ms).
const SHARED_POLL: std::time::Duration = std::time::Duration::from_millis(500);

/// The jobs layer reads its database synchronously; keep that off the async threads.
async fn blocking<T: Send + 'static>(
    work: impl FnOnce() -> Result<T, JobError> + Send + 'static,
) -> Result<T, Status> {
    tokio::task::spawn_blocking(work)
        .await
        .map_err(|e| Status::internal(format!("job task failed: {e}")))?
        .map_err(status)
}

type WatchStream = Pin<Box<dyn Stream<Item = Result<pb::JobEvent, Status>> + Send>>;

#[tonic::async_trait]
impl Reconstruction for ReconstructionService {
    async fn submit_fusion(
        &self,
        request: Request<pb::SubmitFusionRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let r = request.into_inner();
        if r.source.is_empty() {
            return Err(Status::invalid_argument(
                "source is empty: give the scene directory to fuse",
            ));
        }
        let o = r.options.unwrap_or_default();
        let spec = JobSpec {
            scene_id: r.scene_id,
            source: r.source.into(),
            options: JobOptions {
                voxel_size: o.voxel_size.map(f64::from),
                beta: o.beta.map(f64::from),
                embedding_space: Some(o.embedding_space).filter(|s| !s.is_empty()),
                replace: o.replace,
                batch_voxels: o.batch_voxels.map(|v| v as usize),
                no_confidence: o.no_confidence,
                sigma: o.sigma.map(f64::from),
                tsdf_levels: o.tsdf_levels,
                tau_q: o.tau_q.map(f64::from),
                temperature: o.temperature.map(f64::from),
                octree_levels: o.octree_levels,
                features: o.features.map(extract_options).transpose()?,
                feature_encoding: if o.feature_encoding.is_empty() {
                    FeatureEncoding::F16
                } else {
                    o.feature_encoding
                        .parse()
                        .map_err(Status::invalid_argument)?
                },
                // CLI-only knobs, not on the wire: the fusion defaults.
                footprint_scale: None,
                truncation_voxels: None,
                no_depth_weight: false,
                no_edge_taps: false,
                no_depth_fit: false,
                residual_sigma: false,
                no_incidence_weight: false,
                no_distance_weight: false,
                refine_share: None,
                reconstruction: o.reconstruction.map(reconstruct_options).transpose()?,
                svraster: Some(o.svraster).filter(|s| !s.is_empty()).map(Into::into),
            },
        };
        let jobs = self.jobs.clone();
        let job = blocking(move || jobs.submit(spec)).await?;
        Ok(Response::new(pb_job(&job)))
    }

    async fn get_job(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let id = job_id(&request.get_ref().id)?.to_string();
        let jobs = self.jobs.clone();
        Ok(Response::new(pb_job(
            &blocking(move || jobs.get(&id)).await?,
        )))
    }

    async fn list_jobs(
        &self,
        request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        let r = request.into_inner();
        let state = match pb::JobState::try_from(r.state) {
            Ok(pb::JobState::Unspecified) => None,
            Ok(s) => JobState::parse(&s.as_str_name().to_lowercase()),
            Err(_) => {
                return Err(Status::invalid_argument(format!(
                    "state {} is not a job state",
                    r.state
                )));
            }
        };
        if r.limit as usize > lesv_jobs::MAX_LIST {
            return Err(Status::invalid_argument(format!(
                "limit {} is over {}",
                r.limit,
                lesv_jobs::MAX_LIST
            )));
        }
        let limit = if r.limit == 0 { 100 } else { r.limit as usize };
        let jobs = self.jobs.clone();
        let list = blocking(move || jobs.list(state, limit)).await?;
        Ok(Response::new(pb::ListJobsResponse {
            jobs: list.iter().map(pb_job).collect(),
        }))
    }

    async fn cancel_job(
        &self,
        request: Request<pb::CancelJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let id = job_id(&request.get_ref().id)?.to_string();
        let jobs = self.jobs.clone();
        Ok(Response::new(pb_job(
            &blocking(move || jobs.cancel(&id)).await?,
        )))
    }

    type WatchJobStream = WatchStream;

    async fn watch_job(
        &self,
        request: Request<pb::WatchJobRequest>,
    ) -> Result<Response<Self::WatchJobStream>, Status> {
        let id = job_id(&request.get_ref().id)?.to_string();
        let jobs = self.jobs.clone();
        let (now, mut events) = {
            let id = id.clone();
            blocking(move || jobs.subscribe(&id)).await?
        };
        let jobs = self.jobs.clone();
        let stream = async_stream_of(move |tx| async move {
            let mut last = now;
            if tx
                .send(Ok(pb::JobEvent {
                    job: Some(pb_job(&last)),
                }))
                .await
                .is_err()
            {
                return;
            }
            // On a shared queue another process may run the job: its progress reaches this
            // one only through the queue, read every `SHARED_POLL`.
            let shared = jobs.is_shared();
            let mut polled = tokio::time::Instant::now();
            while !last.state.is_final() {
                let received = if shared {
                    let due = polled + SHARED_POLL;
                    tokio::time::timeout_at(due, events.recv()).await.ok()
                } else {
                    Some(events.recv().await)
                };
                let read_store = match &received {
                    Some(Ok(job)) => shared && polled.elapsed() >= SHARED_POLL && job.id != id,
                    // Fell behind (or it is time to poll): the store has the current state.
                    Some(Err(RecvError::Lagged(_))) | None => true,
                    Some(Err(RecvError::Closed)) => return,
                };
                let next = match received {
                    Some(Ok(job)) if job.id == id => job,
                    _ if read_store => {
                        polled = tokio::time::Instant::now();
                        let (jobs, id) = (jobs.clone(), id.clone());
                        match blocking(move || jobs.get(&id)).await {
                            Ok(job) => job,
                            Err(e) => {
                                let _ = tx.send(Err(e)).await;
                                return;
                            }
                        }
                    }
                    _ => continue,
                };
                if next == last {
                    continue;
                }
                last = next;
                if tx
                    .send(Ok(pb::JobEvent {
                        job: Some(pb_job(&last)),
                    }))
                    .await
                    .is_err()
                {
                    return; // the watcher went away; the job goes on
                }
            }
        });
        Ok(Response::new(stream))
    }
}

/// A stream fed by a task: `produce(tx)` sends items until it returns.
fn async_stream_of<F, Fut>(produce: F) -> WatchStream
where
    F: FnOnce(tokio::sync::mpsc::Sender<Result<pb::JobEvent, Status>>) -> Fut,
    Fut: std::future::Future<Output = ()> + Send + 'static,
{
    let (tx, rx) = tokio::sync::mpsc::channel(16);
    tokio::spawn(produce(tx));
    Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))
}
