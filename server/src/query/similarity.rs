//! Similarity scans and masks: the cosine of one query embedding with every voxel feature,
//! optionally min-max normalised over the scene or turned into LERF relevancy against
//! canonical negatives, then a selection (all, top k, or a score floor).
//!
//! The scan is one pass over the memory-mapped f16 feature columns, in parallel chunks,
//! checking the request's budget (cancellation, deadline) between chunks.

use half::f16;
use half::slice::HalfFloatSliceExt;
use rayon::prelude::*;

use super::{Budget, QueryError, SceneIndex};

/// LERF's canonical negatives.
pub const DEFAULT_NEGATIVES: [&str; 4] = ["object", "things", "stuff", "texture"];
/// LERF's softmax temperature for relevancy.
pub const RELEVANCY_TEMPERATURE: f32 = 10.0;
/// Voxels per parallel work item (and per budget check).
const SCAN_CHUNK: usize = 8192;

/// How raw cosines become scores.
#[derive(Clone, Debug)]
pub enum ScoreMode {
    /// Cosine in [-1, 1].
    Cosine,
    /// `(cos - min) / (max - min)` over the scene's voxels, in [0, 1] (the 3D protocol of
    /// the LESV paper). A scene whose scores are all equal maps to 0.
    Normalized,
    /// LERF relevancy in [0, 1]: `min_j softmax(T * [cos_q, cos_nj])[0]` over the negative
    /// embeddings `n_j` (unit rows, same width as the query).
    Relevancy { negatives: Vec<Vec<f32>> },
}

impl ScoreMode {
    pub fn name(&self) -> &'static str {
        match self {
            ScoreMode::Cosine => "cosine",
            ScoreMode::Normalized => "normalized",
            ScoreMode::Relevancy { .. } => "relevancy",
        }
    }

    /// The range scores of this mode live in, for threshold checks.
    pub fn range(&self) -> (f32, f32) {
        match self {
            ScoreMode::Cosine => (-1.0, 1.0),
            _ => (0.0, 1.0),
        }
    }
}

/// The mask threshold used when a request gives none. Relevancy 0.5 is LERF's natural
/// cut (the voxel is closer to the query than to every canonical negative). Normalized
/// 0.7 keeps the top 30% of the scene's score range: on the synthetic room with the tiny
/// tower it gave point IoU 0.64-0.93 on the large classes where 0.5 let a neighbouring
/// class in (cabinet 0.12). Cosine 0.5 suits unit embeddings of a well-separated space
/// only; SigLIP's text-image cosines are far lower, so give a threshold there.
pub fn default_mask_threshold(mode: &ScoreMode) -> f32 {
    match mode {
        ScoreMode::Relevancy { .. } => 0.5,
        ScoreMode::Normalized => 0.7,
        ScoreMode::Cosine => 0.5,
    }
}

/// Which voxels a similarity request returns.
#[derive(Clone, Copy, Debug)]
pub enum Selection {
    All,
    /// The `k` best, best first.
    TopK(usize),
    /// Every voxel scoring at least this, in volume order.
    MinScore(f32),
}

/// Most voxels a top-k request may ask for (the whole scene is `Selection::All`).
pub const MAX_TOP_K: usize = 10_000_000;

/// Checks a query embedding against the scene and returns it unit length.
pub fn unit_query(
    index: &SceneIndex,
    embedding: &[f32],
    what: &str,
) -> Result<Vec<f32>, QueryError> {
    let dim = index.volume().feature_dim();
    if embedding.is_empty() {
        return Err(QueryError::InvalidArgument(format!("the {what} is empty")));
    }
    if embedding.len() != dim {
        return Err(QueryError::InvalidArgument(format!(
            "the {what} has {} dimensions but scene {} has {dim}-dimensional features",
            embedding.len(),
            index.volume().scene_id()
        )));
    }
    if embedding.iter().any(|v| !v.is_finite()) {
        return Err(QueryError::InvalidArgument(format!(
            "the {what} holds NaN or infinite values"
        )));
    }
    let norm = embedding.iter().map(|v| v * v).sum::<f32>().sqrt();
    if norm < 1e-12 {
        return Err(QueryError::InvalidArgument(format!(
            "the {what} is all zeros"
        )));
    }
    Ok(embedding.iter().map(|v| v / norm).collect())
}

