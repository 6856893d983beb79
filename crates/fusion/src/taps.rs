//! Edge-aware feature taps. A voxel's feature is the bilinear blend of the four feature
//! cells around its pixel; at a depth edge some of those cells show another surface (the
//! wall behind a chair leg, the table under a bottle), and blending them in bleeds that
//! surface's feature onto the voxel. Each cell's depth range (the least and greatest
//! depth of the pixels it covers) says whether the cell can show the voxel's surface at
//! all: a tap whose range lies more than `beta` from the voxel's depth `z` is weighted
//! down by `exp(-gap^2 / (2 beta^2))` and the four taps renormalised. A cell that sees
//! the voxel's surface anywhere keeps its full weight, so mixed cells (all a ViT patch
//! can offer) stay, and the cell under the voxel's own pixel always agrees when its
//! depth does. The GPU kernel (`shaders/fuse.wgsl`) does the same arithmetic.

use half::f16;
use lesv_scene::{BilinearTaps, DepthMap, FeatureMap};

/// Each feature cell's depth range, `(min, max)` over the valid depth pixels it covers
/// (`(+inf, -inf)` for a cell without any: no evidence, so its taps keep their weight).
#[derive(Clone, Debug, Default)]
pub struct CellDepths {
    pub width: usize,
    pub height: usize,
    /// `(min, max)` per cell, row-major.
    pub ranges: Vec<[f32; 2]>,
}

impl CellDepths {
    /// The ranges of the cells of a `map_w x map_h` feature map over `depth` (both cover
    /// the whole image, so a depth pixel's cell is found by proportion).
    pub fn new(depth: &DepthMap, map_w: usize, map_h: usize) -> CellDepths {
        let mut ranges = vec![[f32::INFINITY, f32::NEG_INFINITY]; map_w * map_h];
        let (dw, dh) = (depth.width as usize, depth.height as usize);
        // Each depth column's cell column once, not a division per pixel.
        let cols: Vec<usize> = (0..dw)
            .map(|x| (x * map_w / dw.max(1)).min(map_w.saturating_sub(1)))
            .collect();
        for y in 0..dh {
            let row = (y * map_h / dh.max(1)).min(map_h.saturating_sub(1));
            let values = &depth.data[y * dw..(y + 1) * dw];
            for (&d, &col) in values.iter().zip(&cols) {
                if !d.is_finite() {
                    continue;
                }
                let r = &mut ranges[row * map_w + col];
                r[0] = r[0].min(d);
                r[1] = r[1].max(d);
            }
        }
        CellDepths {
            width: map_w,
            height: map_h,
            ranges,
        }
    }

    /// How far (metres) depth `z` lies outside cell `(row, col)`'s range once the view's
    /// depth is scaled by `scale`; 0 inside it or for a cell without depth.
    #[inline]
    fn gap(&self, row: usize, col: usize, z: f32, scale: f32) -> f32 {
        let [lo, hi] = self.ranges[row * self.width + col];
        if lo > hi {
            return 0.0;
        }
        (lo * scale - z).max(z - hi * scale).max(0.0)
    }
}

/// Tap weights below this sum mean every tap disagrees (a surface thinner than the
/// depth map resolves): the plain bilinear weights are used instead of dividing by ~0.
pub const MIN_TAP_WEIGHT: f32 = 1e-3;

/// The bilinear taps of image pixel `(u, v)` ([`FeatureMap::bilinear_taps`]). With
/// `edge` = `Some((cells, z, scale, inv_two_beta_sq))`, each weight is multiplied by its
/// cell's depth agreement with `z` and the four renormalised (see the module's comment).
#[inline]
pub fn taps<T>(
    map: &FeatureMap<T>,
    u: f64,
    v: f64,
    image_w: u32,
    image_h: u32,
    edge: Option<(&CellDepths, f32, f32, f32)>,
) -> BilinearTaps {
    let mut taps = map.bilinear_taps(u, v, image_w, image_h);
    if let Some((depths, z, scale, inv_two_beta_sq)) = edge {
        let mut agreed = taps.weights;
        for (w, &(r, c)) in agreed.iter_mut().zip(&taps.cells) {
            let gap = depths.gap(r, c, z, scale);
            if gap > 0.0 {
                *w *= (-gap * gap * inv_two_beta_sq).exp();
            }
        }
        let sum: f32 = agreed.iter().sum();
        if sum >= MIN_TAP_WEIGHT {
            taps.weights = agreed.map(|w| w / sum);
        }
    }
    taps
}

