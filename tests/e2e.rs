//! End to end: the real `lesv` binary, a real server process on loopback, real files.

mod common;

use std::process::Command;

use common::*;
use lesv_client::{Client, Labels, TransferOptions};
use lesv_scene::npy;

#[test]
fn fuse_serve_transfer_scores_the_synthetic_room_and_the_depth_weight_matters() {
    let demo = demo_scene(0);
    let report = fuse(
        &demo.scene,
        &demo.data,
        "room",
        &["--json", "--batch-voxels", "30000"],
    );
    let report: serde_json::Value = serde_json::from_str(&report).unwrap();
    assert!(report["shard_count"].as_u64().unwrap() > 1, "{report}");
    fuse(
        &demo.scene,
        &demo.data,
        "room-noweight",
        &["--no-depth-weight"],
    );
    let server = Server::start(&demo.data);
    let gt = demo.scene.join("gt");
    let mut scores = Vec::new();
    for id in ["room", "room-noweight"] {
        let pred = demo.data.join(format!("{id}.npy"));
        let out = lesv_ok(&[
            "transfer",
            "--server",
            &server.url(),
            "--scene",
            id,
            "--points",
            gt.join("points.npy").to_str().unwrap(),
            "--label-embeddings",
            gt.join("label_embeddings.npy").to_str().unwrap(),
            "--out",
            pred.to_str().unwrap(),
            "--json",
        ]);
        let summary: serde_json::Value = serde_json::from_str(&out).unwrap();
        // Confidence drops voxels that only pixels far off the mesh see; a handful of
        // ground-truth points may lose every voxel within reach (9 of 65 909 on seed 0).
        let unlabelled = summary["unlabelled"].as_u64().unwrap();
        assert!(unlabelled * 2000 < 65_909, "{summary}");
        scores.push(miou_of(&pred, &gt.join("labels.npy")));
    }
    eprintln!(
        "mIoU: depth-weighted {:.3}, unweighted {:.3}",
        scores[0], scores[1]
    );
    assert!(scores[0] >= 0.70, "mIoU {:.3} below 0.70", scores[0]);
    assert!(
        scores[0] > scores[1] + 0.02,
        "depth weight {:.3} vs none {:.3}",
        scores[0],
        scores[1]
    );

    // `lesv miou` agrees with the library computation.
    let m: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "miou",
        demo.data.join("room.npy").to_str().unwrap(),
        gt.join("labels.npy").to_str().unwrap(),
        "--classes",
        "12",
        "--json",
    ]))
    .unwrap();
    assert!((m["miou"].as_f64().unwrap() - scores[0]).abs() < 1e-9);

    let listed: serde_json::Value =
        serde_json::from_str(&lesv_ok(&["scenes", "--server", &server.url(), "--json"])).unwrap();
    let ids: Vec<&str> = listed
        .as_array()
        .unwrap()
        .iter()
        .map(|s| s["scene_id"].as_str().unwrap())
        .collect();
    assert_eq!(ids, ["room", "room-noweight"]);
}

