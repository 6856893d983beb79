//! Synthetic scenes for demos and tests: an analytic room with labelled objects (boxes,
//! cylinders, spheres; some small, some occluding others), posed cameras, ray-cast
//! z-depth, shaded RGB, and feature maps built from per-class unit embeddings pooled to
//! patch resolution with noise. Written in the transforms.json layout users provide, plus
//! ground truth: labelled surface points that at least one camera sees.
//!
//! Depends on `lesv-scene` (to write the same formats it reads), nothing else; scoring a
//! fused volume against the ground truth written here is `lesv-eval`'s.

mod corridor;
mod heldout;
mod shapes;

use std::fs;
use std::path::Path;

use glam::{DMat4, DVec3, DVec4};
use half::f16;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};
use serde::Serialize;

use lesv_scene::{SceneError, npy};
pub use shapes::{Hit, Object, Room, Shape, cast};

/// How to build a synthetic scene. `Default` is the demo room.
#[derive(Clone, Debug)]
pub struct SyntheticOptions {
    pub seed: u64,
    pub frames: usize,
    pub width: u32,
    pub height: u32,
    pub focal: f64,
    /// Feature channels D.
    pub dim: usize,
    /// Pixels per feature cell (ViT patch size): features are `(h/patch, w/patch, D)`.
    pub patch: u32,
    /// Standard deviation of the Gaussian noise added to every feature channel.
    pub feature_noise: f32,
    /// Write feature maps (off for image-only scenes).
    pub write_features: bool,
    /// Write depth maps (off for depth-free scenes, which need reconstruction); the
    /// ground truth is the same either way.
    pub write_depth: bool,
    /// Write a simulated monocular depth prior per frame (`mono/NAME.npy`, named by
    /// `mono_depth_file_path`): see [`simulated_mono_depth`].
    pub write_mono_depth: bool,
    /// Ground-truth surface points per square metre on objects (the room gets a quarter).
    pub gt_density: f64,
    /// Class embeddings to build the features from, instead of random ones: e.g. a text
    /// tower's encodings of [`CLASS_NAMES`], so that text queries and the features share
    /// one space. `dim` must match.
    pub class_embeddings: Option<ClassEmbeddings>,
    /// Depth-sensor faults written into the depth maps (the ground truth stays exact).
    pub depth_faults: DepthFaults,
    /// Which scene: the ring-captured room (default), the walked corridor, the cluttered
    /// room or the multi-room flat.
    pub geometry: Geometry,
}

/// The synthetic scenes: the same classes, other shapes and captures.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Geometry {
    /// A 6 x 5 x 2.8 m room, a table cluster in the middle and furniture at the walls,
    /// seen from a ring of cameras between them.
    #[default]
    Room,
    /// A 12 x 3 x 2.7 m corridor with furniture along both walls and a table, seen from
    /// a walk down its middle, mostly looking ahead (a forward-moving capture).
    Corridor,
    /// The room with small and thin things added at places each seed draws afresh:
    /// chairs on four legs, bottles, a monitor, a plant, a railing in front of a wall,
    /// a toilet and a sink (the classes after the room's twelve).
    Cluttered,
    /// A flat of three rooms behind interior walls with doorways, each furnished from the
    /// whole catalogue and captured by its own ring of cameras; the walls, doors and
    /// furniture move with the seed.
    #[serde(rename = "multiroom")]
    MultiRoom,
}

impl Geometry {
    /// The classes this scene's labels index: the room's twelve, or all of
    /// [`ALL_CLASS_NAMES`] for the scenes with the small-object catalogue.
    pub fn class_names(self) -> &'static [&'static str] {
        match self {
            Geometry::Room | Geometry::Corridor => CLASS_NAMES,
            Geometry::Cluttered | Geometry::MultiRoom => &ALL_CLASS_NAMES,
        }
    }

    /// The command-line name (`lesv demo-scene --geometry`).
    pub fn name(self) -> &'static str {
        match self {
            Geometry::Room => "room",
            Geometry::Corridor => "corridor",
            Geometry::Cluttered => "cluttered",
            Geometry::MultiRoom => "multiroom",
        }
    }

    pub const ALL: [Geometry; 4] = [
        Geometry::Room,
        Geometry::Corridor,
        Geometry::Cluttered,
        Geometry::MultiRoom,
    ];
}

