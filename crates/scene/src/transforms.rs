//! nerfstudio `transforms.json`.

use std::path::{Path, PathBuf};

use glam::{DMat4, DVec3, DVec4};
use serde::Deserialize;

use super::SceneError;

/// Pinhole intrinsics in pixels, for an image of `width x height`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Intrinsics {
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
    pub width: u32,
    pub height: u32,
}

/// One posed frame, with its files resolved against the scene directory.
#[derive(Clone, Debug)]
pub struct Frame {
    pub index: usize,
    /// `file_path` as written in transforms.json (used to name the frame in errors).
    pub name: String,
    pub intrinsics: Intrinsics,
    /// Camera-to-world, OpenGL axes (camera looks down -Z, +Y up).
    pub cam_to_world: DMat4,
    pub world_to_cam: DMat4,
    pub image_path: PathBuf,
    pub depth_path: Option<PathBuf>,
    /// A monocular depth prior for reconstruction (`mono_depth_file_path`), see
    /// [`Frame::load_mono_depth`].
    pub mono_depth_path: Option<PathBuf>,
    pub feature_path: Option<PathBuf>,
    /// Metres per unit of a 16-bit depth PNG.
    pub depth_scale: f64,
    /// Where its files may be read from and how large they may be.
    pub access: super::Access,
}

impl Frame {
    /// A pinhole camera at `eye` looking down world -Z (+Y up), for geometry tests.
    #[doc(hidden)]
    pub fn looking_down_for_tests(eye: DVec3, width: u32, height: u32, focal: f64) -> Frame {
        let intrinsics = Intrinsics {
            fx: focal,
            fy: focal,
            cx: width as f64 / 2.0,
            cy: height as f64 / 2.0,
            width,
            height,
        };
        Frame::posed("test", intrinsics, DMat4::from_translation(eye))
    }

    /// A frame that is only a camera (no files): what a renderer looks through.
    pub fn posed(name: &str, intrinsics: Intrinsics, cam_to_world: DMat4) -> Frame {
        Frame {
            index: 0,
            name: name.into(),
            intrinsics,
            cam_to_world,
            world_to_cam: cam_to_world.inverse(),
            image_path: PathBuf::new(),
            depth_path: None,
            mono_depth_path: None,
            feature_path: None,
            depth_scale: 0.001,
            access: super::Access::default(),
        }
    }

    pub fn error(&self, reason: impl Into<String>) -> SceneError {
        SceneError::BadFrame {
            frame: self.index,
            name: self.name.clone(),
            reason: reason.into(),
        }
    }

    /// Camera centre in world coordinates.
    #[inline]
    pub fn position(&self) -> DVec3 {
        self.cam_to_world.w_axis.truncate()
    }

    /// World point -> (pixel u, pixel v, z-depth along the view axis). `None` behind the camera.
    // `#[inline]` on the per-sample helpers here and in images.rs: fusion and geometry
    // call them per voxel and per TSDF corner from other crates, where release builds
    // (no LTO) would not inline them otherwise (tsdf integration ran 2x slower).
    #[inline]
    pub fn project(&self, world: DVec3) -> Option<(f64, f64, f64)> {
        let cam = self.world_to_cam.transform_point3(world);
        let z = -cam.z; // OpenGL: the camera looks down -Z
        if z <= 1e-9 {
            return None;
        }
        let k = &self.intrinsics;
        // Pixel rows grow downwards, camera +Y points up.
        Some((k.fx * cam.x / z + k.cx, k.cy - k.fy * cam.y / z, z))
    }

    /// False only when the box `[lo, hi]` is certainly outside the frame's view: every corner
    /// is behind the camera, or every corner is in front and all project beyond the same
    /// image edge (with all corners in front, the box's image lies inside the hull of the
    /// corners' images).
    pub fn may_see_box(&self, lo: DVec3, hi: DVec3) -> bool {
        let (w, h) = (self.intrinsics.width as f64, self.intrinsics.height as f64);
        let mut outside = [true; 4]; // left, right, above, below
        let mut behind = 0;
        for p in box_corners(lo, hi) {
            let Some((u, v, _)) = self.project(p) else {
                behind += 1;
                continue;
            };
            outside[0] &= u < 0.0;
            outside[1] &= u >= w;
            outside[2] &= v < 0.0;
            outside[3] &= v >= h;
        }
        match behind {
            8 => false,   // wholly behind the camera
            1..8 => true, // straddles the camera plane: keep it, to be safe
            _ => !outside.iter().any(|&o| o),
        }
    }

