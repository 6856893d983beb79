//! The text tower: a SigLIP-family text encoder run in process with ONNX Runtime.
//!
//! A model directory holds `text.onnx`, `tokenizer.json` and `text_tower.json` (see
//! [`TowerSpec`] and `deploy/models/README.md`). Texts are canonicalised, tokenized to a
//! fixed length, encoded in batches, pooled and normalised; results are cached by their
//! canonical form. The same code loads the tiny test tower and the real ones.
//!
//! ONNX Runtime is loaded from a shared library at run time (`ort`'s `load-dynamic`):
//! nothing is downloaded. [`find_runtime`] says where it looks.

mod cache;
mod spec;

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::session::Session;
use ort::value::Tensor;
use tokenizers::Tokenizer;

pub use cache::EmbeddingCache;
pub use spec::{MODEL_FILE, Pooling, SPEC_FILE, Side, TOKENIZER_FILE, TowerSpec, canonicalize};

/// Longest text accepted, in bytes, before canonicalisation.
pub const MAX_TEXT_BYTES: usize = 4096;
/// Most texts in one encode call.
pub const MAX_TEXTS: usize = 1024;
/// Default number of cached embeddings.
pub const DEFAULT_CACHE_ENTRIES: usize = 16_384;

#[derive(Debug, thiserror::Error)]
pub enum TextError {
    /// ONNX Runtime could not be found or loaded, or is too old.
    #[error("ONNX Runtime: {message}; {}", crate::onnx::RUNTIME_HINT)]
    Runtime { message: String },
    /// A model file is missing or does not fit its description.
    #[error("text tower {}: {message}", path.display())]
    Model { path: PathBuf, message: String },
    /// The caller's text is unusable (empty, too long, too many).
    #[error("{0}")]
    InvalidInput(String),
    /// ONNX Runtime failed while encoding.
    #[error("text encoding failed: {0}")]
    Inference(String),
}

pub use crate::onnx::find_runtime;

/// Where `scripts/setup-tools` puts the tiny test tower and ONNX Runtime in this checkout
/// (`LESV_TINY_TOWER` and `ORT_DYLIB_PATH` override them): `(model dir, runtime library)`.
/// For tests and benchmarks; the paths may not exist.
#[doc(hidden)]
pub fn dev_tiny_tower() -> (PathBuf, PathBuf) {
    (
        crate::onnx::dev_tool_path("LESV_TINY_TOWER", "models/tiny-text"),
        crate::onnx::dev_tool_path("ORT_DYLIB_PATH", "lib/libonnxruntime.so"),
    )
}

/// One text as the graph sees it: `max_length` ids and the attention mask (1 on the
/// text's own tokens, 0 on padding).
struct TokenRow {
    ids: Vec<i64>,
    mask: Vec<i64>,
}

/// A loaded text tower. Safe to share between threads: encoding runs under a lock (one
/// ONNX run at a time, each using ONNX Runtime's own thread pool).
pub struct TextTower {
    spec: TowerSpec,
    dir: PathBuf,
    tokenizer: Tokenizer,
    session: Mutex<Session>,
    cache: EmbeddingCache,
}

impl std::fmt::Debug for TextTower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("TextTower")
            .field("dir", &self.dir)
            .field("embedding_space", &self.spec.embedding_space)
            .field("embedding_dim", &self.spec.embedding_dim)
            .finish()
    }
}

