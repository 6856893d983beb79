//! End to end for fusion jobs: a real server process with its SQLite queue, real scene
//! directories, killed and restarted.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use lesv_client::{Client, FusionOptions, JobState};
use tonic::Code;

/// A server whose jobs may read scenes under `root`.
fn job_server(data: &Path, root: &Path) -> Server {
    Server::start_with(data, &["--allow-root", root.to_str().unwrap()])
}

fn slow_options() -> FusionOptions {
    // Fine voxels in small batches: hundreds of batches, so that the job runs for seconds.
    FusionOptions {
        batch_voxels: Some(1500),
        voxel_size: Some(0.01),
        ..Default::default()
    }
}

/// How long a job test waits for a state.
const JOB_WAIT: Duration = Duration::from_secs(120);

#[tokio::test(flavor = "multi_thread")]
async fn a_job_killed_with_its_server_finishes_after_restart_and_publishes_once() {
    let demo = demo_scene(0);
    let root = demo.scene.parent().unwrap();
    let mut server = job_server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let job = client
        .submit_fusion(demo.scene.to_str().unwrap(), "room", slow_options())
        .await
        .unwrap();
    assert_eq!(job.state(), JobState::Queued);
    // Past voxel allocation, inside the geometry stage or later.
    let running = wait_for_job(&mut client, &job.id, "a running job", JOB_WAIT, |j| {
        j.state() == JobState::Running && j.fraction >= 0.15
    })
    .await;
    assert!(!running.stage.is_empty(), "{running:?}");
    // Queries are answered while the job runs.
    assert!(client.list_scenes().await.unwrap().is_empty());

    server.child.kill().unwrap(); // SIGKILL: no chance to clean up
    server.child.wait().unwrap();
    drop(server);
    let server = job_server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let done = wait_for_job(&mut client, &job.id, "the re-run", JOB_WAIT, |j| {
        j.state() != JobState::Running && j.state() != JobState::Queued
    })
    .await;
    assert_eq!(done.state(), JobState::Succeeded, "{}", done.message);
    assert_eq!(done.attempts, 2);
    let result = done.result.unwrap();
    // Published once, complete, and served without another restart.
    assert_eq!(dir_names(&demo.data.join("scenes")), ["room"]);
    lesv_ok(&["verify", demo.data.join("scenes/room").to_str().unwrap()]);
    let scene = client.get_scene("room").await.unwrap();
    assert_eq!(scene.voxel_count, result.voxel_count);
}

#[tokio::test(flavor = "multi_thread")]
async fn two_watchers_see_the_same_events_and_leaving_does_not_stop_the_job() {
    let demo = demo_scene(1);
    let root = demo.scene.parent().unwrap();
    let server = job_server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let scene = demo.scene.to_str().unwrap();
    // The first job keeps the single worker busy, so the second is queued while we subscribe.
    let first = client
        .submit_fusion(scene, "first", slow_options())
        .await
        .unwrap();
    let second = client
        .submit_fusion(scene, "second", FusionOptions::default())
        .await
        .unwrap();
    let a = client.clone().watch_job(&second.id).await.unwrap();
    let b = client.clone().watch_job(&second.id).await.unwrap();
    // A third watcher of the first job leaves after one event.
    let mut leaver = client.clone().watch_job(&first.id).await.unwrap();
    assert!(leaver.message().await.unwrap().is_some());
    drop(leaver);

    let collect = |mut s: tonic::Streaming<lesv_client::JobEvent>| async move {
        let mut seen = Vec::new();
        while let Some(e) = s.message().await.unwrap() {
            let j = e.job.unwrap();
            seen.push((j.state(), j.stage.clone(), j.fraction.to_bits(), j.voxels));
        }
        seen
    };
    let (seen_a, seen_b) = tokio::join!(collect(a), collect(b));
    assert_eq!(seen_a, seen_b, "watchers saw different events");
    assert_eq!(seen_a.first().unwrap().0, JobState::Queued);
    assert_eq!(seen_a.last().unwrap().0, JobState::Succeeded);
    for stage in ["tsdf: integrating", "rendering mesh depth", "fusing"] {
        assert!(
            seen_a.iter().any(|e| e.1 == stage),
            "no {stage:?} event: {seen_a:?}"
        );
    }
    let first = wait_for_job(&mut client, &first.id, "the first job", JOB_WAIT, |j| {
        j.state() == JobState::Succeeded
    })
    .await;
    assert!(first.result.is_some());
}

