//! The client verbs that ask a server about a scene: `query`, `mask`, `encode`,
//! `transfer`; and the text-tower flags shared with `serve` and `demo`.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use lesv_client::{Client, MaskOptions, Query, ScoreMode, SimilarityOptions, Voxels};
use lesv_models::text::{self, TextTower};
use lesv_scene::{self as scene_io, npy, ply};

use super::progress::Progress;
use super::{ServerArgs, print_json};

/// Where the text tower and ONNX Runtime are.
#[derive(Args, Clone, Debug, Default)]
pub struct TextModelArgs {
    /// Text tower directory (text.onnx, tokenizer.json, text_tower.json); enables text
    /// queries. See deploy/models/README.md.
    #[arg(long, env = "LESV_TEXT_MODEL")]
    pub text_model: Option<PathBuf>,
    /// ONNX Runtime shared library (default: ORT_DYLIB_PATH, the model directory,
    /// .tools/lib/libonnxruntime.so, then the system's libonnxruntime.so.1).
    #[arg(long, env = "LESV_ONNXRUNTIME")]
    pub onnxruntime: Option<PathBuf>,
    /// Text embeddings kept in the cache.
    #[arg(long, default_value_t = text::DEFAULT_CACHE_ENTRIES)]
    pub text_cache: usize,
}

impl TextModelArgs {
    /// The tower, when `--text-model` is given; a clear error when it cannot load.
    pub fn load(&self) -> Result<Option<Arc<TextTower>>> {
        let Some(dir) = &self.text_model else {
            return Ok(None);
        };
        let runtime = text::find_runtime(self.onnxruntime.as_deref(), dir);
        let tower = TextTower::load(dir, &runtime, self.text_cache)
            .with_context(|| format!("cannot load the text tower in {}", dir.display()))?;
        tracing::info!(
            model = %dir.display(), runtime = %runtime.display(),
            space = tower.embedding_space(), dim = tower.embedding_dim(), "text tower loaded"
        );
        Ok(Some(Arc::new(tower)))
    }
}

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum Mode {
    Cosine,
    Normalized,
    Relevancy,
}

impl Mode {
    pub(super) fn to_pb(mode: Option<Mode>) -> ScoreMode {
        match mode {
            None => ScoreMode::Unspecified,
            Some(Mode::Cosine) => ScoreMode::Cosine,
            Some(Mode::Normalized) => ScoreMode::Normalized,
            Some(Mode::Relevancy) => ScoreMode::Relevancy,
        }
    }
}

/// The query of `query` and `mask`: text, or one row of an embedding matrix.
#[derive(Args, Debug)]
pub struct QueryInputArgs {
    /// The scene to ask about.
    #[arg(long)]
    scene: String,
    /// What to look for, in words (needs the server's text tower).
    #[arg(
        long,
        required_unless_present = "embedding",
        conflicts_with = "embedding"
    )]
    text: Option<String>,
    /// Or a query embedding: float (D,) or (C, D) .npy (with --row).
    #[arg(long)]
    embedding: Option<PathBuf>,
    /// Row of --embedding to use.
    #[arg(long, default_value_t = 0)]
    row: usize,
    /// Score mode (default: cosine for query, normalized for mask).
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Relevancy negatives, comma-separated (default: object, things, stuff, texture).
    #[arg(long, value_delimiter = ',')]
    negatives: Vec<String>,
    /// Deadline for the call, seconds.
    #[arg(long)]
    timeout: Option<f64>,
    /// Write the returned voxels as a coloured point cloud (colour = score).
    #[arg(long)]
    ply: Option<PathBuf>,
}

impl QueryInputArgs {
    fn query(&self) -> Result<Query> {
        read_query(self.text.as_deref(), self.embedding.as_deref(), self.row)?
            .context("give --text or --embedding")
    }

    fn negatives(&self) -> Vec<Query> {
        negatives(&self.negatives)
    }

