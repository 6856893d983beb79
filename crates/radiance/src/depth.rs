//! A trained field made ready to render (its voxels and octree index built once), for
//! what comes after training: depth maps, which fusion takes as `D_ren` for frames
//! captured without depth, and the colour of held-out views.

use lesv_scene::{DepthMap, Frame};
use rayon::prelude::*;

use crate::field::Field;
use crate::image::image_ray;
use crate::octree::LeafIndex;
use crate::render::{Ray, RayOutput, RenderVoxel, clip_near, render_lit};
use crate::sh;
use crate::train::TrainOptions;

pub struct FieldRenderer<'a> {
    field: &'a Field,
    voxels: Vec<RenderVoxel>,
    leaves: LeafIndex,
    samples: usize,
    near: f32,
    background: [f32; 3],
}

impl<'a> FieldRenderer<'a> {
    /// Renders `field` as training did (`options`' samples, near plane, background).
    pub fn new(field: &'a Field, options: &TrainOptions) -> FieldRenderer<'a> {
        FieldRenderer {
            field,
            voxels: field.render_voxels(),
            leaves: field.leaf_index(),
            samples: options.samples,
            near: options.near,
            background: options.background,
        }
    }

    /// One ray, in the field's full SH colour.
    pub fn ray(&self, ray: &Ray) -> RayOutput {
        let mut hits = self.leaves.hits(&self.voxels, ray);
        clip_near(&mut hits, self.near);
        let colours: Vec<[f32; 3]> = hits
            .iter()
            .map(|h| {
                sh::colour(
                    self.field.sh_degree,
                    self.field.coefficients(h.voxel),
                    ray.dir,
                )
            })
            .collect();
        render_lit(
            &self.voxels,
            &hits,
            &colours,
            ray,
            self.samples,
            self.background,
            None,
        )
    }

    /// `frame`'s z-depth, at most `max_width` samples across (the map covers the whole
    /// image; fusion samples it by image position): each sample's median depth (where
    /// the opacity reaches one half, so that silhouettes do not blend foreground and
    /// background), NaN where the opacity never gets there.
    pub fn depth_map(&self, frame: &Frame, max_width: u32) -> DepthMap {
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        let scale = (max_width.max(1) as f64 / w as f64).min(1.0);
        let (width, height) = (
            ((w as f64 * scale).round() as u32).max(1),
            ((h as f64 * scale).round() as u32).max(1),
        );
        let data = (0..width * height)
            .into_par_iter()
            .map(|p| {
                let (col, row) = (p % width, p / width);
                let u = (col as f64 + 0.5) * w as f64 / width as f64;
                let v = (row as f64 + 0.5) * h as f64 / height as f64;
                let out = self.ray(&image_ray(frame, u, v));
                if out.median_depth.is_finite() {
                    out.median_depth
                } else {
                    f32::NAN
                }
            })
            .collect();
        DepthMap {
            width,
            height,
            data,
        }
    }

    /// PSNR (dB) of `frames` against their true colours (row-major, camera resolution).
    pub fn psnr(&self, frames: &[(&Frame, &[[u8; 3]])]) -> f32 {
        let (mut squared, mut count) = (0.0f64, 0usize);
        for (frame, truth) in frames {
            let width = frame.intrinsics.width;
            squared += (0..truth.len())
                .into_par_iter()
                .map(|p| {
                    let ray = image_ray(
                        frame,
                        (p as u32 % width) as f64 + 0.5,
                        (p as u32 / width) as f64 + 0.5,
                    );
                    self.ray(&ray)
                        .colour
                        .iter()
                        .zip(&truth[p])
                        .map(|(a, b)| ((a - *b as f32 / 255.0) as f64).powi(2))
                        .sum::<f64>()
                })
                .sum::<f64>();
            count += truth.len() * 3;
        }
        (-10.0 * (squared / count.max(1) as f64).max(1e-12).log10()) as f32
    }
}
