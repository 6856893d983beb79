//! Argument parsing and the verbs. Each verb is a short function over the library.

mod bench;
mod demo;
mod edit;
mod eval;
mod export;
mod features;
mod jobs;
mod local;
mod progress;
mod query;
mod reconstruct;
mod render;
mod serve;
mod store;
mod worker;

use std::path::{Path, PathBuf};
use std::process::ExitCode;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use lesv_scene::{self as scene_io, npy};
use lesv_synthetic::{self as synthetic, SyntheticOptions};
use lesv_volume as volume;
use progress::Progress;
use query::TextModelArgs;

#[derive(Parser)]
#[command(
    name = "lesv",
    version,
    about = "Open-vocabulary 3D scene understanding: fuse language features into sparse voxels and query them over gRPC"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Serve every scene under DATA_DIR/scenes over gRPC.
    Serve(serve::ServeArgs),
    /// Run fusion jobs from a shared queue (--job-queue postgres://…), and nothing else.
    Worker(worker::WorkerArgs),
    /// The shared volume store (--volume-store): list, push local volumes, pull one
    /// (verified), remove superseded versions.
    Store(store::StoreArgs),
    /// Configuration: `lesv config check` resolves and checks what `serve` would use.
    #[command(subcommand)]
    Config(serve::ConfigCommand),
    /// Fuse a scene (transforms.json + depth + features) into a voxel volume.
    Fuse(FuseArgs),
    /// Compute (or find cached) image-tower features for a scene's image-only frames.
    Extract(features::ExtractCommand),
    /// Label 3D points (.npy or .ply) with a served scene.
    Transfer(query::TransferArgs),
    /// Score a served scene's voxels against a text or embedding query.
    Query(query::QueryArgs),
    /// The voxels of a served scene that match a query (optionally as a .ply).
    Mask(query::MaskArgs),
    /// Render a served scene from a camera (a transforms.json frame): colour, depth, and a
    /// query's scores (with a heatmap) or labels per pixel.
    Render(render::RenderArgs),
    /// Encode texts with a server's (or a local) text tower.
    Encode(query::EncodeArgs),
    /// Fusion jobs on a server: submit, get, list, watch, cancel.
    Jobs(jobs::JobsArgs),
    /// List the scenes a server holds.
    Scenes(ServerArgs),
    /// Show one scene of a server.
    Scene {
        #[command(flatten)]
        server: ServerArgs,
        scene_id: String,
    },
    /// Write a synthetic scene (analytic room, depth, features, ground truth).
    DemoScene(DemoSceneArgs),
    /// Build a synthetic scene, fuse it, check it, and serve it.
    Demo(demo::DemoArgs),
    /// Pack a volume directory into a .lesv.tar.zst archive.
    Pack {
        volume_dir: PathBuf,
        out: PathBuf,
        #[arg(long, default_value_t = 3)]
        level: i32,
    },
    /// Unpack a .lesv.tar.zst archive into DATA_DIR/scenes (verified before it appears).
    Unpack {
        archive: PathBuf,
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        force: bool,
    },
    /// Measure this machine's read bandwidth and time the scan, fusion and memory paths
    /// against it; prints ratios (README "Performance"). Exit 1 when a correctness check
    /// (GPU = CPU, int8 near f16) fails.
    Bench(bench::BenchArgs),
    /// Exit 0 when the server reports itself serving (for probes and scripts; no token
    /// needed; TLS settings from LESV_CA_CERT / LESV_TLS_DOMAIN).
    Health {
        #[arg(long, env = "LESV_SERVER", default_value = "http://127.0.0.1:50051")]
        server: String,
        /// One service (e.g. lesv.v1.Reconstruction) instead of the whole server.
        #[arg(long, default_value = "")]
        service: String,
    },
    /// Check every manifest and shard checksum of a volume, or of every scene of a data
    /// directory (exit status 1 when any is damaged).
    Verify {
        /// A volume directory, or a data directory (every scene under scenes/).
        path: PathBuf,
        #[arg(long)]
        json: bool,
    },
    /// A new version of a scene with the voxels a query selects recoloured or removed.
    Edit(edit::EditArgs),
    /// A scene's voxels (colour, size, and a query's score or a label set's label) as .ply
    /// or .npz, and optionally its surface mesh as .ply.
    Export(export::ExportArgs),
    /// The field's evaluation protocols against a served scene (ScanNet).
    #[command(subcommand)]
    Eval(eval::EvalCommand),
    /// Mean IoU of predicted labels against ground truth (both int32 .npy).
    Miou {
        predicted: PathBuf,
        truth: PathBuf,
        /// Class names (comma-separated) or a count; default: max label + 1.
        #[arg(long)]
        classes: Option<String>,
        #[arg(long)]
        json: bool,
    },
    /// Write a random volume and print the process's peak memory (store benchmark).
    #[command(hide = true)]
    BenchWrite {
        #[arg(long)]
        data: PathBuf,
        #[arg(long)]
        voxels: usize,
        #[arg(long, default_value_t = 64)]
        dim: usize,
        #[arg(long, default_value_t = 262_144)]
        shard_voxels: usize,
    },
}

