//! Views of a fused volume (issue 18): what a camera sees of a scene — colour, z-depth,
//! and, for a query, each pixel's score or label — composited front to back through the
//! volume's voxels.
//!
//! What is composited depends on the volume:
//! - with radiance columns (a reconstructed scene, `crates/volume/src/FORMAT.md` version
//!   2), each voxel's corner densities and SH colour, as the radiance field renders them
//!   (`lesv_radiance::render`);
//! - otherwise the voxels' geometry: a pixel sees the fused surface where its ray meets
//!   it, placed inside the first voxels it crosses by their TSDF
//!   (`SceneRenderer::surface`), in the colour of the voxel there.
//!
//! Per-voxel values (a query's scores, a label per voxel; computed by `lesv-query`) go
//! with colour: through a radiance field, a pixel's score is the blending-weighted mean
//! of the scores along its ray and its label that of the voxel that weighs most, and a
//! pixel sees something where the ray's opacity reaches one half (its median depth);
//! through the geometry, a pixel takes the score and label of the voxel where its ray
//! meets the surface. Where a pixel sees nothing, depth and score are NaN, the label -1.
//!
//! Depends on `lesv-radiance` (the octree walk and the compositing), `lesv-scene` (the
//! camera model of transforms.json) and `lesv-volume`.

use std::ops::Range;

mod heatmap;

pub use heatmap::{heatmap, ramp, score_range};

use glam::{DMat4, DVec4};
use lesv_radiance::render::{Hit, Ray, RenderVoxel, trace};
use lesv_radiance::{LeafIndex, image_ray, sh};
use lesv_scene::{Frame, Intrinsics};
use lesv_volume::{Volume, VoxelKey};
use rayon::prelude::*;

/// Largest image side a camera may ask for.
pub const MAX_SIDE: u32 = 16_384;

#[derive(Debug, thiserror::Error)]
pub enum RenderError {
    /// The camera cannot be rendered (bad size, intrinsics or pose).
    #[error("{0}")]
    InvalidCamera(String),
    /// A per-voxel layer does not match the volume.
    #[error("{0}")]
    InvalidLayer(String),
}

/// A pinhole camera as transforms.json gives one: intrinsics in pixels, camera-to-world
/// in OpenGL axes (the camera looks down -Z, +Y up).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Camera {
    pub intrinsics: Intrinsics,
    pub cam_to_world: DMat4,
}

impl Camera {
    /// Checks the camera: a size of 1 to [`MAX_SIDE`] pixels a side, positive finite
    /// focal lengths, a finite principal point, and an invertible rigid-looking pose
    /// (finite, bottom row `0 0 0 1`).
    pub fn new(intrinsics: Intrinsics, cam_to_world: DMat4) -> Result<Camera, RenderError> {
        let bad = |why: String| Err(RenderError::InvalidCamera(why));
        let k = &intrinsics;
        for (name, side) in [("width", k.width), ("height", k.height)] {
            if side == 0 || side > MAX_SIDE {
                return bad(format!(
                    "the camera's {name} is {side} pixels; it must be 1 to {MAX_SIDE}"
                ));
            }
        }
        if !(k.fx.is_finite() && k.fy.is_finite() && k.fx > 0.0 && k.fy > 0.0) {
            return bad(format!(
                "the focal lengths ({}, {}) must be positive numbers of pixels",
                k.fx, k.fy
            ));
        }
        if !(k.cx.is_finite() && k.cy.is_finite()) {
            return bad(format!(
                "the principal point ({}, {}) must be finite",
                k.cx, k.cy
            ));
        }
        if !cam_to_world.is_finite() {
            return bad("camera_to_world holds NaN or infinite values".into());
        }
        if cam_to_world.row(3).distance(DVec4::W) > 1e-6 {
            return bad(format!(
                "camera_to_world's bottom row is {:?}, not 0 0 0 1",
                cam_to_world.row(3).to_array()
            ));
        }
        let det = cam_to_world.determinant();
        if !det.is_finite() || det.abs() < 1e-12 || !cam_to_world.inverse().is_finite() {
            return bad("camera_to_world is not invertible".into());
        }
        Ok(Camera {
            intrinsics,
            cam_to_world,
        })
    }

    /// [`Camera::new`] with the pose as transforms.json writes it: 16 numbers, row-major.
    pub fn from_rows(intrinsics: Intrinsics, rows: [f64; 16]) -> Result<Camera, RenderError> {
        Camera::new(intrinsics, DMat4::from_cols_array(&rows).transpose())
    }