/// What a monocular depth model might make of a view whose true z-depth is `depth`
/// (`width x height`, NaN where nothing is hit): relative inverse depth under a random
/// per-frame scale (x0.5 to x2) and shift (up to half the median disparity), warped by a
/// smooth +-5 % field across the image and perturbed by 2 % noise per pixel; 0 where
/// nothing is hit. Monocular models err in exactly these ways (affine ambiguity, low-
/// frequency bias), so a prior that survives them is not tuned to perfect input.
pub fn simulated_mono_depth(
    depth: &[f32],
    width: usize,
    height: usize,
    rng: &mut impl Rng,
) -> Vec<f32> {
    let mut disparities: Vec<f32> = depth
        .iter()
        .filter(|d| d.is_finite() && **d > 0.0)
        .map(|d| 1.0 / d)
        .collect();
    disparities.sort_by(f32::total_cmp);
    let median = disparities
        .get(disparities.len() / 2)
        .copied()
        .unwrap_or(1.0);
    let scale = 2f32.powf(rng.random_range(-1.0..1.0));
    let shift = rng.random_range(0.0..0.5) * median;
    let (fx, fy, phase) = (
        rng.random_range(0.5..1.5),
        rng.random_range(0.5..1.5),
        rng.random_range(0.0..std::f32::consts::TAU),
    );
    depth
        .iter()
        .enumerate()
        .map(|(p, &d)| {
            if !(d.is_finite() && d > 0.0) {
                return 0.0;
            }
            let (u, v) = (
                (p % width) as f32 / width as f32,
                (p / width) as f32 / height.max(1) as f32,
            );
            let warp = 1.0 + 0.05 * (std::f32::consts::TAU * (fx * u + fy * v) + phase).sin();
            let noise = 1.0 + 0.02 * (rng.random::<f32>() * 2.0 - 1.0);
            (scale * warp * noise / d + shift).max(0.0)
        })
        .collect()
}

/// Faults of a real depth sensor, applied to each written depth map in this order:
/// flying pixels at depth edges, the view's scale error, noise growing with z^2, dropouts.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct DepthFaults {
    /// Gaussian noise with standard deviation `noise * z^2` metres (structured-light and
    /// stereo sensors: error grows with the square of the distance). E.g. 0.01.
    pub noise: f64,
    /// Share of pixels whose depth is lost (0 = invalid).
    pub dropout: f64,
    /// Standard deviation of a per-view depth scale error: each view's depth is
    /// multiplied by `1 + e`, `e ~ N(0, scale_error)` drawn once per view (a miscalibrated
    /// or drifting sensor; e.g. 0.03).
    pub scale_error: f64,
    /// Probability that a pixel on a depth edge (a 4-neighbour more than 10 cm away)
    /// takes a depth between its own and the neighbour's, as time-of-flight and stereo
    /// sensors produce at silhouettes.
    pub flying_pixels: f64,
}

impl DepthFaults {
    pub fn any(&self) -> bool {
        self.noise > 0.0 || self.dropout > 0.0 || self.flying_pixels > 0.0 || self.scale_error > 0.0
    }

