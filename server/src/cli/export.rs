//! `lesv export`: a scene's voxels, and optionally its surface, as files other tools open:
//! binary PLY (MeshLab, CloudCompare, Open3D read its vertex properties) or numpy's `.npz`.
//! Each voxel carries its colour and edge length, and, when asked, a query's score and
//! the label a label set gives it (as `Render` labels voxels: the best row of the set).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use lesv_query::{self as query, Budget, LabelMatrix, SceneIndex};
use lesv_scene::npy::{self, NpzWriter};
use lesv_scene::ply::{self, PlyColumn};

use super::local::{LocalMode, LocalSceneArgs};
use super::print_json;
use super::query::{LabelArgs, QuerySourceArgs};

#[derive(Args)]
pub struct ExportArgs {
    #[command(flatten)]
    scene: LocalSceneArgs,
    /// Give every voxel a `score` against this query (--text is encoded by --text-model,
    /// or by the text tower of the server at --server).
    #[command(flatten)]
    query: QuerySourceArgs,
    /// Score mode (default cosine, as Similarity).
    #[arg(long, value_enum)]
    mode: Option<LocalMode>,
    /// Export only the voxels scoring at least this (needs a query).
    #[arg(long)]
    min_score: Option<f32>,
    /// Give every voxel a `label`: the row of this label set nearest its feature.
    #[command(flatten)]
    labels: LabelArgs,
    /// Also write the exported voxels' labels here: int32 (N,) .npy, rows of the label set.
    #[arg(long)]
    labels_out: Option<PathBuf>,
    /// Output: FILE.ply (vertices at voxel centres with red/green/blue, size, tsdf, score,
    /// label) or FILE.npz (ids, centres, sizes, colours, tsdf, scores, labels).
    #[arg(long)]
    out: PathBuf,
    /// Also write the scene's surface (the mesh fusion kept with the volume) as a PLY,
    /// each vertex with the colour, score and label of its nearest voxel.
    #[arg(long)]
    mesh_out: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Clone, Copy, PartialEq)]
enum Format {
    Ply,
    Npz,
}

fn format_of(path: &Path) -> Result<Format> {
    match path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
    {
        Some(e) if e == "ply" => Ok(Format::Ply),
        Some(e) if e == "npz" => Ok(Format::Npz),
        _ => bail!("--out {}: give a .ply or an .npz file", path.display()),
    }
}

/// Every voxel's columns, in volume (Morton) order.
struct VoxelTable {
    ids: Vec<u64>,
    centres: Vec<[f32; 3]>,
    sizes: Vec<f32>,
    colours: Vec<[u8; 3]>,
    /// The fused TSDF at the centre, in truncation units (NaN where unknown).
    tsdf: Vec<f32>,
}

fn voxel_table(index: &SceneIndex) -> VoxelTable {
    let volume = index.volume();
    // Ids, centres and sizes as the Similarity RPC computes them, so the two agree.
    let every: Vec<usize> = (0..volume.voxel_count()).collect();
    let (ids, centres, sizes) = query::voxel_rows(index, &every);
    let (mut colours, mut tsdf) = (Vec::with_capacity(ids.len()), Vec::with_capacity(ids.len()));
    for shard in volume.shards() {
        colours.extend(shard.colour().iter().map(|&[r, g, b, _]| [r, g, b]));
        tsdf.extend_from_slice(shard.geometry());
    }
    VoxelTable {
        ids,
        centres,
        sizes,
        colours,
        tsdf,
    }
}

/// The label set of `--label-embeddings` / `--labels` / `--labels-file`, and its names.
async fn label_matrix(
    args: &ExportArgs,
    index: &SceneIndex,
) -> Result<Option<(LabelMatrix, Option<Vec<String>>)>> {
    let Some((labels, names)) = args.labels.read()? else {
        return Ok(None);
    };
    let matrix = match (labels.embeddings(), &names) {
        (Some((count, dim, data)), _) => LabelMatrix::new(count, dim, data.to_vec())?,
        (None, Some(names)) => {
            let rows = args.scene.text_rows(names, index).await?;
            LabelMatrix::new(names.len(), index.volume().feature_dim(), rows)?
        }
        (None, None) => unreachable!("prompts always come with their names"),
    };
    Ok(Some((matrix, names)))
}