    /// Pixel bounds `(u_min, u_max, v_min, v_max)` of the box's corners, or `None` when
    /// a corner is behind the camera. With all corners in front, the box's image lies
    /// inside these bounds.
    pub fn box_image_bounds(&self, lo: DVec3, hi: DVec3) -> Option<(f64, f64, f64, f64)> {
        let mut bounds = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for p in box_corners(lo, hi) {
            let (u, v, _) = self.project(p)?;
            bounds = (
                bounds.0.min(u),
                bounds.1.max(u),
                bounds.2.min(v),
                bounds.3.max(v),
            );
        }
        Some(bounds)
    }

    /// Pixel (u, v) at z-depth `z` -> world point. Inverse of [`project`](Self::project).
    #[inline]
    pub fn unproject(&self, u: f64, v: f64, z: f64) -> DVec3 {
        self.unproject_ray(self.ray_x(u), self.ray_y(v), z)
    }

    /// Camera x per metre of depth at image column `u`: the factor of
    /// [`unproject`](Self::unproject) that a whole column shares, so that a caller
    /// walking every pixel divides once a column and once a row, not twice a pixel.
    #[inline]
    pub fn ray_x(&self, u: f64) -> f64 {
        (u - self.intrinsics.cx) / self.intrinsics.fx
    }

    /// Camera y per metre of depth at image row `v` (see [`ray_x`](Self::ray_x)).
    #[inline]
    pub fn ray_y(&self, v: f64) -> f64 {
        -(v - self.intrinsics.cy) / self.intrinsics.fy
    }

    /// [`unproject`](Self::unproject) from [`ray_x`](Self::ray_x) and
    /// [`ray_y`](Self::ray_y): the same operations in the same order, so the same bits.
    #[inline]
    pub fn unproject_ray(&self, x: f64, y: f64, z: f64) -> DVec3 {
        self.cam_to_world
            .transform_point3(DVec3::new(x * z, y * z, -z))
    }
}

/// The eight corners of the box `[lo, hi]`.
fn box_corners(lo: DVec3, hi: DVec3) -> impl Iterator<Item = DVec3> {
    (0..8).map(move |corner| {
        DVec3::new(
            if corner & 1 == 0 { lo.x } else { hi.x },
            if corner & 2 == 0 { lo.y } else { hi.y },
            if corner & 4 == 0 { lo.z } else { hi.z },
        )
    })
}

#[derive(Clone, Debug)]
pub struct Scene {
    pub dir: PathBuf,
    pub frames: Vec<Frame>,
    /// `embedding_space` from transforms.json, when the producer recorded it.
    pub embedding_space: Option<String>,
    /// Sparse points of the scene (nerfstudio's `ply_file_path`, e.g. COLMAP's points),
    /// when given: reconstruction starts its voxels from them.
    pub points_path: Option<PathBuf>,
}

impl Scene {
    /// Refuses the scene unless every file its frames name passes `access` (a job's
    /// submission check; each file is checked again when it is opened).
    pub fn check_files(&self) -> Result<(), SceneError> {
        for frame in &self.frames {
            let files = [
                ("file_path", Some(&frame.image_path)),
                ("depth_file_path", frame.depth_path.as_ref()),
                ("mono_depth_file_path", frame.mono_depth_path.as_ref()),
                ("feature_file_path", frame.feature_path.as_ref()),
            ];
            for (what, path) in files {
                if let Some(path) = path {
                    frame
                        .access
                        .check(path)
                        .map_err(|e| frame.error(format!("{what}: {e}")))?;
                }
            }
        }
        if let (Some(path), Some(frame)) = (&self.points_path, self.frames.first()) {
            frame
                .access
                .check(path)
                .map_err(|e| frame.error(format!("ply_file_path: {e}")))?;
        }
        Ok(())
    }
}