    /// The faulty copy of a `width x height` z-depth map (NaN = no surface).
    pub fn apply(
        &self,
        depth: &[f32],
        width: usize,
        height: usize,
        rng: &mut impl Rng,
    ) -> Vec<f32> {
        let mut out = depth.to_vec();
        if self.flying_pixels > 0.0 {
            for r in 0..height {
                for c in 0..width {
                    let d = depth[r * width + c];
                    if !d.is_finite() {
                        continue;
                    }
                    let neighbours = [
                        (r.wrapping_sub(1), c),
                        (r + 1, c),
                        (r, c.wrapping_sub(1)),
                        (r, c + 1),
                    ];
                    let far = neighbours
                        .iter()
                        .filter(|&&(nr, nc)| nr < height && nc < width)
                        .map(|&(nr, nc)| depth[nr * width + nc])
                        .find(|n| n.is_finite() && (n - d).abs() > 0.1);
                    if let Some(n) = far
                        && rng.random::<f64>() < self.flying_pixels
                    {
                        let t: f32 = rng.random_range(0.2..0.8);
                        out[r * width + c] = d + (n - d) * t;
                    }
                }
            }
        }
        if self.scale_error > 0.0 {
            let e: f64 = Normal::new(0.0, self.scale_error).unwrap().sample(rng);
            let scale = (1.0 + e).max(0.5) as f32;
            out.iter_mut().for_each(|d| *d *= scale);
        }
        if self.noise > 0.0 {
            for d in out.iter_mut().filter(|d| d.is_finite()) {
                let sigma = self.noise * (*d as f64).powi(2);
                let n: f64 = rand_distr::Distribution::sample(
                    &rand_distr::Normal::new(0.0, sigma).unwrap(),
                    rng,
                );
                *d = (*d as f64 + n).max(0.01) as f32;
            }
        }
        if self.dropout > 0.0 {
            for d in out.iter_mut() {
                if rng.random::<f64>() < self.dropout {
                    *d = f32::NAN;
                }
            }
        }
        out
    }
}

/// `(CLASS_NAMES.len(), dim)` row-major embeddings and the id of their space.
#[derive(Clone, Debug)]
pub struct ClassEmbeddings {
    pub rows: Vec<f32>,
    pub embedding_space: String,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        SyntheticOptions {
            seed: 0,
            frames: 32,
            width: 192,
            height: 144,
            focal: 150.0,
            dim: 64,
            patch: 8,
            feature_noise: 0.05,
            write_features: true,
            write_depth: true,
            write_mono_depth: false,
            gt_density: 1500.0,
            class_embeddings: None,
            depth_faults: DepthFaults::default(),
            geometry: Geometry::Room,
        }
    }
}

/// Every synthetic class: the room's twelve, then the small and thin things of the
/// cluttered and multi-room scenes.
pub const ALL_CLASS_NAMES: [&str; 19] = [
    "floor",
    "wall",
    "ceiling",
    "table",
    "cabinet",
    "sofa",
    "lamp",
    "trash bin",
    "ball",
    "mug",
    "book",
    "globe",
    "chair",
    "plant",
    "bottle",
    "monitor",
    "railing",
    "toilet",
    "sink",
];

/// The room's and the corridor's classes (the first twelve of [`ALL_CLASS_NAMES`]).
pub const CLASS_NAMES: &[&str] = ALL_CLASS_NAMES.split_at(12).0;

const CLASS_COLOURS: [[u8; 3]; 19] = [
    [150, 120, 90],
    [220, 215, 200],
    [245, 245, 245],
    [120, 70, 30],
    [90, 90, 110],
    [40, 80, 150],
    [230, 200, 60],
    [60, 130, 60],
    [220, 40, 40],
    [250, 250, 250],
    [160, 30, 120],
    [30, 160, 200],
    [180, 110, 60],
    [50, 150, 50],
    [100, 180, 120],
    [30, 30, 35],
    [140, 140, 150],
    [235, 235, 240],
    [200, 205, 215],
];

/// The analytic scene: room, objects and cameras (camera-to-world, OpenGL axes).
#[derive(Clone, Debug)]
pub struct Layout {
    pub room: Room,
    pub objects: Vec<Object>,
    pub cameras: Vec<DMat4>,
}

/// A summary of what [`generate`] wrote.
#[derive(Clone, Debug, Serialize)]
pub struct SyntheticSummary {
    pub frames: usize,
    pub classes: Vec<String>,
    pub gt_points: usize,
    pub dim: usize,
}

pub(crate) fn cuboid(min: [f64; 3], max: [f64; 3], label: u32) -> Object {
    Object {
        shape: Shape::Cuboid {
            min: min.into(),
            max: max.into(),
        },
        label,
    }
}

/// The scene and its cameras for `options.geometry` and `seed` (each seed shifts and
/// resizes the furniture a little).
pub fn layout(options: &SyntheticOptions) -> Layout {
    match options.geometry {
        Geometry::Room => room_layout(options),
        Geometry::Corridor => corridor::layout(options),
        Geometry::Cluttered => heldout::cluttered_layout(options),
        Geometry::MultiRoom => heldout::multiroom_layout(options),
    }
}

