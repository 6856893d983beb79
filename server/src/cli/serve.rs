//! `lesv serve` and `lesv config check`: the configuration (file, environment, flags),
//! the towers, the job queue, TLS, tokens, metrics, and the gRPC server.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use lesv_models::depth::DepthTower;
use lesv_models::features::ImageTower;
use lesv_models::text::TextTower;
use lesv_service::api::{self, ServeOptions, TlsFiles};
use lesv_service::catalog::Catalog;
use lesv_service::config::{self, Config, LogFormat};
use lesv_service::metrics::Metrics;
use lesv_store::ObjectVolumes;

use super::{print_json, runtime};

/// Every `serve` flag overrides the configuration key of the same name (README,
/// "Configuration"); unset flags leave the file's, the environment's or the default value.
#[derive(Args, Debug, Default)]
pub struct ServeArgs {
    /// Configuration file (TOML; `deploy/lesv.toml` lists every key).
    #[arg(long, env = "LESV_CONFIG")]
    pub config: Option<PathBuf>,
    #[command(flatten)]
    pub node: NodeArgs,
    /// Listen address (default 127.0.0.1:50051).
    #[arg(long)]
    addr: Option<SocketAddr>,
    /// Seconds between scans for new or replaced volumes (0: only at start; default 2).
    #[arg(long)]
    rescan_secs: Option<u64>,
    /// Read shards into the page cache as scenes load (madvise WILLNEED; default true).
    #[arg(long)]
    prefetch: Option<bool>,
    /// Serve the browser viewer on this address (plain HTTP): /?scene=ID&text=sofa.
    #[arg(long)]
    http: Option<SocketAddr>,
    /// Text tower directory (text.onnx, tokenizer.json, text_tower.json).
    #[arg(long)]
    text_model: Option<PathBuf>,
    /// Text embeddings kept in the cache.
    #[arg(long)]
    text_cache: Option<usize>,
    /// Serve queries only: no Reconstruction service, no job database.
    #[arg(long)]
    no_jobs: bool,
    /// Take submissions but run no jobs here (a shared --job-queue only: `lesv worker`
    /// processes run them).
    #[arg(long)]
    no_workers: bool,
    /// Disk this server's copies of --volume-store scenes may take (default 50 GiB;
    /// 0 = no bound).
    #[arg(long)]
    store_cache_bytes: Option<u64>,
    /// Bearer tokens, one per line: every call but health checks must carry one.
    #[arg(long)]
    tokens_file: Option<PathBuf>,
    /// TLS certificate chain and key (PEM).
    #[arg(long)]
    tls_cert: Option<PathBuf>,
    #[arg(long)]
    tls_key: Option<PathBuf>,
    /// CA (PEM) that client certificates must chain to (mTLS).
    #[arg(long)]
    tls_client_ca: Option<PathBuf>,
    /// Allow a non-loopback address without TLS and tokens.
    #[arg(long)]
    insecure: bool,
    #[arg(long)]
    max_concurrent_requests: Option<usize>,
    #[arg(long)]
    max_results: Option<usize>,
    #[arg(long)]
    max_points_per_request: Option<usize>,
    #[arg(long)]
    max_message_bytes: Option<usize>,
    #[arg(long)]
    default_deadline_secs: Option<f64>,
    #[arg(long)]
    max_deadline_secs: Option<f64>,
    /// Mapped bytes of loaded scenes; least recently queried ones are unloaded beyond it.
    #[arg(long)]
    scene_memory_budget_bytes: Option<u64>,
    /// Serve Prometheus metrics on http://ADDR/metrics.
    #[arg(long)]
    metrics_addr: Option<SocketAddr>,
    /// /metrics needs a bearer token (one of the server's tokens).
    #[arg(long)]
    metrics_require_token: bool,
    /// Open WatchJob and Health/Watch streams at once.
    #[arg(long)]
    max_watch_streams: Option<usize>,
    /// Negatives one RELEVANCY query may bring.
    #[arg(long)]
    max_negatives: Option<usize>,
    /// Texts one EncodeText call or TransferPoints label set may encode.
    #[arg(long)]
    max_texts_per_request: Option<usize>,
    /// Labels x points one TransferPoints chunk may score.
    #[arg(long)]
    max_label_point_pairs: Option<u64>,
    /// Pixels one Render call may ask for.
    #[arg(long)]
    max_render_pixels: Option<u64>,
}