#[tokio::test(flavor = "multi_thread")]
async fn bad_submissions_are_refused_and_unknown_jobs_are_not_found() {
    let demo = demo_scene(2);
    let root = demo.scene.parent().unwrap();
    let server = job_server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let elsewhere = tempfile::tempdir().unwrap();
    let cases = [
        (root.join("no-such-scene"), "room"),
        (elsewhere.path().to_path_buf(), "room"),
        (root.to_path_buf(), "room"), // a directory without transforms.json
        (demo.scene.clone(), "bad/id"),
    ];
    for (source, id) in cases {
        let err = client
            .submit_fusion(source.to_str().unwrap(), id, FusionOptions::default())
            .await
            .unwrap_err();
        assert_eq!(
            err.code(),
            Some(Code::InvalidArgument),
            "{source:?} {id}: {err}"
        );
    }
    let err = client
        .submit_fusion(
            demo.scene.to_str().unwrap(),
            "room",
            FusionOptions {
                beta: Some(-1.0),
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::InvalidArgument), "{err}");
    assert!(
        client
            .list_jobs(JobState::Unspecified, 0)
            .await
            .unwrap()
            .is_empty(),
        "a refused job was queued"
    );
    for err in [
        client.get_job("job-nope").await.unwrap_err(),
        client.cancel_job("job-nope").await.unwrap_err(),
    ] {
        assert_eq!(err.code(), Some(Code::NotFound), "{err}");
    }
    assert_eq!(
        client.get_job("").await.unwrap_err().code(),
        Some(Code::InvalidArgument)
    );
}

#[test]
fn cli_submit_watch_list_and_cancel() {
    let demo = demo_scene(3);
    let root = demo.scene.parent().unwrap();
    let server = job_server(&demo.data, root);
    let url = server.url();
    let scene = demo.scene.to_str().unwrap();
    // Not a terminal: one line per event, exit 0 on success.
    let out = lesv_ok(&[
        "jobs",
        "--server",
        &url,
        "submit",
        scene,
        "--scene-id",
        "cli",
        "--watch",
    ]);
    let lines: Vec<&str> = out.lines().collect();
    assert!(lines.len() >= 3, "{out}");
    assert!(lines.last().unwrap().contains("succeeded"), "{out}");
    let listed: serde_json::Value =
        serde_json::from_str(&lesv_ok(&["jobs", "--server", &url, "list", "--json"])).unwrap();
    assert_eq!(listed.as_array().unwrap().len(), 1);
    assert_eq!(listed[0]["state"], "succeeded");

    // A second job, cancelled while it runs: watch then fails with exit code 1.
    let job: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "jobs",
        "--server",
        &url,
        "--json",
        "submit",
        scene,
        "--scene-id",
        "cancelled",
        "--batch-voxels",
        "1000",
    ]))
    .unwrap();
    let id = job["id"].as_str().unwrap();
    let cancelled: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "jobs", "--server", &url, "--json", "cancel", id,
    ]))
    .unwrap();
    assert!(
        ["cancelled", "running"].contains(&cancelled["state"].as_str().unwrap()),
        "{cancelled}"
    );
    let watched = lesv(&["jobs", "--server", &url, "watch", id]);
    assert!(!watched.status.success());
    assert!(String::from_utf8_lossy(&watched.stderr).contains("cancelled"));
    assert!(!demo.data.join("scenes/cancelled").exists());
}

#[tokio::test(flavor = "multi_thread")]
async fn a_server_without_jobs_writes_no_database_and_says_so() {
    let tmp = tempfile::tempdir().unwrap();
    lesv_volume::write_random_volume(&tmp.path().join("scenes"), "r", 100, 4, 100, 1).unwrap();
    let server = Server::start_with(tmp.path(), &["--no-jobs"]);
    let mut client = Client::connect(&server.url()).await.unwrap();
    assert_eq!(client.list_scenes().await.unwrap().len(), 1);
    let err = client
        .list_jobs(JobState::Unspecified, 0)
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::Unimplemented), "{err}");
    assert!(!tmp.path().join("jobs.db").exists());
}

