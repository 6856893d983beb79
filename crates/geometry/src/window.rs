//! Windows of a view's raster: the rectangle of pixels a tile's voxels and mesh can
//! fall in, so that a tile renders, weighs and keeps only those pixels of each view.
//!
//! A tile's bounding box gives a window from its corners' images, but a box that
//! reaches behind the camera (a camera inside a room, and most tiles around it) has no
//! bounded image, so its window was the whole raster: on a 200-view room of 8 tiles,
//! 945 of 1360 windows, and 72.6 M of their 84.2 M pixels. [`PointRuns`] bounds what
//! actually lands in the view instead: points in runs with a box each, a box wholly in
//! front bounded by its corners' images, a box across the camera's plane by its points.

use glam::DVec3;
use lesv_scene::Frame;

/// A rectangle of raster pixels, `[x0, x0 + width) x [y0, y0 + height)`: the part of a
/// view a tile's voxels can project into, so that a tile renders and weighs only those.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Window {
    pub x0: u32,
    pub y0: u32,
    pub width: u32,
    pub height: u32,
}

impl Window {
    /// The whole `width x height` raster.
    pub fn full(width: u32, height: u32) -> Window {
        Window {
            x0: 0,
            y0: 0,
            width,
            height,
        }
    }

    /// No pixels.
    pub const EMPTY: Window = Window {
        x0: 0,
        y0: 0,
        width: 0,
        height: 0,
    };

    pub fn len(&self) -> usize {
        self.width as usize * self.height as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The pixels of a `width x height` raster of `frame` that points of the box
    /// `[lo, hi]` can fall in (by [`lesv_scene::raster_index`]'s rounding): the bounds of
    /// its corners' images; the whole raster when a corner is behind the camera; `None`
    /// when the view cannot see the box.
    pub fn of_box(frame: &Frame, width: u32, height: u32, lo: DVec3, hi: DVec3) -> Option<Window> {
        if !frame.may_see_box(lo, hi) {
            return None;
        }
        let Some((u0, u1, v0, v1)) = frame.box_image_bounds(lo, hi) else {
            return Some(Window::full(width, height));
        };
        Window::around(frame, width, height, ImageBounds { u0, u1, v0, v1 }, 0.0)
    }

    /// The pixels of a `width x height` raster of `frame` that image points within
    /// `bounds` can fall in, a pixel wider on every side (so that no rounding of a
    /// point's pixel, here or where it is looked up, can leave it out); `None` when that
    /// misses the raster.
    pub fn of_bounds(
        frame: &Frame,
        width: u32,
        height: u32,
        bounds: ImageBounds,
    ) -> Option<Window> {
        if bounds.is_empty() {
            return None;
        }
        Window::around(frame, width, height, bounds, 1.0)
    }

    /// The raster pixels holding image points within `bounds`, `margin` pixels wider
    /// on every side, clipped to the raster.
    fn around(
        frame: &Frame,
        width: u32,
        height: u32,
        b: ImageBounds,
        margin: f64,
    ) -> Option<Window> {
        let k = frame.intrinsics;
        let (sx, sy) = (
            width as f64 / k.width as f64,
            height as f64 / k.height as f64,
        );
        let clamp = |v: f64, n: u32| v.clamp(0.0, n as f64) as u32;
        let (x0, x1) = (
            clamp((b.u0 * sx).floor() - margin, width),
            clamp((b.u1 * sx).floor() + 1.0 + margin, width),
        );
        let (y0, y1) = (
            clamp((b.v0 * sy).floor() - margin, height),
            clamp((b.v1 * sy).floor() + 1.0 + margin, height),
        );
        (x1 > x0 && y1 > y0).then_some(Window {
            x0,
            y0,
            width: x1 - x0,
            height: y1 - y0,
        })
    }

    /// The pixels in both windows.
    pub fn intersect(&self, other: &Window) -> Window {
        let (x0, y0) = (self.x0.max(other.x0), self.y0.max(other.y0));
        let x1 = (self.x0 + self.width).min(other.x0 + other.width);
        let y1 = (self.y0 + self.height).min(other.y0 + other.height);
        if x1 <= x0 || y1 <= y0 {
            return Window::EMPTY;
        }
        Window {
            x0,
            y0,
            width: x1 - x0,
            height: y1 - y0,
        }
    }

    /// Index in the window of raster pixel `(x, y)`, if it lies inside.
    #[inline]
    pub fn index(&self, x: u32, y: u32) -> Option<usize> {
        let (dx, dy) = (x.wrapping_sub(self.x0), y.wrapping_sub(self.y0));
        (dx < self.width && dy < self.height)
            .then(|| dy as usize * self.width as usize + dx as usize)
    }

    /// The window's part of a full-raster `values` (row-major, `raster_width` wide).
    pub fn crop<T: Copy>(&self, values: &[T], raster_width: u32) -> Vec<T> {
        let mut out = Vec::with_capacity(self.len());
        for y in self.y0..self.y0 + self.height {
            let row = (y * raster_width + self.x0) as usize;
            out.extend_from_slice(&values[row..row + self.width as usize]);
        }
        out
    }
}

/// Bounds of image points `(u, v)` (the frame's image pixels, as [`Frame::project`]
/// gives them); empty, or unbounded where a point has no row.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ImageBounds {
    pub u0: f64,
    pub u1: f64,
    pub v0: f64,
    pub v1: f64,
}

