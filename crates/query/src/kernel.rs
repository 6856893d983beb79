//! CPU dot-product kernels: stored feature rows (f16, or int8 with a per-voxel scale)
//! against f32 query rows.
//!
//! The instruction set is picked once at run time, so one binary runs anywhere and uses
//! the widest unit present: AVX-512F (16 lanes, `vcvtph2ps` / `vpmovsxbd` in-register
//! conversion), then AVX2 + FMA + F16C (8 lanes; eight f16 rows per pass for one query,
//! int8 rows against a 16-bit query in `vpmaddwd`), then a portable loop. Hand-written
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

/// Which vector unit a kernel runs on: every AVX-512 level shares the float kernels.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Unit {
    Portable,
    Avx2,
    Avx512,
}

/// Names a widest kernel to use (`portable`, `avx2+f16c+fma`, `avx512f`, `avx512f+bw`,
/// `avx512f+vnni`, as [`Isa::name`] gives them): with it, one machine times every kernel
/// below its own (`lesv bench`); the detected one still caps it.
pub const KERNEL_ENV: &str = "LESV_CPU_KERNEL";

/// Every level, widest first.
const LEVELS: [Level; 5] = [
    Level::Avx512Vnni,
    Level::Avx512Bw,
    Level::Avx512,
    Level::Avx2,
    Level::Portable,
];

