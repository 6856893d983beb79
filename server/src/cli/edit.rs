//! `lesv edit`: a new version of a scene in which the voxels a query selects (as Mask
//! selects them) are recoloured or removed, published atomically in the data directory
//! (a running server picks it up at its next rescan).

use anyhow::{Context, Result, bail};
use clap::Args;
use lesv_query::{self as query, Budget, Selection};
use lesv_volume::{self as volume, VoxelEdit};

use super::local::{LocalMode, LocalSceneArgs};
use super::print_json;
use super::query::QuerySourceArgs;

#[derive(Args)]
pub struct EditArgs {
    #[command(flatten)]
    scene: LocalSceneArgs,
    /// Select the voxels matching a query (--text is encoded by --text-model, or by the
    /// text tower of the server at --server).
    #[command(flatten)]
    query: QuerySourceArgs,
    /// Score mode (default normalized, as Mask).
    #[arg(long, value_enum)]
    mode: Option<LocalMode>,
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
    #[arg(long)]
    json: bool,
}

pub async fn edit(args: EditArgs) -> Result<()> {
    let index = args.scene.open()?;
    let scenes = args.scene.data.join("scenes");
    let query = args
        .scene
        .query_embedding(&args.query, &index)
        .await?
        .context("give --text or --embedding")?;
    let mode = args
        .mode
        .unwrap_or(LocalMode::Normalized)
        .resolve(&index, &args.scene.model)?;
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
    let target = args
        .as_scene
        .clone()
        .unwrap_or_else(|| args.scene.scene.clone());
    let note = serde_json::json!({
        "text": args.query.text, "embedding": args.query.embedding.as_ref().map(|p| p.display().to_string()),
        "mode": mode.name(), "threshold": threshold, "selected": ranked.voxels.len(),
        "action": match action { VoxelEdit::Recolour(rgb) => format!("recolour {rgb:?}"), _ => "remove".into() },
        "from": args.scene.scene,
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
