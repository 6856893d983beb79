//! Dense language features from images: a RADIO-family image tower run with ONNX Runtime,
//! sliding-window inference with Gaussian blending, and SCGA.
//!
//! A model directory holds `image.onnx` and `image_tower.json` (see [`ImageTowerSpec`] and
//! `deploy/models/README.md`), optionally `head.onnx`. An image becomes a feature map in
//! these steps ([`ImageTower::extract`]):
//! 1. The image is resized (bilinear) so both sides are multiples of the model's
//!    resolution step: the *working image*, at full resolution.
//! 2. Overlapping crops at the model's native size tile it ([`window::layout`]); each
//!    crop's tokens are the language head applied to every spatial token, L2-normalised.
//! 3. The crops are blended with a Gaussian weight centred on each crop, at the output
//!    resolution (default 256 on the long side) -- or, when SCGA runs, at the working
//!    image's token grid, where SCGA ([`scga`]) aggregates over the whole image before
//!    the result is bilinearly upsampled to the output resolution.
//! 4. Every cell is L2-normalised. The map covers the whole image, as feature files do
//!    (README.md, "Formats", **Scene input**), so fusion reads it like any other.
//!
//! [`extract_scene`] runs this frame by frame for the frames of a scene that have no
//! feature file, caching the maps beside the scene as f16 `.npy`.
//!
//! Depends on `scene_io` (images, feature maps) and `onnx`; `fusion` never sees a model.

mod cache;
pub mod scga;
mod spec;
pub mod window;

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::Instant;

use ort::session::Session;
use ort::value::Tensor;
use serde::{Deserialize, Serialize};

pub use cache::{CACHE_DIR, ExtractionReport, extract_scene, needs_extraction};
use lesv_scene::{FeatureMap, RgbImage, SceneError};
pub use spec::{HEAD_FILE, ImageTowerSpec, MODEL_FILE, OutputLayout, SPEC_FILE};
use window::{Crop, Weighting};

#[derive(Debug, thiserror::Error)]
pub enum FeatureError {
    /// ONNX Runtime could not be found or loaded, or is too old.
    #[error("ONNX Runtime: {message}; {}", crate::onnx::RUNTIME_HINT)]
    Runtime { message: String },
    /// A model file is missing or does not fit its description.
    #[error("image tower {}: {message}", path.display())]
    Model { path: PathBuf, message: String },
    /// The options or the image cannot be used as given.
    #[error("{0}")]
    InvalidInput(String),
    /// ONNX Runtime failed while running the graph.
    #[error("image feature inference failed: {0}")]
    Inference(String),
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error("feature extraction was cancelled")]
    Cancelled,
}

/// How an image becomes a feature map. `None` fields take the tower's defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ExtractOptions {
    /// Long side of the output map, in cells (never more than the image's pixels).
    pub resolution: usize,
    /// Crop `[height, width]` in working-image pixels (default: the model's native input).
    pub crop: Option<[usize; 2]>,
    /// Crop stride `[height, width]` (default: two thirds of the crop, on the step).
    pub stride: Option<[usize; 2]>,
    /// Gaussian sigma in pixels (default: a quarter of the crop's shorter side).
    pub sigma: Option<f64>,
    /// Average overlapping crops uniformly instead (ablation).
    pub uniform: bool,
    /// Run SCGA when more than one window was used.
    pub scga: bool,
    /// SCGA's similarity scale (RADSeg: 10).
    pub scga_scale: f32,
}

impl Default for ExtractOptions {
    fn default() -> Self {
        ExtractOptions {
            resolution: 256,
            crop: None,
            stride: None,
            sigma: None,
            uniform: false,
            scga: true,
            scga_scale: 10.0,
        }
    }
}

/// The geometry of one extraction, fixed by the image size, the tower and the options.
#[derive(Clone, Debug, PartialEq)]
pub struct Plan {
    /// Working image size (both multiples of the resolution step).
    pub work_w: usize,
    pub work_h: usize,
    pub crops: Vec<Crop>,
    pub weighting: Weighting,
    /// Output map size.
    pub out_w: usize,
    pub out_h: usize,
    /// Whether SCGA runs (asked for, and more than one window).
    pub scga: bool,
}

