//! `lesv jobs submit|get|list|watch|cancel`: the Reconstruction service from a shell.

use std::io::IsTerminal;
use std::path::PathBuf;

use anyhow::{Result, bail};
use clap::{Args, Subcommand, ValueEnum};
use indicatif::{ProgressBar, ProgressStyle};
use lesv_client::{Client, FusionOptions, Job, JobState};

use super::print_json;

#[derive(Args)]
pub struct JobsArgs {
    /// Server address, e.g. http://127.0.0.1:50051.
    #[arg(
        long,
        env = "LESV_SERVER",
        default_value = "http://127.0.0.1:50051",
        global = true
    )]
    server: String,
    #[arg(long, global = true)]
    json: bool,
    #[command(subcommand)]
    command: JobsCommand,
}

#[derive(Subcommand)]
// Parsed once per process: the Submit variant's size does not matter.
#[allow(clippy::large_enum_variant)]
enum JobsCommand {
    /// Queue a fusion job of a scene directory (a path on the server's machine).
    Submit {
        scene_dir: PathBuf,
        #[arg(long)]
        scene_id: String,
        #[arg(long)]
        voxel_size: Option<f32>,
        #[arg(long)]
        beta: Option<f32>,
        #[arg(long)]
        embedding_space: Option<String>,
        #[arg(long)]
        batch_voxels: Option<u32>,
        /// Replace an existing volume of this id.
        #[arg(long)]
        force: bool,
        /// Then watch it until it finishes.
        #[arg(long)]
        watch: bool,
        /// Ablation: no mesh-depth confidence.
        #[arg(long)]
        no_confidence: bool,
        #[arg(long)]
        sigma: Option<f32>,
        #[arg(long)]
        tsdf_levels: Option<u32>,
        #[arg(long)]
        tau_q: Option<f32>,
        #[arg(long)]
        temperature: Option<f32>,
        #[arg(long)]
        octree_levels: Option<u32>,
        /// How the volume stores features: f16 (default) or int8 (half the bytes).
        #[arg(long, default_value = "f16")]
        feature_encoding: lesv_volume::FeatureEncoding,
        /// For frames without features (the server's image tower computes them).
        #[command(flatten)]
        extract: super::features::ExtractArgs,
        #[command(flatten)]
        reconstruct: super::reconstruct::ReconstructArgs,
    },
    /// Show one job.
    Get { id: String },
    /// List jobs, newest first.
    List {
        #[arg(long, value_enum)]
        state: Option<StateArg>,
        #[arg(long, default_value_t = 100)]
        limit: u32,
    },
    /// Follow a job until it finishes: a progress bar on a terminal, one line per event otherwise.
    Watch { id: String },
    /// Cancel a queued or running job.
    Cancel { id: String },
}

#[derive(Clone, Copy, ValueEnum)]
enum StateArg {
    Queued,
    Running,
    Succeeded,
    Failed,
    Cancelled,
}

fn state_name(job: &Job) -> String {
    job.state().as_str_name().to_lowercase()
}

pub fn job_json(job: &Job) -> serde_json::Value {
    serde_json::json!({
        "id": job.id, "scene_id": job.scene_id, "source": job.source, "state": state_name(job),
        "stage": job.stage, "fraction": job.fraction, "voxels": job.voxels, "eta_seconds": job.eta_seconds,
        "message": job.message, "attempts": job.attempts, "created_at": job.created_at,
        "started_at": job.started_at, "finished_at": job.finished_at,
        "training": job.training.as_ref().map(|t| serde_json::json!({
            "iteration": t.iteration, "iterations": t.iterations, "loss": t.loss, "psnr": t.psnr,
        })),
        "result": job.result.as_ref().map(|r| serde_json::json!({
            "voxel_count": r.voxel_count, "shard_count": r.shard_count, "frames": r.frames,
            "feature_dim": r.feature_dim, "voxel_size": r.voxel_size, "beta": r.beta,
            "seconds": r.seconds, "volume_dir": r.volume_dir,
        })),
    })
}

fn job_line(job: &Job) -> String {
    let mut line = format!("{}  {:<9}  {}", job.id, state_name(job), job.scene_id);
    match job.state() {
        JobState::Running => {
            line += &format!(
                "  {} {:.0}%  {} voxels  eta {:.0} s",
                job.stage,
                job.fraction * 100.0,
                job.voxels,
                job.eta_seconds
            )
        }
        JobState::Succeeded => {
            if let Some(r) = &job.result {
                line += &format!(
                    "  {} voxels in {:.1} s -> {}",
                    r.voxel_count, r.seconds, r.volume_dir
                );
            }
        }
        JobState::Failed | JobState::Cancelled => line += &format!("  {}", job.message),
        _ => {}
    }
    line
}