impl ImageBounds {
    pub const EMPTY: ImageBounds = ImageBounds {
        u0: f64::INFINITY,
        u1: f64::NEG_INFINITY,
        v0: f64::INFINITY,
        v1: f64::NEG_INFINITY,
    };

    /// Every point of the image plane.
    const ALL: ImageBounds = ImageBounds {
        u0: f64::NEG_INFINITY,
        u1: f64::INFINITY,
        v0: f64::NEG_INFINITY,
        v1: f64::INFINITY,
    };

    pub fn is_empty(&self) -> bool {
        !(self.u0 <= self.u1 && self.v0 <= self.v1)
    }

    pub fn union(self, other: ImageBounds) -> ImageBounds {
        if other.is_empty() {
            return self;
        }
        if self.is_empty() {
            return other;
        }
        ImageBounds {
            u0: self.u0.min(other.u0),
            u1: self.u1.max(other.u1),
            v0: self.v0.min(other.v0),
            v1: self.v1.max(other.v1),
        }
    }

    fn add(&mut self, u: f64, v: f64) {
        *self = self.union(ImageBounds {
            u0: u,
            u1: u,
            v0: v,
            v1: v,
        });
    }

    /// The part inside `[0, width] x [0, height]`.
    fn clipped(self, width: f64, height: f64) -> ImageBounds {
        ImageBounds {
            u0: self.u0.max(0.0),
            u1: self.u1.min(width),
            v0: self.v0.max(0.0),
            v1: self.v1.min(height),
        }
    }
}

/// Points to bound in views, kept in runs of consecutive points with a box each, and
/// the runs in blocks with a box each: points listed in spatial order (Morton-ordered
/// voxel centres, a surface-nets mesh's vertices in cell order) make small boxes. A box
/// wholly in front of a camera is bounded by its eight corners' images: a block whose
/// bounds add nothing to what is already bounded is done with eight projections, and a
/// run with eight instead of its points'.
pub struct PointRuns {
    points: Vec<DVec3>,
    runs: Vec<(DVec3, DVec3)>,
    blocks: Vec<(DVec3, DVec3)>,
}

/// Points per run, and runs per block.
const RUN_POINTS: usize = 64;
const BLOCK_RUNS: usize = 16;

/// Which of a view's points [`PointRuns::image_bounds`] bounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Within {
    /// Every point in front of the camera with a column (as the mesh rasteriser draws a
    /// triangle of such corners; one without a row spans the whole image).
    Front,
    /// Each point that projects inside the image (as a voxel takes a sample).
    Image,
}

fn bounding_box(boxes: impl Iterator<Item = (DVec3, DVec3)>) -> (DVec3, DVec3) {
    boxes.fold(
        (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY)),
        |(lo, hi), (a, b)| (lo.min(a), hi.max(b)),
    )
}

impl PointRuns {
    pub fn new(points: Vec<DVec3>) -> PointRuns {
        let runs: Vec<_> = points
            .chunks(RUN_POINTS)
            .map(|run| bounding_box(run.iter().map(|&p| (p, p))))
            .collect();
        let blocks = runs
            .chunks(BLOCK_RUNS)
            .map(|block| bounding_box(block.iter().copied()))
            .collect();
        PointRuns {
            points,
            runs,
            blocks,
        }
    }

