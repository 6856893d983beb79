//! `lesv eval …`: the field's evaluation protocols against a served scene, each reading
//! its dataset's own layout.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use lesv_client::RenderOptions;
use lesv_eval::lerf;
use lesv_eval::scannet::{self, ClassSet};

use super::query::{client_with_timeout, read_labels};
use super::{ServerArgs, print_json};

#[derive(Subcommand)]
pub enum EvalCommand {
    /// ScanNet semantic segmentation: the scan's vertices labelled by point transfer
    /// with the benchmark's class names; mIoU and mAcc over the classes present.
    Scannet(ScannetArgs),
    /// LERF-OVS, LangSplat's 2D protocol: each labelled view's relevancy per category,
    /// smoothed and thresholded, against the category's polygons (mIoU), and whether its
    /// peak lies in the category's box (localisation accuracy).
    #[command(name = "lerf-2d")]
    Lerf2d(LerfArgs),
    /// LERF-OVS, Dr. Splat's 3D protocol: the voxels each category's query selects,
    /// rendered alone into the labelled view, against its polygons (mIoU, Acc@25).
    #[command(name = "lerf-3d")]
    Lerf3d(LerfArgs),
}

#[derive(Args)]
pub struct LerfArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[arg(long)]
    scene: String,
    /// The scene's transforms.json (or its directory): the labelled frames' cameras, found
    /// by image file name.
    #[arg(long)]
    camera: PathBuf,
    /// The scene's label directory (LERF-OVS's label/<scene>/, frame_*.json).
    #[arg(long)]
    labels: PathBuf,
    /// lerf-2d: the mask threshold after normalisation (LangSplat's 0.4). lerf-3d: the
    /// relevancy a voxel must reach to be selected (default 0.5: closer to the category
    /// than to every negative).
    #[arg(long)]
    threshold: Option<f32>,
    /// Deadline for each call, seconds.
    #[arg(long)]
    timeout: Option<f64>,
}

#[derive(Args)]
pub struct ScannetArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[arg(long)]
    scene: String,
    /// The scan's SCAN_vh_clean_2.labels.ply (vertex `label`: NYU40 id), or for
    /// --classes 200 the ScanNet200 preprocessing's ply (`label`: ScanNet200 id).
    #[arg(long)]
    labels_ply: PathBuf,
    /// 19 (ScanNet 20 without otherfurniture), 15, 10, or 200 (ScanNet200).
    #[arg(long, value_parser = parse_classes)]
    classes: ClassSet,
    /// Prompts instead of the class names, one per line in the benchmark's order.
    #[arg(long, conflicts_with = "label_embeddings")]
    prompts: Option<PathBuf>,
    /// Or the classes as float (C, D) embeddings, in the benchmark's order (for a server
    /// without a text tower).
    #[arg(long)]
    label_embeddings: Option<PathBuf>,
    /// Neighbours per point (0: the server's default).
    #[arg(long, default_value_t = 0)]
    k: u32,
    /// Deadline for the call, seconds.
    #[arg(long)]
    timeout: Option<f64>,
}

fn parse_classes(text: &str) -> Result<ClassSet, String> {
    ClassSet::parse(text).ok_or_else(|| format!("{text:?} is not 19, 15, 10 or 200"))
}

pub fn run(command: EvalCommand) -> Result<()> {
    match command {
        EvalCommand::Scannet(args) => super::runtime()?.block_on(scannet_eval(args)),
        EvalCommand::Lerf2d(args) => super::runtime()?.block_on(lerf_eval(args, false)),
        EvalCommand::Lerf3d(args) => super::runtime()?.block_on(lerf_eval(args, true)),
    }
}

async fn scannet_eval(args: ScannetArgs) -> Result<()> {
    let classes = args.classes.classes();
    let names: Vec<String> = classes.iter().map(|(_, n)| n.clone()).collect();
    let (labels, prompts) = match (&args.label_embeddings, &args.prompts) {
        (Some(path), _) => read_labels(Some(path), None, None)?.expect("given"),
        (None, Some(file)) => read_labels(None, None, Some(file))?.expect("given"),
        (None, None) => (
            lesv_client::Labels::texts(names.clone())?,
            Some(names.clone()),
        ),
    };
    if labels.count() != classes.len() {
        bail!(
            "{} labels for the {} classes of --classes {}: give one per class, in the benchmark's order",
            labels.count(),
            classes.len(),
            classes.len()
        );
    }
    let vertices = scannet::scored_vertices(&args.labels_ply, &classes)?;
    if vertices.points.is_empty() {
        bail!(
            "{}: no vertex has a label of these {} classes (its `label` must be {})",
            args.labels_ply.display(),
            classes.len(),
            args.classes.label_meaning()
        );
    }
    let mut client = client_with_timeout(&args.server.server, args.timeout).await?;
    let options = lesv_client::TransferOptions {
        k: args.k,
        ..Default::default()
    };
    let predicted = client
        .transfer_points(&args.scene, &vertices.points, &labels, options)
        .await
        .context("point transfer of the scan's vertices")?;
    let scores = lesv_eval::segmentation(&predicted.labels, &vertices.truth, classes.len());
    let unlabelled = predicted.labels.iter().filter(|&&l| l < 0).count();
    let percent = |v: Option<f64>| v.map(|v| 100.0 * v);
    let rows: Vec<serde_json::Value> = classes
        .iter()
        .zip(&scores.classes)
        .enumerate()
        .filter(|(_, (_, s))| s.points > 0)
        .map(|(row, ((id, name), s))| {
            serde_json::json!({
                "name": name, "id": id, "prompt": prompts.as_ref().map(|p| p[row].clone()),
                "iou": percent(s.iou), "acc": percent(s.accuracy), "points": s.points,
            })
        })
        .collect();
    if args.server.json {
        print_json(&serde_json::json!({
            "scene": args.scene, "classes": rows, "class_set": classes.len(),
            "miou": 100.0 * scores.miou, "macc": 100.0 * scores.macc,
            "points": vertices.points.len(), "ignored": vertices.ignored, "unlabelled": unlabelled,
        }));
        return Ok(());
    }
    println!(
        "ScanNet {} classes, scene {}: mIoU {:.2}, mAcc {:.2} over the {} classes present ({} vertices scored, {} of other classes ignored, {} out of reach)",
        classes.len(),
        args.scene,
        100.0 * scores.miou,
        100.0 * scores.macc,
        rows.len(),
        vertices.points.len(),
        vertices.ignored,
        unlabelled
    );
    println!(
        "  {:>20}  {:>7}  {:>7}  {:>9}",
        "class", "IoU", "Acc", "points"
    );
    for ((_, name), s) in classes.iter().zip(&scores.classes) {
        if let (Some(iou), Some(acc)) = (s.iou, s.accuracy) {
            println!(
                "  {name:>20}  {:7.2}  {:7.2}  {:9}",
                100.0 * iou,
                100.0 * acc,
                s.points
            );
        }
    }
    Ok(())
}

