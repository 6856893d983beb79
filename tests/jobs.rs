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

async fn wait_for(
    client: &mut Client,
    id: &str,
    what: &str,
    done: impl Fn(&lesv_client::Job) -> bool,
) -> lesv_client::Job {
    let started = Instant::now();
    loop {
        let job = client.get_job(id).await.unwrap();
        if done(&job) {
            return job;
        }
        assert!(
            started.elapsed() < Duration::from_secs(120),
            "timed out waiting for {what}: {job:?}"
        );
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
}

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
    let running = wait_for(&mut client, &job.id, "a running job", |j| {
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
    let done = wait_for(&mut client, &job.id, "the re-run", |j| {
        j.state() != JobState::Running && j.state() != JobState::Queued
    })
    .await;
    assert_eq!(done.state(), JobState::Succeeded, "{}", done.message);
    assert_eq!(done.attempts, 2);
    let result = done.result.unwrap();
    // Published once, complete, and served without another restart.
    let entries: Vec<String> = std::fs::read_dir(demo.data.join("scenes"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(entries, vec!["room".to_string()]);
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
    let first = wait_for(&mut client, &first.id, "the first job", |j| {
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
    lesv_server::volume::write_random_volume(&tmp.path().join("scenes"), "r", 100, 4, 100, 1)
        .unwrap();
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
