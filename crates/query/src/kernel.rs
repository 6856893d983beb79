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

use lesv_volume::FeatureRows;

/// The instruction set a kernel runs on. Only [`Isa::detect`], [`Isa::available`] and
/// [`Isa::portable`] make one, so holding an `Isa` means this CPU can run its kernel: safe
/// code cannot ask for AVX-512 on a CPU without it.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Isa(Level);

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Level {
    Portable,
    Avx2,
    Avx512,
    /// AVX-512 with BW: int8 rows meet a 16-bit copy of the query in `vpmaddwd` (32
    /// products per instruction, half the work of converting every code to f32).
    Avx512Bw,
    /// AVX-512 with VNNI and BW: int8 rows meet an int8 copy of the query in
    /// `vpdpbusd` (64 products per instruction), so int8 scans stay memory-bound.
    Avx512Vnni,
}

impl Isa {
    /// The best this CPU has (detected once).
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            #[cfg(target_arch = "x86_64")]
            {
                if is_x86_feature_detected!("avx512f") {
                    if is_x86_feature_detected!("avx512vnni")
                        && is_x86_feature_detected!("avx512bw")
                    {
                        return Isa(Level::Avx512Vnni);
                    }
                    if is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vl")
                    {
                        return Isa(Level::Avx512Bw);
                    }
                    return Isa(Level::Avx512);
                }
                if is_x86_feature_detected!("avx2")
                    && is_x86_feature_detected!("fma")
                    && is_x86_feature_detected!("f16c")
                {
                    return Isa(Level::Avx2);
                }
            }
            Isa(Level::Portable)
        })
    }

    /// Every kernel this CPU can run, widest first (for tests and the benchmark).
    pub fn available() -> Vec<Isa> {
        let best = Isa::detect();
        [
            Level::Avx512Vnni,
            Level::Avx512Bw,
            Level::Avx512,
            Level::Avx2,
            Level::Portable,
        ]
        .into_iter()
        .filter(|&level| level as u8 <= best.0 as u8)
        .map(Isa)
        .collect()
    }

    /// Plain Rust, on any CPU.
    pub fn portable() -> Isa {
        Isa(Level::Portable)
    }

    pub fn name(self) -> &'static str {
        match self.0 {
            Level::Portable => "portable",
            Level::Avx2 => "avx2+f16c+fma",
            Level::Avx512 => "avx512f",
            Level::Avx512Bw => "avx512f+bw",
            Level::Avx512Vnni => "avx512f+vnni",
        }
    }
}

