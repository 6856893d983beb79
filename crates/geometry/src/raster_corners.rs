//! A mesh chunk's corners projected into a view for [`MeshRaster`](crate::MeshRaster):
//! pixel coordinates, depth, and the pixel centres each corner's coordinates allow
//! ([`CentreSpan`]), from which a triangle's pixel bounds follow with integer minima.
//!
//! Four corners at a time with AVX where the CPU has it, one at a time otherwise: the
//! same IEEE operations in the same order as [`Frame::project`] (glam's `DMat4`
//! transform written out), so the same bits.

use glam::DVec3;
use lesv_scene::Frame;

/// Half a pixel, and a little more: pixel `x` can be covered when its centre `x + 0.5`
/// lies within a triangle's bounds `[lo, hi]`, i.e. for `ceil(lo - 0.5) <= x <=
/// floor(hi - 0.5)`; the extra 1e-7 pixel widens that so that rounding in the inside
/// test (which decides) never meets a pixel the bounds left out.
pub(crate) const CENTRE_SLACK: f64 = 0.5 + 1e-7;

/// The pixel columns and rows whose centres a projected corner's coordinates allow, as
/// `[first column, first row, -last column, -last row]`: a triangle's are the lane-wise
/// minimum of its corners' (then clamped to the window), which is exactly what its
/// bounds give, since rounding a difference with a constant, `ceil`, `floor` and the
/// saturating casts all keep order. Found once per projected corner, not three times
/// per triangle; negated last ones let one minimum serve all four lanes.
#[derive(Clone, Copy)]
pub(crate) struct CentreSpan([i32; 4]);

impl CentreSpan {
    #[inline]
    pub(crate) fn of(u: f64, v: f64) -> CentreSpan {
        if u.is_finite() && v.is_finite() {
            CentreSpan([
                (u - CENTRE_SLACK).ceil() as i32,
                (v - CENTRE_SLACK).ceil() as i32,
                -((u - 1.0 + CENTRE_SLACK).floor()) as i32,
                -((v - 1.0 + CENTRE_SLACK).floor()) as i32,
            ])
        } else if !u.is_finite() {
            // Behind the camera (see `render`), or no column: the triangle is dropped
            // whatever its bounds, so this corner widens nothing.
            CentreSpan([i32::MAX; 4])
        } else {
            // No row: every pixel, so the triangle goes on to the tests on its
            // coordinates.
            CentreSpan([i32::MIN + 1; 4])
        }
    }

    /// `[x0, y0, x1, y1]` of a triangle with corners `corners` in a window whose own span
    /// is `window` (`[x0, y0, -x1, -y1]`): empty when `x0 > x1` or `y0 > y1`.
    #[inline]
    pub(crate) fn of_triangle(corners: [CentreSpan; 3], window: [i32; 4]) -> [i32; 4] {
        let lane = |i: usize| corners[0].0[i].min(corners[1].0[i]).min(corners[2].0[i]);
        [
            lane(0).max(window[0]),
            lane(1).max(window[1]),
            -lane(2).max(window[2]),
            -lane(3).max(window[3]),
        ]
    }
}

/// `[x0, y0, x1, y1]`: the pixels whose centres can lie in the bounds of a triangle
/// with corners `(u, v)` `corners`, within the window `lo..=hi` (columns and rows), from
/// the coordinates themselves: what [`CentreSpan::of_triangle`] gives, and the rule for
/// a corner without a row (the slack keeps every centre the inside test can accept).
pub(crate) fn bounds_of_coordinates(
    corners: [(f64, f64); 3],
    (x_lo, y_lo): (i64, i64),
    (x_hi, y_hi): (i64, i64),
) -> [i64; 4] {
    let [a, b, c] = corners;
    [
        ((a.0.min(b.0).min(c.0) - CENTRE_SLACK).ceil() as i64).max(x_lo),
        ((a.1.min(b.1).min(c.1) - CENTRE_SLACK).ceil() as i64).max(y_lo),
        ((a.0.max(b.0).max(c.0) - 1.0 + CENTRE_SLACK).floor() as i64).min(x_hi),
        ((a.1.max(b.1).max(c.1) - 1.0 + CENTRE_SLACK).floor() as i64).min(y_hi),
    ]
}

