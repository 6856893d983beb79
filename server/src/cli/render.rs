//! `lesv render`: a camera's view of a served scene as files — colour PNG, depth, score
//! and label `.npy`, and a heatmap PNG with its colour scale.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use clap::Args;
use lesv_client::{Camera, RenderOptions, RenderedView};
use lesv_scene::{self as scene_io, npy};

use super::query::{Mode, client_with_timeout, negatives, ramp, read_labels, read_query};
use super::{ServerArgs, print_json};

#[derive(Args, Debug)]
pub struct RenderArgs {
    #[command(flatten)]
    server: ServerArgs,
    #[arg(long)]
    scene: String,
    /// The camera: a transforms.json (or its scene directory) ...
    #[arg(long)]
    camera: PathBuf,
    /// ... and which of its frames (0-based).
    #[arg(long, default_value_t = 0)]
    frame: usize,
    /// Render at this size instead of the frame's (the intrinsics are scaled).
    #[arg(long, requires = "height")]
    width: Option<u32>,
    #[arg(long, requires = "width")]
    height: Option<u32>,
    /// Colour image (PNG).
    #[arg(long)]
    out: PathBuf,
    /// z-depth, float32 (H, W) .npy, metres, NaN where the view sees nothing.
    #[arg(long)]
    depth_out: Option<PathBuf>,
    /// Score every pixel against this text (needs the server's text tower) ...
    #[arg(long, conflicts_with = "embedding")]
    text: Option<String>,
    /// ... or against row --row of this float (C, D) or (D,) .npy.
    #[arg(long)]
    embedding: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    row: usize,
    /// Score mode (default cosine).
    #[arg(long, value_enum)]
    mode: Option<Mode>,
    /// Render only the voxels the query scores at least this (the selection alone).
    #[arg(long)]
    min_score: Option<f32>,
    /// Relevancy negatives, comma-separated.
    #[arg(long, value_delimiter = ',')]
    negatives: Vec<String>,
    /// Scores, float32 (H, W) .npy, NaN where the view sees nothing.
    #[arg(long)]
    scores_out: Option<PathBuf>,
    /// The scores as a heatmap over the view, with a colour scale (PNG).
    #[arg(long)]
    heatmap_out: Option<PathBuf>,
    /// Label every pixel: float (C, D) label embeddings ...
    #[arg(long, conflicts_with_all = ["labels", "labels_file"])]
    label_embeddings: Option<PathBuf>,
    /// ... or prompts, comma-separated ...
    #[arg(long, conflicts_with = "labels_file")]
    labels: Option<String>,
    /// ... or prompts, one per line.
    #[arg(long)]
    labels_file: Option<PathBuf>,
    /// Labels, int32 (H, W) .npy: rows of the label set, -1 where the view sees nothing.
    #[arg(long)]
    labels_out: Option<PathBuf>,
    /// Deadline for the call, seconds.
    #[arg(long)]
    timeout: Option<f64>,
}

/// Frame `frame` of a transforms.json as a wire camera, at `size` when given.
pub fn camera_of(path: &Path, frame: usize, size: Option<(u32, u32)>) -> Result<Camera> {
    let scene = scene_io::read_scene(path)?;
    let count = scene.frames.len();
    let Some(f) = scene.frames.get(frame) else {
        bail!(
            "{} has {count} frames; --frame {frame} is out of range",
            path.display()
        );
    };
    Ok(camera_of_frame(f, size))
}

/// A frame's camera on the wire, at `size` when given (the intrinsics scaled).
pub fn camera_of_frame(f: &lesv_scene::Frame, size: Option<(u32, u32)>) -> Camera {
    let k = f.intrinsics;
    let (width, height) = size.unwrap_or((k.width, k.height));
    let (sx, sy) = (
        width as f64 / k.width as f64,
        height as f64 / k.height as f64,
    );
    Camera {
        width,
        height,
        fl_x: k.fx * sx,
        fl_y: k.fy * sy,
        cx: k.cx * sx,
        cy: k.cy * sy,
        camera_to_world: f.cam_to_world.transpose().to_cols_array().to_vec(),
    }
}