/// The tiny image tower `scripts/setup-tools` makes, or a panic saying so.
fn tiny_image_tower() -> std::path::PathBuf {
    let dir = lesv_models::features::dev_tiny_image_tower();
    assert!(
        dir.join("image_tower.json").exists(),
        "the tiny image tower is missing ({}): run scripts/setup-tools",
        dir.display()
    );
    dir
}

#[tokio::test(flavor = "multi_thread")]
async fn an_image_only_scene_is_extracted_fused_and_queried_by_text() {
    let demo = demo_scene_with(0, &["--no-features".to_string()]);
    let root = demo.scene.parent().unwrap();
    let (text_dir, runtime) = tiny_tower();
    let image_dir = tiny_image_tower();

    // Without an image tower the submission is refused, saying what to pass.
    {
        let server = job_server(&demo.data.join("plain"), root);
        let mut client = Client::connect(&server.url()).await.unwrap();
        let err = client
            .submit_fusion(
                demo.scene.to_str().unwrap(),
                "room",
                FusionOptions::default(),
            )
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(Code::InvalidArgument));
        assert!(err.to_string().contains("--image-model"), "{err}");
    }

    let server = Server::start_with(
        &demo.data,
        &[
            "--allow-root",
            root.to_str().unwrap(),
            "--text-model",
            text_dir.to_str().unwrap(),
            "--image-model",
            image_dir.to_str().unwrap(),
            "--onnxruntime",
            runtime.to_str().unwrap(),
        ],
    );
    let mut client = Client::connect(&server.url()).await.unwrap();
    // Extraction options travel with the job and are checked at submission.
    let bad = FusionOptions {
        features: Some(lesv_proto::v1::FeatureExtraction {
            stride_height: Some(128),
            stride_width: Some(128),
            ..Default::default()
        }),
        ..Default::default()
    };
    let err = client
        .submit_fusion(demo.scene.to_str().unwrap(), "room", bad)
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::InvalidArgument));
    assert!(err.to_string().contains("stride"), "{err}");

    let job = client
        .submit_fusion(
            demo.scene.to_str().unwrap(),
            "room",
            FusionOptions::default(),
        )
        .await
        .unwrap();
    let mut events = client.watch_job(&job.id).await.unwrap();
    let mut stages: Vec<(String, f32)> = Vec::new();
    let done = loop {
        let event = events
            .message()
            .await
            .unwrap()
            .expect("events until the end");
        let j = event.job.unwrap();
        if !j.stage.is_empty() && stages.last().is_none_or(|(s, _)| *s != j.stage) {
            stages.push((j.stage.clone(), j.fraction));
        }
        if j.state() != JobState::Queued && j.state() != JobState::Running {
            break j;
        }
    };
    assert_eq!(done.state(), JobState::Succeeded, "{}", done.message);
    let names: Vec<&str> = stages.iter().map(|(s, _)| s.as_str()).collect();
    let first = names.iter().position(|s| *s != "starting");
    assert_eq!(
        first.map(|i| names[i]),
        Some("extracting features"),
        "{names:?}"
    );
    assert!(names.contains(&"fusing"), "{names:?}");
    let fusing_at = stages
        .iter()
        .find(|(s, _)| s == "reading frames")
        .unwrap()
        .1;
    assert!(
        fusing_at >= 0.5,
        "fusion starts after extraction's half: {stages:?}"
    );

    // Features were cached beside the scene, one f16 map per frame.
    let cache = std::fs::read_dir(demo.scene.join(".lesv-features"))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let maps = std::fs::read_dir(&cache)
        .unwrap()
        .filter(|e| {
            e.as_ref()
                .unwrap()
                .path()
                .extension()
                .is_some_and(|x| x == "npy")
        })
        .count();
    assert_eq!(maps, 32);

    // The volume is in the towers' space and answers text queries.
    let info = client.get_scene("room").await.unwrap();
    assert_eq!(info.embedding_space, "lesv-tiny-siglip-seed0");
    assert_eq!(info.feature_dim, 64);
    let answer = client
        .similarity(
            "room",
            &"sofa".into(),
            &lesv_client::SimilarityOptions::default(),
        )
        .await
        .unwrap();
    assert_eq!(answer.voxels.len() as u64, info.voxel_count);
    assert!(
        answer
            .voxels
            .scores
            .iter()
            .all(|s| s.is_finite() && s.abs() <= 1.0 + 1e-5)
    );
    let spread = answer
        .voxels
        .scores
        .iter()
        .fold((1f32, -1f32), |(lo, hi), &s| (lo.min(s), hi.max(s)));
    assert!(
        spread.1 - spread.0 > 0.05,
        "scores vary over the scene: {spread:?}"
    );
    let mask = client
        .mask("room", &"sofa".into(), &lesv_client::MaskOptions::default())
        .await
        .unwrap();
    assert!(mask.stats.count > 0 && mask.stats.count < info.voxel_count);

    // The fused image features carry the scene's classes: prototypes from half of the
    // ground-truth points label the other half far above chance (1 in 12).
    let points: Vec<[f32; 3]> = lesv_scene::read_points(&demo.scene.join("gt/points.npy")).unwrap();
    let (_, truth) = lesv_scene::npy::read_i32(&demo.scene.join("gt/labels.npy")).unwrap();
    let dim = 64;
    let one = lesv_client::Labels::new(1, dim, vec![1.0; dim]).unwrap();
    let transferred = client
        .transfer_points(
            "room",
            &points,
            &one,
            lesv_client::TransferOptions {
                return_features: true,
                ..Default::default()
            },
        )
        .await
        .unwrap();
    // A random tower's features share a large common component: centre them first.
    let classes = lesv_synthetic::CLASS_NAMES.len();
    let features = &transferred.features;
    let mut mean = vec![0f32; dim];
    // Points with no voxel in reach have no feature (NaN, label -1).
    let reached = |i: usize| transferred.labels[i] >= 0;
    let mut n = 0f32;
    for (_, f) in features
        .chunks_exact(dim)
        .enumerate()
        .filter(|(i, _)| reached(*i))
    {
        mean.iter_mut().zip(f).for_each(|(m, v)| *m += v);
        n += 1.0;
    }
    mean.iter_mut().for_each(|m| *m /= n);
    let centred = |f: &[f32]| -> Vec<f32> { f.iter().zip(&mean).map(|(v, m)| v - m).collect() };
    let mut prototypes = vec![0f32; classes * dim];
    for (i, f) in features
        .chunks_exact(dim)
        .enumerate()
        .step_by(2)
        .filter(|(i, _)| reached(*i))
    {
        let c = truth[i] as usize;
        prototypes[c * dim..(c + 1) * dim]
            .iter_mut()
            .zip(centred(f))
            .for_each(|(p, v)| *p += v);
    }
    let (mut predicted, mut expected) = (Vec::new(), Vec::new());
    for (i, f) in features
        .chunks_exact(dim)
        .enumerate()
        .skip(1)
        .step_by(2)
        .filter(|(i, _)| reached(*i))
    {
        let f = centred(f);
        let score = |c: usize| {
            let p = &prototypes[c * dim..(c + 1) * dim];
            let norm = p.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            p.iter().zip(&f).map(|(a, b)| a * b).sum::<f32>() / norm
        };
        let best = (0..classes)
            .max_by(|&a, &b| score(a).total_cmp(&score(b)))
            .unwrap();
        predicted.push(best as i32);
        expected.push(truth[i]);
    }
    let (miou, _) = lesv_eval::mean_iou(&predicted, &expected, classes);
    eprintln!("image-feature prototype mIoU {:.1}", miou * 100.0);
    assert!(miou > 0.3, "prototype mIoU {miou}");
}