fn print_job(job: &Job, json: bool) {
    if json {
        print_json(&job_json(job));
    } else {
        println!("{}", job_line(job));
    }
}

pub async fn run(args: JobsArgs) -> Result<()> {
    let mut client = super::connect(&args.server).await?;
    match args.command {
        JobsCommand::Submit {
            scene_dir,
            scene_id,
            voxel_size,
            beta,
            embedding_space,
            batch_voxels,
            force,
            watch: then_watch,
            no_confidence,
            sigma,
            tsdf_levels,
            tau_q,
            temperature,
            octree_levels,
            feature_encoding,
            extract,
            reconstruct,
        } => {
            // The server reads the path; send it absolute so the server's cwd does not matter.
            let source = std::path::absolute(&scene_dir).unwrap_or(scene_dir);
            let options = FusionOptions {
                voxel_size,
                beta,
                embedding_space: embedding_space.unwrap_or_default(),
                replace: force,
                batch_voxels,
                no_confidence,
                sigma,
                tsdf_levels,
                tau_q,
                temperature,
                octree_levels,
                features: extract.to_pb(),
                feature_encoding: match feature_encoding {
                    lesv_volume::FeatureEncoding::F16 => String::new(),
                    other => other.name().into(),
                },
                reconstruction: reconstruct.to_pb(),
                // The server reads it: absolute, like the source.
                svraster: reconstruct
                    .svraster
                    .as_ref()
                    .map(|p| {
                        std::path::absolute(p)
                            .unwrap_or(p.clone())
                            .display()
                            .to_string()
                    })
                    .unwrap_or_default(),
            };
            let job = client
                .submit_fusion(&source.display().to_string(), &scene_id, options)
                .await?;
            if then_watch {
                if !args.json {
                    println!("queued {}", job.id);
                }
                return watch(&mut client, &job.id, args.json).await;
            }
            print_job(&job, args.json);
        }
        JobsCommand::Get { id } => print_job(&client.get_job(&id).await?, args.json),
        JobsCommand::List { state, limit } => {
            let state = match state {
                None => JobState::Unspecified,
                Some(StateArg::Queued) => JobState::Queued,
                Some(StateArg::Running) => JobState::Running,
                Some(StateArg::Succeeded) => JobState::Succeeded,
                Some(StateArg::Failed) => JobState::Failed,
                Some(StateArg::Cancelled) => JobState::Cancelled,
            };
            let jobs = client.list_jobs(state, limit).await?;
            if args.json {
                print_json(&jobs.iter().map(job_json).collect::<Vec<_>>());
            } else if jobs.is_empty() {
                println!("no jobs");
            } else {
                jobs.iter().for_each(|j| println!("{}", job_line(j)));
            }
        }
        JobsCommand::Watch { id } => return watch(&mut client, &id, args.json).await,
        JobsCommand::Cancel { id } => print_job(&client.cancel_job(&id).await?, args.json),
    }
    Ok(())
}

/// Follows a job to its end; fails (exit code 1) unless it succeeded.
async fn watch(client: &mut Client, id: &str, json: bool) -> Result<()> {
    let mut events = client.watch_job(id).await?;
    let bar = (!json && std::io::stderr().is_terminal()).then(|| {
        let bar = ProgressBar::new(1000);
        bar.set_style(
            ProgressStyle::with_template("{msg:>20} [{bar:40}] {percent:>3}% eta {eta}")
                .unwrap()
                .progress_chars("=> "),
        );
        bar
    });
    let mut last: Option<Job> = None;
    while let Some(event) = events.message().await? {
        let Some(job) = event.job else { continue };
        match &bar {
            Some(bar) => {
                bar.set_message(if job.stage.is_empty() {
                    state_name(&job)
                } else {
                    job.stage.clone()
                });
                bar.set_position((job.fraction * 1000.0) as u64);
            }
            None if json => println!(
                "{}",
                serde_json::to_string(&job_json(&job)).expect("serialisable")
            ),
            None => println!("{}", job_line(&job)),
        }
        last = Some(job);
    }
    if let Some(bar) = bar {
        bar.finish_and_clear();
    }
    let Some(job) = last else {
        bail!("the server sent no events for job {id}");
    };
    if bar_was_used(json) {
        println!("{}", job_line(&job));
    }
    match job.state() {
        JobState::Succeeded => Ok(()),
        _ => bail!("job {id} ended {}: {}", state_name(&job), job.message),
    }
}

fn bar_was_used(json: bool) -> bool {
    !json && std::io::stderr().is_terminal()
}
