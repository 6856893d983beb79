//! Monocular depth from one image: a Depth Anything V2-shaped tower run with ONNX
//! Runtime, the prior reconstruction trains against (`lesv fuse --depth-model DIR`).
//!
//! A model directory holds `depth.onnx` and `depth_tower.json` ([`DepthTowerSpec`];
//! `deploy/models/export_depth_anything.py` writes both). An image is resized (bilinear)
//! by whichever of `input_size / width` and `input_size / height` is nearer 1, both
//! sides rounded to multiples of `resolution_step` (Depth Anything's processor:
//! `keep_aspect_ratio`, `ensure_multiple_of` 14, size 518), normalised per channel, and
//! run; the `(1, H, W)` or `(1, 1, H, W)` output is returned
//! as relative inverse depth at that resolution (a `depth` output is inverted).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::session::Session;
use ort::value::Tensor;
use serde::{Deserialize, Serialize};

use lesv_scene::{DepthMap, RgbImage};

/// Name of the description file inside a model directory.
pub const SPEC_FILE: &str = "depth_tower.json";
/// Name of the ONNX graph inside a model directory.
pub const MODEL_FILE: &str = "depth.onnx";

#[derive(Debug, thiserror::Error)]
pub enum DepthError {
    #[error("ONNX Runtime: {message}; {}", crate::onnx::RUNTIME_HINT)]
    Runtime { message: String },
    #[error("depth tower {}: {message}", path.display())]
    Model { path: PathBuf, message: String },
    #[error("depth inference failed: {0}")]
    Inference(String),
}

/// What the graph's output is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum OutputKind {
    /// Relative inverse depth, larger nearer (Depth Anything V2, MiDaS).
    Disparity,
    /// Depth (metric models); inverted on the way out.
    Depth,
}

/// The contents of `depth_tower.json`.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DepthTowerSpec {
    /// The processor's target size (Depth Anything V2: 518), see the module's comment.
    pub input_size: usize,
    /// Both sides are rounded to multiples of this (its ViT patch: 14).
    pub resolution_step: usize,
    /// Per-channel normalisation of RGB in `[0, 1]` (ImageNet's for Depth Anything).
    pub mean: [f32; 3],
    pub std: [f32; 3],
    /// Graph input name (`(1, 3, H, W)` float32).
    #[serde(default = "default_input")]
    pub input: String,
    /// Graph output name.
    pub output: String,
    pub output_kind: OutputKind,
}

fn default_input() -> String {
    "pixel_values".into()
}

impl DepthTowerSpec {
    pub fn read(dir: &Path) -> Result<DepthTowerSpec, DepthError> {
        let path = dir.join(SPEC_FILE);
        let model = |message: String| DepthError::Model {
            path: path.clone(),
            message,
        };
        let text = std::fs::read(&path).map_err(|e| {
            model(format!(
                "cannot read it ({e}); a depth tower directory holds {MODEL_FILE} and {SPEC_FILE} (deploy/models/README.md)"
            ))
        })?;
        let spec: DepthTowerSpec = serde_json::from_slice(&text)
            .map_err(|e| model(format!("not a valid depth tower description: {e}")))?;
        if !(1..=256).contains(&spec.resolution_step)
            || !(1..=4096).contains(&spec.input_size)
            || spec.input_size < spec.resolution_step
        {
            return Err(model(format!(
                "input_size {} (1 to 4096) must be at least resolution_step {} (1 to 256)",
                spec.input_size, spec.resolution_step
            )));
        }
        if spec.std.iter().any(|s| !(s.is_finite() && *s > 0.0))
            || spec.mean.iter().any(|m| !m.is_finite())
        {
            return Err(model("mean must be finite and std positive".into()));
        }
        Ok(spec)
    }
}

/// A loaded depth tower; inference runs under a lock.
pub struct DepthTower {
    spec: DepthTowerSpec,
    session: Mutex<Session>,
    fingerprint: String,
}

impl std::fmt::Debug for DepthTower {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("DepthTower")
            .field("spec", &self.spec)
            .field("fingerprint", &self.fingerprint)
            .finish()
    }
}

/// Where `scripts/setup-tools` puts the tiny test depth tower (`LESV_TINY_DEPTH_TOWER`
/// overrides it). For tests and benchmarks; the path may not exist.
#[doc(hidden)]
pub fn dev_tiny_depth_tower() -> PathBuf {
    crate::onnx::dev_tool_path("LESV_TINY_DEPTH_TOWER", "models/tiny-depth")
}