#[derive(Args)]
struct FuseArgs {
    /// Scene directory holding transforms.json (or the file itself).
    scene_dir: PathBuf,
    #[arg(long)]
    data: PathBuf,
    #[arg(long)]
    scene_id: String,
    /// Voxel edge, metres (default: twice the median pixel footprint z/f).
    #[arg(long)]
    voxel_size: Option<f64>,
    /// Depth tolerance of the fusion weight, metres (default: the voxel size).
    #[arg(long)]
    beta: Option<f64>,
    /// Embedding space of the features (default: transforms.json's, else "unknown").
    #[arg(long)]
    embedding_space: Option<String>,
    /// Most voxels per spatial tile: fusion holds one tile's TSDF and mesh at a time, so
    /// this bounds its memory. Shards hold about half as many.
    #[arg(long, default_value_t = 131_072)]
    batch_voxels: usize,
    /// Octree levels for the voxels: the finest (--voxel-size) and coarser ones for
    /// samples whose pixel footprint is larger; 1 = a uniform grid.
    #[arg(long, default_value_t = 3)]
    octree_levels: u32,
    /// Voxel edge asked for by a depth sample, in pixel footprints z/f.
    #[arg(long, default_value_t = 2.0)]
    footprint_scale: f64,
    /// Replace an existing volume of this id.
    #[arg(long)]
    force: bool,
    /// Ablation: weight every view 1 instead of by depth agreement.
    #[arg(long, hide = true)]
    no_depth_weight: bool,
    /// Ablation: plain bilinear feature taps, also across depth edges.
    #[arg(long)]
    no_edge_taps: bool,
    /// Ablation: take each view's depth scale as read, not fitted to the mesh.
    #[arg(long)]
    no_depth_fit: bool,
    /// Experiment: each view's confidence sigma from its residuals against the mesh (at
    /// least --sigma); off by default, it cost mIoU on noisy depth.
    #[arg(long)]
    residual_sigma: bool,
    /// Ablation: grazing views count as much as square ones.
    #[arg(long)]
    no_incidence_weight: bool,
    /// Ablation: far views (feature cells spanning many voxels) count as much as near ones.
    #[arg(long)]
    no_distance_weight: bool,
    /// Most finest voxels split once below --voxel-size where depth and features are
    /// sharp (small and thin things), as a share of them, e.g. 0.1; 0 (the default)
    /// never splits: on the held-out scenes it did not pay.
    #[arg(long, default_value_t = lesv_fusion::DEFAULT_REFINE_SHARE)]
    refine_share: f64,
    #[command(flatten)]
    geometry: GeometryArgs,
    /// Write the scene's mesh (from the multi-level TSDF) as a PLY.
    #[arg(long)]
    mesh: Option<PathBuf>,
    /// How the volume stores features: f16 (default) or int8 (one scale per voxel; half
    /// the bytes, so scans read half as much).
    #[arg(long, default_value = "f16")]
    feature_encoding: lesv_volume::FeatureEncoding,
    /// Where the fusion step and reconstruction's ray compositing run: auto (a real GPU
    /// when present), cpu, or gpu.
    #[arg(long, default_value = "auto")]
    device: lesv_gpu::ComputeDevice,
    /// For frames without a feature file: the image tower that computes them.
    #[command(flatten)]
    image: features::ImageModelArgs,
    /// ONNX Runtime shared library (default: see `lesv serve --help`).
    #[arg(long, env = "LESV_ONNXRUNTIME")]
    onnxruntime: Option<PathBuf>,
    #[command(flatten)]
    extract: features::ExtractArgs,
    #[command(flatten)]
    reconstruct: reconstruct::ReconstructArgs,
    /// Depth tower directory (depth.onnx, depth_tower.json): the monocular depth prior
    /// for frames without depth that bring no `mono_depth_file_path` of their own.
    #[arg(long, value_name = "DIR", env = "LESV_DEPTH_MODEL")]
    depth_model: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

/// The geometry stage's knobs (defaults: README, "Fusion").
#[derive(Args, Debug, Clone)]
pub struct GeometryArgs {
    /// Ablation: no mesh-depth confidence (w_conf = 1).
    #[arg(long)]
    no_confidence: bool,
    /// Confidence scale sigma, metres (default: half the voxel size).
    #[arg(long)]
    sigma: Option<f64>,
    /// TSDF levels (finest plus coarser ones); 1 = the finest alone.
    #[arg(long, default_value_t = 3)]
    tsdf_levels: u32,
    /// Quantile of the finest corner weights that sets tau.
    #[arg(long, default_value_t = 0.3)]
    tau_q: f64,
    /// Temperature T of the multi-level blend.
    #[arg(long, default_value_t = 0.5)]
    temperature: f64,
    /// TSDF truncation, in cells of each level.
    #[arg(long, default_value_t = 3.0)]
    truncation_voxels: f64,
}

#[derive(Args, Debug)]
pub struct ServerArgs {
    /// Server address, e.g. http://127.0.0.1:50051.
    #[arg(long, env = "LESV_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    #[arg(long)]
    pub json: bool,
}

#[derive(Args)]
struct DemoSceneArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 32)]
    frames: usize,
    /// Image size in pixels (the focal length scales with the width).
    #[arg(long, default_value_t = 192)]
    width: u32,
    #[arg(long, default_value_t = 144)]
    height: u32,
    /// Feature channels.
    #[arg(long, default_value_t = 64)]
    dim: usize,
    /// Leave out feature maps (an image-only scene).
    #[arg(long)]
    no_features: bool,
    /// Leave out depth maps (a depth-free scene: `lesv fuse` reconstructs its depth).
    #[arg(long)]
    no_depth: bool,
    /// Also write a simulated monocular depth prior per frame (`mono_depth_file_path`:
    /// true disparity under a random scale and shift, a smooth warp and noise), for
    /// reconstruction's depth prior.
    #[arg(long)]
    mono_depth: bool,
    /// Which scene: room (a ring of views in a furnished room), corridor (a walk down
    /// a furnished corridor, mostly looking ahead), cluttered (the room with chairs,
    /// bottles, a monitor, a plant, a railing, a toilet and a sink where the seed puts
    /// them) or multiroom (a flat of three furnished rooms behind walls with doorways;
    /// give it 64 frames or more).
    #[arg(long, default_value = "room", value_parser = ["room", "corridor", "cluttered", "multiroom"])]
    geometry: String,
    /// Depth noise: standard deviation K * z^2 metres (e.g. 0.01).
    #[arg(long, default_value_t = 0.0)]
    depth_noise: f64,
    /// Share of depth pixels dropped (e.g. 0.02).
    #[arg(long, default_value_t = 0.0)]
    depth_dropout: f64,
    /// Probability of a flying pixel on each depth edge pixel (e.g. 0.5).
    #[arg(long, default_value_t = 0.0)]
    flying_pixels: f64,
    /// Per-view depth scale error: each view's depth times 1 + N(0, S) (e.g. 0.03).
    #[arg(long, default_value_t = 0.0)]
    depth_scale_error: f64,
    /// Build the class features from this text tower's encodings of the class names
    /// (D becomes the tower's width), so text queries work on the scene.
    #[command(flatten)]
    model: TextModelArgs,
    #[arg(long)]
    json: bool,
}

