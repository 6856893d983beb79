//! Mesh depth rendered into a view (`D_mesh,k`) and the per-pixel confidence it gives
//! (README.md, "Formats", **Fusion** steps 3-4): `w_conf = exp(-|D_mesh - D_ren| / (2 sigma))`.
//!
//! A plain z-buffer rasteriser on the CPU: triangles are projected with the frame's own
//! pinhole model at the depth map's resolution, depth is interpolated perspective-correct
//! (linear in 1/z), the nearest surface wins. Triangles with a vertex behind the camera
//! are skipped (the meshes here are scene-scale and the views look at them from outside).

use glam::DVec3;
use lesv_scene::{DepthMap, Frame};
use rayon::prelude::*;

use super::mesh::Mesh;
use super::raster_corners::{CentreSpan, bounds_of_coordinates, project_corners};
use super::window::Window;

/// z-depth of the mesh at each pixel of a `width x height` raster covering the frame's
/// image; NaN where no triangle covers the pixel centre.
pub fn render_depth(mesh: &Mesh, frame: &Frame, width: u32, height: u32) -> Vec<f32> {
    MeshRaster::new(mesh)
        .render(frame, width, height, Window::full(width, height), false)
        .0
}

/// [`render_depth`], and at each pixel how squarely the view sees the surface there: the
/// |cosine| between the visible triangle's normal and the pixel's viewing ray (NaN where
/// no triangle covers the pixel).
pub fn render_depth_incidence(
    mesh: &Mesh,
    frame: &Frame,
    width: u32,
    height: u32,
) -> (Vec<f32>, Vec<f32>) {
    let (depth, incidence) =
        MeshRaster::new(mesh).render(frame, width, height, Window::full(width, height), true);
    (depth, incidence.expect("asked for"))
}

/// Triangles per culling chunk of a [`MeshRaster`].
const CHUNK_TRIANGLES: usize = 256;

/// A mesh ready to be rendered into many views: its triangles in chunks with bounds, so
/// that a view skips the chunks it cannot see (a surface-nets mesh lists triangles in
/// cell order, so a chunk is a compact patch of surface). Each chunk holds its own
/// vertices, copied, and its triangles as indices into them: a view projects a kept
/// chunk's vertices in one pass into a buffer that stays in cache, instead of filling
/// a projection of the whole mesh's vertices as the triangles ask for them (a check
/// and a scattered read per corner, and a buffer of the whole mesh per view).
pub struct MeshRaster {
    chunks: Vec<RasterChunk>,
    /// The chunks' vertices, chunk after chunk.
    vertices: Vec<[f32; 3]>,
    /// The chunks' triangles, as indices into their chunk's vertices.
    triangles: Vec<[u16; 3]>,
    /// False: every chunk is drawn (the reference culling is checked against).
    cull: bool,
}

/// One chunk of a [`MeshRaster`]: bounds, and where its vertices and triangles are.
struct RasterChunk {
    lo: DVec3,
    hi: DVec3,
    vertices: std::ops::Range<usize>,
    triangles: std::ops::Range<usize>,
}

/// One chunk of a [`MeshRaster`] as it is built: its own vertices and triangles.
struct ChunkPart {
    vertices: Vec<[f32; 3]>,
    triangles: Vec<[u16; 3]>,
    lo: DVec3,
    hi: DVec3,
}

impl ChunkPart {
    /// Chunk number `c`, its triangles `chunk`; `local` maps a mesh vertex to (chunk,
    /// index in it) for the chunks built with it so far.
    fn new(mesh: &Mesh, chunk: &[[u32; 3]], c: u32, local: &mut [(u32, u16)]) -> ChunkPart {
        let mut vertices = Vec::new();
        let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        let triangles = chunk
            .iter()
            .map(|t| {
                t.map(|i| {
                    let v = mesh.vertices[i as usize];
                    let p = DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                    (lo, hi) = (lo.min(p), hi.max(p));
                    let slot = &mut local[i as usize];
                    if slot.0 != c {
                        *slot = (c, vertices.len() as u16);
                        vertices.push(v);
                    }
                    slot.1
                })
            })
            .collect();
        ChunkPart {
            vertices,
            triangles,
            lo,
            hi,
        }
    }
}

