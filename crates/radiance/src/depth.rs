//! Depth maps rendered from a trained field: what fusion takes as `D_ren` for frames
//! captured without depth.

use lesv_scene::{DepthMap, Frame};
use rayon::prelude::*;

use crate::field::Field;
use crate::image::image_ray;
use crate::render::{clip_near, render};

/// `frame`'s z-depth as the field renders it, at most `max_width` samples across (the
/// map covers the whole image; fusion samples it by image position): each sample's
/// median depth (where the opacity reaches one half, so that silhouettes do not blend
/// foreground and background), NaN where the opacity never gets there.
pub fn render_depth(
    field: &Field,
    frame: &Frame,
    samples: usize,
    near: f32,
    max_width: u32,
) -> DepthMap {
    let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
    let scale = (max_width.max(1) as f64 / w as f64).min(1.0);
    let (width, height) = (
        ((w as f64 * scale).round() as u32).max(1),
        ((h as f64 * scale).round() as u32).max(1),
    );
    let voxels = field.render_voxels();
    let leaves = field.leaf_index();
    let data = (0..width * height)
        .into_par_iter()
        .map(|p| {
            let (col, row) = (p % width, p / width);
            let u = (col as f64 + 0.5) * w as f64 / width as f64;
            let v = (row as f64 + 0.5) * h as f64 / height as f64;
            let ray = image_ray(frame, u, v);
            let mut hits = leaves.hits(&voxels, &ray);
            clip_near(&mut hits, near);
            let out = render(&voxels, &hits, &ray, samples, [0.0; 3]);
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