/// Dot product of an f16 feature row with an f32 query. On x86-64 with AVX2, FMA and F16C
/// (checked once at run time, so one binary runs everywhere) a fused kernel converts and
/// multiplies eight lanes per instruction; elsewhere `half` converts into `scratch`
/// and a portable loop with eight accumulators does the rest.
#[inline]
fn dot(row: &[f16], query: &[f32], scratch: &mut [f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    {
        if simd::available() {
            // SAFETY: the CPU has the features `dot_avx2` is compiled for (checked above).
            return unsafe { simd::dot_avx2(row, query) };
        }
    }
    row.convert_to_f32_slice(scratch);
    let mut acc = [0f32; 8];
    for (a, b) in scratch.chunks_exact(8).zip(query.chunks_exact(8)) {
        for l in 0..8 {
            acc[l] += a[l] * b[l];
        }
    }
    let tail = scratch.len() / 8 * 8;
    let mut sum: f32 = acc.iter().sum();
    for i in tail..scratch.len() {
        sum += scratch[i] * query[i];
    }
    sum
}

/// Hand-written because no maintained crate offers a fused f16 x f32 dot product with
/// run-time dispatch; `half` converts slices but leaves the multiply to a second pass.
#[cfg(target_arch = "x86_64")]
mod simd {
    use std::arch::x86_64::*;
    use std::sync::OnceLock;

    use half::f16;

    pub fn available() -> bool {
        static AVAILABLE: OnceLock<bool> = OnceLock::new();
        *AVAILABLE.get_or_init(|| {
            is_x86_feature_detected!("avx2")
                && is_x86_feature_detected!("fma")
                && is_x86_feature_detected!("f16c")
        })
    }

    #[target_feature(enable = "avx2,fma,f16c")]
    pub unsafe fn dot_avx2(row: &[f16], query: &[f32]) -> f32 {
        let n = row.len().min(query.len());
        let (r, q) = (row.as_ptr() as *const u16, query.as_ptr());
        let mut acc = [_mm256_setzero_ps(); 4];
        let mut i = 0;
        // SAFETY: every load reads lanes i..i+8 (or i..i+32) with i + width <= n.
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
            let lanes: [f32; 8] = std::mem::transmute(sum);
            let mut total: f32 = lanes.iter().sum();
            while i < n {
                total += row[i].to_f32() * query[i];
                i += 1;
            }
            total
        }
    }
}

/// Cosines of `queries` (unit rows) with every voxel, `queries.len()` scores per voxel,
/// voxel-major, in volume order.
pub fn cosines(
    index: &SceneIndex,
    queries: &[Vec<f32>],
    budget: &Budget,
) -> Result<Vec<f32>, QueryError> {
    let dim = index.volume().feature_dim();
    let q = queries.len();
    let mut scores = vec![0f32; index.volume().voxel_count() * q];
    let mut offset = 0;
    for shard in index.volume().shards() {
        let n = shard.len();
        let features = shard.features();
        let out = &mut scores[offset * q..(offset + n) * q];
        out.par_chunks_mut(SCAN_CHUNK * q)
            .enumerate()
            .try_for_each(|(c, out)| {
                budget.check()?;
                let mut scratch = vec![0f32; dim];
                let first = c * SCAN_CHUNK;
                for (v, slot) in out.chunks_exact_mut(q).enumerate() {
                    let row = &features[(first + v) * dim..][..dim];
                    for (s, query) in slot.iter_mut().zip(queries) {
                        *s = dot(row, query, &mut scratch);
                    }
                }
                Ok(())
            })?;
        offset += n;
    }
    Ok(scores)
}