impl TextTower {
    /// Loads the runtime (once per process), the tokenizer and the graph, then encodes a
    /// probe text to check that the output has the described shape. Every failure is an
    /// error that says what to fix; none panics.
    pub fn load(
        model_dir: &Path,
        runtime: &Path,
        cache_entries: usize,
    ) -> Result<TextTower, TextError> {
        let spec = TowerSpec::read(model_dir)?;
        let tokenizer_path = model_dir.join(TOKENIZER_FILE);
        if !tokenizer_path.exists() {
            return Err(TextError::Model {
                path: tokenizer_path,
                message: "missing (the HF `tokenizers` JSON of the tower)".into(),
            });
        }
        let mut tokenizer =
            Tokenizer::from_file(&tokenizer_path).map_err(|e| TextError::Model {
                path: tokenizer_path.clone(),
                message: format!("not a valid tokenizer: {e}"),
            })?;
        // The tokenizer truncates (keeping the special tokens its post-processor adds, as
        // HF's `truncation=True` does), leaving room for an appended end-of-sequence; we pad.
        let room = spec.max_length - usize::from(spec.append_eos);
        tokenizer
            .with_truncation(Some(tokenizers::TruncationParams {
                max_length: room,
                direction: match spec.truncation_side {
                    Side::Left => tokenizers::TruncationDirection::Left,
                    Side::Right => tokenizers::TruncationDirection::Right,
                },
                ..Default::default()
            }))
            .map(|t| t.with_padding(None))
            .map_err(|e| TextError::Model {
                path: tokenizer_path.clone(),
                message: format!("cannot truncate to {room} tokens: {e}"),
            })?;
        let model_path = model_dir.join(MODEL_FILE);
        if !model_path.exists() {
            return Err(TextError::Model {
                path: model_path,
                message: "missing (the ONNX export of the text tower)".into(),
            });
        }
        let environment =
            crate::onnx::environment(runtime).map_err(|message| TextError::Runtime { message })?;
        let session = Session::builder(&environment)
            .and_then(|mut b| b.commit_from_file(&model_path))
            .map_err(|e| TextError::Model {
                path: model_path.clone(),
                message: format!("ONNX Runtime cannot load it: {e}"),
            })?;
        check_names(&session, &spec, &model_path)?;
        let tower = TextTower {
            spec,
            dir: model_dir.into(),
            tokenizer,
            session: Mutex::new(session),
            cache: EmbeddingCache::new(cache_entries),
        };
        // Probe: the output must be finite and `embedding_dim` wide.
        let probe = tower
            .run(&[tower.ids_of_canonical(&canonicalize(&tower.spec, "a photo"))?])
            .map_err(|e| TextError::Model {
                path: model_path.clone(),
                message: format!("probe encoding failed: {e}"),
            })?;
        if probe.iter().any(|v| !v.is_finite()) {
            return Err(TextError::Model {
                path: model_path,
                message: "the probe encoding holds NaN or infinite values".into(),
            });
        }
        Ok(tower)
    }

