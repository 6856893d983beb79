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
use common::s3::S3;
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
fn a_queue_asked_for_tls_gets_it_verified() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, cert, key) = certificates(tmp.path());
    let Some(pg) = Postgres::start_with_tls(Some((&cert, &key))) else {
        return;
    };
    let url = pg.database("tls");
    let ca = tmp.path().join("ca.pem");
    let lease = Duration::from_secs(30);
    // Verified against the CA that signed the server's certificate: connected over TLS.
    let verified = format!("{url}?sslmode=verify-full&sslrootcert={}", ca.display());
    let queue = PostgresQueue::connect(&verified, lease).unwrap();
    queue.insert("tls-job", &spec("tls")).unwrap();
    assert!(queue.get("tls-job").unwrap().is_some());
    let over_tls = pg.sql(
        "tls",
        "SELECT COUNT(*) FROM pg_stat_ssl JOIN pg_stat_activity USING (pid) \
         WHERE application_name = 'lesv' AND ssl",
    );
    assert_eq!(over_tls, "1\n", "the queue's connection is not encrypted");
    drop(queue);
    // A server whose certificate no trusted CA signed is refused, not used in the clear.
    let other = tempfile::tempdir().unwrap();
    certificates(other.path());
    let untrusted = format!(
        "{url}?sslmode=require&sslrootcert={}",
        other.path().join("ca.pem").display()
    );
    let err = PostgresQueue::connect(&untrusted, lease)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("certificate"), "{err}");
    // A CA file that is not there is a clear error naming it.
    let missing = format!("{url}?sslmode=require&sslrootcert=/nonexistent/ca.pem");
    let err = PostgresQueue::connect(&missing, lease)
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("sslrootcert /nonexistent/ca.pem"), "{err}");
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
    // A volume store that cannot be reached, or named, stops the process at start.
    let endpoint = format!("http://127.0.0.1:{}", free_port());
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().to_str().unwrap();
    let started = Instant::now();
    let out = Command::new(LESV)
        .args([
            "serve",
            "--data",
            data,
            "--addr",
            "127.0.0.1:0",
            "--no-jobs",
        ])
        .args(["--volume-store", "s3://lesv/x", "--s3-endpoint", &endpoint])
        .env("AWS_ACCESS_KEY_ID", "k")
        .env("AWS_SECRET_ACCESS_KEY", "s")
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("cannot list the volume store s3://lesv/x"),
        "{stderr}"
    );
    assert!(
        started.elapsed() < Duration::from_secs(60),
        "{:?}",
        started.elapsed()
    );
    let out = lesv(&[
        "serve",
        "--data",
        data,
        "--no-jobs",
        "--volume-store",
        "gs://bucket/x",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("expected s3://BUCKET/PREFIX or file:///PATH"),
        "{stderr}"
    );
    let out = lesv(&[
        "serve",
        "--data",
        data,
        "--no-jobs",
        "--s3-endpoint",
        "http://h:9000",
    ]);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success() && stderr.contains("s3_endpoint needs an s3:// volume_store"),
        "{stderr}"
    );
}

/// A `lesv worker` process, killed on drop.
struct Worker(Child);

impl Worker {
    fn start(url: &str, data: &Path, root: &Path, lease_secs: &str) -> Worker {
        Worker::start_with(url, data, root, lease_secs, &[], &[])
    }

