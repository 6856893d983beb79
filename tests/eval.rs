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

/// NYU40 id of a ScanNet 20 class name (the benchmark's table, checked in lesv-eval).
fn nyu40_of(name: &str) -> u16 {
    lesv_eval::scannet::ClassSet::Classes19
        .classes()
        .iter()
        .find(|(_, n)| n == name)
        .map_or(u16::MAX, |(id, _)| *id as u16)
}

#[test]
fn lerf_protocols_score_labelled_views_as_counted_here() {
    use lesv_eval::lerf;
    let flags = tower_flags();
    let demo = demo_scene_with(4, &flags);
    fuse(&demo.scene, &demo.data, "lerf", &[]);
    let flag_refs: Vec<&str> = flags.iter().map(String::as_str).collect();
    let server = Server::start_with(&demo.data, &flag_refs);
    let scene = lesv_scene::read_scene(&demo.scene).unwrap();
    let options = lesv_synthetic::SyntheticOptions::default();
    let layout = lesv_synthetic::layout(&options);
    // LERF-OVS's layout: label/<scene>/frame_XXXXX.json, one per labelled view; each
    // category present in the view as a box polygon around its pixels.
    let labels = demo.data.join("label/lerf");
    std::fs::create_dir_all(&labels).unwrap();
    let (w, h) = (options.width as usize, options.height as usize);
    for k in [3usize, 12, 21, 29] {
        let view = lesv_synthetic::render(&layout, &scene.frames[k].cam_to_world, &options);
        let mut objects = Vec::new();
        for class in ["table", "sofa", "cabinet"] {
            let c = CLASS_NAMES.iter().position(|n| *n == class).unwrap() as u32;
            let pixels: Vec<usize> = (0..w * h).filter(|&p| view.labels[p] == c).collect();
            if pixels.len() < 200 {
                continue;
            }
            let xs = pixels.iter().map(|p| p % w);
            let ys = pixels.iter().map(|p| p / w);
            let (x0, x1) = (xs.clone().min().unwrap(), xs.max().unwrap());
            let (y0, y1) = (ys.clone().min().unwrap(), ys.max().unwrap());
            objects.push(serde_json::json!({
                "category": class, "bbox": [x0, y0, x1, y1],
                "segmentation": [[x0, y0], [x1, y0], [x1, y1], [x0, y1]],
            }));
        }
        let image = scene.frames[k]
            .image_path
            .file_name()
            .unwrap()
            .to_str()
            .unwrap()
            .to_string();
        let json = serde_json::json!({
            "info": {"name": image, "width": w, "height": h}, "objects": objects,
        });
        let stem = image.rsplit_once('.').unwrap().0.to_string();
        std::fs::write(labels.join(format!("{stem}.json")), json.to_string()).unwrap();
    }
    let transforms = demo.scene.join("transforms.json");
    let run = |protocol: &str| -> serde_json::Value {
        serde_json::from_str(&lesv_ok(&[
            "eval",
            protocol,
            "--server",
            &server.url(),
            "--scene",
            "lerf",
            "--camera",
            transforms.to_str().unwrap(),
            "--labels",
            labels.to_str().unwrap(),
            "--json",
        ]))
        .unwrap()
    };
    let frames = lerf::read_labels(&labels).unwrap();
    let url = server.url();
    for protocol in ["lerf-2d", "lerf-3d"] {
        let report = run(protocol);
        let results = report["results"].as_array().unwrap();
        let queries: usize = frames.iter().map(|f| f.categories.len()).sum();
        assert!(queries >= 3, "{queries}");
        assert_eq!(results.len(), queries);
        let (mut ious, mut hits) = (Vec::new(), 0);
        // Each query again through `lesv render`, scored here from its files.
        for frame in &frames {
            let k = scene
                .frames
                .iter()
                .position(|f| f.image_path.file_name().unwrap().to_str() == Some(&frame.image))
                .unwrap()
                .to_string();
            for category in &frame.categories {
                let (scores, depth) = (demo.data.join("s.npy"), demo.data.join("d.npy"));
                let mut args = vec![
                    "render",
                    "--server",
                    &url,
                    "--scene",
                    "lerf",
                    "--camera",
                    transforms.to_str().unwrap(),
                    "--frame",
                    &k,
                    "--out",
                ];
                let png = demo.data.join("v.png");
                args.extend([
                    png.to_str().unwrap(),
                    "--text",
                    &category.name,
                    "--mode",
                    "relevancy",
                ]);
                args.extend([
                    "--scores-out",
                    scores.to_str().unwrap(),
                    "--depth-out",
                    depth.to_str().unwrap(),
                ]);
                if protocol == "lerf-3d" {
                    args.extend(["--min-score", "0.5"]);
                }
                lesv_ok(&args);
                let truth = lerf::category_mask(frame, category);
                let (iou, hit) = if protocol == "lerf-2d" {
                    let s = npy::read_f32(&scores).unwrap().data;
                    let mask = lerf::langsplat_mask(&s, w as u32, h as u32, 0.4);
                    (
                        lerf::iou(&mask, &truth),
                        lerf::localised(&s, w as u32, h as u32, &category.boxes),
                    )
                } else {
                    let d = npy::read_f32(&depth).unwrap().data;
                    let mask: Vec<bool> = d.iter().map(|v| v.is_finite()).collect();
                    let iou = lerf::iou(&mask, &truth);
                    (iou, iou >= 0.25)
                };
                let row = results
                    .iter()
                    .find(|r| {
                        r["frame"] == frame.image.as_str()
                            && r["category"] == category.name.as_str()
                    })
                    .unwrap();
                assert!(
                    (row["iou"].as_f64().unwrap() - 100.0 * iou).abs() < 1e-9,
                    "{row}"
                );
                ious.push(100.0 * iou);
                hits += hit as usize;
            }
        }
        let n = ious.len() as f64;
        let rate = if protocol == "lerf-2d" {
            "localization"
        } else {
            "acc25"
        };
        assert!((report["miou"].as_f64().unwrap() - ious.iter().sum::<f64>() / n).abs() < 1e-9);
        assert!((report[rate].as_f64().unwrap() - 100.0 * hits as f64 / n).abs() < 1e-9);
        eprintln!(
            "{protocol}: mIoU {:.1}, {rate} {:.1}",
            report["miou"], report[rate]
        );
        // The queries find their objects: a box polygon over an object is mostly object.
        assert!(report["miou"].as_f64().unwrap() > 20.0, "{report}");
    }
}