/// `out += weight * (the taps' blend of their cells)`: [`FeatureMap::add_taps`] on the
/// f16 map, sampled in place: with AVX2 + FMA + F16C when the CPU has them, eight f16
/// lanes widened and fused at a time (the build's `x86-64-v2` target has none of the
/// three; `.cargo/config.toml`). The fusion step's inner loop: four feature rows into
/// one voxel's sums per sample. Both paths widen each value exactly; they differ only
/// by FMA's rounding.
///
/// With AVX-512 (a core with whole 512-bit units: AMD Zen 5, Intel since Skylake-SP),
/// sixteen lanes at a time, each lane doing the same fused operations in the same order
/// as the eight-lane path's, so the sums are the same bits.
#[inline]
pub fn add_taps(map: &FeatureMap<f16>, taps: BilinearTaps, weight: f32, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if let Some(unit) = blend_unit() {
        let rows = taps.cells.map(|(r, c)| map.cell(r, c));
        let weights = taps.weights.map(|w| w * weight);
        // SAFETY: `blend_unit` found what each kernel needs on this CPU; the rows and
        // `out` are slices, read and written within their lengths.
        unsafe {
            match unit {
                BlendUnit::Avx512 => blend_f16_avx512(weights, rows, out),
                BlendUnit::Avx2 => blend_f16_avx2(weights, rows, out),
            }
        };
        return;
    }
    map.add_taps(taps, weight, out);
}

/// The vector blend this CPU runs, if any.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
enum BlendUnit {
    Avx512,
    Avx2,
}

/// Detected once: the blend runs for every sample of a fusion.
#[cfg(target_arch = "x86_64")]
fn blend_unit() -> Option<BlendUnit> {
    static UNIT: std::sync::OnceLock<Option<BlendUnit>> = std::sync::OnceLock::new();
    *UNIT.get_or_init(|| {
        let avx2 = std::is_x86_feature_detected!("avx2")
            && std::is_x86_feature_detected!("fma")
            && std::is_x86_feature_detected!("f16c");
        if avx2 && std::is_x86_feature_detected!("avx512f") {
            Some(BlendUnit::Avx512)
        } else {
            avx2.then_some(BlendUnit::Avx2)
        }
    })
}

/// [`blend_f16_avx2`] sixteen lanes at a time, the last eight-lane block and the scalar
/// rest through it (the same operations per element as it does alone).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f,avx2,fma,f16c")]
unsafe fn blend_f16_avx512(weights: [f32; 4], rows: [&[f16]; 4], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = rows.iter().map(|r| r.len()).fold(out.len(), usize::min);
    let w = weights.map(|w| _mm512_set1_ps(w));
    let mut i = 0;
    while i + 16 <= n {
        // SAFETY: i + 16 <= n, which no slice is shorter than; sixteen f16 are 32 bytes
        // (`vlddqu`: the build's tuning would split a plain unaligned 256-bit load).
        unsafe {
            let mut acc = _mm512_loadu_ps(out.as_ptr().add(i));
            for t in 0..4 {
                let row = _mm256_lddqu_si256(rows[t].as_ptr().add(i).cast());
                acc = _mm512_fmadd_ps(w[t], _mm512_cvtph_ps(row), acc);
            }
            _mm512_storeu_ps(out.as_mut_ptr().add(i), acc);
        }
        i += 16;
    }
    if i < n {
        // SAFETY: the CPU has what the AVX2 kernel needs (enabled above); the slices
        // from `i` are within their lengths.
        unsafe { blend_f16_avx2(weights, rows.map(|r| &r[i..]), &mut out[i..]) };
    }
}