/// Where one extraction spent its time, seconds.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ExtractTimes {
    pub windows: usize,
    pub preprocess: f64,
    pub inference: f64,
    pub blend: f64,
    pub scga: f64,
    pub head: f64,
}

impl ExtractTimes {
    pub fn add(&mut self, other: &ExtractTimes) {
        self.windows += other.windows;
        self.preprocess += other.preprocess;
        self.inference += other.inference;
        self.blend += other.blend;
        self.scga += other.scga;
        self.head += other.head;
    }
}

/// A loaded image tower. Safe to share between threads: inference runs under a lock
/// (one ONNX run at a time, each using ONNX Runtime's own thread pool).
pub struct ImageTower {
    spec: ImageTowerSpec,
    dir: PathBuf,
    session: Mutex<Session>,
    head: Option<Mutex<Session>>,
    /// `[height, width]` when the graph's input dims are fixed.
    fixed_input: Option<[usize; 2]>,
    /// Identifies the graph(s) and description: the feature cache's key.
    fingerprint: String,
}

impl std::fmt::Debug for ImageTower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ImageTower")
            .field("dir", &self.dir)
            .field("embedding_space", &self.spec.embedding_space)
            .field("embedding_dim", &self.spec.embedding_dim)
            .finish()
    }
}

/// Where `scripts/setup-tools` puts the tiny test image tower (`LESV_TINY_IMAGE_TOWER`
/// overrides it). For tests and benchmarks; the path may not exist.
#[doc(hidden)]
pub fn dev_tiny_image_tower() -> PathBuf {
    crate::onnx::dev_tool_path("LESV_TINY_IMAGE_TOWER", "models/tiny-image")
}

impl ImageTower {
    /// Loads the runtime (once per process) and the graph(s), then runs a probe image at
    /// the native size to check the output's shape. Every failure is an error that says
    /// what to fix; none panics.
    pub fn load(model_dir: &Path, runtime: &Path) -> Result<ImageTower, FeatureError> {
        let spec = ImageTowerSpec::read(model_dir)?;
        let model_path = model_dir.join(MODEL_FILE);
        let model_error = |path: &Path, message: String| FeatureError::Model {
            path: path.into(),
            message,
        };
        if !model_path.exists() {
            return Err(model_error(
                &model_path,
                "missing (the ONNX export of the image tower: deploy/models/export_radio.py)"
                    .into(),
            ));
        }
        let head_path = model_dir.join(HEAD_FILE);
        if !spec.language_aligned && !head_path.exists() {
            return Err(model_error(
                &head_path,
                "missing: image_tower.json says the output is not language-aligned, so the \
                 language head must be here (or export with the head inside the graph)"
                    .into(),
            ));
        }
        let environment = crate::onnx::environment(runtime)
            .map_err(|message| FeatureError::Runtime { message })?;
        let open = |path: &Path| {
            Session::builder(&environment)
                .and_then(|mut b| b.commit_from_file(path))
                .map_err(|e| model_error(path, format!("ONNX Runtime cannot load it: {e}")))
        };
        let session = open(&model_path)?;
        let (inputs, outputs) = crate::onnx::io_names(&session);
        if inputs != [spec.input.clone()] {
            return Err(model_error(
                &model_path,
                format!(
                    "the graph's inputs are {inputs:?}; image_tower.json names {:?} as the only one",
                    spec.input
                ),
            ));
        }
        if !outputs.contains(&spec.output) {
            return Err(model_error(
                &model_path,
                format!(
                    "the graph has no output {:?} (it has {outputs:?}); fix image_tower.json",
                    spec.output
                ),
            ));
        }
        let fixed_input = match session.inputs()[0].dtype() {
            ort::value::ValueType::Tensor { shape, .. } if shape.len() == 4 => {
                let (h, w) = (shape[2], shape[3]);
                (h > 0 && w > 0).then_some([h as usize, w as usize])
            }
            other => {
                return Err(model_error(
                    &model_path,
                    format!(
                        "input {:?} must be a (batch, 3, H, W) tensor, found {other:?}",
                        spec.input
                    ),
                ));
            }
        };
        if let Some(fixed) = fixed_input
            && fixed != spec.input_size
        {
            return Err(model_error(
                &model_path,
                format!(
                    "the graph takes only {fixed:?} inputs but image_tower.json says input_size {:?}",
                    spec.input_size
                ),
            ));
        }
        let head = if spec.language_aligned {
            None
        } else {
            Some(Mutex::new(open(&head_path)?))
        };
        let mut fingerprint_bytes = std::fs::read(&model_path)
            .map_err(|e| model_error(&model_path, format!("cannot read it: {e}")))?;
        if head.is_some() {
            fingerprint_bytes.extend(
                std::fs::read(&head_path)
                    .map_err(|e| model_error(&head_path, format!("cannot read it: {e}")))?,
            );
        }
        fingerprint_bytes.extend(serde_json::to_vec(&spec).expect("serialisable"));
        let fingerprint = crate::onnx::fingerprint(&fingerprint_bytes);
        let tower = ImageTower {
            spec,
            dir: model_dir.into(),
            session: Mutex::new(session),
            head,
            fixed_input,
            fingerprint,
        };
        // Probe: a grey image at the native size must give a grid of finite tokens.
        let [h, w] = tower.spec.input_size;
        let probe = vec![0.5f32; 3 * h * w];
        let grids = tower
            .infer(&probe, 1, h, w)
            .and_then(|mut g| tower.language(g.remove(0)))
            .map_err(|e| model_error(&model_path, format!("probe inference failed: {e}")))?;
        if grids.data.iter().any(|v| !v.is_finite()) {
            return Err(model_error(
                &model_path,
                "the probe output holds NaN or infinite values".into(),
            ));
        }
        Ok(tower)
    }