    fn start_with(
        url: &str,
        data: &Path,
        root: &Path,
        lease_secs: &str,
        extra: &[&str],
        env: &[(&str, &str)],
    ) -> Worker {
        let mut child = Command::new(LESV)
            .args(["worker", "--job-queue", url, "--job-lease-secs", lease_secs])
            .args([
                "--data",
                data.to_str().unwrap(),
                "--allow-root",
                root.to_str().unwrap(),
            ])
            .args(extra)
            .env("RUST_LOG", "warn")
            .envs(env.iter().copied())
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
    assert_eq!(dir_names(&demo.data.join("scenes")), ["room"]);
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

/// Where the volumes of a scale-out test go: a real S3-compatible server, or, where none
/// is installed (and none is required), a shared directory through the same code.
struct VolumeStore {
    s3: Option<S3>,
    url: String,
    flags: Vec<String>,
}

impl VolumeStore {
    fn start(tmp: &Path, prefix: &str) -> VolumeStore {
        match S3::start() {
            Some(s3) => {
                let url = s3.url(prefix);
                let flags = vec![
                    "--volume-store".to_string(),
                    url.clone(),
                    "--s3-endpoint".to_string(),
                    s3.endpoint.clone(),
                ];
                VolumeStore {
                    s3: Some(s3),
                    url,
                    flags,
                }
            }
            None => {
                let url = format!("file://{}", tmp.join("shared-volumes").display());
                let flags = vec!["--volume-store".to_string(), url.clone()];
                VolumeStore {
                    s3: None,
                    url,
                    flags,
                }
            }
        }
    }

    fn flags(&self) -> Vec<&str> {
        self.flags.iter().map(String::as_str).collect()
    }

    fn env(&self) -> Vec<(&'static str, &'static str)> {
        self.s3.as_ref().map(|s| s.env()).unwrap_or_default()
    }

    fn volumes(&self) -> lesv_store::ObjectVolumes {
        match &self.s3 {
            Some(s3) => s3.volumes(self.url.rsplit('/').next().unwrap()),
            None => lesv_store::ObjectVolumes::connect(&self.url, None).unwrap(),
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn four_workers_run_twenty_jobs_each_exactly_once() {
    let Some(pg) = Postgres::start() else { return };
    let url = pg.database("many");
    let tmp = tempfile::tempdir().unwrap();
    let store = VolumeStore::start(tmp.path(), "team");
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
    // Each worker on a machine of its own, as far as files go: its own data directory,
    // the volumes it makes reaching others only through the store.
    let workers: Vec<Worker> = (0..4)
        .map(|i| {
            let own = tmp.path().join(format!("worker-{i}"));
            Worker::start_with(&url, &own, &root, "30", &store.flags(), &store.env())
        })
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
    let mut voxels = Vec::new();
    for id in ids.iter() {
        let job = client.get_job(id).await.unwrap();
        assert_eq!(
            (job.state(), job.attempts),
            (JobState::Succeeded, 1),
            "{job:?}"
        );
        voxels.push(job.result.unwrap().voxel_count);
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
    // Twenty volumes in the store, one committed version each.
    let latest = store.volumes().latest().unwrap();
    assert_eq!(latest.len(), 20, "{latest:?}");
    // A server started after the jobs, on an empty disk, serves every volume from the
    // store: listed at once, each fetched and verified by its first query.
    drop(server);
    let fresh = tmp.path().join("late-server");
    let late = Server::start_env(
        &fresh,
        &[&["--no-jobs"][..], &store.flags()[..]].concat(),
        &store.env(),
    );
    let mut client = Client::connect(&late.url()).await.unwrap();
    assert_eq!(client.list_scenes().await.unwrap().len(), 20);
    for i in 0..20 {
        let id = format!("small-{i:02}");
        let scene = client.get_scene(&id).await.unwrap();
        assert_eq!(scene.voxel_count, voxels[i], "{id}");
        let copy = fresh.join("scenes").join(&id);
        assert_eq!(
            lesv_store::local_version(&copy).as_ref(),
            Some(&latest[i].version),
            "{id}"
        );
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn store_bytes_are_verified_on_fill_and_new_versions_are_picked_up() {
    let tmp = tempfile::tempdir().unwrap();
    let store = VolumeStore::start(tmp.path(), "verified");
    let volumes = store.volumes();
    let built = tmp.path().join("built");
    let make = |name: &str, voxels: usize, seed: u64| {
        let root = built.join(name);
        lesv_volume::write_random_volume(&root, "room", voxels, 16, 1000, seed).unwrap();
        root.join("room")
    };
    let first = volumes.upload("room", &make("one", 3000, 1)).unwrap();
    let data = tmp.path().join("server");
    let server = Server::start_env(
        &data,
        &[&["--no-jobs"][..], &store.flags()[..]].concat(),
        &store.env(),
    );
    let mut client = Client::connect(&server.url()).await.unwrap();
    assert_eq!(client.get_scene("room").await.unwrap().voxel_count, 3000);
    let cached = data.join("scenes/room");
    assert_eq!(lesv_store::local_version(&cached), Some(first));

    // A new version is served within a rescan or two.
    let second = volumes.upload("room", &make("two", 2000, 2)).unwrap();
    let served = |client: &mut Client| {
        let mut client = client.clone();
        async move { client.get_scene("room").await.map(|s| s.voxel_count) }
    };
    let started = Instant::now();
    while served(&mut client).await.unwrap() != 2000 {
        assert!(
            started.elapsed() < Duration::from_secs(30),
            "the new version was not picked up"
        );
        tokio::time::sleep(Duration::from_millis(200)).await;
    }
    assert_eq!(lesv_store::local_version(&cached).as_ref(), Some(&second));

    // A version whose bytes were damaged after it was made (one bit of a shard's data)
    // never replaces the served copy...
    let damaged = make("three", 2500, 3);
    let shard = damaged.join("shard-00001.lsv");
    let mut bytes = std::fs::read(&shard).unwrap();
    let at = bytes.len() - 64;
    bytes[at] ^= 0x10;
    std::fs::write(&shard, bytes).unwrap();
    let bad = volumes.upload("room", &damaged).unwrap();
    tokio::time::sleep(Duration::from_secs(4)).await;
    assert_eq!(served(&mut client).await.unwrap(), 2000);
    assert_eq!(lesv_store::local_version(&cached).as_ref(), Some(&second));
    // ... and a server that has no copy answers DATA_LOSS, saying why.
    let other = tmp.path().join("other-server");
    let fresh = Server::start_env(
        &other,
        &[&["--no-jobs"][..], &store.flags()[..]].concat(),
        &store.env(),
    );
    let mut fresh_client = Client::connect(&fresh.url()).await.unwrap();
    let err = fresh_client.get_scene("room").await.unwrap_err();
    assert_eq!(err.code(), Some(tonic::Code::DataLoss), "{err}");
    let message = err.to_string();
    assert!(
        message.contains(&bad) && message.contains("checks"),
        "{err}"
    );
    assert!(!other.join("scenes/room").exists());
    drop(server);
}

#[test]
fn the_store_verb_pushes_lists_pulls_and_collects() {
    let tmp = tempfile::tempdir().unwrap();
    let store = VolumeStore::start(tmp.path(), "verb");
    let run = |args: &[&str]| {
        let out = Command::new(LESV)
            .arg("store")
            .args(args)
            .args(store.flags())
            .envs(store.env())
            .env("RUST_LOG", "warn")
            .output()
            .unwrap();
        let text = |b: &[u8]| String::from_utf8_lossy(b).into_owned();
        (out.status.success(), text(&out.stdout), text(&out.stderr))
    };
    let data = tmp.path().join("data");
    for (i, id) in ["a", "b"].iter().enumerate() {
        lesv_volume::write_random_volume(&data.join("scenes"), id, 2000, 16, 1000, i as u64)
            .unwrap();
    }
    // A data directory goes in whole, and is listed.
    let (ok, out, err) = run(&["push", data.to_str().unwrap()]);
    assert!(ok, "{err}");
    assert_eq!(out.lines().count(), 2, "{out}");
    let (ok, out, err) = run(&["list", "--json"]);
    assert!(ok, "{err}");
    let listed: serde_json::Value = serde_json::from_str(&out).unwrap();
    let scenes: Vec<&str> = listed
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v["scene"].as_str().unwrap())
        .collect();
    assert_eq!(scenes, ["a", "b"]);
    // A second version of one scene; with no grace the first goes.
    std::thread::sleep(Duration::from_millis(5));
    let (ok, _, err) = run(&["push", data.join("scenes/a").to_str().unwrap()]);
    assert!(ok, "{err}");
    let (ok, out, err) = run(&["gc", "--grace-secs", "0"]);
    assert!(
        ok && out.contains("removed 1 superseded version(s)"),
        "{out}{err}"
    );
    // Pulled out verified, marked with its version.
    let other = tmp.path().join("other");
    let (ok, _, err) = run(&["pull", "a", "--data", other.to_str().unwrap()]);
    assert!(ok, "{err}");
    lesv_volume::Volume::open(&other.join("scenes/a")).unwrap();
    assert!(lesv_store::local_version(&other.join("scenes/a")).is_some());
    // A damaged volume is not put in, and an unknown scene is not pulled.
    let shard = data.join("scenes/b/shard-00001.lsv");
    let mut bytes = std::fs::read(&shard).unwrap();
    let at = bytes.len() - 64;
    bytes[at] ^= 1;
    std::fs::write(&shard, bytes).unwrap();
    let (ok, _, err) = run(&["push", data.join("scenes/b").to_str().unwrap()]);
    assert!(!ok && err.contains("is not a sound volume"), "{err}");
    let (ok, _, err) = run(&["pull", "nowhere", "--data", other.to_str().unwrap()]);
    assert!(!ok && err.contains("no scene \"nowhere\""), "{err}");
}

#[test]
fn scaled_deploy_files_parse_and_agree_with_the_code() {
    use yaml_rust2::{Yaml, YamlLoader};
    let docs =
        YamlLoader::load_from_str(&repo_file("deploy/k8s/lesv-scaled.yaml")).expect("valid YAML");
    let kind = |d: &Yaml| d["kind"].as_str().unwrap_or_default().to_string();
    let named = |k: &str, name: &str| {
        docs.iter()
            .find(|d| kind(d) == k && d["metadata"]["name"].as_str() == Some(name))
            .unwrap_or_else(|| panic!("no {k} {name}"))
            .clone()
    };
    let secret = named("Secret", "lesv-store");
    let secret_env = |var: &str| secret["stringData"][var].as_str().map(str::to_string);
    let tmp = tempfile::tempdir().unwrap();
    let toml_path = tmp.path().join("lesv.toml");
    std::fs::write(
        &toml_path,
        named("ConfigMap", "lesv-scaled-config")["data"]["lesv.toml"]
            .as_str()
            .unwrap(),
    )
    .unwrap();
    let flags = |args: &Yaml| -> Vec<String> {
        args.as_vec()
            .unwrap()
            .iter()
            .map(|a| a.as_str().unwrap().to_string())
            .collect()
    };
    let query = named("Deployment", "lesv-query");
    let worker = named("Deployment", "lesv-worker");
    assert!(query["spec"]["replicas"].as_i64().unwrap() >= 2);
    assert!(worker["spec"]["replicas"].as_i64().unwrap() >= 2);
    for (deployment, verb) in [(&query, "serve"), (&worker, "worker")] {
        let pod = &deployment["spec"]["template"]["spec"];
        let container = &pod["containers"][0];
        let args = flags(&container["args"]);
        assert_eq!(args[0], verb);
        // The secret the pods take their environment from is the one declared.
        assert_eq!(
            container["envFrom"][0]["secretRef"]["name"].as_str(),
            Some("lesv-store")
        );
        assert_mounts_declared(pod);
        // Its flags are the binary's, and with the secret's environment the
        // configuration is one this verb accepts.
        let help = String::from_utf8(lesv(&[verb, "--help"]).stdout).unwrap();
        for flag in args.iter().filter(|a| a.starts_with("--")) {
            assert!(help.contains(flag.as_str()), "lesv {verb} has no {flag}");
        }
        let overrides: Vec<(&str, toml::Value)> = if args.iter().any(|a| a == "--no-workers") {
            vec![("no_workers", toml::Value::Boolean(true))]
        } else {
            Vec::new()
        };
        let config =
            lesv_service::config::Config::resolve(Some(&toml_path), secret_env, &overrides)
                .unwrap();
        assert!(
            config
                .store
                .volume_store
                .as_deref()
                .unwrap()
                .starts_with("s3://")
        );
        assert!(
            config
                .jobs
                .job_queue
                .as_deref()
                .unwrap()
                .starts_with("postgres://")
        );
        if verb == "serve" {
            assert!(
                config.tls_enabled()
                    && config.auth_enabled()
                    && config.exposure_problem().is_none()
            );
        }
    }
    assert_eq!(
        named("Service", "lesv-query")["spec"]["selector"]["role"].as_str(),
        Some("query")
    );

    // The laptop's Compose file: the queue, the store, one server and two workers, all
    // configured through variables this configuration knows.
    let compose = &YamlLoader::load_from_str(&repo_file("deploy/compose/compose.yaml"))
        .expect("valid YAML")[0];
    let services = &compose["services"];
    for name in ["postgres", "s3", "server", "worker"] {
        assert!(!services[name].is_badvalue(), "no service {name}");
    }
    assert_eq!(services["worker"]["deploy"]["replicas"].as_i64(), Some(2));
    for (name, verb) in [("server", "serve"), ("worker", "worker")] {
        let service = &services[name];
        let env = service["environment"]
            .as_hash()
            .expect("an environment (anchors resolved)");
        let vars: std::collections::HashMap<String, String> = env
            .iter()
            .map(|(k, v)| {
                (
                    k.as_str().unwrap().to_string(),
                    v.as_str().unwrap().to_string(),
                )
            })
            .collect();
        for var in vars.keys().filter(|v| v.starts_with("LESV_")) {
            let key = var.trim_start_matches("LESV_").to_ascii_lowercase();
            assert!(
                lesv_service::config::KEYS.iter().any(|(_, k)| *k == key),
                "{var} is not a configuration variable"
            );
        }
        let config =
            lesv_service::config::Config::resolve(None, |v| vars.get(v).cloned(), &[]).unwrap();
        assert!(config.store.s3_endpoint.is_some() && config.store.volume_store.is_some());
        let command = flags(&service["command"]);
        assert_eq!(command[0], verb);
        let help = String::from_utf8(lesv(&[verb, "--help"]).stdout).unwrap();
        for flag in command.iter().filter(|a| a.starts_with("--")) {
            assert!(help.contains(flag.as_str()), "lesv {verb} has no {flag}");
        }
    }
}