impl Isa {
    /// The best this CPU has (detected once), or [`KERNEL_ENV`]'s kernel when it names
    /// a narrower one this CPU runs.
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            let best = Isa::widest();
            let asked = std::env::var_os(KERNEL_ENV);
            Isa::at_most(best, asked.as_deref()).unwrap_or_else(|| {
                tracing::warn!(
                    "{KERNEL_ENV}={asked:?} names no kernel this CPU runs; using {}",
                    best.name()
                );
                best
            })
        })
    }

    /// `best`, or the narrower kernel `asked` names; `None` when it names none at or
    /// below `best`.
    fn at_most(best: Isa, asked: Option<&std::ffi::OsStr>) -> Option<Isa> {
        let Some(asked) = asked else {
            return Some(best);
        };
        LEVELS
            .into_iter()
            .map(Isa)
            .filter(|isa| isa.0 as u8 <= best.0 as u8)
            .find(|isa| asked.to_str() == Some(isa.name()))
    }

    /// The widest kernel this CPU runs.
    fn widest() -> Isa {
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx512f") {
                if is_x86_feature_detected!("avx512vnni") && is_x86_feature_detected!("avx512bw") {
                    return Isa(Level::Avx512Vnni);
                }
                if is_x86_feature_detected!("avx512bw") && is_x86_feature_detected!("avx512vl") {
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
    }

    /// Every kernel this CPU can run, widest first (for tests and the benchmark).
    pub fn available() -> Vec<Isa> {
        let best = Isa::detect();
        LEVELS
            .into_iter()
            .filter(|&level| level as u8 <= best.0 as u8)
            .map(Isa)
            .collect()
    }

    /// Plain Rust, on any CPU.
    pub fn portable() -> Isa {
        Isa(Level::Portable)
    }

    /// The vector unit this level's float kernels use (the integer extensions aside).
    fn unit(self) -> Unit {
        match self.0 {
            Level::Avx512 | Level::Avx512Bw | Level::Avx512Vnni => Unit::Avx512,
            Level::Avx2 => Unit::Avx2,
            Level::Portable => Unit::Portable,
        }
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
    // The integer kernels quantise the query; one with NaN or infinity cannot be, and
    // takes the f32 kernels below, whose scores show it.
    #[cfg(target_arch = "x86_64")]
    if let FeatureRows::Int8 { .. } = rows
        && matches!(isa.0, Level::Avx512Vnni | Level::Avx512Bw | Level::Avx2)
        && queries.iter().all(|v| v.is_finite())
    {
        // SAFETY: `isa` was detected, so the CPU has what its kernel needs (AVX-512F, BW
        // and VL, and VNNI for its kernel; or AVX2 and FMA); the lengths were checked
        // above.
        unsafe {
            match isa.0 {
                Level::Avx512Vnni => x86::dot_rows_int8_vnni(rows, queries, out),
                Level::Avx512Bw => x86::dot_rows_int8_bw(rows, queries, out),
                _ => x86::dot_rows_int8_avx2(rows, queries, out),
            }
        };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if let FeatureRows::F16 { .. } = rows
        && isa.0 == Level::Avx2
        && q == 1
    {
        // SAFETY: `isa` was detected, so the CPU has AVX2, FMA and F16C; lengths checked
        // above.
        unsafe { x86::dot_rows_one_query_f16_avx2(rows, queries, out) };
        return;
    }
    #[cfg(target_arch = "x86_64")]
    if isa.unit() == Unit::Avx512 && q == 1 && dim < 256 {
        // One query (the common case): eight rows at a time share each query load and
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
    match isa.unit() {
        // SAFETY: only detection makes an `Isa`, so the CPU has the features; the kernels
        // read min(row, query) lanes.
        #[cfg(target_arch = "x86_64")]
        Unit::Avx512 => unsafe { x86::dot_f16_avx512(row, query) },
        #[cfg(target_arch = "x86_64")]
        Unit::Avx2 => unsafe { x86::dot_f16_avx2(row, query) },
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
    match isa.unit() {
        // SAFETY: as in `dot_f16`.
        #[cfg(target_arch = "x86_64")]
        Unit::Avx512 => unsafe { x86::dot_i8_avx512(row, query) },
        #[cfg(target_arch = "x86_64")]
        Unit::Avx2 => unsafe { x86::dot_i8_avx2(row, query) },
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

mod bounds;
#[cfg(target_arch = "x86_64")]
mod x86;

pub use bounds::{SCORE_BLOCK, scan_bounds};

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
            Level::Avx512Bw | Level::Avx2 => x86::int8_bw_query_steps(row.len()) as f32,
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
            for (count, width) in [
                (1, 16),
                (3, 17),
                (4, 64),
                (9, 7),
                (10, 40),
                (13, 256),
                (6, 1152),
                (17, 1152),
                // Whole passes of rows whose last block is a part one.
                (11, 300),
                (9, 130),
                // Several whole passes of the one-query kernels and a part one.
                (53, 64),
                (37, 17),
                (40, 48),
            ] {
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
    fn a_query_that_is_not_finite_scores_nan_on_every_kernel() {
        let (dim, count) = (64, 9);
        let codes: Vec<i8> = (0..dim * count).map(|i| (i % 21) as i8 - 10).collect();
        let scales = vec![0.5f32; count];
        let values: Vec<f16> = (0..dim * count).map(|i| f16::from_f32(i as f32)).collect();
        for bad in [f32::NAN, f32::INFINITY] {
            let mut query = vec![0.1f32; dim];
            query[5] = bad;
            for isa in Isa::available() {
                for rows in [
                    FeatureRows::Int8 {
                        dim,
                        codes: &codes,
                        scales: &scales,
                    },
                    FeatureRows::F16 {
                        dim,
                        values: &values,
                    },
                ] {
                    let mut out = vec![0f32; count];
                    dot_rows(isa, rows, &query, &mut out);
                    // NaN or +-inf (a zero code at the bad lane gives NaN too).
                    assert!(
                        out.iter().all(|s| !s.is_finite()),
                        "{} {:?} with {bad}: {out:?}",
                        isa.name(),
                        rows.encoding()
                    );
                }
            }
        }
    }

    #[test]
    fn the_kernel_variable_picks_a_narrower_kernel_never_a_wider_one() {
        let vnni = Isa(Level::Avx512Vnni);
        let at_most = |best, asked: &str| Isa::at_most(best, Some(std::ffi::OsStr::new(asked)));
        assert_eq!(Isa::at_most(vnni, None), Some(vnni));
        for level in LEVELS {
            assert_eq!(at_most(vnni, Isa(level).name()), Some(Isa(level)));
        }
        assert_eq!(
            at_most(Isa(Level::Avx2), "avx2+f16c+fma"),
            Some(Isa(Level::Avx2))
        );
        assert_eq!(at_most(Isa(Level::Avx2), "avx512f"), None);
        assert_eq!(at_most(vnni, "AVX2"), None);
        assert_eq!(at_most(vnni, ""), None);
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
