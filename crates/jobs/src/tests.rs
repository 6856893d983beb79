use std::sync::atomic::AtomicUsize;
use std::time::{Duration, Instant};

use lesv_fusion::Stage;

use super::*;
use lesv_synthetic::{self as synthetic, SyntheticOptions};

fn small_scene(dir: &Path) -> PathBuf {
    let scene = dir.join("inbox/room");
    synthetic::generate(
        &scene,
        &SyntheticOptions {
            frames: 6,
            width: 96,
            height: 72,
            focal: 75.0,
            ..Default::default()
        },
    )
    .unwrap();
    scene
}

fn start(data: &Path, roots: Vec<PathBuf>) -> (Arc<Jobs>, Arc<AtomicUsize>) {
    let published = Arc::new(AtomicUsize::new(0));
    let counter = published.clone();
    let jobs = Jobs::start(
        data,
        JobsConfig {
            allowed_roots: roots,
            concurrency: 1,
            image_tower: None,
            depth_tower: None,
            device: lesv_gpu::ComputeDevice::Cpu,
            max_attempts: 3,
            max_image_pixels: lesv_scene::DEFAULT_MAX_IMAGE_PIXELS,
        },
        move |_| {
            counter.fetch_add(1, Ordering::SeqCst);
            Ok(())
        },
    )
    .unwrap();
    (jobs, published)
}

fn wait_final(jobs: &Jobs, id: &str) -> JobRecord {
    for _ in 0..600 {
        let job = jobs.get(id).unwrap();
        if job.state.is_final() {
            return job;
        }
        std::thread::sleep(Duration::from_millis(50));
    }
    panic!("job {id} did not finish");
}

fn spec(scene: &Path, id: &str) -> JobSpec {
    JobSpec {
        scene_id: id.into(),
        source: scene.into(),
        options: JobOptions::default(),
    }
}

#[test]
fn a_job_runs_publishes_once_and_is_listed() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = small_scene(tmp.path());
    let data = tmp.path().join("data");
    let (jobs, published) = start(&data, vec![tmp.path().join("inbox")]);
    let job = jobs.submit(spec(&scene, "room")).unwrap();
    assert_eq!(job.state, JobState::Queued);
    let done = wait_final(&jobs, &job.id);
    assert_eq!(done.state, JobState::Succeeded, "{}", done.message);
    assert_eq!(done.fraction, 1.0);
    assert_eq!(done.attempts, 1);
    let report = done.result.unwrap();
    let volume = volume::Volume::open(&data.join("scenes/room")).unwrap();
    assert_eq!(
        report["voxel_count"].as_u64().unwrap(),
        volume.voxel_count() as u64
    );
    assert_eq!(
        volume.manifest().provenance["job"]["job_id"],
        job.id.as_str()
    );
    assert_eq!(published.load(Ordering::SeqCst), 1);
    let listed = jobs.list(None, 10).unwrap();
    assert_eq!(listed.len(), 1);
    assert_eq!(jobs.list(Some(JobState::Failed), 10).unwrap().len(), 0);
    // The same id again without replace is refused at submit.
    let err = jobs.submit(spec(&scene, "room")).unwrap_err();
    assert!(
        matches!(err, JobError::InvalidArgument(_)) && err.to_string().contains("replace"),
        "{err}"
    );
}

#[test]
fn bad_submissions_are_refused_and_queue_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = small_scene(tmp.path());
    let outside = tmp.path().join("elsewhere/room");
    synthetic::generate(
        &outside,
        &SyntheticOptions {
            frames: 2,
            width: 32,
            height: 24,
            focal: 25.0,
            ..Default::default()
        },
    )
    .unwrap();
    let broken = tmp.path().join("inbox/broken");
    std::fs::create_dir_all(&broken).unwrap();
    std::fs::write(broken.join("transforms.json"), "{ not json").unwrap();
    // A symlink inside the allowed root that points outside it.
    let link = tmp.path().join("inbox/link");
    std::os::unix::fs::symlink(&outside, &link).unwrap();
    let (jobs, _) = start(&tmp.path().join("data"), vec![tmp.path().join("inbox")]);
    let cases = [
        (spec(&tmp.path().join("inbox/missing"), "a"), "missing"),
        (spec(&link, "a"), "outside"),
        (spec(&outside, "a"), "outside"),
        (
            spec(&tmp.path().join("inbox/../elsewhere/room"), "a"),
            "outside",
        ),
        (spec(&broken, "a"), "not a usable scene"),
        (spec(&scene, "../escape"), "scene id"),
        (
            JobSpec {
                options: JobOptions {
                    voxel_size: Some(-1.0),
                    ..Default::default()
                },
                ..spec(&scene, "a")
            },
            "voxel_size",
        ),
    ];
    for (bad, hint) in cases {
        let err = jobs.submit(bad.clone()).unwrap_err();
        assert!(
            matches!(err, JobError::InvalidArgument(_)),
            "{bad:?}: {err}"
        );
        let text = err.to_string();
        assert!(
            text.contains(hint) || (hint == "missing" && text.contains("No such file")),
            "{hint}: {text}"
        );
    }
    assert!(jobs.list(None, 100).unwrap().is_empty());
}