/// `out[v * q + j] = rows[v] · queries[j]` for every row `v` and query `j`, where
/// `queries` holds `q` rows of `rows.dim()` floats back to back.
///
/// Safe whatever the caller passes: the lengths are checked here, once per call, before
/// any SIMD kernel reads a byte (a mismatch is a panic that names it, never a read past a
/// slice), and `isa` can only be one this CPU runs.
pub fn dot_rows(isa: Isa, rows: FeatureRows<'_>, queries: &[f32], out: &mut [f32]) {
    let dim = rows.dim();
    assert!(dim > 0, "feature rows of width 0");
    if let Err(why) = rows.check() {
        panic!("inconsistent feature rows: {why}");
    }
    assert!(
        queries.len().is_multiple_of(dim),
        "queries hold {} floats, not whole rows of {dim}",
        queries.len()
    );
    let q = queries.len() / dim;
    assert_eq!(
        out.len(),
        rows.len() * q,
        "out holds {} scores for {} rows x {q} queries",
        out.len(),
        rows.len()
    );
    #[cfg(target_arch = "x86_64")]
    if let (Level::Avx512Vnni, FeatureRows::Int8 { .. }) = (isa.0, rows) {
        // SAFETY: `isa` was detected, so the CPU has AVX-512F, BW and VNNI; the lengths
        // were checked above.
        unsafe { x86::dot_rows_int8_vnni(rows, queries, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if let (Level::Avx512Bw, FeatureRows::Int8 { .. }) = (isa.0, rows)
        && queries.iter().all(|v| v.is_finite())
    {
        // SAFETY: `isa` was detected, so the CPU has AVX-512F, BW and VL; the lengths
        // were checked above. (A query with NaN or infinity cannot be quantised: it takes
        // the f32 kernels below, whose scores show it.)
        unsafe { x86::dot_rows_int8_bw(rows, queries, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if matches!(isa.0, Level::Avx512 | Level::Avx512Bw | Level::Avx512Vnni) && q == 1 && dim < 256 {
        // One query (the common case): four rows at a time share each query load and
        // their reductions, so the per-row fixed cost stops showing at small D.
        // SAFETY: `isa` was detected, so the CPU has AVX-512F; lengths checked above.
        unsafe { x86::dot_rows_one_query_avx512(rows, queries, out) };
        return;
    }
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
    match isa.0 {
        // SAFETY: only detection makes an `Isa`, so the CPU has the features; the kernels
        // read min(row, query) lanes.
        #[cfg(target_arch = "x86_64")]
        Level::Avx512 | Level::Avx512Bw | Level::Avx512Vnni => unsafe {
            x86::dot_f16_avx512(row, query)
        },
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { x86::dot_f16_avx2(row, query) },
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
    match isa.0 {
        // SAFETY: as in `dot_f16`.
        #[cfg(target_arch = "x86_64")]
        Level::Avx512 | Level::Avx512Bw | Level::Avx512Vnni => unsafe {
            x86::dot_i8_avx512(row, query)
        },
        #[cfg(target_arch = "x86_64")]
        Level::Avx2 => unsafe { x86::dot_i8_avx2(row, query) },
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

    use lesv_volume::FeatureRows;

    /// How far ahead (bytes) the row kernels prefetch: a page, so the stream stays ahead
    /// of the loads across the 4 KiB edges where hardware prefetchers stop (a prefetch
    /// past the rows' end is harmless: it never faults).
    const PREFETCH_AHEAD: usize = 4096;

    // Each kernel keeps four accumulators so consecutive FMAs do not wait on each other,
    // and finishes a width that is not a multiple of its lane count with scalar code.
    // SAFETY (all loads below): lanes i..i+W are read only while i + W <= n.

    /// int8 rows against int8 copies of the queries: `vpdpbusd` multiplies unsigned by
    /// signed bytes, so the codes are flipped to unsigned (`c + 128`, an XOR) and the
    /// query's `128 * sum(q)` is taken off again. The query is quantised symmetrically,
    /// `q ~ qscale * k / 127`, which adds at most half a query step per element to the
    /// f32-query result (see the test's bound).
    ///
    /// # Safety
    /// The CPU must have AVX-512F, BW and VNNI; `rows` must be int8 rows that pass
    /// `FeatureRows::check`, `queries` whole rows of `rows.dim()`, and `out` exactly
    /// `rows.len() * queries.len() / dim` long (`dot_rows` checks all of it).
    #[target_feature(enable = "avx512f,avx512bw,avx512vnni")]
    pub unsafe fn dot_rows_int8_vnni(rows: FeatureRows<'_>, queries: &[f32], out: &mut [f32]) {
        let FeatureRows::Int8 { dim, codes, scales } = rows else {
            unreachable!("int8 rows only")
        };
        let q = queries.len() / dim;
        let blocks = dim.div_ceil(64);
        // Each query: codes padded to whole 64-byte blocks, its scale, and 128 * sum.
        let mut qcodes = vec![0i8; q * blocks * 64];
        let mut qscale = vec![0f32; q];
        let mut offset = vec![0i32; q];
        for j in 0..q {
            let query = &queries[j * dim..(j + 1) * dim];
            let scale = lesv_volume::quantize_row(
                query,
                &mut qcodes[j * blocks * 64..j * blocks * 64 + dim],
            );
            qscale[j] = scale / 127.0;
            offset[j] = 128
                * qcodes[j * blocks * 64..(j + 1) * blocks * 64]
                    .iter()
                    .map(|&k| k as i32)
                    .sum::<i32>();
        }
        let flip = _mm512_set1_epi8(-128);
        let tail = dim - (blocks - 1) * 64;
        let tail_mask: __mmask64 = if tail == 64 {
            u64::MAX
        } else {
            (1u64 << tail) - 1
        };
        let mut first = 0;
        if q == 1 {
            // One query: four rows per pass share each query block and one reduction.
            let qrow = qcodes.as_ptr();
            let rows_count = out.len();
            unsafe {
                while first + 4 <= rows_count {
                    let mut acc = [_mm512_setzero_si512(); 4];
                    for b in 0..blocks {
                        let mask = if b + 1 == blocks { tail_mask } else { u64::MAX };
                        let k = _mm512_loadu_si512(qrow.add(64 * b) as *const __m512i);
                        for (r, a) in acc.iter_mut().enumerate() {
                            let row = codes.as_ptr().add((first + r) * dim + 64 * b);
                            _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(4096));
                            let f = _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, row), flip);
                            *a = _mm512_dpbusd_epi32(*a, f, k);
                        }
                    }
                    // Lanes stay below 2^24 for D < 2048, so f32 sums of them are exact
                    // there and within one part in 10^7 beyond.
                    let sums = reduce4(acc.map(|a| _mm512_cvtepi32_ps(a)));
                    for (r, sum) in sums.iter().enumerate() {
                        out[first + r] =
                            (sum - offset[0] as f32) * qscale[0] * (scales[first + r] / 127.0);
                    }
                    first += 4;
                }
            }
        }
        unsafe {
            for (v, slot) in out.chunks_exact_mut(q).enumerate().skip(first) {
                let row = codes.as_ptr().add(v * dim);
                let step = scales[v] / 127.0;
                for (j, s) in slot.iter_mut().enumerate() {
                    let qrow = qcodes.as_ptr().add(j * blocks * 64);
                    let mut acc = _mm512_setzero_si512();
                    for b in 0..blocks {
                        if j == 0 {
                            _mm_prefetch::<_MM_HINT_T0>(row.add(64 * b).wrapping_add(4096));
                        }
                        let mask = if b + 1 == blocks { tail_mask } else { u64::MAX };
                        // Masked-off lanes load 0, flip to 128, and meet a 0 query byte.
                        let f =
                            _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, row.add(64 * b)), flip);
                        let k = _mm512_loadu_si512(qrow.add(64 * b) as *const __m512i);
                        acc = _mm512_dpbusd_epi32(acc, f, k);
                    }
                    let total = _mm512_reduce_add_epi32(acc) - offset[j];
                    *s = total as f32 * qscale[j] * step;
                }
            }
        }
    }

    /// The largest 16-bit query code for rows of `dim` int8 codes: products of at most
    /// 127 x k summed over whole 32-lane blocks must stay inside an i32.
    pub fn int8_bw_query_steps(dim: usize) -> i32 {
        let lanes = dim.div_ceil(32) as i64 * 32;
        (i32::MAX as i64 / (127 * lanes)).min(i16::MAX as i64) as i32
    }

    /// int8 rows against 16-bit copies of the queries: each code is widened to 16 bits
    /// (`vpmovsxbw`) and meets the query in `vpmaddwd`, three instructions per 32 codes
    /// where the f32 kernel needs six. The query is quantised symmetrically to
    /// [`int8_bw_query_steps`] steps (at least 14 000 for D <= 1152), which adds at most
    /// half a step per element (see the test's bound).
    ///
    /// # Safety
    /// The CPU must have AVX-512F, BW and VL; `rows` must be int8 rows that pass
    /// `FeatureRows::check`, `queries` whole rows of `rows.dim()` finite floats, and `out`
    /// exactly `rows.len() * queries.len() / dim` long (`dot_rows` checks the lengths).
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    pub unsafe fn dot_rows_int8_bw(rows: FeatureRows<'_>, queries: &[f32], out: &mut [f32]) {
        let FeatureRows::Int8 { dim, codes, scales } = rows else {
            unreachable!("int8 rows only")
        };
        let q = queries.len() / dim;
        let blocks = dim.div_ceil(32);
        let steps = int8_bw_query_steps(dim);
        // Each query: 16-bit codes padded with zeros to whole blocks, and its step.
        let mut qcodes = vec![0i16; q * blocks * 32];
        let mut qstep = vec![0f32; q];
        for j in 0..q {
            let query = &queries[j * dim..(j + 1) * dim];
            let max = query.iter().fold(0f32, |m, v| m.max(v.abs()));
            if max > 0.0 {
                let inv = steps as f32 / max;
                for (k, &v) in qcodes[j * blocks * 32..].iter_mut().zip(query) {
                    *k = (v * inv).round().clamp(-(steps as f32), steps as f32) as i16;
                }
                qstep[j] = max / steps as f32;
            }
        }
        let tail = dim - (blocks - 1) * 32;
        let tail_mask: __mmask32 = if tail == 32 {
            u32::MAX
        } else {
            (1u32 << tail) - 1
        };
        // Masked-off lanes load 0 and meet a 0 query code.
        // SAFETY: the mask keeps each load inside the row's `dim` bytes.
        let load = |row: *const i8, b: usize| unsafe {
            let mask = if b + 1 == blocks { tail_mask } else { u32::MAX };
            widen_codes(mask, row.add(32 * b))
        };
        let mut first = 0;
        if q == 1 {
            // One query: four rows per pass share each query block and one reduction.
            let qrow = qcodes.as_ptr();
            let rows_count = out.len();
            unsafe {
                while first + 4 <= rows_count {
                    let pass = codes.as_ptr().add(first * dim);
                    for line in (0..4 * dim).step_by(64) {
                        _mm_prefetch::<_MM_HINT_T0>(pass.wrapping_add(PREFETCH_AHEAD + line));
                    }
                    let mut acc = [_mm512_setzero_si512(); 4];
                    for b in 0..blocks {
                        let k = _mm512_loadu_si512(qrow.add(32 * b) as *const __m512i);
                        for (r, a) in acc.iter_mut().enumerate() {
                            let c = load(pass.add(r * dim), b);
                            *a = _mm512_add_epi32(*a, _mm512_madd_epi16(c, k));
                        }
                    }
                    // Lanes below 2^24 convert exactly; beyond, within one part in 10^7.
                    let sums = reduce4(acc.map(|a| _mm512_cvtepi32_ps(a)));
                    for (r, sum) in sums.iter().enumerate() {
                        out[first + r] = sum * qstep[0] * (scales[first + r] / 127.0);
                    }
                    first += 4;
                }
            }
        }
        unsafe {
            for (v, slot) in out.chunks_exact_mut(q).enumerate().skip(first) {
                let row = codes.as_ptr().add(v * dim);
                _mm_prefetch::<_MM_HINT_T0>(row.wrapping_add(PREFETCH_AHEAD));
                let step = scales[v] / 127.0;
                for (j, s) in slot.iter_mut().enumerate() {
                    let qrow = qcodes.as_ptr().add(j * blocks * 32);
                    let mut acc = _mm512_setzero_si512();
                    for b in 0..blocks {
                        let k = _mm512_loadu_si512(qrow.add(32 * b) as *const __m512i);
                        acc = _mm512_add_epi32(acc, _mm512_madd_epi16(load(row, b), k));
                    }
                    *s = _mm512_reduce_add_epi32(acc) as f32 * qstep[j] * step;
                }
            }
        }
    }

    /// The (masked) 32 codes at `at`, sign-extended to 16 bits.
    ///
    /// # Safety
    /// The CPU must have AVX-512BW and VL; the bytes the mask selects must be readable.
    #[inline]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl")]
    unsafe fn widen_codes(mask: __mmask32, at: *const i8) -> __m512i {
        _mm512_cvtepi8_epi16(unsafe { _mm256_maskz_loadu_epi8(mask, at) })
    }

    /// Four 16-lane sums -> their four totals, in one shuffle tree.
    ///
    /// # Safety
    /// The CPU must have AVX-512F.
    #[target_feature(enable = "avx512f")]
    unsafe fn reduce4(a: [__m512; 4]) -> [f32; 4] {
        // 512 -> 256: add the halves of each.
        let half = |v: __m512| {
            _mm256_add_ps(
                _mm512_castps512_ps256(v),
                _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1)),
            )
        };
        let (h0, h1, h2, h3) = (half(a[0]), half(a[1]), half(a[2]), half(a[3]));
        // Interleave pairwise and add: after two rounds lane groups hold the four sums.
        let s01 = _mm256_hadd_ps(h0, h1);
        let s23 = _mm256_hadd_ps(h2, h3);
        let s = _mm256_hadd_ps(s01, s23); // [r0 r1 r2 r3 | r0 r1 r2 r3] partial
        let t = _mm_add_ps(_mm256_castps256_ps128(s), _mm256_extractf128_ps(s, 1));
        let mut sums = [0f32; 4];
        // SAFETY: `sums` holds four floats.
        unsafe { _mm_storeu_ps(sums.as_mut_ptr(), t) };
        sums
    }

    /// `out[v] = rows[v] · query` for every row, four rows per pass.
    ///
    /// # Safety
    /// The CPU must have AVX-512F; `rows` must pass `FeatureRows::check`, `query` hold
    /// `rows.dim()` floats and `out` `rows.len()` (`dot_rows` checks all of it).
    #[target_feature(enable = "avx512f")]
    pub unsafe fn dot_rows_one_query_avx512(rows: FeatureRows<'_>, query: &[f32], out: &mut [f32]) {
        let dim = rows.dim();
        let count = rows.len();
        let blocks = dim / 16;
        let q = query.as_ptr();
        let mut v = 0;
        // The four rows are one contiguous run of bytes: prefetch each of its lines a
        // fixed distance ahead, as the one-row kernels do (at small D the hardware
        // prefetchers alone left the scan at 0.65 of the read floor).
        let (bytes, row_bytes) = match rows {
            FeatureRows::F16 { values, .. } => (values.as_ptr() as *const i8, 2 * dim),
            FeatureRows::Int8 { codes, .. } => (codes.as_ptr(), dim),
        };
        unsafe {
            while v + 4 <= count {
                let pass = bytes.wrapping_add(v * row_bytes + PREFETCH_AHEAD);
                for line in (0..4 * row_bytes).step_by(64) {
                    _mm_prefetch::<_MM_HINT_T0>(pass.wrapping_add(line));
                }
                let mut acc = [_mm512_setzero_ps(); 4];
                match rows {
                    FeatureRows::F16 { values, .. } => {
                        let base = values.as_ptr() as *const u16;
                        for b in 0..blocks {
                            let qv = _mm512_loadu_ps(q.add(16 * b));
                            for (r, a) in acc.iter_mut().enumerate() {
                                let h = _mm256_loadu_si256(
                                    base.add((v + r) * dim + 16 * b) as *const __m256i
                                );
                                *a = _mm512_fmadd_ps(_mm512_cvtph_ps(h), qv, *a);
                            }
                        }
                    }
                    FeatureRows::Int8 { codes, .. } => {
                        let base = codes.as_ptr();
                        for b in 0..blocks {
                            let qv = _mm512_loadu_ps(q.add(16 * b));
                            for (r, a) in acc.iter_mut().enumerate() {
                                let c = _mm_loadu_si128(
                                    base.add((v + r) * dim + 16 * b) as *const __m128i
                                );
                                *a = _mm512_fmadd_ps(
                                    _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(c)),
                                    qv,
                                    *a,
                                );
                            }
                        }
                    }
                }
                let mut sums = reduce4(acc);
                if blocks * 16 < dim {
                    let mut tail = [0f32; 16];
                    for (r, sum) in sums.iter_mut().enumerate() {
                        rows.decode_tail(v + r, blocks * 16, &mut tail);
                        *sum += tail[..dim - blocks * 16]
                            .iter()
                            .zip(&query[blocks * 16..])
                            .map(|(a, b)| a * b)
                            .sum::<f32>();
                    }
                }
                if let FeatureRows::Int8 { scales, .. } = rows {
                    for (r, sum) in sums.iter_mut().enumerate() {
                        *sum *= scales[v + r] / 127.0;
                    }
                }
                out[v..v + 4].copy_from_slice(&sums);
                v += 4;
            }
            // The last rows one at a time.
            for v in v..count {
                out[v] = match rows {
                    FeatureRows::F16 { values, .. } => {
                        dot_f16_avx512(&values[v * dim..(v + 1) * dim], query)
                    }
                    FeatureRows::Int8 { codes, scales, .. } => {
                        dot_i8_avx512(&codes[v * dim..(v + 1) * dim], query) * scales[v] / 127.0
                    }
                };
            }
        }
    }

    /// # Safety
    /// The CPU must have AVX-512F. Any lengths: `min(row, query)` lanes are read.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn dot_f16_avx512(row: &[f16], query: &[f32]) -> f32 {
        let n = row.len().min(query.len());
        let (r, q) = (row.as_ptr() as *const u16, query.as_ptr());
        let mut acc = [_mm512_setzero_ps(); 4];
        let mut i = 0;
        unsafe {
            while i + 64 <= n {
                // Two lines, 4 KiB ahead: the stream stays ahead of the loads even across
                // the 4 KiB page edges where hardware prefetchers stop (a prefetch past
                // the row's end is harmless: it never faults).
                _mm_prefetch::<_MM_HINT_T0>(r.add(i).wrapping_add(2048) as *const i8);
                _mm_prefetch::<_MM_HINT_T0>(r.add(i).wrapping_add(2048 + 32) as *const i8);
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

    /// # Safety
    /// The CPU must have AVX2, FMA and F16C. Any lengths: `min(row, query)` lanes are read.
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

    /// # Safety
    /// The CPU must have AVX-512F. Any lengths: `min(row, query)` lanes are read.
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

    /// # Safety
    /// The CPU must have AVX2 and FMA. Any lengths: `min(row, query)` lanes are read.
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

    /// # Safety
    /// The CPU must have AVX2.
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
    use lesv_volume::quantize_row;

    /// f32 rounding, plus (the kernels that quantise the query) half a query step on
    /// every element: `sum |x_i| * max|q| / (2 * steps)`.
    fn int8_tolerance(isa: Isa, row: &[f32], query: &[f32], want: f32) -> f32 {
        let rounding = 1e-4 * (1.0 + want.abs());
        let steps = match isa.0 {
            Level::Avx512Vnni => 127.0,
            #[cfg(target_arch = "x86_64")]
            Level::Avx512Bw => x86::int8_bw_query_steps(row.len()) as f32,
            _ => return rounding,
        };
        let qmax = query.iter().fold(0f32, |m, v| m.max(v.abs()));
        rounding + row.iter().map(|v| v.abs()).sum::<f32>() * qmax / (2.0 * steps) * 1.01
    }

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
                        (out[j] - want).abs() <= int8_tolerance(isa, &decoded, query, want),
                        "{} int8 width {width}: {} vs {want}",
                        isa.name(),
                        out[j]
                    );
                }
            }
        }
    }

    #[test]
    fn one_query_block_kernel_matches_row_by_row_for_odd_counts_and_widths() {
        for isa in Isa::available() {
            for (count, width) in [(1, 16), (3, 17), (4, 64), (9, 7), (13, 256), (6, 1152)] {
                let values: Vec<f32> = (0..count * width)
                    .map(|i| ((i * 31) % 17) as f32 / 9.0 - 0.9)
                    .collect();
                let f16s: Vec<f16> = values.iter().map(|&v| f16::from_f32(v)).collect();
                let query: Vec<f32> = (0..width)
                    .map(|i| ((i * 11) % 7) as f32 / 4.0 - 0.7)
                    .collect();
                let mut codes = vec![0i8; count * width];
                let scales: Vec<f32> = codes
                    .chunks_exact_mut(width)
                    .zip(values.chunks_exact(width))
                    .map(|(c, r)| quantize_row(r, c))
                    .collect();
                for rows in [
                    FeatureRows::F16 {
                        dim: width,
                        values: &f16s,
                    },
                    FeatureRows::Int8 {
                        dim: width,
                        codes: &codes,
                        scales: &scales,
                    },
                ] {
                    let mut out = vec![0f32; count];
                    dot_rows(isa, rows, &query, &mut out);
                    for (v, got) in out.iter().enumerate() {
                        let decoded = rows.decode(v);
                        let want: f32 = decoded.iter().zip(&query).map(|(a, b)| a * b).sum();
                        let tolerance = match rows {
                            FeatureRows::Int8 { .. } => int8_tolerance(isa, &decoded, &query, want),
                            FeatureRows::F16 { .. } => 1e-4 * (1.0 + want.abs()),
                        };
                        assert!(
                            (got - want).abs() <= tolerance,
                            "{} {:?} {count}x{width} row {v}: {got} vs {want}",
                            isa.name(),
                            rows.encoding()
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_detected_kernel_is_the_widest_available() {
        assert_eq!(Isa::available()[0], Isa::detect());
        assert_eq!(*Isa::available().last().unwrap(), Isa::portable());
    }
}

#[cfg(test)]
mod soundness {
    use super::*;

    #[test]
    fn inconsistent_rows_and_lengths_panic_before_any_kernel_reads() {
        let codes = vec![1i8; 64];
        let scales = vec![1.0f32; 4]; // claims 4 rows of 64, holds 1
        let query = vec![0.1f32; 64];
        for isa in Isa::available() {
            let rows = FeatureRows::Int8 {
                dim: 64,
                codes: &codes,
                scales: &scales,
            };
            assert!(rows.check().is_err());
            assert!(FeatureRows::int8(64, &codes, &scales).is_err());
            let mut out = vec![0f32; 4];
            let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                dot_rows(isa, rows, &query, &mut out)
            }));
            assert!(
                caught.is_err(),
                "{}: inconsistent int8 rows were scanned",
                isa.name()
            );
            let values = vec![f16::ONE; 100];
            let rows = FeatureRows::F16 {
                dim: 64,
                values: &values,
            };
            assert!(FeatureRows::f16(64, &values).is_err());
            let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                dot_rows(isa, rows, &query, &mut [0f32; 1])
            }));
            assert!(
                caught.is_err(),
                "{}: a partial f16 row was scanned",
                isa.name()
            );
            // A short output buffer, or queries that are not whole rows.
            let good = FeatureRows::f16(64, &values[..64]).unwrap();
            for (q, n) in [(&query[..], 0usize), (&query[..63], 1)] {
                let caught = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
                    dot_rows(isa, good, q, &mut vec![0f32; n])
                }));
                assert!(caught.is_err(), "{}: bad lengths were scanned", isa.name());
            }
        }
    }
}