#[test]
fn a_server_refuses_an_image_tower_of_another_space_than_its_text_tower() {
    let (text_dir, runtime) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let other = tmp.path().join("text");
    std::fs::create_dir_all(&other).unwrap();
    for entry in std::fs::read_dir(&text_dir).unwrap() {
        let path = entry.unwrap().path();
        std::fs::copy(&path, other.join(path.file_name().unwrap())).unwrap();
    }
    let spec_path = other.join("text_tower.json");
    let mut spec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&spec_path).unwrap()).unwrap();
    spec["embedding_space"] = "some-other-space".into();
    std::fs::write(&spec_path, serde_json::to_vec(&spec).unwrap()).unwrap();
    let out = lesv(&[
        "serve",
        "--data",
        tmp.path().join("data").to_str().unwrap(),
        "--addr",
        "127.0.0.1:0",
        "--text-model",
        other.to_str().unwrap(),
        "--image-model",
        tiny_image_tower().to_str().unwrap(),
        "--onnxruntime",
        runtime.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("some-other-space") && stderr.contains("lesv-tiny-siglip-seed0"),
        "{stderr}"
    );
}

/// SIGKILL trials: each submits a fusion job, kills the server at a random moment (from
/// just after submission to past the job's end), restarts it, and checks that the job
/// ends succeeded, that the published volume is whole and the same as an uninterrupted
/// fusion's, and that no staging directory or second volume is left behind.
async fn crash_trials(trials: usize, seed: u64) {
    use rand::{Rng, SeedableRng};
    let demo = demo_scene(0);
    let root = demo.scene.parent().unwrap();
    // The uninterrupted result, and how long it takes.
    let reference_data = demo.data.join("reference");
    let started = Instant::now();
    let reference: serde_json::Value =
        serde_json::from_str(&fuse(&demo.scene, &reference_data, "room", &["--json"])).unwrap();
    let fuse_ms = started.elapsed().as_millis() as u64;
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    let mut killed_running = 0;
    for trial in 0..trials {
        let data = demo.data.join(format!("trial-{trial}"));
        let kill_after = Duration::from_millis(rng.random_range(0..fuse_ms * 3 / 2 + 200));
        let mut server = job_server(&data, root);
        let mut client = Client::connect(&server.url()).await.unwrap();
        let job = client
            .submit_fusion(
                demo.scene.to_str().unwrap(),
                "room",
                FusionOptions::default(),
            )
            .await
            .unwrap();
        tokio::time::sleep(kill_after).await;
        let before = client.get_job(&job.id).await.unwrap();
        killed_running += usize::from(before.state() == JobState::Running);
        server.child.kill().unwrap(); // SIGKILL
        server.child.wait().unwrap();
        drop(server);
        // Whatever was on disk at the kill is never a half volume.
        let published = data.join("scenes/room");
        if published.exists() {
            lesv_ok(&["verify", published.to_str().unwrap()]);
        }
        let server = job_server(&data, root);
        let mut client = Client::connect(&server.url()).await.unwrap();
        let done = wait_for_job(
            &mut client,
            &job.id,
            "the job after restart",
            JOB_WAIT,
            |j| !matches!(j.state(), JobState::Queued | JobState::Running),
        )
        .await;
        assert_eq!(
            done.state(),
            JobState::Succeeded,
            "trial {trial} (killed after {kill_after:?} while {:?}): {}",
            before.state(),
            done.message
        );
        lesv_ok(&["verify", data.to_str().unwrap()]);
        let scene = wait_for_scene(&mut client, "room").await;
        assert_eq!(
            scene.voxel_count,
            reference["voxel_count"].as_u64().unwrap(),
            "trial {trial}: the volume differs from the uninterrupted fusion"
        );
        let entries = dir_names(&data.join("scenes"));
        assert_eq!(
            entries,
            vec!["room".to_string()],
            "trial {trial}: left behind {entries:?}"
        );
    }
    eprintln!("{trials} crash trials passed ({killed_running} killed while the job ran)");
}

async fn wait_for_scene(client: &mut Client, id: &str) -> lesv_client::SceneInfo {
    let started = Instant::now();
    loop {
        match client.get_scene(id).await {
            Ok(scene) => return scene,
            Err(e) => assert!(
                started.elapsed() < Duration::from_secs(30),
                "scene {id} never served: {e}"
            ),
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// The reduced form CI runs; `crash_trials_full` is the 20-trial one.
#[tokio::test(flavor = "multi_thread")]
async fn jobs_killed_at_random_moments_are_never_lost_nor_half_published() {
    crash_trials(3, 7).await;
}

#[tokio::test(flavor = "multi_thread")]
#[ignore = "20 SIGKILL trials, about two minutes: cargo test --release --test jobs -- --ignored"]
async fn crash_trials_full() {
    crash_trials(20, 2026).await;
}
