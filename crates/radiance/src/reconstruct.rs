//! A scene's frames without depth get depth rendered from a field trained on all its
//! frames' colours: the build pipeline's reconstruction stage.
//!
//! In `work_dir` (kept between attempts of a job):
//! - `checkpoint/`: the field and iteration at the last adaptation that was a multiple
//!   of `checkpoint_every`, with the options and scene it belongs to; a later run with
//!   the same ones resumes there (exactly, see `train.rs`);
//! - `field/`: the trained field (`store.rs` layout), for `--svraster` to reuse;
//! - `depth/<frame>.npy`: each depth-free frame's rendered z-depth, float32 metres.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::DVec3;
use lesv_gpu::ComputeDevice;
use lesv_scene::{DepthMap, Frame, Scene, npy};
use lesv_volume::RootCube;
use serde::{Deserialize, Serialize};

use crate::depth::FieldRenderer;
use crate::field::Field;
use crate::kernel::{KernelError, kernel};
use crate::octree::uniform_leaves;
use crate::store;
use crate::train::{Target, TrainOptions, TrainStatus, Trainer};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct ReconstructOptions {
    pub train: TrainOptions,
    /// SH degree of the colour (0 to 3).
    pub sh_degree: usize,
    /// Octree level of the initial dense grid over the scene's bound.
    pub init_level: u32,
    /// Raw density the grid starts at. SVRaster starts at -10 (empty) and trains 20 000
    /// full-image iterations; with a CPU's budget of a few epochs a faint fog (-6, about 2 %
    /// opacity per voxel) lets the gradient reach the surfaces first: on the 48-view
    /// synthetic room, 97 % of pixels get a depth after 400 iterations, against 40 % from -10.
    pub density_init: f32,
    /// Scales the bound found from the cameras (SVRaster's `bound_scale`).
    pub bound_scale: f64,
    /// Checkpoint at every adaptation that is a multiple of this many iterations (0: never).
    pub checkpoint_every: usize,
    /// Rendered depth maps are at most this many samples wide.
    pub depth_width: u32,
    /// Evaluation: every this-many-th frame (the last of each group) is left out of
    /// training and the trained field's PSNR on it is reported (0: train on all, as a
    /// build should; SVRaster's `test_every` is 8).
    pub hold_out_every: usize,
    /// Frames with a monocular prior take their fusion depth from it, mapped onto the
    /// field's depth per view, where the two agree ([`crate::prior::depth_from_prior`]);
    /// off, fusion takes the field's median depth alone. Rendering only: a checkpoint
    /// trained with either serves both.
    pub depth_from_prior: bool,
    /// Where rays are composited while training (`auto`: a real GPU when there is one).
    /// Not part of what a checkpoint belongs to: training resumes on any device.
    #[serde(skip)]
    pub device: ComputeDevice,
}

impl Default for ReconstructOptions {
    fn default() -> Self {
        ReconstructOptions {
            train: TrainOptions::default(),
            sh_degree: 3,
            init_level: 5,
            density_init: -6.0,
            bound_scale: 1.0,
            checkpoint_every: 500,
            depth_width: 320,
            hold_out_every: 0,
            depth_from_prior: true,
            device: ComputeDevice::Auto,
        }
    }
}

