//! `lesv eval`: the protocols on small datasets written in exactly their real layouts,
//! every number checked against a count made here.

mod common;

use std::io::Write;
use std::path::Path;

use common::*;
use lesv_scene::npy;
use lesv_synthetic::CLASS_NAMES;

/// NYU40 id of each synthetic class (0: unannotated, or not a ScanNet class).
fn nyu40(class: usize) -> u16 {
    match CLASS_NAMES[class] {
        "floor" => 2,
        "wall" => 1,
        "ceiling" => 22, // not in the 19: ignored
        "table" => 7,
        "cabinet" => 3,
        "sofa" => 6,
        "lamp" => 35,
        "book" => 23,
        _ => 0,
    }
}

/// `SCAN_vh_clean_2.labels.ply` as ScanNet writes it: binary little-endian, vertices
/// with x y z, red green blue alpha and a ushort `label`, then the faces.
fn write_scannet_labels_ply(path: &Path, points: &[[f32; 3]], labels: &[u16]) {
    let mut out = std::io::BufWriter::new(std::fs::File::create(path).unwrap());
    write!(
        out,
        "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uchar alpha\nproperty ushort label\nelement face {}\nproperty list uchar int vertex_indices\nend_header\n",
        points.len(),
        points.len() / 3
    )
    .unwrap();
    for (p, &l) in points.iter().zip(labels) {
        for v in p {
            out.write_all(&v.to_le_bytes()).unwrap();
        }
        out.write_all(&[10, 20, 30, 255]).unwrap();
        out.write_all(&l.to_le_bytes()).unwrap();
    }
    for f in 0..points.len() / 3 {
        out.write_all(&[3]).unwrap();
        for i in 0..3 {
            out.write_all(&((3 * f + i) as i32).to_le_bytes()).unwrap();
        }
    }
}

