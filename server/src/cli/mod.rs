//! Argument parsing and the verbs. Each verb is a short function over the library.

mod progress;

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;
use std::time::Duration;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use lesv_server::api::{self, ServeOptions};
use lesv_server::catalog::Catalog;
use lesv_server::fusion::{self, FusionOptions};
use lesv_server::scene_io::{self, npy};
use lesv_server::synthetic::{self, SyntheticOptions};
use lesv_server::volume;
use progress::Progress;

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
    Serve(ServeArgs),
    /// Fuse a scene (transforms.json + depth + features) into a voxel volume.
    Fuse(FuseArgs),
    /// Label 3D points (.npy or .ply) with a served scene.
    Transfer(TransferArgs),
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
    Demo(DemoArgs),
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
    /// Check every checksum of a volume directory.
    Verify {
        volume_dir: PathBuf,
        #[arg(long)]
        json: bool,
    },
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
struct ServeArgs {
    /// Data directory: volumes live in DATA_DIR/scenes/<scene id>/.
    #[arg(long, env = "LESV_DATA")]
    data: PathBuf,
    #[arg(long, env = "LESV_ADDR", default_value = "127.0.0.1:50051")]
    addr: SocketAddr,
    /// Seconds between scans for new or replaced volumes (0: only at start).
    #[arg(long, default_value_t = 2)]
    rescan_secs: u64,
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
    /// Voxels per spatial batch (= per shard).
    #[arg(long, default_value_t = 262_144)]
    batch_voxels: usize,
    /// Replace an existing volume of this id.
    #[arg(long)]
    force: bool,
    /// Ablation: weight every view 1 instead of by depth agreement.
    #[arg(long, hide = true)]
    no_depth_weight: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct ServerArgs {
    /// Server address, e.g. http://127.0.0.1:50051.
    #[arg(long, env = "LESV_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct TransferArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[arg(long)]
    scene: String,
    /// Points: float (N, 3) .npy, or .ply vertices.
    #[arg(long)]
    points: PathBuf,
    /// Label embeddings: float (C, D) .npy.
    #[arg(long, conflicts_with = "labels")]
    label_embeddings: Option<PathBuf>,
    /// Label prompts, comma-separated (needs the server's text tower).
    #[arg(long)]
    labels: Option<String>,
    /// Output: int32 (N,) row indices of the labels (-1: no voxel within reach).
    #[arg(long)]
    out: PathBuf,
    /// Also write float32 (N,) cosine scores here.
    #[arg(long)]
    scores_out: Option<PathBuf>,
    /// Also write float32 (N, D) interpolated features here.
    #[arg(long)]
    features_out: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    k: u32,
    #[arg(long, default_value_t = 0.0)]
    sigma: f32,
}

#[derive(Args)]
struct DemoSceneArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    #[arg(long, default_value_t = 32)]
    frames: usize,
    /// Feature channels.
    #[arg(long, default_value_t = 64)]
    dim: usize,
    /// Leave out feature maps (an image-only scene).
    #[arg(long)]
    no_features: bool,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct DemoArgs {
    /// Working directory for the scene and the data directory.
    #[arg(long, default_value = "lesv-demo")]
    dir: PathBuf,
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: SocketAddr,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Build, fuse and check, then exit instead of serving.
    #[arg(long)]
    no_serve: bool,
}

pub fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    let cli = Cli::parse();
    match run(cli.command) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e:#}");
            ExitCode::FAILURE
        }
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    Ok(tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?)
}

fn print_json(value: &impl serde::Serialize) {
    println!(
        "{}",
        serde_json::to_string_pretty(value).expect("serialisable")
    );
}

