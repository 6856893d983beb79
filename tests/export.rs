//! `lesv export`: a scene's voxels as PLY (vertex properties) and `.npz`, with a query's
//! scores and a label set's labels that agree with what the server answers for the same
//! voxels, and the stored surface mesh carrying them too.

mod common;

use std::io::Read;
use std::path::Path;

use common::*;
use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use lesv_client::{Client, Query, SimilarityOptions};
use lesv_scene::{npy, ply};
use lesv_synthetic::CLASS_NAMES;

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// One array of an `.npz`, by name.
fn npz_array<T: npyz::Deserialize>(path: &Path, name: &str) -> (Vec<u64>, Vec<T>) {
    let mut zip = zip::ZipArchive::new(std::fs::File::open(path).unwrap()).unwrap();
    let mut bytes = Vec::new();
    zip.by_name(&format!("{name}.npy"))
        .unwrap_or_else(|_| panic!("{} holds no {name}", path.display()))
        .read_to_end(&mut bytes)
        .unwrap();
    let npy = npyz::NpyFile::new(&bytes[..]).unwrap();
    (npy.shape().to_vec(), npy.into_vec().unwrap())
}

/// The PLY's header lines (up to end_header).
fn ply_header(path: &Path) -> Vec<String> {
    let bytes = std::fs::read(path).unwrap();
    let end = bytes
        .windows(11)
        .position(|w| w == b"end_header\n")
        .unwrap();
    String::from_utf8_lossy(&bytes[..end])
        .lines()
        .map(String::from)
        .collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn exported_scores_and_labels_are_the_servers_and_the_mesh_carries_them() {
    let flags = tower_flags();
    let demo = demo_scene_with(0, &flags);
    fuse(&demo.scene, &demo.data, "room", &[]);
    let server = Server::start_with(&demo.data, &strs(&flags));
    let out = tempfile::tempdir().unwrap();
    let (ply_out, npz_out, labels_out, mesh_out) = (
        out.path().join("room.ply"),
        out.path().join("room.npz"),
        out.path().join("labels.npy"),
        out.path().join("mesh.ply"),
    );
    let classes = CLASS_NAMES.join(",");
    let data = demo.data.to_str().unwrap();
    let mut common_args = vec![
        "export", "--data", data, "--scene", "room", "--text", "sofa",
    ];
    common_args.extend(["--labels", &classes]);
    common_args.extend(strs(&flags));
    let mut args = common_args.clone();
    args.extend([
        "--out",
        ply_out.to_str().unwrap(),
        "--labels-out",
        labels_out.to_str().unwrap(),
        "--mesh-out",
        mesh_out.to_str().unwrap(),
        "--json",
    ]);
    let report: serde_json::Value = serde_json::from_str(&lesv_ok(&args)).unwrap();
    let mut args = common_args.clone();
    args.extend(["--out", npz_out.to_str().unwrap()]);
    lesv_ok(&args);

    // Every voxel, in volume order: the server's Similarity over all voxels is the same
    // ids and the same cosine scores.
    let mut client = Client::connect(&server.url()).await.unwrap();
    let all = client
        .similarity(
            "room",
            &Query::Text("sofa".into()),
            &SimilarityOptions::default(),
        )
        .await
        .unwrap()
        .voxels;
    let n = all.len();
    assert_eq!(report["voxels"], n);
    let (shape, ids) = npz_array::<u64>(&npz_out, "ids");
    assert_eq!((shape, &ids), (vec![n as u64], &all.ids));
    let (_, npz_scores) = npz_array::<f32>(&npz_out, "scores");
    let (_, centres) = npz_array::<f32>(&npz_out, "centres");
    let names = [
        "x", "y", "z", "red", "green", "blue", "size", "score", "label",
    ];
    let rows = ply::read_vertex_properties(&ply_out, &names).unwrap();
    assert_eq!(rows.len(), n * names.len());
    for v in 0..n {
        let row = &rows[v * names.len()..(v + 1) * names.len()];
        assert!(
            (row[7] as f32 - all.scores[v]).abs() < 1e-5,
            "voxel {v} score"
        );
        assert!((npz_scores[v] - all.scores[v]).abs() < 1e-6);
        for a in 0..3 {
            assert_eq!(row[a] as f32, all.centres[v][a]);
            assert_eq!(centres[3 * v + a], all.centres[v][a]);
        }
        assert_eq!(row[6] as f32, all.sizes[v]);
    }

    // Each voxel's label is the class whose prompt it scores highest, as the server's
    // per-class Similarity answers say.
    let mut per_class = Vec::new();
    for class in CLASS_NAMES {
        let answer = client
            .similarity(
                "room",
                &Query::Text(class.to_string()),
                &SimilarityOptions::default(),
            )
            .await
            .unwrap();
        per_class.push(answer.voxels.scores);
    }
    let (_, labels) = npy::read_i32(&labels_out).unwrap();
    let (_, npz_labels) = npz_array::<i32>(&npz_out, "labels");
    assert_eq!(labels, npz_labels);
    let mut disagree = 0;
    for v in 0..n {
        let best = (0..CLASS_NAMES.len())
            .max_by(|&a, &b| per_class[a][v].total_cmp(&per_class[b][v]))
            .unwrap();
        let exported = labels[v] as usize;
        assert_eq!(rows[v * names.len() + 8] as i32, labels[v]);
        // Ties aside (a few 1e-6 apart), the same class.
        if exported != best && (per_class[exported][v] - per_class[best][v]).abs() > 1e-5 {
            disagree += 1;
        }
    }
    assert_eq!(
        disagree, 0,
        "voxel labels that are not the best-scoring class"
    );

    // The mesh: fusion's surface, near the room's ground-truth surface points, each vertex
    // with its nearest voxel's colour, score and label.
    let header = ply_header(&mesh_out);
    let vertices = report["mesh"]["vertices"].as_u64().unwrap() as usize;
    let triangles = report["mesh"]["triangles"].as_u64().unwrap() as usize;
    assert!(vertices > 10_000 && triangles > vertices, "{report}");
    assert!(header.contains(&format!("element vertex {vertices}")));
    assert!(header.contains(&format!("element face {triangles}")));
    let mesh_rows =
        ply::read_vertex_properties(&mesh_out, &["x", "y", "z", "score", "label"]).unwrap();
    let truth = lesv_scene::read_points(&demo.scene.join("gt/points.npy")).unwrap();
    let tree: ImmutableKdTree<f32, u32, 3, 32> = ImmutableKdTree::new_from_slice(&truth);
    let voxel_tree: ImmutableKdTree<f32, u32, 3, 32> =
        ImmutableKdTree::new_from_slice(&all.centres);
    let mut distances = Vec::with_capacity(vertices);
    for row in mesh_rows.chunks_exact(5) {
        let p = [row[0] as f32, row[1] as f32, row[2] as f32];
        distances.push(tree.nearest_one::<SquaredEuclidean>(&p).distance.sqrt());
        let nearest = voxel_tree.nearest_one::<SquaredEuclidean>(&p).item as usize;
        assert_eq!(row[4] as i32, labels[nearest]);
        assert!((row[3] as f32 - all.scores[nearest]).abs() < 1e-5);
    }
    distances.sort_by(f32::total_cmp);
    let median = distances[distances.len() / 2];
    assert!(
        median < 0.026,
        "median vertex distance to the true surface {median} m"
    );
}

#[test]
fn export_refuses_what_it_cannot_do_with_a_clear_message() {
    let demo = demo_scene(1);
    fuse(&demo.scene, &demo.data, "room", &[]);
    fuse(&demo.scene, &demo.data, "plain", &["--no-confidence"]);
    let tmp = tempfile::tempdir().unwrap();
    let data = demo.data.to_str().unwrap();
    let ply_out = tmp.path().join("v.ply");
    let out = ply_out.to_str().unwrap();
    let mesh = tmp.path().join("m.ply");
    let cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--scene", "room", "--out", "v.obj"], ".ply or an .npz"),
        (
            vec!["--scene", "room", "--out", out, "--min-score", "0.5"],
            "--min-score needs",
        ),
        (
            vec!["--scene", "room", "--out", out, "--labels-out", "l.npy"],
            "--labels-out needs",
        ),
        (
            vec!["--scene", "nowhere", "--out", out],
            "cannot open scene nowhere",
        ),
        (
            vec!["--scene", "room", "--out", out, "--text", "sofa"],
            "text tower",
        ),
        (
            vec![
                "--scene",
                "plain",
                "--out",
                out,
                "--mesh-out",
                mesh.to_str().unwrap(),
            ],
            "keeps no mesh",
        ),
    ];
    for (extra, message) in cases {
        let mut args = vec!["export", "--data", data];
        args.extend(extra.iter().copied());
        let got = lesv(&args);
        let stderr = String::from_utf8_lossy(&got.stderr);
        assert!(!got.status.success(), "{extra:?} succeeded");
        assert!(stderr.contains(message), "{extra:?}: {stderr}");
    }
    assert!(!mesh.exists(), "a refused export left a file");
    // Without a query or labels: colour, size and TSDF, every voxel; the data directory
    // from LESV_DATA, as `serve` takes it.
    let plain = std::process::Command::new(LESV)
        .args(["export", "--scene", "room", "--out", out])
        .env("LESV_DATA", data)
        .output()
        .unwrap();
    assert!(
        plain.status.success(),
        "{}",
        String::from_utf8_lossy(&plain.stderr)
    );
    let header = ply_header(&ply_out);
    assert!(header.iter().any(|l| l == "property uchar red"));
    assert!(
        !header
            .iter()
            .any(|l| l.contains("score") || l.contains("label"))
    );
}
