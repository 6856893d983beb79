//! `image_tower.json`: what the Rust side needs to know about an exported image tower
//! that the ONNX graph does not say itself.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::FeatureError;

/// Name of the description file inside a model directory.
pub const SPEC_FILE: &str = "image_tower.json";
/// Name of the ONNX graph inside a model directory.
pub const MODEL_FILE: &str = "image.onnx";
/// Name of the optional language head (tokens in, language-aligned tokens out), used
/// when the main graph's output is not language-aligned yet.
pub const HEAD_FILE: &str = "head.onnx";

/// How the graph lays out its output.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputLayout {
    /// `(batch, prefix_tokens + h * w, D)`, row-major patches (RADIO's `features`, ViTs).
    #[default]
    Tokens,
    /// `(batch, D, h, w)` (convolutional backbones, E-RADIO).
    Nchw,
}

/// The contents of `image_tower.json`. Field names are the file's keys.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImageTowerSpec {
    /// Id of the embedding space the features live in: must be the text tower's, so that
    /// text queries can be answered on the volumes fused from them.
    pub embedding_space: String,
    /// Width of one language-aligned feature.
    pub embedding_dim: usize,
    /// Pixels per token along each axis (RADIO: 16).
    pub patch_size: usize,
    /// The model's native input `[height, width]` (C-RADIOv3: 512 x 512); the default
    /// sliding-window crop.
    pub input_size: [usize; 2],
    /// Input sides the model supports are multiples of this (RADIO: its patch size x
    /// window size, usually 16). A graph with fixed input dims takes `input_size` only.
    pub resolution_step: usize,
    /// RGB in `[0, 1]` goes in as is when true (RADIO's input conditioner normalises in
    /// the graph); otherwise `(x - mean) / std` per channel is applied first.
    #[serde(default = "default_true")]
    pub normalize_in_graph: bool,
    #[serde(default)]
    pub mean: Option<[f32; 3]>,
    #[serde(default)]
    pub std: Option<[f32; 3]>,
    /// Graph input name (`(batch, 3, H, W)` float32).
    #[serde(default = "default_input")]
    pub input: String,
    /// Graph output name.
    pub output: String,
    #[serde(default)]
    pub output_layout: OutputLayout,
    /// Leading non-spatial tokens in a `tokens` output (class/summary and register
    /// tokens) that are skipped.
    #[serde(default)]
    pub prefix_tokens: usize,
    /// True when the output already went through the language adaptor's head (one graph);
    /// false when `head.onnx` maps backbone tokens `(N, C)` to language tokens `(N, D)`.
    /// The head then runs after blending and SCGA, as RADSeg orders them.
    pub language_aligned: bool,
    /// Whether the graph's last block has SCRA (self-correlating recursive attention)
    /// patched in at export time. Informational: recorded in the volume's provenance.
    #[serde(default)]
    pub scra: bool,
    /// Most crops per ONNX run (1 for graphs exported with a fixed batch).
    #[serde(default = "default_batch")]
    pub max_batch: usize,
}

fn default_true() -> bool {
    true
}

fn default_input() -> String {
    "pixel_values".into()
}

fn default_batch() -> usize {
    1
}

impl ImageTowerSpec {
    /// Reads and checks `dir/image_tower.json`.
    pub fn read(dir: &Path) -> Result<ImageTowerSpec, FeatureError> {
        let path = dir.join(SPEC_FILE);
        let model = |message: String| FeatureError::Model {
            path: path.clone(),
            message,
        };
        let text = std::fs::read(&path).map_err(|e| {
            model(format!(
                "cannot read it ({e}); an image tower directory holds {MODEL_FILE} and {SPEC_FILE} (deploy/models/README.md)"
            ))
        })?;
        let spec: ImageTowerSpec = serde_json::from_slice(&text)
            .map_err(|e| model(format!("not a valid image tower description: {e}")))?;
        spec.check().map_err(model)?;
        Ok(spec)
    }

    fn check(&self) -> Result<(), String> {
        if self.embedding_space.trim().is_empty() {
            return Err("embedding_space is empty".into());
        }
        if self.embedding_dim == 0 || self.embedding_dim > 16_384 {
            return Err(format!(
                "embedding_dim {} must be in 1..=16384",
                self.embedding_dim
            ));
        }
        if !(1..=256).contains(&self.patch_size) {
            return Err(format!("patch_size {} must be in 1..=256", self.patch_size));
        }
        if self.resolution_step == 0 || !self.resolution_step.is_multiple_of(self.patch_size) {
            return Err(format!(
                "resolution_step {} must be a positive multiple of patch_size {}",
                self.resolution_step, self.patch_size
            ));
        }
        for side in self.input_size {
            if side == 0 || side % self.resolution_step != 0 || side > 8192 {
                return Err(format!(
                    "input_size {:?} must be positive multiples of resolution_step {} (at most 8192)",
                    self.input_size, self.resolution_step
                ));
            }
        }
        if !self.normalize_in_graph {
            match (self.mean, self.std) {
                (Some(_), Some(std)) if std.iter().all(|s| *s > 0.0 && s.is_finite()) => {}
                _ => {
                    return Err(
                        "normalize_in_graph is false, so mean and std (3 positive numbers each) are required"
                            .into(),
                    );
                }
            }
        }
        if self.max_batch == 0 {
            return Err("max_batch must be at least 1".into());
        }
        Ok(())
    }
}