    pub fn spec(&self) -> &ImageTowerSpec {
        &self.spec
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn embedding_space(&self) -> &str {
        &self.spec.embedding_space
    }

    pub fn embedding_dim(&self) -> usize {
        self.spec.embedding_dim
    }

    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// Where the crops go for an `image_w x image_h` image, and the output size.
    pub fn plan(
        &self,
        image_w: usize,
        image_h: usize,
        options: &ExtractOptions,
    ) -> Result<Plan, FeatureError> {
        let step = self.spec.resolution_step;
        let invalid = |m: String| Err(FeatureError::InvalidInput(m));
        if image_w == 0 || image_h == 0 {
            return invalid("the image is empty".into());
        }
        if !(1..=8192).contains(&options.resolution) {
            return invalid(format!(
                "feature resolution {} must be in 1..=8192",
                options.resolution
            ));
        }
        let mut crop = options.crop.unwrap_or(self.spec.input_size);
        if crop.iter().any(|&c| c == 0 || c % step != 0) {
            return invalid(format!(
                "crop {crop:?} must be positive multiples of the model's resolution step {step}"
            ));
        }
        if let Some(fixed) = self.fixed_input
            && crop != fixed
        {
            return invalid(format!(
                "this graph takes only {fixed:?} inputs, so the crop must be {fixed:?} (not {crop:?})"
            ));
        }
        let mut work_w = image_w.div_ceil(step) * step;
        let mut work_h = image_h.div_ceil(step) * step;
        if self.fixed_input.is_some() {
            work_h = work_h.max(crop[0]);
            work_w = work_w.max(crop[1]);
        } else {
            crop = [crop[0].min(work_h), crop[1].min(work_w)];
        }
        let default_stride = |c: usize| ((c * 2 / 3) / step * step).max(step);
        let stride = options
            .stride
            .unwrap_or([default_stride(crop[0]), default_stride(crop[1])]);
        if stride.iter().zip(&crop).any(|(&s, &c)| s == 0 || s > c) {
            return invalid(format!(
                "stride {stride:?} must be positive and at most the crop {crop:?}, or pixels are left out"
            ));
        }
        let sigma = options.sigma.unwrap_or(crop[0].min(crop[1]) as f64 / 4.0);
        if !(sigma.is_finite() && sigma > 0.0) {
            return invalid(format!("sigma {sigma} must be a positive number of pixels"));
        }
        let weighting = if options.uniform {
            Weighting::Uniform
        } else {
            Weighting::Gaussian { sigma }
        };
        let crops = window::layout(work_w, work_h, crop, stride);
        let long = image_w.max(image_h);
        let out_long = options.resolution.min(long);
        let scale = out_long as f64 / long as f64;
        let out_w = ((image_w as f64 * scale).round() as usize).max(1);
        let out_h = ((image_h as f64 * scale).round() as usize).max(1);
        Ok(Plan {
            work_w,
            work_h,
            scga: options.scga && crops.len() > 1,
            crops,
            weighting,
            out_w,
            out_h,
        })
    }

    /// The image's dense language features: `(out_h, out_w, embedding_dim)`, unit cells.
    pub fn extract(
        &self,
        image: &RgbImage,
        options: &ExtractOptions,
    ) -> Result<(FeatureMap, ExtractTimes), FeatureError> {
        let plan = self.plan(image.width as usize, image.height as usize, options)?;
        let mut times = ExtractTimes {
            windows: plan.crops.len(),
            ..Default::default()
        };
        let started = Instant::now();
        let pixels = self.working_pixels(image, plan.work_w, plan.work_h);
        times.preprocess = started.elapsed().as_secs_f64();

        let started = Instant::now();
        let mut crops = Vec::with_capacity(plan.crops.len());
        for batch in plan.crops.chunks(self.spec.max_batch) {
            let (h, w) = (batch[0].height, batch[0].width);
            let mut input = Vec::with_capacity(batch.len() * 3 * h * w);
            for crop in batch {
                for channel in 0..3 {
                    let plane = &pixels[channel * plan.work_w * plan.work_h..];
                    for y in crop.y..crop.y + h {
                        let row = &plane[y * plan.work_w..];
                        input.extend_from_slice(&row[crop.x..crop.x + w]);
                    }
                }
            }
            let grids = self.infer(&input, batch.len(), h, w)?;
            crops.extend(batch.iter().copied().zip(grids));
        }
        times.inference = started.elapsed().as_secs_f64();

        // Language-aligned crop tokens are unit vectors before they are blended; backbone
        // tokens go through the head after blending (and SCGA), as RADSeg orders them.
        if self.head.is_none() {
            for (_, grid) in &mut crops {
                window::normalize_cells(grid);
            }
        }
        let started = Instant::now();
        let (grid_w, grid_h) = if plan.scga {
            let patch = self.spec.patch_size;
            (plan.work_w / patch, plan.work_h / patch)
        } else {
            (plan.out_w, plan.out_h)
        };
        let mut map = window::blend(
            &crops,
            plan.work_w,
            plan.work_h,
            grid_w,
            grid_h,
            plan.weighting,
        );
        drop(crops);
        times.blend = started.elapsed().as_secs_f64();
        if plan.scga {
            let started = Instant::now();
            map.data = scga::aggregate(
                &map.data,
                map.width * map.height,
                map.dim,
                options.scga_scale,
            );
            times.scga = started.elapsed().as_secs_f64();
        }
        let started = Instant::now();
        map = self.language(map)?;
        times.head = started.elapsed().as_secs_f64();
        let started = Instant::now();
        let mut map = window::resample(map, plan.out_w, plan.out_h);
        window::normalize_cells(&mut map);
        times.blend += started.elapsed().as_secs_f64();
        Ok((map, times))
    }

    /// The working image as planar RGB in `[0, 1]` (normalised when the graph does not),
    /// `3 x work_h x work_w`.
    fn working_pixels(&self, image: &RgbImage, work_w: usize, work_h: usize) -> Vec<f32> {
        let (mean, std) = if self.spec.normalize_in_graph {
            ([0.0; 3], [1.0; 3])
        } else {
            (
                self.spec.mean.unwrap_or([0.0; 3]),
                self.spec.std.unwrap_or([1.0; 3]),
            )
        };
        crate::onnx::planar_rgb(image, work_w, work_h, mean, std)
    }

    /// One ONNX run over `count` crops of `h x w` (planar RGB, concatenated): each crop's
    /// token grid `(h / patch, w / patch, C)`.
    pub fn infer(
        &self,
        pixels: &[f32],
        count: usize,
        h: usize,
        w: usize,
    ) -> Result<Vec<FeatureMap>, FeatureError> {
        let spec = &self.spec;
        let patch = spec.patch_size;
        if !h.is_multiple_of(patch) || !w.is_multiple_of(patch) || pixels.len() != count * 3 * h * w
        {
            return Err(FeatureError::InvalidInput(format!(
                "{count} crops of {h} x {w} do not fit {} values and patch size {patch}",
                pixels.len()
            )));
        }
        let (th, tw) = (h / patch, w / patch);
        let infer = |e: ort::Error| FeatureError::Inference(e.to_string());
        let input = Tensor::from_array(([count, 3, h, w], pixels.to_vec())).map_err(infer)?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![spec.input.as_str() => input])
            .map_err(infer)?;
        let value = outputs.get(&spec.output).ok_or_else(|| {
            FeatureError::Inference(format!("the graph produced no output {:?}", spec.output))
        })?;
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(infer)?;
        let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
        let channels = match (spec.output_layout, &shape[..]) {
            (OutputLayout::Tokens, &[b, n, c])
                if b == count && n == spec.prefix_tokens + th * tw =>
            {
                c
            }
            (OutputLayout::Nchw, &[b, c, gh, gw]) if b == count && gh == th && gw == tw => c,
            _ => {
                return Err(FeatureError::Inference(format!(
                    "output {:?} has shape {shape:?}; for {count} crops of {h} x {w} with patch {patch} and layout {:?} it should be {}",
                    spec.output,
                    spec.output_layout,
                    match spec.output_layout {
                        OutputLayout::Tokens =>
                            format!("[{count}, {} + {th} * {tw}, C]", spec.prefix_tokens),
                        OutputLayout::Nchw => format!("[{count}, C, {th}, {tw}]"),
                    }
                )));
            }
        };
        if spec.language_aligned && channels != spec.embedding_dim {
            return Err(FeatureError::Inference(format!(
                "the output is {channels} wide; image_tower.json says embedding_dim {}",
                spec.embedding_dim
            )));
        }
        let per_crop = data.len() / count;
        let grids = (0..count)
            .map(|b| {
                let crop = &data[b * per_crop..(b + 1) * per_crop];
                let data = match spec.output_layout {
                    OutputLayout::Tokens => crop[spec.prefix_tokens * channels..].to_vec(),
                    OutputLayout::Nchw => {
                        let mut out = vec![0f32; th * tw * channels];
                        for c in 0..channels {
                            for t in 0..th * tw {
                                out[t * channels + c] = crop[c * th * tw + t];
                            }
                        }
                        out
                    }
                };
                FeatureMap {
                    width: tw,
                    height: th,
                    dim: channels,
                    data,
                }
            })
            .collect();
        Ok(grids)
    }

