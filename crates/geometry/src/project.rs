//! Lattice points projected into a frame's depth raster, four at a time.
//!
//! TSDF integration projects every corner of a tile into every view that may see it:
//! hundreds of millions of projections on a 200-view scene, each with four divisions.
//! [`RasterProjector::for_each_hit`] does exactly what [`Frame::project`] followed by
//! [`lesv_scene::raster_index`] does per point — the same IEEE operations in the same
//! order, so the same bits — on eight points per instruction with AVX-512, or four with
//! AVX, where the CPU has them (the build's x86-64-v2 baseline has only two f64 lanes).
//! Hand-written: no maintained crate vectorises glam's `DMat4` transforms this way.

use glam::DVec3;
use lesv_scene::{Frame, raster_index};

use crate::tsdf::Corner;

/// Where a point fell: the depth pixel's index and the point's camera depth.
pub type RasterHit = Option<(usize, f64)>;

/// One frame's camera and a depth raster's size.
pub struct RasterProjector<'a> {
    frame: &'a Frame,
    raster: (u32, u32),
    /// Whether the raster's columns (rows) are the image's, scaled by exactly 1 (see
    /// [`scale_keeps_floor`]): the AVX path then skips that axis's multiply and divide.
    same_columns: bool,
    same_rows: bool,
}

impl<'a> RasterProjector<'a> {
    /// Projects into `frame`'s image and on into a `width x height` raster covering it.
    pub fn new(frame: &'a Frame, width: u32, height: u32) -> Self {
        let k = &frame.intrinsics;
        RasterProjector {
            frame,
            raster: (width, height),
            same_columns: width == k.width && scale_keeps_floor(width),
            same_rows: height == k.height && scale_keeps_floor(height),
        }
    }

    /// One world point: `frame.project` inside the image, then `raster_index`.
    #[inline]
    pub fn project(&self, p: DVec3) -> RasterHit {
        let (w, h) = (self.frame.intrinsics.width, self.frame.intrinsics.height);
        let (u, v, z) = self.frame.project(p)?;
        if !(u >= 0.0 && v >= 0.0 && u < w as f64 && v < h as f64) {
            return None;
        }
        raster_index(u, v, w, h, self.raster.0, self.raster.1).map(|i| (i, z))
    }