pub fn main() -> ExitCode {
    let cli = Cli::parse();
    // `serve` may ask for JSON logs in its configuration, so resolve that first (its
    // errors are reported again, through the logger, when the command runs).
    let json_logs = match &cli.command {
        Command::Serve(args) => args.resolve().is_ok_and(|c| serve::wants_json_logs(&c)),
        Command::Worker(args) => args.resolve().is_ok_and(|c| serve::wants_json_logs(&c)),
        _ => false,
    };
    let filter =
        tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into());
    if json_logs {
        tracing_subscriber::fmt()
            .json()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .init();
    } else {
        tracing_subscriber::fmt()
            .with_env_filter(filter)
            .with_writer(std::io::stderr)
            .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
            .init();
    }
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

/// A client for the CLI's verbs: `LESV_TOKEN` (or the first token of `LESV_TOKEN_FILE`)
/// is sent as the bearer token; `LESV_CA_CERT` names the PEM CA of an `https://` server
/// with a private CA, and `LESV_TLS_DOMAIN` the name its certificate carries.
pub(crate) async fn connect(url: &str) -> Result<lesv_client::Client> {
    let env = |name: &str| std::env::var(name).ok().filter(|v| !v.is_empty());
    let token = match (env("LESV_TOKEN"), env("LESV_TOKEN_FILE")) {
        (Some(t), _) => Some(t),
        (None, Some(file)) => std::fs::read_to_string(&file)
            .with_context(|| format!("cannot read LESV_TOKEN_FILE {file}"))?
            .lines()
            .map(str::trim)
            .find(|l| !l.is_empty() && !l.starts_with('#'))
            .map(String::from),
        (None, None) => None,
    };
    let ca_pem = env("LESV_CA_CERT")
        .map(|p| std::fs::read(&p).with_context(|| format!("cannot read LESV_CA_CERT {p}")))
        .transpose()?;
    let options = lesv_client::ConnectOptions {
        token,
        ca_pem,
        identity: None,
        domain: env("LESV_TLS_DOMAIN"),
    };
    Ok(lesv_client::Client::connect_with(url, options).await?)
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

pub fn print_json(value: &impl serde::Serialize) {
    println!(
        "{}",
        serde_json::to_string_pretty(value).expect("serialisable")
    );
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Serve(args) => {
            let config = args.resolve()?;
            let towers = serve::load_towers(&config)?;
            serve::serve(&config, towers, |_| {})
        }
        Command::Worker(args) => worker::run(args),
        Command::Store(args) => store::run(args),
        Command::Config(command) => serve::check(command),
        Command::Jobs(args) => runtime()?.block_on(jobs::run(args)),
        Command::Fuse(args) => fuse(args),
        Command::Extract(args) => features::extract(args),
        Command::Transfer(args) => runtime()?.block_on(query::transfer(args)),
        Command::Query(args) => runtime()?.block_on(query::query(args)),
        Command::Mask(args) => runtime()?.block_on(query::mask(args)),
        Command::Encode(args) => runtime()?.block_on(query::encode(args)),
        Command::Render(args) => runtime()?.block_on(render::render(args)),
        Command::Eval(command) => eval::run(command),
        Command::Edit(args) => runtime()?.block_on(edit::edit(args)),
        Command::Export(args) => runtime()?.block_on(export::export(args)),
        Command::Scenes(args) => runtime()?.block_on(async {
            let mut client = connect(&args.server).await?;
            let scenes = client.list_scenes().await?;
            if args.json {
                print_json(&scenes.iter().map(scene_json).collect::<Vec<_>>());
            } else if scenes.is_empty() {
                println!("no scenes");
            } else {
                for s in &scenes {
                    println!(
                        "{}\t{} voxels\tD={}\t{}",
                        s.scene_id, s.voxel_count, s.feature_dim, s.embedding_space
                    );
                }
            }
            Ok(())
        }),
        Command::Scene { server, scene_id } => runtime()?.block_on(async {
            let mut client = connect(&server.server).await?;
            let scene = client.get_scene(&scene_id).await?;
            if server.json {
                print_json(&scene_json(&scene));
            } else {
                println!("{:#?}", scene);
            }
            Ok(())
        }),
        Command::DemoScene(args) => {
            let options = SyntheticOptions {
                seed: args.seed,
                frames: args.frames,
                width: args.width,
                height: args.height,
                focal: 150.0 * args.width as f64 / 192.0,
                depth_faults: synthetic::DepthFaults {
                    noise: args.depth_noise,
                    dropout: args.depth_dropout,
                    flying_pixels: args.flying_pixels,
                    scale_error: args.depth_scale_error,
                },
                dim: args.dim,
                write_features: !args.no_features,
                write_depth: !args.no_depth,
                write_mono_depth: args.mono_depth,
                geometry: synthetic::Geometry::ALL
                    .into_iter()
                    .find(|g| g.name() == args.geometry)
                    .expect("clap checked the name"),
                ..Default::default()
            };
            let tower = args.model.load()?;
            let summary = demo::generate_scene(&args.out, options, tower.as_deref())?;
            if args.json {
                print_json(&summary);
            } else {
                println!(
                    "wrote {}: {} frames, {} ground-truth points, {} classes, D={}",
                    args.out.display(),
                    summary.frames,
                    summary.gt_points,
                    summary.classes.len(),
                    summary.dim
                );
            }
            Ok(())
        }
        Command::Demo(args) => demo::demo(args),
        Command::Pack {
            volume_dir,
            out,
            level,
        } => {
            let bytes = volume::pack(&volume_dir, &out, level)?;
            println!(
                "packed {} into {} ({bytes} bytes)",
                volume_dir.display(),
                out.display()
            );
            Ok(())
        }
        Command::Unpack {
            archive,
            data,
            force,
        } => {
            let dir = volume::unpack(&archive, &data.join("scenes"), force, None)?;
            println!("unpacked {} into {}", archive.display(), dir.display());
            Ok(())
        }
        Command::Verify { path, json } => verify(&path, json),
        Command::Bench(args) => bench::run(args),
        Command::Health { server, service } => runtime()?.block_on(async {
            let mut client = connect(&server).await?;
            if client.health(&service).await? {
                println!("serving");
                Ok(())
            } else {
                bail!("{server} is not serving {service:?}")
            }
        }),
        Command::Miou {
            predicted,
            truth,
            classes,
            json,
        } => miou(&predicted, &truth, classes.as_deref(), json),
        Command::BenchWrite {
            data,
            voxels,
            dim,
            shard_voxels,
        } => {
            let started = std::time::Instant::now();
            volume::write_random_volume(&data, "bench", voxels, dim, shard_voxels, 1)?;
            print_json(&serde_json::json!({
                "voxels": voxels, "dim": dim, "seconds": started.elapsed().as_secs_f64(),
                "peak_rss_bytes": peak_rss_bytes(),
            }));
            Ok(())
        }
    }
}

