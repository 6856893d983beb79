use super::*;
use crate::query::{LabelMatrix, SceneIndex};
use crate::scene_io::{npy, read_scene};
use crate::synthetic::{self, SyntheticOptions};
use crate::volume::Volume;

fn fused_miou(dir: &Path, data: &Path, id: &str, options: &FusionOptions) -> (f64, FusionReport) {
    let scene = read_scene(dir).unwrap();
    let report = fuse(&scene, data, id, options, &|_| {}).unwrap();
    let index = SceneIndex::build(Volume::open(&data.join(id)).unwrap());
    let points = npy::read_f32(&dir.join("gt/points.npy")).unwrap();
    let (_, truth) = npy::read_i32(&dir.join("gt/labels.npy")).unwrap();
    let emb = npy::read_f32(&dir.join("gt/label_embeddings.npy")).unwrap();
    let labels = LabelMatrix::new(emb.shape[0], emb.shape[1], emb.data).unwrap();
    let pts: Vec<[f32; 3]> = points
        .data
        .chunks_exact(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    let params = index.params(0, 0.0, 0.0).unwrap();
    let result = index.transfer(&pts, &labels, params, false).unwrap();
    let (miou, _) = synthetic::mean_iou(&result.labels, &truth, synthetic::CLASS_NAMES.len());
    (miou, report)
}

#[test]
fn depth_weighted_fusion_labels_the_synthetic_room_and_beats_the_ablation() {
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(scene_dir.path(), &SyntheticOptions::default()).unwrap();
    let options = FusionOptions {
        batch_voxels: 20_000,
        ..Default::default()
    };
    let (with_weight, report) = fused_miou(scene_dir.path(), data.path(), "a", &options);
    let (without, _) = fused_miou(
        scene_dir.path(),
        data.path(),
        "b",
        &FusionOptions {
            depth_weight: false,
            ..options
        },
    );
    eprintln!("mIoU with depth weight {with_weight:.3}, without {without:.3}; {report:?}");
    assert!(report.shard_count > 1, "several spatial batches were used");
    assert!(with_weight >= 0.70, "mIoU {with_weight}");
    assert!(
        with_weight > without + 0.02,
        "depth weight {with_weight} vs none {without}"
    );
}