/// `out[i] += sum_t weights[t] * rows[t][i]` over `min` of the lengths.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma,f16c")]
unsafe fn blend_f16_avx2(weights: [f32; 4], rows: [&[f16]; 4], out: &mut [f32]) {
    use std::arch::x86_64::*;
    let n = rows.iter().map(|r| r.len()).fold(out.len(), usize::min);
    let w = weights.map(|w| _mm256_set1_ps(w));
    let mut i = 0;
    while i + 8 <= n {
        // SAFETY: i + 8 <= n, which no slice is shorter than; eight f16 are 16 bytes.
        unsafe {
            let mut acc = _mm256_loadu_ps(out.as_ptr().add(i));
            for t in 0..4 {
                let row = _mm_loadu_si128(rows[t].as_ptr().add(i).cast());
                acc = _mm256_fmadd_ps(w[t], _mm256_cvtph_ps(row), acc);
            }
            _mm256_storeu_ps(out.as_mut_ptr().add(i), acc);
        }
        i += 8;
    }
    for j in i..n {
        out[j] += (0..4)
            .map(|t| weights[t] * rows[t][j].to_f32())
            .sum::<f32>();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A 2-cell-wide map over an 8 x 4 image: the left cell shows a near surface (1 m),
    /// the right one a far wall (3 m).
    fn edge_scene() -> (FeatureMap, CellDepths) {
        let map = FeatureMap {
            width: 2,
            height: 1,
            dim: 2,
            data: vec![1.0, 0.0, 0.0, 1.0],
        };
        let depth = DepthMap {
            width: 8,
            height: 4,
            data: (0..32).map(|i| if i % 8 < 4 { 1.0 } else { 3.0 }).collect(),
        };
        let cells = CellDepths::new(&depth, 2, 1);
        (map, cells)
    }

    #[test]
    fn the_simd_blend_equals_the_plain_one_at_every_width() {
        for dim in [1, 7, 8, 15, 16, 17, 24, 31, 64, 67, 256] {
            let map = FeatureMap {
                width: 3,
                height: 2,
                dim,
                data: (0..6 * dim)
                    .map(|i| f16::from_f32(((i * 37 % 101) as f32 - 50.0) / 17.0))
                    .collect(),
            };
            let taps = map.bilinear_taps(5.0, 3.0, 12, 8);
            let (mut plain, mut fast) = (vec![0.5; dim], vec![0.5; dim]);
            map.add_taps(taps, 0.7, &mut plain);
            add_taps(&map, taps, 0.7, &mut fast);
            // The sixteen-lane kernel gives the eight-lane one's bits, tails included.
            #[cfg(target_arch = "x86_64")]
            if let Some(BlendUnit::Avx512) = blend_unit() {
                let rows = taps.cells.map(|(r, c)| map.cell(r, c));
                let weights = taps.weights.map(|w| w * 0.7);
                let (mut eight, mut sixteen) = (vec![0.5; dim], vec![0.5; dim]);
                // SAFETY: `blend_unit` found AVX-512F, AVX2, FMA and F16C.
                unsafe {
                    blend_f16_avx2(weights, rows, &mut eight);
                    blend_f16_avx512(weights, rows, &mut sixteen);
                }
                assert_eq!(
                    eight.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    sixteen.iter().map(|v| v.to_bits()).collect::<Vec<_>>(),
                    "D = {dim}"
                );
            }
            for (a, b) in plain.iter().zip(&fast) {
                assert!(
                    (a - b).abs() <= 1e-5 * a.abs().max(1.0),
                    "D = {dim}: {a} vs {b}"
                );
            }
        }
    }

    #[test]
    fn a_tap_across_a_depth_edge_is_dropped_and_the_rest_renormalised() {
        let (map, cells) = edge_scene();
        assert_eq!(cells.ranges, vec![[1.0, 1.0], [3.0, 3.0]]);
        // Halfway between the cell centres: plain bilinear mixes the two halves.
        let mut plain = [0.0; 2];
        map.add_taps(taps(&map, 4.0, 2.0, 8, 4, None), 1.0, &mut plain);
        assert!((plain[0] - 0.5).abs() < 1e-6 && (plain[1] - 0.5).abs() < 1e-6);
        // A voxel at 1 m takes the near cell alone, one at 3 m the wall alone.
        let beta = 0.05f32;
        let inv = 1.0 / (2.0 * beta * beta);
        for (z, want) in [(1.0, [1.0, 0.0]), (3.0, [0.0, 1.0])] {
            let mut out = [0.0; 2];
            let t = taps(&map, 4.0, 2.0, 8, 4, Some((&cells, z, 1.0, inv)));
            map.add_taps(t, 1.0, &mut out);
            assert!(
                (out[0] - want[0]).abs() < 1e-6 && (out[1] - want[1]).abs() < 1e-6,
                "{z}: {out:?}"
            );
        }
        // A view whose depth reads 3 % short, corrected by its scale, agrees the same.
        let short = DepthMap {
            width: 8,
            height: 4,
            data: (0..32)
                .map(|i| if i % 8 < 4 { 1.0 / 1.03 } else { 3.0 / 1.03 })
                .collect(),
        };
        let cells = CellDepths::new(&short, 2, 1);
        let w = taps(&map, 4.0, 2.0, 8, 4, Some((&cells, 3.0, 1.03, inv))).weights;
        assert!(w[0] < 1e-6 && (w[1] - 1.0).abs() < 1e-6, "{w:?}");
    }

    #[test]
    fn when_every_tap_disagrees_the_plain_blend_is_kept() {
        let (map, cells) = edge_scene();
        let inv = 1.0 / (2.0 * 0.05f32 * 0.05);
        // 2 m: neither the near cell nor the wall.
        let agreed = taps(&map, 4.0, 2.0, 8, 4, Some((&cells, 2.0, 1.0, inv)));
        let plain = taps(&map, 4.0, 2.0, 8, 4, None);
        assert_eq!(agreed, plain);
        // And a cell without depth keeps its weight: nothing says it shows another surface.
        let hole = DepthMap {
            width: 8,
            height: 4,
            data: (0..32)
                .map(|i| if i % 8 < 4 { 1.0 } else { f32::NAN })
                .collect(),
        };
        let cells = CellDepths::new(&hole, 2, 1);
        let w = taps(&map, 4.0, 2.0, 8, 4, Some((&cells, 1.0, 1.0, inv))).weights;
        assert!(
            (w[0] - 0.5).abs() < 1e-6 && (w[1] - 0.5).abs() < 1e-6,
            "{w:?}"
        );
    }
}
