//! `lesv worker`: a process that only runs jobs, claimed from a queue it shares with the
//! servers that take submissions (`serve --job-queue postgres://…`, often `--no-workers`).
//! Scratch files and feature caches live under its `--data`; the volumes it publishes go
//! to `--data`'s scenes directory, which the servers must also read (a shared directory).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::Args;
use lesv_service::api;
use lesv_service::config::Config;

use super::runtime;
use super::serve::{self, NodeArgs};

#[derive(Args, Debug, Default)]
pub struct WorkerArgs {
    /// Configuration file (TOML; the `[server]` data and device, `[models]` image and
    /// depth towers and `[jobs]` keys apply).
    #[arg(long, env = "LESV_CONFIG")]
    config: Option<PathBuf>,
    #[command(flatten)]
    node: NodeArgs,
}

impl WorkerArgs {
    /// The effective configuration: defaults < file < `LESV_<KEY>` < flags.
    pub fn resolve(&self) -> Result<Config> {
        Ok(Config::resolve(
            self.config.as_deref(),
            |var| std::env::var(var).ok(),
            &self.node.overrides(),
        )?)
    }
}

/// Runs jobs until SIGINT/SIGTERM, then gives the running ones back to the queue.
pub fn run(args: WorkerArgs) -> Result<()> {
    let config = args.resolve()?;
    let location = lesv_jobs::QueueLocation::parse(config.jobs.job_queue.as_deref())?;
    if !location.is_shared() {
        bail!(
            "lesv worker needs a shared job queue: pass --job-queue postgres://… (or set LESV_JOB_QUEUE); the SQLite queue belongs to the one server that opened it"
        );
    }
    let data = config.server.data.clone().context(
        "no data directory: pass --data DIR (or set LESV_DATA, or server.data in the file)",
    )?;
    let (image, depth) = serve::load_job_towers(&config, None)?;
    let workers = config.jobs.max_running_jobs;
    let store = serve::open_volume_store(&config)?;
    if store.is_none() {
        tracing::info!(
            "no --volume-store: published volumes stay in DATA_DIR/scenes, which servers must share to serve them"
        );
    }
    let on_published = serve::after_publish(store, &config, &data, |scene| {
        tracing::info!(scene, "published a volume")
    });
    let jobs = serve::start_jobs(&config, &data, workers, image, depth, on_published)
        .context("cannot start the worker")?;
    // One machine-readable line on stdout, for scripts that wait for the worker.
    println!("lesv: worker running up to {workers} job(s)");
    runtime()?.block_on(api::shutdown_signal());
    tracing::info!("stopping: giving running jobs back to the queue");
    jobs.stop();
    Ok(())
}