pub async fn render(args: RenderArgs) -> Result<()> {
    let query = read_query(args.text.as_deref(), args.embedding.as_deref(), args.row)?;
    if query.is_none() && (args.scores_out.is_some() || args.heatmap_out.is_some()) {
        bail!("--scores-out and --heatmap-out need a query: give --text or --embedding");
    }
    let labels = read_labels(
        args.label_embeddings.as_deref(),
        args.labels.as_deref(),
        args.labels_file.as_deref(),
    )?;
    if labels.is_none() && args.labels_out.is_some() {
        bail!("--labels-out needs labels: --label-embeddings, --labels or --labels-file");
    }
    let size = args.width.zip(args.height);
    let camera = camera_of(&args.camera, args.frame, size)?;
    let names = labels.as_ref().and_then(|(_, names)| names.clone());
    let options = RenderOptions {
        query,
        mode: Mode::to_pb(args.mode),
        negatives: negatives(&args.negatives),
        labels: labels.map(|(l, _)| l),
        chunk_rows: 0,
        min_score: args.min_score,
    };
    let mut client = client_with_timeout(&args.server.server, args.timeout).await?;
    let started = std::time::Instant::now();
    let view = client.render(&args.scene, &camera, &options).await?;
    let seconds = started.elapsed().as_secs_f64();
    let (w, h) = (view.width, view.height);
    let shape = [h as usize, w as usize];
    scene_io::write_rgb_png(&args.out, w, h, &view.colour)?;
    if let Some(path) = &args.depth_out {
        npy::write_f32(path, &shape, &view.depth)?;
    }
    let scores = view.scores.as_deref().unwrap_or(&[]);
    let range = score_range(scores);
    if let Some(path) = &args.scores_out {
        npy::write_f32(path, &shape, scores)?;
    }
    if let Some(path) = &args.heatmap_out {
        write_heatmap(path, &view, range)?;
    }
    if let (Some(path), Some(labels)) = (&args.labels_out, &view.labels) {
        npy::write_i32(path, &shape, labels)?;
    }
    let seen = view.depth.iter().filter(|d| d.is_finite()).count();
    if args.server.json {
        print_json(&serde_json::json!({
            "scene": args.scene, "width": w, "height": h, "geometry": view.geometry,
            "pixels_seen": seen, "score_range": range, "labels": names,
            "out": args.out.display().to_string(), "seconds": seconds,
        }));
    } else {
        println!(
            "rendered {w} x {h} of {} ({}) in {seconds:.2} s -> {}; {:.1} % of pixels see the scene",
            args.scene,
            view.geometry,
            args.out.display(),
            100.0 * seen as f64 / (w as f64 * h as f64)
        );
        if let Some((lo, hi)) = range {
            println!("  scores from {lo:.4} to {hi:.4} over the pixels that see the scene");
        }
    }
    Ok(())
}

/// (min, max) of the finite scores, `None` when there are none.
fn score_range(scores: &[f32]) -> Option<(f32, f32)> {
    let finite = scores.iter().copied().filter(|s| s.is_finite());
    let (lo, hi) = finite.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), s| {
        (lo.min(s), hi.max(s))
    });
    (lo <= hi).then_some((lo, hi))
}

/// 3 x 5 glyphs of the characters a scale label uses, a row of 3 bits each (top first).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '-' => [0, 0, 7, 0, 0],
        '.' => [0, 0, 0, 0, 2],
        _ => [0; 5],
    }
}

/// The heatmap: the view's colour, where the view sees the scene blended half and half
/// with the score's ramp colour (min-max over the view), and on the right a colour
/// scale from the lowest score (bottom) to the highest (top), labelled with both.
/// Written by hand: a bar and two numbers do not warrant a plotting or font crate.
pub fn write_heatmap(path: &Path, view: &RenderedView, range: Option<(f32, f32)>) -> Result<()> {
    let (w, h) = (view.width as usize, view.height as usize);
    let scores = view.scores.as_deref().context("the view has no scores")?;
    let (lo, hi) = range.unwrap_or((0.0, 1.0));
    let scale = (h / 120).max(1); // glyph pixel size
    let label = |v: f32| format!("{v:.2}");
    let text_width = [label(lo), label(hi)]
        .iter()
        .map(|t| t.chars().count() * 4 * scale)
        .max()
        .unwrap_or(0);
    let bar = (w / 24).max(8);
    let margin = 2 * scale;
    let total = w + margin + bar + margin + text_width + margin;
    let mut out = vec![0u8; total * h * 3];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let base = [0, 1, 2].map(|c| view.colour[p * 3 + c]);
            let rgb = if scores[p].is_finite() {
                let heat = ramp(scores[p], lo, hi);
                [0, 1, 2].map(|c| ((base[c] as u16 + heat[c] as u16) / 2) as u8)
            } else {
                base
            };
            out[(y * total + x) * 3..][..3].copy_from_slice(&rgb);
        }
        // The bar: top = hi, bottom = lo.
        let t = if h > 1 {
            1.0 - y as f32 / (h - 1) as f32
        } else {
            1.0
        };
        let rgb = ramp(lo + t * (hi - lo), lo, hi);
        for x in w + margin..w + margin + bar {
            out[(y * total + x) * 3..][..3].copy_from_slice(&rgb);
        }
    }
    let left = w + margin + bar + margin;
    let mut text = |s: &str, top: usize| {
        for (n, c) in s.chars().enumerate() {
            for (r, bits) in glyph(c).iter().enumerate() {
                for b in 0..3 {
                    if bits >> (2 - b) & 1 == 0 {
                        continue;
                    }
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (x, y) = (left + (n * 4 + b) * scale + dx, top + r * scale + dy);
                            if x < total && y < h {
                                out[(y * total + x) * 3..][..3].fill(255);
                            }
                        }
                    }
                }
            }
        }
    };
    text(&label(hi), 0);
    text(&label(lo), h.saturating_sub(5 * scale));
    scene_io::write_rgb_png(path, total as u32, h as u32, &out)?;
    Ok(())
}
