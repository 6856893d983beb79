//! `lesv edit`: a new version of a scene in which the voxels a query selects (as Mask
//! selects them) are recoloured or removed, published atomically in the data directory
//! (a running server picks it up at its next rescan).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, ValueEnum};
use lesv_query::{self as query, Budget, QueryInput, ScoreMode, Selection};
use lesv_volume::{self as volume, VoxelEdit};

use super::print_json;
use super::query::{QuerySourceArgs, TextModelArgs};

#[derive(Clone, Copy, Debug, ValueEnum)]
pub enum EditMode {
    Cosine,
    Normalized,
    Relevancy,
}

#[derive(Args)]
pub struct EditArgs {
    /// Data directory holding the scene (DATA_DIR/scenes/ID).
    #[arg(long)]
    data: PathBuf,
    #[arg(long)]
    scene: String,
    /// Select the voxels matching a query (--text is encoded by --text-model, or by the
    /// text tower of the server at --server).
    #[command(flatten)]
    query: QuerySourceArgs,
    /// Score mode (default normalized, as Mask).
    #[arg(long, value_enum)]
    mode: Option<EditMode>,
    /// Voxels scoring at least this are edited (default: Mask's for the mode).
    #[arg(long)]
    threshold: Option<f32>,
    /// Recolour the selected voxels (R,G,B, 0-255) ...
    #[arg(
        long,
        value_delimiter = ',',
        required_unless_present = "delete",
        conflicts_with = "delete"
    )]
    recolor: Option<Vec<u8>>,
    /// ... or remove them.
    #[arg(long)]
    delete: bool,
    /// Write the edit as this scene instead of replacing --scene.
    #[arg(long = "as")]
    as_scene: Option<String>,
    /// Encode --text with this server's text tower (when no --text-model is given).
    #[arg(long, env = "LESV_SERVER")]
    server: Option<String>,
    #[command(flatten)]
    model: TextModelArgs,
    #[arg(long)]
    json: bool,
}

/// The query as an embedding: `--embedding`, or `--text` through the local tower or the
/// server's (whose embedding space must be the scene's).
async fn embedding(args: &EditArgs, index: &query::SceneIndex) -> Result<Vec<f32>> {
    let text = match args.query.read()? {
        Some(lesv_client::Query::Embedding(e)) => {
            return Ok(query::query_embedding(
                index,
                None,
                QueryInput::Embedding(&e),
            )?);
        }
        Some(lesv_client::Query::Text(text)) => text,
        None => bail!("give --text or --embedding"),
    };
    let text = text.as_str();
    if let Some(tower) = args.model.load()? {
        return Ok(query::query_embedding(
            index,
            Some(&tower),
            QueryInput::Text(text),
        )?);
    }
    let Some(server) = &args.server else {
        bail!("--text needs a text tower: --text-model DIR, or --server URL to use the server's");
    };
    let mut client = super::connect(server).await?;
    let answer = client.encode_text(&[text.to_string()]).await?;
    let space = &index.volume().manifest().embedding_space;
    if &answer.embedding_space != space {
        bail!(
            "the server's text tower encodes into {:?}, but scene {} was fused in {space:?}",
            answer.embedding_space,
            args.scene
        );
    }
    let values = &answer
        .embeddings
        .first()
        .context("no embedding came back")?
        .values;
    Ok(query::query_embedding(
        index,
        None,
        QueryInput::Embedding(values),
    )?)
}

pub async fn edit(args: EditArgs) -> Result<()> {
    let scenes = args.data.join("scenes");
    let dir = scenes.join(&args.scene);
    let volume = volume::Volume::open(&dir)
        .with_context(|| format!("cannot open scene {} in {}", args.scene, scenes.display()))?;
    let index = query::SceneIndex::build(volume);
    let query = embedding(&args, &index).await?;
    let mode = match args.mode.unwrap_or(EditMode::Normalized) {
        EditMode::Cosine => ScoreMode::Cosine,
        EditMode::Normalized => ScoreMode::Normalized,
        EditMode::Relevancy => {
            let tower = args.model.load()?;
            ScoreMode::Relevancy {
                negatives: query::relevancy_negatives(&index, tower.as_deref(), &[])?,
            }
        }
    };
    let threshold = args
        .threshold
        .unwrap_or_else(|| query::default_mask_threshold(&mode));
    let (lo, hi) = mode.range();
    if !(threshold.is_finite() && (lo..=hi).contains(&threshold)) {
        bail!(
            "--threshold {threshold} is outside the {} range [{lo}, {hi}]",
            mode.name()
        );
    }
    let ranked = query::search(
        &index,
        &query,
        &mode,
        Selection::min_score(threshold),
        &Budget::unlimited(),
    )?;
    let mut selected = vec![false; index.volume().voxel_count()];
    for &v in &ranked.voxels {
        selected[v] = true;
    }
    let action = match args.recolor.as_deref() {
        Some(&[r, g, b]) => VoxelEdit::Recolour([r, g, b]),
        Some(other) => bail!("--recolor takes R,G,B (three numbers 0-255), not {other:?}"),
        None => VoxelEdit::Remove,
    };
    let target = args.as_scene.clone().unwrap_or_else(|| args.scene.clone());
    let note = serde_json::json!({
        "text": args.query.text, "embedding": args.query.embedding.as_ref().map(|p| p.display().to_string()),
        "mode": mode.name(), "threshold": threshold, "selected": ranked.voxels.len(),
        "action": match action { VoxelEdit::Recolour(rgb) => format!("recolour {rgb:?}"), _ => "remove".into() },
        "from": args.scene,
    });
    let (manifest, counts) = volume::write_edited(index.volume(), &scenes, &target, note, |v| {
        if selected[v] { action } else { VoxelEdit::Keep }
    })?;
    if args.json {
        print_json(&serde_json::json!({
            "scene": target, "selected": ranked.voxels.len(), "removed": counts.removed,
            "recoloured": counts.recoloured, "voxels": manifest.voxel_count, "threshold": threshold,
        }));
    } else {
        println!(
            "{}: {} of {} voxels selected (score >= {threshold} in {}); {} removed, {} recoloured; {} voxels now",
            target,
            ranked.voxels.len(),
            index.volume().voxel_count(),
            mode.name(),
            counts.removed,
            counts.recoloured,
            manifest.voxel_count
        );
    }
    Ok(())
}