fn run(command: Command) -> Result<()> {
    match command {
        Command::Serve(args) => serve(&args.data, args.addr, args.rescan_secs, |_| {}),
        Command::Fuse(args) => fuse(args),
        Command::Transfer(args) => runtime()?.block_on(transfer(args)),
        Command::Scenes(args) => runtime()?.block_on(async {
            let mut client = lesv_client::Client::connect(&args.server).await?;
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
            let mut client = lesv_client::Client::connect(&server.server).await?;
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
                dim: args.dim,
                write_features: !args.no_features,
                ..Default::default()
            };
            let summary = synthetic::generate(&args.out, &options)?;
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
        Command::Demo(args) => demo(args),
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
            let dir = volume::unpack(&archive, &data.join("scenes"), force)?;
            println!("unpacked {} into {}", archive.display(), dir.display());
            Ok(())
        }
        Command::Verify { volume_dir, json } => {
            let v = volume::Volume::open(&volume_dir)?;
            if json {
                print_json(&serde_json::json!({
                    "ok": true, "scene_id": v.scene_id(), "voxels": v.voxel_count(),
                    "shards": v.shards().len(), "bytes": v.mapped_bytes(),
                }));
            } else {
                println!(
                    "{}: ok ({} voxels in {} shards, {} bytes)",
                    volume_dir.display(),
                    v.voxel_count(),
                    v.shards().len(),
                    v.mapped_bytes()
                );
            }
            Ok(())
        }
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
fn peak_rss_bytes() -> Option<u64> {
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

fn serve(
    data: &Path,
    addr: SocketAddr,
    rescan_secs: u64,
    ready: impl FnOnce(SocketAddr),
) -> Result<()> {
    let catalog = Arc::new(Catalog::new(data));
    let loaded = catalog
        .refresh()
        .with_context(|| format!("cannot read {}", catalog.scenes_dir().display()))?;
    tracing::info!(scenes = loaded, data = %data.display(), "catalog ready");
    let options = ServeOptions {
        addr,
        rescan: (rescan_secs > 0).then(|| Duration::from_secs(rescan_secs)),
    };
    runtime()?.block_on(api::serve(
        catalog,
        options,
        api::shutdown_signal(),
        |local| {
            tracing::info!(addr = %local, "serving lesv.v1.SceneQuery");
            // One machine-readable line on stdout, for scripts that start a server on port 0.
            println!("lesv: listening on {local}");
            ready(local);
        },
    ))
}

fn fuse(args: FuseArgs) -> Result<()> {
    let scene = scene_io::read_scene(&args.scene_dir)?;
    let options = FusionOptions {
        voxel_size: args.voxel_size,
        beta: args.beta,
        depth_weight: !args.no_depth_weight,
        batch_voxels: args.batch_voxels,
        embedding_space: args.embedding_space,
        replace: args.force,
        ..Default::default()
    };
    let progress = Progress::new();
    let report = fusion::fuse(
        &scene,
        &args.data.join("scenes"),
        &args.scene_id,
        &options,
        &|p| progress.update(p.stage, p.done, p.total),
    )?;
    progress.finish();
    if args.json {
        print_json(&report);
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

async fn transfer(args: TransferArgs) -> Result<()> {
    let points = scene_io::read_points(&args.points)?;
    let labels = match (&args.label_embeddings, &args.labels) {
        (Some(path), _) => {
            let (count, dim, data) = scene_io::read_matrix(path)?;
            lesv_client::Labels::new(count, dim, data)?
        }
        (None, Some(_)) => bail!(
            "text labels (--labels) need the server's text tower, which this build does not have yet; pass --label-embeddings E.npy"
        ),
        (None, None) => bail!("give the labels: --label-embeddings E.npy (a float (C, D) matrix)"),
    };
    let mut client = lesv_client::Client::connect(&args.server.server).await?;
    let progress = Progress::new();
    let options = lesv_client::TransferOptions {
        k: args.k,
        sigma: args.sigma,
        return_features: args.features_out.is_some(),
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let out = client
        .transfer_points_with_progress(&args.scene, &points, &labels, options, |done, total| {
            progress.update("transferring", done as u64, total as u64)
        })
        .await?;
    progress.finish();
    let seconds = started.elapsed().as_secs_f64();
    npy::write_i32(&args.out, &[out.labels.len()], &out.labels)?;
    if let Some(path) = &args.scores_out {
        npy::write_f32(path, &[out.scores.len()], &out.scores)?;
    }
    if let Some(path) = &args.features_out {
        let dim = if out.labels.is_empty() {
            0
        } else {
            out.features.len() / out.labels.len()
        };
        npy::write_f32(path, &[out.labels.len(), dim], &out.features)?;
    }
    let mut counts = vec![0u64; labels.count()];
    let mut unlabelled = 0u64;
    for &l in &out.labels {
        if l >= 0 {
            counts[l as usize] += 1
        } else {
            unlabelled += 1
        }
    }
    if args.server.json {
        print_json(&serde_json::json!({
            "scene": args.scene, "points": points.len(), "out": args.out.display().to_string(),
            "label_counts": counts, "unlabelled": unlabelled, "seconds": seconds,
        }));
    } else {
        println!(
            "labelled {} points in {seconds:.2} s -> {} ({unlabelled} out of reach)",
            points.len(),
            args.out.display()
        );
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
    let (mean, per_class) = synthetic::mean_iou(&pred, &gt, names.len());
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

fn demo(args: DemoArgs) -> Result<()> {
    let scene_dir = args.dir.join("scene");
    let data = args.dir.join("data");
    println!(
        "1/3  building a synthetic room in {} (seed {}) ...",
        scene_dir.display(),
        args.seed
    );
    let summary = synthetic::generate(
        &scene_dir,
        &SyntheticOptions {
            seed: args.seed,
            ..Default::default()
        },
    )?;
    println!(
        "     {} frames, {} classes, {} ground-truth points",
        summary.frames,
        summary.classes.len(),
        summary.gt_points
    );
    println!(
        "2/3  fusing it into {} ...",
        data.join("scenes/demo").display()
    );
    let scene = scene_io::read_scene(&scene_dir)?;
    let progress = Progress::new();
    let options = FusionOptions {
        replace: true,
        ..Default::default()
    };
    let report = fusion::fuse(&scene, &data.join("scenes"), "demo", &options, &|p| {
        progress.update(p.stage, p.done, p.total)
    })?;
    progress.finish();
    println!(
        "     {} voxels of {} m in {:.2} s",
        report.voxel_count, report.voxel_size, report.seconds
    );
    // Self-check in process: label the ground-truth points and score them.
    let index =
        lesv_server::query::SceneIndex::build(volume::Volume::open(&data.join("scenes/demo"))?);
    let points: Vec<[f32; 3]> = scene_io::read_points(&scene_dir.join("gt/points.npy"))?;
    let (c, d, e) = scene_io::read_matrix(&scene_dir.join("gt/label_embeddings.npy"))?;
    let labels = lesv_server::query::LabelMatrix::new(c, d, e)?;
    let result = index.transfer(&points, &labels, index.params(0, 0.0, 0.0)?, false)?;
    let (_, truth) = npy::read_i32(&scene_dir.join("gt/labels.npy"))?;
    let (miou, _) = synthetic::mean_iou(&result.labels, &truth, summary.classes.len());
    println!(
        "     point-transfer mIoU on the ground truth: {:.1}",
        miou * 100.0
    );
    if args.no_serve {
        return Ok(());
    }
    println!("3/3  serving on {} (Ctrl-C stops)", args.addr);
    let (dir, addr) = (args.dir.clone(), args.addr);
    serve(&data, args.addr, 2, move |_| {
        let gt = dir.join("scene/gt");
        println!();
        println!("Try, from another terminal:");
        println!("  grpcurl -plaintext {addr} list");
        println!("  grpcurl -plaintext {addr} grpc.health.v1.Health/Check");
        println!(
            "  grpcurl -plaintext -d '{{\"scene_id\":\"demo\"}}' {addr} lesv.v1.SceneQuery/GetScene"
        );
        println!("  cargo run --release -- scenes --server http://{addr}");
        println!(
            "  cargo run --release -- transfer --server http://{addr} --scene demo --points {} --label-embeddings {} --out pred.npy",
            gt.join("points.npy").display(),
            gt.join("label_embeddings.npy").display()
        );
        println!(
            "  cargo run --release -- miou pred.npy {} --classes \"{}\"",
            gt.join("labels.npy").display(),
            synthetic::CLASS_NAMES.join(",")
        );
        println!();
    })
}
