//! Whole views: each voxel is binned to the 16 x 16-pixel tiles its projected box
//! covers (SVRaster bins voxels to tiles the same way, `BLOCK_X` x `BLOCK_Y`), then every
//! pixel's ray is rendered through its tile's voxels, front to back, tiles in parallel.

use glam::DVec3;
use lesv_scene::Frame;
use rayon::prelude::*;

use crate::render::{Ray, RenderVoxel, hits, render};

/// Tile edge in pixels.
const TILE: u32 = 16;

/// A rendered view, row-major, `width x height`.
#[derive(Clone, Debug)]
pub struct View {
    pub width: u32,
    pub height: u32,
    pub colour: Vec<[f32; 3]>,
    /// Expected z-depth, not normalised by opacity: divide by `1 - transmittance` for
    /// the depth of what the pixel sees.
    pub depth: Vec<f32>,
    pub transmittance: Vec<f32>,
}

/// The ray through the centre of pixel `(col, row)` of `frame`; its reported depth is
/// z-depth.
pub fn pixel_ray(frame: &Frame, col: u32, row: u32) -> Ray {
    image_ray(frame, col as f64 + 0.5, row as f64 + 0.5)
}

/// The ray through image point `(u, v)` (pixels, the top-left corner at 0) of `frame`.
pub fn image_ray(frame: &Frame, u: f64, v: f64) -> Ray {
    let origin = frame.position();
    let at_unit_depth = frame.unproject(u, v, 1.0);
    let d = at_unit_depth - origin;
    let length = d.length();
    Ray {
        origin: origin.as_vec3(),
        dir: (d / length).as_vec3(),
        depth_scale: (1.0 / length) as f32,
    }
}

/// For each 16 x 16 tile of a view, the voxels whose box may cover it.
pub struct TileBins {
    tiles_x: u32,
    lists: Vec<Vec<usize>>,
}

impl TileBins {
    /// The voxels that may cover pixel `(col, row)`.
    pub fn voxels_at(&self, col: u32, row: u32) -> &[usize] {
        &self.lists[((row / TILE) * self.tiles_x + col / TILE) as usize]
    }
}

/// Bins `voxels` to the tiles of `frame`'s image.
pub fn tile_bins(voxels: &[RenderVoxel], frame: &Frame) -> TileBins {
    let (width, height) = (frame.intrinsics.width, frame.intrinsics.height);
    let (tiles_x, tiles_y) = (width.div_ceil(TILE).max(1), height.div_ceil(TILE).max(1));
    let mut lists = vec![Vec::new(); (tiles_x * tiles_y) as usize];
    for (v, voxel) in voxels.iter().enumerate() {
        let half = DVec3::splat(0.5 * voxel.size as f64);
        let (lo, hi) = (
            voxel.centre.as_dvec3() - half,
            voxel.centre.as_dvec3() + half,
        );
        if !frame.may_see_box(lo, hi) {
            continue;
        }
        // A box across the camera plane has no bounded image: every tile may see it.
        let (c0, c1, r0, r1) = match frame.box_image_bounds(lo, hi) {
            Some((u0, u1, v0, v1)) => {
                let tile =
                    |x: f64, n: u32| (x / TILE as f64).floor().clamp(0.0, (n - 1) as f64) as u32;
                (
                    tile(u0, tiles_x),
                    tile(u1, tiles_x),
                    tile(v0, tiles_y),
                    tile(v1, tiles_y),
                )
            }
            None => (0, tiles_x - 1, 0, tiles_y - 1),
        };
        for r in r0..=r1 {
            for c in c0..=c1 {
                lists[(r * tiles_x + c) as usize].push(v);
            }
        }
    }
    TileBins { tiles_x, lists }
}