impl MeshRaster {
    pub fn new(mesh: &Mesh) -> MeshRaster {
        // Runs of chunks on every thread, each run with its own map of mesh vertex ->
        // (chunk, index in it), so that a chunk copies a vertex once; then laid end to
        // end. A few runs a thread: a map is as long as the mesh's vertices.
        let per_run = mesh
            .triangles
            .len()
            .div_ceil(CHUNK_TRIANGLES)
            .div_ceil(4 * rayon::current_num_threads())
            .max(1);
        let parts: Vec<ChunkPart> = mesh
            .triangles
            .par_chunks(per_run * CHUNK_TRIANGLES)
            .enumerate()
            .flat_map_iter(|(r, run)| {
                let mut local = vec![(u32::MAX, 0u16); mesh.vertices.len()];
                let parts: Vec<ChunkPart> = run
                    .chunks(CHUNK_TRIANGLES)
                    .enumerate()
                    .map(|(i, chunk)| {
                        ChunkPart::new(mesh, chunk, (r * per_run + i) as u32, &mut local)
                    })
                    .collect();
                parts
            })
            .collect();
        let mut raster = MeshRaster {
            chunks: Vec::with_capacity(parts.len()),
            vertices: Vec::with_capacity(parts.iter().map(|p| p.vertices.len()).sum()),
            triangles: Vec::with_capacity(mesh.triangles.len()),
            cull: true,
        };
        for ChunkPart {
            vertices,
            triangles,
            lo,
            hi,
        } in parts
        {
            let (vertices_from, triangles_from) = (raster.vertices.len(), raster.triangles.len());
            raster.vertices.extend_from_slice(&vertices);
            raster.triangles.extend_from_slice(&triangles);
            raster.chunks.push(RasterChunk {
                lo,
                hi,
                vertices: vertices_from..raster.vertices.len(),
                triangles: triangles_from..raster.triangles.len(),
            });
        }
        raster
    }

    /// Every chunk drawn in every view: the reference culling is checked against.
    #[cfg(test)]
    fn without_culling(mesh: &Mesh) -> MeshRaster {
        MeshRaster {
            cull: false,
            ..MeshRaster::new(mesh)
        }
    }

