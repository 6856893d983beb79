//! Scoring fused volumes: point-transfer mIoU against labelled ground-truth points, and
//! the field's protocols on their datasets' own layouts (`scannet`: ScanNet 19/15/10 and
//! ScanNet200 by point transfer of the scan's vertices; `lerf`: LERF-OVS's 2D protocol of
//! LangSplat and 3D protocol of Dr. Splat, from rendered views).
//!
//! Reads the ground truth `lesv-synthetic` writes (`gt/points.npy`, `gt/labels.npy`,
//! `gt/label_embeddings.npy`) through `lesv-scene` and answers with `lesv-query`, so the
//! number is the one a client of the service would get. Used by tests, the demo and the
//! benchmarks; nothing in the serving path depends on it.

use std::path::Path;

pub mod lerf;
pub mod scannet;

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
    let scores = segmentation(predicted, truth, classes);
    (scores.miou, scores.classes.iter().map(|c| c.iou).collect())
}

/// One class's scores.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ClassScore {
    /// Intersection over union; `None` when the class is absent from the ground truth.
    pub iou: Option<f64>,
    /// Share of the class's points predicted as it; `None` when absent.
    pub accuracy: Option<f64>,
    /// Ground-truth points of the class.
    pub points: u64,
}

/// Semantic-segmentation scores of predicted labels against the truth.
#[derive(Clone, Debug, PartialEq)]
pub struct Segmentation {
    /// Mean IoU and mean class accuracy over the classes present in the truth (0 to 1).
    pub miou: f64,
    pub macc: f64,
    pub classes: Vec<ClassScore>,
}

/// Scores `predicted` against `truth` (rows of `classes` labels). Truth outside
/// `0..classes` (e.g. -1) marks a point that is not scored; a prediction outside it (-1:
/// nothing in reach) is wrong for the point's class and no class's false positive.
pub fn segmentation(predicted: &[i32], truth: &[i32], classes: usize) -> Segmentation {
    let (mut tp, mut fp, mut fn_) = (
        vec![0u64; classes],
        vec![0u64; classes],
        vec![0u64; classes],
    );
    let class = |v: i32| (v >= 0 && (v as usize) < classes).then_some(v as usize);
    for (&p, &t) in predicted.iter().zip(truth) {
        let Some(t) = class(t) else { continue };
        match class(p) {
            Some(p) if p == t => tp[t] += 1,
            Some(p) => {
                fn_[t] += 1;
                fp[p] += 1;
            }
            None => fn_[t] += 1,
        }
    }
    let per_class: Vec<ClassScore> = (0..classes)
        .map(|c| {
            let points = tp[c] + fn_[c];
            ClassScore {
                iou: (points > 0).then(|| tp[c] as f64 / (tp[c] + fp[c] + fn_[c]) as f64),
                accuracy: (points > 0).then(|| tp[c] as f64 / points as f64),
                points,
            }
        })
        .collect();
    let mean = |values: Vec<f64>| values.iter().sum::<f64>() / values.len().max(1) as f64;
    Segmentation {
        miou: mean(per_class.iter().filter_map(|c| c.iou).collect()),
        macc: mean(per_class.iter().filter_map(|c| c.accuracy).collect()),
        classes: per_class,
    }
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

    #[test]
    fn class_accuracy_and_ignored_points_match_a_hand_count() {
        // truth -1 is not scored (its prediction 1 is no false positive); prediction -1
        // is a miss. class 0: tp 1, fn 2 (one of them -1), fp 1 -> IoU 1/4, acc 1/3;
        // class 1: tp 1, fn 0, fp 1 -> IoU 1/2, acc 1.
        let s = segmentation(&[0, 1, -1, 1, 0, 1], &[0, 0, 0, 1, 2, -1], 3);
        assert_eq!(s.classes[0].points, 3);
        assert!((s.classes[0].iou.unwrap() - 0.25).abs() < 1e-12);
        assert!((s.classes[0].accuracy.unwrap() - 1.0 / 3.0).abs() < 1e-12);
        assert!((s.classes[1].iou.unwrap() - 0.5).abs() < 1e-12);
        assert_eq!(s.classes[1].accuracy, Some(1.0));
        // class 2: one point predicted 0 -> IoU 0, acc 0.
        assert_eq!(s.classes[2].iou, Some(0.0));
        assert!((s.miou - (0.25 + 0.5 + 0.0) / 3.0).abs() < 1e-12);
        assert!((s.macc - (1.0 / 3.0 + 1.0 + 0.0) / 3.0).abs() < 1e-12);
    }
}