/// Renders `frame`'s view of `voxels` with `samples` density samples per voxel chord.
pub fn render_view(
    voxels: &[RenderVoxel],
    frame: &Frame,
    samples: usize,
    background: [f32; 3],
) -> View {
    let (width, height) = (frame.intrinsics.width, frame.intrinsics.height);
    let bins = tile_bins(voxels, frame);
    let (tiles, tiles_x) = (&bins.lists, bins.tiles_x);
    let pixels = (width * height) as usize;
    let mut view = View {
        width,
        height,
        colour: vec![background; pixels],
        depth: vec![0.0; pixels],
        transmittance: vec![1.0; pixels],
    };
    let rendered: Vec<(usize, [f32; 3], f32, f32)> = (0..tiles.len())
        .into_par_iter()
        .flat_map_iter(|t| {
            let (tx, ty) = (t as u32 % tiles_x, t as u32 / tiles_x);
            let list = &tiles[t];
            (ty * TILE..((ty + 1) * TILE).min(height)).flat_map(move |row| {
                (tx * TILE..((tx + 1) * TILE).min(width)).filter_map(move |col| {
                    if list.is_empty() {
                        return None;
                    }
                    let ray = pixel_ray(frame, col, row);
                    let out = render(
                        voxels,
                        &hits(voxels, list.iter().copied(), &ray),
                        &ray,
                        samples,
                        background,
                    );
                    let index = (row * width + col) as usize;
                    Some((index, out.colour, out.depth, out.transmittance))
                })
            })
        })
        .collect();
    for (index, colour, depth, transmittance) in rendered {
        view.colour[index] = colour;
        view.depth[index] = depth;
        view.transmittance[index] = transmittance;
    }
    view
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::Vec3;

    /// A dense slab of 0.1 m voxels, 1 m square, top face at z = 0.1.
    fn floor() -> Vec<RenderVoxel> {
        let mut voxels = Vec::new();
        for i in 0..10 {
            for j in 0..10 {
                voxels.push(RenderVoxel {
                    centre: Vec3::new(-0.45 + 0.1 * i as f32, -0.45 + 0.1 * j as f32, 0.05),
                    size: 0.1,
                    density: [4.0; 8],
                    rgb: [0.8, 0.6, 0.4],
                });
            }
        }
        voxels
    }

    #[test]
    fn a_dense_floor_renders_at_its_depth_and_the_rest_is_background() {
        let frame = Frame::looking_down_for_tests(DVec3::new(0.0, 0.0, 2.0), 64, 48, 40.0);
        // The centre pixel sees the floor's top 1.9 m below the camera, to within half a
        // sample step (depth is taken at the steps' middles).
        let centre = (24 * 64 + 32) as usize;
        let mut errors = Vec::new();
        for samples in [3, 16] {
            let view = render_view(&floor(), &frame, samples, [0.0, 0.0, 1.0]);
            assert!(
                view.transmittance[centre] < 1e-3,
                "{}",
                view.transmittance[centre]
            );
            let seen = view.depth[centre] / (1.0 - view.transmittance[centre]);
            let half_step = 0.5 * 0.1 / samples as f32;
            assert!(
                (seen - 1.9).abs() < half_step + 1e-3,
                "{samples} samples: depth {seen}"
            );
            assert!((view.colour[centre][0] - 0.8).abs() < 1e-3);
            errors.push((seen - 1.9).abs());
        }
        assert!(errors[1] < errors[0], "{errors:?}");
        let view = render_view(&floor(), &frame, 3, [0.0, 0.0, 1.0]);
        // The floor covers about 40 / 1.9 * 1 m = 21 pixels across; a corner pixel misses it.
        assert_eq!(view.transmittance[0], 1.0);
        assert_eq!(view.colour[0], [0.0, 0.0, 1.0]);
        let covered = view.transmittance.iter().filter(|&&t| t < 0.5).count();
        let expected = (40.0f32 / 1.9).powi(2);
        assert!(
            (covered as f32 - expected).abs() < 0.15 * expected,
            "{covered} pixels covered, about {expected} expected"
        );
    }

    #[test]
    fn binning_loses_no_voxel_a_pixel_sees() {
        // Every pixel rendered through its tile's voxels equals the same pixel rendered
        // through every voxel.
        let voxels = floor();
        let frame = Frame::looking_down_for_tests(DVec3::new(0.2, -0.1, 1.2), 40, 36, 30.0);
        let view = render_view(&voxels, &frame, 2, [0.1; 3]);
        for row in 0..36 {
            for col in 0..40 {
                let ray = pixel_ray(&frame, col, row);
                let all = render(
                    &voxels,
                    &hits(&voxels, 0..voxels.len(), &ray),
                    &ray,
                    2,
                    [0.1; 3],
                );
                let i = (row * 40 + col) as usize;
                assert_eq!(
                    view.transmittance[i], all.transmittance,
                    "pixel {col},{row}"
                );
                assert_eq!(view.depth[i], all.depth, "pixel {col},{row}");
            }
        }
    }
}