/// Per-voxel scores of one unit query in `mode`, in volume order.
pub fn scores(
    index: &SceneIndex,
    query: &[f32],
    mode: &ScoreMode,
    budget: &Budget,
) -> Result<Vec<f32>, QueryError> {
    match mode {
        ScoreMode::Cosine => cosines(index, &[query.to_vec()], budget),
        ScoreMode::Normalized => {
            let mut s = cosines(index, &[query.to_vec()], budget)?;
            let (lo, hi) = s
                .iter()
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
                    (lo.min(v), hi.max(v))
                });
            let span = hi - lo;
            s.par_iter_mut()
                .for_each(|v| *v = if span > 0.0 { (*v - lo) / span } else { 0.0 });
            Ok(s)
        }
        ScoreMode::Relevancy { negatives } => {
            if negatives.is_empty() {
                return Err(QueryError::InvalidArgument(
                    "relevancy needs at least one negative".into(),
                ));
            }
            let mut all = Vec::with_capacity(negatives.len() + 1);
            all.push(query.to_vec());
            all.extend(negatives.iter().cloned());
            let stride = all.len();
            let cos = cosines(index, &all, budget)?;
            Ok(cos
                .par_chunks_exact(stride)
                .map(|c| {
                    c[1..]
                        .iter()
                        .map(|&n| 1.0 / (1.0 + (RELEVANCY_TEMPERATURE * (n - c[0])).exp()))
                        .fold(f32::INFINITY, f32::min)
                })
                .collect())
        }
    }
}

/// Global voxel indices chosen by `selection`: best first for top k, volume order
/// otherwise.
pub fn select(scores: &[f32], selection: Selection) -> Vec<usize> {
    match selection {
        Selection::All => (0..scores.len()).collect(),
        Selection::MinScore(floor) => (0..scores.len()).filter(|&i| scores[i] >= floor).collect(),
        Selection::TopK(k) => {
            let mut order: Vec<usize> = (0..scores.len()).collect();
            let by_score = |a: &usize, b: &usize| scores[*b].total_cmp(&scores[*a]).then(a.cmp(b));
            if k < order.len() {
                order.select_nth_unstable_by(k, by_score);
                order.truncate(k);
            }
            order.par_sort_unstable_by(by_score);
            order
        }
    }
}

/// Keys, centres and edge lengths of the voxels `globals` (volume-order indices).
pub fn voxel_rows(index: &SceneIndex, globals: &[usize]) -> (Vec<u64>, Vec<[f32; 3]>, Vec<f32>) {
    let root = index.volume().root_cube();
    let mut keys = Vec::with_capacity(globals.len());
    let mut centres = Vec::with_capacity(globals.len());
    let mut sizes = Vec::with_capacity(globals.len());
    for &g in globals {
        let key = index.key(g);
        keys.push(key.encode());
        centres.push(root.centre_f32(key).to_array());
        sizes.push(root.voxel_size(key.level) as f32);
    }
    (keys, centres, sizes)
}

/// Summary of a mask.
#[derive(Clone, Debug, PartialEq)]
pub struct MaskStats {
    pub count: usize,
    /// Min and max corner over the selected voxels' cubes (zeros when empty).
    pub bounds: [[f32; 3]; 2],
    pub min_score: f32,
    pub max_score: f32,
    pub mean_score: f32,
    /// Scene-wide score range, so a client can judge its threshold.
    pub scene_min_score: f32,
    pub scene_max_score: f32,
}