/// The flags a server and a worker share: the data directory, the device, the towers jobs
/// use, the job queue and its limits, logging.
#[derive(Args, Debug, Default)]
pub struct NodeArgs {
    /// Data directory: volumes live in DATA_DIR/scenes/<scene id>/.
    #[arg(long)]
    data: Option<PathBuf>,
    /// Where scans and fusion run: auto (a real GPU when present), cpu, or gpu.
    #[arg(long)]
    device: Option<lesv_gpu::ComputeDevice>,
    /// Image tower directory (image.onnx, image_tower.json), for image-only jobs.
    #[arg(long)]
    image_model: Option<PathBuf>,
    /// Depth tower directory (depth.onnx, depth_tower.json): the monocular depth prior
    /// for reconstruction jobs (frames without depth, and without their own prior).
    #[arg(long)]
    depth_model: Option<PathBuf>,
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, the model directory,
    /// .tools/lib/libonnxruntime.so, then the system's libonnxruntime.so.1).
    #[arg(long)]
    onnxruntime: Option<PathBuf>,
    /// Directories fusion jobs may read scenes from (repeatable; default DATA_DIR/inbox).
    #[arg(long = "allow-root", value_delimiter = ',')]
    allow_roots: Vec<PathBuf>,
    /// Fusion jobs running at once.
    #[arg(long)]
    max_running_jobs: Option<usize>,
    /// text or json.
    #[arg(long)]
    log_format: Option<String>,
    /// Starts a job gets; one whose worker died that often ends FAILED.
    #[arg(long)]
    max_job_attempts: Option<u32>,
    /// Largest image (colour, depth, feature map) a job decodes, in pixels.
    #[arg(long)]
    max_image_pixels: Option<u64>,
    /// Where jobs are kept: sqlite (DATA_DIR/jobs.db, this process only; the default) or
    /// postgres://USER@HOST:PORT/DB, shared with other servers and `lesv worker`s.
    /// (LESV_JOB_QUEUE keeps a password off the command line.)
    #[arg(long)]
    job_queue: Option<String>,
    /// Seconds a running job's lease lasts on a shared queue (default 30).
    #[arg(long)]
    job_lease_secs: Option<f64>,
    /// Where published volumes are kept for every node: s3://BUCKET/PREFIX (AWS
    /// environment for credentials) or file:///PATH; default DATA_DIR/scenes only.
    #[arg(long)]
    volume_store: Option<String>,
    /// An S3-compatible server for --volume-store s3://… (MinIO, Ceph, moto).
    #[arg(long)]
    s3_endpoint: Option<String>,
    /// Seconds a superseded version stays in the store before a worker deletes it
    /// (default 3600).
    #[arg(long)]
    store_gc_grace_secs: Option<f64>,
}

impl NodeArgs {
    pub(super) fn overrides(&self) -> Vec<(&'static str, toml::Value)> {
        use toml::Value;
        let path = |p: &Path| Value::String(p.display().to_string());
        let big = |v: Option<u64>| v.map(|v| Value::Integer(v.min(i64::MAX as u64) as i64));
        let mut out: Vec<(&'static str, Value)> = Vec::new();
        let mut put = |key: &'static str, value: Option<Value>| {
            if let Some(v) = value {
                out.push((key, v));
            }
        };
        put("data", self.data.as_deref().map(path));
        put("device", self.device.map(|d| Value::String(d.to_string())));
        put("image_model", self.image_model.as_deref().map(path));
        put("depth_model", self.depth_model.as_deref().map(path));
        put("onnxruntime", self.onnxruntime.as_deref().map(path));
        put(
            "allow_roots",
            (!self.allow_roots.is_empty())
                .then(|| Value::Array(self.allow_roots.iter().map(|p| path(p)).collect())),
        );
        put(
            "max_running_jobs",
            self.max_running_jobs.map(|v| Value::Integer(v as i64)),
        );
        put("log_format", self.log_format.clone().map(Value::String));
        put(
            "max_job_attempts",
            self.max_job_attempts.map(|v| Value::Integer(v as i64)),
        );
        put("max_image_pixels", big(self.max_image_pixels));
        put("job_queue", self.job_queue.clone().map(Value::String));
        put("job_lease_secs", self.job_lease_secs.map(Value::Float));
        put("volume_store", self.volume_store.clone().map(Value::String));
        put("s3_endpoint", self.s3_endpoint.clone().map(Value::String));
        put(
            "store_gc_grace_secs",
            self.store_gc_grace_secs.map(Value::Float),
        );
        out
    }
}