/// Peak resident set size of this process (Linux `VmHWM`).
pub(crate) fn peak_rss_bytes() -> Option<u64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: u64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb * 1024)
}

fn scene_json(s: &lesv_client::SceneInfo) -> serde_json::Value {
    serde_json::json!({
        "scene_id": s.scene_id, "feature_dim": s.feature_dim, "embedding_space": s.embedding_space,
        "voxel_count": s.voxel_count, "shard_count": s.shard_count, "origin": s.origin,
        "root_size": s.root_size, "min_level": s.min_level, "max_level": s.max_level,
        "bounds": s.bounds, "mapped_bytes": s.mapped_bytes, "finest_voxel_size": s.finest_voxel_size,
    })
}

fn fuse(args: FuseArgs) -> Result<()> {
    let scene = scene_io::read_scene(&args.scene_dir)?;
    let progress = Progress::new();
    let image_tower = match lesv_models::features::needs_extraction(&scene) {
        true => args.image.load(args.onnxruntime.as_deref(), None)?,
        false => None,
    };
    let depth_tower = match lesv_radiance::needs_reconstruction(&scene) {
        true => {
            reconstruct::load_depth_tower(args.depth_model.as_deref(), args.onnxruntime.as_deref())?
        }
        false => None,
    };
    let g = &args.geometry;
    let options = lesv_jobs::JobOptions {
        voxel_size: args.voxel_size,
        beta: args.beta,
        embedding_space: args.embedding_space.clone(),
        replace: args.force,
        batch_voxels: Some(args.batch_voxels),
        no_confidence: g.no_confidence,
        sigma: g.sigma,
        tsdf_levels: Some(g.tsdf_levels),
        tau_q: Some(g.tau_q),
        temperature: Some(g.temperature),
        truncation_voxels: Some(g.truncation_voxels),
        octree_levels: Some(args.octree_levels),
        footprint_scale: Some(args.footprint_scale),
        no_depth_weight: args.no_depth_weight,
        no_edge_taps: args.no_edge_taps,
        no_depth_fit: args.no_depth_fit,
        residual_sigma: args.residual_sigma,
        no_incidence_weight: args.no_incidence_weight,
        no_distance_weight: args.no_distance_weight,
        refine_share: Some(args.refine_share),
        features: Some(args.extract.options()),
        feature_encoding: args.feature_encoding,
        reconstruction: args.reconstruct.options(),
        svraster: args.reconstruct.svraster.clone(),
    };
    let context = lesv_jobs::BuildContext {
        scenes_root: &args.data.join("scenes"),
        scene_id: &args.scene_id,
        device: args.device,
        image_tower: image_tower.as_deref(),
        depth_tower: depth_tower.as_ref(),
        feature_cache: None,
        cancel: None,
        provenance: serde_json::Value::Null,
        mesh_out: args.mesh.clone(),
        work_dir: None,
    };
    let built = lesv_jobs::build(scene, &options, context, &|p| {
        progress.update(p.stage.name(), &p.describe(), p.done, p.total)
    })?;
    let (report, extraction) = (built.fusion.clone(), built.features.clone());
    progress.finish();
    if args.json {
        let mut value = serde_json::to_value(&report).expect("serialisable");
        value["peak_rss_bytes"] = peak_rss_bytes().into();
        if let Some(extraction) = &extraction {
            value["features"] = serde_json::to_value(extraction).expect("serialisable");
        }
        if let Some(reconstruction) = &built.reconstruction {
            value["reconstruction"] = serde_json::to_value(reconstruction).expect("serialisable");
        }
        print_json(&value);
    } else {
        println!(
            "fused {} frames into {} voxels ({} m, beta {} m, {} shards) in {:.1} s: {}",
            report.frames,
            report.voxel_count,
            report.voxel_size,
            report.beta,
            report.shard_count,
            report.seconds,
            args.data.join("scenes").join(&args.scene_id).display()
        );
    }
    Ok(())
}