pub async fn export(args: ExportArgs) -> Result<()> {
    let format = format_of(&args.out)?;
    let index = args.scene.open()?;
    let scene = &args.scene.scene;
    let budget = Budget::unlimited();
    let embedding = args.scene.query_embedding(&args.query, &index).await?;
    let scores = match &embedding {
        Some(q) => {
            let mode = args
                .mode
                .unwrap_or(LocalMode::Cosine)
                .resolve(&index, &args.scene.model)?;
            if let Some(min) = args.min_score {
                let (lo, hi) = mode.range();
                if !(min.is_finite() && (lo..=hi).contains(&min)) {
                    bail!(
                        "--min-score {min} is outside the {} range [{lo}, {hi}]",
                        mode.name()
                    );
                }
            }
            Some(query::scores(&index, q, &mode, &budget)?)
        }
        None if args.min_score.is_some() => bail!("--min-score needs --text or --embedding"),
        None => None,
    };
    let label_set = label_matrix(&args, &index).await?;
    if args.labels_out.is_some() && label_set.is_none() {
        bail!("--labels-out needs a label set: --label-embeddings, --labels or --labels-file");
    }
    let labels = match &label_set {
        Some((matrix, _)) => Some(index.voxel_labels(matrix, &budget)?),
        None => None,
    };

    let table = voxel_table(&index);
    let keep: Vec<usize> = match (&scores, args.min_score) {
        (Some(s), Some(min)) => (0..s.len()).filter(|&v| s[v] >= min).collect(),
        _ => (0..table.ids.len()).collect(),
    };
    let pick = |column: &[f32]| keep.iter().map(|&v| column[v]).collect::<Vec<f32>>();
    let centres: Vec<[f32; 3]> = keep.iter().map(|&v| table.centres[v]).collect();
    let colours: Vec<[u8; 3]> = keep.iter().map(|&v| table.colours[v]).collect();
    let sizes = pick(&table.sizes);
    let tsdf = pick(&table.tsdf);
    let kept_scores = scores.as_deref().map(pick);
    let kept_labels: Option<Vec<i32>> = labels
        .as_ref()
        .map(|l| keep.iter().map(|&v| l[v]).collect());

    let mut properties = vec!["red", "green", "blue", "size", "tsdf"];
    match format {
        Format::Ply => {
            let mut columns = vec![
                PlyColumn::Rgb(&colours),
                PlyColumn::F32("size", &sizes),
                PlyColumn::F32("tsdf", &tsdf),
            ];
            if let Some(s) = &kept_scores {
                columns.push(PlyColumn::F32("score", s));
            }
            if let Some(l) = &kept_labels {
                columns.push(PlyColumn::I32("label", l));
            }
            ply::write_ply(&args.out, &centres, &columns, &[])?;
        }
        Format::Npz => {
            let n = keep.len();
            let ids: Vec<u64> = keep.iter().map(|&v| table.ids[v]).collect();
            let mut npz = NpzWriter::create(&args.out)?;
            npz.add("ids", &[n], &ids)?;
            npz.add("centres", &[n, 3], centres.as_flattened())?;
            npz.add("sizes", &[n], &sizes)?;
            npz.add("colours", &[n, 3], colours.as_flattened())?;
            npz.add("tsdf", &[n], &tsdf)?;
            if let Some(s) = &kept_scores {
                npz.add("scores", &[n], s)?;
            }
            if let Some(l) = &kept_labels {
                npz.add("labels", &[n], l)?;
            }
            npz.finish()?;
            properties = vec!["ids", "centres", "sizes", "colours", "tsdf"];
        }
    }
    if kept_scores.is_some() {
        properties.push(if format == Format::Ply {
            "score"
        } else {
            "scores"
        });
    }
    if kept_labels.is_some() {
        properties.push(if format == Format::Ply {
            "label"
        } else {
            "labels"
        });
    }
    if let (Some(path), Some(l)) = (&args.labels_out, &kept_labels) {
        npy::write_i32(path, &[l.len()], l)?;
    }

    let mesh = match &args.mesh_out {
        Some(path) => {
            let surface = index.volume().mesh()?.with_context(|| {
                format!(
                    "scene {} keeps no mesh (fused with confidence off, edited with voxels removed, or by lesv 0.1): re-fuse it to export its surface",
                    scene
                )
            })?;
            let owners = index.nearest_voxels(&surface.vertices);
            let colours: Vec<[u8; 3]> = owners.iter().map(|&v| table.colours[v]).collect();
            let vertex_scores: Option<Vec<f32>> = scores
                .as_ref()
                .map(|s| owners.iter().map(|&v| s[v]).collect());
            let vertex_labels: Option<Vec<i32>> = labels
                .as_ref()
                .map(|l| owners.iter().map(|&v| l[v]).collect());
            let mut columns = vec![PlyColumn::Rgb(&colours)];
            if let Some(s) = &vertex_scores {
                columns.push(PlyColumn::F32("score", s));
            }
            if let Some(l) = &vertex_labels {
                columns.push(PlyColumn::I32("label", l));
            }
            ply::write_ply(path, &surface.vertices, &columns, &surface.triangles)?;
            Some((path, surface.vertices.len(), surface.triangles.len()))
        }
        None => None,
    };

    let names = label_set.as_ref().and_then(|(_, names)| names.clone());
    let counts = kept_labels.as_ref().map(|l| {
        let classes = label_set.as_ref().map_or(0, |(m, _)| m.count());
        let mut counts = vec![0u64; classes];
        for &label in l.iter().filter(|&&label| label >= 0) {
            counts[label as usize] += 1;
        }
        counts
    });
    if args.json {
        print_json(&serde_json::json!({
            "scene": scene, "out": args.out.display().to_string(),
            "voxels": keep.len(), "scene_voxels": table.ids.len(), "properties": properties,
            "labels": names, "label_counts": counts,
            "mesh": mesh.map(|(path, vertices, triangles)| serde_json::json!({
                "path": path.display().to_string(), "vertices": vertices, "triangles": triangles,
            })),
        }));
    } else {
        println!(
            "{}: {} of {} voxels -> {} ({})",
            scene,
            keep.len(),
            table.ids.len(),
            args.out.display(),
            properties.join(", ")
        );
        if let Some((path, vertices, triangles)) = mesh {
            println!(
                "surface: {vertices} vertices, {triangles} triangles -> {}",
                path.display()
            );
        }
    }
    Ok(())
}