impl ServeArgs {
    fn overrides(&self) -> Vec<(&'static str, toml::Value)> {
        use toml::Value;
        let path = |p: &Path| Value::String(p.display().to_string());
        let mut out: Vec<(&'static str, Value)> = Vec::new();
        let mut put = |key: &'static str, value: Option<Value>| {
            if let Some(v) = value {
                out.push((key, v));
            }
        };
        put("addr", self.addr.map(|a| Value::String(a.to_string())));
        put(
            "rescan_secs",
            self.rescan_secs.map(|v| Value::Integer(v as i64)),
        );
        put("prefetch", self.prefetch.map(Value::Boolean));
        put("http", self.http.map(|a| Value::String(a.to_string())));
        put("text_model", self.text_model.as_deref().map(path));
        put(
            "text_cache",
            self.text_cache.map(|v| Value::Integer(v as i64)),
        );
        put("no_jobs", self.no_jobs.then_some(Value::Boolean(true)));
        put(
            "no_workers",
            self.no_workers.then_some(Value::Boolean(true)),
        );
        put(
            "store_cache_bytes",
            self.store_cache_bytes
                .map(|v| Value::Integer(v.min(i64::MAX as u64) as i64)),
        );
        put("tokens_file", self.tokens_file.as_deref().map(path));
        put("tls_cert", self.tls_cert.as_deref().map(path));
        put("tls_key", self.tls_key.as_deref().map(path));
        put("tls_client_ca", self.tls_client_ca.as_deref().map(path));
        put("insecure", self.insecure.then_some(Value::Boolean(true)));
        let int = |v: Option<usize>| v.map(|v| Value::Integer(v as i64));
        put("max_concurrent_requests", int(self.max_concurrent_requests));
        put("max_results", int(self.max_results));
        put("max_points_per_request", int(self.max_points_per_request));
        put("max_message_bytes", int(self.max_message_bytes));
        put(
            "default_deadline_secs",
            self.default_deadline_secs.map(Value::Float),
        );
        put(
            "max_deadline_secs",
            self.max_deadline_secs.map(Value::Float),
        );
        put(
            "scene_memory_budget_bytes",
            self.scene_memory_budget_bytes
                .map(|v| Value::Integer(v as i64)),
        );
        put(
            "metrics_addr",
            self.metrics_addr.map(|a| Value::String(a.to_string())),
        );
        put(
            "metrics_require_token",
            self.metrics_require_token.then_some(Value::Boolean(true)),
        );
        put("max_watch_streams", int(self.max_watch_streams));
        put("max_negatives", int(self.max_negatives));
        put("max_texts_per_request", int(self.max_texts_per_request));
        let big = |v: Option<u64>| v.map(|v| Value::Integer(v.min(i64::MAX as u64) as i64));
        put("max_label_point_pairs", big(self.max_label_point_pairs));
        put("max_render_pixels", big(self.max_render_pixels));
        out.extend(self.node.overrides());
        out
    }

    /// The effective configuration: defaults < file < `LESV_<KEY>` < flags.
    pub fn resolve(&self) -> Result<Config> {
        Ok(Config::resolve(
            self.config.as_deref(),
            |var| std::env::var(var).ok(),
            &self.overrides(),
        )?)
    }
}

#[derive(Subcommand)]
pub enum ConfigCommand {
    /// Resolve the configuration as `serve` would (file, environment, flags), check it
    /// (files readable, towers loadable, TLS material valid, exposure), and print it.
    Check {
        #[command(flatten)]
        serve: ServeArgs,
        #[arg(long)]
        json: bool,
    },
}