    /// Depth (and, `with_incidence`, the incidence) of the `window` of a `width x height`
    /// raster of `frame`, row-major over the window; NaN where no triangle covers a pixel.
    pub fn render(
        &self,
        frame: &Frame,
        width: u32,
        height: u32,
        window: Window,
        with_incidence: bool,
    ) -> (Vec<f32>, Option<Vec<f32>>) {
        let k = frame.intrinsics;
        let (sx, sy) = (
            width as f64 / k.width as f64,
            height as f64 / k.height as f64,
        );
        // A kept chunk's projected vertices (infinite x = behind the camera), and each
        // one's pixel bounds (see `CentreSpan`).
        let mut projected: Vec<(f64, f64, f64)> = Vec::with_capacity(3 * CHUNK_TRIANGLES);
        let mut spans: Vec<CentreSpan> = Vec::with_capacity(3 * CHUNK_TRIANGLES);
        let mut depth = vec![f32::INFINITY; window.len()];
        // With the incidence, `|n . ray|` of each pixel's nearest triangle so far: divided
        // by the ray's length once, for the winner, after every triangle is drawn (a
        // square root and a division for every write were a sixth of the rasteriser).
        let mut facing = with_incidence.then(|| vec![0f64; depth.len()]);
        let (fx, fy, cx, cy) = (k.fx * sx, k.fy * sy, k.cx * sx, k.cy * sy);
        let (wx0, wy0) = (window.x0 as i64, window.y0 as i64);
        let (wx1, wy1) = (
            wx0 + window.width as i64 - 1,
            wy0 + window.height as i64 - 1,
        );
        // The window's pixel rays in camera axes, per column and per row, for the
        // incidence.
        let (ray_x, ray_y): (Vec<f64>, Vec<f64>) = if with_incidence {
            (
                (wx0..=wx1).map(|x| (x as f64 + 0.5 - cx) / fx).collect(),
                (wy0..=wy1).map(|y| -(y as f64 + 0.5 - cy) / fy).collect(),
            )
        } else {
            (Vec::new(), Vec::new())
        };
        // Window pixel (x, y)'s ray in camera axes (OpenGL: -Z ahead, +Y up).
        let pixel_ray = |x: i64, y: i64| DVec3::new(ray_x[x as usize], ray_y[y as usize], -1.0);
        // The window as a corner's span is kept (see `CentreSpan`).
        let window_span = [wx0 as i32, wy0 as i32, -(wx1 as i32), -(wy1 as i32)];
        for chunk in &self.chunks {
            let (lo, hi) = (chunk.lo, chunk.hi);
            // A chunk whose image misses the window (or the view) is skipped whole.
            let misses = match frame.box_image_bounds(lo, hi) {
                Some((u0, u1, v0, v1)) => {
                    u1 * sx < wx0 as f64
                        || u0 * sx > (wx1 + 1) as f64
                        || v1 * sy < wy0 as f64
                        || v0 * sy > (wy1 + 1) as f64
                }
                None => !frame.may_see_box(lo, hi),
            };
            if misses && self.cull {
                continue;
            }
            let vertices = &self.vertices[chunk.vertices.clone()];
            project_corners(frame, (sx, sy), vertices, &mut projected, &mut spans);
            for t in &self.triangles[chunk.triangles.clone()] {
                // The pixels whose centres (x + 0.5) can lie in the triangle's bounds.
                // The triangles of a surface-nets mesh are mostly smaller than a pixel,
                // and most cover no centre at all: they end here, before anything else
                // is asked of them, on the corners' spans alone.
                let [x0, y0, x1, y1] = CentreSpan::of_triangle(
                    [
                        spans[t[0] as usize],
                        spans[t[1] as usize],
                        spans[t[2] as usize],
                    ],
                    window_span,
                );
                if x0 > x1 || y0 > y1 {
                    continue;
                }
                let (a, b, c) = (
                    projected[t[0] as usize],
                    projected[t[1] as usize],
                    projected[t[2] as usize],
                );
                if !(a.0.is_finite() && b.0.is_finite() && c.0.is_finite()) {
                    continue;
                }
                let area = (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0);
                if area.abs() < 1e-12 {
                    continue;
                }
                // A corner projected to an infinite or NaN row spans everything: its
                // triangle takes the bounds from the coordinates, as they always were.
                let [x0, y0, x1, y1] = if [a, b, c].iter().all(|p| p.1.is_finite()) {
                    [x0, y0, x1, y1].map(i64::from)
                } else {
                    let corners = [(a.0, a.1), (b.0, b.1), (c.0, c.1)];
                    bounds_of_coordinates(corners, (wx0, wy0), (wx1, wy1))
                };
                if x0 > x1 || y0 > y1 {
                    continue;
                }
                // The triangle's unit normal in camera axes, for the incidence: found at
                // its first nearest pixel, as most triangles that get here have none.
                let mut normal: Option<DVec3> = None;
                let unit_normal = || {
                    let vertex = |i: u16| {
                        let v = vertices[i as usize];
                        DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64)
                    };
                    let (p0, p1, p2) = (vertex(t[0]), vertex(t[1]), vertex(t[2]));
                    frame
                        .world_to_cam
                        .transform_vector3((p1 - p0).cross(p2 - p0))
                        .normalize_or_zero()
                };
                // Reciprocals once per triangle: the pixel loop then multiplies (five
                // divisions a pixel were most of its cost). The depths' at its first
                // pixel inside.
                let inv_area = 1.0 / area;
                let mut inverse_depths: Option<(f64, f64, f64)> = None;
                for y in y0..=y1 {
                    for x in x0..=x1 {
                        let (px, py) = (x as f64 + 0.5, y as f64 + 0.5);
                        let w0 = ((b.0 - px) * (c.1 - py) - (b.1 - py) * (c.0 - px)) * inv_area;
                        let w1 = ((c.0 - px) * (a.1 - py) - (c.1 - py) * (a.0 - px)) * inv_area;
                        let w2 = 1.0 - w0 - w1;
                        if w0 < 0.0 || w1 < 0.0 || w2 < 0.0 {
                            continue;
                        }
                        let (ia, ib, ic) = *inverse_depths
                            .get_or_insert_with(|| (1.0 / a.2, 1.0 / b.2, 1.0 / c.2));
                        let z = 1.0 / (w0 * ia + w1 * ib + w2 * ic);
                        let at = ((y - wy0) * window.width as i64 + (x - wx0)) as usize;
                        if (z as f32) < depth[at] {
                            depth[at] = z as f32;
                            if let Some(facing) = facing.as_mut() {
                                let n = *normal.get_or_insert_with(unit_normal);
                                facing[at] = n.dot(pixel_ray(x - wx0, y - wy0)).abs();
                            }
                        }
                    }
                }
            }
        }
        let incidence = facing.map(|facing| {
            let w = window.width.max(1) as usize;
            depth
                .iter()
                .zip(&facing)
                .enumerate()
                .map(|(at, (d, &f))| match d.is_finite() {
                    true => {
                        let ray = pixel_ray((at % w) as i64, (at / w) as i64);
                        (f / ray.length()) as f32
                    }
                    false => f32::NAN,
                })
                .collect()
        });
        depth
            .iter_mut()
            .filter(|d| d.is_infinite())
            .for_each(|d| *d = f32::NAN);
        (depth, incidence)
    }
}