    /// Calls `hit(i, pixel, z)` for each corner `i` whose point `origin + corners[i] *
    /// size` [`project`](Self::project)s to `Some((pixel, z))`, in order. The caller
    /// updates its sums right there: no list of every corner's outcome is written and
    /// read back (24 bytes a corner, most of them misses).
    #[inline]
    pub fn for_each_hit(
        &self,
        origin: DVec3,
        size: f64,
        corners: &[Corner],
        mut hit: impl FnMut(usize, usize, f64),
    ) {
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F (checked above).
                done = unsafe { self.hits_avx512(origin, size, corners, &mut hit) };
            }
            if std::is_x86_feature_detected!("avx") {
                let mut rest = |i: usize, pixel: usize, z: f64| hit(done + i, pixel, z);
                // SAFETY: the CPU has AVX (checked above).
                done += unsafe { self.hits_avx(origin, size, &corners[done..], &mut rest) };
            }
        }
        for (i, c) in corners.iter().enumerate().skip(done) {
            if let Some((pixel, z)) = self.project(corner_point(origin, size, c)) {
                hit(i, pixel, z);
            }
        }
    }

    /// Whole groups of four corners; returns how many corners it did.
    ///
    /// # Safety
    /// The CPU must have AVX.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn hits_avx(
        &self,
        origin: DVec3,
        size: f64,
        corners: &[Corner],
        hit: &mut impl FnMut(usize, usize, f64),
    ) -> usize {
        use std::arch::x86_64::*;
        let m = &self.frame.world_to_cam;
        let k = &self.frame.intrinsics;
        let (image_w, image_h) = (k.width as f64, k.height as f64);
        let (raster_w, raster_h) = (self.raster.0 as f64, self.raster.1 as f64);
        let s = _mm256_set1_pd;
        let zero = s(0.0);
        use crate::avx::lanes;
        let groups = corners.chunks_exact(4);
        let done = corners.len() - groups.remainder().len();
        for (g, group) in groups.enumerate() {
            let axis = |a: usize| {
                let c = |i: usize| group[i][a] as f64;
                _mm256_set_pd(c(3), c(2), c(1), c(0))
            };
            // origin + corner * size, per axis (DVec3 arithmetic: multiply, then add).
            let p = [
                _mm256_add_pd(s(origin.x), _mm256_mul_pd(axis(0), s(size))),
                _mm256_add_pd(s(origin.y), _mm256_mul_pd(axis(1), s(size))),
                _mm256_add_pd(s(origin.z), _mm256_mul_pd(axis(2), s(size))),
            ];
            let [cam_x, cam_y, cam_z] = crate::avx::transform_point3(m, p);
            // Frame::project: z = -cam.z; u = fx * x / z + cx; v = cy - fy * y / z.
            let z = _mm256_sub_pd(zero, cam_z);
            let u = _mm256_add_pd(_mm256_div_pd(_mm256_mul_pd(s(k.fx), cam_x), z), s(k.cx));
            let v = _mm256_sub_pd(s(k.cy), _mm256_div_pd(_mm256_mul_pd(s(k.fy), cam_y), z));
            // raster_index: floor(u * width / image_w), floor(v * height / image_h);
            // floor(u), floor(v) where that is the same (two of the four divisions).
            let x = _mm256_floor_pd(if self.same_columns {
                u
            } else {
                _mm256_div_pd(_mm256_mul_pd(u, s(raster_w)), s(image_w))
            });
            let y = _mm256_floor_pd(if self.same_rows {
                v
            } else {
                _mm256_div_pd(_mm256_mul_pd(v, s(raster_h)), s(image_h))
            });
            // The same tests as `project` and `raster_index` (ordered compares: false
            // on NaN, as there), all lanes at once.
            let (ge, lt) = (
                |a, b| _mm256_cmp_pd::<_CMP_GE_OQ>(a, b),
                |a, b| _mm256_cmp_pd::<_CMP_LT_OQ>(a, b),
            );
            let mut inside = _mm256_cmp_pd::<_CMP_GT_OQ>(z, s(1e-9));
            for test in [
                ge(u, zero),
                ge(v, zero),
                lt(u, s(image_w)),
                lt(v, s(image_h)),
                ge(x, zero),
                ge(y, zero),
                lt(x, s(raster_w)),
                lt(y, s(raster_h)),
            ] {
                inside = _mm256_and_pd(inside, test);
            }
            let mask = _mm256_movemask_pd(inside);
            if mask == 0 {
                continue;
            }
            self.emit(4 * g, mask as u32, &lanes(z), &lanes(x), &lanes(y), hit);
        }
        done
    }

    /// `hit` for each lane set in `mask`, lowest first: corner `first + lane`, at the
    /// raster pixel of its floored `x`, `y`, with its depth `z`.
    #[inline]
    fn emit(
        &self,
        first: usize,
        mut mask: u32,
        z: &[f64],
        x: &[f64],
        y: &[f64],
        hit: &mut impl FnMut(usize, usize, f64),
    ) {
        while mask != 0 {
            let i = mask.trailing_zeros() as usize;
            mask &= mask - 1;
            hit(
                first + i,
                y[i] as usize * self.raster.0 as usize + x[i] as usize,
                z[i],
            );
        }
    }

    /// [`hits_avx`](Self::hits_avx) eight corners at a time: on a core with whole 512-bit
    /// units (AMD Zen 5, Intel since Skylake-SP) the divisions, a projection's main cost,
    /// take half the instructions. Returns how many corners it did (whole groups of
    /// eight).
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn hits_avx512(
        &self,
        origin: DVec3,
        size: f64,
        corners: &[Corner],
        hit: &mut impl FnMut(usize, usize, f64),
    ) -> usize {
        use std::arch::x86_64::*;
        let m = &self.frame.world_to_cam;
        let k = &self.frame.intrinsics;
        let (image_w, image_h) = (k.width as f64, k.height as f64);
        let (raster_w, raster_h) = (self.raster.0 as f64, self.raster.1 as f64);
        let s = _mm512_set1_pd;
        let zero = s(0.0);
        use crate::avx::lanes_x8;
        // A group's 24 coordinates, x y z x y z ..., picked apart into one axis each.
        let axes = [0, 1, 2].map(|a| {
            let index: [i32; 16] =
                std::array::from_fn(|i| if i < 8 { a + 3 * i as i32 } else { 0 });
            // SAFETY: `index` holds sixteen i32.
            unsafe { _mm512_loadu_si512(index.as_ptr().cast()) }
        });
        let groups = corners.chunks_exact(8);
        let done = corners.len() - groups.remainder().len();
        for (g, group) in groups.enumerate() {
            let at = group.as_ptr() as *const i32;
            // SAFETY: a group is 24 i32: 16 loaded whole, then 8 under a mask (the masked
            // lanes are not read).
            let (head, tail) = unsafe {
                (
                    _mm512_loadu_si512(at as *const __m512i),
                    _mm512_maskz_loadu_epi32(0x00ff, at.add(16)),
                )
            };
            let axis = |a: usize| {
                let coords = _mm512_permutex2var_epi32(head, axes[a], tail);
                _mm512_cvtepi32_pd(_mm512_castsi512_si256(coords))
            };
            // origin + corner * size, per axis (DVec3 arithmetic: multiply, then add).
            let p = [
                _mm512_add_pd(s(origin.x), _mm512_mul_pd(axis(0), s(size))),
                _mm512_add_pd(s(origin.y), _mm512_mul_pd(axis(1), s(size))),
                _mm512_add_pd(s(origin.z), _mm512_mul_pd(axis(2), s(size))),
            ];
            let [cam_x, cam_y, cam_z] = crate::avx::transform_point3_x8(m, p);
            let z = _mm512_sub_pd(zero, cam_z);
            let u = _mm512_add_pd(_mm512_div_pd(_mm512_mul_pd(s(k.fx), cam_x), z), s(k.cx));
            let v = _mm512_sub_pd(s(k.cy), _mm512_div_pd(_mm512_mul_pd(s(k.fy), cam_y), z));
            const FLOOR: i32 = _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC;
            let x = _mm512_roundscale_pd::<FLOOR>(if self.same_columns {
                u
            } else {
                _mm512_div_pd(_mm512_mul_pd(u, s(raster_w)), s(image_w))
            });
            let y = _mm512_roundscale_pd::<FLOOR>(if self.same_rows {
                v
            } else {
                _mm512_div_pd(_mm512_mul_pd(v, s(raster_h)), s(image_h))
            });
            // The same ordered compares as `hits_avx`'s, into one mask.
            let ge = |a, b| _mm512_cmp_pd_mask::<_CMP_GE_OQ>(a, b);
            let lt = |a, b| _mm512_cmp_pd_mask::<_CMP_LT_OQ>(a, b);
            let mask = _mm512_cmp_pd_mask::<_CMP_GT_OQ>(z, s(1e-9))
                & ge(u, zero)
                & ge(v, zero)
                & lt(u, s(image_w))
                & lt(v, s(image_h))
                & ge(x, zero)
                & ge(y, zero)
                & lt(x, s(raster_w))
                & lt(y, s(raster_h));
            if mask == 0 {
                continue;
            }
            self.emit(
                8 * g,
                mask as u32,
                &lanes_x8(z),
                &lanes_x8(x),
                &lanes_x8(y),
                hit,
            );
        }
        done
    }
}