/// Projects `vertices` into `frame`'s image scaled by `scale` (a raster's pixels per
/// image pixel): `projected` gets `(u, v, z)` per vertex (`(inf, 0, 0)` behind the
/// camera) and `spans` its [`CentreSpan`]; both are cleared first.
pub(crate) fn project_corners(
    frame: &Frame,
    scale: (f64, f64),
    vertices: &[[f32; 3]],
    projected: &mut Vec<(f64, f64, f64)>,
    spans: &mut Vec<CentreSpan>,
) {
    projected.clear();
    spans.clear();
    #[cfg(target_arch = "x86_64")]
    if std::is_x86_feature_detected!("avx") {
        // SAFETY: the CPU has AVX (checked above).
        unsafe { project_avx(frame, scale, vertices, projected) };
    }
    let done = projected.len();
    projected.extend(
        vertices[done..]
            .iter()
            .map(|v| project_one(frame, scale, *v)),
    );
    spans.extend(projected.iter().map(|&(u, v, _)| CentreSpan::of(u, v)));
}

/// One vertex, as [`project_corners`] has it.
#[inline]
fn project_one(frame: &Frame, (sx, sy): (f64, f64), v: [f32; 3]) -> (f64, f64, f64) {
    frame
        .project(DVec3::new(v[0] as f64, v[1] as f64, v[2] as f64))
        .map_or((f64::INFINITY, 0.0, 0.0), |(u, w, z)| (u * sx, w * sy, z))
}