#[test]
fn transfer_reads_ply_points_and_returns_features_on_request() {
    let demo = demo_scene(3);
    fuse(&demo.scene, &demo.data, "s", &[]);
    let (_, truth) = npy::read_i32(&demo.scene.join("gt/labels.npy")).unwrap();
    let points = lesv_scene::read_points(&demo.scene.join("gt/points.npy")).unwrap();
    let ply = demo.data.join("points.ply");
    let colours = vec![[0u8; 3]; points.len()];
    lesv_scene::ply::write_coloured_points(&ply, &points, &colours).unwrap();
    let server = Server::start(&demo.data);
    let (pred, feats) = (demo.data.join("p.npy"), demo.data.join("f.npy"));
    lesv_ok(&[
        "transfer",
        "--server",
        &server.url(),
        "--scene",
        "s",
        "--points",
        ply.to_str().unwrap(),
        "--label-embeddings",
        demo.scene.join("gt/label_embeddings.npy").to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
        "--features-out",
        feats.to_str().unwrap(),
    ]);
    let (_, p) = npy::read_i32(&pred).unwrap();
    assert_eq!(p.len(), truth.len());
    assert!(
        lesv_eval::mean_iou(&p, &truth, 12).0 >= 0.70,
        "unseen seed 3 scores too"
    );
    let f = npy::read_f32(&feats).unwrap();
    assert_eq!(f.shape, vec![truth.len(), 64]);
    let norm: f32 = f.data[..64].iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!(
        (norm - 1.0).abs() < 1e-3,
        "features come back normalised, norm {norm}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_requests_get_the_right_status_codes_and_say_why() {
    let tmp = tempfile::tempdir().unwrap();
    lesv_volume::write_random_volume(&tmp.path().join("scenes"), "r", 5_000, 16, 5_000, 1).unwrap();
    let server = Server::start(tmp.path());
    let mut client = Client::connect(&server.url()).await.unwrap();
    let labels = Labels::new(2, 16, vec![0.25; 32]).unwrap();
    let point = [[0.0f32, 0.0, 0.0]];

    let err = client.get_scene("missing").await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::NotFound));
    assert!(err.to_string().contains("\"missing\""), "{err}");
    let err = client
        .transfer_points("missing", &point, &labels, Default::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::NotFound));

    let nan = [[0.0, f32::NAN, 1.0]];
    let err = client
        .transfer_points("r", &nan, &labels, Default::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
    assert!(err.to_string().contains("point 0 is not finite"), "{err}");

    let err = client
        .transfer_points("r", &[], &labels, Default::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
    assert!(err.to_string().contains("empty"), "{err}");

    let wide = Labels::new(2, 8, vec![0.5; 16]).unwrap();
    let err = client
        .transfer_points("r", &point, &wide, Default::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));
    assert!(
        err.to_string().contains("8 wide") && err.to_string().contains("16-dimensional"),
        "{err}"
    );

    let err = client
        .transfer_points(
            "r",
            &point,
            &labels,
            TransferOptions {
                k: 1000,
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::InvalidArgument));

    // The second chunk being bad fails the stream with that chunk named.
    let mut points = vec![[1.0f32, 1.0, 1.0]; 10];
    points[7] = [f32::INFINITY, 0.0, 0.0];
    let err = client
        .transfer_points(
            "r",
            &points,
            &labels,
            TransferOptions {
                chunk_points: 5,
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
    assert!(
        err.to_string().contains("chunk 1") && err.to_string().contains("point 2"),
        "{err}"
    );

    // Crafted on the wire: a flat xyz list that is not whole triples, and a label matrix
    // whose numbers do not fill count x dim.
    use lesv_proto::v1 as pb;
    let crafted = [
        (
            pb::TransferPointsRequest {
                scene: "r".into(),
                label_texts: vec![],
                labels: Some(pb::LabelEmbeddings {
                    data: vec![0.25; 32],
                    count: 2,
                    dim: 16,
                }),
                points: vec![1.0, 2.0, 3.0, 4.0],
                ..Default::default()
            },
            "not a whole number of x, y, z triples",
        ),
        (
            pb::TransferPointsRequest {
                scene: "r".into(),
                labels: Some(pb::LabelEmbeddings {
                    data: vec![0.25; 31],
                    count: 2,
                    dim: 16,
                }),
                points: vec![1.0, 2.0, 3.0],
                ..Default::default()
            },
            "32",
        ),
    ];
    for (request, says) in crafted {
        let err = client
            .raw()
            .transfer_points(tokio_stream::iter(vec![request]))
            .await;
        let status = match err {
            Err(status) => status,
            Ok(response) => {
                let mut stream = response.into_inner();
                stream
                    .message()
                    .await
                    .expect_err("a crafted request was answered")
            }
        };
        assert_eq!(status.code(), tonic::Code::InvalidArgument, "{status:?}");
        assert!(status.message().contains(says), "{}", status.message());
    }

    // Good requests still work on the same connection after all that.
    let ok = client
        .transfer_points("r", &points[..5], &labels, Default::default())
        .await
        .unwrap();
    assert_eq!(ok.labels.len(), 5);
}

#[tokio::test(flavor = "multi_thread")]
async fn corrupt_shard_is_data_loss_and_a_new_volume_is_served_without_restart() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "bad", 3_000, 8, 1_000, 1).unwrap();
    let shard = scenes.join("bad/shard-00001.lsv");
    let mut bytes = std::fs::read(&shard).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0xff;
    std::fs::write(&shard, bytes).unwrap();
    let server = Server::start(tmp.path());
    let mut client = Client::connect(&server.url()).await.unwrap();
    let err = client.get_scene("bad").await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::DataLoss));
    assert!(
        err.to_string().contains("shard-00001.lsv") && err.to_string().contains("checksum"),
        "{err}"
    );
    assert!(
        client.list_scenes().await.unwrap().is_empty(),
        "a corrupt scene is not listed as servable"
    );

    // Publish a good volume while the server runs: the rescan picks it up.
    lesv_volume::write_random_volume(&scenes, "late", 2_000, 8, 1_000, 2).unwrap();
    let mut found = false;
    for _ in 0..50 {
        if client.get_scene("late").await.is_ok() {
            found = true;
            break;
        }
        tokio::time::sleep(std::time::Duration::from_millis(100)).await;
    }
    assert!(found, "volume published after start was not served");
    assert_eq!(client.get_scene("late").await.unwrap().voxel_count, 2_000);
}