/// `exp(-|D_mesh - D| / (2 sigma))`, 0 where the frame's depth is invalid. Where the mesh
/// has no depth (a hole, or beyond it) there is no evidence either way: such pixels get
/// the frame's median confidence, so that they count like a typical pixel of their view
/// (1 would let them outweigh every pixel the mesh vouches for). Quantised to u8
/// (255 = 1) to keep the maps of long sequences small.
/// `scale` multiplies the frame's depth first (a view's fitted scale, see [`fit_depth`];
/// 1 leaves it as it is).
pub fn confidence(mesh_depth: &[f32], depth: &DepthMap, scale: f32, sigma: f64) -> Vec<u8> {
    debug_assert_eq!(mesh_depth.len(), depth.data.len());
    let inv = 1.0 / (2.0 * sigma);
    // One pass writes each pixel's confidence and counts the known ones by value (a
    // u8's median is where the counts pass half): no list of them to select from, and
    // no second list of optional values. A pixel the mesh has no depth for holds 0
    // until a second pass, only where there are such pixels, gives it the median.
    let mut counts = [0u32; 256];
    let mut unknown = false;
    let mut conf: Vec<u8> = mesh_depth
        .iter()
        .zip(&depth.data)
        .map(|(&m, &d)| {
            let scaled = d * scale;
            if !scaled.is_finite() {
                // Known, as 0, where the mesh and the unscaled depth both are.
                counts[0] += u32::from(m.is_finite() && d.is_finite());
                0
            } else if !m.is_finite() {
                unknown = true;
                0
            } else {
                // Rounds to 0 beyond |D_mesh - D| = 2 sigma ln 510 (6.2 x 2 sigma; 16 cm at
                // the defaults): such a pixel contributes nothing, and a voxel that only
                // such pixels see gets no weight and is dropped as an outlier (flying
                // pixels, noise). On the noisy room this pruning is most of the gain.
                let c = ((-((m - scaled).abs() as f64) * inv).exp() * 255.0).round() as u8;
                counts[c as usize] += 1;
                c
            }
        })
        .collect();
    if unknown {
        let known: u32 = counts.iter().sum();
        let median = if known == 0 {
            255
        } else {
            // The value at sorted position known / 2.
            let mut below = 0;
            (0..=255u8)
                .find(|&c| {
                    below += counts[c as usize];
                    below > known / 2
                })
                .expect("the counts add up to known")
        };
        for ((c, &m), &d) in conf.iter_mut().zip(mesh_depth).zip(&depth.data) {
            if !m.is_finite() && (d * scale).is_finite() {
                *c = median;
            }
        }
    }
    conf
}

/// How one view's depth agrees with the mesh rendered into it.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DepthFit {
    /// The scale that maps the view's depth onto the mesh's: the median of
    /// `D_mesh / D` over the pixels where the two are within 20 % of each other (the rest
    /// are occlusions, holes and flying pixels, not the sensor's scale).
    pub scale: f32,
    /// The median of `|D_mesh - scale * D|` over those pixels, metres: the view's typical
    /// disagreement once its scale is corrected.
    pub residual: f64,
    /// How many pixels the fit used.
    pub pixels: usize,
}

/// Pixels a [`fit_depth`] needs: fewer say too little about a view's scale.
pub const MIN_FIT_PIXELS: usize = 256;

/// The least share of a view's valid depth pixels a [`fit_depth`] needs: a tile whose mesh
/// covers a sliver of the view (a far corner, all noise) says little about its scale.
pub const MIN_FIT_SHARE: f64 = 0.05;