/// The statistics of a selection of voxels.
pub fn mask_stats(index: &SceneIndex, scores: &[f32], selected: &[usize]) -> MaskStats {
    let root = index.volume().root_cube();
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    let (mut min, mut max, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0f64);
    for &g in selected {
        let key = index.key(g);
        let c = root.centre_f32(key).to_array();
        let half = root.voxel_size(key.level) as f32 / 2.0;
        for a in 0..3 {
            lo[a] = lo[a].min(c[a] - half);
            hi[a] = hi[a].max(c[a] + half);
        }
        min = min.min(scores[g]);
        max = max.max(scores[g]);
        sum += scores[g] as f64;
    }
    let (scene_min, scene_max) = scores
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &v| {
            (lo.min(v), hi.max(v))
        });
    let finite_or_zero = |v: f32| if v.is_finite() { v } else { 0.0 };
    MaskStats {
        count: selected.len(),
        bounds: if selected.is_empty() {
            [[0.0; 3]; 2]
        } else {
            [lo, hi]
        },
        min_score: finite_or_zero(min),
        max_score: finite_or_zero(max),
        mean_score: if selected.is_empty() {
            0.0
        } else {
            (sum / selected.len() as f64) as f32
        },
        scene_min_score: finite_or_zero(scene_min),
        scene_max_score: finite_or_zero(scene_max),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::volume::{Volume, write_random_volume};

    fn index(voxels: usize, dim: usize) -> (tempfile::TempDir, SceneIndex) {
        let dir = tempfile::tempdir().unwrap();
        write_random_volume(dir.path(), "v", voxels, dim, 700, 5).unwrap();
        let index = SceneIndex::build(Volume::open(&dir.path().join("v")).unwrap());
        (dir, index)
    }

    fn feature(index: &SceneIndex, g: usize) -> Vec<f32> {
        index.feature(g).iter().map(|v| v.to_f32()).collect()
    }

    #[test]
    fn cosine_matches_a_plain_dot_product_and_top1_is_the_voxel_itself() {
        let (_d, index) = index(3000, 19); // odd width exercises the scalar tail
        let target = 2222;
        let query = unit_query(&index, &feature(&index, target), "query").unwrap();
        let s = scores(&index, &query, &ScoreMode::Cosine, &Budget::unlimited()).unwrap();
        assert_eq!(s.len(), 3000);
        for g in [0, 1, 699, 700, 2999] {
            let want: f32 = feature(&index, g)
                .iter()
                .zip(&query)
                .map(|(a, b)| a * b)
                .sum();
            assert!((s[g] - want).abs() < 1e-5, "voxel {g}: {} vs {want}", s[g]);
        }
        assert_eq!(select(&s, Selection::TopK(1)), vec![target]);
        let top = select(&s, Selection::TopK(50));
        assert_eq!(top.len(), 50);
        assert!(top.windows(2).all(|w| s[w[0]] >= s[w[1]]));
        let floor = s[top[49]];
        let above = select(&s, Selection::MinScore(floor));
        assert!(above.len() >= 50 && above.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(select(&s, Selection::TopK(10_000)).len(), 3000);
    }

    #[test]
    fn the_simd_kernel_matches_the_portable_one_for_every_width() {
        let mut scratch = vec![0f32; 300];
        for width in [1, 7, 8, 9, 31, 32, 33, 64, 255, 256, 300] {
            let row: Vec<f16> = (0..width)
                .map(|i| f16::from_f32(((i * 37) % 11) as f32 / 7.0 - 0.7))
                .collect();
            let q: Vec<f32> = (0..width)
                .map(|i| ((i * 13) % 5) as f32 / 3.0 - 0.6)
                .collect();
            let want: f32 = row.iter().zip(&q).map(|(a, b)| a.to_f32() * b).sum();
            let got = dot(&row, &q, &mut scratch[..width]);
            assert!(
                (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                "width {width}: {got} vs {want}"
            );
        }
    }

    #[test]
    fn normalized_spans_zero_to_one_and_keeps_the_order() {
        let (_d, index) = index(1500, 8);
        let query = unit_query(&index, &feature(&index, 3), "query").unwrap();
        let c = scores(&index, &query, &ScoreMode::Cosine, &Budget::unlimited()).unwrap();
        let n = scores(&index, &query, &ScoreMode::Normalized, &Budget::unlimited()).unwrap();
        let (lo, hi) = n
            .iter()
            .fold((1f32, 0f32), |(lo, hi), &v| (lo.min(v), hi.max(v)));
        assert!(lo.abs() < 1e-6 && (hi - 1.0).abs() < 1e-6);
        assert_eq!(
            select(&c, Selection::TopK(20)),
            select(&n, Selection::TopK(20))
        );
    }

    #[test]
    fn relevancy_is_the_worst_pairwise_softmax() {
        let (_d, index) = index(800, 4);
        let query = unit_query(&index, &[1.0, 0.0, 0.0, 0.0], "query").unwrap();
        let negatives = vec![vec![0.0, 1.0, 0.0, 0.0], vec![0.0, 0.0, 1.0, 0.0]];
        let c = cosines(
            &index,
            &[query.clone(), negatives[0].clone(), negatives[1].clone()],
            &Budget::unlimited(),
        )
        .unwrap();
        let r = scores(
            &index,
            &query,
            &ScoreMode::Relevancy { negatives },
            &Budget::unlimited(),
        )
        .unwrap();
        for g in [0, 100, 799] {
            let (cq, n1, n2) = (c[g * 3], c[g * 3 + 1], c[g * 3 + 2]);
            let softmax = |n: f32| (10.0 * cq).exp() / ((10.0 * cq).exp() + (10.0 * n).exp());
            let want = softmax(n1).min(softmax(n2));
            assert!((r[g] - want).abs() < 1e-5, "{} vs {want}", r[g]);
        }
    }

    #[test]
    fn bad_queries_and_spent_budgets_are_errors() {
        let (_d, index) = index(100, 4);
        assert!(
            unit_query(&index, &[1.0, 0.0], "query")
                .unwrap_err()
                .to_string()
                .contains("2 dimensions")
        );
        assert!(
            unit_query(&index, &[f32::NAN, 0.0, 0.0, 1.0], "query")
                .unwrap_err()
                .to_string()
                .contains("NaN")
        );
        assert!(
            unit_query(&index, &[0.0; 4], "query")
                .unwrap_err()
                .to_string()
                .contains("zeros")
        );
        assert!(
            unit_query(&index, &[], "query")
                .unwrap_err()
                .to_string()
                .contains("empty")
        );
        let budget = Budget::unlimited();
        budget.cancel();
        let q = unit_query(&index, &[1.0, 0.0, 0.0, 0.0], "query").unwrap();
        assert!(matches!(
            scores(&index, &q, &ScoreMode::Cosine, &budget),
            Err(QueryError::Cancelled)
        ));
        let late = Budget::with_deadline(Some(
            std::time::Instant::now() - std::time::Duration::from_millis(1),
        ));
        assert!(matches!(
            scores(&index, &q, &ScoreMode::Cosine, &late),
            Err(QueryError::DeadlineExceeded)
        ));
    }

    #[test]
    fn mask_stats_cover_the_selected_cubes() {
        let (_d, index) = index(500, 4);
        let q = unit_query(&index, &[1.0, 0.0, 0.0, 0.0], "query").unwrap();
        let s = scores(&index, &q, &ScoreMode::Cosine, &Budget::unlimited()).unwrap();
        let sel = select(&s, Selection::MinScore(0.5));
        let stats = mask_stats(&index, &s, &sel);
        assert_eq!(stats.count, sel.len());
        assert!(stats.min_score >= 0.5 && stats.max_score <= 1.0 + 1e-6);
        let root = index.volume().root_cube();
        for &g in &sel {
            let c = root.centre_f32(index.key(g)).to_array();
            for (a, v) in c.iter().enumerate() {
                assert!(stats.bounds[0][a] < *v && *v < stats.bounds[1][a]);
            }
        }
        let empty = mask_stats(&index, &s, &[]);
        assert_eq!((empty.count, empty.mean_score), (0, 0.0));
    }
}
