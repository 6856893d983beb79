//! Similarity scans and masks: the cosine of one query embedding with every voxel feature,
//! optionally min-max normalised over the scene or turned into LERF relevancy against
//! canonical negatives, then a selection (all, top k, or a score floor).
//!
//! The scan is one pass over the memory-mapped f16 feature columns, in parallel chunks,
//! checking the request's budget (cancellation, deadline) between chunks.

use rayon::prelude::*;

use super::kernel::{self, Isa};
use super::{Budget, QueryError, SceneIndex};
use crate::backend::{ScanSource, chunks, flatten, with_outputs};
use crate::pool::{Pool, SharedCut, best_first};
use lesv_volume::FeatureRows;

/// LERF's canonical negatives.
pub const DEFAULT_NEGATIVES: [&str; 4] = ["object", "things", "stuff", "texture"];
/// LERF's softmax temperature for relevancy.
pub const RELEVANCY_TEMPERATURE: f32 = 10.0;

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

/// Which voxels a similarity request returns: those scoring at least `min_score` (all
/// when `None`), and of those the `top_k` best, best first (all, in volume order, when
/// `None`).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Selection {
    pub top_k: Option<usize>,
    pub min_score: Option<f32>,
}

impl Selection {
    pub const ALL: Selection = Selection {
        top_k: None,
        min_score: None,
    };

    pub fn top_k(k: usize) -> Selection {
        Selection {
            top_k: Some(k),
            min_score: None,
        }
    }