    /// The bounds of the images of the points `within` asks for; a pixel's rounding
    /// aside (see [`Window::of_bounds`]), every such point's image is inside them.
    pub fn image_bounds(&self, frame: &Frame, within: Within) -> ImageBounds {
        let k = frame.intrinsics;
        let (w, h) = (k.width as f64, k.height as f64);
        let mut total = ImageBounds::EMPTY;
        let of_box = |lo: DVec3, hi: DVec3| match frame.box_image_bounds(lo, hi) {
            Some((u0, u1, v0, v1)) => {
                let b = ImageBounds { u0, u1, v0, v1 };
                // Any finite corners give finite images; else look at the points.
                match (b.is_empty(), within) {
                    (true, _) => BoxImage::SeePoints,
                    (false, Within::Front) => BoxImage::Bounded(b),
                    (false, Within::Image) => BoxImage::Bounded(b.clipped(w, h)),
                }
            }
            // A corner behind the camera, and (the view cannot see the box) so are all
            // eight: so is the box, and every point.
            None if !frame.may_see_box(lo, hi) => BoxImage::Behind,
            None => BoxImage::SeePoints,
        };
        let runs = || self.points.chunks(RUN_POINTS).zip(&self.runs);
        for (b, &(lo, hi)) in self.blocks.iter().enumerate() {
            match of_box(lo, hi) {
                BoxImage::Behind => continue,
                BoxImage::Bounded(bounds) if total.union(bounds) == total => continue,
                _ => {}
            }
            for (run, &(lo, hi)) in runs().skip(b * BLOCK_RUNS).take(BLOCK_RUNS) {
                let bounds = match of_box(lo, hi) {
                    BoxImage::Behind => continue,
                    BoxImage::Bounded(bounds) => bounds,
                    BoxImage::SeePoints => points_bounds(frame, run, within),
                };
                total = total.union(bounds);
            }
        }
        total
    }
}

/// What a box of points can add to a view's bounds.
enum BoxImage {
    /// Nothing: the box, and every point in it, is behind the camera.
    Behind,
    /// Its points must be projected one by one (it reaches behind the camera).
    SeePoints,
    /// These bounds, its corners' images: it is wholly in front.
    Bounded(ImageBounds),
}

/// The bounds of the images of the points of `run` that `within` asks for.
fn points_bounds(frame: &Frame, run: &[DVec3], within: Within) -> ImageBounds {
    let k = frame.intrinsics;
    let (w, h) = (k.width as f64, k.height as f64);
    let mut bounds = ImageBounds::EMPTY;
    for &p in run {
        let Some((u, v, _)) = frame.project(p) else {
            continue;
        };
        match within {
            Within::Image if u >= 0.0 && v >= 0.0 && u < w && v < h => bounds.add(u, v),
            Within::Image => {}
            // The rasteriser drops a triangle with a corner without a column, and lets
            // one without a row span everything.
            Within::Front if !u.is_finite() => {}
            Within::Front if !v.is_finite() => return ImageBounds::ALL,
            Within::Front => bounds.add(u, v),
        }
    }
    bounds
}

#[cfg(test)]
mod tests {
    use glam::{DQuat, DVec3};

    use super::*;
    use crate::test_util;
    use crate::{Mesh, MeshRaster};

    /// A floor `(x, 0, z)` from `x0..x1`, `z0..z1`, in rows of `step`, as a grid of
    /// triangles (vertices row by row: spatial order, as a surface-nets mesh's are).
    fn floor(x0: f64, x1: f64, z0: f64, z1: f64, step: f64) -> Mesh {
        let (nx, nz) = (((x1 - x0) / step) as u32 + 1, ((z1 - z0) / step) as u32 + 1);
        let mut mesh = Mesh::default();
        for j in 0..nz {
            for i in 0..nx {
                let (x, z) = (x0 + i as f64 * step, z0 + j as f64 * step);
                mesh.vertices.push([x as f32, 0.0, z as f32]);
            }
        }
        for j in 0..nz - 1 {
            for i in 0..nx - 1 {
                let v = j * nx + i;
                mesh.triangles.push([v, v + 1, v + nx]);
                mesh.triangles.push([v + 1, v + nx + 1, v + nx]);
            }
        }
        mesh
    }

