//! ScanNet's exported layout, as ScanNet's SensReader writes it:
//!
//! ```text
//! SCENE/color/N.jpg        colour frames
//! SCENE/depth/N.png        16-bit depth, millimetres (0 = invalid)
//! SCENE/pose/N.txt         4x4 camera-to-world, OpenCV axes (x right, y down, z forward)
//! SCENE/intrinsic/intrinsic_depth.txt   4x4 (fx, fy, cx, cy of the depth camera)
//! SCENE/features/N.npy     (h, w, D) features of colour frame N (LESV's addition)
//! ```
//!
//! Frames are the depth camera: its intrinsics, its resolution (read from the first
//! depth PNG). Colour and features are taken to cover the same field of view, which
//! holds for ScanNet's registered streams to within a few pixels. Frames whose pose is
//! not finite (ScanNet marks lost tracking with `-inf`) are skipped, with a warning.
//! An optional `SCENE/features/embedding_space.txt` names the features' embedding space.

use std::path::{Path, PathBuf};

use glam::{DMat4, DVec4};

use super::transforms::{Frame, Intrinsics, Scene};
use super::{Access, SceneError};

/// True when `dir` looks like a ScanNet export (pose/ and intrinsic/ folders).
pub fn is_scannet_dir(dir: &Path) -> bool {
    dir.join("pose").is_dir() && dir.join("intrinsic").is_dir()
}

fn read_matrix4(path: &Path, access: &Access) -> Result<DMat4, SceneError> {
    let text = String::from_utf8_lossy(&access.read(path)?).into_owned();
    let values: Vec<f64> = text
        .split_whitespace()
        .map(|t| t.parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| SceneError::BadFile {
            path: path.into(),
            reason: format!("not a 4x4 matrix of numbers: {e}"),
        })?;
    if values.len() != 16 {
        return Err(SceneError::BadFile {
            path: path.into(),
            reason: format!("holds {} numbers, a 4x4 matrix needs 16", values.len()),
        });
    }
    // Row-major in the file; glam is column-major.
    let rows: Vec<DVec4> = values
        .chunks(4)
        .map(|r| DVec4::new(r[0], r[1], r[2], r[3]))
        .collect();
    Ok(DMat4::from_cols(rows[0], rows[1], rows[2], rows[3]).transpose())
}

/// Frame numbers present in `dir/pose`, ascending.
fn frame_numbers(dir: &Path) -> Result<Vec<u64>, SceneError> {
    let pose_dir = dir.join("pose");
    let mut numbers: Vec<u64> = std::fs::read_dir(&pose_dir)
        .map_err(|e| SceneError::io(&pose_dir, e))?
        .filter_map(|e| e.ok())
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            name.strip_suffix(".txt")?.parse::<u64>().ok()
        })
        .collect();
    numbers.sort_unstable();
    Ok(numbers)
}

fn png_size(path: &Path, access: &Access) -> Result<(u32, u32), SceneError> {
    let file = access.open(path)?;
    let reader = png::Decoder::new(std::io::BufReader::new(file))
        .read_info()
        .map_err(|e| SceneError::BadFile {
            path: path.into(),
            reason: format!("not a readable PNG: {e}"),
        })?;
    let info = reader.info();
    Ok((info.width, info.height))
}

pub fn read_scannet(dir: &Path, access: &Access) -> Result<Scene, SceneError> {
    let bad = |reason: String| SceneError::BadScene {
        path: dir.into(),
        reason,
    };
    let k = read_matrix4(&dir.join("intrinsic/intrinsic_depth.txt"), access)?;
    let (fx, fy, cx, cy) = (k.x_axis.x, k.y_axis.y, k.z_axis.x, k.z_axis.y);
    if ![fx, fy, cx, cy].iter().all(|v| v.is_finite()) || fx <= 0.0 || fy <= 0.0 {
        return Err(bad(format!(
            "intrinsic_depth.txt: fx {fx}, fy {fy}, cx {cx}, cy {cy} are not a pinhole camera"
        )));
    }
    let numbers = frame_numbers(dir)?;
    if numbers.is_empty() {
        return Err(bad("pose/ holds no N.txt files".into()));
    }
    let first_depth = dir.join(format!("depth/{}.png", numbers[0]));
    let (width, height) = png_size(&first_depth, access)?;
    let intrinsics = Intrinsics {
        fx,
        fy,
        cx,
        cy,
        width,
        height,
    };
    // OpenCV camera (looks down +Z, y down) -> the OpenGL convention of `Frame`.
    let flip = DMat4::from_diagonal(DVec4::new(1.0, -1.0, -1.0, 1.0));
    let mut frames = Vec::with_capacity(numbers.len());
    let mut skipped = 0;
    for n in numbers {
        let pose_path = dir.join(format!("pose/{n}.txt"));
        let pose = read_matrix4(&pose_path, access)?;
        if !pose.to_cols_array().iter().all(|v| v.is_finite()) {
            skipped += 1;
            continue;
        }
        let cam_to_world = pose * flip;
        let existing = |p: PathBuf| p.exists().then_some(p);
        let image_path = ["jpg", "png"]
            .iter()
            .map(|ext| dir.join(format!("color/{n}.{ext}")))
            .find(|p| p.exists())
            .unwrap_or_else(|| dir.join(format!("color/{n}.jpg")));
        frames.push(Frame {
            index: frames.len(),
            name: format!("frame {n}"),
            intrinsics,
            cam_to_world,
            world_to_cam: cam_to_world.inverse(),
            image_path,
            depth_path: Some(dir.join(format!("depth/{n}.png"))),
            mono_depth_path: None,
            feature_path: existing(dir.join(format!("features/{n}.npy"))),
            depth_scale: 0.001,
            access: access.clone(),
        });
    }
    if skipped > 0 {
        tracing::warn!(scene = %dir.display(), skipped, "frames with a non-finite pose (lost tracking) skipped");
    }
    if frames.is_empty() {
        return Err(bad("every pose is invalid (non-finite)".into()));
    }
    let embedding_space = access
        .read(&dir.join("features/embedding_space.txt"))
        .ok()
        .map(|s| String::from_utf8_lossy(&s).trim().to_string())
        .filter(|s| !s.is_empty());
    Ok(Scene {
        points_path: None,
        dir: dir.into(),
        frames,
        embedding_space,
    })
}