    /// The same view at `width x height` pixels (focal lengths and principal point
    /// scaled per axis).
    pub fn resized(&self, width: u32, height: u32) -> Result<Camera, RenderError> {
        let k = self.intrinsics;
        let (sx, sy) = (
            width as f64 / k.width as f64,
            height as f64 / k.height as f64,
        );
        let intrinsics = Intrinsics {
            fx: k.fx * sx,
            fy: k.fy * sy,
            cx: k.cx * sx,
            cy: k.cy * sy,
            width,
            height,
        };
        Camera::new(intrinsics, self.cam_to_world)
    }

    pub fn width(&self) -> u32 {
        self.intrinsics.width
    }

    pub fn height(&self) -> u32 {
        self.intrinsics.height
    }

    fn frame(&self) -> Frame {
        Frame::posed("render", self.intrinsics, self.cam_to_world)
    }
}

/// What a renderer composites.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Geometry {
    /// The volume's radiance columns: densities and SH colour.
    Radiance,
    /// The voxels' fused surface (their TSDF) in their fused colour.
    Voxels,
}

impl Geometry {
    pub fn name(self) -> &'static str {
        match self {
            Geometry::Radiance => "radiance",
            Geometry::Voxels => "voxels",
        }
    }
}

/// Per-voxel values to render along with colour and depth, each in volume order (the
/// order of `Volume::voxels`, which scans and labels use).
#[derive(Clone, Copy, Debug, Default)]
pub struct VoxelLayers<'a> {
    /// A score per voxel: each pixel gets the blending-weighted mean along its ray.
    pub scores: Option<&'a [f32]>,
    /// A label per voxel: each pixel gets the label of the voxel that weighs most.
    pub labels: Option<&'a [i32]>,
    /// Which voxels to render (all when `None`): a selection rendered alone, what lies
    /// in front of it left out (Dr. Splat's 3D protocol renders a query's selection so).
    pub visible: Option<&'a [bool]>,
}

/// A band of rendered rows, row-major.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ViewRows {
    pub width: u32,
    pub rows: Range<u32>,
    /// 8-bit RGB; black where the view sees nothing.
    pub colour: Vec<[u8; 3]>,
    /// z-depth in metres, NaN where the view sees nothing.
    pub depth: Vec<f32>,
    /// With a score layer: NaN where the view sees nothing.
    pub scores: Option<Vec<f32>>,
    /// With a label layer: -1 where the view sees nothing.
    pub labels: Option<Vec<i32>>,
}

/// A volume made ready to render: its voxels and octree index built once (a scene's
/// renderer is kept while the scene is loaded).
pub struct SceneRenderer {
    voxels: Vec<RenderVoxel>,
    leaves: LeafIndex,
    /// SH degree and coefficients per voxel (voxel-major), with radiance columns.
    sh: Option<(usize, Vec<[f32; 3]>)>,
    samples: usize,
    /// Without radiance columns: each voxel's TSDF (truncation units, NaN unknown)...
    tsdf: Vec<f32>,
    /// ... and the truncation distance, in voxels (of each voxel's own size).
    truncation: f32,
}

/// One pixel's answer.
struct Pixel {
    colour: [u8; 3],
    depth: f32,
    score: f32,
    label: i32,
}

impl SceneRenderer {
    /// Renders `volume` through its radiance columns when it has them, else through its
    /// voxels' geometry.
    pub fn new(volume: &Volume) -> SceneRenderer {
        if let Some(field) = lesv_radiance::field_of_volume(volume) {
            return SceneRenderer {
                voxels: field.render_voxels(),
                leaves: field.leaf_index(),
                sh: Some((field.sh_degree, field.sh)),
                // As training renders (`TrainOptions::samples`' default).
                samples: 2,
                tsdf: Vec::new(),
                truncation: 0.0,
            };
        }
        let root = volume.root_cube();
        let mut keys = Vec::with_capacity(volume.voxel_count());
        let mut voxels = Vec::with_capacity(volume.voxel_count());
        let mut tsdf = Vec::with_capacity(volume.voxel_count());
        for shard in volume.shards() {
            tsdf.extend_from_slice(shard.geometry());
            for (&raw, rgba) in shard.keys().iter().zip(shard.colour()) {
                let key = VoxelKey::decode(raw).expect("keys verified on open");
                keys.push(key);
                voxels.push(RenderVoxel {
                    centre: root.centre_f32(key),
                    size: root.voxel_size(key.level) as f32,
                    density: [0.0; 8], // unused: the TSDF places the surface
                    rgb: [0, 1, 2].map(|c| rgba[c] as f32 / 255.0),
                });
            }
        }
        SceneRenderer {
            leaves: LeafIndex::new(root, &keys),
            voxels,
            sh: None,
            samples: 1,
            tsdf,
            truncation: truncation(volume),
        }
    }

