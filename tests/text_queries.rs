//! End to end with the text tower: a server process loading the tiny tower that
//! `scripts/setup-tools` generates, queried over loopback gRPC by the client library,
//! the CLI and grpcurl.

mod common;

use std::collections::HashSet;
use std::num::NonZero;
use std::path::Path;
use std::process::Command;

use common::*;
use kiddo::SquaredEuclidean;
use kiddo::immutable::float::kdtree::ImmutableKdTree;
use lesv_client::{
    Client, Labels, MaskOptions, Query, ScoreMode, SimilarityOptions, TransferOptions,
};
use lesv_proto::v1 as pb;
use lesv_scene::{self as scene_io, npy};
use lesv_synthetic::CLASS_NAMES;
use tonic::Code;

fn strs(v: &[String]) -> Vec<&str> {
    v.iter().map(String::as_str).collect()
}

/// A synthetic room whose class features are the tiny tower's encodings of the class
/// names, fused as scene `id` into `demo.data`.
fn text_scene(seed: u64, id: &str) -> Demo {
    let demo = demo_scene_with(seed, &tower_flags());
    fuse_into(&demo, id);
    demo
}

fn fuse_into(demo: &Demo, id: &str) {
    fuse(&demo.scene, &demo.data, id, &[]);
}

fn gt(demo: &Demo) -> (Vec<[f32; 3]>, Vec<i32>) {
    let points = scene_io::read_points(&demo.scene.join("gt/points.npy")).unwrap();
    let (_, labels) = npy::read_i32(&demo.scene.join("gt/labels.npy")).unwrap();
    (points, labels)
}

fn names() -> Vec<String> {
    CLASS_NAMES.iter().map(|s| s.to_string()).collect()
}

