//! Scoring fused volumes: point-transfer mIoU against labelled ground-truth points.
//!
//! Reads the ground truth `lesv-synthetic` writes (`gt/points.npy`, `gt/labels.npy`,
//! `gt/label_embeddings.npy`) through `lesv-scene` and answers with `lesv-query`, so the
//! number is the one a client of the service would get. Used by tests, the demo and the
//! benchmarks; nothing in the serving path depends on it.

use std::path::Path;

use lesv_scene::{self as scene_io, npy};

/// Point-transfer mIoU of a fused volume on a generated scene's ground truth
/// (`gt/points.npy`, `gt/labels.npy`, `gt/label_embeddings.npy`), default K, sigma, reach.
pub fn ground_truth_miou(scene_dir: &Path, index: &lesv_query::SceneIndex) -> anyhow::Result<f64> {
    let points: Vec<[f32; 3]> = scene_io::read_points(&scene_dir.join("gt/points.npy"))?;
    let (c, d, e) = scene_io::read_matrix(&scene_dir.join("gt/label_embeddings.npy"))?;
    let labels = lesv_query::LabelMatrix::new(c, d, e)?;
    let result = index.transfer(
        &points,
        &labels,
        index.params(0, 0.0, 0.0)?,
        false,
        &lesv_query::Budget::unlimited(),
    )?;
    let (_, truth) = npy::read_i32(&scene_dir.join("gt/labels.npy"))?;
    Ok(mean_iou(&result.labels, &truth, c).0)
}

/// Mean intersection-over-union over the classes present in `truth`, and each class's IoU
/// (`None` for classes absent from the ground truth). Predictions of -1 count as wrong.
pub fn mean_iou(predicted: &[i32], truth: &[i32], classes: usize) -> (f64, Vec<Option<f64>>) {
    let (mut tp, mut fp, mut fn_) = (
        vec![0u64; classes],
        vec![0u64; classes],
        vec![0u64; classes],
    );
    for (&p, &t) in predicted.iter().zip(truth) {
        if p == t {
            tp[t as usize] += 1;
        } else {
            fn_[t as usize] += 1;
            if p >= 0 && (p as usize) < classes {
                fp[p as usize] += 1;
            }
        }
    }
    let per_class: Vec<Option<f64>> = (0..classes)
        .map(|c| (tp[c] + fn_[c] > 0).then(|| tp[c] as f64 / (tp[c] + fp[c] + fn_[c]) as f64))
        .collect();
    let present: Vec<f64> = per_class.iter().flatten().copied().collect();
    (
        present.iter().sum::<f64>() / present.len().max(1) as f64,
        per_class,
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn mean_iou_matches_a_hand_count() {
        // class 0: tp 2, fn 1, fp 1 -> 0.5; class 1: tp 1, fn 1, fp 1 -> 1/3
        let (miou, per) = mean_iou(&[0, 0, 1, 0, 1], &[0, 0, 0, 1, 1], 3);
        assert!((per[0].unwrap() - 0.5).abs() < 1e-12);
        assert!((per[1].unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(per[2], None);
        assert!((miou - (0.5 + 1.0 / 3.0) / 2.0).abs() < 1e-12);
    }
}