    async fn client(&self, server: &ServerArgs) -> Result<Client> {
        client_with_timeout(&server.server, self.timeout).await
    }
}

#[derive(Args, Debug)]
pub struct QueryArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[command(flatten)]
    input: QueryInputArgs,
    /// Return the k best voxels (default 10 unless --min-score or --all).
    #[arg(long)]
    top_k: Option<u32>,
    /// Return the voxels scoring at least this.
    #[arg(long)]
    min_score: Option<f32>,
    /// Return every voxel of the scene.
    #[arg(long, conflicts_with_all = ["top_k", "min_score"])]
    all: bool,
    /// Write the scores as float32 (N,) and the voxel centres as float32 (N, 3) .npy:
    /// OUT.scores.npy and OUT.centres.npy.
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args, Debug)]
pub struct MaskArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[command(flatten)]
    input: QueryInputArgs,
    /// Voxels scoring at least this are in the mask (default: the server's for the mode).
    #[arg(long)]
    threshold: Option<f32>,
}

#[derive(Args, Debug)]
pub struct EncodeArgs {
    /// Texts to encode.
    #[arg(required = true)]
    texts: Vec<String>,
    /// Ask this server's tower (default), or encode locally with --text-model.
    #[arg(long, env = "LESV_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    #[command(flatten)]
    model: TextModelArgs,
    /// Write float32 (C, D) embeddings (e.g. for `transfer --label-embeddings`).
    #[arg(long)]
    out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

/// A client of `server` whose calls carry `--timeout` seconds as their deadline.
pub(super) async fn client_with_timeout(server: &str, timeout: Option<f64>) -> Result<Client> {
    let client = super::connect(server).await?;
    Ok(match timeout {
        Some(t) if t > 0.0 && t.is_finite() => {
            client.with_timeout(std::time::Duration::from_secs_f64(t))
        }
        Some(t) => bail!("--timeout {t} must be a positive number of seconds"),
        None => client,
    })
}

/// A query from `--text`, or row `row` of the `--embedding` matrix; `None` without either.
pub(super) fn read_query(
    text: Option<&str>,
    embedding: Option<&Path>,
    row: usize,
) -> Result<Option<Query>> {
    if let Some(text) = text {
        return Ok(Some(Query::Text(text.into())));
    }
    let Some(path) = embedding else {
        return Ok(None);
    };
    let (rows, dim, data) = scene_io::read_matrix(path)?;
    if row >= rows {
        bail!(
            "{} has {rows} rows; --row {row} is out of range",
            path.display()
        );
    }
    Ok(Some(Query::Embedding(
        data[row * dim..(row + 1) * dim].to_vec(),
    )))
}

/// `--negatives a,b` as text queries (blank entries skipped).
pub(super) fn negatives(list: &[String]) -> Vec<Query> {
    list.iter()
        .filter(|n| !n.trim().is_empty())
        .map(|n| Query::Text(n.trim().into()))
        .collect()
}

fn write_voxel_ply(path: &Path, voxels: &Voxels) -> Result<()> {
    let (lo, hi) = voxels
        .scores
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let colours: Vec<[u8; 3]> = voxels
        .scores
        .iter()
        .map(|&s| lesv_render::ramp(s, lo, hi))
        .collect();
    ply::write_coloured_points(path, &voxels.centres, &colours)?;
    Ok(())
}

fn voxel_json(voxels: &Voxels, limit: usize) -> Vec<serde_json::Value> {
    (0..voxels.len().min(limit))
        .map(|i| {
            serde_json::json!({
                "id": voxels.ids[i], "centre": voxels.centres[i], "size": voxels.sizes[i], "score": voxels.scores[i],
            })
        })
        .collect()
}

fn describe(q: &Query) -> String {
    match q {
        Query::Text(t) => format!("{t:?}"),
        Query::Embedding(e) => format!("a {}-dim embedding", e.len()),
    }
}

pub async fn query(args: QueryArgs) -> Result<()> {
    let input = &args.input;
    let query = input.query()?;
    let top_k = match (args.top_k, args.min_score, args.all) {
        (None, None, false) => Some(10),
        (k, _, _) => k,
    };
    let options = SimilarityOptions {
        mode: Mode::to_pb(input.mode),
        negatives: input.negatives(),
        top_k,
        min_score: args.min_score,
        chunk_voxels: 0,
    };
    let mut client = input.client(&args.server).await?;
    let started = std::time::Instant::now();
    let answer = client.similarity(&input.scene, &query, &options).await?;
    let seconds = started.elapsed().as_secs_f64();
    let voxels = &answer.voxels;
    if let Some(path) = &input.ply {
        write_voxel_ply(path, voxels)?;
    }
    if let Some(out) = &args.out {
        let base = out.with_extension("");
        npy::write_f32(
            &base.with_extension("scores.npy"),
            &[voxels.len()],
            &voxels.scores,
        )?;
        npy::write_f32(
            &base.with_extension("centres.npy"),
            &[voxels.len(), 3],
            voxels.centres.as_flattened(),
        )?;
    }
    let mode = answer.mode.as_str_name().to_lowercase();
    if args.server.json {
        print_json(&serde_json::json!({
            "scene": input.scene, "mode": mode, "returned": voxels.len(),
            "scene_voxels": answer.scene_voxels, "seconds": seconds,
            "voxels": voxel_json(voxels, if args.all || args.out.is_some() { 100 } else { usize::MAX }),
        }));
    } else {
        println!(
            "{} of {} voxels of scene {} for {} ({mode}) in {:.3} s",
            voxels.len(),
            answer.scene_voxels,
            input.scene,
            describe(&query),
            seconds
        );
        for i in 0..voxels.len().min(20) {
            let [x, y, z] = voxels.centres[i];
            println!(
                "  {:>8.4}  at ({x:7.3}, {y:7.3}, {z:7.3})  size {:.3}",
                voxels.scores[i], voxels.sizes[i]
            );
        }
        if voxels.len() > 20 {
            println!("  ... {} more", voxels.len() - 20);
        }
    }
    Ok(())
}

pub async fn mask(args: MaskArgs) -> Result<()> {
    let input = &args.input;
    let query = input.query()?;
    let options = MaskOptions {
        mode: Mode::to_pb(input.mode),
        negatives: input.negatives(),
        threshold: args.threshold,
        chunk_voxels: 0,
    };
    let mut client = input.client(&args.server).await?;
    let answer = client.mask(&input.scene, &query, &options).await?;
    let stats = &answer.stats;
    if let Some(path) = &input.ply {
        write_voxel_ply(path, &answer.voxels)?;
    }
    let mode = stats.mode().as_str_name().to_lowercase();
    if args.server.json {
        print_json(&serde_json::json!({
            "scene": input.scene, "mode": mode, "threshold": stats.threshold, "count": stats.count,
            "scene_voxels": stats.scene_voxels, "bounds": stats.bounds,
            "min_score": stats.min_score, "max_score": stats.max_score, "mean_score": stats.mean_score,
            "scene_min_score": stats.scene_min_score, "scene_max_score": stats.scene_max_score,
            "ply": input.ply.as_ref().map(|p| p.display().to_string()),
        }));
    } else {
        println!(
            "{} of {} voxels of scene {} match {} ({mode} >= {})",
            stats.count,
            stats.scene_voxels,
            input.scene,
            describe(&query),
            stats.threshold
        );
        if stats.count > 0 {
            let b = &stats.bounds;
            println!(
                "  bounds  ({:.3}, {:.3}, {:.3}) .. ({:.3}, {:.3}, {:.3})",
                b[0], b[1], b[2], b[3], b[4], b[5]
            );
            println!(
                "  scores  min {:.4}  mean {:.4}  max {:.4}  (scene {:.4} .. {:.4})",
                stats.min_score,
                stats.mean_score,
                stats.max_score,
                stats.scene_min_score,
                stats.scene_max_score
            );
        }
        if let Some(path) = &input.ply {
            println!(
                "  wrote {} points to {}",
                answer.voxels.len(),
                path.display()
            );
        }
    }
    Ok(())
}

pub async fn encode(args: EncodeArgs) -> Result<()> {
    let (rows, dim, space) = match args.model.load()? {
        Some(tower) => {
            let rows = tower.encode(&args.texts)?;
            (
                rows,
                tower.embedding_dim(),
                tower.embedding_space().to_string(),
            )
        }
        None => {
            let mut client = super::connect(&args.server).await?;
            let answer = client.encode_text(&args.texts).await?;
            let rows = answer
                .embeddings
                .iter()
                .flat_map(|e| e.values.iter().copied())
                .collect();
            (rows, answer.dim as usize, answer.embedding_space)
        }
    };
    if let Some(out) = &args.out {
        npy::write_f32(out, &[args.texts.len(), dim], &rows)?;
    }
    if args.json {
        let embeddings: Vec<_> = args
            .texts
            .iter()
            .zip(rows.chunks_exact(dim))
            .map(|(t, r)| serde_json::json!({ "text": t, "embedding": r }))
            .collect();
        print_json(
            &serde_json::json!({ "embedding_space": space, "dim": dim, "embeddings": embeddings }),
        );
    } else {
        println!(
            "{} texts -> {dim}-dim embeddings of space {space}",
            args.texts.len()
        );
        if let Some(out) = &args.out {
            println!("  wrote {}", out.display());
        }
    }
    Ok(())
}

#[derive(Args)]
pub struct TransferArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[arg(long)]
    scene: String,
    /// Points: float (N, 3) .npy, or .ply vertices.
    #[arg(long)]
    points: PathBuf,
    #[command(flatten)]
    labels: LabelArgs,
    /// Output: int32 (N,) row indices of the labels (-1: no voxel within a
    /// --max-distance given; without one, a point beyond reach takes its nearest voxel's).
    #[arg(long)]
    out: PathBuf,
    /// Also write float32 (N,) cosine scores here.
    #[arg(long)]
    scores_out: Option<PathBuf>,
    /// Also write float32 (N, D) interpolated features here.
    #[arg(long)]
    features_out: Option<PathBuf>,
    /// Also write float32 (N,) distances here: each point's to its nearest voxel's cube,
    /// metres (0 inside one).
    #[arg(long)]
    distances_out: Option<PathBuf>,
    /// Neighbours per point (0: the server's default, 8).
    #[arg(long, default_value_t = 0)]
    k: u32,
    /// Gaussian scale of the neighbour weights, metres (0: the finest voxel size).
    #[arg(long, default_value_t = 0.0)]
    sigma: f32,
    /// Hard reach, metres: a point with no voxel this near gets -1 (0: 4 sigma, beyond
    /// which a point takes its nearest voxel's label).
    #[arg(long, default_value_t = 0.0)]
    max_distance: f32,
}