#[derive(Deserialize)]
struct RawIntrinsics {
    camera_model: Option<String>,
    fl_x: Option<f64>,
    fl_y: Option<f64>,
    cx: Option<f64>,
    cy: Option<f64>,
    w: Option<f64>,
    h: Option<f64>,
    camera_angle_x: Option<f64>,
    k1: Option<f64>,
    k2: Option<f64>,
    k3: Option<f64>,
    k4: Option<f64>,
    p1: Option<f64>,
    p2: Option<f64>,
}

#[derive(Deserialize)]
struct RawFrame {
    file_path: Option<String>,
    transform_matrix: Option<Vec<Vec<f64>>>,
    depth_file_path: Option<String>,
    mono_depth_file_path: Option<String>,
    feature_file_path: Option<String>,
    depth_unit_scale_factor: Option<f64>,
    #[serde(flatten)]
    intrinsics: RawIntrinsics,
}

#[derive(Deserialize)]
struct RawTransforms {
    #[serde(flatten)]
    intrinsics: RawIntrinsics,
    depth_unit_scale_factor: Option<f64>,
    embedding_space: Option<String>,
    ply_file_path: Option<String>,
    frames: Vec<RawFrame>,
}

/// Reads `transforms.json` from `path` (the file, or the directory holding it), or a
/// ScanNet export; files may be read from anywhere.
pub fn read_scene(path: &Path) -> Result<Scene, SceneError> {
    read_scene_with(path, &super::Access::default())
}

/// [`read_scene`] with every file read through `access` (a job's confinement).
pub fn read_scene_with(path: &Path, access: &super::Access) -> Result<Scene, SceneError> {
    if path.is_dir()
        && !path.join("transforms.json").exists()
        && super::scannet::is_scannet_dir(path)
    {
        return super::scannet::read_scannet(path, access);
    }
    let file = if path.is_dir() {
        path.join("transforms.json")
    } else {
        path.to_path_buf()
    };
    if !file.is_file() {
        return Err(SceneError::BadScene {
            path: file,
            reason: "no such file: pass a scene directory holding transforms.json (nerfstudio layout) or ScanNet's color/ depth/ pose/ intrinsic/ folders, or the transforms.json itself".into(),
        });
    }
    let dir = file.parent().unwrap_or(Path::new(".")).to_path_buf();
    let text = access.read(&file)?;
    let bad_scene = |reason: String| SceneError::BadScene {
        path: file.clone(),
        reason,
    };
    let raw: RawTransforms = serde_json::from_slice(&text)
        .map_err(|e| bad_scene(format!("not a valid transforms.json: {e}")))?;
    if raw.frames.is_empty() {
        return Err(bad_scene("has no frames".into()));
    }
    let global_scale = raw.depth_unit_scale_factor.unwrap_or(0.001);
    if !(global_scale.is_finite() && global_scale > 0.0) {
        return Err(bad_scene(format!(
            "depth_unit_scale_factor {global_scale} must be a positive number"
        )));
    }
    let mut frames = Vec::with_capacity(raw.frames.len());
    for (index, rf) in raw.frames.into_iter().enumerate() {
        let name = rf.file_path.clone().unwrap_or_else(|| format!("#{index}"));
        let err = |reason: String| SceneError::BadFrame {
            frame: index,
            name: name.clone(),
            reason,
        };
        let file_path = rf
            .file_path
            .as_deref()
            .ok_or_else(|| err("has no file_path".into()))?;
        let intrinsics = resolve_intrinsics(&rf.intrinsics, &raw.intrinsics).map_err(err)?;
        let matrix = rf
            .transform_matrix
            .as_ref()
            .ok_or_else(|| err("has no transform_matrix".into()))?;
        let cam_to_world = parse_matrix(matrix).map_err(err)?;
        let world_to_cam = cam_to_world.inverse();
        if !world_to_cam.is_finite() {
            return Err(err("transform_matrix is not invertible".into()));
        }
        let depth_scale = rf.depth_unit_scale_factor.unwrap_or(global_scale);
        frames.push(Frame {
            index,
            name: name.clone(),
            intrinsics,
            cam_to_world,
            world_to_cam,
            image_path: dir.join(file_path),
            depth_path: rf.depth_file_path.map(|p| dir.join(p)),
            mono_depth_path: rf.mono_depth_file_path.map(|p| dir.join(p)),
            feature_path: rf.feature_file_path.map(|p| dir.join(p)),
            depth_scale,
            access: access.clone(),
        });
    }
    Ok(Scene {
        points_path: raw.ply_file_path.map(|p| dir.join(p)),
        dir,
        frames,
        embedding_space: raw.embedding_space,
    })
}