/// [`project_one`] for the first multiple of four of `vertices`, four at a time,
/// appended to `projected`.
///
/// # Safety
/// The CPU must have AVX.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx")]
unsafe fn project_avx(
    frame: &Frame,
    (sx, sy): (f64, f64),
    vertices: &[[f32; 3]],
    projected: &mut Vec<(f64, f64, f64)>,
) {
    use std::arch::x86_64::*;
    let s = _mm256_set1_pd;
    let m = &frame.world_to_cam;
    let k = &frame.intrinsics;
    use crate::avx::lanes;
    for group in vertices.chunks_exact(4) {
        let axis = |a: usize| {
            let c = |i: usize| group[i][a] as f64;
            _mm256_set_pd(c(3), c(2), c(1), c(0))
        };
        let p = [axis(0), axis(1), axis(2)];
        let [cam_x, cam_y, cam_z] = crate::avx::transform_point3(m, p);
        // Frame::project: z = -cam.z, behind when z <= 1e-9 (so a NaN z is in front);
        // u = fx * x / z + cx, v = cy - fy * y / z; then the raster's scale.
        // (-cam.z flips the sign bit, as a NaN's too: xor, not 0 - cam.z.)
        let z = _mm256_xor_pd(cam_z, s(-0.0));
        let ahead = _mm256_movemask_pd(_mm256_cmp_pd::<_CMP_NLE_UQ>(z, s(1e-9)));
        let u = _mm256_add_pd(_mm256_div_pd(_mm256_mul_pd(s(k.fx), cam_x), z), s(k.cx));
        let v = _mm256_sub_pd(s(k.cy), _mm256_div_pd(_mm256_mul_pd(s(k.fy), cam_y), z));
        let (u, v, z) = (
            lanes(_mm256_mul_pd(u, s(sx))),
            lanes(_mm256_mul_pd(v, s(sy))),
            lanes(z),
        );
        for i in 0..4 {
            projected.push(if ahead & (1 << i) != 0 {
                (u[i], v[i], z[i])
            } else {
                (f64::INFINITY, 0.0, 0.0)
            });
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DQuat;

    /// A triangle's pixel bounds from its corners' spans are those its coordinates give,
    /// for corners on and beside pixel centres, far outside the window, and beyond
    /// `i32`; a corner without a column (behind the camera) never widens them.
    #[test]
    fn corner_spans_give_a_triangles_bounds_exactly() {
        let (wx0, wy0, wx1, wy1) = (3i64, 2i64, 40i64, 30i64);
        let window = [wx0 as i32, wy0 as i32, -(wx1 as i32), -(wy1 as i32)];
        let bounds = |p: [(f64, f64); 3]| bounds_of_coordinates(p, (wx0, wy0), (wx1, wy1));
        let empty = |b: [i64; 4]| b[0] > b[2] || b[1] > b[3];
        // Coordinates near centres (k + 0.5, within the slack and just past it), near
        // pixel edges, and extreme.
        let mut values = vec![-1e300, -5e9, -3e9, 1e10, 4e9, 1e300, -0.7, 0.2];
        for k in [-2.0, 0.0, 1.0, 7.0, 29.0, 30.0, 40.0, 41.0] {
            for d in [0.0, 1e-7, -1e-7, 2e-7, -2e-7, 0.3, -0.3, 0.5, 0.499_999_9] {
                values.push(k + 0.5 + d);
            }
        }
        let mut state = 7u64;
        let mut pick = || {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            values[(state >> 33) as usize % values.len()]
        };
        let (mut kept, mut dropped) = (0, 0);
        for _ in 0..200_000 {
            let p = [(pick(), pick()), (pick(), pick()), (pick(), pick())];
            let spans = p.map(|(u, v)| CentreSpan::of(u, v));
            let [x0, y0, x1, y1] = CentreSpan::of_triangle(spans, window).map(|v| v as i64);
            let want = bounds(p);
            if empty(want) {
                assert!(x0 > x1 || y0 > y1, "{p:?}: {want:?}");
                dropped += 1;
            } else {
                assert_eq!([x0, y0, x1, y1], want, "{p:?}");
                kept += 1;
            }
            // A corner behind the camera: never widens, so never keeps what the other
            // two drop.
            let behind = CentreSpan::of(f64::INFINITY, 0.0);
            let [x0, y0, x1, y1] = CentreSpan::of_triangle([spans[0], spans[1], behind], window);
            if empty(bounds([p[0], p[1], p[1]])) {
                assert!(x0 > x1 || y0 > y1, "{p:?}");
            }
        }
        assert!(kept > 10_000 && dropped > 10_000, "{kept} {dropped}");
        // A corner with a column but no row spans the whole window.
        let no_row = CentreSpan::of(5.5, f64::NAN);
        assert_eq!(
            CentreSpan::of_triangle([no_row, no_row, no_row], window),
            [3, 2, 40, 30]
        );
    }

    /// Four corners at a time give the bits one at a time does, for corners in front
    /// of the camera, behind it and on its plane.
    #[test]
    fn four_corners_at_a_time_project_as_one_by_one() {
        let frame = crate::test_util::frame(
            DQuat::from_euler(glam::EulerRot::XYZ, 0.4, -1.1, 0.2),
            DVec3::new(-0.7, 0.9, 0.4),
        );
        let mut vertices: Vec<[f32; 3]> = crate::test_util::random_lattice(4099, 99, 400, -200)
            .into_iter()
            .map(|c| c.map(|v| v as f32 * 0.0131))
            .collect();
        // A vertex on the camera itself (z = 0) and a NaN one.
        vertices[5] = [-0.7, 0.9, 0.4];
        vertices[6] = [f32::NAN, 0.0, 1.0];
        let (mut projected, mut spans) = (Vec::new(), Vec::new());
        project_corners(&frame, (0.5, 0.25), &vertices, &mut projected, &mut spans);
        let behind = projected.iter().filter(|p| p.0 == f64::INFINITY).count();
        assert!(behind > 100 && behind < vertices.len() - 100, "{behind}");
        for (i, v) in vertices.iter().enumerate() {
            let want = project_one(&frame, (0.5, 0.25), *v);
            let got = projected[i];
            assert_eq!(
                [got.0, got.1, got.2].map(f64::to_bits),
                [want.0, want.1, want.2].map(f64::to_bits),
                "vertex {i}: {v:?}"
            );
            assert_eq!(spans[i].0, CentreSpan::of(want.0, want.1).0);
        }
    }
}