#[tokio::test(flavor = "multi_thread")]
async fn text_labels_match_raw_embeddings_and_masks_cover_the_large_classes() {
    let demo = text_scene(0, "demo");
    let server = Server::start_with(&demo.data, &strs(&tower_flags()));
    let mut client = Client::connect(&server.url()).await.unwrap();
    let (points, truth) = gt(&demo);

    // Point transfer: text prompts vs the same classes as raw embeddings.
    let (c, d, e) = scene_io::read_matrix(&demo.scene.join("gt/label_embeddings.npy")).unwrap();
    let raw = client
        .transfer_points(
            "demo",
            &points,
            &Labels::new(c, d, e).unwrap(),
            TransferOptions::default(),
        )
        .await
        .unwrap();
    let text = client
        .transfer_points(
            "demo",
            &points,
            &Labels::texts(names()).unwrap(),
            TransferOptions::default(),
        )
        .await
        .unwrap();
    let (raw_miou, _) = lesv_eval::mean_iou(&raw.labels, &truth, CLASS_NAMES.len());
    let (text_miou, _) = lesv_eval::mean_iou(&text.labels, &truth, CLASS_NAMES.len());
    assert!(raw_miou >= 0.70, "raw-embedding mIoU {raw_miou}");
    assert!(
        (text_miou - raw_miou).abs() < 1e-3,
        "text mIoU {text_miou} vs raw {raw_miou}"
    );

    // Masks: point IoU against ground truth, a point being in the mask when its nearest
    // voxel is.
    let all = client
        .similarity(
            "demo",
            &Query::Text("floor".into()),
            &SimilarityOptions::default(),
        )
        .await
        .unwrap();
    assert_eq!(
        all.voxels.len() as u64,
        all.scene_voxels,
        "no selection returns every voxel"
    );
    let tree: ImmutableKdTree<f32, u32, 3, 32> =
        ImmutableKdTree::new_from_slice(&all.voxels.centres);
    let reach = (2.0 * all.voxels.sizes[0]).powi(2);
    let nearest: Vec<Option<u64>> = points
        .iter()
        .map(|p| {
            let nn = tree.nearest_n::<SquaredEuclidean>(p, NonZero::new(1).unwrap())[0];
            (nn.distance <= reach).then(|| all.voxels.ids[nn.item as usize])
        })
        .collect();
    let mut checked = 0;
    for (class, name) in CLASS_NAMES.iter().enumerate() {
        let in_class = truth.iter().filter(|&&t| t == class as i32).count();
        if in_class < 2000 {
            continue; // small objects: a handful of voxels, IoU is noise
        }
        let mask = client
            .mask(
                "demo",
                &Query::Text(name.to_string()),
                &MaskOptions::default(),
            )
            .await
            .unwrap();
        assert_eq!(mask.stats.mode(), ScoreMode::Normalized);
        assert!(mask.stats.count > 0 && mask.stats.min_score >= mask.stats.threshold);
        let ids: HashSet<u64> = mask.voxels.ids.iter().copied().collect();
        let (mut inter, mut union) = (0usize, 0usize);
        for (i, &t) in truth.iter().enumerate() {
            let m = nearest[i].is_some_and(|id| ids.contains(&id));
            let g = t == class as i32;
            inter += usize::from(m && g);
            union += usize::from(m || g);
        }
        let iou = inter as f64 / union as f64;
        assert!(iou >= 0.5, "mask of {name:?}: point IoU {iou:.3}");
        // The mask's bounds contain its voxels.
        let b = &mask.stats.bounds;
        assert!(
            mask.voxels
                .centres
                .iter()
                .all(|c| (0..3).all(|a| b[a] <= c[a] && c[a] <= b[a + 3]))
        );
        checked += 1;
    }
    assert!(checked >= 4, "only {checked} large classes");

    // Top-k is best first, and the best voxel for "globe" is near a globe point.
    let top = client
        .similarity(
            "demo",
            &Query::Text("globe".into()),
            &SimilarityOptions {
                top_k: Some(5),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(top.voxels.len(), 5);
    assert!(top.voxels.scores.windows(2).all(|w| w[0] >= w[1]));
    let globe = CLASS_NAMES.iter().position(|n| *n == "globe").unwrap() as i32;
    let best = top.voxels.centres[0];
    let closest_globe = points
        .iter()
        .zip(&truth)
        .filter(|(_, t)| **t == globe)
        .map(|(p, _)| (0..3).map(|a| (p[a] - best[a]).powi(2)).sum::<f32>().sqrt())
        .fold(f32::INFINITY, f32::min);
    assert!(
        closest_globe < 0.1,
        "best 'globe' voxel is {closest_globe} m from any globe point"
    );

    // EncodeText agrees with the label embeddings the scene was built from.
    let encoded = client.encode_text(&["globe".into()]).await.unwrap();
    let (_, dim, rows) =
        scene_io::read_matrix(&demo.scene.join("gt/label_embeddings.npy")).unwrap();
    let want = &rows[globe as usize * dim..(globe as usize + 1) * dim];
    let got = &encoded.embeddings[0].values;
    assert!(want.iter().zip(got).all(|(a, b)| (a - b).abs() < 1e-5));
    assert_eq!(encoded.embedding_space, "lesv-tiny-siglip-seed0");
}

#[tokio::test(flavor = "multi_thread")]
async fn text_queries_need_a_tower_of_the_scenes_embedding_space() {
    let demo = text_scene(1, "demo");
    // A second scene with random class features (space "lesv-synthetic-seed1").
    let other = demo_scene_with(1, &[]);
    fuse(&other.scene, &demo.data, "plain", &[]);
    let server = Server::start_with(&demo.data, &strs(&tower_flags()));
    let mut client = Client::connect(&server.url()).await.unwrap();
    let text = Query::Text("sofa".into());

    let err = client
        .similarity("plain", &text, &SimilarityOptions::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::FailedPrecondition), "{err}");
    assert!(
        err.to_string().contains("lesv-synthetic-seed1")
            && err.to_string().contains("lesv-tiny-siglip-seed0"),
        "{err}"
    );
    let err = client
        .mask("plain", &text, &MaskOptions::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::FailedPrecondition), "{err}");
    let (points, _) = gt(&other);
    let err = client
        .transfer_points(
            "plain",
            &points[..10],
            &Labels::texts(names()).unwrap(),
            TransferOptions::default(),
        )
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::FailedPrecondition), "{err}");
    // A raw embedding only needs the right width.
    let embedding = Query::Embedding(vec![0.5; 64]);
    let ok = client
        .similarity(
            "plain",
            &embedding,
            &SimilarityOptions {
                top_k: Some(3),
                ..Default::default()
            },
        )
        .await
        .unwrap();
    assert_eq!(ok.voxels.len(), 3);
    drop(server);

    // A server without a tower answers embeddings but not text.
    let bare = Server::start(&demo.data);
    let mut client = Client::connect(&bare.url()).await.unwrap();
    let err = client
        .similarity("demo", &text, &SimilarityOptions::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::FailedPrecondition));
    assert!(err.to_string().contains("--text-model"), "{err}");
    let err = client.encode_text(&["sofa".into()]).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::FailedPrecondition));
    let relevancy = SimilarityOptions {
        mode: ScoreMode::Relevancy,
        top_k: Some(1),
        ..Default::default()
    };
    let err = client
        .similarity("demo", &embedding, &relevancy)
        .await
        .unwrap_err();
    assert_eq!(
        err.code(),
        Some(Code::FailedPrecondition),
        "default negatives are text: {err}"
    );
    let with_negatives = SimilarityOptions {
        negatives: vec![
            Query::Embedding(vec![1.0; 64]),
            Query::Embedding((0..64).map(|i| i as f32).collect()),
        ],
        ..relevancy
    };
    let ok = client
        .similarity("demo", &embedding, &with_negatives)
        .await
        .unwrap();
    assert!(ok.voxels.scores[0] >= 0.0 && ok.voxels.scores[0] <= 1.0);
}