pub(crate) fn room_layout(options: &SyntheticOptions) -> Layout {
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0x5eed_1a70);
    let mut j = |scale: f64| (rng.random::<f64>() - 0.5) * 2.0 * scale;
    let room = Room {
        size: DVec3::new(6.0, 5.0, 2.8),
        floor_label: 0,
        wall_label: 1,
        ceiling_label: 2,
    };
    let (cx, cy) = (3.0 + j(0.2), 2.5 + j(0.2));
    let table_h = 0.74 + j(0.04);
    let (tw, td) = (0.6 + j(0.08), 0.4 + j(0.05));
    let mut objects = vec![
        // Centre cluster: a table with a mug and a book on it, a ball and a bin on the floor.
        cuboid([cx - tw, cy - td, 0.0], [cx + tw, cy + td, table_h], 3),
        Object {
            shape: Shape::Cylinder {
                centre_xy: [cx - 0.25 + j(0.05), cy + 0.1],
                radius: 0.05,
                z0: table_h,
                z1: table_h + 0.11,
            },
            label: 9,
        },
        cuboid(
            [cx + 0.15, cy - 0.25, table_h],
            [cx + 0.4, cy - 0.05, table_h + 0.05],
            10,
        ),
        Object {
            shape: Shape::Cylinder {
                centre_xy: [cx + tw + 0.35, cy - 0.5 + j(0.1)],
                radius: 0.17,
                z0: 0.0,
                z1: 0.45,
            },
            label: 7,
        },
        // Against the walls: a cabinet with a globe on top, a sofa hiding a ball, a floor lamp.
        cuboid([0.05, 1.6 + j(0.2), 0.0], [0.55, 2.6 + j(0.2), 1.8], 4),
        cuboid([2.0 + j(0.2), 4.15, 0.0], [4.1 + j(0.2), 4.95, 0.85], 5),
        Object {
            shape: Shape::Cylinder {
                centre_xy: [5.6, 0.45 + j(0.1)],
                radius: 0.1,
                z0: 0.0,
                z1: 1.6,
            },
            label: 6,
        },
    ];
    let cabinet_top = match objects[4].shape {
        Shape::Cuboid { min, max } => {
            DVec3::new((min.x + max.x) / 2.0, (min.y + max.y) / 2.0, max.z)
        }
        _ => unreachable!(),
    };
    objects.push(Object {
        shape: Shape::Sphere {
            centre: cabinet_top + DVec3::new(0.0, 0.0, 0.15),
            radius: 0.15,
        },
        label: 11,
    });
    // The ball sits in the gap between sofa and the centre, partly hidden by the sofa from
    // the cameras on the far side, and by the table from others.
    let ball_x = 3.0 + j(0.5);
    objects.push(Object {
        shape: Shape::Sphere {
            centre: DVec3::new(ball_x, 3.85, 0.2),
            radius: 0.2,
        },
        label: 8,
    });

    // Cameras on a ring between the centre cluster and the wall furniture; two of every
    // three look inwards at the cluster, the third outwards at the walls.
    let mut cameras = Vec::with_capacity(options.frames);
    let centre = DVec3::new(3.0, 2.5, 0.0);
    for f in 0..options.frames {
        let angle = f as f64 / options.frames as f64 * std::f64::consts::TAU + j(0.08);
        let radial = DVec3::new(angle.cos(), angle.sin(), 0.0);
        let position =
            centre + DVec3::new(1.85 * radial.x, 1.35 * radial.y, 1.3 + j(0.25).abs() * 1.6);
        let target = if f % 3 == 2 {
            position + radial * 2.0 + DVec3::new(j(0.5), j(0.5), -0.8 + j(0.3))
        } else {
            DVec3::new(cx + j(0.7), cy + j(0.7), 0.2 + j(0.3).abs() * 2.0)
        };
        cameras.push(look_at(position, target));
    }
    Layout {
        room,
        objects,
        cameras,
    }
}