    /// Backbone tokens through `head.onnx` (in chunks), or `map` as it is when the graph's
    /// output is already language-aligned.
    fn language(&self, map: FeatureMap) -> Result<FeatureMap, FeatureError> {
        let Some(head) = &self.head else {
            return Ok(map);
        };
        const CHUNK: usize = 4096;
        let infer = |e: ort::Error| FeatureError::Inference(format!("head.onnx: {e}"));
        let dim = self.spec.embedding_dim;
        let mut session = head.lock().unwrap_or_else(|p| p.into_inner());
        let input_name = session.inputs()[0].name().to_string();
        let output_name = session.outputs()[0].name().to_string();
        let mut data = Vec::with_capacity(map.width * map.height * dim);
        for chunk in map.data.chunks(CHUNK * map.dim) {
            let rows = chunk.len() / map.dim;
            let input = Tensor::from_array(([rows, map.dim], chunk.to_vec())).map_err(infer)?;
            let outputs = session
                .run(ort::inputs![input_name.as_str() => input])
                .map_err(infer)?;
            let (shape, out) = outputs[output_name.as_str()]
                .try_extract_tensor::<f32>()
                .map_err(infer)?;
            if shape.len() != 2 || shape[0] as usize != rows || shape[1] as usize != dim {
                return Err(FeatureError::Inference(format!(
                    "head.onnx maps ({rows}, {}) to {shape:?}; expected ({rows}, {dim})",
                    map.dim
                )));
            }
            data.extend_from_slice(out);
        }
        Ok(FeatureMap {
            width: map.width,
            height: map.height,
            dim,
            data,
        })
    }
}

#[cfg(test)]
mod tests;
