//! `text_tower.json`: what the Rust side needs to know about an exported text tower that
//! the ONNX graph and the tokenizer do not say themselves.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::TextError;

/// Name of the description file inside a model directory.
pub const SPEC_FILE: &str = "text_tower.json";
/// Name of the ONNX graph inside a model directory.
pub const MODEL_FILE: &str = "text.onnx";
/// Name of the HF `tokenizers` file inside a model directory.
pub const TOKENIZER_FILE: &str = "tokenizer.json";

/// How the graph's output becomes one vector per text.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Pooling {
    /// The output is already `(batch, dim)` (e.g. HF `pooler_output`, which for SigLIP is
    /// the last token through the head).
    #[default]
    None,
    /// `(batch, len, dim)`: take the last position (SigLIP's pooling, padding included).
    LastToken,
    /// `(batch, len, dim)`: take the first end-of-sequence position.
    Eos,
    /// `(batch, len, dim)`: mean over the non-padding positions.
    Mean,
}

/// Which end of a sequence padding goes to, or truncation cuts from (HF's
/// `padding_side` / `truncation_side`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Side {
    Left,
    #[default]
    Right,
}

/// The contents of `text_tower.json`. Field names are the file's keys.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TowerSpec {
    /// Id of the embedding space: volumes fused from features in this space record the
    /// same id, and text queries are refused on volumes with another.
    pub embedding_space: String,
    /// Width of one embedding.
    pub embedding_dim: usize,
    /// Token sequence length the graph expects (SigLIP: 64); shorter texts are padded.
    #[serde(default = "default_max_length")]
    pub max_length: usize,
    /// Token id used for padding.
    pub pad_id: u32,
    /// End-of-sequence token id, appended when `append_eos` (SigLIP v1 and the tiny
    /// tower: `</s>`). `None` leaves the sequence to the tokenizer's post-processor.
    #[serde(default)]
    pub eos_id: Option<u32>,
    #[serde(default)]
    pub append_eos: bool,
    /// Canonicalisation before tokenizing. SigLIP2 was trained on lower-cased text with
    /// punctuation removed; skipping either costs zero-shot accuracy.
    #[serde(default)]
    pub lowercase: bool,
    #[serde(default)]
    pub strip_punctuation: bool,
    /// Runs of whitespace become one space and the ends are trimmed (default). Off for
    /// tokenizers that see every space (SigLIP2's Gemma tokenizer), so the ids stay the
    /// checkpoint's own.
    #[serde(default = "default_true")]
    pub collapse_whitespace: bool,
    /// Where padding goes (SigLIP: right; SigLIP2's tokenizer: left, so the pooled last
    /// position holds the last real token) and which end truncation cuts.
    #[serde(default)]
    pub padding_side: Side,
    #[serde(default)]
    pub truncation_side: Side,
    /// Whether the tokenizer's post-processor adds its special tokens (HF's
    /// `add_special_tokens`, default true).
    #[serde(default = "default_true")]
    pub add_special_tokens: bool,
    /// Graph input names. `attention_mask` is fed (1 for tokens, 0 for padding) only when
    /// named; SigLIP's text tower takes none.
    #[serde(default = "default_input_ids")]
    pub input_ids: String,
    #[serde(default)]
    pub attention_mask: Option<String>,
    /// Graph output name.
    pub output: String,
    #[serde(default)]
    pub pooling: Pooling,
    /// L2-normalise each embedding (the cosine scores assume unit vectors either way).
    #[serde(default = "default_true")]
    pub normalize: bool,
    /// SigLIP's learned `logit_scale` (already exponentiated) and `logit_bias`, when known:
    /// `sigmoid(scale * cos + bias)` is the model's own match probability.
    #[serde(default)]
    pub logit_scale: Option<f32>,
    #[serde(default)]
    pub logit_bias: Option<f32>,
    /// Prompt templates with `{}` for the text, e.g. `"a photo of a {}."`; when given, a
    /// text's embedding is the normalised mean over its templates.
    #[serde(default)]
    pub templates: Vec<String>,
    /// Texts per ONNX run.
    #[serde(default = "default_batch_size")]
    pub batch_size: usize,
}

fn default_max_length() -> usize {
    64
}
fn default_input_ids() -> String {
    "input_ids".into()
}
fn default_true() -> bool {
    true
}
fn default_batch_size() -> usize {
    32
}

impl TowerSpec {
    pub fn read(model_dir: &Path) -> Result<TowerSpec, TextError> {
        let path = model_dir.join(SPEC_FILE);
        let text = std::fs::read_to_string(&path).map_err(|e| TextError::Model {
            path: path.clone(),
            message: format!("cannot read it ({e}); a model directory holds {MODEL_FILE}, {TOKENIZER_FILE} and {SPEC_FILE} (see deploy/models/README.md)"),
        })?;
        let spec: TowerSpec = serde_json::from_str(&text).map_err(|e| TextError::Model {
            path: path.clone(),
            message: format!("not a valid tower description: {e}"),
        })?;
        spec.validate()
            .map_err(|message| TextError::Model { path, message })?;
        Ok(spec)
    }

    fn validate(&self) -> Result<(), String> {
        if self.embedding_space.trim().is_empty() {
            return Err("`embedding_space` is empty".into());
        }
        if self.embedding_dim == 0 {
            return Err("`embedding_dim` is 0".into());
        }
        if !(2..=4096).contains(&self.max_length) {
            return Err(format!(
                "`max_length` {} is outside 2..=4096",
                self.max_length
            ));
        }
        if self.append_eos && self.eos_id.is_none() {
            return Err("`append_eos` is set but `eos_id` is not".into());
        }
        if self.batch_size == 0 {
            return Err("`batch_size` is 0".into());
        }
        if let Some(t) = self.templates.iter().find(|t| !t.contains("{}")) {
            return Err(format!("template {t:?} has no `{{}}` for the text"));
        }
        Ok(())
    }
}

/// The canonical form of a query text: what is tokenized and what the cache is keyed by.
/// Lower-casing, dropping ASCII punctuation and collapsing whitespace follow `spec`
/// (SigLIP's own tokenizer: lower-case, drop `string.punctuation`, collapse and trim).
/// `scripts/make-tiny-text-tower.py` and `deploy/models/export_siglip_text.py` implement
/// the same rules.
pub fn canonicalize(spec: &TowerSpec, text: &str) -> String {
    if !spec.collapse_whitespace {
        let kept = text
            .chars()
            .filter(|c| !(spec.strip_punctuation && c.is_ascii_punctuation()));
        return if spec.lowercase {
            kept.collect::<String>().to_lowercase()
        } else {
            kept.collect()
        };
    }
    let mut out = String::with_capacity(text.len());
    for word in text.split_whitespace() {
        let word: String = word
            .chars()
            .filter(|c| !(spec.strip_punctuation && c.is_ascii_punctuation()))
            .collect();
        let word = if spec.lowercase {
            word.to_lowercase()
        } else {
            word
        };
        if word.is_empty() {
            continue;
        }
        if !out.is_empty() {
            out.push(' ');
        }
        out.push_str(&word);
    }
    out
}