/// OpenGL camera-to-world looking from `eye` at `target`, world +Z up.
pub fn look_at(eye: DVec3, target: DVec3) -> DMat4 {
    let forward = (target - eye).normalize();
    let right = forward.cross(DVec3::Z).normalize();
    let up = right.cross(forward);
    DMat4::from_cols(
        right.extend(0.0),
        up.extend(0.0),
        (-forward).extend(0.0),
        DVec4::new(eye.x, eye.y, eye.z, 1.0),
    )
}

/// Per-class unit embeddings, `(classes, D)` row-major, deterministic in `seed` (a
/// longer list starts with the shorter one's rows).
pub fn class_embeddings(seed: u64, dim: usize, classes: usize) -> Vec<f32> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xe1be_dd11);
    let normal = Normal::new(0.0f32, 1.0).unwrap();
    let mut out = Vec::with_capacity(classes * dim);
    for _ in 0..classes {
        let row: Vec<f32> = (0..dim).map(|_| normal.sample(&mut rng)).collect();
        let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt();
        out.extend(row.iter().map(|v| v / norm));
    }
    out
}

/// One rendered view.
pub struct View {
    /// z-depth per pixel (metres), NaN where no surface.
    pub depth: Vec<f32>,
    pub labels: Vec<u32>,
    pub rgb: Vec<[u8; 3]>,
}

pub fn render(layout: &Layout, cam_to_world: &DMat4, options: &SyntheticOptions) -> View {
    let (w, h) = (options.width as usize, options.height as usize);
    let (cx, cy) = (options.width as f64 / 2.0, options.height as f64 / 2.0);
    let eye = cam_to_world.w_axis.truncate();
    let forward = -cam_to_world.z_axis.truncate();
    let light = DVec3::new(0.3, 0.5, 1.0).normalize();
    let mut view = View {
        depth: vec![f32::NAN; w * h],
        labels: vec![u32::MAX; w * h],
        rgb: vec![[0; 3]; w * h],
    };
    for v in 0..h {
        for u in 0..w {
            let cam_dir = DVec3::new(
                (u as f64 + 0.5 - cx) / options.focal,
                -(v as f64 + 0.5 - cy) / options.focal,
                -1.0,
            );
            let dir = cam_to_world.transform_vector3(cam_dir).normalize();
            if let Some(hit) = cast(&layout.room, &layout.objects, eye, dir) {
                let i = v * w + u;
                view.depth[i] = (hit.t * dir.dot(forward)) as f32;
                view.labels[i] = hit.label;
                let shade = 0.45 + 0.55 * hit.normal.dot(light).abs();
                let base = CLASS_COLOURS[hit.label as usize];
                view.rgb[i] = base.map(|c| (c as f64 * shade).round().clamp(0.0, 255.0) as u8);
            }
        }
    }
    view
}

/// Feature map of a view: each patch averages its pixels' class embeddings, then noise.
pub fn pooled_features(
    view: &View,
    embeddings: &[f32],
    options: &SyntheticOptions,
    rng: &mut ChaCha8Rng,
) -> (usize, usize, Vec<f16>) {
    let (w, patch, dim) = (options.width as usize, options.patch as usize, options.dim);
    let (fw, fh) = (w.div_ceil(patch), (options.height as usize).div_ceil(patch));
    let noise = Normal::new(0.0f32, options.feature_noise.max(0.0)).unwrap();
    let mut out = Vec::with_capacity(fw * fh * dim);
    let mut acc = vec![0f32; dim];
    for r in 0..fh {
        for c in 0..fw {
            acc.fill(0.0);
            let mut n = 0;
            for v in r * patch..((r + 1) * patch).min(options.height as usize) {
                for u in c * patch..((c + 1) * patch).min(w) {
                    let label = view.labels[v * w + u];
                    if label != u32::MAX {
                        let e = &embeddings[label as usize * dim..(label as usize + 1) * dim];
                        acc.iter_mut().zip(e).for_each(|(a, e)| *a += e);
                        n += 1;
                    }
                }
            }
            let scale = if n > 0 { 1.0 / n as f32 } else { 0.0 };
            out.extend(
                acc.iter()
                    .map(|a| f16::from_f32(a * scale + noise.sample(rng))),
            );
        }
    }
    (fh, fw, out)
}