    pub fn spec(&self) -> &TowerSpec {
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

    pub fn cache(&self) -> &EmbeddingCache {
        &self.cache
    }

    /// The fixed-length token ids the graph sees for `text` (canonicalised, tokenized,
    /// end-of-sequence appended when configured, truncated, padded).
    pub fn token_ids(&self, text: &str) -> Result<Vec<i64>, TextError> {
        let canonical = canonicalize(&self.spec, text);
        Ok(self.ids_of_canonical(&canonical)?.ids)
    }

    fn ids_of_canonical(&self, canonical: &str) -> Result<TokenRow, TextError> {
        let spec = &self.spec;
        let encoding = self
            .tokenizer
            .encode(canonical, spec.add_special_tokens)
            .map_err(|e| TextError::Inference(format!("tokenizer: {e}")))?;
        let mut ids: Vec<i64> = encoding.get_ids().iter().map(|&i| i as i64).collect();
        let eos = spec.eos_id.filter(|_| spec.append_eos).map(i64::from);
        let room = spec.max_length - usize::from(eos.is_some());
        if ids.len() > room {
            match spec.truncation_side {
                Side::Right => ids.truncate(room),
                Side::Left => {
                    ids.drain(..ids.len() - room);
                }
            }
        }
        ids.extend(eos);
        let tokens = ids.len();
        let pads = spec.max_length - tokens;
        if spec.padding_side == Side::Left {
            ids.splice(0..0, std::iter::repeat_n(spec.pad_id as i64, pads));
        } else {
            ids.resize(spec.max_length, spec.pad_id as i64);
        }
        // The mask marks positions, not ids: a pad id can also be a real token (SigLIP
        // pads with its end-of-sequence `</s>`).
        let first = if spec.padding_side == Side::Left {
            pads
        } else {
            0
        };
        let mask = (0..spec.max_length)
            .map(|p| i64::from((first..first + tokens).contains(&p)))
            .collect();
        Ok(TokenRow { ids, mask })
    }

    /// Embeddings of `texts`, `(texts.len(), embedding_dim)` row-major, each unit length
    /// when the spec asks for normalisation. Cached per canonical text.
    pub fn encode(&self, texts: &[String]) -> Result<Vec<f32>, TextError> {
        if texts.len() > MAX_TEXTS {
            return Err(TextError::InvalidInput(format!(
                "{} texts in one request; at most {MAX_TEXTS}",
                texts.len()
            )));
        }
        let mut canonical = Vec::with_capacity(texts.len());
        for (i, text) in texts.iter().enumerate() {
            if text.len() > MAX_TEXT_BYTES {
                return Err(TextError::InvalidInput(format!(
                    "text {i} is {} bytes long; at most {MAX_TEXT_BYTES}",
                    text.len()
                )));
            }
            let c = canonicalize(&self.spec, text);
            if c.trim().is_empty() {
                return Err(TextError::InvalidInput(format!(
                    "text {i} ({text:?}) is empty after canonicalisation: give some words"
                )));
            }
            canonical.push(c);
        }
        let dim = self.spec.embedding_dim;
        let mut out = vec![0f32; texts.len() * dim];
        let mut missing: Vec<usize> = Vec::new();
        for (i, c) in canonical.iter().enumerate() {
            match self.cache.get(c) {
                Some(e) => out[i * dim..(i + 1) * dim].copy_from_slice(&e),
                None => missing.push(i),
            }
        }
        if missing.is_empty() {
            return Ok(out);
        }
        // Each missing text becomes one prompt per template (or itself).
        let templates: Vec<&str> = if self.spec.templates.is_empty() {
            vec!["{}"]
        } else {
            self.spec.templates.iter().map(String::as_str).collect()
        };
        let mut ids = Vec::with_capacity(missing.len() * templates.len());
        for &i in &missing {
            for t in &templates {
                let prompt = canonicalize(&self.spec, &t.replace("{}", &canonical[i]));
                ids.push(self.ids_of_canonical(&prompt)?);
            }
        }
        let mut encoded = Vec::with_capacity(ids.len() * dim);
        for batch in ids.chunks(self.spec.batch_size) {
            encoded.extend(self.run(batch)?);
        }
        for (slot, &i) in missing.iter().enumerate() {
            let mut mean = vec![0f32; dim];
            for t in 0..templates.len() {
                let row = &encoded[(slot * templates.len() + t) * dim..][..dim];
                let row = normalized(row, self.spec.normalize || templates.len() > 1);
                mean.iter_mut().zip(&row).for_each(|(m, v)| *m += v);
            }
            let mean = normalized(&mean, self.spec.normalize);
            self.cache.insert(canonical[i].clone(), &mean);
            out[i * dim..(i + 1) * dim].copy_from_slice(&mean);
        }
        Ok(out)
    }

    /// One ONNX run over `batch` (each `max_length` ids): pooled, unnormalised rows.
    fn run(&self, batch: &[TokenRow]) -> Result<Vec<f32>, TextError> {
        let spec = &self.spec;
        let (rows, len, dim) = (batch.len(), spec.max_length, spec.embedding_dim);
        let flat: Vec<i64> = batch.iter().flat_map(|r| r.ids.iter().copied()).collect();
        let infer = |e: ort::Error| TextError::Inference(e.to_string());
        let ids = Tensor::from_array(([rows, len], flat.clone())).map_err(infer)?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = match &spec.attention_mask {
            None => session.run(ort::inputs![spec.input_ids.as_str() => ids]),
            Some(mask_name) => {
                let mask: Vec<i64> = batch.iter().flat_map(|r| r.mask.iter().copied()).collect();
                let mask = Tensor::from_array(([rows, len], mask)).map_err(infer)?;
                session
                    .run(ort::inputs![spec.input_ids.as_str() => ids, mask_name.as_str() => mask])
            }
        }
        .map_err(infer)?;
        let value = outputs.get(&spec.output).ok_or_else(|| {
            TextError::Inference(format!(
                "the graph produced no output named {:?}",
                spec.output
            ))
        })?;
        let (shape, data) = value.try_extract_tensor::<f32>().map_err(infer)?;
        let shape: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
        let mismatch = || {
            TextError::Inference(format!(
                "output {:?} has shape {shape:?}; pooling {:?} with embedding_dim {dim} expects {}",
                spec.output,
                spec.pooling,
                if spec.pooling == Pooling::None {
                    format!("[{rows}, {dim}]")
                } else {
                    format!("[{rows}, L, {dim}]")
                }
            ))
        };
        match spec.pooling {
            Pooling::None => {
                if shape != [rows, dim] {
                    return Err(mismatch());
                }
                Ok(data.to_vec())
            }
            pooling => {
                if shape.len() != 3 || shape[0] != rows || shape[2] != dim {
                    return Err(mismatch());
                }
                let positions = shape[1];
                let mut out = Vec::with_capacity(rows * dim);
                for (r, row) in batch.iter().enumerate() {
                    let token = |p: usize| &data[(r * positions + p) * dim..][..dim];
                    match pooling {
                        Pooling::LastToken => out.extend_from_slice(token(positions - 1)),
                        Pooling::Eos => {
                            let eos = spec.eos_id.map(i64::from);
                            let p = row
                                .ids
                                .iter()
                                .zip(&row.mask)
                                .position(|(&i, &m)| m == 1 && Some(i) == eos)
                                .unwrap_or(positions - 1);
                            out.extend_from_slice(token(p.min(positions - 1)));
                        }
                        Pooling::Mean => {
                            let used: Vec<usize> = (0..positions.min(row.mask.len()))
                                .filter(|&p| row.mask[p] == 1)
                                .collect();
                            let mut mean = vec![0f32; dim];
                            for &p in &used {
                                mean.iter_mut().zip(token(p)).for_each(|(m, v)| *m += v);
                            }
                            let n = used.len().max(1) as f32;
                            out.extend(mean.iter().map(|m| m / n));
                        }
                        Pooling::None => unreachable!(),
                    }
                }
                Ok(out)
            }
        }
    }
}

fn normalized(row: &[f32], normalize: bool) -> Vec<f32> {
    if !normalize {
        return row.to_vec();
    }
    let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
    row.iter().map(|v| v / norm).collect()
}

/// The graph must have the inputs and output the spec names.
fn check_names(session: &Session, spec: &TowerSpec, model_path: &Path) -> Result<(), TextError> {
    let inputs: Vec<&str> = session.inputs().iter().map(|o| o.name()).collect();
    let outputs: Vec<&str> = session.outputs().iter().map(|o| o.name()).collect();
    let wanted = std::iter::once(spec.input_ids.as_str()).chain(spec.attention_mask.as_deref());
    for name in wanted {
        if !inputs.contains(&name) {
            return Err(TextError::Model {
                path: model_path.into(),
                message: format!(
                    "the graph has no input {name:?} (it has {inputs:?}); fix text_tower.json"
                ),
            });
        }
    }
    if let Some(extra) = inputs
        .iter()
        .find(|n| **n != spec.input_ids && Some(**n) != spec.attention_mask.as_deref())
    {
        return Err(TextError::Model {
            path: model_path.into(),
            message: format!(
                "the graph wants input {extra:?}, which text_tower.json does not name"
            ),
        });
    }
    if !outputs.contains(&spec.output.as_str()) {
        return Err(TextError::Model {
            path: model_path.into(),
            message: format!(
                "the graph has no output {:?} (it has {outputs:?}); fix text_tower.json",
                spec.output
            ),
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests;
