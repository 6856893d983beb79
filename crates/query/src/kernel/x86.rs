//! The x86-64 kernels behind [`super::dot_rows`]: AVX-512 (F, BW, VNNI) and AVX2, each
//! compiled for its instruction set with `#[target_feature]` and called only once
//! detection has found it.

use std::arch::x86_64::*;

use half::f16;

use lesv_volume::FeatureRows;

/// How far ahead (bytes) the row kernels prefetch: a page, so the stream stays ahead
/// of the loads across the 4 KiB edges where hardware prefetchers stop (a prefetch
/// past the rows' end is harmless: it never faults).
const PREFETCH_AHEAD: usize = 4096;

// 256-bit loads are `_mm256_lddqu_si256` (and [`load8`]), not `_mm256_loadu_*`: the
// build's x86-64-v2 tuning (`.cargo/config.toml`) splits every unaligned 256-bit load into
// two 128-bit loads and an insert, which cost the D = 64 f16 scan about 5 %; LLVM leaves
// `vlddqu`, the same load on every CPU with AVX, whole.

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
        let scale =
            lesv_volume::quantize_row(query, &mut qcodes[j * blocks * 64..j * blocks * 64 + dim]);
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
        // One query: eight rows per pass share one reduction tree and
        // one vector scaling (four, each scaled on its own, left the per-row cost
        // showing at D = 64).
        let qrow = qcodes.as_ptr();
        let rows_count = out.len();
        let (off, qs, levels) = (
            _mm256_set1_ps(offset[0] as f32),
            _mm256_set1_ps(qscale[0]),
            _mm256_set1_ps(127.0),
        );
        unsafe {
            while first + 8 <= rows_count {
                // Row after row, each one's blocks in turn: the pass reads its bytes in
                // order. (Block after block across the eight rows read eight strided
                // streams, which held int8 scans at D >= 128 to 0.75-0.9 of their floor.)
                let mut acc = [_mm512_setzero_si512(); 8];
                for (r, a) in acc.iter_mut().enumerate() {
                    let row = codes.as_ptr().add((first + r) * dim);
                    for b in 0..blocks {
                        let mask = if b + 1 == blocks { tail_mask } else { u64::MAX };
                        let k = _mm512_loadu_si512(qrow.add(64 * b) as *const __m512i);
                        let at = row.add(64 * b);
                        _mm_prefetch::<_MM_HINT_T0>(at.wrapping_add(PREFETCH_AHEAD));
                        let f = _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, at), flip);
                        *a = _mm512_dpbusd_epi32(*a, f, k);
                    }
                }
                // Lanes stay below 2^24 for D < 2048, so f32 sums of them are exact
                // there and within one part in 10^7 beyond.
                // Each row's (sum - offset) * qscale * (scale / 127), in that order.
                let sums = reduce8(acc.map(|a| _mm512_cvtepi32_ps(a)));
                let step = _mm256_div_ps(load8(scales.as_ptr().add(first)), levels);
                let scaled = _mm256_mul_ps(_mm256_mul_ps(_mm256_sub_ps(sums, off), qs), step);
                _mm256_storeu_ps(out.as_mut_ptr().add(first), scaled);
                first += 8;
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
                        _mm_prefetch::<_MM_HINT_T0>(row.add(64 * b).wrapping_add(PREFETCH_AHEAD));
                    }
                    let mask = if b + 1 == blocks { tail_mask } else { u64::MAX };
                    // Masked-off lanes load 0, flip to 128, and meet a 0 query byte.
                    let f = _mm512_xor_si512(_mm512_maskz_loadu_epi8(mask, row.add(64 * b)), flip);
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