impl ReconstructOptions {
    /// Refuses options that cannot train, or would train without end or memory bound.
    pub fn validate(&self) -> Result<(), String> {
        let t = &self.train;
        let checks: [(bool, String); 11] = [
            (
                (1..=1_000_000).contains(&t.iterations),
                format!("iterations {} must be 1 to 1000000", t.iterations),
            ),
            (
                self.sh_degree <= crate::sh::MAX_DEGREE,
                format!("sh_degree {} must be 0 to 3", self.sh_degree),
            ),
            (
                (1..=MAX_INIT_LEVEL).contains(&self.init_level),
                format!("init_level {} must be 1 to {MAX_INIT_LEVEL}", self.init_level),
            ),
            (
                (1..=4096).contains(&t.patches) && (1..=64).contains(&t.patch),
                format!("patches {} (1 to 4096) of {} pixels (1 to 64)", t.patches, t.patch),
            ),
            (
                (1..=16).contains(&t.samples),
                format!("samples {} must be 1 to 16", t.samples),
            ),
            (
                [t.ssim_weight, t.inside_weight].iter().all(|w| w.is_finite() && *w >= 0.0),
                "ssim_weight and inside_weight must be finite and not negative".into(),
            ),
            (
                [t.distortion_weight, t.ascending_weight, t.depth_prior_weight, t.normal_prior_weight]
                    .iter()
                    .all(|w| w.is_finite() && *w >= 0.0),
                "distortion_weight, ascending_weight, depth_prior_weight and normal_prior_weight must be finite and not negative".into(),
            ),
            (
                (0.0..=1.0).contains(&t.depth_prior_from)
                    && t.depth_prior_end_mult > 0.0
                    && t.depth_prior_end_mult <= 1.0,
                format!(
                    "depth_prior_from {} must be 0 to 1 (and depth_prior_end_mult in (0, 1])",
                    t.depth_prior_from
                ),
            ),
            (
                [t.density_lr, t.sh0_lr, t.shs_lr].iter().all(|r| r.is_finite() && *r >= 0.0),
                "learning rates must be finite and not negative".into(),
            ),
            (
                t.adapt_every >= 1 && (1..=MAX_VOXELS).contains(&t.max_voxels),
                format!("adapt_every must be at least 1 and max_voxels 1 to {MAX_VOXELS}"),
            ),
            (
                self.bound_scale.is_finite()
                    && self.bound_scale > 0.0
                    && self.depth_width >= 1
                    && self.density_init.is_finite()
                    && t.near.is_finite()
                    && t.near >= 0.0,
                "bound_scale must be positive, depth_width at least 1, density_init finite and near not negative".into(),
            ),
        ];
        match checks.into_iter().find(|(ok, _)| !ok) {
            Some((_, why)) => Err(format!("reconstruction: {why}")),
            None => Ok(()),
        }
    }
}

/// Deepest initial grid: 2^21 voxels before the frustum cull.
pub const MAX_INIT_LEVEL: u32 = 7;
/// Most voxels a field may grow to (about 3.5 GB of parameters at SH degree 3).
pub const MAX_VOXELS: usize = 16_000_000;