/// The probe a tower directory's `reference.json` holds (written by
/// `scripts/make-tiny-depth-tower.py` and `deploy/models/export_depth_anything.py`): an
/// image and the output the tower must give on it. For tests.
#[doc(hidden)]
pub fn read_reference(dir: &Path) -> Result<(RgbImage, DepthMap), String> {
    let path = dir.join("reference.json");
    let text = std::fs::read(&path).map_err(|e| format!("{}: {e}", path.display()))?;
    let value: serde_json::Value = serde_json::from_slice(&text).map_err(|e| e.to_string())?;
    let number = |v: &serde_json::Value| v.as_u64().ok_or("not a number");
    let (width, height) = (
        number(&value["width"])? as u32,
        number(&value["height"])? as u32,
    );
    let bytes: Vec<u8> = value["image_rgb"]
        .as_array()
        .ok_or("no image_rgb")?
        .iter()
        .map(|v| number(v).map(|b| b as u8))
        .collect::<Result<_, _>>()?;
    let shape = value["shape"].as_array().ok_or("no shape")?;
    let data: Vec<f32> = value["disparity"]
        .as_array()
        .ok_or("no disparity")?
        .iter()
        .map(|v| v.as_f64().map(|x| x as f32).ok_or("not a number"))
        .collect::<Result<_, _>>()?;
    let image = RgbImage {
        width,
        height,
        data: bytes.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
    };
    let output = DepthMap {
        width: number(&shape[1])? as u32,
        height: number(&shape[0])? as u32,
        data,
    };
    Ok((image, output))
}

impl DepthTower {
    /// Loads the runtime (once per process) and the graph, and checks it on a probe image.
    pub fn load(model_dir: &Path, runtime: &Path) -> Result<DepthTower, DepthError> {
        let spec = DepthTowerSpec::read(model_dir)?;
        let path = model_dir.join(MODEL_FILE);
        let model_error = |message: String| DepthError::Model {
            path: path.clone(),
            message,
        };
        let mut identity = std::fs::read(&path).map_err(|e| {
            model_error(format!(
                "cannot read it ({e}): the ONNX export of the depth model (deploy/models/export_depth_anything.py)"
            ))
        })?;
        // Large exports keep their weights beside the graph (`depth.onnx.data`), which
        // ONNX Runtime finds only when it loads the graph from its file.
        if let Ok(weights) = std::fs::read(model_dir.join(format!("{MODEL_FILE}.data"))) {
            identity.extend(weights);
        }
        let environment =
            crate::onnx::environment(runtime).map_err(|message| DepthError::Runtime { message })?;
        let session = Session::builder(&environment)
            .and_then(|mut b| b.commit_from_file(&path))
            .map_err(|e| model_error(format!("ONNX Runtime cannot load it: {e}")))?;
        let (inputs, outputs) = crate::onnx::io_names(&session);
        if inputs != [spec.input.clone()] || !outputs.contains(&spec.output) {
            return Err(model_error(format!(
                "the graph takes {inputs:?} and gives {outputs:?}; depth_tower.json names input {:?} and output {:?}",
                spec.input, spec.output
            )));
        }
        identity.extend(serde_json::to_vec(&spec).expect("serialisable"));
        let fingerprint = crate::onnx::fingerprint(&identity);
        let tower = DepthTower {
            spec,
            session: Mutex::new(session),
            fingerprint,
        };
        let probe = RgbImage {
            width: 32,
            height: 24,
            data: (0..32 * 24)
                .map(|i| [(i % 32 * 8) as u8, (i / 32 * 10) as u8, 128])
                .collect(),
        };
        tower
            .predict(&probe)
            .map_err(|e| model_error(format!("probe inference failed: {e}")))?;
        Ok(tower)
    }

    pub fn spec(&self) -> &DepthTowerSpec {
        &self.spec
    }

    /// Identifies the graph and its description.
    pub fn fingerprint(&self) -> &str {
        &self.fingerprint
    }

    /// The size an image is resized to: scaled as little as possible towards
    /// `input_size`, aspect kept, both sides rounded to the step (half to even, as the
    /// Python processor rounds).
    pub fn working_size(&self, width: u32, height: u32) -> (usize, usize) {
        let (step, size) = (
            self.spec.resolution_step as f64,
            self.spec.input_size as f64,
        );
        let (to_width, to_height) = (size / width.max(1) as f64, size / height.max(1) as f64);
        let scale = if (1.0 - to_width).abs() < (1.0 - to_height).abs() {
            to_width
        } else {
            to_height
        };
        let side = |s: u32| ((s as f64 * scale / step).round_ties_even().max(1.0) * step) as usize;
        (side(width), side(height))
    }

