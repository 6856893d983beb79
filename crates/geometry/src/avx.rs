//! What the AVX paths (TSDF integration's projection, marking's ray walk, the raster's
//! corners) share: glam's `DMat4::transform_point3` on four points at once (eight with
//! AVX-512), and a vector's lanes. Each does glam's f64 operations in glam's order, so
//! the same bits.

#![cfg(target_arch = "x86_64")]

use std::arch::x86_64::*;

use glam::DMat4;

/// `m.transform_point3(p)` for the four points whose x, y and z are the lanes of `p`:
/// `x_axis * x`, then `+ y_axis * y`, `+ z_axis * z`, `+ w_axis`, in that order.
#[inline]
#[target_feature(enable = "avx")]
pub(crate) fn transform_point3(m: &DMat4, p: [__m256d; 3]) -> [__m256d; 3] {
    let s = _mm256_set1_pd;
    let row = |get: fn(glam::DVec4) -> f64| {
        let mut r = _mm256_mul_pd(s(get(m.x_axis)), p[0]);
        r = _mm256_add_pd(_mm256_mul_pd(s(get(m.y_axis)), p[1]), r);
        r = _mm256_add_pd(_mm256_mul_pd(s(get(m.z_axis)), p[2]), r);
        _mm256_add_pd(s(get(m.w_axis)), r)
    };
    [row(|v| v.x), row(|v| v.y), row(|v| v.z)]
}

/// The four lanes of `v`, lowest first.
#[inline]
#[target_feature(enable = "avx")]
pub(crate) fn lanes(v: __m256d) -> [f64; 4] {
    let mut out = [0f64; 4];
    // SAFETY: `out` holds four f64.
    unsafe { _mm256_storeu_pd(out.as_mut_ptr(), v) };
    out
}

/// [`transform_point3`] on eight points.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) fn transform_point3_x8(m: &DMat4, p: [__m512d; 3]) -> [__m512d; 3] {
    let s = _mm512_set1_pd;
    let row = |get: fn(glam::DVec4) -> f64| {
        let mut r = _mm512_mul_pd(s(get(m.x_axis)), p[0]);
        r = _mm512_add_pd(_mm512_mul_pd(s(get(m.y_axis)), p[1]), r);
        r = _mm512_add_pd(_mm512_mul_pd(s(get(m.z_axis)), p[2]), r);
        _mm512_add_pd(s(get(m.w_axis)), r)
    };
    [row(|v| v.x), row(|v| v.y), row(|v| v.z)]
}

/// The eight lanes of `v`, lowest first.
#[inline]
#[target_feature(enable = "avx512f")]
pub(crate) fn lanes_x8(v: __m512d) -> [f64; 8] {
    let mut out = [0f64; 8];
    // SAFETY: `out` holds eight f64.
    unsafe { _mm512_storeu_pd(out.as_mut_ptr(), v) };
    out
}

/// The vector widths (in f64 lanes) whose AVX paths this CPU runs: 4 with AVX, 8 with
/// AVX-512F; the tests check each path alone against the scalar one.
#[cfg(test)]
pub(crate) fn widths_run_here() -> impl Iterator<Item = usize> {
    [
        (4, std::is_x86_feature_detected!("avx")),
        (8, std::is_x86_feature_detected!("avx512f")),
    ]
    .into_iter()
    .filter_map(|(width, runs)| runs.then_some(width))
}