/// Builds the scene into `out` (created if needed): `transforms.json`, `images/`,
/// `depth/`, `features/`, and ground truth in `gt/` (`points.npy` (N, 3) f32,
/// `labels.npy` (N,) i32, `label_embeddings.npy` (C, D) f32, `classes.json`).
pub fn generate(out: &Path, options: &SyntheticOptions) -> Result<SyntheticSummary, SceneError> {
    let layout = layout(options);
    let class_names = options.geometry.class_names();
    let (embeddings, embedding_space) = match &options.class_embeddings {
        Some(given) => {
            if given.rows.len() != class_names.len() * options.dim {
                return Err(SceneError::BadScene {
                    path: out.into(),
                    reason: format!(
                        "{} class embedding values given; {} classes x D={} need {}",
                        given.rows.len(),
                        class_names.len(),
                        options.dim,
                        class_names.len() * options.dim
                    ),
                });
            }
            (given.rows.clone(), given.embedding_space.clone())
        }
        None => (
            class_embeddings(options.seed, options.dim, class_names.len()),
            format!("lesv-synthetic-seed{}", options.seed),
        ),
    };
    let mono_dir = options.write_mono_depth.then_some("mono");
    for sub in ["images", "depth", "features", "gt"]
        .into_iter()
        .chain(mono_dir)
    {
        fs::create_dir_all(out.join(sub)).map_err(|e| SceneError::io(&out.join(sub), e))?;
    }
    let mut rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0x0fea_70e5);
    // A separate stream, so that faults do not change the features or the ground truth.
    let mut fault_rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0xdead_0de9);
    let mut mono_rng = ChaCha8Rng::seed_from_u64(options.seed ^ 0x000e_0de9);
    let mut frames_json = Vec::new();
    let mut depths = Vec::with_capacity(layout.cameras.len());
    for (f, cam) in layout.cameras.iter().enumerate() {
        let view = render(&layout, cam, options);
        let name = format!("frame_{f:05}");
        let written_depth = if options.depth_faults.any() {
            options.depth_faults.apply(
                &view.depth,
                options.width as usize,
                options.height as usize,
                &mut fault_rng,
            )
        } else {
            view.depth.clone()
        };
        let rgb_bytes: Vec<u8> = view.rgb.iter().flatten().copied().collect();
        lesv_scene::write_png(
            &out.join(format!("images/{name}.png")),
            options.width,
            options.height,
            png::ColorType::Rgb,
            png::BitDepth::Eight,
            &rgb_bytes,
        )?;
        if options.write_depth {
            let depth_mm: Vec<u8> = written_depth
                .iter()
                .flat_map(|&d| {
                    if d.is_finite() {
                        ((d * 1000.0).round().clamp(1.0, 65535.0) as u16).to_be_bytes()
                    } else {
                        [0, 0]
                    }
                })
                .collect();
            lesv_scene::write_png(
                &out.join(format!("depth/{name}.png")),
                options.width,
                options.height,
                png::ColorType::Grayscale,
                png::BitDepth::Sixteen,
                &depth_mm,
            )?;
        }
        let mut frame = serde_json::json!({
            "file_path": format!("images/{name}.png"),
            "transform_matrix": (0..4).map(|r| cam.row(r).to_array().to_vec()).collect::<Vec<_>>(),
        });
        if options.write_depth {
            frame["depth_file_path"] = format!("depth/{name}.png").into();
        }
        if options.write_mono_depth {
            let (w, h) = (options.width as usize, options.height as usize);
            let mono = simulated_mono_depth(&view.depth, w, h, &mut mono_rng);
            npy::write_f32(&out.join(format!("mono/{name}.npy")), &[h, w], &mono)?;
            frame["mono_depth_file_path"] = format!("mono/{name}.npy").into();
        }
        if options.write_features {
            let (fh, fw, features) = pooled_features(&view, &embeddings, options, &mut rng);
            npy::write_f16(
                &out.join(format!("features/{name}.npy")),
                &[fh, fw, options.dim],
                &features,
            )?;
            frame["feature_file_path"] = format!("features/{name}.npy").into();
        }
        frames_json.push(frame);
        depths.push(view.depth);
    }
    let transforms = serde_json::json!({
        "camera_model": "PINHOLE",
        "fl_x": options.focal, "fl_y": options.focal,
        "cx": options.width as f64 / 2.0, "cy": options.height as f64 / 2.0,
        "w": options.width, "h": options.height,
        "depth_unit_scale_factor": 0.001,
        "embedding_space": embedding_space,
        "frames": frames_json,
    });
    let path = out.join("transforms.json");
    fs::write(&path, serde_json::to_vec_pretty(&transforms).unwrap())
        .map_err(|e| SceneError::io(&path, e))?;

    let (points, labels) = ground_truth(&layout, &depths, options, &mut rng);
    let flat: Vec<f32> = points.iter().flatten().copied().collect();
    npy::write_f32(&out.join("gt/points.npy"), &[points.len(), 3], &flat)?;
    npy::write_i32(&out.join("gt/labels.npy"), &[labels.len()], &labels)?;
    npy::write_f32(
        &out.join("gt/label_embeddings.npy"),
        &[class_names.len(), options.dim],
        &embeddings,
    )?;
    let classes = serde_json::json!({
        "classes": class_names,
        "colours": &CLASS_COLOURS[..class_names.len()],
        "geometry": options.geometry,
    });
    let path = out.join("gt/classes.json");
    fs::write(&path, serde_json::to_vec_pretty(&classes).unwrap())
        .map_err(|e| SceneError::io(&path, e))?;
    Ok(SyntheticSummary {
        frames: layout.cameras.len(),
        classes: class_names.iter().map(|s| s.to_string()).collect(),
        gt_points: points.len(),
        dim: options.dim,
    })
}

