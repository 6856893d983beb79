//! Scale-out on a real PostgreSQL (issue 20): the shared job queue's claims and leases,
//! and `lesv worker` processes beside a `serve --no-workers` that takes the submissions,
//! killed and stopped mid-job. Skipped (with a message) where PostgreSQL is not installed,
//! unless `LESV_REQUIRE_POSTGRES=1`.

mod common;

use std::collections::HashMap;
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use common::postgres::Postgres;
use common::*;
use lesv_client::{Client, FusionOptions, JobState};
use lesv_jobs::{JobOptions, JobQueue, JobSpec, Lease, PostgresQueue};

fn spec(scene: &str) -> JobSpec {
    JobSpec {
        scene_id: scene.into(),
        source: "/nowhere".into(),
        options: JobOptions::default(),
    }
}

#[test]
fn claims_are_exclusive_and_a_lapsed_lease_passes_the_job_on() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.database("claims");
    // Two processes' queues (two lease owners), migrating the fresh database at once.
    let (a, b) = std::thread::scope(|s| {
        let a = s.spawn(|| PostgresQueue::connect(&url, Duration::from_secs(1)).unwrap());
        let b = s.spawn(|| PostgresQueue::connect(&url, Duration::from_secs(1)).unwrap());
        (a.join().unwrap(), b.join().unwrap())
    });
    assert_ne!(a.owner(), b.owner());
    assert_eq!(
        pg.sql("claims", "SELECT version FROM lesv_schema_migrations"),
        "1\n"
    );
    for i in 0..60 {
        a.insert(&format!("job-{i:02}"), &spec(&format!("s{i}")))
            .unwrap();
    }
    // Eight claimers over the two queues, claiming until the queue is empty.
    let claimed: Mutex<HashMap<String, usize>> = Mutex::new(HashMap::new());
    std::thread::scope(|s| {
        for t in 0..8 {
            let (queue, claimed) = (if t % 2 == 0 { &a } else { &b }, &claimed);
            s.spawn(move || {
                while let Some(job) = queue.claim_next(3).unwrap() {
                    assert_eq!(job.state, lesv_jobs::JobState::Running);
                    assert_eq!(job.attempts, 1);
                    *claimed.lock().unwrap().entry(job.id).or_default() += 1;
                }
            });
        }
    });
    let claimed = claimed.into_inner().unwrap();
    assert_eq!(claimed.len(), 60, "every job claimed");
    assert!(
        claimed.values().all(|&n| n == 1),
        "a job claimed twice: {claimed:?}"
    );

    // A lease that is not renewed runs out: the other worker takes the job, and the first
    // can record nothing more.
    pg.sql(
        "claims",
        "UPDATE lesv_jobs SET state = 'succeeded', lease_expires = NULL",
    );
    a.insert("job-lapse", &spec("lapse")).unwrap();
    let first = a.claim_next(2).unwrap().expect("job-lapse is claimable");
    assert_eq!((first.id.as_str(), first.attempts), ("job-lapse", 1));
    assert!(b.claim_next(2).unwrap().is_none(), "held by a");
    assert_eq!(
        a.renew(&["job-lapse".into()]).unwrap(),
        vec![("job-lapse".to_string(), Lease::Held { cancel: false })]
    );
    std::thread::sleep(Duration::from_millis(1300));
    let second = b
        .claim_next(2)
        .unwrap()
        .expect("the lapsed job is claimed again");
    assert_eq!((second.id.as_str(), second.attempts), ("job-lapse", 2));
    assert_eq!(a.renew(&["job-lapse".into()]).unwrap()[0].1, Lease::Lost);
    assert!(
        !a.finish("job-lapse", lesv_jobs::JobState::Succeeded, "", None)
            .unwrap()
    );
    // A cancel asked through any process reaches the holder at its next renewal; lapsed
    // with a cancel asked, the job ends CANCELLED rather than running again.
    a.request_cancel("job-lapse").unwrap();
    assert_eq!(
        b.renew(&["job-lapse".into()]).unwrap()[0].1,
        Lease::Held { cancel: true }
    );
    std::thread::sleep(Duration::from_millis(1300));
    assert!(a.claim_next(5).unwrap().is_none());
    assert_eq!(
        a.get("job-lapse").unwrap().unwrap().state,
        lesv_jobs::JobState::Cancelled
    );
    // Lapsed at its last allowed attempt: it ends FAILED, not claimed again.
    a.insert("job-once", &spec("once")).unwrap();
    assert_eq!(a.claim_next(1).unwrap().unwrap().id, "job-once");
    std::thread::sleep(Duration::from_millis(1300));
    assert!(b.claim_next(1).unwrap().is_none());
    let failed = a.get("job-once").unwrap().unwrap();
    assert_eq!(failed.state, lesv_jobs::JobState::Failed);
    assert!(failed.message.contains("1 times"), "{}", failed.message);

    // A job given back (a worker stopping) is queued again without spending an attempt.
    a.insert("job-back", &spec("back")).unwrap();
    let held = b.claim_next(3).unwrap().unwrap();
    assert_eq!(held.id, "job-back");
    b.release(&["job-back".into()]).unwrap();
    let back = a.get("job-back").unwrap().unwrap();
    assert_eq!(
        (back.state, back.attempts),
        (lesv_jobs::JobState::Queued, 0)
    );
    assert_eq!(a.claim_next(3).unwrap().unwrap().attempts, 1);
    assert!(
        a.finish("job-back", lesv_jobs::JobState::Succeeded, "", None)
            .unwrap()
    );
    assert!(
        !b.finish("job-back", lesv_jobs::JobState::Failed, "late", None)
            .unwrap()
    );
    let done = b.get("job-back").unwrap().unwrap();
    assert_eq!(
        (done.state, done.fraction),
        (lesv_jobs::JobState::Succeeded, 1.0)
    );

    // A database a newer lesv migrated is refused, not misread.
    pg.sql(
        "claims",
        "INSERT INTO lesv_schema_migrations VALUES (99, 'from the future', 0)",
    );
    let refused = PostgresQueue::connect(&url, Duration::from_secs(30))
        .err()
        .expect("a newer schema is refused")
        .to_string();
    assert!(refused.contains("schema version 99"), "{refused}");
}