#[test]
fn grpcurl_lists_the_services_and_health_is_serving() {
    let grpcurl = grpcurl();
    let tmp = tempfile::tempdir().unwrap();
    lesv_volume::write_random_volume(&tmp.path().join("scenes"), "r", 100, 4, 100, 1).unwrap();
    let server = Server::start(tmp.path());
    let run = |args: &[&str]| {
        let out = Command::new(&grpcurl).args(args).output().unwrap();
        assert!(
            out.status.success(),
            "grpcurl {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let list = run(&["-plaintext", &server.addr, "list"]);
    assert!(
        list.contains("lesv.v1.SceneQuery") && list.contains("grpc.health.v1.Health"),
        "{list}"
    );
    let health = run(&["-plaintext", &server.addr, "grpc.health.v1.Health/Check"]);
    assert!(health.contains("SERVING"), "{health}");
    let scene = run(&[
        "-plaintext",
        "-d",
        r#"{"scene":"r"}"#,
        &server.addr,
        "lesv.v1.SceneQuery/GetScene",
    ]);
    assert!(scene.contains("\"voxelCount\": \"100\""), "{scene}");
}

#[test]
fn cli_errors_name_the_problem_and_exit_nonzero() {
    let tmp = tempfile::tempdir().unwrap();
    let out = lesv(&[
        "fuse",
        tmp.path().join("nowhere").to_str().unwrap(),
        "--data",
        tmp.path().to_str().unwrap(),
        "--scene-id",
        "x",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(stderr.contains("transforms.json"), "{stderr}");

    let demo = demo_scene(1);
    let bad_id = lesv(&[
        "fuse",
        demo.scene.to_str().unwrap(),
        "--data",
        demo.data.to_str().unwrap(),
        "--scene-id",
        "../up",
    ]);
    assert!(!bad_id.status.success());
    assert!(String::from_utf8_lossy(&bad_id.stderr).contains("scene id"));

    // A feature map with a NaN: the error names the frame and the cell.
    let feature = demo.scene.join("features/frame_00002.npy");
    let mut array = npy::read_f32(&feature).unwrap();
    array.data[5 * 64 + 3] = f32::NAN;
    npy::write_f32(&feature, &array.shape, &array.data).unwrap();
    let out = lesv(&[
        "fuse",
        demo.scene.to_str().unwrap(),
        "--data",
        demo.data.to_str().unwrap(),
        "--scene-id",
        "x",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("frame 2") && stderr.contains("NaN") && stderr.contains("channel 3"),
        "{stderr}"
    );
    assert!(
        !demo.data.join("scenes/x").exists(),
        "a failed fusion publishes nothing"
    );
}

#[test]
#[ignore = "benchmark: writes ~1.1 GB; run with --ignored --nocapture"]
fn store_write_peak_memory_does_not_grow_with_volume_size() {
    let tmp = tempfile::tempdir().unwrap();
    let peak = |voxels: usize| -> u64 {
        let out = lesv_ok(&[
            "bench-write",
            "--data",
            tmp.path().to_str().unwrap(),
            "--voxels",
            &voxels.to_string(),
        ]);
        let v: serde_json::Value = serde_json::from_str(&out).unwrap();
        v["peak_rss_bytes"].as_u64().unwrap()
    };
    let small = peak(1_000_000);
    let large = peak(8_000_000);
    let growth = large as f64 / small as f64 - 1.0;
    println!(
        "peak RSS: 1M voxels {:.1} MiB, 8M voxels {:.1} MiB (+{:.1}%)",
        small as f64 / 1048576.0,
        large as f64 / 1048576.0,
        growth * 100.0
    );
    assert!(growth <= 0.20, "peak RSS grew {:.1}%", growth * 100.0);
}

#[tokio::test(flavor = "multi_thread")]
async fn packed_volume_dropped_into_scenes_is_unpacked_to_the_cache_and_served() {
    let tmp = tempfile::tempdir().unwrap();
    let source = tmp.path().join("source");
    lesv_volume::write_random_volume(&source, "packed", 4_000, 8, 1_500, 5).unwrap();
    let data = tmp.path().join("data");
    std::fs::create_dir_all(data.join("scenes")).unwrap();
    let archive = data.join("scenes/packed.lesv.tar.zst");
    lesv_ok(&[
        "pack",
        source.join("packed").to_str().unwrap(),
        archive.to_str().unwrap(),
    ]);
    let server = Server::start(&data);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let info = client.get_scene("packed").await.unwrap();
    assert_eq!(
        (info.voxel_count, info.shard_count, info.feature_dim),
        (4_000, 3, 8)
    );
    assert!(data.join("cache/packed/manifest.json").is_file());
    // The served features are the packed ones: transfer at a voxel centre returns its feature.
    let volume = lesv_volume::Volume::open(&source.join("packed")).unwrap();
    let key = lesv_volume::VoxelKey::decode(volume.shards()[1].keys()[10]).unwrap();
    let centre = volume.root_cube().centre_f32(key).to_array();
    let expected: Vec<f32> = volume.shards()[1].feature(10);
    let labels = Labels::new(1, 8, expected.clone()).unwrap();
    let options = TransferOptions {
        k: 1,
        return_features: true,
        ..Default::default()
    };
    let out = client
        .transfer_points("packed", &[centre], &labels, options)
        .await
        .unwrap();
    assert_eq!(out.labels, vec![0]);
    assert!(
        (out.scores[0] - 1.0).abs() < 1e-3,
        "score {}",
        out.scores[0]
    );
    for (a, b) in out.features.iter().zip(&expected) {
        assert!((a - b).abs() < 2e-3);
    }
}

#[test]
fn on_noisy_depth_confidence_raises_miou_and_multi_level_tsdf_leaves_fewer_holes() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("noisy");
    lesv_ok(&[
        "demo-scene",
        "--out",
        scene.to_str().unwrap(),
        "--seed",
        "0",
        "--depth-noise",
        "0.01",
        "--depth-dropout",
        "0.03",
        "--flying-pixels",
        "0.5",
    ]);
    let mesh = tmp.path().join("mesh.ply");
    let demo = Demo {
        data: tmp.path().join("data"),
        scene,
        _tmp: tmp,
    };
    let fuse = |id: &str, extra: &[&str]| -> serde_json::Value {
        let args = [&["--json"], extra].concat();
        serde_json::from_str(&common::fuse(&demo.scene, &demo.data, id, &args)).unwrap()
    };
    let on = fuse("on", &["--mesh", mesh.to_str().unwrap()]);
    let off = fuse("off", &["--no-confidence"]);
    let finest = fuse("finest", &["--tsdf-levels", "1"]);
    assert!(
        off["geometry"].is_null(),
        "no confidence, no mesh asked: no geometry stage"
    );
    let boundary =
        |r: &serde_json::Value, what: &str| r["geometry"]["mesh_boundary"][what].as_u64().unwrap();
    // Seed 0 measured: 5 409 holes / 56 616 open edges vs 8 279 / 117 487.
    assert!(
        boundary(&on, "holes") < boundary(&finest, "holes")
            && boundary(&on, "boundary_edges") * 3 / 2 < boundary(&finest, "boundary_edges"),
        "multi-level {:?} vs finest level alone {:?}",
        on["geometry"]["mesh_boundary"],
        finest["geometry"]["mesh_boundary"]
    );
    let vertices = on["geometry"]["mesh_vertices"].as_u64().unwrap();
    assert_eq!(
        lesv_scene::read_points(&mesh).unwrap().len() as u64,
        vertices,
        "the PLY holds the mesh"
    );

    let server = Server::start(&demo.data);
    let (with, without) = (
        served_miou(&server, "on", &demo),
        served_miou(&server, "off", &demo),
    );
    assert!(
        with > without + 0.005,
        "mIoU with confidence {with:.4}, without {without:.4}"
    );
    assert!(with > 0.75, "{with}");
}
