//! `lesv render`: a camera's view of a served scene as files — colour PNG, depth, score
//! and label `.npy`, and a heatmap PNG with its colour scale.

use std::path::{Path, PathBuf};

use anyhow::{Result, bail};
use clap::Args;
use lesv_client::{Camera, RenderOptions};
use lesv_scene::{self as scene_io, npy};

use super::query::{LabelArgs, Mode, QuerySourceArgs, client_with_timeout, negatives};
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
    /// Score every pixel against a query (--text needs the server's text tower).
    #[command(flatten)]
    query: QuerySourceArgs,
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
    /// Label every pixel with this label set.
    #[command(flatten)]
    labels: LabelArgs,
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
    let query = args.query.read()?;
    if query.is_none() && (args.scores_out.is_some() || args.heatmap_out.is_some()) {
        bail!("--scores-out and --heatmap-out need a query: give --text or --embedding");
    }
    let labels = args.labels.read()?;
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
    let range = lesv_render::score_range(scores);
    if let Some(path) = &args.scores_out {
        npy::write_f32(path, &shape, scores)?;
    }
    if let Some(path) = &args.heatmap_out {
        let (total, rgb) = lesv_render::heatmap(w, h, &view.colour, scores, range);
        scene_io::write_rgb_png(path, total, h, &rgb)?;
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
