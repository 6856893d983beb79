//! A view's rays walked through the band of one TSDF level's cells around their surface
//! points (`TsdfGrid::allocate_with_median`): every cell a ray steps through, within
//! the level's region, is handed on to be marked.
//!
//! Eight pixels at a time with AVX-512, or four with AVX, where the CPU has them, each
//! one's rays otherwise. All do the same f64 operations in the same order (glam's,
//! written out), so they hand on the same cells; the marks are a set, so the order they
//! come in does not matter.

use glam::DVec3;
use lesv_scene::Frame;

use crate::{CellBox, Corner};

/// One view's walk at one level: what every ray of the view shares.
pub(crate) struct RayWalk<'a> {
    pub frame: &'a Frame,
    /// The camera's position.
    pub eye: DVec3,
    /// The level's lattice: its origin and 1 / its cell size.
    pub origin: DVec3,
    pub inv_size: f64,
    /// How far before and beyond the surface a ray is walked (metres), and in how many
    /// steps: `steps + 1` points, `2 reach / steps` apart.
    pub reach: f64,
    pub steps: i32,
    /// The cells that may be marked.
    pub region: CellBox,
    /// Surface points outside this box (metres) mark nothing in the region: their
    /// rays are not walked.
    pub near_lo: DVec3,
    pub near_hi: DVec3,
}