/// Whether `command` asks for JSON logs (only `serve` has the setting).
pub fn wants_json_logs(config: &Config) -> bool {
    config.observability.log_format == LogFormat::Json
}

/// What `serve` needs beyond the configuration: loaded towers.
pub struct Loaded {
    pub text: Option<Arc<TextTower>>,
    pub image: Option<Arc<ImageTower>>,
    pub depth: Option<Arc<DepthTower>>,
}

/// Loads the towers the configuration names (each a clear error when it cannot load, or
/// when their spaces differ).
pub fn load_towers(config: &Config) -> Result<Loaded> {
    let m = &config.models;
    let text = match &m.text_model {
        Some(dir) => {
            let runtime = lesv_models::onnx::find_runtime(m.onnxruntime.as_deref(), dir);
            let tower = TextTower::load(dir, &runtime, m.text_cache)
                .with_context(|| format!("cannot load the text tower in {}", dir.display()))?;
            tracing::info!(model = %dir.display(), runtime = %runtime.display(),
                space = tower.embedding_space(), dim = tower.embedding_dim(), "text tower loaded");
            Some(Arc::new(tower))
        }
        None => None,
    };
    let (image, depth) = load_job_towers(config, text.as_deref())?;
    Ok(Loaded { text, image, depth })
}

/// The towers jobs use: image (features for image-only frames) and depth
/// (reconstruction's prior).
pub type JobTowers = (Option<Arc<ImageTower>>, Option<Arc<DepthTower>>);

/// Loads the [`JobTowers`] the configuration names; the image tower is checked to share
/// `text`'s space when one is given.
pub fn load_job_towers(config: &Config, text: Option<&TextTower>) -> Result<JobTowers> {
    let m = &config.models;
    let image = super::features::ImageModelArgs {
        image_model: m.image_model.clone(),
    }
    .load(m.onnxruntime.as_deref(), text)?;
    let depth =
        super::reconstruct::load_depth_tower(m.depth_model.as_deref(), m.onnxruntime.as_deref())?
            .map(Arc::new);
    Ok((image, depth))
}

/// Reads the TLS files the configuration names, checking they parse as PEM.
fn tls_files(config: &Config) -> Result<Option<TlsFiles>> {
    let t = &config.tls;
    let (Some(cert), Some(key)) = (&t.tls_cert, &t.tls_key) else {
        return Ok(None);
    };
    let read = |path: &Path, what: &str| -> Result<Vec<u8>> {
        let bytes = std::fs::read(path)
            .with_context(|| format!("cannot read the TLS {what} {}", path.display()))?;
        let text = String::from_utf8_lossy(&bytes);
        if !text.contains("-----BEGIN ") {
            bail!("{} is not PEM (the TLS {what})", path.display());
        }
        Ok(bytes)
    };
    Ok(Some(TlsFiles {
        cert: read(cert, "certificate")?,
        key: read(key, "private key")?,
        client_ca: t
            .tls_client_ca
            .as_deref()
            .map(|p| read(p, "client CA"))
            .transpose()?,
    }))
}

/// `lesv config check`.
pub fn check(command: ConfigCommand) -> Result<()> {
    let ConfigCommand::Check { serve, json } = command;
    let config = serve.resolve()?;
    let mut problems: Vec<String> = Vec::new();
    if config.server.data.is_none() {
        problems.push("server.data is not set (--data, LESV_DATA or the file)".into());
    }
    if let Some(p) = config.exposure_problem() {
        problems.push(p);
    }
    if let Some(p) = config.metrics_exposure_problem() {
        problems.push(p);
    }
    if let Some(p) = config.http_exposure_problem() {
        problems.push(p);
    }
    if let Err(e) = config::load_tokens(&config.auth) {
        problems.push(e.to_string());
    }
    if let Err(e) = tls_files(&config) {
        problems.push(format!("{e:#}"));
    }
    if let Err(e) = load_towers(&config) {
        problems.push(format!("{e:#}"));
    }
    for root in &config.jobs.allow_roots {
        if !root.is_dir() {
            problems.push(format!(
                "allow_roots: {} is not a directory",
                root.display()
            ));
        }
    }
    if json {
        let mut value =
            serde_json::to_value(toml::from_str::<toml::Table>(&config.to_toml_redacted())?)?;
        value["problems"] = serde_json::json!(problems);
        print_json(&value);
    } else {
        print!("{}", config.to_toml_redacted());
        for p in &problems {
            eprintln!("problem: {p}");
        }
    }
    if !problems.is_empty() {
        bail!("{} problem(s) in the configuration", problems.len());
    }
    if !json {
        eprintln!("configuration ok");
    }
    Ok(())
}