    /// Relative inverse depth of `image` at the working size; non-finite and
    /// non-positive values (no prediction) become 0.
    pub fn predict(&self, image: &RgbImage) -> Result<DepthMap, DepthError> {
        if image.width == 0 || image.height == 0 {
            return Err(DepthError::Inference("the image is empty".into()));
        }
        let (w, h) = self.working_size(image.width, image.height);
        let pixels = crate::onnx::planar_rgb(image, w, h, self.spec.mean, self.spec.std);
        let infer = |e: ort::Error| DepthError::Inference(e.to_string());
        let input = Tensor::from_array(([1usize, 3, h, w], pixels)).map_err(infer)?;
        let mut session = self.session.lock().unwrap_or_else(|p| p.into_inner());
        let outputs = session
            .run(ort::inputs![self.spec.input.as_str() => input])
            .map_err(infer)?;
        let (shape, data) = outputs[self.spec.output.as_str()]
            .try_extract_tensor::<f32>()
            .map_err(infer)?;
        let dims: Vec<usize> = shape.iter().map(|&d| d as usize).collect();
        let (oh, ow) = match dims[..] {
            [1, oh, ow] | [1, 1, oh, ow] if oh > 0 && ow > 0 => (oh, ow),
            _ => {
                return Err(DepthError::Inference(format!(
                    "output {:?} has shape {dims:?}; expected (1, H, W) or (1, 1, H, W)",
                    self.spec.output
                )));
            }
        };
        let kind = self.spec.output_kind;
        let data = data
            .iter()
            .map(|&v| {
                let v = match kind {
                    OutputKind::Disparity => v,
                    OutputKind::Depth => 1.0 / v,
                };
                if v.is_finite() && v > 0.0 { v } else { 0.0 }
            })
            .collect();
        Ok(DepthMap {
            width: ow as u32,
            height: oh as u32,
            data,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn runtime() -> PathBuf {
        crate::text::dev_tiny_tower().1
    }

    #[test]
    fn the_tiny_tower_matches_python_onnxruntime() {
        let dir = dev_tiny_depth_tower();
        let (image, want) = read_reference(&dir).expect(
            "the tiny depth tower (scripts/setup-tools, or scripts/make-tiny-depth-tower.py)",
        );
        let got = DepthTower::load(&dir, &runtime())
            .unwrap()
            .predict(&image)
            .unwrap();
        assert_eq!((got.width, got.height), (want.width, want.height));
        let worst = got
            .data
            .iter()
            .zip(&want.data)
            .map(|(a, b)| (a - b).abs() / b.abs().max(1e-3))
            .fold(0.0f32, f32::max);
        assert!(worst < 1e-3, "largest relative difference {worst}");
        assert!(got.data.iter().all(|v| *v > 0.0));
    }

    #[test]
    fn a_bad_description_or_graph_is_refused_with_its_reason() {
        let dir = tempfile::tempdir().unwrap();
        let error = DepthTower::load(dir.path(), &runtime())
            .unwrap_err()
            .to_string();
        assert!(
            error.contains("depth_tower.json") && error.contains("cannot read"),
            "{error}"
        );
        let spec = std::fs::read(dev_tiny_depth_tower().join(SPEC_FILE)).unwrap();
        std::fs::write(dir.path().join(SPEC_FILE), &spec).unwrap();
        let error = DepthTower::load(dir.path(), &runtime())
            .unwrap_err()
            .to_string();
        assert!(error.contains("depth.onnx"), "{error}");
        std::fs::write(dir.path().join(MODEL_FILE), b"not a graph").unwrap();
        let error = DepthTower::load(dir.path(), &runtime())
            .unwrap_err()
            .to_string();
        assert!(error.contains("cannot load"), "{error}");
        let mut bad: serde_json::Value = serde_json::from_slice(&spec).unwrap();
        bad["resolution_step"] = 0.into();
        std::fs::write(dir.path().join(SPEC_FILE), bad.to_string()).unwrap();
        let error = DepthTower::load(dir.path(), &runtime())
            .unwrap_err()
            .to_string();
        assert!(error.contains("resolution_step"), "{error}");
    }
}