    pub fn min_score(floor: f32) -> Selection {
        Selection {
            top_k: None,
            min_score: Some(floor),
        }
    }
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
/// Cosines of `queries` (unit rows) with every voxel, `queries.len()` scores per voxel,
/// voxel-major, in volume order.
pub fn cosines(
    index: &SceneIndex,
    queries: &[Vec<f32>],
    budget: &Budget,
) -> Result<Vec<f32>, QueryError> {
    let parts = index.volume().feature_rows();
    let source = ScanSource {
        parts: &parts,
        backend: index.scan_backend(),
    };
    cosines_in(source, queries, budget)
}

/// [`cosines`] over any rows.
pub fn cosines_in(
    source: ScanSource<'_>,
    queries: &[Vec<f32>],
    budget: &Budget,
) -> Result<Vec<f32>, QueryError> {
    source.backend.cosines(source.parts, queries, budget)
}

/// The query rows a mode scans with: the query, then any negatives.
fn mode_queries(query: &[f32], mode: &ScoreMode) -> Result<Vec<Vec<f32>>, QueryError> {
    let mut all = vec![query.to_vec()];
    if let ScoreMode::Relevancy { negatives } = mode {
        if negatives.is_empty() {
            return Err(QueryError::InvalidArgument(
                "relevancy needs at least one negative".into(),
            ));
        }
        all.extend(negatives.iter().cloned());
    }
    Ok(all)
}

/// One voxel's score from its cosines with [`mode_queries`] (raw cosine for Normalized,
/// which is rescaled once the scene's range is known).
#[inline]
fn voxel_score(mode: &ScoreMode, cosines: &[f32]) -> f32 {
    match mode {
        ScoreMode::Relevancy { .. } => cosines[1..]
            .iter()
            .map(|&n| 1.0 / (1.0 + (RELEVANCY_TEMPERATURE * (n - cosines[0])).exp()))
            .fold(f32::INFINITY, f32::min),
        _ => cosines[0],
    }
}

/// Per-voxel scores of one unit query in `mode`, in volume order.
pub fn scores(
    index: &SceneIndex,
    query: &[f32],
    mode: &ScoreMode,
    budget: &Budget,
) -> Result<Vec<f32>, QueryError> {
    let parts = index.volume().feature_rows();
    let scores = scores_in(
        ScanSource {
            parts: &parts,
            backend: index.scan_backend(),
        },
        query,
        mode,
        budget,
    )?;
    index.check_mapping()?;
    Ok(scores)
}

/// [`scores`] over any rows.
pub fn scores_in(
    source: ScanSource<'_>,
    query: &[f32],
    mode: &ScoreMode,
    budget: &Budget,
) -> Result<Vec<f32>, QueryError> {
    let queries = mode_queries(query, mode)?;
    let mut s: Vec<f32> = if queries.len() == 1 {
        cosines_in(source, &queries, budget)?
    } else {
        // With negatives, every voxel's score comes from q cosines: work item by work
        // item, never a voxels x q array (60 000 negatives would want 240 KB a voxel).
        let (isa, flat) = (Isa::detect(), flatten(&queries));
        let mut scores = vec![0f32; source.voxel_count()];
        let chunks = chunks(source.parts);
        with_outputs(&chunks, &mut scores, 1)
            .into_par_iter()
            .try_for_each_init(Vec::new, |scratch, (chunk, out)| {
                budget.check()?;
                score_rows(isa, chunk.rows, &flat, mode, scratch, out, budget)
            })?;
        scores
    };
    if !matches!(mode, ScoreMode::Relevancy { .. }) {
        let (lo, hi) = range(&s);
        check_cosines(lo, hi)?;
        if let ScoreMode::Cosine = mode {
            // f16 rounding of unit features can put a cosine a hair past 1.
            s.par_iter_mut().for_each(|v| *v = v.clamp(-1.0, 1.0));
        }
    }
    if let ScoreMode::Normalized = mode {
        let (lo, hi) = range(&s);
        let span = hi - lo;
        s.par_iter_mut()
            .for_each(|v| *v = if span > 0.0 { (*v - lo) / span } else { 0.0 });
    }
    Ok(s)
}

/// Unit features and a unit query give cosines in [-1, 1], up to f16/int8 rounding;
/// anything well outside means the features are not the ones that were verified.
fn check_cosines(lo: f32, hi: f32) -> Result<(), QueryError> {
    const SLACK: f32 = 0.02;
    if lo < -1.0 - SLACK || hi > 1.0 + SLACK {
        return Err(QueryError::DataLoss(format!(
            "the scene's features give cosines in [{lo}, {hi}], outside [-1, 1]: its shards changed after they were verified; the scene is being checked again (lesv verify)"
        )));
    }
    Ok(())
}

/// Cosines held at once while scoring a work item with negatives (1 MiB of f32).
const SCORE_SCRATCH: usize = 1 << 18;

/// Scores of `rows` in `mode` (one per row) into `out`, from the queries back to back in
/// `flat`. With negatives (more than one query) the cosines pass through `scratch` a block
/// of rows at a time, at most [`SCORE_SCRATCH`] floats, and the budget is checked between
/// blocks.
fn score_rows(
    isa: Isa,
    rows: FeatureRows<'_>,
    flat: &[f32],
    mode: &ScoreMode,
    scratch: &mut Vec<f32>,
    out: &mut [f32],
    budget: &Budget,
) -> Result<(), QueryError> {
    let q = flat.len() / rows.dim().max(1);
    if q == 1 {
        kernel::dot_rows(isa, rows, flat, out);
        return Ok(());
    }
    let per_block = (SCORE_SCRATCH / q).max(1);
    let mut start = 0;
    while start < rows.len() {
        let n = per_block.min(rows.len() - start);
        scratch.resize(n * q, 0.0);
        kernel::dot_rows(isa, rows.slice(start, n), flat, scratch);
        for (v, score) in out[start..start + n].iter_mut().enumerate() {
            *score = voxel_score(mode, &scratch[v * q..(v + 1) * q]);
        }
        start += n;
        if start < rows.len() {
            budget.check()?;
        }
    }
    Ok(())
}

/// (min, max) of `scores`, NaN ignored.
pub(crate) fn range(scores: &[f32]) -> (f32, f32) {
    kernel::scan_bounds(Isa::detect(), scores, |_, _| {})
}

/// Global voxel indices chosen by `selection` from materialised scores: best first when
/// `top_k` is set, volume order otherwise.
pub fn select(scores: &[f32], selection: Selection) -> Vec<usize> {
    let floor = selection.min_score.unwrap_or(f32::NEG_INFINITY);
    let mut chosen: Vec<usize> = match selection.min_score {
        None => (0..scores.len()).collect(),
        Some(_) => (0..scores.len()).filter(|&i| scores[i] >= floor).collect(),
    };
    if let Some(k) = selection.top_k {
        let by_score = |a: &usize, b: &usize| scores[*b].total_cmp(&scores[*a]).then(a.cmp(b));
        if k < chosen.len() {
            chosen.select_nth_unstable_by(k, by_score);
            chosen.truncate(k);
        }
        chosen.par_sort_unstable_by(by_score);
    }
    chosen
}

/// A selection with its scores, plus the scene-wide score range (for mask statistics and
/// clients judging a threshold).
#[derive(Clone, Debug, Default)]
pub struct Ranked {
    /// Global voxel indices: best first for top k, volume order otherwise.
    pub voxels: Vec<usize>,
    /// `scores[i]` belongs to `voxels[i]`.
    pub scores: Vec<f32>,
    pub scene_min: f32,
    pub scene_max: f32,
}

/// Scores every voxel and keeps what `selection` asks for. Top-k and score-floor requests
/// stream: each work item scores its voxels into a small buffer and keeps only the
/// candidates (a top-k pool pruned to k whenever it doubles), so no scene-sized score
/// array is built. The two cases that need every score (all voxels, or a floor on
/// min-max normalised scores, which depend on the whole scene) materialise them.
pub fn search(
    index: &SceneIndex,
    query: &[f32],
    mode: &ScoreMode,
    selection: Selection,
    budget: &Budget,
) -> Result<Ranked, QueryError> {
    let parts = index.volume().feature_rows();
    let ranked = search_in(
        ScanSource {
            parts: &parts,
            backend: index.scan_backend(),
        },
        query,
        mode,
        selection,
        budget,
    )?;
    index.check_mapping()?;
    Ok(ranked)
}

/// [`search`] over any rows.
pub fn search_in(
    source: ScanSource<'_>,
    query: &[f32],
    mode: &ScoreMode,
    selection: Selection,
    budget: &Budget,
) -> Result<Ranked, QueryError> {
    // A GPU returns every score at once; select from them.
    let streams = !source.backend.answers_whole_scans()
        && !matches!(
            (mode, selection),
            (
                _,
                Selection {
                    top_k: None,
                    min_score: None,
                },
            ) | (
                ScoreMode::Normalized,
                Selection {
                    min_score: Some(_),
                    ..
                },
            )
        );
    if !streams {
        let s = scores_in(source, query, mode, budget)?;
        let voxels = select(&s, selection);
        let (lo, hi) = range(&s);
        return Ok(Ranked {
            scores: voxels.iter().map(|&g| s[g]).collect(),
            voxels,
            scene_min: lo,
            scene_max: hi,
        });
    }
    let queries = mode_queries(query, mode)?;
    let flat = flatten(&queries);
    let isa = Isa::detect();
    let floor = selection.min_score.unwrap_or(f32::NEG_INFINITY);
    let shared = SharedCut::default();
    let fresh = || Pool::new(selection.top_k, floor, &shared);
    let pool = chunks(source.parts)
        .par_iter()
        .try_fold(
            || (fresh(), (Vec::new(), Vec::new())),
            |(mut pool, mut buf), chunk| {
                budget.check()?;
                let (scores, scratch) = &mut buf;
                scores.resize(chunk.rows.len(), 0.0);
                score_rows(isa, chunk.rows, &flat, mode, scratch, scores, budget)?;
                pool.offer(chunk.first, scores);
                Ok::<_, QueryError>((pool, buf))
            },
        )
        .map(|r| r.map(|(pool, _)| pool))
        .try_reduce(fresh, |a, b| Ok(a.merge(b)))?;
    let mut ranked = pool.finish();
    if !matches!(mode, ScoreMode::Relevancy { .. }) {
        check_cosines(ranked.scene_min, ranked.scene_max)?;
    }
    if let ScoreMode::Cosine = mode {
        ranked
            .scores
            .iter_mut()
            .for_each(|v| *v = v.clamp(-1.0, 1.0));
        ranked.scene_min = ranked.scene_min.max(-1.0);
        ranked.scene_max = ranked.scene_max.min(1.0);
    }
    if let ScoreMode::Normalized = mode {
        let span = ranked.scene_max - ranked.scene_min;
        let lo = ranked.scene_min;
        ranked
            .scores
            .iter_mut()
            .for_each(|v| *v = if span > 0.0 { (*v - lo) / span } else { 0.0 });
        ranked.scene_min = 0.0;
        ranked.scene_max = if span > 0.0 { 1.0 } else { 0.0 };
        // Rescaling can round neighbouring cosines to one value: order those ties by
        // index, as the materialised path does.
        if selection.top_k.is_some() {
            let mut pairs: Vec<(f32, usize)> = ranked
                .scores
                .iter()
                .copied()
                .zip(ranked.voxels.iter().copied())
                .collect();
            pairs.par_sort_unstable_by(best_first);
            (ranked.scores, ranked.voxels) = pairs.into_iter().unzip();
        }
    }
    Ok(ranked)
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
pub fn mask_stats(index: &SceneIndex, ranked: &Ranked) -> MaskStats {
    let selected = &ranked.voxels;
    let root = index.volume().root_cube();
    let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
    let (mut min, mut max, mut sum) = (f32::INFINITY, f32::NEG_INFINITY, 0f64);
    for (&g, &score) in selected.iter().zip(&ranked.scores) {
        let key = index.key(g);
        let c = root.centre_f32(key).to_array();
        let half = root.voxel_size(key.level) as f32 / 2.0;
        for a in 0..3 {
            lo[a] = lo[a].min(c[a] - half);
            hi[a] = hi[a].max(c[a] + half);
        }
        min = min.min(score);
        max = max.max(score);
        sum += score as f64;
    }
    let (scene_min, scene_max) = (ranked.scene_min, ranked.scene_max);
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
    use lesv_volume::{Volume, write_random_volume};

    fn index(voxels: usize, dim: usize) -> (tempfile::TempDir, SceneIndex) {
        let dir = tempfile::tempdir().unwrap();
        write_random_volume(dir.path(), "v", voxels, dim, 700, 5).unwrap();
        let index = SceneIndex::build(Volume::open(&dir.path().join("v")).unwrap());
        (dir, index)
    }

    fn feature(index: &SceneIndex, g: usize) -> Vec<f32> {
        index.feature(g)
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
        assert_eq!(select(&s, Selection::top_k(1)), vec![target]);
        let top = select(&s, Selection::top_k(50));
        assert_eq!(top.len(), 50);
        assert!(top.windows(2).all(|w| s[w[0]] >= s[w[1]]));
        let floor = s[top[49]];
        let above = select(&s, Selection::min_score(floor));
        assert!(above.len() >= 50 && above.windows(2).all(|w| w[0] < w[1]));
        assert_eq!(select(&s, Selection::top_k(10_000)).len(), 3000);
    }

    #[test]
    fn range_is_the_plain_min_and_max_ignoring_nan_at_any_length() {
        for n in [0usize, 1, 15, 16, 17, 100] {
            let mut v: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) / 7.0)
                .collect();
            if n > 3 {
                v[3] = f32::NAN;
            }
            let plain = v
                .iter()
                .filter(|x| !x.is_nan())
                .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &x| {
                    (lo.min(x), hi.max(x))
                });
            assert_eq!(range(&v), plain, "n = {n}");
        }
    }

    #[test]
    fn streaming_search_equals_select_over_materialised_scores() {
        // Several chunks (CHUNK_BYTES / 2D voxels each) and shards, so pools merge.
        let (_d, index) = index(40_000, 16);
        let query = unit_query(&index, &feature(&index, 31_337), "query").unwrap();
        let negatives = vec![feature(&index, 5), feature(&index, 17)];
        let modes = [
            ScoreMode::Cosine,
            ScoreMode::Normalized,
            ScoreMode::Relevancy { negatives },
        ];
        let budget = Budget::unlimited();
        for mode in &modes {
            let s = scores(&index, &query, mode, &budget).unwrap();
            let (lo, hi) = range(&s);
            let floor = lo + 0.8 * (hi - lo);
            for selection in [
                Selection::top_k(1),
                Selection::top_k(700),
                Selection::top_k(40_000),
                Selection::min_score(floor),
                Selection {
                    top_k: Some(50),
                    min_score: Some(floor),
                },
                Selection::ALL,
            ] {
                let ranked = search(&index, &query, mode, selection, &budget).unwrap();
                let want = select(&s, selection);
                assert_eq!(ranked.voxels, want, "{} {selection:?}", mode.name());
                for (g, score) in ranked.voxels.iter().zip(&ranked.scores) {
                    assert!((s[*g] - score).abs() < 1e-6);
                }
                assert!(
                    (ranked.scene_min - lo).abs() < 1e-6 && (ranked.scene_max - hi).abs() < 1e-6
                );
            }
        }
        assert_eq!(
            search(&index, &query, &modes[0], Selection::top_k(1), &budget)
                .unwrap()
                .voxels,
            vec![31_337]
        );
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
            select(&c, Selection::top_k(20)),
            select(&n, Selection::top_k(20))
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
        let ranked = search(
            &index,
            &q,
            &ScoreMode::Cosine,
            Selection::min_score(0.5),
            &Budget::unlimited(),
        )
        .unwrap();
        let sel = select(&s, Selection::min_score(0.5));
        assert_eq!(ranked.voxels, sel);
        let stats = mask_stats(&index, &ranked);
        assert_eq!((stats.scene_min_score, stats.scene_max_score), range(&s));
        assert_eq!(stats.count, sel.len());
        assert!(stats.min_score >= 0.5 && stats.max_score <= 1.0 + 1e-6);
        let root = index.volume().root_cube();
        for &g in &sel {
            let c = root.centre_f32(index.key(g)).to_array();
            for (a, v) in c.iter().enumerate() {
                assert!(stats.bounds[0][a] < *v && *v < stats.bounds[1][a]);
            }
        }
        let empty = mask_stats(&index, &Ranked::default());
        assert_eq!((empty.count, empty.mean_score), (0, 0.0));
    }
}