impl RayWalk<'_> {
    /// Walks the rays of the pixels `cols` of one row: `ray_x` holds each column's
    /// [`Frame::ray_x`], `ray_y` is the row's [`Frame::ray_y`], `depth` the row's
    /// depths. Calls `mark` with each cell a ray steps into within the region (a cell
    /// more than once where rays share it, never twice in a row for one ray).
    pub fn row(
        &self,
        cols: &[u32],
        ray_x: &[f64],
        ray_y: f64,
        depth: &[f32],
        mark: &mut impl FnMut(Corner),
    ) {
        let mut done = 0;
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx512f") {
                // SAFETY: the CPU has AVX-512F (checked above).
                done = unsafe { self.row_avx512(cols, ray_x, ray_y, depth, mark) };
            }
            if std::is_x86_feature_detected!("avx") {
                // SAFETY: the CPU has AVX (checked above).
                done += unsafe { self.row_avx(&cols[done..], ray_x, ray_y, depth, mark) };
            }
        }
        for &col in &cols[done..] {
            let col = col as usize;
            self.pixel(ray_x[col], ray_y, depth[col], mark);
        }
    }

    /// One pixel's ray.
    fn pixel(&self, ray_x: f64, ray_y: f64, z: f32, mark: &mut impl FnMut(Corner)) {
        if !z.is_finite() {
            return;
        }
        let surface = self.frame.unproject_ray(ray_x, ray_y, z as f64);
        if surface.cmplt(self.near_lo).any() || surface.cmpgt(self.near_hi).any() {
            return;
        }
        let direction = (surface - self.eye).normalize_or_zero();
        // The walk in cell units, from `reach` before the surface to `reach` beyond
        // it: one multiply-add a step instead of three divisions by the cell size.
        let start = (surface - direction * self.reach - self.origin) * self.inv_size;
        let delta = direction * (2.0 * self.reach / self.steps as f64) * self.inv_size;
        // Steps are shorter than a cell: skip those that stay in the last.
        let mut last = [i32::MIN; 3];
        for s in 0..=self.steps {
            let q = (start + delta * s as f64).floor();
            let cell = [q.x as i32, q.y as i32, q.z as i32];
            if cell == last || !self.region.contains(cell) {
                continue;
            }
            last = cell;
            mark(cell);
        }
    }

    /// [`row`](Self::row) for the first multiple of four of `cols`, four pixels at a
    /// time; returns how many it walked.
    ///
    /// # Safety
    /// The CPU must have AVX.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn row_avx(
        &self,
        cols: &[u32],
        ray_x: &[f64],
        ray_y: f64,
        depth: &[f32],
        mark: &mut impl FnMut(Corner),
    ) -> usize {
        use std::arch::x86_64::*;
        let s = _mm256_set1_pd;
        let m = &self.frame.cam_to_world;
        let (lt, gt) = (
            |a, b| _mm256_cmp_pd::<_CMP_LT_OQ>(a, b),
            |a, b| _mm256_cmp_pd::<_CMP_GT_OQ>(a, b),
        );
        let step = 2.0 * self.reach / self.steps as f64;
        let region_lo = self.region.lo.map(|v| _mm_set1_epi32(v));
        let region_hi = self.region.hi.map(|v| _mm_set1_epi32(v));
        let groups = cols.chunks_exact(4);
        let done = cols.len() - groups.remainder().len();
        for group in groups {
            let lane = |f: &dyn Fn(usize) -> f64| _mm256_set_pd(f(3), f(2), f(1), f(0));
            let col = |i: usize| group[i] as usize;
            let z = lane(&|i| depth[col(i)] as f64);
            let rx = lane(&|i| ray_x[col(i)]);
            let ry = s(ray_y);
            // Frame::unproject_ray: cam_to_world.transform_point3((x z, y z, -z)), i.e.
            // x_axis * p.x, then + y_axis * p.y, + z_axis * p.z, + w_axis.
            let p = [
                _mm256_mul_pd(rx, z),
                _mm256_mul_pd(ry, z),
                _mm256_xor_pd(z, s(-0.0)), // -z: the sign bit flipped, as a zero's too
            ];
            let surface = crate::avx::transform_point3(m, p);
            // A finite depth (|z| < inf is false on NaN), its surface point inside the
            // near box (ordered compares, false on NaN, as `cmplt` / `cmpgt` are).
            let abs_z = _mm256_andnot_pd(s(-0.0), z);
            let mut walked = lt(abs_z, s(f64::INFINITY));
            let (lo, hi) = (self.near_lo.to_array(), self.near_hi.to_array());
            for a in 0..3 {
                let out = _mm256_or_pd(lt(surface[a], s(lo[a])), gt(surface[a], s(hi[a])));
                walked = _mm256_andnot_pd(out, walked);
            }
            let walked = _mm256_movemask_pd(walked);
            if walked == 0 {
                continue;
            }
            // (surface - eye).normalize_or_zero(): v * (1 / |v|) when that reciprocal
            // is finite and positive, zero otherwise; |v|^2 = (x x + y y) + z z.
            let eye = self.eye.to_array();
            let v = [0, 1, 2].map(|a| _mm256_sub_pd(surface[a], s(eye[a])));
            let dot = _mm256_add_pd(
                _mm256_add_pd(_mm256_mul_pd(v[0], v[0]), _mm256_mul_pd(v[1], v[1])),
                _mm256_mul_pd(v[2], v[2]),
            );
            let rcp = _mm256_div_pd(s(1.0), _mm256_sqrt_pd(dot));
            let usable = _mm256_and_pd(lt(rcp, s(f64::INFINITY)), gt(rcp, s(0.0)));
            let direction = v.map(|c| _mm256_and_pd(_mm256_mul_pd(c, rcp), usable));
            // start = (surface - direction * reach - origin) / size, delta = direction
            // * step / size, each as the scalar walk has them.
            let origin = self.origin.to_array();
            let inv = s(self.inv_size);
            let start = [0, 1, 2].map(|a| {
                let back = _mm256_sub_pd(surface[a], _mm256_mul_pd(direction[a], s(self.reach)));
                _mm256_mul_pd(_mm256_sub_pd(back, s(origin[a])), inv)
            });
            let delta = direction.map(|d| _mm256_mul_pd(_mm256_mul_pd(d, s(step)), inv));
            let mut last = [_mm_set1_epi32(i32::MIN); 3];
            for step_index in 0..=self.steps {
                let t = s(step_index as f64);
                // floor(start + delta t), then `as i32`: NaN to 0, clamped to i32.
                let cell = [0, 1, 2].map(|a| {
                    let q = _mm256_floor_pd(_mm256_add_pd(start[a], _mm256_mul_pd(delta[a], t)));
                    let q = _mm256_and_pd(q, _mm256_cmp_pd::<_CMP_ORD_Q>(q, q));
                    let q = _mm256_min_pd(_mm256_max_pd(q, s(i32::MIN as f64)), s(i32::MAX as f64));
                    _mm256_cvttpd_epi32(q)
                });
                let mut fresh = _mm_set1_epi32(-1);
                let mut same = _mm_set1_epi32(-1);
                for a in 0..3 {
                    // region.lo <= c < region.hi
                    let inside = _mm_andnot_si128(
                        _mm_cmpgt_epi32(region_lo[a], cell[a]),
                        _mm_cmpgt_epi32(region_hi[a], cell[a]),
                    );
                    fresh = _mm_and_si128(fresh, inside);
                    same = _mm_and_si128(same, _mm_cmpeq_epi32(cell[a], last[a]));
                }
                // The last cell of each ray is the last one in the region it stepped
                // into (the scalar walk's `last`).
                for a in 0..3 {
                    last[a] = _mm_blendv_epi8(last[a], cell[a], fresh);
                }
                let fresh = _mm_andnot_si128(same, fresh);
                let mut lanes = _mm_movemask_ps(_mm_castsi128_ps(fresh)) & walked;
                if lanes == 0 {
                    continue;
                }
                let mut out = [[0i32; 4]; 3];
                for a in 0..3 {
                    // SAFETY: `out[a]` holds four i32.
                    unsafe { _mm_storeu_si128(out[a].as_mut_ptr().cast(), cell[a]) };
                }
                while lanes != 0 {
                    let l = lanes.trailing_zeros() as usize;
                    lanes &= lanes - 1;
                    mark([out[0][l], out[1][l], out[2][l]]);
                }
            }
        }
        done
    }

    /// [`row_avx`](Self::row_avx) eight pixels at a time, for the first multiple of
    /// eight of `cols`; returns how many it walked. The cells stay whole f64 numbers
    /// until they are handed on: inside the i32 range, comparing them is comparing the
    /// i32 cells the scalar walk compares.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx512f")]
    unsafe fn row_avx512(
        &self,
        cols: &[u32],
        ray_x: &[f64],
        ray_y: f64,
        depth: &[f32],
        mark: &mut impl FnMut(Corner),
    ) -> usize {
        use std::arch::x86_64::*;
        let s = _mm512_set1_pd;
        let m = &self.frame.cam_to_world;
        let lt = |a, b| _mm512_cmp_pd_mask::<_CMP_LT_OQ>(a, b);
        let gt = |a, b| _mm512_cmp_pd_mask::<_CMP_GT_OQ>(a, b);
        let step = 2.0 * self.reach / self.steps as f64;
        let region_lo = self.region.lo.map(|v| s(v as f64));
        let region_hi = self.region.hi.map(|v| s(v as f64));
        let (near_lo, near_hi) = (self.near_lo.to_array(), self.near_hi.to_array());
        let (eye, origin) = (self.eye.to_array(), self.origin.to_array());
        let sign = _mm512_set1_epi64(i64::MIN);
        const FLOOR: i32 = _MM_FROUND_TO_NEG_INF | _MM_FROUND_NO_EXC;
        let groups = cols.chunks_exact(8);
        let done = cols.len() - groups.remainder().len();
        for group in groups {
            let zs: [f64; 8] = std::array::from_fn(|i| depth[group[i] as usize] as f64);
            let rxs: [f64; 8] = std::array::from_fn(|i| ray_x[group[i] as usize]);
            // SAFETY: each array holds eight f64.
            let (z, rx) = unsafe { (_mm512_loadu_pd(zs.as_ptr()), _mm512_loadu_pd(rxs.as_ptr())) };
            // Frame::unproject_ray, as in `row_avx`; -z flips the sign bit.
            let p = [
                _mm512_mul_pd(rx, z),
                _mm512_mul_pd(s(ray_y), z),
                _mm512_castsi512_pd(_mm512_xor_si512(_mm512_castpd_si512(z), sign)),
            ];
            let surface = crate::avx::transform_point3_x8(m, p);
            let mut walked = lt(_mm512_abs_pd(z), s(f64::INFINITY));
            for a in 0..3 {
                walked &= !(lt(surface[a], s(near_lo[a])) | gt(surface[a], s(near_hi[a])));
            }
            if walked == 0 {
                continue;
            }
            let v = [0, 1, 2].map(|a| _mm512_sub_pd(surface[a], s(eye[a])));
            let dot = _mm512_add_pd(
                _mm512_add_pd(_mm512_mul_pd(v[0], v[0]), _mm512_mul_pd(v[1], v[1])),
                _mm512_mul_pd(v[2], v[2]),
            );
            let rcp = _mm512_div_pd(s(1.0), _mm512_sqrt_pd(dot));
            let usable = lt(rcp, s(f64::INFINITY)) & gt(rcp, s(0.0));
            let direction = v.map(|c| _mm512_maskz_mul_pd(usable, c, rcp));
            let inv = s(self.inv_size);
            let start = [0, 1, 2].map(|a| {
                let back = _mm512_sub_pd(surface[a], _mm512_mul_pd(direction[a], s(self.reach)));
                _mm512_mul_pd(_mm512_sub_pd(back, s(origin[a])), inv)
            });
            let delta = direction.map(|d| _mm512_mul_pd(_mm512_mul_pd(d, s(step)), inv));
            let mut last = [s(i32::MIN as f64); 3];
            for step_index in 0..=self.steps {
                let t = s(step_index as f64);
                // floor(start + delta t), NaN to 0, clamped to the i32 range: `as i32`.
                let cell = [0, 1, 2].map(|a| {
                    let q = _mm512_roundscale_pd::<FLOOR>(_mm512_add_pd(
                        start[a],
                        _mm512_mul_pd(delta[a], t),
                    ));
                    let q = _mm512_maskz_mov_pd(_mm512_cmp_pd_mask::<_CMP_ORD_Q>(q, q), q);
                    _mm512_min_pd(_mm512_max_pd(q, s(i32::MIN as f64)), s(i32::MAX as f64))
                });
                let (mut inside, mut same) = (walked, u8::MAX);
                for a in 0..3 {
                    inside &= _mm512_cmp_pd_mask::<_CMP_GE_OQ>(cell[a], region_lo[a])
                        & lt(cell[a], region_hi[a]);
                    same &= _mm512_cmp_pd_mask::<_CMP_EQ_OQ>(cell[a], last[a]);
                }
                for a in 0..3 {
                    last[a] = _mm512_mask_mov_pd(last[a], inside, cell[a]);
                }
                let mut lanes = inside & !same;
                if lanes == 0 {
                    continue;
                }
                let mut out = [[0i32; 8]; 3];
                for a in 0..3 {
                    // SAFETY: `out[a]` holds eight i32.
                    unsafe {
                        _mm256_storeu_si256(
                            out[a].as_mut_ptr().cast(),
                            _mm512_cvttpd_epi32(cell[a]),
                        )
                    };
                }
                while lanes != 0 {
                    let l = lanes.trailing_zeros() as usize;
                    lanes &= lanes - 1;
                    mark([out[0][l], out[1][l], out[2][l]]);
                }
            }
        }
        done
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use glam::DMat4;
    use lesv_scene::Intrinsics;

    /// Every cell each pixel's ray hands on, walked one pixel at a time.
    fn cells_one_by_one(
        walk: &RayWalk,
        cols: &[u32],
        ray_x: &[f64],
        ray_y: f64,
        depth: &[f32],
    ) -> Vec<Vec<Corner>> {
        cols.iter()
            .map(|&c| {
                let mut cells = Vec::new();
                walk.pixel(ray_x[c as usize], ray_y, depth[c as usize], &mut |cell| {
                    cells.push(cell)
                });
                cells
            })
            .collect()
    }

    #[test]
    fn four_pixels_at_a_time_hand_on_what_one_at_a_time_does() {
        let intrinsics = Intrinsics {
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 32.0,
            cy: 24.0,
        };
        // A camera looking down and across, so no axis of a ray is trivial.
        let pose = DMat4::look_at_rh(
            DVec3::new(0.3, -0.2, 1.7),
            DVec3::new(0.1, 0.4, -0.3),
            DVec3::Y,
        )
        .inverse();
        let frame = Frame::posed("test", intrinsics, pose);
        // Depths of a slanted wall, with holes, NaN, infinities, zeros and a few far off.
        let depth: Vec<f32> = (0..64)
            .map(|c| match c % 13 {
                3 => f32::NAN,
                5 => f32::INFINITY,
                7 => f32::NEG_INFINITY,
                9 => 0.0,
                11 => 40.0,
                _ => 1.2 + 0.013 * c as f32,
            })
            .collect();
        let ray_x: Vec<f64> = (0..64).map(|c| frame.ray_x(c as f64 + 0.5)).collect();
        let ray_y = frame.ray_y(17.5);
        let voxel = 0.021;
        let origin = DVec3::new(0.013, -0.4, 0.2);
        // A region around the middle pixel's surface point, cut through on one side.
        let middle = (frame.unproject_ray(ray_x[32], ray_y, depth[32] as f64) - origin) / voxel;
        let middle = middle.floor().as_ivec3().to_array();
        let region = CellBox {
            lo: middle.map(|v| v - 25),
            hi: [middle[0] + 25, middle[1] + 25, middle[2] + 2],
        };
        for (region, near) in [
            (region, (DVec3::splat(-3.0), DVec3::splat(3.0))),
            // Open on every side.
            (
                CellBox {
                    lo: [i32::MIN; 3],
                    hi: [i32::MAX; 3],
                },
                (DVec3::splat(f64::NEG_INFINITY), DVec3::splat(f64::INFINITY)),
            ),
        ] {
            let walk = RayWalk {
                frame: &frame,
                eye: frame.position(),
                origin,
                inv_size: 1.0 / voxel,
                reach: 1.5 * voxel,
                steps: 4,
                region,
                near_lo: near.0,
                near_hi: near.1,
            };
            let cols: Vec<u32> = (1..63).step_by(2).collect();
            let want: Vec<Corner> = cells_one_by_one(&walk, &cols, &ray_x, ray_y, &depth).concat();
            let mut got = Vec::new();
            walk.row(&cols, &ray_x, ray_y, &depth, &mut |cell| got.push(cell));
            assert!(want.len() > 10, "{}", want.len());
            let (mut want, mut got) = (want, got);
            want.sort_unstable();
            got.sort_unstable();
            assert_eq!(got, want);
            // Each vector path alone, over its whole groups (`row` took the widest this
            // CPU has, then the others for the rest).
            #[cfg(target_arch = "x86_64")]
            for width in crate::avx::widths_run_here() {
                let mut got = Vec::new();
                let mut mark = |cell| got.push(cell);
                // SAFETY: the CPU has what the path needs (`widths_run_here`).
                let done = unsafe {
                    match width {
                        4 => walk.row_avx(&cols, &ray_x, ray_y, &depth, &mut mark),
                        _ => walk.row_avx512(&cols, &ray_x, ray_y, &depth, &mut mark),
                    }
                };
                assert_eq!(done, cols.len() / width * width);
                let mut want =
                    cells_one_by_one(&walk, &cols[..done], &ray_x, ray_y, &depth).concat();
                want.sort_unstable();
                got.sort_unstable();
                assert_eq!(got, want, "{width} pixels at a time");
            }
        }
    }
}