    pub fn geometry(&self) -> Geometry {
        match self.sh {
            Some(_) => Geometry::Radiance,
            None => Geometry::Voxels,
        }
    }

    pub fn voxel_count(&self) -> usize {
        self.voxels.len()
    }

    /// Checks that `layers` hold one value per voxel.
    pub fn check_layers(&self, layers: &VoxelLayers<'_>) -> Result<(), RenderError> {
        let n = self.voxels.len();
        let lengths = [
            ("scores", layers.scores.map(<[f32]>::len)),
            ("labels", layers.labels.map(<[i32]>::len)),
            ("visible", layers.visible.map(<[bool]>::len)),
        ];
        for (name, len) in lengths {
            if let Some(len) = len.filter(|&len| len != n) {
                return Err(RenderError::InvalidLayer(format!(
                    "the {name} layer holds {len} values for {n} voxels"
                )));
            }
        }
        Ok(())
    }

    /// Rows `rows` of `camera`'s view (clamped to the image).
    pub fn render_rows(
        &self,
        camera: &Camera,
        rows: Range<u32>,
        layers: &VoxelLayers<'_>,
    ) -> Result<ViewRows, RenderError> {
        self.check_layers(layers)?;
        let (width, height) = (camera.width(), camera.height());
        let rows = rows.start.min(height)..rows.end.min(height);
        let frame = camera.frame();
        let pixels: Vec<Pixel> = (rows.start as u64 * width as u64..rows.end as u64 * width as u64)
            .into_par_iter()
            .map(|p| {
                let (col, row) = ((p % width as u64) as f64, (p / width as u64) as f64);
                self.pixel(&frame, col + 0.5, row + 0.5, layers)
            })
            .collect();
        Ok(ViewRows {
            width,
            rows,
            colour: pixels.iter().map(|p| p.colour).collect(),
            depth: pixels.iter().map(|p| p.depth).collect(),
            scores: layers
                .scores
                .map(|_| pixels.iter().map(|p| p.score).collect()),
            labels: layers
                .labels
                .map(|_| pixels.iter().map(|p| p.label).collect()),
        })
    }

    /// The whole view.
    pub fn render(
        &self,
        camera: &Camera,
        layers: &VoxelLayers<'_>,
    ) -> Result<ViewRows, RenderError> {
        self.render_rows(camera, 0..camera.height(), layers)
    }

    fn pixel(&self, frame: &Frame, u: f64, v: f64, layers: &VoxelLayers<'_>) -> Pixel {
        let ray = image_ray(frame, u, v);
        if let Some(visible) = layers.visible {
            let mut hits = self.leaves.hits(&self.voxels, &ray);
            hits.retain(|h| visible[h.voxel]);
            return match self.sh {
                None => self.surface_pixel(&ray, &hits, layers),
                Some(_) => self.composited_pixel(&ray, &hits, layers),
            };
        }
        if self.sh.is_none() {
            // The surface lies within the first run of touching voxels.
            let hits = self.leaves.hits_until(&self.voxels, &ray, |h| {
                h.len() > RUN
                    || matches!(h, [.., h0, h1] if h1.a - h0.b > 1e-3 * self.voxels[h0.voxel].size)
            });
            return self.surface_pixel(&ray, &hits, layers);
        }
        let hits = self.leaves.hits(&self.voxels, &ray);
        self.composited_pixel(&ray, &hits, layers)
    }