#[test]
fn a_scene_that_fails_during_fusion_fails_the_job_with_the_reason_and_leaves_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = small_scene(tmp.path());
    // Frame 3's feature map gets another width: detected only when fusion reads it.
    let features = std::fs::read_dir(scene.join("features"))
        .unwrap()
        .map(|e| e.unwrap().path())
        .max()
        .unwrap();
    lesv_scene::npy::write_f32(&features, &[9, 12, 32], &vec![0.5; 9 * 12 * 32]).unwrap();
    let data = tmp.path().join("data");
    let (jobs, published) = start(&data, vec![tmp.path().join("inbox")]);
    let job = jobs.submit(spec(&scene, "room")).unwrap();
    let done = wait_final(&jobs, &job.id);
    assert_eq!(done.state, JobState::Failed);
    assert!(
        done.message.contains("32") && done.message.contains("64"),
        "{}",
        done.message
    );
    assert!(!data.join("scenes/room").exists());
    assert_eq!(
        std::fs::read_dir(data.join("scenes")).unwrap().count(),
        0,
        "staging left behind"
    );
    assert_eq!(published.load(Ordering::SeqCst), 0);
}

#[test]
fn a_job_running_when_the_process_died_is_rerun_on_start() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = small_scene(tmp.path());
    let data = tmp.path().join("data");
    // Simulate the dead process: a job row left `running`, and a stale staging dir.
    {
        let store = SqliteQueue::open(&data.join(DB_FILE)).unwrap();
        store
            .insert("job-dead", &spec(&scene.canonicalize().unwrap(), "room"))
            .unwrap();
        assert_eq!(store.claim_next(3).unwrap().unwrap().id, "job-dead");
        std::fs::create_dir_all(data.join("scenes/.staging-room-999999999-1")).unwrap();
    }
    let (jobs, _) = start(&data, vec![tmp.path().join("inbox")]);
    let done = wait_final(&jobs, "job-dead");
    assert_eq!(done.state, JobState::Succeeded, "{}", done.message);
    assert_eq!(done.attempts, 2);
    volume::Volume::open(&data.join("scenes/room")).unwrap();
    let names: Vec<String> = std::fs::read_dir(data.join("scenes"))
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        names,
        vec!["room".to_string()],
        "exactly one volume and no staging"
    );
}

#[test]
fn cancelling_stops_a_running_job_and_publishes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("inbox/big");
    synthetic::generate(
        &scene,
        &SyntheticOptions {
            frames: 24,
            ..Default::default()
        },
    )
    .unwrap();
    let data = tmp.path().join("data");
    let (jobs, _) = start(&data, vec![tmp.path().join("inbox")]);
    let job = jobs
        .submit(JobSpec {
            options: JobOptions {
                batch_voxels: Some(2000),
                ..Default::default()
            },
            ..spec(&scene, "big")
        })
        .unwrap();
    let (_, mut events) = jobs.subscribe(&job.id).unwrap();
    // Wait until it is fusing, then cancel.
    loop {
        let e = events.blocking_recv().unwrap();
        if e.id == job.id && e.stage == Stage::Fusing.name() {
            break;
        }
    }
    let asked = Instant::now();
    jobs.cancel(&job.id).unwrap();
    let done = wait_final(&jobs, &job.id);
    assert_eq!(done.state, JobState::Cancelled);
    assert!(
        asked.elapsed() < Duration::from_secs(2),
        "took {:?} to stop",
        asked.elapsed()
    );
    assert_eq!(
        std::fs::read_dir(data.join("scenes")).unwrap().count(),
        0,
        "a cancelled job left files"
    );
    // A queued job is cancelled at once.
    let queued = jobs.submit(spec(&scene, "later")).unwrap();
    let c = jobs.cancel(&queued.id).unwrap();
    assert!(
        c.state == JobState::Cancelled || c.state == JobState::Running,
        "{:?}",
        c.state
    );
    assert_eq!(wait_final(&jobs, &queued.id).state, JobState::Cancelled);
    assert!(matches!(
        jobs.cancel("job-none"),
        Err(JobError::NotFound(_))
    ));
}