/// A robust fit of the view's depth scale against the mesh's depth (`mesh_depth`, NaN
/// where the mesh has none); `None` when fewer than [`MIN_FIT_PIXELS`] pixels, or
/// [`MIN_FIT_SHARE`] of the view's valid ones, agree within 20 %. A depth sensor's miscalibration and drift are mostly such a scale; the
/// mesh, fused from every view, averages them out, so each view can be brought onto it.
pub fn fit_depth(mesh_depth: &[f32], depth: &DepthMap) -> Option<DepthFit> {
    fit_depth_in(mesh_depth, depth, valid_pixels(depth))
}

/// Valid (finite, positive) pixels of a depth map.
pub fn valid_pixels(depth: &DepthMap) -> usize {
    depth
        .data
        .iter()
        .filter(|d| d.is_finite() && **d > 0.0)
        .count()
}

/// [`fit_depth`] over a window of a view (`mesh_depth` and `depth` both cropped to it),
/// whose whole depth map has `view_valid` valid pixels ([`MIN_FIT_SHARE`] is of those).
pub fn fit_depth_in(mesh_depth: &[f32], depth: &DepthMap, view_valid: usize) -> Option<DepthFit> {
    let pairs: Vec<(f32, f32)> = mesh_depth
        .iter()
        .zip(&depth.data)
        .filter(|(m, d)| m.is_finite() && d.is_finite() && **d > 0.0)
        .map(|(&m, &d)| (m, d))
        .filter(|(m, d)| (0.8..1.25).contains(&(m / d)))
        .collect();
    if pairs.len() < MIN_FIT_PIXELS.max((view_valid as f64 * MIN_FIT_SHARE) as usize) {
        return None;
    }
    let median = |mut values: Vec<f32>| {
        let mid = values.len() / 2;
        *values.select_nth_unstable_by(mid, f32::total_cmp).1
    };
    let scale = median(pairs.iter().map(|(m, d)| m / d).collect());
    let residual = median(pairs.iter().map(|(m, d)| (m - scale * d).abs()).collect());
    Some(DepthFit {
        scale,
        residual: residual as f64,
        pixels: pairs.len(),
    })
}

#[cfg(test)]
mod tests {
    use glam::DVec3;

    use super::*;

    /// [`confidence`] as first written: each pixel's optional value, then the median of
    /// the known ones by selection.
    fn confidence_reference(
        mesh_depth: &[f32],
        depth: &DepthMap,
        scale: f32,
        sigma: f64,
    ) -> Vec<u8> {
        let inv = 1.0 / (2.0 * sigma);
        let mut conf: Vec<Option<u8>> = mesh_depth
            .iter()
            .zip(&depth.data)
            .map(|(&m, &d)| {
                let d = d * scale;
                if !d.is_finite() {
                    Some(0)
                } else if !m.is_finite() {
                    None
                } else {
                    Some(((-((m - d).abs() as f64) * inv).exp() * 255.0).round() as u8)
                }
            })
            .collect();
        let mut known: Vec<u8> = mesh_depth
            .iter()
            .zip(&depth.data)
            .zip(&conf)
            .filter(|((m, d), _)| m.is_finite() && d.is_finite())
            .filter_map(|(_, c)| *c)
            .collect();
        let median = if known.is_empty() {
            255
        } else {
            let mid = known.len() / 2;
            *known.select_nth_unstable(mid).1
        };
        conf.iter_mut().map(|c| c.unwrap_or(median)).collect()
    }

    #[test]
    fn confidence_is_its_first_form_on_every_kind_of_pixel() {
        // Mesh and sensor depths near each other, holes in either, infinities, and scales
        // that keep, shift and overflow the depth; the lengths give both parities of the
        // known count.
        let mut seed = 0x9e37_79b9_7f4a_7c15u64;
        let mut next = move || {
            seed ^= seed << 13;
            seed ^= seed >> 7;
            seed ^= seed << 17;
            seed
        };
        for (case, len) in [0usize, 1, 2, 7, 64, 999, 4096].into_iter().enumerate() {
            for &(scale, sigma) in &[(1.0f32, 0.0075), (1.03, 0.02), (f32::MAX, 0.01), (0.0, 0.1)] {
                for holes in [0u64, 3, 50, 100] {
                    let mut pick = |base: f32| -> f32 {
                        let r = next();
                        match r % 100 {
                            x if x < holes / 2 => f32::NAN,
                            x if x < holes / 2 + 1 && holes > 0 => f32::INFINITY,
                            _ => base + ((r >> 8) % 1000) as f32 * 1e-4,
                        }
                    };
                    let mesh: Vec<f32> = (0..len).map(|_| pick(2.0)).collect();
                    let data: Vec<f32> = (0..len).map(|_| pick(2.02)).collect();
                    let depth = DepthMap {
                        width: len as u32,
                        height: 1,
                        data,
                    };
                    assert_eq!(
                        confidence(&mesh, &depth, scale, sigma),
                        confidence_reference(&mesh, &depth, scale, sigma),
                        "case {case}: {len} pixels, scale {scale}, sigma {sigma}, holes {holes}%"
                    );
                }
            }
        }
    }

