//! A sweep over computed scores: their range, and the best score of each block of
//! [`SCORE_BLOCK`], so that a top-k pool looks score by score only at the blocks whose
//! best reaches its bar. At D = 64 this sweep, in plain code, cost half as much as the
//! dot products themselves; the vector versions below take a few instructions per
//! sixteen scores.
//!
//! NaN is ignored everywhere: every bound is `if v > acc { v } else { acc }` (and `<`
//! for the low one), which is exactly what `maxps` / `minps` do with `v` as the first
//! operand, so each version gives the portable one's answer (up to the sign of a zero).

use super::{Isa, Unit};

/// Scores a block holds: the unit the pool takes in or skips at once.
pub const SCORE_BLOCK: usize = 64;

/// Blocks one pass hands to the caller at a time (their maxima live on the stack).
const WINDOW_BLOCKS: usize = 64;

/// The (min, max) of `scores`, NaN ignored ((inf, -inf) when none is a number), calling
/// `on_block(start, best)` for each block `scores[start..start + SCORE_BLOCK]` (the last
/// one may be shorter) in order, with the block's best (-inf when it has no number).
pub fn scan_bounds(isa: Isa, scores: &[f32], mut on_block: impl FnMut(usize, f32)) -> (f32, f32) {
    let mut maxima = [0f32; WINDOW_BLOCKS];
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for (w, window) in scores.chunks(WINDOW_BLOCKS * SCORE_BLOCK).enumerate() {
        let maxima = &mut maxima[..window.len().div_ceil(SCORE_BLOCK)];
        let (l, h) = window_bounds(isa, window, maxima);
        lo = if l < lo { l } else { lo };
        hi = if h > hi { h } else { hi };
        for (b, &best) in maxima.iter().enumerate() {
            on_block((w * WINDOW_BLOCKS + b) * SCORE_BLOCK, best);
        }
    }
    (lo, hi)
}

/// Each block's best into `maxima` (one per block), and the window's (min, max).
fn window_bounds(isa: Isa, window: &[f32], maxima: &mut [f32]) -> (f32, f32) {
    debug_assert_eq!(maxima.len(), window.len().div_ceil(SCORE_BLOCK));
    match isa.unit() {
        // SAFETY: only detection makes an `Isa`, so the CPU has what the kernel needs;
        // they read `window` through its own length and write one best per block.
        #[cfg(target_arch = "x86_64")]
        Unit::Avx512 => unsafe { x86::window_bounds_avx512(window, maxima) },
        #[cfg(target_arch = "x86_64")]
        Unit::Avx2 => unsafe { x86::window_bounds_avx2(window, maxima) },
        _ => portable_window_bounds(window, maxima),
    }
}

/// Eight lanes of compare-and-select, which the compiler vectorises on any target.
fn portable_window_bounds(window: &[f32], maxima: &mut [f32]) -> (f32, f32) {
    const LANES: usize = 8;
    let mut lo = [f32::INFINITY; LANES];
    let mut hi = [f32::NEG_INFINITY; LANES];
    for (block, slot) in window.chunks(SCORE_BLOCK).zip(maxima.iter_mut()) {
        let mut best = [f32::NEG_INFINITY; LANES];
        for_each_group_of_8(block, |group| {
            for l in 0..LANES {
                let v = group[l];
                lo[l] = if v < lo[l] { v } else { lo[l] };
                best[l] = if v > best[l] { v } else { best[l] };
            }
        });
        *slot = best
            .iter()
            .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m });
        for (h, &b) in hi.iter_mut().zip(&best) {
            *h = if b > *h { b } else { *h };
        }
    }
    (
        lo.iter()
            .fold(f32::INFINITY, |m, &v| if v < m { v } else { m }),
        hi.iter()
            .fold(f32::NEG_INFINITY, |m, &v| if v > m { v } else { m }),
    )
}

/// `visit(group)` for each eight scores of `block` in order, a short last group padded
/// with NaN, which both bounds ignore (so every score takes the one vector path).
#[inline(always)]
fn for_each_group_of_8(block: &[f32], mut visit: impl FnMut(&[f32; 8])) {
    let groups = block.chunks_exact(8);
    let rest = groups.remainder();
    for group in groups {
        visit(group.try_into().expect("chunks of eight"));
    }
    if !rest.is_empty() {
        let mut padded = [f32::NAN; 8];
        padded[..rest.len()].copy_from_slice(rest);
        visit(&padded);
    }
}

#[cfg(target_arch = "x86_64")]
mod x86 {
    use std::arch::x86_64::*;

    use super::SCORE_BLOCK;