/// Each query row of `dim` floats as [`int8_bw_query_steps`] symmetric 16-bit steps,
/// padded with zeros to `stride` codes, and the step of each (the BW and AVX2 int8
/// kernels share it, so they quantise a query alike). Any split of the row's products
/// into i32 lanes stays inside an i32, since the bound covers the whole row's sum.
fn query_codes_i16(queries: &[f32], dim: usize, stride: usize) -> (Vec<i16>, Vec<f32>) {
    let q = queries.len() / dim;
    let steps = int8_bw_query_steps(dim);
    let mut qcodes = vec![0i16; q * stride];
    let mut qstep = vec![0f32; q];
    for j in 0..q {
        let query = &queries[j * dim..(j + 1) * dim];
        let max = query.iter().fold(0f32, |m, v| m.max(v.abs()));
        if max > 0.0 {
            let inv = steps as f32 / max;
            for (k, &v) in qcodes[j * stride..].iter_mut().zip(query) {
                *k = (v * inv).round().clamp(-(steps as f32), steps as f32) as i16;
            }
            qstep[j] = max / steps as f32;
        }
    }
    (qcodes, qstep)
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
    let (qcodes, qstep) = query_codes_i16(queries, dim, blocks * 32);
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
        // One query: eight rows per pass share each query block, one reduction tree
        // and one vector multiply by their scales.
        let qrow = qcodes.as_ptr();
        let rows_count = out.len();
        let step = _mm256_set1_ps(qstep[0] / 127.0);
        unsafe {
            while first + 8 <= rows_count {
                let pass = codes.as_ptr().add(first * dim);
                for line in (0..8 * dim).step_by(64) {
                    _mm_prefetch::<_MM_HINT_T0>(pass.wrapping_add(PREFETCH_AHEAD + line));
                }
                // Row after row, in the order of the pass's bytes (as the VNNI kernel).
                let mut acc = [_mm512_setzero_si512(); 8];
                for (r, a) in acc.iter_mut().enumerate() {
                    for b in 0..blocks {
                        let k = _mm512_loadu_si512(qrow.add(32 * b) as *const __m512i);
                        let c = load(pass.add(r * dim), b);
                        *a = _mm512_add_epi32(*a, _mm512_madd_epi16(c, k));
                    }
                }
                // Lanes below 2^24 convert exactly; beyond, within one part in 10^7.
                let sums = reduce8(acc.map(|a| _mm512_cvtepi32_ps(a)));
                let scaled =
                    _mm256_mul_ps(_mm256_mul_ps(sums, step), load8(scales.as_ptr().add(first)));
                _mm256_storeu_ps(out.as_mut_ptr().add(first), scaled);
                first += 8;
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

/// Eight 16-lane sums -> their eight totals (lane r = row r), in one tree.
///
/// # Safety
/// The CPU must have AVX-512F.
#[inline]
#[target_feature(enable = "avx512f,avx2")]
unsafe fn reduce8(a: [__m512; 8]) -> __m256 {
    let half = |v: __m512| {
        _mm256_add_ps(
            _mm512_castps512_ps256(v),
            _mm256_castpd_ps(_mm512_extractf64x4_pd(_mm512_castps_pd(v), 1)),
        )
    };
    unsafe { reduce8_256(a.map(half)) }
}

/// Eight 8-lane sums -> their eight totals (lane r = row r), in one tree.
///
/// # Safety
/// The CPU must have AVX2.
#[inline]
#[target_feature(enable = "avx2")]
unsafe fn reduce8_256(h: [__m256; 8]) -> __m256 {
    let s01 = _mm256_hadd_ps(h[0], h[1]);
    let s23 = _mm256_hadd_ps(h[2], h[3]);
    let s45 = _mm256_hadd_ps(h[4], h[5]);
    let s67 = _mm256_hadd_ps(h[6], h[7]);
    let t0 = _mm256_hadd_ps(s01, s23); // [r0 r1 r2 r3 | r0 r1 r2 r3]
    let t1 = _mm256_hadd_ps(s45, s67); // [r4 r5 r6 r7 | r4 r5 r6 r7]
    _mm256_add_ps(
        _mm256_permute2f128_ps(t0, t1, 0x20),
        _mm256_permute2f128_ps(t0, t1, 0x31),
    )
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

/// `out[v] = rows[v] · query` for every row, eight rows per pass (they share each
/// query load and one reduction tree; four left the per-row cost showing at D = 64).
///
/// # Safety
/// The CPU must have AVX-512F; `rows` must pass `FeatureRows::check`, `query` hold
/// `rows.dim()` floats and `out` `rows.len()` (`dot_rows` checks all of it).
#[target_feature(enable = "avx512f")]
pub unsafe fn dot_rows_one_query_avx512(rows: FeatureRows<'_>, query: &[f32], out: &mut [f32]) {
    const PASS: usize = 8;
    let dim = rows.dim();
    let count = rows.len();
    let blocks = dim / 16;
    let q = query.as_ptr();
    // f16 rows of whole blocks need neither tails nor scales: their sums go straight out.
    let whole_f16 = matches!(rows, FeatureRows::F16 { .. }) && dim.is_multiple_of(16);
    let mut v = 0;
    // A pass's rows are one contiguous run of bytes: prefetch each of its lines a
    // fixed distance ahead, as the one-row kernels do (at small D the hardware
    // prefetchers alone left the scan at 0.65 of the read floor).
    let (bytes, row_bytes) = match rows {
        FeatureRows::F16 { values, .. } => (values.as_ptr() as *const i8, 2 * dim),
        FeatureRows::Int8 { codes, .. } => (codes.as_ptr(), dim),
    };
    unsafe {
        while v + PASS <= count {
            let pass = bytes.wrapping_add(v * row_bytes + PREFETCH_AHEAD);
            for line in (0..PASS * row_bytes).step_by(64) {
                _mm_prefetch::<_MM_HINT_T0>(pass.wrapping_add(line));
            }
            let mut acc = [_mm512_setzero_ps(); PASS];
            match rows {
                FeatureRows::F16 { values, .. } => {
                    let base = values.as_ptr() as *const u16;
                    for b in 0..blocks {
                        let qv = _mm512_loadu_ps(q.add(16 * b));
                        for (r, a) in acc.iter_mut().enumerate() {
                            let h = _mm256_lddqu_si256(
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
                            let c =
                                _mm_loadu_si128(base.add((v + r) * dim + 16 * b) as *const __m128i);
                            *a = _mm512_fmadd_ps(
                                _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(c)),
                                qv,
                                *a,
                            );
                        }
                    }
                }
            }
            let sums = reduce8(acc);
            if whole_f16 {
                // SAFETY: `v + PASS <= count`, the length of `out`.
                _mm256_storeu_ps(out.as_mut_ptr().add(v), sums);
            } else {
                let mut sums_out = [0f32; PASS];
                _mm256_storeu_ps(sums_out.as_mut_ptr(), sums);
                add_tails(rows, v, blocks * 16, query, &mut sums_out);
                if let FeatureRows::Int8 { scales, .. } = rows {
                    for (r, sum) in sums_out.iter_mut().enumerate() {
                        *sum *= scales[v + r] / 127.0;
                    }
                }
                out[v..v + PASS].copy_from_slice(&sums_out);
            }
            v += PASS;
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

/// Adds to `sums[r]` the dot product of lanes `from..` of row `first + r` with the
/// query's: the few lanes past a kernel's whole blocks (fewer than 16).
fn add_tails(rows: FeatureRows<'_>, first: usize, from: usize, query: &[f32], sums: &mut [f32]) {
    let dim = rows.dim();
    if from >= dim {
        return;
    }
    let mut tail = [0f32; 16];
    for (r, sum) in sums.iter_mut().enumerate() {
        rows.decode_tail(first + r, from, &mut tail);
        *sum += tail[..dim - from]
            .iter()
            .zip(&query[from..])
            .map(|(a, b)| a * b)
            .sum::<f32>();
    }
}

/// Eight f32 at `at`, loaded whole (`vlddqu`; see the note at the top).
///
/// # Safety
/// The CPU must have AVX; the 32 bytes at `at` must be readable.
#[inline]
#[target_feature(enable = "avx")]
unsafe fn load8(at: *const f32) -> __m256 {
    unsafe { _mm256_castsi256_ps(_mm256_lddqu_si256(at.cast())) }
}

/// Prefetches the line [`PREFETCH_AHEAD`] past `at`.
#[inline(always)]
fn prefetch_line(at: *const i8) {
    // SAFETY: a prefetch never faults, whatever the address.
    unsafe { _mm_prefetch::<_MM_HINT_T0>(at.wrapping_add(PREFETCH_AHEAD)) };
}

/// `out[v] = rows[v] · query` for f16 rows on AVX2, eight rows per pass (they share each
/// query load and one reduction tree) with every line prefetched a page ahead: without
/// either, the one-row kernel left this scan at 0.71-0.87 of the read floor on a Zen
/// core.
///
/// # Safety
/// The CPU must have AVX2, FMA and F16C; `rows` must be f16 rows that pass
/// `FeatureRows::check`, `query` hold `rows.dim()` floats and `out` `rows.len()`
/// (`dot_rows` checks all of it).
#[target_feature(enable = "avx2,fma,f16c")]
pub unsafe fn dot_rows_one_query_f16_avx2(rows: FeatureRows<'_>, query: &[f32], out: &mut [f32]) {
    const PASS: usize = 8;
    let FeatureRows::F16 { dim, values } = rows else {
        unreachable!("f16 rows only")
    };
    let count = rows.len();
    let blocks = dim / 8;
    let (base, q) = (values.as_ptr() as *const u16, query.as_ptr());
    let mut v = 0;
    unsafe {
        while v + PASS <= count {
            // Row after row, so the pass reads one sequential stream; the eight rows'
            // vector sums meet in one reduction tree.
            let mut acc = [_mm256_setzero_ps(); PASS];
            for (r, total) in acc.iter_mut().enumerate() {
                let row = base.add((v + r) * dim);
                let mut a = [_mm256_setzero_ps(); 4];
                let mut b = 0;
                while b + 4 <= blocks {
                    // One line (64 bytes) an iteration: prefetch the line a page ahead.
                    prefetch_line(row.add(8 * b) as *const i8);
                    for (l, a) in a.iter_mut().enumerate() {
                        let h = _mm_loadu_si128(row.add(8 * (b + l)) as *const __m128i);
                        *a = _mm256_fmadd_ps(_mm256_cvtph_ps(h), load8(q.add(8 * (b + l))), *a);
                    }
                    b += 4;
                }
                while b < blocks {
                    let h = _mm_loadu_si128(row.add(8 * b) as *const __m128i);
                    a[0] = _mm256_fmadd_ps(_mm256_cvtph_ps(h), load8(q.add(8 * b)), a[0]);
                    b += 1;
                }
                *total = _mm256_add_ps(_mm256_add_ps(a[0], a[1]), _mm256_add_ps(a[2], a[3]));
            }
            let mut sums = [0f32; PASS];
            _mm256_storeu_ps(sums.as_mut_ptr(), reduce8_256(acc));
            add_tails(rows, v, blocks * 8, query, &mut sums);
            out[v..v + PASS].copy_from_slice(&sums);
            v += PASS;
        }
        for v in v..count {
            out[v] = dot_f16_avx2(&values[v * dim..(v + 1) * dim], query);
        }
    }
}

/// int8 rows against 16-bit copies of the queries on AVX2, as [`dot_rows_int8_bw`] does
/// on AVX-512: each 16 codes are widened to 16 bits (`vpmovsxbw`) and meet the query in
/// `vpmaddwd`, three instructions where converting every code to f32 takes eight; one
/// query takes eight rows per pass, prefetched a page ahead. The query is quantised as
/// the BW kernel's is ([`query_codes_i16`]).
///
/// # Safety
/// The CPU must have AVX2 and FMA; `rows` must be int8 rows that pass
/// `FeatureRows::check`, `queries` whole rows of `rows.dim()` finite floats, and `out`
/// exactly `rows.len() * queries.len() / dim` long (`dot_rows` checks the lengths).
#[target_feature(enable = "avx2,fma")]
pub unsafe fn dot_rows_int8_avx2(rows: FeatureRows<'_>, queries: &[f32], out: &mut [f32]) {
    const PASS: usize = 8;
    let FeatureRows::Int8 { dim, codes, scales } = rows else {
        unreachable!("int8 rows only")
    };
    let q = queries.len() / dim;
    let blocks = dim.div_ceil(16);
    let full = dim / 16;
    let (qcodes, qstep) = query_codes_i16(queries, dim, blocks * 16);
    // Full blocks of 16 codes load straight from the row; a last, partial block goes
    // through a zero-padded copy (AVX2 has no masked byte loads), its padding meeting
    // zero query codes. Kept out of the full blocks' loop: a copy there spilled the
    // accumulators to the stack.
    // SAFETY (both): the block lies inside the row; the copy reads only its bytes.
    let block = |row: *const i8, b: usize| unsafe {
        _mm256_cvtepi8_epi16(_mm_loadu_si128(row.add(16 * b) as *const __m128i))
    };
    let partial = |row: *const i8| unsafe {
        let mut padded = [0i8; 16];
        for (i, p) in padded.iter_mut().enumerate().take(dim - 16 * full) {
            *p = *row.add(16 * full + i);
        }
        _mm256_cvtepi8_epi16(_mm_loadu_si128(padded.as_ptr() as *const __m128i))
    };
    // `row · query` in one accumulator: a pass's eight rows are independent chains for
    // the out-of-order core to overlap, and at small D the three adds that joined four
    // accumulators were a tenth of a row's instructions.
    let dot = |row: *const i8, qrow: *const i16| unsafe {
        let mut a = _mm256_setzero_si256();
        let mut b = 0;
        while b + 4 <= full {
            // One line (64 codes) an iteration: prefetch the line a page ahead.
            prefetch_line(row.add(16 * b));
            for l in 0..4 {
                let k = _mm256_lddqu_si256(qrow.add(16 * (b + l)) as *const __m256i);
                a = _mm256_add_epi32(a, _mm256_madd_epi16(block(row, b + l), k));
            }
            b += 4;
        }
        while b < full {
            let k = _mm256_lddqu_si256(qrow.add(16 * b) as *const __m256i);
            a = _mm256_add_epi32(a, _mm256_madd_epi16(block(row, b), k));
            b += 1;
        }
        if full < blocks {
            let k = _mm256_lddqu_si256(qrow.add(16 * full) as *const __m256i);
            a = _mm256_add_epi32(a, _mm256_madd_epi16(partial(row), k));
        }
        a
    };
    let mut first = 0;
    unsafe {
        if q == 1 {
            let qrow = qcodes.as_ptr();
            let step = _mm256_set1_ps(qstep[0] / 127.0);
            while first + PASS <= out.len() {
                let pass = codes.as_ptr().add(first * dim);
                // Row after row (one sequential stream); one reduction tree.
                let mut acc = [_mm256_setzero_si256(); PASS];
                for (r, total) in acc.iter_mut().enumerate() {
                    *total = dot(pass.add(r * dim), qrow);
                }
                // Lanes below 2^24 convert exactly; beyond, within one part in 10^7.
                let sums = reduce8_256(acc.map(|a| _mm256_cvtepi32_ps(a)));
                let scaled =
                    _mm256_mul_ps(_mm256_mul_ps(sums, step), load8(scales.as_ptr().add(first)));
                _mm256_storeu_ps(out.as_mut_ptr().add(first), scaled);
                first += PASS;
            }
        }
        for (v, slot) in out.chunks_exact_mut(q).enumerate().skip(first) {
            let row = codes.as_ptr().add(v * dim);
            let step = scales[v] / 127.0;
            for (j, s) in slot.iter_mut().enumerate() {
                let acc = dot(row, qcodes.as_ptr().add(j * blocks * 16));
                *s = horizontal_sum_256(_mm256_cvtepi32_ps(acc)) * qstep[j] * step;
            }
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
                let h = _mm256_lddqu_si256(r.add(i + 16 * l) as *const __m256i);
                *a = _mm512_fmadd_ps(_mm512_cvtph_ps(h), _mm512_loadu_ps(q.add(i + 16 * l)), *a);
            }
            i += 64;
        }
        while i + 16 <= n {
            let h = _mm256_lddqu_si256(r.add(i) as *const __m256i);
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
                *a = _mm256_fmadd_ps(_mm256_cvtph_ps(h), load8(q.add(i + 8 * l)), *a);
            }
            i += 32;
        }
        while i + 8 <= n {
            let h = _mm_loadu_si128(r.add(i) as *const __m128i);
            acc[0] = _mm256_fmadd_ps(_mm256_cvtph_ps(h), load8(q.add(i)), acc[0]);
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
                *a = _mm256_fmadd_ps(f, load8(q.add(i + 8 * l)), *a);
            }
            i += 32;
        }
        while i + 8 <= n {
            let c = _mm_loadl_epi64(r.add(i) as *const __m128i);
            let f = _mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(c));
            acc[0] = _mm256_fmadd_ps(f, load8(q.add(i)), acc[0]);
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