#[test]
fn a_queue_that_cannot_be_reached_or_named_is_a_clear_error() {
    // Nothing listens on port 1; the password must not reach the message.
    let e = PostgresQueue::connect(
        "postgres://lesv:hunter2@127.0.0.1:1/lesv?connect_timeout=2",
        Duration::from_secs(30),
    )
    .err()
    .unwrap()
    .to_string();
    assert!(e.contains("PostgreSQL") && !e.contains("hunter2"), "{e}");
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().to_str().unwrap();
    let out = lesv(&["serve", "--data", data, "--no-workers"]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("shared job queue"),
        "{stderr}"
    );
    let out = lesv(&["worker", "--data", data]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("--job-queue postgres://"),
        "{stderr}"
    );
    let out = lesv(&[
        "worker",
        "--data",
        data,
        "--job-queue",
        "mysql://u:hunter2@h/db",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("postgres://") && !stderr.contains("hunter2"),
        "{stderr}"
    );
}

/// A `lesv worker` process, killed on drop.
struct Worker(Child);

impl Worker {
    fn start(url: &str, data: &Path, root: &Path, lease_secs: &str) -> Worker {
        let mut child = Command::new(LESV)
            .args(["worker", "--job-queue", url, "--job-lease-secs", lease_secs])
            .args([
                "--data",
                data.to_str().unwrap(),
                "--allow-root",
                root.to_str().unwrap(),
            ])
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .expect("start lesv worker");
        let mut out = std::io::BufReader::new(child.stdout.take().unwrap());
        let mut line = String::new();
        std::io::BufRead::read_line(&mut out, &mut line).unwrap();
        assert!(line.starts_with("lesv: worker running"), "{line:?}");
        Worker(child)
    }

    fn signal(&mut self, signal: libc::c_int) {
        unsafe { libc::kill(self.0.id() as libc::pid_t, signal) };
        self.0.wait().unwrap();
    }
}

impl Drop for Worker {
    fn drop(&mut self) {
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// The job as `serve` reports it once `done` holds, read through WatchJob: the server
/// runs no jobs, so what it streams comes from the shared queue.
async fn watch_until(
    client: &mut Client,
    id: &str,
    what: &str,
    done: impl Fn(&lesv_client::Job) -> bool,
) -> lesv_client::Job {
    let mut events = client.watch_job(id).await.unwrap();
    let deadline = Instant::now() + Duration::from_secs(180);
    loop {
        let left = deadline.saturating_duration_since(Instant::now());
        let event = tokio::time::timeout(left, events.message())
            .await
            .unwrap_or_else(|_| panic!("timed out waiting for {what}"))
            .unwrap()
            .unwrap_or_else(|| panic!("the watch ended before {what}"));
        let job = event.job.unwrap();
        if done(&job) {
            return job;
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn a_stopped_then_a_killed_worker_hand_the_job_on_and_it_publishes_once() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.database("handover");
    let demo = demo_scene(3);
    let root = demo.scene.parent().unwrap();
    let allow = ["--allow-root", root.to_str().unwrap()];
    let server = Server::start_with(
        &demo.data,
        &[
            &["--job-queue", url.as_str(), "--no-workers"][..],
            &allow[..],
        ]
        .concat(),
    );
    let mut client = Client::connect(&server.url()).await.unwrap();
    let slow = FusionOptions {
        batch_voxels: Some(1500),
        voxel_size: Some(0.01),
        ..Default::default()
    };
    let job = client
        .submit_fusion(demo.scene.to_str().unwrap(), "room", slow)
        .await
        .unwrap();
    let mut first = Worker::start(&url, &demo.data, root, "3");
    let running = |j: &lesv_client::Job| j.state() == JobState::Running && j.fraction >= 0.15;
    let seen = watch_until(&mut client, &job.id, "the first worker's progress", running).await;
    assert_eq!(seen.attempts, 1);
    // SIGTERM: the worker gives the job back at once, without spending an attempt.
    first.signal(libc::SIGTERM);
    let back = client.get_job(&job.id).await.unwrap();
    assert_eq!(
        (back.state(), back.attempts),
        (JobState::Queued, 0),
        "{back:?}"
    );

    let mut second = Worker::start(&url, &demo.data, root, "3");
    let seen = watch_until(
        &mut client,
        &job.id,
        "the second worker's progress",
        running,
    )
    .await;
    assert_eq!(seen.attempts, 1);
    // SIGKILL: nothing is given back; the job is taken over once its lease runs out.
    second.signal(libc::SIGKILL);
    let killed_at = Instant::now();
    let _third = Worker::start(&url, &demo.data, root, "3");
    let rerun = watch_until(&mut client, &job.id, "the re-run", |j| j.attempts == 2).await;
    assert!(
        killed_at.elapsed() >= Duration::from_secs(2),
        "re-claimed {:?} after the kill, before the lease ran out",
        killed_at.elapsed()
    );
    assert_ne!(rerun.state(), JobState::Failed, "{}", rerun.message);
    let done = watch_until(&mut client, &job.id, "the end", |j| {
        !matches!(j.state(), JobState::Running | JobState::Queued)
    })
    .await;
    assert_eq!(done.state(), JobState::Succeeded, "{}", done.message);
    assert_eq!(done.attempts, 2);
    // One volume, complete, served by the server that ran none of it.
    let entries: Vec<String> = std::fs::read_dir(demo.data.join("scenes"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(entries, vec!["room".to_string()]);
    lesv_ok(&["verify", demo.data.join("scenes/room").to_str().unwrap()]);
    let started = Instant::now();
    let scene = loop {
        match client.get_scene("room").await {
            Ok(scene) => break scene,
            Err(_) if started.elapsed() < Duration::from_secs(30) => {
                tokio::time::sleep(Duration::from_millis(200)).await
            }
            Err(e) => panic!("the published volume is not served: {e}"),
        }
    };
    assert_eq!(scene.voxel_count, done.result.unwrap().voxel_count);
}

#[tokio::test(flavor = "multi_thread")]
async fn four_workers_run_twenty_jobs_each_exactly_once() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.database("many");
    let tmp = tempfile::tempdir().unwrap();
    let (root, data) = (tmp.path().join("inbox"), tmp.path().join("data"));
    let scene = root.join("small");
    lesv_ok(&[
        "demo-scene",
        "--out",
        scene.to_str().unwrap(),
        "--frames",
        "6",
        "--width",
        "96",
        "--height",
        "72",
        "--dim",
        "16",
    ]);
    let allow = ["--allow-root", root.to_str().unwrap()];
    let server = Server::start_with(
        &data,
        &[
            &["--job-queue", url.as_str(), "--no-workers"][..],
            &allow[..],
        ]
        .concat(),
    );
    let mut client = Client::connect(&server.url()).await.unwrap();
    let mut ids = Vec::new();
    for i in 0..20 {
        let job = client
            .submit_fusion(
                scene.to_str().unwrap(),
                &format!("small-{i:02}"),
                FusionOptions::default(),
            )
            .await
            .unwrap();
        ids.push(job.id);
    }
    let workers: Vec<Worker> = (0..4)
        .map(|_| Worker::start(&url, &data, &root, "30"))
        .collect();
    let started = Instant::now();
    loop {
        let jobs = client.list_jobs(JobState::Unspecified, 100).await.unwrap();
        if jobs
            .iter()
            .filter(|j| j.state() == JobState::Succeeded)
            .count()
            == 20
        {
            break;
        }
        assert!(
            jobs.iter()
                .all(|j| !matches!(j.state(), JobState::Failed | JobState::Cancelled)),
            "{jobs:?}"
        );
        assert!(started.elapsed() < Duration::from_secs(240), "{jobs:?}");
        tokio::time::sleep(Duration::from_millis(250)).await;
    }
    drop(workers);
    for id in ids.iter() {
        let job = client.get_job(id).await.unwrap();
        assert_eq!(
            (job.state(), job.attempts),
            (JobState::Succeeded, 1),
            "{job:?}"
        );
    }
    // No finished job holds a lease, and the queue spread the jobs over the workers.
    let held = pg.sql(
        "many",
        "SELECT COUNT(*) FROM lesv_jobs WHERE lease_expires IS NOT NULL",
    );
    assert_eq!(held, "0\n", "a finished job still holds a lease");
    let owners: usize = pg
        .sql("many", "SELECT COUNT(DISTINCT lease_owner) FROM lesv_jobs")
        .trim()
        .parse()
        .unwrap();
    assert!(owners >= 2, "one worker ran every job");
    let scenes: Vec<String> = std::fs::read_dir(data.join("scenes"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .filter(|n| !n.starts_with('.'))
        .collect();
    assert_eq!(scenes.len(), 20, "{scenes:?}");
    // A server started after the jobs serves every volume.
    drop(server);
    let late = Server::start_with(&data, &["--no-jobs"]);
    let mut client = Client::connect(&late.url()).await.unwrap();
    assert_eq!(client.list_scenes().await.unwrap().len(), 20);
}