fn resolve_intrinsics(frame: &RawIntrinsics, global: &RawIntrinsics) -> Result<Intrinsics, String> {
    let pick = |f: Option<f64>, g: Option<f64>| f.or(g);
    let model = frame
        .camera_model
        .clone()
        .or_else(|| global.camera_model.clone())
        .unwrap_or_else(|| "PINHOLE".into());
    let distortion = [
        pick(frame.k1, global.k1),
        pick(frame.k2, global.k2),
        pick(frame.k3, global.k3),
        pick(frame.k4, global.k4),
        pick(frame.p1, global.p1),
        pick(frame.p2, global.p2),
    ];
    match model.as_str() {
        "PINHOLE" | "SIMPLE_PINHOLE" => {}
        // OPENCV with all-zero coefficients is a pinhole camera written by a generic exporter.
        "OPENCV" if distortion.iter().all(|d| d.unwrap_or(0.0) == 0.0) => {}
        other => {
            return Err(format!(
                "camera_model {other} is not supported: undistort the images to PINHOLE first (e.g. `ns-process-data` or COLMAP's image_undistorter)"
            ));
        }
    }
    let w = pick(frame.w, global.w).ok_or("no image width `w`")?;
    let h = pick(frame.h, global.h).ok_or("no image height `h`")?;
    if !(w >= 1.0
        && h >= 1.0
        && w.fract() == 0.0
        && h.fract() == 0.0
        && w <= 65536.0
        && h <= 65536.0)
    {
        return Err(format!(
            "image size {w} x {h} must be whole pixels in 1..=65536"
        ));
    }
    let fx = match (
        pick(frame.fl_x, global.fl_x),
        pick(frame.camera_angle_x, global.camera_angle_x),
    ) {
        (Some(f), _) => f,
        (None, Some(angle)) => 0.5 * w / (0.5 * angle).tan(),
        (None, None) => return Err("no focal length (`fl_x` or `camera_angle_x`)".into()),
    };
    let fy = pick(frame.fl_y, global.fl_y).unwrap_or(fx);
    let cx = pick(frame.cx, global.cx).unwrap_or(w / 2.0);
    let cy = pick(frame.cy, global.cy).unwrap_or(h / 2.0);
    for (name, v) in [("fl_x", fx), ("fl_y", fy), ("cx", cx), ("cy", cy)] {
        if !v.is_finite() {
            return Err(format!("{name} is not a finite number"));
        }
    }
    if fx <= 0.0 || fy <= 0.0 {
        return Err(format!(
            "focal lengths must be positive (fl_x {fx}, fl_y {fy})"
        ));
    }
    Ok(Intrinsics {
        fx,
        fy,
        cx,
        cy,
        width: w as u32,
        height: h as u32,
    })
}

fn parse_matrix(rows: &[Vec<f64>]) -> Result<DMat4, String> {
    if !(rows.len() == 4 || rows.len() == 3) || rows.iter().any(|r| r.len() != 4) {
        return Err("transform_matrix must be 4x4 (or 3x4)".into());
    }
    if rows.iter().flatten().any(|v| !v.is_finite()) {
        return Err("transform_matrix holds NaN or infinite values".into());
    }
    let row = |r: usize| {
        if r < rows.len() {
            DVec4::from_slice(&rows[r])
        } else {
            DVec4::new(0.0, 0.0, 0.0, 1.0)
        }
    };
    // transforms.json is row-major; glam is column-major.
    Ok(DMat4::from_cols_array_2d(&[
        row(0).to_array(),
        row(1).to_array(),
        row(2).to_array(),
        row(3).to_array(),
    ])
    .transpose())
}
