//! CPU dot-product kernels: stored feature rows (f16, or int8 with a per-voxel scale)
//! against f32 query rows.
//!
//! The instruction set is picked once at run time, so one binary runs anywhere and uses
//! the widest unit present: AVX-512F (16 lanes, `vcvtph2ps` / `vpmovsxbd` in-register
//! conversion), then AVX2 + FMA + F16C (8 lanes), then a portable loop. Hand-written
//! because no maintained crate offers a fused f16 x f32 (or i8 x f32) dot product with
//! run-time dispatch; `half` converts slices but leaves the multiply to a second pass,
//! which doubles the memory traffic of a bandwidth-bound scan.

use std::sync::OnceLock;

use half::f16;

use crate::volume::FeatureRows;

/// The instruction set a kernel runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Isa {
    Portable,
    Avx2,
    Avx512,
}

impl Isa {
    /// The best this CPU has (detected once).
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                if is_x86_feature_detected!("avx512f") {
                    return Isa::Avx512;
                }
                if is_x86_feature_detected!("avx2")
                    && is_x86_feature_detected!("fma")
                    && is_x86_feature_detected!("f16c")
                {
                    return Isa::Avx2;
                }
            }
            Isa::Portable
        })
    }

    /// Every kernel this CPU can run, widest first (for tests and the benchmark).
    pub fn available() -> Vec<Isa> {
        let best = Isa::detect();
        [Isa::Avx512, Isa::Avx2, Isa::Portable]
            .into_iter()
            .filter(|&isa| isa as u8 <= best as u8)
            .collect()
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2+f16c+fma",
            Isa::Avx512 => "avx512f",
        }
    }
}

/// `out[v * q + j] = rows[v] · queries[j]` for every row `v` and query `j`, where
/// `queries` holds `q` rows of `rows.dim()` floats back to back. `scratch` holds at least
/// `dim` floats (used by the portable path only).
pub fn dot_rows(isa: Isa, rows: FeatureRows<'_>, queries: &[f32], out: &mut [f32]) {
    let dim = rows.dim();
    let q = queries.len() / dim;
    debug_assert_eq!(out.len(), rows.len() * q);
    match rows {
        FeatureRows::F16 { values, .. } => {
            let mut scratch = Vec::new();
            for (row, slot) in values.chunks_exact(dim).zip(out.chunks_exact_mut(q)) {
                for (s, query) in slot.iter_mut().zip(queries.chunks_exact(dim)) {
                    *s = dot_f16(isa, row, query, &mut scratch);
                }
            }
        }
        FeatureRows::Int8 { codes, scales, .. } => {
            for ((row, &scale), slot) in codes
                .chunks_exact(dim)
                .zip(scales)
                .zip(out.chunks_exact_mut(q))
            {
                let step = scale / 127.0;
                for (s, query) in slot.iter_mut().zip(queries.chunks_exact(dim)) {
                    *s = dot_i8(isa, row, query) * step;
                }
            }
        }
    }
}

#[inline]
fn dot_f16(isa: Isa, row: &[f16], query: &[f32], scratch: &mut Vec<f32>) -> f32 {
    match isa {
        // SAFETY: `isa` comes from `Isa::detect`/`available`, so the CPU has the features.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::dot_f16_avx512(row, query) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::dot_f16_avx2(row, query) },
        _ => {
            use half::slice::HalfFloatSliceExt;
            scratch.resize(row.len(), 0.0);
            row.convert_to_f32_slice(scratch);
            portable_dot(scratch, query, |v| v)
        }
    }
}

#[inline]
fn dot_i8(isa: Isa, row: &[i8], query: &[f32]) -> f32 {
    match isa {
        // SAFETY: as in `dot_f16`.
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::dot_i8_avx512(row, query) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::dot_i8_avx2(row, query) },
        _ => portable_dot(row, query, |c| c as f32),
    }
}