/// The volume store the configuration names, opened (None: volumes stay in
/// DATA_DIR/scenes).
pub fn open_volume_store(config: &Config) -> Result<Option<Arc<ObjectVolumes>>> {
    let Some(url) = config.store.volume_store.as_deref() else {
        return Ok(None);
    };
    let volumes = ObjectVolumes::connect(url, config.store.s3_endpoint.as_deref())?;
    // Reached now, so that a wrong bucket or endpoint stops the process at start.
    volumes
        .latest()
        .with_context(|| format!("cannot list the volume store {url}"))?;
    tracing::info!(store = url, endpoint = ?config.store.s3_endpoint, "volumes kept in the store");
    Ok(Some(Arc::new(volumes)))
}

/// What runs after a job publishes `scene` into `data/scenes`: with a volume store, the
/// upload (the job fails if it does) and the removal of the scene's old versions; then
/// `then(scene)`.
pub fn after_publish(
    store: Option<Arc<ObjectVolumes>>,
    config: &Config,
    data: &Path,
    then: impl Fn(&str) + Send + Sync + 'static,
) -> impl Fn(&str) -> std::result::Result<(), String> + Send + Sync + 'static {
    let scenes = data.join("scenes");
    let grace = Duration::from_secs_f64(config.store.store_gc_grace_secs);
    move |scene: &str| {
        if let Some(store) = &store {
            store
                .upload(scene, &scenes.join(scene))
                .map_err(|e| e.to_string())?;
            if let Err(e) = store.collect_garbage(Some(scene), grace) {
                tracing::warn!(scene, error = %e, "cannot remove the scene's old versions from the store");
            }
        }
        then(scene);
        Ok(())
    }
}

/// The durable job queue the configuration names, with `workers` of this process's own
/// (0: none); `on_published(scene)` runs after each volume they publish.
pub fn start_jobs(
    config: &Config,
    data: &Path,
    workers: usize,
    image_tower: Option<Arc<ImageTower>>,
    depth_tower: Option<Arc<DepthTower>>,
    on_published: impl Fn(&str) -> std::result::Result<(), String> + Send + Sync + 'static,
) -> Result<Arc<lesv_jobs::Jobs>> {
    let allowed_roots = if config.jobs.allow_roots.is_empty() {
        let inbox = data.join("inbox");
        std::fs::create_dir_all(&inbox)
            .with_context(|| format!("cannot create {}", inbox.display()))?;
        vec![inbox]
    } else {
        config.jobs.allow_roots.clone()
    };
    let location = lesv_jobs::QueueLocation::parse(config.jobs.job_queue.as_deref())?;
    let queue = lesv_jobs::open_queue(
        &location,
        data,
        Duration::from_secs_f64(config.jobs.job_lease_secs),
    )?;
    let jobs = lesv_jobs::Jobs::start_with(
        queue,
        data,
        lesv_jobs::JobsConfig {
            allowed_roots,
            concurrency: workers,
            image_tower,
            depth_tower,
            device: config.server.device,
            max_attempts: config.jobs.max_job_attempts,
            max_image_pixels: config.jobs.max_image_pixels,
        },
        on_published,
    )?;
    tracing::info!(roots = ?jobs.allowed_roots(), workers, shared = location.is_shared(), "fusion jobs accepted from");
    Ok(jobs)
}