fn prompts(list: &str) -> Vec<String> {
    list.split(',')
        .map(|s| s.trim().to_string())
        .filter(|s| !s.is_empty())
        .collect()
}

/// A label set on the command line: embeddings, or prompts (a list or a file).
#[derive(Args, Debug, Default)]
pub struct LabelArgs {
    /// Label embeddings: float (C, D) .npy.
    #[arg(long, conflicts_with_all = ["labels", "labels_file"])]
    pub label_embeddings: Option<PathBuf>,
    /// Label prompts, comma-separated (encoded by the server's text tower).
    #[arg(long, conflicts_with = "labels_file")]
    pub labels: Option<String>,
    /// Label prompts, one per line (blank lines and lines starting with # are skipped).
    #[arg(long)]
    pub labels_file: Option<PathBuf>,
}

impl LabelArgs {
    /// The label set and its prompts (`None` without any of the three flags).
    pub fn read(&self) -> Result<Option<(lesv_client::Labels, Option<Vec<String>>)>> {
        read_labels(
            self.label_embeddings.as_deref(),
            self.labels.as_deref(),
            self.labels_file.as_deref(),
        )
    }
}

/// An optional query on the command line: text, or one row of an embedding matrix.
#[derive(Args, Debug, Default)]
pub struct QuerySourceArgs {
    /// Query this text (encoded by a text tower) ...
    #[arg(long, conflicts_with = "embedding")]
    pub text: Option<String>,
    /// ... or row --row of this float (C, D) or (D,) .npy embedding.
    #[arg(long)]
    pub embedding: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub row: usize,
}