/// Eight independent accumulators, so the compiler can vectorise without reassociating.
#[inline]
fn portable_dot<T: Copy>(row: &[T], query: &[f32], to_f32: impl Fn(T) -> f32) -> f32 {
    let mut acc = [0f32; 8];
    for (a, b) in row.chunks_exact(8).zip(query.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += to_f32(a[l]) * b[l];
        }
    }
    let tail = row.len() / 8 * 8;
    let mut sum: f32 = acc.iter().sum();
    for i in tail..row.len() {
        sum += to_f32(row[i]) * query[i];
    }
    sum
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use half::f16;

    // Each kernel keeps four accumulators so consecutive FMAs do not wait on each other,
    // and finishes a width that is not a multiple of its lane count with scalar code.
    // SAFETY (all loads below): lanes i..i+W are read only while i + W <= n.

    #[target_feature(enable = "avx512f")]
    pub unsafe fn dot_f16_avx512(row: &[f16], query: &[f32]) -> f32 {
        let n = row.len().min(query.len());
        let (r, q) = (row.as_ptr() as *const u16, query.as_ptr());
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        unsafe {
            while i + 64 <= n {
                for (l, a) in acc.iter_mut().enumerate() {
                    let h = _mm256_loadu_si256(r.add(i + 16 * l) as *const __m256i);
                    *a =
                        _mm512_fmadd_ps(_mm512_cvtph_ps(h), _mm512_loadu_ps(q.add(i + 16 * l)), *a);
                }
                i += 64;
            }
            while i + 16 <= n {
                let h = _mm256_loadu_si256(r.add(i) as *const __m256i);
                acc[0] = _mm512_fmadd_ps(_mm512_cvtph_ps(h), _mm512_loadu_ps(q.add(i)), acc[0]);
                i += 16;
            }
            let sum = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
            let mut total = _mm512_reduce_add_ps(sum);
            while i < n {
                total += row[i].to_f32() * query[i];
                i += 1;
            }
            total
        }
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn dot_f16_avx2(row: &[f16], query: &[f32]) -> f32 {
        let n = row.len().min(query.len());
        let (r, q) = (row.as_ptr() as *const u16, query.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        unsafe {
            while i + 32 <= n {
                for (l, a) in acc.iter_mut().enumerate() {
                    let h = _mm_loadu_si128(r.add(i + 8 * l) as *const __m128i);
                    *a = _mm256_fmadd_ps(_mm256_cvtph_ps(h), _mm256_loadu_ps(q.add(i + 8 * l)), *a);
                }
                i += 32;
            }
            while i + 8 <= n {
                let h = _mm_loadu_si128(r.add(i) as *const __m128i);
                acc[0] = _mm256_fmadd_ps(_mm256_cvtph_ps(h), _mm256_loadu_ps(q.add(i)), acc[0]);
                i += 8;
            }
            let sum = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
            let mut total = horizontal_sum_256(sum);
            while i < n {
                total += row[i].to_f32() * query[i];
                i += 1;
            }
            total
        }
    }

    #[target_feature(enable = "avx512f")]
    pub unsafe fn dot_i8_avx512(row: &[i8], query: &[f32]) -> f32 {
        let n = row.len().min(query.len());
        let (r, q) = (row.as_ptr(), query.as_ptr());
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        unsafe {
            while i + 64 <= n {
                for (l, a) in acc.iter_mut().enumerate() {
                    let c = _mm_loadu_si128(r.add(i + 16 * l) as *const __m128i);
                    let f = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(c));
                    *a = _mm512_fmadd_ps(f, _mm512_loadu_ps(q.add(i + 16 * l)), *a);
                }
                i += 64;
            }
            while i + 16 <= n {
                let c = _mm_loadu_si128(r.add(i) as *const __m128i);
                let f = _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(c));
                acc[0] = _mm512_fmadd_ps(f, _mm512_loadu_ps(q.add(i)), acc[0]);
                i += 16;
            }
            let sum = _mm512_add_ps(_mm512_add_ps(acc[0], acc[1]), _mm512_add_ps(acc[2], acc[3]));
            let mut total = _mm512_reduce_add_ps(sum);
            while i < n {
                total += row[i] as f32 * query[i];
                i += 1;
            }
            total
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub unsafe fn dot_i8_avx2(row: &[i8], query: &[f32]) -> f32 {
        let n = row.len().min(query.len());
        let (r, q) = (row.as_ptr(), query.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        unsafe {
            while i + 32 <= n {
                for (l, a) in acc.iter_mut().enumerate() {
                    let c = _mm_loadl_epi64(r.add(i + 8 * l) as *const __m128i);
                    let f = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(c));
                    *a = _mm256_fmadd_ps(f, _mm256_loadu_ps(q.add(i + 8 * l)), *a);
                }
                i += 32;
            }
            while i + 8 <= n {
                let c = _mm_loadl_epi64(r.add(i) as *const __m128i);
                let f = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(c));
                acc[0] = _mm256_fmadd_ps(f, _mm256_loadu_ps(q.add(i)), acc[0]);
                i += 8;
            }
            let sum = _mm256_add_ps(_mm256_add_ps(acc[0], acc[1]), _mm256_add_ps(acc[2], acc[3]));
            let mut total = horizontal_sum_256(sum);
            while i < n {
                total += row[i] as f32 * query[i];
                i += 1;
            }
            total
        }
    }

    #[target_feature(enable = "avx2")]
    unsafe fn horizontal_sum_256(v: __m256) -> f32 {
        let pair = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let quad = _mm_add_ps(pair, _mm_movehl_ps(pair, pair));
        _mm_cvtss_f32(_mm_add_ss(quad, _mm_shuffle_ps(quad, quad, 1)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::quantize_row;

    #[test]
    fn every_kernel_matches_the_plain_sum_for_every_width() {
        for isa in Isa::available() {
            for width in [
                1, 7, 8, 9, 15, 16, 17, 31, 32, 33, 63, 64, 65, 255, 256, 300, 1152,
            ] {
                let values: Vec<f32> = (0..width)
                    .map(|i| ((i * 37) % 11) as f32 / 7.0 - 0.7)
                    .collect();
                let row: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
                let queries: Vec<f32> = (0..2 * width)
                    .map(|i| ((i * 13) % 5) as f32 / 3.0 - 0.6)
                    .collect();
                let mut out = [0f32; 2];
                dot_rows(
                    isa,
                    FeatureRows::F16 {
                        dim: width,
                        values: &row,
                    },
                    &queries,
                    &mut out,
                );
                for j in 0..2 {
                    let query = &queries[j * width..(j + 1) * width];
                    let want: f32 = row.iter().zip(query).map(|(a, b)| a.to_f32() * b).sum();
                    assert!(
                        (out[j] - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "{} f16 width {width}: {} vs {want}",
                        isa.name(),
                        out[j]
                    );
                }
                let mut codes = vec![0i8; width];
                let scale = quantize_row(&values, &mut codes);
                let rows = FeatureRows::Int8 {
                    dim: width,
                    codes: &codes,
                    scales: &[scale],
                };
                dot_rows(isa, rows, &queries, &mut out);
                let decoded = rows.decode(0);
                for j in 0..2 {
                    let query = &queries[j * width..(j + 1) * width];
                    let want: f32 = decoded.iter().zip(query).map(|(a, b)| a * b).sum();
                    assert!(
                        (out[j] - want).abs() <= 1e-4 * (1.0 + want.abs()),
                        "{} int8 width {width}: {} vs {want}",
                        isa.name(),
                        out[j]
                    );
                }
            }
        }
    }

    #[test]
    fn the_detected_kernel_is_the_widest_available() {
        assert_eq!(Isa::available()[0], Isa::detect());
        assert_eq!(*Isa::available().last().unwrap(), Isa::Portable);
    }
}