#[test]
fn a_job_whose_worker_dies_max_attempts_times_ends_failed_instead_of_running_forever() {
    let tmp = tempfile::tempdir().unwrap();
    let store = SqliteQueue::open(&tmp.path().join("jobs.db")).unwrap();
    store.insert("poison", &spec(tmp.path(), "room")).unwrap();
    // Each round: a worker claims it, then the process dies (no finish), and the next
    // start recovers the queue.
    for attempt in 1..=3u32 {
        let claimed = store.claim_next(3).unwrap().expect("the job is claimed");
        assert_eq!((claimed.id.as_str(), claimed.attempts), ("poison", attempt));
        store
            .progress(
                "poison",
                &JobProgress {
                    stage: "integrating".into(),
                    fraction: 0.4,
                    voxels: 0,
                    training: None,
                },
            )
            .unwrap();
        let requeued = store.recover(3).unwrap();
        let job = store.get("poison").unwrap().unwrap();
        if attempt < 3 {
            assert_eq!(requeued, vec!["poison".to_string()]);
            assert_eq!(job.state, JobState::Queued);
        } else {
            assert!(requeued.is_empty());
            assert_eq!(job.state, JobState::Failed);
            assert!(
                job.message.contains("died 3 times") && job.message.contains("integrating"),
                "{}",
                job.message
            );
        }
    }
    assert!(
        store.claim_next(3).unwrap().is_none(),
        "a failed job is not run again"
    );
}

#[test]
fn a_database_from_before_the_training_column_opens_and_keeps_its_jobs() {
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("jobs.db");
    {
        // The schema as it was: no training column.
        let db = rusqlite::Connection::open(&path).unwrap();
        db.execute_batch(
            "CREATE TABLE jobs (seq INTEGER PRIMARY KEY AUTOINCREMENT, id TEXT NOT NULL UNIQUE,
             scene_id TEXT NOT NULL, source TEXT NOT NULL, options TEXT NOT NULL, state TEXT NOT NULL,
             stage TEXT NOT NULL DEFAULT '', fraction REAL NOT NULL DEFAULT 0,
             voxels INTEGER NOT NULL DEFAULT 0, message TEXT NOT NULL DEFAULT '', result TEXT,
             attempts INTEGER NOT NULL DEFAULT 0, cancel INTEGER NOT NULL DEFAULT 0,
             created_at REAL NOT NULL, started_at REAL, finished_at REAL);
             INSERT INTO jobs (id, scene_id, source, options, state, created_at)
             VALUES ('old', 'room', '/scenes/room', '{}', 'queued', 1.0);",
        )
        .unwrap();
    }
    let store = SqliteQueue::open(&path).unwrap();
    let old = store.get("old").unwrap().expect("the old job survives");
    assert_eq!((old.spec.scene_id.as_str(), old.training), ("room", None));
    store.claim_next(3).unwrap().unwrap();
    let training = TrainingProgress {
        iteration: 120,
        iterations: 400,
        loss: 0.02,
        psnr: 24.5,
    };
    let at = |stage: &str, training| JobProgress {
        stage: stage.into(),
        fraction: 0.3,
        voxels: 10,
        training,
    };
    store
        .progress("old", &at("reconstructing", Some(training)))
        .unwrap();
    assert_eq!(store.get("old").unwrap().unwrap().training, Some(training));
    // A later stage keeps the last training numbers.
    store.progress("old", &at("fusing", None)).unwrap();
    let job = store.get("old").unwrap().unwrap();
    assert_eq!(
        (job.stage.as_str(), job.training),
        ("fusing", Some(training))
    );
    // Opening again does not add the column twice.
    drop(store);
    assert!(
        SqliteQueue::open(&path)
            .unwrap()
            .get("old")
            .unwrap()
            .is_some()
    );
}