    /// Two triangles: the square [0, 1]^2 at z = 0.5.
    fn unit_square() -> Mesh {
        Mesh {
            vertices: vec![
                [0.0, 0.0, 0.5],
                [1.0, 0.0, 0.5],
                [1.0, 1.0, 0.5],
                [0.0, 1.0, 0.5],
            ],
            triangles: vec![[0, 1, 2], [0, 2, 3]],
            ..Default::default()
        }
    }

    /// A wavy 60 x 60-quad patch over [0, 3]^2 (7200 triangles: many culling chunks).
    fn wavy_patch() -> Mesh {
        let n = 60u32;
        let mut mesh = Mesh::default();
        for j in 0..=n {
            for i in 0..=n {
                let (x, y) = (3.0 * i as f32 / n as f32, 3.0 * j as f32 / n as f32);
                mesh.vertices
                    .push([x, y, 0.2 * (x * 2.0).sin() * (y * 3.0).cos()]);
            }
        }
        for j in 0..n {
            for i in 0..n {
                let v = j * (n + 1) + i;
                mesh.triangles.push([v, v + 1, v + n + 2]);
                mesh.triangles.push([v, v + n + 2, v + n + 1]);
            }
        }
        mesh
    }

    #[test]
    fn a_window_renders_what_the_whole_view_shows_there_and_culling_drops_nothing() {
        let mesh = wavy_patch();
        let frame = Frame::looking_down_for_tests(DVec3::new(1.2, 1.7, 2.5), 96, 80, 45.0);
        let raster = MeshRaster::new(&mesh);
        let (full, full_incidence) = raster.render(&frame, 96, 80, Window::full(96, 80), true);
        // Every triangle, without culling: the reference.
        let reference = MeshRaster::without_culling(&mesh)
            .render(&frame, 96, 80, Window::full(96, 80), false)
            .0;
        let same = |a: &[f32], b: &[f32]| {
            a.iter()
                .zip(b)
                .all(|(x, y)| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan()))
        };
        assert!(same(&full, &reference));
        let covered = full.iter().filter(|d| d.is_finite()).count();
        assert!(covered > 1500, "{covered} pixels covered");
        // A window of the raster is exactly the crop of the whole render.
        let window = Window {
            x0: 17,
            y0: 9,
            width: 41,
            height: 33,
        };
        let (part, part_incidence) = raster.render(&frame, 96, 80, window, true);
        assert!(same(&part, &window.crop(&full, 96)));
        assert!(same(
            &part_incidence.unwrap(),
            &window.crop(&full_incidence.unwrap(), 96)
        ));
        // A box's window holds the raster pixel of every point inside the box.
        let (lo, hi) = (DVec3::new(0.4, 0.9, -0.1), DVec3::new(1.1, 1.3, 0.3));
        let w = Window::of_box(&frame, 48, 40, lo, hi).unwrap();
        assert!(w.len() < 48 * 40 / 2, "{w:?}");
        for i in 0..200 {
            let t = DVec3::new(
                (i % 7) as f64 / 6.0,
                (i % 11) as f64 / 10.0,
                (i % 5) as f64 / 4.0,
            );
            let p = lo + (hi - lo) * t;
            let (u, v, _) = frame.project(p).unwrap();
            let pixel = lesv_scene::raster_index(u, v, 96, 80, 48, 40).unwrap();
            assert!(
                w.index((pixel % 48) as u32, (pixel / 48) as u32).is_some(),
                "{p:?}"
            );
        }
        let behind = DVec3::new(1.2, 1.7, 3.0);
        assert_eq!(Window::of_box(&frame, 48, 40, behind, behind + 0.1), None);
    }

    /// Every pixel tested against every triangle, with the renderer's own inside test
    /// and depth: what the bounds and culling may only speed up.
    fn brute_force_depth(mesh: &Mesh, frame: &Frame, width: u32, height: u32) -> Vec<f32> {
        let k = frame.intrinsics;
        let (sx, sy) = (
            width as f64 / k.width as f64,
            height as f64 / k.height as f64,
        );
        let vertex = |i: u32| {
            let v = mesh.vertices[i as usize];
            let (u, w, z) = frame
                .project(DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64))
                .unwrap();
            (u * sx, w * sy, z)
        };
        let mut depth = vec![f32::INFINITY; (width * height) as usize];
        for t in &mesh.triangles {
            let (a, b, c) = (vertex(t[0]), vertex(t[1]), vertex(t[2]));
            let area = (b.0 - a.0) * (c.1 - a.1) - (b.1 - a.1) * (c.0 - a.0);
            if area.abs() < 1e-12 {
                continue;
            }
            let (inv_area, ia, ib, ic) = (1.0 / area, 1.0 / a.2, 1.0 / b.2, 1.0 / c.2);
            for (at, d) in depth.iter_mut().enumerate() {
                let px = (at as u32 % width) as f64 + 0.5;
                let py = (at as u32 / width) as f64 + 0.5;
                let w0 = ((b.0 - px) * (c.1 - py) - (b.1 - py) * (c.0 - px)) * inv_area;
                let w1 = ((c.0 - px) * (a.1 - py) - (c.1 - py) * (a.0 - px)) * inv_area;
                let w2 = 1.0 - w0 - w1;
                if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                    *d = d.min((1.0 / (w0 * ia + w1 * ib + w2 * ic)) as f32);
                }
            }
        }
        depth
            .iter()
            .map(|&d| if d.is_finite() { d } else { f32::NAN })
            .collect()
    }

    #[test]
    fn sub_pixel_triangles_cover_exactly_the_pixel_centres_inside_them() {
        // The wavy patch seen from far away: most triangles are smaller than a pixel
        // (the case of a fine surface-nets mesh in a small view), some cover a centre.
        let mesh = wavy_patch();
        let frame = Frame::looking_down_for_tests(DVec3::new(1.4, 1.6, 6.0), 48, 40, 60.0);
        let fast = render_depth(&mesh, &frame, 48, 40);
        let reference = brute_force_depth(&mesh, &frame, 48, 40);
        let covered = reference.iter().filter(|d| d.is_finite()).count();
        assert!(covered > 400, "{covered} pixels covered");
        for (i, (a, b)) in fast.iter().zip(&reference).enumerate() {
            assert!(
                a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                "pixel {i}: {a} vs {b}"
            );
        }
    }

    #[test]
    fn a_plane_renders_at_its_depth_and_confidence_falls_with_disagreement() {
        // The square seen from (0.5, 0.5, 3) looking down.
        let mesh = unit_square();
        let frame = Frame::looking_down_for_tests(DVec3::new(0.5, 0.5, 3.0), 64, 64, 40.0);
        let depth = render_depth(&mesh, &frame, 32, 32); // half resolution
        let centre = depth[16 * 32 + 16];
        assert!((centre - 2.5).abs() < 1e-5, "{centre}");
        assert!(depth[0].is_nan(), "a corner pixel sees no mesh");
        let covered = depth.iter().filter(|d| d.is_finite()).count();
        // The square spans 40 / 2.5 = 16 px at full resolution, 8 at half: 64 pixels.
        assert!((56..=72).contains(&covered), "{covered} pixels covered");

        let mut frame_depth = DepthMap {
            width: 32,
            height: 32,
            data: vec![2.5; 32 * 32],
        };
        frame_depth.data[16 * 32 + 16] = 2.7; // 0.2 m off the mesh
        frame_depth.data[16 * 32 + 17] = f32::NAN;
        let conf = confidence(&depth, &frame_depth, 1.0, 0.1);
        assert_eq!(conf[16 * 32 + 15], 255);
        assert_eq!(conf[16 * 32 + 16], ((-1.0f64).exp() * 255.0).round() as u8); // exp(-0.2 / 0.2)
        assert_eq!(conf[16 * 32 + 17], 0);
        assert_eq!(
            conf[0], 255,
            "no mesh there: the frame's median (all others agree)"
        );
        // With most covered pixels off by 0.2 m, the median (and so the uncovered pixels) drops.
        let off = DepthMap {
            width: 32,
            height: 32,
            data: depth
                .iter()
                .map(|d| if d.is_finite() { d + 0.2 } else { 2.5 })
                .collect(),
        };
        let conf = confidence(&depth, &off, 1.0, 0.1);
        assert_eq!(conf[0], conf[16 * 32 + 16]);
        assert_eq!(conf[0], ((-1.0f64).exp() * 255.0).round() as u8);
    }

    #[test]
    fn a_view_off_by_three_percent_is_fitted_back_onto_the_mesh() {
        let mesh = unit_square();
        let frame = Frame::looking_down_for_tests(DVec3::new(0.5, 0.5, 1.5), 64, 64, 40.0);
        let rendered = render_depth(&mesh, &frame, 64, 64);
        // The sensor reads 3 % short, and a tenth of its pixels are something else
        // (an occluder half a metre nearer): the fit ignores those.
        let data = rendered
            .iter()
            .enumerate()
            .map(|(i, &m)| if i % 10 == 0 { m - 0.5 } else { m / 1.03 })
            .collect();
        let sensor = DepthMap {
            width: 64,
            height: 64,
            data,
        };
        let fit = fit_depth(&rendered, &sensor).unwrap();
        assert!((fit.scale - 1.03).abs() < 1e-3, "{fit:?}");
        assert!(fit.residual < 1e-3, "{fit:?}");
        let covered = rendered.iter().filter(|m| m.is_finite()).count();
        assert!(
            fit.pixels < covered && fit.pixels > covered * 8 / 10,
            "{fit:?}"
        );
        // Corrected, the confidence is full where the sensor saw the plane.
        let conf = confidence(&rendered, &sensor, fit.scale, 0.01);
        let i = (0..conf.len())
            .find(|&i| rendered[i].is_finite() && i % 10 != 0)
            .unwrap();
        assert_eq!(conf[i], 255);
        // Too little overlap says nothing: no mesh, or a mesh over a sliver of the view
        // (300 pixels, enough in number but under 5 % of a fully valid 128 x 128 view).
        let empty = vec![f32::NAN; rendered.len()];
        assert_eq!(fit_depth(&empty, &sensor), None);
        let everywhere = DepthMap {
            width: 128,
            height: 128,
            data: vec![2.0; 128 * 128],
        };
        let sliver: Vec<f32> = (0..128 * 128)
            .map(|i| if i < 300 { 2.06 } else { f32::NAN })
            .collect();
        assert_eq!(fit_depth(&sliver, &everywhere), None);
        let half: Vec<f32> = (0..128 * 128)
            .map(|i| if i < 8192 { 2.06 } else { f32::NAN })
            .collect();
        assert!((fit_depth(&half, &everywhere).unwrap().scale - 1.03).abs() < 1e-4);
    }

    #[test]
    fn incidence_is_one_straight_on_and_falls_with_the_rays_angle() {
        let frame = Frame::looking_down_for_tests(DVec3::new(0.5, 0.5, 1.5), 64, 64, 40.0);
        let (depth, incidence) = render_depth_incidence(&unit_square(), &frame, 64, 64);
        let plain = render_depth(&unit_square(), &frame, 64, 64);
        assert!(
            depth
                .iter()
                .zip(&plain)
                .all(|(a, b)| a.to_bits() == b.to_bits())
        );
        // Where depth is NaN, so is the incidence; elsewhere the plane faces the camera,
        // so the cosine is that of the pixel's ray with the optical axis.
        for (i, (&d, &c)) in depth.iter().zip(&incidence).enumerate() {
            assert_eq!(d.is_nan(), c.is_nan(), "pixel {i}");
            if d.is_nan() {
                continue;
            }
            let (x, y) = ((i % 64) as f64 + 0.5 - 32.0, (i / 64) as f64 + 0.5 - 32.0);
            let want = 1.0 / (1.0 + (x * x + y * y) / (40.0 * 40.0)).sqrt();
            assert!((c as f64 - want).abs() < 1e-4, "pixel {i}: {c} vs {want}");
        }
        let off_axis = incidence[2 * 64 + 2];
        assert!(off_axis.is_nan() || off_axis < 0.8, "{off_axis}");
    }
}