/// `path` if it is a volume, else every volume directory of the data directory `path`
/// (sorted; hidden staging directories left out).
fn volume_dirs(path: &Path) -> Result<Vec<PathBuf>> {
    Ok(if path.join(volume::MANIFEST_FILE).exists() {
        vec![path.to_path_buf()]
    } else if path.join("scenes").is_dir() {
        let mut dirs: Vec<PathBuf> = std::fs::read_dir(path.join("scenes"))
            .with_context(|| format!("cannot list {}", path.join("scenes").display()))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| {
                p.is_dir()
                    && !p
                        .file_name()
                        .is_some_and(|n| n.to_string_lossy().starts_with('.'))
            })
            .collect();
        dirs.sort();
        dirs
    } else {
        bail!(
            "{} is neither a volume (no {}) nor a data directory (no scenes/)",
            path.display(),
            volume::MANIFEST_FILE
        );
    })
}

/// `lesv verify`: one volume, or every volume of a data directory.
fn verify(path: &Path, json: bool) -> Result<()> {
    let dirs = volume_dirs(path)?;
    let mut results = Vec::new();
    let mut damaged = 0;
    for dir in &dirs {
        match volume::Volume::open(dir) {
            Ok(v) => {
                if !json {
                    println!(
                        "{}: ok ({} voxels in {} shards, {} bytes)",
                        dir.display(),
                        v.voxel_count(),
                        v.shards().len(),
                        v.mapped_bytes()
                    );
                }
                results.push(serde_json::json!({
                    "path": dir.display().to_string(), "ok": true, "scene_id": v.scene_id(),
                    "voxels": v.voxel_count(), "shards": v.shards().len(), "bytes": v.mapped_bytes(),
                }));
            }
            Err(e) => {
                damaged += 1;
                if !json {
                    println!("{}: DAMAGED: {e}", dir.display());
                }
                results.push(serde_json::json!({
                    "path": dir.display().to_string(), "ok": false, "error": e.to_string(),
                }));
            }
        }
    }
    if json {
        print_json(&serde_json::json!({ "volumes": results, "damaged": damaged }));
    }
    if damaged > 0 {
        bail!("{damaged} of {} volumes are damaged", dirs.len());
    }
    Ok(())
}