/// Frame `image` (a file name) of `scene`'s transforms.json as a camera at `size`.
fn camera_for(
    scene: &lesv_scene::Scene,
    transforms: &std::path::Path,
    image: &str,
    size: (u32, u32),
) -> Result<lesv_client::Camera> {
    let frame = scene
        .frames
        .iter()
        .find(|f| f.image_path.file_name().and_then(|n| n.to_str()) == Some(image))
        .with_context(|| {
            format!(
                "no frame of {} has the image {image:?}",
                transforms.display()
            )
        })?;
    Ok(super::render::camera_of_frame(frame, Some(size)))
}

async fn lerf_eval(args: LerfArgs, three_d: bool) -> Result<()> {
    let frames = lerf::read_labels(&args.labels)?;
    let scene = lesv_scene::read_scene(&args.camera)?;
    let mut client = client_with_timeout(&args.server.server, args.timeout).await?;
    let threshold = args.threshold.unwrap_or(if three_d { 0.5 } else { 0.4 });
    let mut rows = Vec::new();
    let (mut ious, mut hits) = (Vec::new(), 0usize);
    for frame in &frames {
        let camera = camera_for(
            &scene,
            &args.camera,
            &frame.image,
            (frame.width, frame.height),
        )?;
        for category in &frame.categories {
            let options = RenderOptions {
                query: Some(lesv_client::Query::Text(category.name.clone())),
                mode: lesv_client::ScoreMode::Relevancy,
                min_score: three_d.then_some(threshold),
                ..Default::default()
            };
            let view = client
                .render(&args.scene, &camera, &options)
                .await
                .with_context(|| format!("rendering {:?} in {}", category.name, frame.image))?;
            let truth = lerf::category_mask(frame, category);
            let (w, h) = (frame.width, frame.height);
            let (predicted, localised) = if three_d {
                (
                    view.depth
                        .iter()
                        .map(|d| d.is_finite())
                        .collect::<Vec<bool>>(),
                    None,
                )
            } else {
                let relevancy = view.scores.as_deref().unwrap_or(&[]);
                (
                    lerf::langsplat_mask(relevancy, w, h, threshold),
                    Some(lerf::localised(relevancy, w, h, &category.boxes)),
                )
            };
            let iou = lerf::iou(&predicted, &truth);
            ious.push(iou);
            hits += localised.unwrap_or(iou >= 0.25) as usize;
            rows.push(serde_json::json!({
                "frame": frame.image, "category": category.name, "iou": 100.0 * iou,
                "localised": localised,
                "pixels": truth.iter().filter(|&&t| t).count(),
                "predicted_pixels": predicted.iter().filter(|&&p| p).count(),
            }));
        }
    }
    let n = ious.len().max(1) as f64;
    let miou = 100.0 * ious.iter().sum::<f64>() / n;
    let rate = 100.0 * hits as f64 / n;
    let (rate_name, protocol) = if three_d {
        ("acc25", "Dr. Splat 3D")
    } else {
        ("localization", "LangSplat 2D")
    };
    if args.server.json {
        print_json(&serde_json::json!({
            "scene": args.scene, "protocol": protocol, "miou": miou, rate_name: rate,
            "threshold": threshold, "frames": frames.len(), "queries": ious.len(), "results": rows,
        }));
        return Ok(());
    }
    println!(
        "LERF-OVS ({protocol}), scene {}: mIoU {miou:.2}, {rate_name} {rate:.2} over {} queries in {} frames",
        args.scene,
        ious.len(),
        frames.len()
    );
    for row in &rows {
        println!(
            "  {:>20}  {:>24}  IoU {:6.2}",
            row["frame"].as_str().unwrap_or(""),
            row["category"].as_str().unwrap_or(""),
            row["iou"].as_f64().unwrap_or(0.0)
        );
    }
    Ok(())
}