#[tokio::test(flavor = "multi_thread")]
async fn every_rpc_rejects_bad_input_with_the_documented_code_and_keeps_serving() {
    let demo = text_scene(2, "demo");
    let server = Server::start_with(&demo.data, &strs(&tower_flags()));
    let mut client = Client::connect(&server.url()).await.unwrap();
    let raw = client.raw().clone();
    let text = |t: &str| {
        Some(pb::Query {
            text: t.into(),
            embedding: vec![],
        })
    };
    let emb = |e: Vec<f32>| {
        Some(pb::Query {
            text: String::new(),
            embedding: e,
        })
    };
    let sim = |query, f: &dyn Fn(&mut pb::SimilarityRequest)| {
        let mut r = pb::SimilarityRequest {
            scene: "demo".into(),
            query,
            ..Default::default()
        };
        f(&mut r);
        r
    };
    let cases: Vec<(&str, pb::SimilarityRequest, Code)> = vec![
        ("empty text", sim(text(""), &|_| {}), Code::InvalidArgument),
        (
            "punctuation only",
            sim(text("?!"), &|_| {}),
            Code::InvalidArgument,
        ),
        ("no query", sim(None, &|_| {}), Code::InvalidArgument),
        (
            "text and embedding",
            sim(
                Some(pb::Query {
                    text: "a".into(),
                    embedding: vec![1.0; 64],
                }),
                &|_| {},
            ),
            Code::InvalidArgument,
        ),
        (
            "wrong dims",
            sim(emb(vec![1.0; 63]), &|_| {}),
            Code::InvalidArgument,
        ),
        (
            "NaN",
            sim(emb([vec![f32::NAN], vec![1.0; 63]].concat()), &|_| {}),
            Code::InvalidArgument,
        ),
        (
            "zero vector",
            sim(emb(vec![0.0; 64]), &|_| {}),
            Code::InvalidArgument,
        ),
        (
            "unknown scene",
            sim(text("sofa"), &|r| r.scene = "nope".into()),
            Code::NotFound,
        ),
        (
            "no scene",
            sim(text("sofa"), &|r| r.scene = String::new()),
            Code::InvalidArgument,
        ),
        (
            "top_k 0",
            sim(text("sofa"), &|r| r.top_k = Some(0)),
            Code::InvalidArgument,
        ),
        (
            "top_k huge",
            sim(text("sofa"), &|r| r.top_k = Some(u32::MAX)),
            Code::InvalidArgument,
        ),
        (
            "min_score out of range",
            sim(text("sofa"), &|r| r.min_score = Some(1.5)),
            Code::InvalidArgument,
        ),
        (
            "min_score NaN",
            sim(text("sofa"), &|r| r.min_score = Some(f32::NAN)),
            Code::InvalidArgument,
        ),
        (
            "unknown mode",
            sim(text("sofa"), &|r| r.mode = 42),
            Code::InvalidArgument,
        ),
        (
            "negatives without relevancy",
            sim(text("sofa"), &|r| {
                r.negatives = vec![pb::Query {
                    text: "x".into(),
                    embedding: vec![],
                }]
            }),
            Code::InvalidArgument,
        ),
        (
            "bad negative",
            sim(text("sofa"), &|r| {
                r.mode = 3;
                r.negatives = vec![pb::Query {
                    text: String::new(),
                    embedding: vec![1.0],
                }]
            }),
            Code::InvalidArgument,
        ),
        (
            "chunk too big",
            sim(text("sofa"), &|r| r.chunk_voxels = u32::MAX),
            Code::InvalidArgument,
        ),
    ];
    for (what, request, code) in cases {
        let mut c = raw.clone();
        let got = match c.similarity(request).await {
            Err(status) => status,
            Ok(response) => {
                let mut stream = response.into_inner();
                loop {
                    match stream.message().await {
                        Ok(Some(_)) => continue,
                        Ok(None) => panic!("Similarity with {what}: succeeded"),
                        Err(status) => break status,
                    }
                }
            }
        };
        assert_eq!(
            got.code(),
            code,
            "Similarity with {what}: {}",
            got.message()
        );
        assert!(!got.message().is_empty());
    }
    let mask = |query, threshold| pb::MaskRequest {
        scene: "demo".into(),
        query,
        threshold,
        ..Default::default()
    };
    for (what, request, code) in [
        (
            "threshold above range",
            mask(text("sofa"), Some(1.01)),
            Code::InvalidArgument,
        ),
        (
            "threshold below range",
            mask(text("sofa"), Some(-0.1)),
            Code::InvalidArgument,
        ),
        (
            "threshold inf",
            mask(text("sofa"), Some(f32::INFINITY)),
            Code::InvalidArgument,
        ),
        ("empty text", mask(text(" "), None), Code::InvalidArgument),
        (
            "wrong dims",
            mask(emb(vec![1.0; 65]), None),
            Code::InvalidArgument,
        ),
        (
            "unknown scene",
            pb::MaskRequest {
                scene: "nope".into(),
                query: text("sofa"),
                ..Default::default()
            },
            Code::NotFound,
        ),
    ] {
        let got = raw
            .clone()
            .mask(request)
            .await
            .err()
            .unwrap_or_else(|| panic!("Mask with {what} succeeded"));
        assert_eq!(got.code(), code, "Mask with {what}: {}", got.message());
    }
    // Cosine allows negative thresholds; an empty mask is one message with stats.
    let strict = pb::MaskRequest {
        scene: "demo".into(),
        query: text("sofa"),
        mode: 1,
        threshold: Some(1.0),
        ..Default::default()
    };
    let empty = client
        .raw()
        .mask(strict)
        .await
        .unwrap()
        .into_inner()
        .message()
        .await
        .unwrap()
        .unwrap();
    assert_eq!(empty.stats.unwrap().count, 0);

    for (what, texts, code) in [
        ("no texts", vec![], Code::InvalidArgument),
        ("empty text", vec!["".to_string()], Code::InvalidArgument),
        ("too long", vec!["x".repeat(5000)], Code::InvalidArgument),
        // Past limits.max_texts_per_request (1024): a limit, not a malformed request.
        (
            "too many",
            vec!["mug".to_string(); 1025],
            Code::ResourceExhausted,
        ),
    ] {
        let got = client.encode_text(&texts).await.unwrap_err();
        assert_eq!(got.code(), Some(code), "EncodeText with {what}: {got}");
    }
    let (points, _) = gt(&demo);
    for (what, labels) in [("empty prompt", vec!["sofa".to_string(), " ".to_string()])] {
        let request = pb::TransferPointsRequest {
            scene: "demo".into(),
            label_texts: labels,
            points: points[..4].as_flattened().to_vec(),
            ..Default::default()
        };
        let got = raw
            .clone()
            .transfer_points(tokio_stream::iter(vec![request]))
            .await
            .err();
        let got = got.unwrap_or_else(|| panic!("TransferPoints with {what} succeeded"));
        assert_eq!(
            got.code(),
            Code::InvalidArgument,
            "TransferPoints with {what}: {}",
            got.message()
        );
    }
    let both = pb::TransferPointsRequest {
        scene: "demo".into(),
        label_texts: vec!["sofa".into()],
        labels: Some(pb::LabelEmbeddings {
            data: vec![0.0; 64],
            count: 1,
            dim: 64,
        }),
        points: vec![0.0; 12],
        ..Default::default()
    };
    let got = raw
        .clone()
        .transfer_points(tokio_stream::iter(vec![both]))
        .await
        .unwrap_err();
    assert_eq!(got.code(), Code::InvalidArgument, "{}", got.message());

    // A request whose deadline has passed is stopped, not answered late.
    let mut late = tonic::Request::new(pb::SimilarityRequest {
        scene: "demo".into(),
        query: text("sofa"),
        ..Default::default()
    });
    late.metadata_mut()
        .insert("grpc-timeout", "1n".parse().unwrap());
    let got = match raw.clone().similarity(late).await {
        Err(status) => status,
        Ok(r) => r
            .into_inner()
            .message()
            .await
            .expect_err("a 1 ns deadline was met"),
    };
    assert!(
        matches!(got.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{got:?}"
    );

    // Still serving after all that.
    assert_eq!(client.list_scenes().await.unwrap().len(), 1);
    let ok = client
        .similarity(
            "demo",
            &Query::Text("sofa".into()),
            &SimilarityOptions {
                top_k: Some(1),
                ..Default::default()
            },
        )
        .await;
    assert_eq!(ok.unwrap().voxels.len(), 1);
}

/// The grpcurl lines of README's "Text queries with grpcurl" block, run against a server
/// of the demo scene: the documentation is tested, not just written.
#[test]
fn readme_grpcurl_lines_work() {
    let readme =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../README.md"))
            .unwrap();
    let block = readme
        .split("<!-- grpcurl-examples -->")
        .nth(1)
        .expect("README has a <!-- grpcurl-examples --> block")
        .split("```")
        .nth(1)
        .unwrap();
    let lines: Vec<&str> = block
        .lines()
        .map(str::trim)
        .filter(|l| l.starts_with("grpcurl "))
        .collect();
    assert!(lines.len() >= 6, "{lines:?}");
    for rpc in [
        "EncodeText",
        "Similarity",
        "Mask",
        "TransferPoints",
        "GetScene",
        "ListScenes",
    ] {
        assert!(
            lines
                .iter()
                .any(|l| l.contains(&format!("SceneQuery/{rpc}"))),
            "README shows no grpcurl line for {rpc}"
        );
    }
    let demo = text_scene(0, "demo");
    let server = Server::start_with(&demo.data, &strs(&tower_flags()));
    let grpcurl = grpcurl();
    for line in lines {
        let line = line.replace("127.0.0.1:50051", &server.addr).replacen(
            "grpcurl",
            grpcurl.to_str().unwrap(),
            1,
        );
        let out = Command::new("sh").args(["-c", &line]).output().unwrap();
        let stdout = String::from_utf8_lossy(&out.stdout);
        assert!(
            out.status.success(),
            "{line}\n{}{stdout}",
            String::from_utf8_lossy(&out.stderr)
        );
        // grpcurl prints one JSON object per message; every array in them is numbers.
        let messages: Vec<serde_json::Value> = serde_json::Deserializer::from_str(&stdout)
            .into_iter()
            .collect::<Result<_, _>>()
            .unwrap_or_else(|e| panic!("{line} printed no JSON ({e}):\n{stdout}"));
        let numbers = |m: &serde_json::Value, key: &str| -> Vec<f64> {
            m[key]
                .as_array()
                .unwrap_or_else(|| panic!("{line}: {key} is not an array:\n{stdout}"))
                .iter()
                .map(|v| match v {
                    serde_json::Value::Number(n) => n.as_f64().unwrap(),
                    // proto3 JSON writes 64-bit integers as decimal strings.
                    serde_json::Value::String(s) => s.parse::<u64>().unwrap() as f64,
                    other => panic!("{line}: {key} holds {other}"),
                })
                .collect()
        };
        if line.contains("/Similarity") || line.contains("/Mask") {
            let with_voxels: Vec<_> = messages
                .iter()
                .filter(|m| m.get("voxelIds").is_some())
                .collect();
            assert!(
                !with_voxels.is_empty(),
                "{line} returned no voxels:\n{stdout}"
            );
            for m in with_voxels {
                let n = m["voxelCount"].as_u64().unwrap() as usize;
                assert_eq!(numbers(m, "voxelIds").len(), n, "{line}");
                assert_eq!(numbers(m, "centres").len(), 3 * n, "{line}");
                assert_eq!(numbers(m, "sizes").len(), n, "{line}");
                let scores = numbers(m, "scores");
                assert_eq!(scores.len(), n, "{line}");
                assert!(scores.iter().all(|s| s.is_finite()), "{line}");
            }
        }
        if line.contains("/TransferPoints") {
            assert_eq!(messages.len(), 1, "{stdout}");
            let labels = numbers(&messages[0], "labels");
            assert_eq!(labels.len(), 2, "{stdout}");
            assert!(labels.iter().all(|&l| (0.0..3.0).contains(&l)), "{stdout}");
            assert_eq!(numbers(&messages[0], "scores").len(), 2, "{stdout}");
        }
    }
}

#[test]
fn cli_query_mask_encode_and_text_transfer() {
    let demo = text_scene(0, "demo");
    let server = Server::start_with(&demo.data, &strs(&tower_flags()));
    let url = server.url();
    let dir = demo.data.parent().unwrap();

    let ply = dir.join("sofa.ply");
    let out: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "mask",
        "--server",
        &url,
        "--scene",
        "demo",
        "--text",
        "sofa",
        "--ply",
        ply.to_str().unwrap(),
        "--json",
    ]))
    .unwrap();
    let count = out["count"].as_u64().unwrap();
    assert!(count > 1000, "{out}");
    assert_eq!(
        scene_io::read_points(&ply).unwrap().len() as u64,
        count,
        "PLY holds the mask's voxels"
    );

    let top: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "query", "--server", &url, "--scene", "demo", "--text", "lamp", "--top-k", "4", "--json",
    ]))
    .unwrap();
    assert_eq!(top["voxels"].as_array().unwrap().len(), 4, "{top}");

    // Encode locally and through the server: the same matrix.
    let local = dir.join("local.npy");
    let remote = dir.join("remote.npy");
    let mut args = vec![
        "encode",
        "sofa",
        "trash bin",
        "--out",
        local.to_str().unwrap(),
    ];
    let flags = tower_flags();
    args.extend(strs(&flags));
    lesv_ok(&args);
    lesv_ok(&[
        "encode",
        "sofa",
        "trash bin",
        "--server",
        &url,
        "--out",
        remote.to_str().unwrap(),
    ]);
    let (a, b) = (
        npy::read_f32(&local).unwrap(),
        npy::read_f32(&remote).unwrap(),
    );
    assert_eq!(a.shape, vec![2, 64]);
    assert_eq!(a.data, b.data);

    // Text labels from a list and from a file give the same labels.
    let points = demo.scene.join("gt/points.npy");
    let (p1, p2) = (dir.join("p1.npy"), dir.join("p2.npy"));
    let labels_file = dir.join("labels.txt");
    std::fs::write(
        &labels_file,
        format!("# classes\n{}\n", CLASS_NAMES.join("\n")),
    )
    .unwrap();
    lesv_ok(&[
        "transfer",
        "--server",
        &url,
        "--scene",
        "demo",
        "--points",
        points.to_str().unwrap(),
        "--labels",
        &CLASS_NAMES.join(","),
        "--out",
        p1.to_str().unwrap(),
    ]);
    lesv_ok(&[
        "transfer",
        "--server",
        &url,
        "--scene",
        "demo",
        "--points",
        points.to_str().unwrap(),
        "--labels-file",
        labels_file.to_str().unwrap(),
        "--out",
        p2.to_str().unwrap(),
    ]);
    assert_eq!(npy::read_i32(&p1).unwrap(), npy::read_i32(&p2).unwrap());
    assert!(miou_of(&p1, &demo.scene.join("gt/labels.npy")) >= 0.7);
}

#[test]
fn a_missing_runtime_or_model_is_a_startup_error_that_says_what_to_do() {
    let (dir, _) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().to_str().unwrap();
    let out = lesv(&[
        "serve",
        "--data",
        data,
        "--addr",
        "127.0.0.1:0",
        "--text-model",
        dir.to_str().unwrap(),
        "--onnxruntime",
        "/nonexistent/libonnxruntime.so",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("ONNX Runtime") && err.contains("setup-tools") && !err.contains("panicked"),
        "{err}"
    );

    let empty = tmp.path().join("no-model");
    std::fs::create_dir_all(&empty).unwrap();
    let out = lesv(&[
        "serve",
        "--data",
        data,
        "--addr",
        "127.0.0.1:0",
        "--text-model",
        empty.to_str().unwrap(),
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        err.contains("text_tower.json") && !err.contains("panicked"),
        "{err}"
    );
}
