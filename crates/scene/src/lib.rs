//! Scene input: what a fusion job reads.
//!
//! Owns the nerfstudio `transforms.json` reader (PINHOLE cameras, OpenGL camera-to-world
//! poses), the ScanNet export reader (`color/ depth/ pose/ intrinsic/`, see `scannet.rs`), per-frame depth (16-bit PNG scaled by `depth_unit_scale_factor`, or `.npy`
//! metres), dense feature maps (`.npy` `(h, w, D)`, f16/f32), RGB images, and point
//! clouds (`.npy`, `.ply`). Depends on nothing else in the crate. Errors name the frame
//! and the file.

mod access;
mod images;
pub mod npy;
pub mod ply;
mod scannet;
mod transforms;

use std::path::{Path, PathBuf};

pub use access::{Access, DEFAULT_MAX_IMAGE_PIXELS};
pub use images::{
    BilinearTaps, DepthMap, FeatureMap, RgbImage, rgb_png_bytes, write_png, write_rgb_png,
};
pub use images::{raster_cell, raster_index};
pub use transforms::{Frame, Intrinsics, Scene, read_scene, read_scene_with};

#[derive(Debug, thiserror::Error)]
pub enum SceneError {
    // The cause is in the message, not chained as a source, so `{:#}` prints it once.
    #[error("{path}: {cause}")]
    Io {
        path: PathBuf,
        cause: std::io::Error,
    },
    #[error("{path}: {reason}")]
    BadFile { path: PathBuf, reason: String },
    #[error("frame {frame} ({name}): {reason}")]
    BadFrame {
        frame: usize,
        name: String,
        reason: String,
    },
    #[error("{path}: {reason}")]
    BadScene { path: PathBuf, reason: String },
    /// Said the same whether the file exists or not: nothing about the host is revealed.
    #[error("{path}: is not a readable file inside the allowed root ({roots})")]
    Outside { path: PathBuf, roots: String },
}

impl SceneError {
    pub fn io(path: &Path, source: std::io::Error) -> SceneError {
        SceneError::Io {
            path: path.into(),
            cause: source,
        }
    }
}

/// A file's extension, lower-cased ("" when it has none).
pub(crate) fn extension(path: &Path) -> String {
    path.extension()
        .and_then(|e| e.to_str())
        .unwrap_or("")
        .to_ascii_lowercase()
}

/// Reads an `(N, 3)` point cloud from `.npy` (any float type) or `.ply` (vertex x y z).
pub fn read_points(path: &Path) -> Result<Vec<[f32; 3]>, SceneError> {
    let ext = extension(path);
    let points = match ext.as_str() {
        "npy" => {
            let array = npy::read_f32(path)?;
            if array.shape.len() != 2 || array.shape[1] != 3 {
                return Err(SceneError::BadFile {
                    path: path.into(),
                    reason: format!("points must have shape (N, 3), found {:?}", array.shape),
                });
            }
            array
                .data
                .chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect()
        }
        "ply" => ply::read_points(path)?,
        _ => {
            return Err(SceneError::BadFile {
                path: path.into(),
                reason: "point files must be .npy (N, 3) or .ply".into(),
            });
        }
    };
    Ok(points)
}

/// Reads a `(C, D)` float matrix (label embeddings) from `.npy`.
pub fn read_matrix(path: &Path) -> Result<(usize, usize, Vec<f32>), SceneError> {
    let array = npy::read_f32(path)?;
    if array.shape.len() != 2 || array.shape[0] == 0 || array.shape[1] == 0 {
        return Err(SceneError::BadFile {
            path: path.into(),
            reason: format!(
                "expected a non-empty (C, D) matrix, found shape {:?}",
                array.shape
            ),
        });
    }
    Ok((array.shape[0], array.shape[1], array.data))
}