/// Area-weighted points on every surface, kept when some camera sees them (its depth at
/// the point's pixel agrees within 2 cm + 1%).
fn ground_truth(
    layout: &Layout,
    depths: &[Vec<f32>],
    options: &SyntheticOptions,
    rng: &mut ChaCha8Rng,
) -> (Vec<[f32; 3]>, Vec<i32>) {
    let s = layout.room.size;
    let room_surfaces = [
        (
            cuboid([0.0, 0.0, 0.0], [s.x, s.y, 0.0], 0),
            options.gt_density / 4.0,
        ),
        (
            cuboid([0.0, 0.0, s.z], [s.x, s.y, s.z], 2),
            options.gt_density / 4.0,
        ),
        (
            cuboid([0.0, 0.0, 0.0], [s.x, 0.0, s.z], 1),
            options.gt_density / 4.0,
        ),
        (
            cuboid([0.0, s.y, 0.0], [s.x, s.y, s.z], 1),
            options.gt_density / 4.0,
        ),
        (
            cuboid([0.0, 0.0, 0.0], [0.0, s.y, s.z], 1),
            options.gt_density / 4.0,
        ),
        (
            cuboid([s.x, 0.0, 0.0], [s.x, s.y, s.z], 1),
            options.gt_density / 4.0,
        ),
    ];
    // Interior walls (the multi-room scene's) are sampled as densely as the room's.
    let objects = layout.objects.iter().map(|o| {
        let structural = o.label <= 2;
        let density = options.gt_density / if structural { 4.0 } else { 1.0 };
        (o.clone(), density)
    });
    let views: Vec<(DMat4, &Vec<f32>)> = layout
        .cameras
        .iter()
        .map(|c| c.inverse())
        .zip(depths)
        .collect();
    let (w, h) = (options.width as f64, options.height as f64);
    let (mut points, mut labels) = (Vec::new(), Vec::new());
    for (object, density) in room_surfaces.into_iter().chain(objects) {
        let count = ((object.shape.area() * density).round() as usize).max(50);
        for _ in 0..count {
            let p = object
                .shape
                .sample_surface([rng.random(), rng.random(), rng.random()]);
            let seen = views.iter().any(|(world_to_cam, depth)| {
                let c = world_to_cam.transform_point3(p);
                let z = -c.z;
                if z <= 0.05 {
                    return false;
                }
                let (u, v) = (
                    options.focal * c.x / z + w / 2.0,
                    h / 2.0 - options.focal * c.y / z,
                );
                if !(u >= 0.0 && v >= 0.0 && u < w && v < h) {
                    return false;
                }
                let d = depth[v as usize * options.width as usize + u as usize] as f64;
                d.is_finite() && (d - z).abs() < 0.02 + 0.01 * z
            });
            if seen {
                points.push(p.as_vec3().to_array());
                labels.push(object.label as i32);
            }
        }
    }
    (points, labels)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_corridor_is_walked_inside_and_every_class_but_the_ceiling_is_seen() {
        let options = SyntheticOptions {
            frames: 24,
            width: 64,
            height: 48,
            focal: 50.0,
            geometry: Geometry::Corridor,
            ..Default::default()
        };
        let layout = layout(&options);
        assert_eq!(layout.cameras.len(), 24);
        let mut seen = vec![0usize; CLASS_NAMES.len()];
        for cam in &layout.cameras {
            let eye = cam.w_axis.truncate();
            assert!(
                eye.cmpgt(DVec3::ZERO).all() && eye.cmplt(layout.room.size).all(),
                "{eye}"
            );
            let view = render(&layout, cam, &options);
            // A closed corridor: every ray ends on a surface.
            assert!(view.depth.iter().all(|d| d.is_finite() && *d > 0.0));
            for &l in &view.labels {
                seen[l as usize] += 1;
            }
        }
        for (class, count) in seen.iter().enumerate() {
            assert!(
                class == 2 || *count > 0,
                "{} never seen",
                CLASS_NAMES[class]
            );
        }
        // Not the room: longer than it is wide, the walk spans most of it.
        let xs: Vec<f64> = layout.cameras.iter().map(|c| c.w_axis.x).collect();
        let span = xs.iter().cloned().fold(f64::MIN, f64::max)
            - xs.iter().cloned().fold(f64::MAX, f64::min);
        assert!(
            span > 8.0 && layout.room.size.x > 3.0 * layout.room.size.y,
            "{span}"
        );
    }

    #[test]
    fn rays_hit_the_nearest_surface() {
        let layout = layout(&SyntheticOptions::default());
        // Straight down from above the table centre: the table top.
        let table = &layout.objects[0];
        let Shape::Cuboid { min, max } = table.shape else {
            panic!()
        };
        let above = DVec3::new((min.x + max.x) / 2.0 + 0.3, (min.y + max.y) / 2.0, 2.0);
        let hit = cast(&layout.room, &layout.objects, above, -DVec3::Z).unwrap();
        assert_eq!(hit.label, 3);
        assert!((hit.t - (2.0 - max.z)).abs() < 1e-9);
        // Straight up: the ceiling.
        assert_eq!(
            cast(&layout.room, &layout.objects, above, DVec3::Z)
                .unwrap()
                .label,
            2
        );
    }

    #[test]
    fn generated_scene_reads_back_and_depth_matches_projection() {
        let dir = tempfile::tempdir().unwrap();
        let options = SyntheticOptions {
            frames: 4,
            gt_density: 200.0,
            ..Default::default()
        };
        let summary = generate(dir.path(), &options).unwrap();
        assert!(summary.gt_points > 500, "{summary:?}");
        let scene = lesv_scene::read_scene(dir.path()).unwrap();
        assert_eq!(scene.frames.len(), 4);
        let frame = &scene.frames[1];
        let depth = frame.load_depth().unwrap();
        let features = frame.load_features(None).unwrap();
        assert_eq!(
            (features.height, features.width, features.dim),
            (18, 24, 64)
        );
        // Unproject a pixel with its depth and project back: the same pixel and depth.
        let (u, v) = (100.5, 60.5);
        let z = depth.at_image_pixel(u, v, 192, 144) as f64;
        assert!(z.is_finite());
        let world = frame.unproject(u, v, z);
        let (u2, v2, z2) = frame.project(world).unwrap();
        assert!((u2 - u).abs() < 1e-6 && (v2 - v).abs() < 1e-6 && (z2 - z).abs() < 1e-6);
        // The ray cast agrees: casting from the camera through that pixel hits at that depth.
        let layout = layout(&options);
        let dir = (world - frame.position()).normalize();
        let hit = cast(&layout.room, &layout.objects, frame.position(), dir).unwrap();
        assert!(
            ((frame.position() + dir * hit.t) - world).length() < 2e-3,
            "depth PNG is mm-quantised"
        );
    }
}
