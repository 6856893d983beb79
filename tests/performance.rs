//! The benchmark and the GPU path from the outside: `lesv bench --quick` runs and its
//! correctness checks hold (never its timings), and a server scanning on the GPU answers
//! as a CPU server does. GPU parts run on any adapter (lavapipe in CI); they skip, saying
//! so, only when there is none, and with LESV_REQUIRE_GPU=1 (.ci/run) they fail instead.

mod common;

use common::{Server, lesv, lesv_ok};
use lesv_client::{Client, Query, ScoreMode, SimilarityOptions};

/// "gpu" when an adapter exists, else "cpu" (or a panic under LESV_REQUIRE_GPU=1).
fn gpu_device(test: &str) -> &'static str {
    match lesv_gpu::Gpu::shared() {
        Ok(gpu) => {
            eprintln!("{test}: GPU {}", gpu.name());
            "gpu"
        }
        Err(e) if std::env::var("LESV_REQUIRE_GPU").as_deref() == Ok("1") => {
            panic!("{test}: LESV_REQUIRE_GPU=1 but {e}")
        }
        Err(e) => {
            eprintln!("{test}: GPU parts SKIPPED: {e}");
            "cpu"
        }
    }
}

#[test]
fn quick_bench_runs_every_part_and_its_checks_hold() {
    let device = gpu_device("bench");
    let scratch = tempfile::tempdir().unwrap();
    let out = lesv_ok(&[
        "bench",
        "--quick",
        "--json",
        "--device",
        device,
        "--scratch",
        scratch.path().to_str().unwrap(),
    ]);
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    let scan = report["scan"].as_array().unwrap();
    assert_eq!(scan.len(), 2, "{report}");
    for row in scan {
        for key in ["floor_ms", "f16_top_ms", "f16_efficiency", "int8_top_ms"] {
            assert!(row[key].as_f64().unwrap() > 0.0, "{key}: {row}");
        }
    }
    let fusion = &report["fusion"];
    assert!(
        fusion["room"]["voxels"].as_u64().unwrap() > 10_000,
        "{fusion}"
    );
    assert!(fusion["room"]["miou"].as_f64().unwrap() > 0.7, "{fusion}");
    assert!(
        fusion["large"]["voxels"].as_u64().unwrap() > fusion["room"]["voxels"].as_u64().unwrap()
    );
    // The fusing stage's two ceilings, at the room's D.
    let floors = &fusion["floors"];
    assert_eq!(floors["dim"], fusion["room"]["dim"], "{floors}");
    assert_eq!(floors["dim"].as_u64(), Some(64), "{floors}");
    for ceiling in ["blend_samples_per_second", "sums_samples_per_second"] {
        let rate = floors[ceiling].as_f64().unwrap();
        assert!(rate.is_finite() && rate > 1e5, "{ceiling}: {floors}");
    }
    let memory = &report["memory"];
    assert!(memory["shard_bytes"].as_u64().unwrap() > 0, "{memory}");
    let checks = report["checks"].as_array().unwrap();
    assert!(checks.iter().all(|c| c["ok"] == true), "{checks:?}");
    let names: Vec<&str> = checks.iter().map(|c| c["name"].as_str().unwrap()).collect();
    assert!(
        names.iter().any(|n| n.starts_with("int8 point-transfer")),
        "{names:?}"
    );
    if device == "gpu" {
        assert!(
            names.iter().any(|n| n.starts_with("gpu scan = cpu scan")),
            "{names:?}"
        );
        assert!(
            names.iter().any(|n| n.starts_with("gpu fusion")),
            "{names:?}"
        );
        assert!(fusion["room_gpu"]["device"].as_str().unwrap() != "cpu");
    }
    // Nothing is left in the scratch directory.
    assert_eq!(std::fs::read_dir(scratch.path()).unwrap().count(), 0);
}

#[test]
fn bench_rejects_bad_sizes_and_devices() {
    let out = lesv(&["bench", "--sizes", "12x", "--no-fusion", "--no-memory"]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("not a count"),
        "{out:?}"
    );
    let out = lesv(&["bench", "--device", "tpu"]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("auto, cpu or gpu"));
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_server_scanning_on_the_gpu_answers_as_the_cpu_server_does() {
    let device = gpu_device("serve --device");
    if device == "cpu" {
        return;
    }
    let tmp = tempfile::tempdir().unwrap();
    for (id, encoding) in [
        ("f", lesv_volume::FeatureEncoding::F16),
        ("q", lesv_volume::FeatureEncoding::Int8),
    ] {
        lesv_volume::write_random_volume_as(
            &tmp.path().join("scenes"),
            id,
            20_000,
            32,
            7_000,
            4,
            encoding,
        )
        .unwrap();
    }
    let cpu = Server::start_with(tmp.path(), &["--device", "cpu", "--no-jobs"]);
    let gpu = Server::start_with(tmp.path(), &["--device", "gpu", "--no-jobs"]);
    let mut a = Client::connect(&cpu.url()).await.unwrap();
    let mut b = Client::connect(&gpu.url()).await.unwrap();
    let query = Query::Embedding((0..32).map(|i| ((i * 7) % 5) as f32 - 2.0).collect());
    for scene in ["f", "q"] {
        for options in [
            SimilarityOptions {
                top_k: Some(50),
                ..Default::default()
            },
            SimilarityOptions {
                mode: ScoreMode::Normalized,
                min_score: Some(0.8),
                ..Default::default()
            },
            SimilarityOptions {
                mode: ScoreMode::Relevancy,
                top_k: Some(20),
                negatives: vec![Query::Embedding(vec![1.0; 32])],
                ..Default::default()
            },
        ] {
            let x = a.similarity(scene, &query, &options).await.unwrap();
            let y = b.similarity(scene, &query, &options).await.unwrap();
            assert!(!x.voxels.is_empty());
            // int8 on the CPU may quantise the query (VNNI): near ties may swap.
            let shared = x
                .voxels
                .ids
                .iter()
                .filter(|id| y.voxels.ids.contains(id))
                .count();
            let need = if scene == "f" {
                x.voxels.len()
            } else {
                x.voxels.len() * 9 / 10
            };
            assert!(
                shared >= need,
                "{scene} {options:?}: {shared} of {} shared",
                x.voxels.len()
            );
            if scene == "f" {
                for (s, t) in x.voxels.scores.iter().zip(&y.voxels.scores) {
                    assert!((s - t).abs() < 1e-4, "{s} vs {t}");
                }
            }
        }
    }
}
