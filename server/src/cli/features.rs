//! The image-tower flags (`--image-model` and the extraction knobs) shared by `serve`,
//! `fuse`, `extract` and `jobs submit`, and the `extract` verb.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{Context, Result, bail};
use clap::Args;
use lesv_models::features::{self, ExtractOptions, ImageTower};
use lesv_models::text::TextTower;
use lesv_scene::{self as scene_io, Scene};

use super::print_json;
use super::progress::Progress;

/// Where the image tower is.
#[derive(Args, Clone, Debug, Default)]
pub struct ImageModelArgs {
    /// Image tower directory (image.onnx, image_tower.json): computes features for frames
    /// without a feature_file_path. See deploy/models/README.md.
    #[arg(long, env = "LESV_IMAGE_MODEL")]
    pub image_model: Option<PathBuf>,
}

impl ImageModelArgs {
    /// The tower, when `--image-model` is given; a clear error when it cannot load, or
    /// when its embedding space is not the text tower's.
    pub fn load(
        &self,
        onnxruntime: Option<&Path>,
        text: Option<&TextTower>,
    ) -> Result<Option<Arc<ImageTower>>> {
        let Some(dir) = &self.image_model else {
            return Ok(None);
        };
        let runtime = lesv_models::onnx::find_runtime(onnxruntime, dir);
        let tower = ImageTower::load(dir, &runtime)
            .with_context(|| format!("cannot load the image tower in {}", dir.display()))?;
        if let Some(text) = text
            && text.embedding_space() != tower.embedding_space()
        {
            bail!(
                "the image tower in {} makes features in embedding space {:?} but the text tower in {} encodes into {:?}: text queries could not be answered on what it fuses; use a matching pair",
                dir.display(),
                tower.embedding_space(),
                text.dir().display(),
                text.embedding_space()
            );
        }
        tracing::info!(
            model = %dir.display(), space = tower.embedding_space(), dim = tower.embedding_dim(),
            scra = tower.spec().scra, "image tower loaded"
        );
        Ok(Some(Arc::new(tower)))
    }
}

/// `N` (square) or `HxW`, in pixels.
fn parse_size(text: &str) -> Result<[usize; 2], String> {
    let parse = |s: &str| {
        s.trim()
            .parse::<usize>()
            .map_err(|_| format!("{text:?} is not N or HxW pixels"))
    };
    match text.split_once(['x', 'X']) {
        Some((h, w)) => Ok([parse(h)?, parse(w)?]),
        None => {
            let n = parse(text)?;
            Ok([n, n])
        }
    }
}

/// How image features are extracted (defaults: README, "Image features").
#[derive(Args, Clone, Debug, Default)]
pub struct ExtractArgs {
    /// Long side of each frame's feature map, cells.
    #[arg(long, default_value_t = 256)]
    pub feature_resolution: usize,
    /// Sliding-window crop, N or HxW pixels (default: the model's native input).
    #[arg(long, value_parser = parse_size)]
    pub crop: Option<[usize; 2]>,
    /// Crop stride, N or HxW pixels (default: two thirds of the crop).
    #[arg(long, value_parser = parse_size)]
    pub stride: Option<[usize; 2]>,
    /// Gaussian sigma of the window blending, pixels (default: a quarter of the crop).
    #[arg(long)]
    pub window_sigma: Option<f64>,
    /// Ablation: average overlapping windows uniformly.
    #[arg(long)]
    pub uniform_windows: bool,
    /// Ablation: skip SCGA.
    #[arg(long)]
    pub no_scga: bool,
    /// SCGA similarity scale.
    #[arg(long, default_value_t = 10.0)]
    pub scga_scale: f32,
}

impl ExtractArgs {
    pub fn options(&self) -> ExtractOptions {
        ExtractOptions {
            resolution: self.feature_resolution,
            crop: self.crop,
            stride: self.stride,
            sigma: self.window_sigma,
            uniform: self.uniform_windows,
            scga: !self.no_scga,
            scga_scale: self.scga_scale,
        }
    }

    /// The request form; `None` when every knob is at its default.
    pub fn to_pb(&self) -> Option<lesv_proto::v1::FeatureExtraction> {
        let o = self.options();
        if o == ExtractOptions::default() {
            return None;
        }
        Some(lesv_service::api::pb_features(&o))
    }
}

/// `scene` with features for every frame: extracted with `tower` where missing, with a
/// progress display; an error that says what to pass when there is no tower.
pub fn complete_scene(
    scene: Scene,
    tower: Option<&ImageTower>,
    extract: &ExtractArgs,
    progress: &Progress,
) -> Result<(Scene, Option<features::ExtractionReport>)> {
    if !features::needs_extraction(&scene) {
        return Ok((scene, None));
    }
    let Some(tower) = tower else {
        let frame = scene.frames.iter().find(|f| f.feature_path.is_none());
        bail!(
            "frame {:?} has no feature_file_path: pass --image-model DIR to compute features from the images (deploy/models/README.md)",
            frame.map(|f| f.name.as_str()).unwrap_or_default()
        );
    };
    let (scene, report) = features::extract_scene(
        &scene,
        tower,
        &extract.options(),
        None,
        &|done, total| {
            let stage = lesv_fusion::Stage::ExtractingFeatures.name();
            progress.update(stage, stage, done as u64, total as u64)
        },
        &|| false,
    )?;
    Ok((scene, Some(report)))
}

#[derive(Args)]
pub struct ExtractCommand {
    /// Scene directory (transforms.json or ScanNet layout).
    scene_dir: PathBuf,
    #[command(flatten)]
    image: ImageModelArgs,
    /// ONNX Runtime shared library (default: see `lesv serve --help`).
    #[arg(long, env = "LESV_ONNXRUNTIME")]
    onnxruntime: Option<PathBuf>,
    #[command(flatten)]
    extract: ExtractArgs,
    #[arg(long)]
    json: bool,
}

/// `lesv extract`: computes (or finds cached) features for a scene's image-only frames.
pub fn extract(args: ExtractCommand) -> Result<()> {
    if args.image.image_model.is_none() {
        bail!("pass --image-model DIR (an image tower directory; deploy/models/README.md)");
    }
    let tower = args.image.load(args.onnxruntime.as_deref(), None)?;
    let scene = scene_io::read_scene(&args.scene_dir)?;
    let progress = Progress::new();
    let (_, report) = complete_scene(scene, tower.as_deref(), &args.extract, &progress)?;
    progress.finish();
    let Some(report) = report else {
        println!("every frame already has a feature file; nothing to extract");
        return Ok(());
    };
    if args.json {
        let mut value = serde_json::to_value(&report).expect("serialisable");
        value["peak_rss_bytes"] = super::peak_rss_bytes().into();
        print_json(&value);
    } else {
        let t = &report.times;
        println!(
            "{} frames extracted, {} cached, {} given, in {:.2} s ({} windows; inference {:.2} s, blending {:.2} s, SCGA {:.2} s): {}",
            report.extracted,
            report.cached,
            report.given,
            report.seconds,
            t.windows,
            t.inference,
            t.blend,
            t.scga,
            report.cache_dir.display()
        );
    }
    Ok(())
}