/// Whether `floor(u * n / n)`, each operation rounded as [`raster_index`] does it, is
/// `floor(u)` for every `u` in `[0, n)`, checked for this `n`. Rounding keeps order, so
/// `u * n / n` is at least `k` for `u >= k` (`k * n` and its quotient are exact for
/// whole `k`), and below `k` for every `u < k` when it is for the largest one, `k`'s
/// predecessor: `n` tests in all.
fn scale_keeps_floor(n: u32) -> bool {
    let w = n as f64;
    (1..=n).all(|k| ((k as f64).next_down() * w / w).floor() < k as f64)
}

/// The world point of a lattice corner (`origin + c * size`): the one formula, which
/// the AVX path mirrors operation for operation.
#[inline]
pub fn corner_point(origin: DVec3, size: f64, c: &Corner) -> DVec3 {
    origin + DVec3::new(c[0] as f64, c[1] as f64, c[2] as f64) * size
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::frame;
    use glam::DQuat;

    #[test]
    fn four_at_a_time_gives_the_same_bits_as_one_by_one() {
        let frames = [
            frame(DQuat::IDENTITY, DVec3::new(0.3, -0.2, 2.5)),
            frame(
                DQuat::from_euler(glam::EulerRot::XYZ, 0.4, -1.1, 0.2),
                DVec3::new(-1.7, 0.9, 0.4),
            ),
        ];
        let origin = DVec3::new(-2.013, -1.507, -1.999);
        let size = 0.0151;
        // A lattice block around the cameras, with points behind them, off the image
        // edges and on them; an odd count leaves a remainder for the scalar tail.
        let corners = crate::test_util::random_lattice(20_003, 12345, 300, -20);
        for f in &frames {
            for (dw, dh) in [(320, 240), (160, 120), (97, 61)] {
                let projector = RasterProjector::new(f, dw, dh);
                // The image's own size takes the path without the raster's scaling.
                assert_eq!(
                    (projector.same_columns, projector.same_rows),
                    (dw == 320, dh == 240)
                );
                let mut out = vec![None; corners.len()];
                let mut last = None;
                projector.for_each_hit(origin, size, &corners, |i, pixel, z| {
                    assert!(last < Some(i), "hits in order, each once");
                    last = Some(i);
                    out[i] = Some((pixel, z));
                });
                let mut hits = 0;
                for (c, got) in corners.iter().zip(&out) {
                    let want = projector.project(corner_point(origin, size, c));
                    assert_eq!(
                        got.map(|(i, z)| (i, z.to_bits())),
                        want.map(|(i, z)| (i, z.to_bits())),
                        "corner {c:?} into {dw}x{dh}"
                    );
                    hits += usize::from(want.is_some());
                }
                // The block straddles the view: some corners land, some do not.
                assert!(hits > 100 && hits < corners.len() - 100, "{hits} hits");
                // Each vector path alone, over its whole groups, gives those same bits
                // (`for_each_hit` above took the widest this CPU has, then the others
                // for the rest).
                #[cfg(target_arch = "x86_64")]
                {
                    let check = |done: usize, path: &[Option<(usize, u64)>], width: usize| {
                        assert_eq!(done, corners.len() / width * width, "{width} at a time");
                        for (i, got) in path.iter().enumerate().take(done) {
                            assert_eq!(
                                *got,
                                out[i].map(|(p, z)| (p, z.to_bits())),
                                "{width} at a time, {i}"
                            );
                        }
                    };
                    for width in crate::avx::widths_run_here() {
                        let mut path = vec![None; corners.len()];
                        let mut record =
                            |i: usize, pixel: usize, z: f64| path[i] = Some((pixel, z.to_bits()));
                        // SAFETY: the CPU has what the path needs (`widths_run_here`).
                        let done = unsafe {
                            match width {
                                4 => projector.hits_avx(origin, size, &corners, &mut record),
                                _ => projector.hits_avx512(origin, size, &corners, &mut record),
                            }
                        };
                        check(done, &path, width);
                    }
                }
            }
        }
    }

    /// What skipping the scale relies on, checked the long way: around every whole
    /// number below `n` (its neighbours and itself) and between them.
    #[test]
    fn a_raster_the_images_size_keeps_each_pixels_floor() {
        for n in [1u32, 61, 97, 120, 160, 240, 320, 480, 640, 968, 1296] {
            assert!(scale_keeps_floor(n), "{n}");
            let w = n as f64;
            for k in 0..n {
                let k = k as f64;
                let near = [
                    k.next_down(),
                    k,
                    k.next_up(),
                    k + 0.5,
                    (k + 1.0).next_down(),
                ];
                for u in near.into_iter().filter(|u| (0.0..w).contains(u)) {
                    assert_eq!((u * w / w).floor(), u.floor(), "{u} in {n}");
                }
            }
        }
    }
}