    fn points(mesh: &Mesh) -> Vec<DVec3> {
        mesh.vertices
            .iter()
            .map(|v| DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64))
            .collect()
    }

    /// A camera 1.5 m above a floor that reaches far behind it, looking ahead (-Z) and a
    /// little down: the floor's box reaches behind the camera, so the box alone bounds
    /// nothing; what the view shows is the lower part of its image.
    fn camera_over_a_floor() -> (Frame, Mesh) {
        let tilt = DQuat::from_rotation_x(-0.35);
        let frame = test_util::frame(tilt, DVec3::new(0.3, 1.5, 0.2));
        (frame, floor(-4.0, 4.0, -6.0, 5.0, 0.05))
    }

    #[test]
    fn bounds_hold_every_point_they_ask_for_when_the_points_reach_behind_the_camera() {
        let (frame, mesh) = camera_over_a_floor();
        let points = points(&mesh);
        let runs = PointRuns::new(points.clone());
        let (w, h) = (320.0, 240.0);
        let (mut in_image, mut behind) = (0, 0);
        for within in [Within::Image, Within::Front] {
            let bounds = runs.image_bounds(&frame, within);
            let mut tight = ImageBounds::EMPTY;
            for &p in &points {
                let Some((u, v, _)) = frame.project(p) else {
                    behind += 1;
                    continue;
                };
                let inside = u >= 0.0 && v >= 0.0 && u < w && v < h;
                in_image += usize::from(inside);
                if within == Within::Image && !inside {
                    continue;
                }
                tight.add(u, v);
                assert!(
                    bounds.u0 <= u && u <= bounds.u1 && bounds.v0 <= v && v <= bounds.v1,
                    "{within:?}: {p:?} at ({u}, {v}) outside {bounds:?}"
                );
            }
            if within == Within::Image {
                // Boxes wholly in front are bounded by their corners: a little wider than
                // the points, never wider than the image.
                assert!(
                    bounds.u0 >= 0.0 && bounds.u1 <= w && bounds.v1 <= h,
                    "{bounds:?}"
                );
                assert!(bounds.v0 >= tight.v0 - 10.0, "{bounds:?} vs {tight:?}");
            }
        }
        assert!(
            in_image > 1000 && behind > 1000,
            "{in_image} in the image, {behind} behind"
        );
        // The box reaches behind the camera: its window is the whole raster; the points'
        // is the lower part, where the floor is.
        let (lo, hi) = (DVec3::new(-4.0, 0.0, -6.0), DVec3::new(4.0, 0.0, 5.0));
        assert_eq!(
            Window::of_box(&frame, 160, 120, lo, hi),
            Some(Window::full(160, 120))
        );
        let seen = runs.image_bounds(&frame, Within::Image);
        let window = Window::of_bounds(&frame, 160, 120, seen).unwrap();
        assert!(window.len() < 160 * 120 * 3 / 4, "{window:?}");
        // Nothing in view: no window.
        let away = test_util::frame(DQuat::from_rotation_x(1.2), DVec3::new(0.3, 1.5, 0.2));
        assert_eq!(runs.image_bounds(&away, Within::Image), ImageBounds::EMPTY);
    }

    #[test]
    fn a_meshs_bounds_hold_every_pixel_it_covers_so_its_window_renders_what_the_view_shows() {
        let (frame, mesh) = camera_over_a_floor();
        let raster = MeshRaster::new(&mesh);
        let (full, _) = raster.render(&frame, 160, 120, Window::full(160, 120), false);
        let bounds = PointRuns::new(points(&mesh)).image_bounds(&frame, Within::Front);
        let window = Window::of_bounds(&frame, 160, 120, bounds).unwrap();
        let covered: Vec<usize> = (0..full.len()).filter(|&i| full[i].is_finite()).collect();
        assert!(covered.len() > 2000, "{} pixels covered", covered.len());
        for &i in &covered {
            let (x, y) = ((i % 160) as u32, (i / 160) as u32);
            assert!(
                window.index(x, y).is_some(),
                "pixel ({x}, {y}) outside {window:?}"
            );
        }
        let (part, _) = raster.render(&frame, 160, 120, window, false);
        let cropped = window.crop(&full, 160);
        assert!(
            part.iter()
                .zip(&cropped)
                .all(|(a, b)| a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()))
        );
        assert!(window.len() < full.len(), "{window:?}");
    }

    #[test]
    fn windows_intersect_and_bounds_unite_as_rectangles() {
        let a = Window {
            x0: 2,
            y0: 3,
            width: 10,
            height: 4,
        };
        let b = Window {
            x0: 8,
            y0: 0,
            width: 10,
            height: 5,
        };
        let both = Window {
            x0: 8,
            y0: 3,
            width: 4,
            height: 2,
        };
        assert_eq!(a.intersect(&b), both);
        assert_eq!(b.intersect(&a), both);
        let far = Window { x0: 40, ..b };
        assert!(a.intersect(&far).is_empty());
        let p = ImageBounds {
            u0: 1.0,
            u1: 2.0,
            v0: 3.0,
            v1: 4.0,
        };
        assert_eq!(p.union(ImageBounds::EMPTY), p);
        assert_eq!(ImageBounds::EMPTY.union(p), p);
        // An empty part of a clip adds nothing either.
        let off = ImageBounds {
            u0: -9.0,
            u1: -5.0,
            ..p
        }
        .clipped(320.0, 240.0);
        assert!(off.is_empty());
        assert_eq!(p.union(off), p);
    }
}