#[test]
fn scannet_protocol_scores_the_scans_vertices_as_counted_here() {
    let demo = demo_scene(2);
    fuse(&demo.scene, &demo.data, "scan", &[]);
    let server = Server::start(&demo.data);
    let gt = demo.scene.join("gt");
    let points = lesv_scene::read_points(&gt.join("points.npy")).unwrap();
    let (_, truth) = npy::read_i32(&gt.join("labels.npy")).unwrap();
    let ids: Vec<u16> = truth.iter().map(|&c| nyu40(c as usize)).collect();
    let ply = demo.data.join("scan_vh_clean_2.labels.ply");
    write_scannet_labels_ply(&ply, &points, &ids);

    // The 19 classes' embeddings: a synthetic class's own for the classes the room has,
    // the others' (lamp, ball, ...) for the rest, so that every row is a real feature.
    let (count, dim, e) = lesv_scene::read_matrix(&gt.join("label_embeddings.npy")).unwrap();
    assert_eq!(count, CLASS_NAMES.len());
    let row = |c: usize| e[c * dim..(c + 1) * dim].to_vec();
    let names19 = [
        "wall",
        "floor",
        "cabinet",
        "bed",
        "chair",
        "sofa",
        "table",
        "door",
        "window",
        "bookshelf",
        "picture",
        "counter",
        "desk",
        "curtain",
        "refrigerator",
        "shower curtain",
        "toilet",
        "sink",
        "bathtub",
    ];
    let mut spare = (0..CLASS_NAMES.len()).filter(|&c| nyu40(c) == 0 || nyu40(c) > 20);
    let class_of: Vec<usize> = names19
        .iter()
        .map(|n| match CLASS_NAMES.iter().position(|c| c == n) {
            Some(c) => c,
            None => spare.next().unwrap_or(2), // the ceiling's, when spares run out
        })
        .collect();
    let matrix: Vec<f32> = class_of.iter().flat_map(|&c| row(c)).collect();
    let embeddings = demo.data.join("classes19.npy");
    npy::write_f32(&embeddings, &[19, dim], &matrix).unwrap();

    let report: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "eval",
        "scannet",
        "--server",
        &server.url(),
        "--scene",
        "scan",
        "--labels-ply",
        ply.to_str().unwrap(),
        "--classes",
        "19",
        "--label-embeddings",
        embeddings.to_str().unwrap(),
        "--json",
    ]))
    .unwrap();

    // The same vertices through `lesv transfer`, counted here.
    let kept: Vec<usize> = (0..points.len())
        .filter(|&p| names19.iter().any(|n| nyu40_of(n) == ids[p]))
        .collect();
    let kept_points: Vec<f32> = kept.iter().flat_map(|&p| points[p]).collect();
    let points_npy = demo.data.join("kept.npy");
    npy::write_f32(&points_npy, &[kept.len(), 3], &kept_points).unwrap();
    let pred_npy = demo.data.join("pred.npy");
    lesv_ok(&[
        "transfer",
        "--server",
        &server.url(),
        "--scene",
        "scan",
        "--points",
        points_npy.to_str().unwrap(),
        "--label-embeddings",
        embeddings.to_str().unwrap(),
        "--out",
        pred_npy.to_str().unwrap(),
    ]);
    let (_, pred) = npy::read_i32(&pred_npy).unwrap();
    let truth_row: Vec<usize> = kept
        .iter()
        .map(|&p| names19.iter().position(|n| nyu40_of(n) == ids[p]).unwrap())
        .collect();
    let (mut ious, mut accs) = (Vec::new(), Vec::new());
    let classes = report["classes"].as_array().unwrap();
    for (c, name) in names19.iter().enumerate() {
        let gt_c = truth_row.iter().filter(|&&t| t == c).count();
        if gt_c == 0 {
            assert!(!classes.iter().any(|r| r["name"] == *name), "{}", *name);
            continue;
        }
        let both = (0..kept.len())
            .filter(|&i| truth_row[i] == c && pred[i] == c as i32)
            .count();
        let either = (0..kept.len())
            .filter(|&i| truth_row[i] == c || pred[i] == c as i32)
            .count();
        let (iou, acc) = (
            100.0 * both as f64 / either as f64,
            100.0 * both as f64 / gt_c as f64,
        );
        let reported = classes.iter().find(|r| r["name"] == *name).unwrap();
        assert!(
            (reported["iou"].as_f64().unwrap() - iou).abs() < 1e-9,
            "{reported}"
        );
        assert!(
            (reported["acc"].as_f64().unwrap() - acc).abs() < 1e-9,
            "{reported}"
        );
        assert_eq!(reported["points"].as_u64().unwrap() as usize, gt_c);
        ious.push(iou);
        accs.push(acc);
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    assert_eq!(
        classes.len(),
        5,
        "wall, floor, cabinet, sofa, table: {report}"
    );
    assert!((report["miou"].as_f64().unwrap() - mean(&ious)).abs() < 1e-9);
    assert!((report["macc"].as_f64().unwrap() - mean(&accs)).abs() < 1e-9);
    assert_eq!(report["points"].as_u64().unwrap() as usize, kept.len());
    assert_eq!(
        report["ignored"].as_u64().unwrap() as usize,
        points.len() - kept.len()
    );
    assert!(report["miou"].as_f64().unwrap() > 50.0, "{report}");

    // Prompts must be one per class; the 10-class set scores fewer classes.
    let prompts = demo.data.join("prompts.txt");
    std::fs::write(&prompts, "wall\nfloor\n").unwrap();
    let out = lesv(&[
        "eval",
        "scannet",
        "--server",
        &server.url(),
        "--scene",
        "scan",
        "--labels-ply",
        ply.to_str().unwrap(),
        "--classes",
        "19",
        "--prompts",
        prompts.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("2 labels for the 19 classes"));
    let bad = lesv(&[
        "eval",
        "scannet",
        "--server",
        &server.url(),
        "--scene",
        "scan",
        "--labels-ply",
        ply.to_str().unwrap(),
        "--classes",
        "20",
    ]);
    assert!(String::from_utf8_lossy(&bad.stderr).contains("not 19, 15, 10 or 200"));
}

fn nyu40_of(name: &str) -> u16 {
    match name {
        "wall" => 1,
        "floor" => 2,
        "cabinet" => 3,
        "bed" => 4,
        "chair" => 5,
        "sofa" => 6,
        "table" => 7,
        "door" => 8,
        "window" => 9,
        "bookshelf" => 10,
        "picture" => 11,
        "counter" => 12,
        "desk" => 14,
        "curtain" => 16,
        "refrigerator" => 24,
        "shower curtain" => 28,
        "toilet" => 33,
        "sink" => 34,
        "bathtub" => 36,
        _ => u16::MAX,
    }
}