    /// # Safety
    /// The CPU must have AVX-512F; `maxima` must hold one slot per block of `window`.
    #[target_feature(enable = "avx512f")]
    pub unsafe fn window_bounds_avx512(window: &[f32], maxima: &mut [f32]) -> (f32, f32) {
        let nan = _mm512_set1_ps(f32::NAN);
        let mut lo = _mm512_set1_ps(f32::INFINITY);
        let mut hi = _mm512_set1_ps(f32::NEG_INFINITY);
        for (block, slot) in window.chunks(SCORE_BLOCK).zip(maxima.iter_mut()) {
            let mut best = _mm512_set1_ps(f32::NEG_INFINITY);
            for group in block.chunks(16) {
                // Lanes past a short group load NaN, which both bounds ignore.
                let mask: __mmask16 = (1u32 << group.len()).wrapping_sub(1) as u16;
                // SAFETY: the mask selects only the group's own lanes.
                let v = unsafe { _mm512_mask_loadu_ps(nan, mask, group.as_ptr()) };
                lo = _mm512_min_ps(v, lo);
                best = _mm512_max_ps(v, best);
            }
            hi = _mm512_max_ps(best, hi);
            // `best` holds no NaN (each lane started at -inf and kept its second operand
            // on a NaN), so the reduction's order does not matter.
            *slot = _mm512_reduce_max_ps(best);
        }
        (_mm512_reduce_min_ps(lo), _mm512_reduce_max_ps(hi))
    }

    /// # Safety
    /// The CPU must have AVX2; `maxima` must hold one slot per block of `window`.
    #[target_feature(enable = "avx2")]
    pub unsafe fn window_bounds_avx2(window: &[f32], maxima: &mut [f32]) -> (f32, f32) {
        let mut lo = _mm256_set1_ps(f32::INFINITY);
        let mut hi = _mm256_set1_ps(f32::NEG_INFINITY);
        for (block, slot) in window.chunks(SCORE_BLOCK).zip(maxima.iter_mut()) {
            let mut best = _mm256_set1_ps(f32::NEG_INFINITY);
            super::for_each_group_of_8(block, |group| {
                // SAFETY: a group is eight floats.
                let v = unsafe { _mm256_loadu_ps(group.as_ptr()) };
                lo = _mm256_min_ps(v, lo);
                best = _mm256_max_ps(v, best);
            });
            hi = _mm256_max_ps(best, hi);
            *slot = horizontal(best, |a, b| _mm_max_ps(a, b));
        }
        let (min, max) = (|a, b| _mm_min_ps(a, b), |a, b| _mm_max_ps(a, b));
        (horizontal(lo, min), horizontal(hi, max))
    }

    /// One of eight lanes by `pick` (a min or max; the lanes hold no NaN).
    #[inline]
    #[target_feature(enable = "avx2")]
    fn horizontal(v: __m256, pick: impl Fn(__m128, __m128) -> __m128) -> f32 {
        let four = pick(_mm256_castps256_ps128(v), _mm256_extractf128_ps(v, 1));
        let two = pick(four, _mm_movehl_ps(four, four));
        _mm_cvtss_f32(pick(two, _mm_shuffle_ps(two, two, 1)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The plain answer: per block, the greatest number (or -inf), and the range.
    fn plain(scores: &[f32]) -> (Vec<f32>, f32, f32) {
        let numbers = |s: &[f32]| {
            s.iter()
                .copied()
                .filter(|v| !v.is_nan())
                .collect::<Vec<_>>()
        };
        let maxima = scores
            .chunks(SCORE_BLOCK)
            .map(|b| numbers(b).into_iter().fold(f32::NEG_INFINITY, f32::max))
            .collect();
        let all = numbers(scores);
        let lo = all.iter().copied().fold(f32::INFINITY, f32::min);
        let hi = all.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (maxima, lo, hi)
    }

    #[test]
    fn every_version_finds_each_blocks_best_and_the_range_ignoring_nan() {
        let lengths = [
            0, 1, 7, 8, 9, 15, 16, 17, 63, 64, 65, 100, 4095, 4096, 4097, 9000,
        ];
        for isa in Isa::available() {
            for &n in &lengths {
                for pattern in 0..3 {
                    let scores: Vec<f32> = (0..n)
                        .map(|i| match (pattern, i % 23) {
                            // Whole blocks of NaN, and NaN at lane edges.
                            (1, _) if (i / SCORE_BLOCK) % 3 == 1 => f32::NAN,
                            (_, 0) if pattern > 0 => f32::NAN,
                            (2, 5) => f32::INFINITY,
                            (2, 6) => f32::NEG_INFINITY,
                            _ => ((i * 7919) % 1009) as f32 / 500.0 - 1.0,
                        })
                        .collect();
                    let (want, want_lo, want_hi) = plain(&scores);
                    let mut got = Vec::new();
                    let (lo, hi) = scan_bounds(isa, &scores, |start, best| {
                        assert_eq!(start, got.len() * SCORE_BLOCK);
                        got.push(best)
                    });
                    let what = format!("{} n = {n} pattern {pattern}", isa.name());
                    assert_eq!(got, want, "{what}");
                    assert_eq!((lo, hi), (want_lo, want_hi), "{what}");
                }
            }
        }
    }
}