impl QuerySourceArgs {
    pub fn read(&self) -> Result<Option<Query>> {
        read_query(self.text.as_deref(), self.embedding.as_deref(), self.row)
    }
}

/// A label set from the CLI's three forms (embeddings, a comma list of prompts, or a
/// file of prompts), with the prompts as names; `None` when none is given.
pub(super) fn read_labels(
    embeddings: Option<&Path>,
    list: Option<&str>,
    file: Option<&Path>,
) -> Result<Option<(lesv_client::Labels, Option<Vec<String>>)>> {
    Ok(Some(match (embeddings, list, file) {
        (Some(path), _, _) => {
            let (count, dim, data) = scene_io::read_matrix(path)?;
            (lesv_client::Labels::new(count, dim, data)?, None)
        }
        (None, Some(list), _) => {
            let names = prompts(list);
            (lesv_client::Labels::texts(names.clone())?, Some(names))
        }
        (None, None, Some(path)) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("cannot read {}", path.display()))?;
            let names: Vec<String> = text
                .lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .map(String::from)
                .collect();
            if names.is_empty() {
                bail!("{} holds no label prompts", path.display());
            }
            (lesv_client::Labels::texts(names.clone())?, Some(names))
        }
        (None, None, None) => return Ok(None),
    }))
}

pub async fn transfer(args: TransferArgs) -> Result<()> {
    let points = scene_io::read_points(&args.points)?;
    let (labels, names) = args.labels.read()?.context(
        "give the labels: --label-embeddings E.npy (a float (C, D) matrix), --labels \"a,b,c\" or --labels-file F",
    )?;
    let mut client = super::connect(&args.server.server).await?;
    let progress = Progress::new();
    let options = lesv_client::TransferOptions {
        k: args.k,
        sigma: args.sigma,
        max_distance: args.max_distance,
        return_features: args.features_out.is_some(),
        ..Default::default()
    };
    let started = std::time::Instant::now();
    let out = client
        .transfer_points_with_progress(&args.scene, &points, &labels, options, |done, total| {
            progress.update("transferring", "transferring", done as u64, total as u64)
        })
        .await?;
    progress.finish();
    let seconds = started.elapsed().as_secs_f64();
    npy::write_i32(&args.out, &[out.labels.len()], &out.labels)?;
    if let Some(path) = &args.scores_out {
        npy::write_f32(path, &[out.scores.len()], &out.scores)?;
    }
    if let Some(path) = &args.distances_out {
        if out.distances.len() != out.labels.len() {
            anyhow::bail!("the server sent no distances (it is older than lesv 0.3)");
        }
        npy::write_f32(path, &[out.distances.len()], &out.distances)?;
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
            "labels": names, "label_counts": counts, "unlabelled": unlabelled, "seconds": seconds,
        }));
    } else {
        println!(
            "labelled {} points in {seconds:.2} s -> {} ({unlabelled} out of reach)",
            points.len(),
            args.out.display()
        );
        if let Some(names) = names {
            for (name, count) in names.iter().zip(&counts) {
                println!("  {name:>16}  {count}");
            }
        }
    }
    Ok(())
}