#[derive(Debug, thiserror::Error)]
pub enum ReconstructError {
    #[error(transparent)]
    Scene(#[from] lesv_scene::SceneError),
    #[error("training: {0}")]
    Kernel(#[from] KernelError),
    #[error(transparent)]
    Store(#[from] store::StoreError),
    #[error("{0}")]
    Invalid(String),
    #[error("cancelled")]
    Cancelled,
}

/// What reconstruction gives the build: the scene with its depth-free frames pointing at
/// rendered depth, the report, and the field (for the volume's radiance columns).
pub struct Reconstructed {
    pub scene: Scene,
    pub report: ReconstructReport,
    pub field: Field,
}

/// What reconstruction did, for the build report.
#[derive(Clone, Debug, Serialize)]
pub struct ReconstructReport {
    pub iterations: usize,
    /// The iteration training resumed at (0 when it started afresh).
    pub resumed_at: usize,
    pub loss: f32,
    pub psnr: f32,
    pub voxels: usize,
    /// The field's parameters in memory (grid points, corner links, SH), bytes.
    pub field_bytes: usize,
    pub frames_rendered: usize,
    /// Frames trained with a monocular depth prior.
    pub frames_with_prior: usize,
    /// Rendered frames whose fusion depth was sharpened by their prior
    /// (`depth_from_prior`; a view the prior cannot be fitted to keeps the field's).
    pub frames_depth_from_prior: usize,
    /// PSNR of the held-out frames (`hold_out_every`), dB.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub held_out_psnr: Option<f32>,
    pub seconds: f64,
    pub field_dir: PathBuf,
    /// Where training composited its rays: "cpu" or the GPU's name (none for an
    /// imported field).
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub device: String,
}

/// Whether any frame lacks depth (the scene needs reconstruction).
pub fn needs_reconstruction(scene: &Scene) -> bool {
    scene.frames.iter().any(|f| f.depth_path.is_none())
}

/// The cube training starts from: with sparse points, their bound (the 1st to 99th
/// percentile per axis, padded by 5 %); else, as SVRaster's default, from the cameras:
/// for a forward-facing capture (every pair of views within 90 degrees) a cube ahead
/// of them, otherwise the cameras' centre with twice their largest distance from it
/// (SVRaster's `camera_max` with `bound_scale` 2, its indoor setting).
pub fn initial_bound(frames: &[Frame], points: Option<&[[f32; 3]]>, scale: f64) -> RootCube {
    let (centre, radius) = match points.filter(|p| p.len() >= 8) {
        Some(points) => {
            let axis = |a: usize| {
                let mut v: Vec<f64> = points.iter().map(|p| p[a] as f64).collect();
                v.sort_by(f64::total_cmp);
                (v[v.len() / 100], v[v.len() - 1 - v.len() / 100])
            };
            let (x, y, z) = (axis(0), axis(1), axis(2));
            let lo = DVec3::new(x.0, y.0, z.0);
            let hi = DVec3::new(x.1, y.1, z.1);
            ((lo + hi) * 0.5, 0.5 * 1.05 * (hi - lo).max_element())
        }
        None => {
            let positions: Vec<DVec3> = frames.iter().map(|f| f.position()).collect();
            let looks: Vec<DVec3> = frames
                .iter()
                .map(|f| -f.cam_to_world.z_axis.truncate().normalize())
                .collect();
            let centre = positions.iter().sum::<DVec3>() / positions.len() as f64;
            // One camera, or one position turning (no baseline, so no depth from
            // parallax either): a unit of the scene's own scale, rather than nothing.
            let spread = positions
                .iter()
                .map(|p| p.distance(centre))
                .fold(0.0, f64::max);
            let spread = if spread > 1e-6 { spread } else { 0.5 };
            let forward = looks.iter().all(|a| looks.iter().all(|b| a.dot(*b) > 0.0));
            if forward {
                let look = (looks.iter().sum::<DVec3>()).normalize();
                let extent = 2.0 * spread;
                (centre + extent * look, 0.8 * extent)
            } else {
                (centre, 2.0 * spread)
            }
        }
    };
    let radius = radius * scale;
    RootCube {
        origin: centre - DVec3::splat(radius),
        root_size: 2.0 * radius,
    }
}

/// The leaves of `level` in `root` that some frame may see (the frustums' union), at
/// raw `density` and grey.
pub fn initial_field(
    frames: &[Frame],
    root: RootCube,
    level: u32,
    sh_degree: usize,
    density: f32,
) -> Field {
    let size = root.voxel_size(level);
    let keys = uniform_leaves(level)
        .into_iter()
        .filter(|&k| {
            let lo = root.centre(k) - DVec3::splat(0.5 * size);
            let hi = lo + DVec3::splat(size);
            frames.iter().any(|f| f.may_see_box(lo, hi))
        })
        .collect();
    Field::new(root, keys, sh_degree, density)
}

/// The frames' colours at their cameras' resolution.
fn targets_of(frames: &[Frame]) -> Result<Vec<Vec<[u8; 3]>>, ReconstructError> {
    frames
        .iter()
        .map(|frame| {
            let image = frame.load_rgb()?;
            let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
            let mut out = Vec::with_capacity((w * h) as usize);
            for row in 0..h {
                for col in 0..w {
                    let rgb = image
                        .at_image_pixel(col as f64 + 0.5, row as f64 + 0.5, w, h)
                        .unwrap_or([0; 3]);
                    out.push(rgb);
                }
            }
            Ok(out)
        })
        .collect()
}

/// A monocular depth model, for frames whose scene gives no prior of its own
/// (`mono_depth_file_path`): the build's ONNX depth tower.
pub trait MonoDepth: Sync {
    /// `frame`'s relative inverse depth (see [`Target::prior`]), at any resolution.
    fn disparity(&self, frame: &Frame) -> Result<DepthMap, String>;
    /// Identifies the model: a checkpoint trained with another is not resumed.
    fn fingerprint(&self) -> String;
}

/// Each frame's prior at its camera's resolution ([`prior_of`]).
fn priors_of(
    frames: &[Frame],
    model: Option<&dyn MonoDepth>,
) -> Result<Vec<Option<Vec<f32>>>, ReconstructError> {
    frames.iter().map(|frame| prior_of(frame, model)).collect()
}

/// `frame`'s prior at its camera's resolution: the scene's own (`mono_depth_file_path`)
/// or else `model`'s, if any.
fn prior_of(
    frame: &Frame,
    model: Option<&dyn MonoDepth>,
) -> Result<Option<Vec<f32>>, ReconstructError> {
    let map = match (frame.load_mono_depth()?, model) {
        (Some(map), _) => map,
        (None, Some(model)) => model
            .disparity(frame)
            .map_err(|e| ReconstructError::Invalid(format!("{}: {e}", frame.name)))?,
        (None, None) => return Ok(None),
    };
    Ok(Some(resample(
        &map,
        frame.intrinsics.width,
        frame.intrinsics.height,
    )))
}

/// `map` at `width x height` (both maps cover the whole image): bilinear where the four
/// neighbours are predictions, the nearest value elsewhere.
fn resample(map: &DepthMap, width: u32, height: u32) -> Vec<f32> {
    if (map.width, map.height) == (width, height) {
        return map.data.clone();
    }
    if map.width == 0 || map.height == 0 || map.data.len() != (map.width * map.height) as usize {
        return vec![f32::NAN; (width * height) as usize];
    }
    let (mw, mh) = (map.width as usize, map.height as usize);
    let at = |x: usize, y: usize| map.data[y.min(mh - 1) * mw + x.min(mw - 1)];
    let mut out = Vec::with_capacity((width * height) as usize);
    for row in 0..height {
        for col in 0..width {
            let x = ((col as f32 + 0.5) * mw as f32 / width as f32 - 0.5).max(0.0);
            let y = ((row as f32 + 0.5) * mh as f32 / height as f32 - 0.5).max(0.0);
            let (x0, y0) = (x as usize, y as usize);
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let corners = [
                at(x0, y0),
                at(x0 + 1, y0),
                at(x0, y0 + 1),
                at(x0 + 1, y0 + 1),
            ];
            let value = if corners.iter().all(|&v| crate::prior::is_prediction(v)) {
                let top = corners[0] * (1.0 - fx) + corners[1] * fx;
                let bottom = corners[2] * (1.0 - fx) + corners[3] * fx;
                top * (1.0 - fy) + bottom * fy
            } else {
                at((x + 0.5) as usize, (y + 0.5) as usize)
            };
            out.push(value);
        }
    }
    out
}

/// What a checkpoint belongs to: a resumed run must train the same thing.
#[derive(Clone, Serialize, Deserialize, PartialEq)]
struct CheckpointState {
    iteration: usize,
    options: ReconstructOptions,
    scene: String,
    frames: usize,
    /// Which priors it trained with (`files`, a model's fingerprint, or none).
    #[serde(default)]
    prior: Option<String>,
}

fn save_checkpoint(
    work_dir: &Path,
    field: &Field,
    state: &CheckpointState,
) -> Result<(), ReconstructError> {
    let (tmp, dir) = (work_dir.join("checkpoint.tmp"), work_dir.join("checkpoint"));
    let _ = std::fs::remove_dir_all(&tmp);
    store::save(field, &tmp, true)?;
    let path = tmp.join("state.json");
    std::fs::write(&path, serde_json::to_vec(state).expect("serialisable"))
        .map_err(|e| store::io(&path, e))?;
    // Swap in whole: a crash leaves either checkpoint (`.old` is read if it is the one).
    let old = work_dir.join("checkpoint.old");
    let _ = std::fs::remove_dir_all(&old);
    if dir.exists() {
        std::fs::rename(&dir, &old).map_err(|e| store::io(&dir, e))?;
    }
    std::fs::rename(&tmp, &dir).map_err(|e| store::io(&tmp, e))?;
    let _ = std::fs::remove_dir_all(&old);
    Ok(())
}

/// The checkpoint in `work_dir` that belongs to this run, if any (a damaged or foreign
/// one is ignored and replaced later).
fn load_checkpoint(work_dir: &Path, want: &CheckpointState) -> Option<(Field, usize)> {
    ["checkpoint", "checkpoint.old"].iter().find_map(|name| {
        let dir = work_dir.join(name);
        let state: CheckpointState =
            serde_json::from_slice(&std::fs::read(dir.join("state.json")).ok()?).ok()?;
        let same = state.options == want.options
            && state.scene == want.scene
            && state.frames == want.frames
            && state.prior == want.prior;
        if !same {
            tracing::warn!(dir = %dir.display(), "checkpoint of other options or another scene; training afresh");
            return None;
        }
        match store::load(&dir) {
            Ok(field) => Some((field, state.iteration)),
            Err(e) => {
                tracing::warn!(dir = %dir.display(), error = %e, "unreadable checkpoint; training afresh");
                None
            }
        }
    })
}

/// Trains a field on every frame's colours (resuming from `work_dir`'s checkpoint when
/// it matches), renders depth for the frames without it, and returns the scene with
/// those frames pointing at their rendered depth. Frames with a monocular depth prior
/// (their own, or `mono`'s) train with it. `progress` hears every iteration;
/// `cancelled` is asked between iterations.
pub fn reconstruct(
    scene: &Scene,
    options: &ReconstructOptions,
    mono: Option<&dyn MonoDepth>,
    work_dir: &Path,
    progress: &(dyn Fn(TrainStatus) + Sync),
    cancelled: &(dyn Fn() -> bool + Sync),
) -> Result<Reconstructed, ReconstructError> {
    let started = Instant::now();
    options.validate().map_err(ReconstructError::Invalid)?;
    if scene.frames.is_empty() {
        return Err(ReconstructError::Invalid("the scene has no frames".into()));
    }
    if options.hold_out_every > 1 && scene.frames.len() < options.hold_out_every {
        return Err(ReconstructError::Invalid(format!(
            "hold_out_every {} leaves no frame out of {}",
            options.hold_out_every,
            scene.frames.len()
        )));
    }
    std::fs::create_dir_all(work_dir).map_err(|e| store::io(work_dir, e))?;
    let images = targets_of(&scene.frames)?;
    let priors = priors_of(&scene.frames, mono)?;
    let frames_with_prior = priors.iter().filter(|p| p.is_some()).count();
    let prior = match mono {
        _ if frames_with_prior == 0 => None,
        Some(model) => Some(model.fingerprint()),
        None => Some("files".to_string()),
    };
    let held_out = |index: usize| {
        let every = options.hold_out_every;
        every > 1 && index % every == every - 1
    };
    let targets: Vec<Target> = scene
        .frames
        .iter()
        .zip(images.iter().zip(&priors))
        .enumerate()
        .filter(|(n, _)| !held_out(*n))
        .map(|(_, (frame, (rgb, prior)))| Target {
            frame,
            rgb,
            prior: prior.as_deref(),
        })
        .collect();
    let want = CheckpointState {
        iteration: 0,
        // The device is not saved (serde skip), so a checkpoint compares as if on auto;
        // how depth is rendered afterwards does not change what trains.
        options: ReconstructOptions {
            device: ComputeDevice::default(),
            depth_from_prior: true,
            ..options.clone()
        },
        scene: scene.dir.display().to_string(),
        frames: scene.frames.len(),
        prior,
    };
    let (field, resumed_at) = match load_checkpoint(work_dir, &want) {
        Some(found) => found,
        None => {
            let points = match &scene.points_path {
                Some(path) => {
                    scene.frames[0].access.check(path)?;
                    Some(lesv_scene::read_points(path)?)
                }
                None => None,
            };
            let root = initial_bound(&scene.frames, points.as_deref(), options.bound_scale);
            (
                initial_field(
                    &scene.frames,
                    root,
                    options.init_level,
                    options.sh_degree,
                    options.density_init,
                ),
                0,
            )
        }
    };
    if field.is_empty() {
        return Err(ReconstructError::Invalid(
            "no voxel of the initial grid is in any camera's view".into(),
        ));
    }
    let mut trainer = Trainer::new(field, &targets, options.train.clone(), resumed_at)
        .with_kernel(kernel(options.device)?);
    let device = trainer.device();
    let mut last = None;
    while !trainer.is_done() {
        if cancelled() {
            return Err(ReconstructError::Cancelled);
        }
        let status = trainer.step()?;
        progress(status);
        last = Some(status);
        let every = options.checkpoint_every;
        if every > 0
            && trainer.at_adaptation()
            && trainer.iteration().is_multiple_of(every)
            && !trainer.is_done()
        {
            let state = CheckpointState {
                iteration: trainer.iteration(),
                ..want.clone()
            };
            save_checkpoint(work_dir, trainer.field(), &state)?;
        }
    }
    let field = trainer.into_field();
    let held_out_frames: Vec<(&Frame, &[[u8; 3]])> = scene
        .frames
        .iter()
        .zip(&images)
        .enumerate()
        .filter(|(n, _)| held_out(*n))
        .map(|(_, (frame, rgb))| (frame, rgb.as_slice()))
        .collect();
    let held_out_psnr = (!held_out_frames.is_empty())
        .then(|| FieldRenderer::new(&field, &options.train).psnr(&held_out_frames));
    let field_dir = work_dir.join("field");
    let _ = std::fs::remove_dir_all(&field_dir);
    store::save(&field, &field_dir, true)?;
    let rendered = with_rendered_depth(scene, &field, options, &priors, work_dir)?;
    for name in ["checkpoint", "checkpoint.old", "checkpoint.tmp"] {
        let _ = std::fs::remove_dir_all(work_dir.join(name));
    }
    let status = last.unwrap_or(TrainStatus {
        iteration: resumed_at,
        iterations: options.train.iterations,
        loss: f32::NAN,
        psnr: f32::NAN,
        voxels: field.len(),
    });
    let report = ReconstructReport {
        iterations: options.train.iterations,
        resumed_at,
        loss: status.loss,
        psnr: status.psnr,
        voxels: field.len(),
        field_bytes: field.bytes(),
        frames_rendered: rendered.frames,
        frames_with_prior,
        frames_depth_from_prior: rendered.from_prior,
        held_out_psnr,
        seconds: started.elapsed().as_secs_f64(),
        field_dir,
        device,
    };
    Ok(Reconstructed {
        scene: rendered.scene,
        report,
        field,
    })
}

/// What [`with_rendered_depth`] made.
pub struct RenderedDepth {
    /// The scene, its depth-free frames pointing at their rendered depth.
    pub scene: Scene,
    /// Frames rendered.
    pub frames: usize,
    /// Of those, frames whose depth their prior sharpened.
    pub from_prior: usize,
}

/// `scene` with each depth-free frame's depth rendered from `field` into
/// `work_dir/depth/`; `priors` (each frame's prior at its camera's resolution, as
/// training takes them) sharpen it when `options.depth_from_prior`.
pub fn with_rendered_depth(
    scene: &Scene,
    field: &Field,
    options: &ReconstructOptions,
    priors: &[Option<Vec<f32>>],
    work_dir: &Path,
) -> Result<RenderedDepth, ReconstructError> {
    let depth_dir = work_dir.join("depth");
    std::fs::create_dir_all(&depth_dir).map_err(|e| store::io(&depth_dir, e))?;
    let mut out = scene.clone();
    let (mut frames, mut from_prior) = (0, 0);
    let renderer = FieldRenderer::new(field, &options.train);
    for (frame, prior) in out
        .frames
        .iter_mut()
        .zip(priors)
        .filter(|(f, _)| f.depth_path.is_none())
    {
        let mut map = renderer.depth_map(frame, options.depth_width);
        if let Some(prior) = prior.as_ref().filter(|_| options.depth_from_prior) {
            // The prior at the map's resolution (the same, up to `depth_width`).
            let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
            let camera_prior = DepthMap {
                width: w,
                height: h,
                data: prior.clone(),
            };
            let prior = resample(&camera_prior, map.width, map.height);
            if let Some(sharpened) = crate::prior::depth_from_prior(&map.data, &prior) {
                map.data = sharpened;
                from_prior += 1;
            }
        }
        let path = depth_dir.join(format!("{:06}.npy", frame.index));
        npy::write_f32(&path, &[map.height as usize, map.width as usize], &map.data)?;
        frame.depth_path = Some(path);
        frames += 1;
    }
    Ok(RenderedDepth {
        scene: out,
        frames,
        from_prior,
    })
}

/// Depth for the frames without it, rendered from the field stored in `field_dir`
/// (imported, or trained before) instead of training one; sharpened by the frames'
/// priors (their own, or `mono`'s) as [`reconstruct`] does.
pub fn from_field(
    scene: &Scene,
    field_dir: &Path,
    options: &ReconstructOptions,
    mono: Option<&dyn MonoDepth>,
    work_dir: &Path,
) -> Result<Reconstructed, ReconstructError> {
    let started = Instant::now();
    let field = store::load(field_dir)?;
    if field.is_empty() {
        return Err(ReconstructError::Invalid(format!(
            "{}: the field has no voxels",
            field_dir.display()
        )));
    }
    // Only the frames rendered here need a prior (no training): a frame with its own
    // depth is neither read for one nor run through the depth tower.
    let priors = scene
        .frames
        .iter()
        .map(|frame| {
            if options.depth_from_prior && frame.depth_path.is_none() {
                prior_of(frame, mono)
            } else {
                Ok(None)
            }
        })
        .collect::<Result<Vec<_>, _>>()?;
    let rendered = with_rendered_depth(scene, &field, options, &priors, work_dir)?;
    let report = ReconstructReport {
        iterations: 0,
        resumed_at: 0,
        loss: f32::NAN,
        psnr: f32::NAN,
        voxels: field.len(),
        field_bytes: field.bytes(),
        frames_rendered: rendered.frames,
        frames_with_prior: 0,
        frames_depth_from_prior: rendered.from_prior,
        held_out_psnr: None,
        seconds: started.elapsed().as_secs_f64(),
        field_dir: field_dir.to_path_buf(),
        device: String::new(),
    };
    Ok(Reconstructed {
        scene: rendered.scene,
        report,
        field,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat4;

    /// A camera at `eye` looking at `target` (world +Z up), OpenGL axes.
    fn camera(eye: DVec3, target: DVec3) -> Frame {
        let mut frame = Frame::looking_down_for_tests(eye, 32, 24, 30.0);
        let forward = (target - eye).normalize();
        let right = forward.cross(DVec3::Z).normalize();
        let up = right.cross(forward);
        frame.cam_to_world = DMat4::from_cols(
            right.extend(0.0),
            up.extend(0.0),
            (-forward).extend(0.0),
            eye.extend(1.0),
        );
        frame.world_to_cam = frame.cam_to_world.inverse();
        frame
    }

    fn contains(root: &RootCube, p: DVec3) -> bool {
        let rel = p - root.origin;
        rel.min_element() >= 0.0 && rel.max_element() <= root.root_size
    }

    #[test]
    fn the_initial_bound_follows_the_capture() {
        // A ring looking inwards (a room, an object): the cameras' centre, twice their spread.
        let ring: Vec<Frame> = (0..8)
            .map(|n| {
                let a = n as f64 * std::f64::consts::TAU / 8.0;
                camera(DVec3::new(2.0 * a.cos(), 2.0 * a.sin(), 1.0), DVec3::ZERO)
            })
            .collect();
        let root = initial_bound(&ring, None, 1.0);
        assert!((root.root_size - 8.0).abs() < 1e-9, "{root:?}");
        assert!(ring.iter().all(|f| contains(&root, f.position())));
        // Forward-facing (every view within 90 degrees): a cube ahead of the cameras.
        let forward: Vec<Frame> = (0..4)
            .map(|n| {
                camera(
                    DVec3::new(n as f64 * 0.1, 0.0, 0.0),
                    DVec3::new(0.15, 5.0, 0.0),
                )
            })
            .collect();
        let root = initial_bound(&forward, None, 1.0);
        let centre = root.origin + DVec3::splat(0.5 * root.root_size);
        assert!(centre.y > 0.2, "{root:?}");
        // One camera: a cube of its own, not a point.
        let one = initial_bound(&forward[..1], None, 1.0);
        assert!(one.root_size > 0.5, "{one:?}");
        // Sparse points win over cameras; a few outliers do not stretch the bound.
        let mut points: Vec<[f32; 3]> = (0..1000)
            .map(|n| {
                [
                    (n % 10) as f32 * 0.1,
                    (n / 10 % 10) as f32 * 0.1,
                    (n / 100) as f32 * 0.1,
                ]
            })
            .collect();
        points.push([100.0, 0.0, 0.0]);
        let root = initial_bound(&ring, Some(&points), 1.0);
        assert!(root.root_size < 1.2 && root.root_size > 0.9, "{root:?}");
        assert!(contains(&root, DVec3::new(0.45, 0.45, 0.45)));
    }

    #[test]
    fn a_prior_map_is_resampled_to_the_camera_bilinearly_and_holes_stay_holes() {
        let map = DepthMap {
            width: 2,
            height: 1,
            data: vec![1.0, 3.0],
        };
        // Four pixels across: the outer two clamp to the ends, the inner two interpolate.
        assert_eq!(resample(&map, 4, 1), vec![1.0, 1.5, 2.5, 3.0]);
        // A neighbour without a prediction: the nearest value, never a blend with it.
        let holed = DepthMap {
            data: vec![1.0, 0.0],
            ..map.clone()
        };
        assert_eq!(resample(&holed, 4, 1), vec![1.0, 1.0, 0.0, 0.0]);
        let empty = DepthMap {
            width: 0,
            height: 0,
            data: vec![],
        };
        assert!(resample(&empty, 3, 2).iter().all(|v| v.is_nan()));
    }

    #[test]
    fn the_initial_grid_keeps_only_what_a_camera_sees() {
        let root = RootCube {
            origin: DVec3::splat(-2.0),
            root_size: 4.0,
        };
        // One camera looking along +x from the -x face: the cells behind it are dropped.
        let frames = [camera(
            DVec3::new(-1.0, 0.0, 0.0),
            DVec3::new(2.0, 0.0, 0.0),
        )];
        let field = initial_field(&frames, root, 3, 1, -6.0);
        assert!(
            !field.is_empty() && field.len() < 512 / 2,
            "{}",
            field.len()
        );
        assert!(field.keys.iter().all(|k| root.centre(*k).x > -1.5));
        assert!(field.grid.iter().all(|&d| d == -6.0));
        assert_eq!(field.sh_degree, 1);
    }
}