/// Serves until SIGINT/SIGTERM; `ready` runs once the listener is bound.
pub fn serve(config: &Config, towers: Loaded, ready: impl FnOnce(SocketAddr)) -> Result<()> {
    if let Some(problem) = config
        .exposure_problem()
        .or_else(|| config.http_exposure_problem())
    {
        tracing::error!("{problem}");
        bail!("{problem}");
    }
    let data = config.server.data.clone().context(
        "no data directory: pass --data DIR (or set LESV_DATA, or server.data in the file)",
    )?;
    let tokens = config::load_tokens(&config.auth)?;
    let tls = tls_files(config)?;
    let catalog = Arc::new(Catalog::new(&data));
    catalog.set_memory_budget(config.limits.scene_memory_budget_bytes);
    catalog.set_prefetch(config.server.prefetch);
    match config.server.device.resolve() {
        Ok(Some(gpu)) => {
            tracing::info!(gpu = %gpu.name(), "scans run on the GPU");
            catalog.set_gpu(Some(gpu));
        }
        Ok(None) => tracing::info!(device = %config.server.device, "scans run on the CPU"),
        Err(e) => bail!("--device {}: {e}", config.server.device),
    }
    let store = open_volume_store(config)?;
    if let Some(store) = &store {
        catalog.set_volume_store(store.clone(), config.store.store_cache_bytes);
    }
    let loaded = catalog
        .refresh()
        .with_context(|| format!("cannot read {}", catalog.scenes_dir().display()))?;
    tracing::info!(scenes = loaded, data = %data.display(), "catalog ready");
    let jobs = if config.jobs.no_jobs {
        None
    } else {
        let workers = if config.jobs.no_workers {
            0
        } else {
            config.jobs.max_running_jobs
        };
        let published = catalog.clone();
        let refresh = move |scene: &str| {
            // Serve the new volume now rather than at the next rescan.
            if let Err(e) = published.refresh() {
                tracing::warn!(scene, error = %e, "refresh after publishing failed");
            }
        };
        let on_published = after_publish(store, config, &data, refresh);
        Some(
            start_jobs(config, &data, workers, towers.image, towers.depth, on_published).context(
                "cannot start the fusion job queue; pass --no-jobs to serve a read-only data directory",
            )?,
        )
    };
    let metrics = Arc::new(Metrics::new());
    {
        let (catalog, jobs) = (catalog.clone(), jobs.clone());
        metrics.set_snapshot(Box::new(move || {
            let scenes = catalog
                .list()
                .iter()
                .map(|s| {
                    let v = s.index.volume();
                    (v.scene_id().to_string(), v.mapped_bytes())
                })
                .collect();
            let states = jobs.as_ref().map(|j| j.state_counts()).unwrap_or_default();
            (scenes, states)
        }));
    }
    let options = ServeOptions {
        rescan: (config.server.rescan_secs > 0)
            .then(|| Duration::from_secs(config.server.rescan_secs)),
        tower: towers.text,
        jobs,
        limits: config.limits.clone(),
        tokens,
        tls,
        metrics: metrics.clone(),
        ..ServeOptions::new(config.server.addr)
    };
    tracing::info!(
        tls = options.tls.is_some(),
        auth = !options.tokens.is_empty(),
        max_concurrent = config.limits.max_concurrent_requests,
        "gRPC gate"
    );
    let metrics_addr = config.observability.metrics_addr;
    let metrics_tokens = if config.observability.metrics_require_token {
        options.tokens.clone()
    } else {
        Vec::new()
    };
    let viewer = config.server.http.map(|addr| {
        let viewer = lesv_service::viewer::Viewer::new(
            catalog.clone(),
            options.tower.clone(),
            options.tokens.clone(),
            config.limits.clone(),
        );
        (addr, viewer)
    });
    runtime()?.block_on(async move {
        if let Some((addr, viewer)) = viewer {
            let local = lesv_service::viewer::serve(addr, viewer, api::shutdown_signal()).await?;
            tracing::info!(addr = %local, "serving the viewer");
            println!("lesv: viewer on http://{local}/");
        }
        if let Some(addr) = metrics_addr {
            let local =
                lesv_service::metrics::serve(addr, metrics, metrics_tokens, api::shutdown_signal())
                    .await?;
            tracing::info!(addr = %local, "serving Prometheus metrics on /metrics");
            println!("lesv: metrics on {local}");
        }
        api::serve(catalog, options, api::shutdown_signal(), |local| {
            tracing::info!(addr = %local, "serving lesv.v1.SceneQuery");
            // One machine-readable line on stdout, for scripts that start a server on port 0.
            println!("lesv: listening on {local}");
            ready(local);
        })
        .await
    })
}
