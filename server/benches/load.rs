//! Load test: `cargo bench -p lesv-server --bench load` (after scripts/setup-tools).
//!
//! A real `lesv serve` with the tiny text tower serves the demo room while a fusion job
//! of a second room runs; 64 clients each send 200 mixed calls (text Similarity top-10,
//! text Mask, TransferPoints of 1 000 points, EncodeText, GetScene) over loopback. Prints
//! p50 / p99 latency per kind and overall, and the errors by code: anything but
//! deliberate shedding (RESOURCE_EXHAUSTED) fails the run. `LESV_LOAD_CLIENTS` and
//! `LESV_LOAD_CALLS` change the size.

mod common;

use std::io::{BufRead, BufReader};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::{LESV, lesv};
use lesv_client::{Client, FusionOptions, Labels, MaskOptions, Query, SimilarityOptions};

fn percentile(sorted: &[Duration], p: f64) -> Duration {
    sorted[((sorted.len() - 1) as f64 * p).round() as usize]
}

fn main() {
    let clients: usize = std::env::var("LESV_LOAD_CLIENTS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(64);
    let calls: usize = std::env::var("LESV_LOAD_CALLS")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(200);
    let (text_dir, runtime_lib) = lesv_models::text::dev_tiny_tower();
    assert!(
        text_dir.join("text_tower.json").exists(),
        "run scripts/setup-tools first"
    );
    let tmp = tempfile::tempdir().unwrap();
    let (scene, other, data) = (
        tmp.path().join("room"),
        tmp.path().join("other"),
        tmp.path().join("data"),
    );
    let text = [
        "--text-model",
        text_dir.to_str().unwrap(),
        "--onnxruntime",
        runtime_lib.to_str().unwrap(),
    ];
    eprintln!("building and fusing the room ...");
    let mut args = vec!["demo-scene", "--out", scene.to_str().unwrap()];
    args.extend(text);
    lesv(&args);
    let mut args = vec![
        "demo-scene",
        "--out",
        other.to_str().unwrap(),
        "--seed",
        "1",
    ];
    args.extend(text);
    lesv(&args);
    lesv(&[
        "fuse",
        scene.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--scene-id",
        "room",
    ]);
    let mut child = Command::new(LESV)
        .args([
            "serve",
            "--data",
            data.to_str().unwrap(),
            "--addr",
            "127.0.0.1:0",
            "--allow-root",
            tmp.path().to_str().unwrap(),
        ])
        .args(text)
        .env("RUST_LOG", "warn")
        .stdout(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let addr = loop {
        let line = lines.next().unwrap().unwrap();
        if let Some(a) = line.strip_prefix("lesv: listening on ") {
            break a.to_string();
        }
    };
    let url = format!("http://{addr}");
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()
        .unwrap();
    let points: Vec<[f32; 3]> = lesv_scene::read_points(&scene.join("gt/points.npy")).unwrap();
    let points: Vec<[f32; 3]> = points.into_iter().step_by(60).take(1000).collect();
    let (results, wall, job) = runtime.block_on(async {
        let mut control = Client::connect(&url).await.unwrap();
        // Fine voxels, so that the job runs through the whole load.
        let job = control
            .submit_fusion(
                other.to_str().unwrap(),
                "other",
                FusionOptions {
                    voxel_size: Some(0.012),
                    ..Default::default()
                },
            )
            .await
            .unwrap();
        let started = Instant::now();
        let mut tasks = Vec::new();
        for c in 0..clients {
            let (url, points) = (url.clone(), points.clone());
            tasks.push(tokio::spawn(async move {
                let mut client = Client::connect(&url).await.unwrap();
                let labels =
                    Labels::texts(vec!["sofa".into(), "table".into(), "floor".into()]).unwrap();
                let mut out: Vec<(&'static str, Duration, Option<tonic::Code>)> = Vec::new();
                for i in 0..calls {
                    let t = Instant::now();
                    let (kind, result) = match (c + i) % 5 {
                        0 => (
                            "similarity",
                            client
                                .similarity(
                                    "room",
                                    &Query::Text("sofa".into()),
                                    &SimilarityOptions {
                                        top_k: Some(10),
                                        ..Default::default()
                                    },
                                )
                                .await
                                .map(|_| ()),
                        ),
                        1 => (
                            "mask",
                            client
                                .mask(
                                    "room",
                                    &Query::Text("table".into()),
                                    &MaskOptions::default(),
                                )
                                .await
                                .map(|_| ()),
                        ),
                        2 => (
                            "transfer",
                            client
                                .transfer_points("room", &points, &labels, Default::default())
                                .await
                                .map(|_| ()),
                        ),
                        3 => (
                            "encode",
                            client
                                .encode_text(&[format!("object {}", i % 7)])
                                .await
                                .map(|_| ()),
                        ),
                        _ => ("get_scene", client.get_scene("room").await.map(|_| ())),
                    };
                    out.push((
                        kind,
                        t.elapsed(),
                        result
                            .err()
                            .map(|e| e.code().unwrap_or(tonic::Code::Unknown)),
                    ));
                }
                out
            }));
        }
        let mut all = Vec::new();
        for t in tasks {
            all.extend(t.await.unwrap());
        }
        let wall = started.elapsed();
        let job = control.get_job(&job.id).await.unwrap();
        (all, wall, job)
    });
    child.kill().ok();
    child.wait().ok();
    println!(
        "\n{clients} clients x {calls} calls = {} calls in {:.1} s ({:.0} calls/s); fusion job meanwhile: {:?} at {:.0} %",
        results.len(),
        wall.as_secs_f64(),
        results.len() as f64 / wall.as_secs_f64(),
        job.state(),
        job.fraction * 100.0
    );
    println!(
        "{:<12} {:>7} {:>10} {:>10} {:>8}",
        "kind", "calls", "p50 ms", "p99 ms", "errors"
    );
    let mut kinds: Vec<&str> = results.iter().map(|r| r.0).collect();
    kinds.sort();
    kinds.dedup();
    kinds.push("all");
    let mut unexpected = 0;
    for kind in kinds {
        let mine: Vec<_> = results
            .iter()
            .filter(|r| kind == "all" || r.0 == kind)
            .collect();
        let mut times: Vec<Duration> = mine.iter().map(|r| r.1).collect();
        times.sort();
        let errors: Vec<tonic::Code> = mine.iter().filter_map(|r| r.2).collect();
        if kind != "all" {
            unexpected += errors
                .iter()
                .filter(|c| **c != tonic::Code::ResourceExhausted)
                .count();
        }
        println!(
            "{kind:<12} {:>7} {:>10.2} {:>10.2} {:>8}",
            mine.len(),
            percentile(&times, 0.5).as_secs_f64() * 1e3,
            percentile(&times, 0.99).as_secs_f64() * 1e3,
            errors.len()
        );
    }
    assert_eq!(unexpected, 0, "errors other than shedding under load");
    println!("errors other than deliberate shedding: 0");
}