fn miou(predicted: &Path, truth: &Path, classes: Option<&str>, json: bool) -> Result<()> {
    let (_, pred) = npy::read_i32(predicted)?;
    let (_, gt) = npy::read_i32(truth)?;
    if pred.len() != gt.len() {
        bail!(
            "{} has {} labels but {} has {}",
            predicted.display(),
            pred.len(),
            truth.display(),
            gt.len()
        );
    }
    if let Some(bad) = gt.iter().find(|&&t| t < 0) {
        bail!("{}: ground-truth label {bad} is negative", truth.display());
    }
    let names: Vec<String> = match classes {
        Some(c) if c.parse::<usize>().is_ok() => (0..c.parse::<usize>().unwrap())
            .map(|i| i.to_string())
            .collect(),
        Some(c) => c.split(',').map(|s| s.trim().to_string()).collect(),
        None => {
            let n = gt.iter().chain(&pred).copied().max().unwrap_or(-1) + 1;
            (0..n).map(|i| i.to_string()).collect()
        }
    };
    if let Some(t) = gt.iter().find(|&&t| t as usize >= names.len()) {
        bail!(
            "ground-truth label {t} is outside the {} classes",
            names.len()
        );
    }
    let (mean, per_class) = lesv_eval::mean_iou(&pred, &gt, names.len());
    if json {
        let per: serde_json::Map<String, serde_json::Value> = names
            .iter()
            .zip(&per_class)
            .filter_map(|(n, iou)| iou.map(|v| (n.clone(), v.into())))
            .collect();
        print_json(&serde_json::json!({ "miou": mean, "points": gt.len(), "per_class": per }));
    } else {
        for (name, iou) in names.iter().zip(&per_class) {
            if let Some(v) = iou {
                println!("{name:>12}  {:.1}", v * 100.0);
            }
        }
        println!("{:>12}  {:.1}", "mIoU", mean * 100.0);
    }
    Ok(())
}
