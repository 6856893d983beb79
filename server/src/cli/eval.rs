//! `lesv eval …`: the field's evaluation protocols against a served scene, each reading
//! its dataset's own layout.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use lesv_eval::scannet::{self, ClassSet};

use super::query::{client_with_timeout, read_labels};
use super::{ServerArgs, print_json};

#[derive(Subcommand)]
pub enum EvalCommand {
    /// ScanNet semantic segmentation: the scan's vertices labelled by point transfer
    /// with the benchmark's class names; mIoU and mAcc over the classes present.
    Scannet(ScannetArgs),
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