    /// A pixel of a volume rendered through its radiance field: `hits` composited.
    fn composited_pixel(&self, ray: &Ray, hits: &[Hit], layers: &VoxelLayers<'_>) -> Pixel {
        let colours: Vec<[f32; 3]> = hits
            .iter()
            .map(|h| match &self.sh {
                Some((degree, coefficients)) => {
                    let per = sh::coefficients(*degree);
                    let n = h.voxel;
                    sh::colour(*degree, &coefficients[n * per..(n + 1) * per], ray.dir)
                }
                None => self.voxels[h.voxel].rgb,
            })
            .collect();
        let traced = trace(&self.voxels, hits, ray, self.samples);
        let mut weights = vec![0.0f32; hits.len()];
        let out = traced.render(&colours, [0.0; 3], Some(&mut weights));
        if !out.median_depth.is_finite() {
            return Pixel {
                colour: [0; 3],
                depth: f32::NAN,
                score: f32::NAN,
                label: -1,
            };
        }
        let score = match layers.scores {
            Some(scores) => {
                let values: Vec<[f32; 3]> = hits.iter().map(|h| [scores[h.voxel]; 3]).collect();
                let sum = traced.render(&values, [0.0; 3], None).colour[0];
                sum / (1.0 - out.transmittance).max(f32::MIN_POSITIVE)
            }
            None => f32::NAN,
        };
        let label = match layers.labels {
            Some(labels) => weights
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1).then(b.0.cmp(&a.0)))
                .map_or(-1, |(n, _)| labels[hits[n].voxel]),
            None => -1,
        };
        Pixel {
            colour: out
                .colour
                .map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8),
            depth: out.median_depth,
            score,
            label,
        }
    }
}

impl SceneRenderer {
    /// A pixel of a volume rendered by its geometry: where the ray meets the surface.
    fn surface_pixel(&self, ray: &Ray, hits: &[Hit], layers: &VoxelLayers<'_>) -> Pixel {
        let Some((voxel, t)) = self.surface(ray, hits) else {
            return Pixel {
                colour: [0; 3],
                depth: f32::NAN,
                score: f32::NAN,
                label: -1,
            };
        };
        Pixel {
            colour: self.voxels[voxel].rgb.map(|c| (c * 255.0).round() as u8),
            depth: t * ray.depth_scale,
            score: layers.scores.map_or(f32::NAN, |s| s[voxel]),
            label: layers.labels.map_or(-1, |l| l[voxel]),
        }
    }

    /// Where `ray` meets the fused surface, and the voxel there. The voxels are a band
    /// around the surface, mostly one or two cells thick, each with its TSDF at its
    /// centre (truncation units: positive in front of the surface, negative behind).
    /// Each voxel of the run of touching voxels the ray enters first says where the
    /// surface is along the ray: `phi * truncation` beyond its centre, kept inside its
    /// own chord; the surface is the mean of those estimates (each a noisy measurement
    /// of the same surface: averaging them beats the zero crossing of the two nearest,
    /// measured on the synthetic rooms), in the voxel whose chord holds it. Without a
    /// TSDF, the first voxel is an opaque cube cut at the middle of its chord.
    fn surface(&self, ray: &Ray, hits: &[Hit]) -> Option<(usize, f32)> {
        let first = hits.first()?;
        let phi = |h: &Hit| self.tsdf.get(h.voxel).copied().unwrap_or(f32::NAN);
        if !phi(first).is_finite() {
            return Some((first.voxel, 0.5 * (first.a + first.b)));
        }
        let mut run = 1;
        while run < hits.len().min(RUN + 1) {
            let (h0, h1) = (&hits[run - 1], &hits[run]);
            let touching = h1.a - h0.b <= 1e-3 * self.voxels[h0.voxel].size;
            if !touching || !phi(h1).is_finite() {
                break;
            }
            run += 1;
        }
        let run = &hits[..run];
        let estimate = |h: &Hit| {
            let voxel = &self.voxels[h.voxel];
            let along = (voxel.centre - ray.origin).dot(ray.dir);
            (along + phi(h) * self.truncation * voxel.size).clamp(h.a, h.b)
        };
        let t = run.iter().map(estimate).sum::<f32>() / run.len() as f32;
        let voxel = run
            .iter()
            .find(|h| t <= h.b)
            .unwrap_or(&run[run.len() - 1])
            .voxel;
        Some((voxel, t))
    }
}

/// The TSDF's truncation distance in voxels, from the fusion's provenance
/// (`truncation_voxels`; the fusion's default, 3, when the manifest does not say).
fn truncation(volume: &Volume) -> f32 {
    let p = &volume.manifest().provenance;
    p["confidence"]["truncation_voxels"].as_f64().unwrap_or(3.0) as f32
}

/// Touching voxels followed along a ray: the fused band is a few cells thick at most,
/// so a longer run is a ray grazing along a surface.
const RUN: usize = 8;

#[cfg(test)]
mod tests;
