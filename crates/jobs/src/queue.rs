//! The seam between the job runner and where jobs are kept: a durable queue that
//! submissions insert into and workers claim from. Implementations are siblings, chosen
//! once when the process starts ([`open_queue`]):
//!
//! - `sqlite::SqliteQueue`: one file under the data directory, owned by one process. A
//!   job left running was left by a dead process, so `recover` at start re-runs it.
//! - `postgres::PostgresQueue`: one database shared by many processes (`lesv serve`,
//!   `lesv worker`). A running job belongs to the worker holding its lease; the worker
//!   renews it (`renew`) while it runs, and a job whose lease ran out (its worker was
//!   killed, its machine is gone) is claimed again by another.
//!
//! Every method is one atomic step: a crash between two calls loses nothing that was
//! acknowledged.

use std::path::Path;
use std::time::Duration;

use super::{JobError, JobProgress, JobRecord, JobSpec, JobState};

pub trait JobQueue: Send + Sync {
    /// Adds a queued job and returns it.
    fn insert(&self, id: &str, spec: &JobSpec) -> Result<JobRecord, JobError>;
    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError>;
    /// Jobs per state name.
    fn state_counts(&self) -> Result<Vec<(String, u64)>, JobError>;
    /// Newest first; `state` filters.
    fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, JobError>;
    /// Marks the oldest claimable job running for this process (one more attempt) and
    /// returns it. On a shared queue a running job whose lease ran out is claimable too,
    /// unless it has been started `max_attempts` times (then it ends FAILED).
    fn claim_next(&self, max_attempts: u32) -> Result<Option<JobRecord>, JobError>;
    /// Records where a running job is (nothing, when this process no longer holds it).
    fn progress(&self, id: &str, progress: &JobProgress) -> Result<(), JobError>;
    /// Ends a job in `state` with its message and (on success) its report. `false` when
    /// nothing was recorded because this process no longer holds the job: its lease ran
    /// out and another worker claimed it, whose outcome is the one that counts.
    fn finish(
        &self,
        id: &str,
        state: JobState,
        message: &str,
        result: Option<&serde_json::Value>,
    ) -> Result<bool, JobError>;
    /// Cancels a queued job at once, or flags a running one; `None` when there is no job.
    fn request_cancel(&self, id: &str) -> Result<Option<JobRecord>, JobError>;
    /// At start: jobs a dead process left running go back to the queue, to cancelled (a
    /// cancel was asked) or to failed (started `max_attempts` times). Returns the requeued.
    fn recover(&self, max_attempts: u32) -> Result<Vec<String>, JobError>;
    /// How often a running job's lease must be renewed; `None` for a queue one process
    /// owns, whose jobs are never taken from it.
    fn lease_renewal(&self) -> Option<Duration> {
        None
    }
    /// Renews the leases of the jobs this process runs, and says of each whether it still
    /// holds it and whether a cancel was asked (perhaps through another process).
    fn renew(&self, running: &[String]) -> Result<Vec<(String, Lease)>, JobError> {
        Ok(running
            .iter()
            .map(|id| (id.clone(), Lease::Held { cancel: false }))
            .collect())
    }
    /// Gives running jobs back to the queue unfinished (a worker stopping on SIGTERM), so
    /// another worker takes them now rather than when their leases run out. The attempt
    /// is not counted.
    fn release(&self, _running: &[String]) -> Result<(), JobError> {
        Ok(())
    }
    /// Whether other processes share this queue: their jobs' progress reaches this one
    /// only through the queue, so watchers read it from there.
    fn is_shared(&self) -> bool {
        false
    }
}

/// A job row as both engines store it (JSON columns as text), before it is a
/// [`JobRecord`]. Both select `COLUMNS` in this order.
pub(crate) struct StoredJob {
    pub id: String,
    pub scene_id: String,
    pub source: String,
    pub options: String,
    pub state: String,
    pub stage: String,
    pub fraction: f64,
    pub voxels: i64,
    pub message: String,
    pub result: Option<String>,
    pub attempts: i64,
    pub cancel: bool,
    pub created_at: f64,
    pub started_at: Option<f64>,
    pub finished_at: Option<f64>,
    pub training: Option<String>,
}

/// The columns of a [`StoredJob`], in its order.
pub(crate) const COLUMNS: &str = "id, scene_id, source, options, state, stage, fraction, voxels, message, result, \
                                  attempts, cancel, created_at, started_at, finished_at, training";

impl StoredJob {
    pub fn into_record(self) -> JobRecord {
        JobRecord {
            id: self.id,
            spec: JobSpec {
                scene_id: self.scene_id,
                source: self.source.into(),
                options: serde_json::from_str(&self.options).unwrap_or_default(),
            },
            state: JobState::parse(&self.state).unwrap_or(JobState::Failed),
            stage: self.stage,
            fraction: self.fraction,
            voxels: self.voxels.max(0) as u64,
            message: self.message,
            result: self.result.and_then(|r| serde_json::from_str(&r).ok()),
            attempts: self.attempts.clamp(0, u32::MAX as i64) as u32,
            cancel_requested: self.cancel,
            created_at: self.created_at,
            started_at: self.started_at,
            finished_at: self.finished_at,
            training: self.training.and_then(|t| serde_json::from_str(&t).ok()),
        }
    }
}

/// The message of a job that ends FAILED because its worker died `max_attempts` times:
/// SQL over the row's `attempts` and `stage`, the same in both engines.
pub(crate) const GAVE_UP_MESSAGE_SQL: &str = "'the worker died ' || attempts || ' times while running this job (last in stage ' || \
     CASE WHEN stage = '' THEN 'starting' ELSE stage END || \
     '); it is not run again (jobs.max_job_attempts); check the scene''s files and the worker''s memory limit'";

/// What [`JobQueue::renew`] says of a running job.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Lease {
    /// Still this process's; `cancel` when a cancel was asked.
    Held { cancel: bool },
    /// Taken by another worker after the lease ran out (or the job was ended elsewhere):
    /// this process must stop working on it.
    Lost,
}

/// Where the jobs are kept, as `jobs.job_queue` / `--job-queue` names it.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum QueueLocation {
    /// `DATA_DIR/jobs.db` (the default; one process).
    Sqlite,
    /// A PostgreSQL connection string (`postgres://user@host:port/db`, or the key=value
    /// form), shared by every server and worker that names it.
    Postgres(String),
}

impl QueueLocation {
    /// `sqlite` (or nothing) and `postgres://…` / `postgresql://…`.
    pub fn parse(text: Option<&str>) -> Result<QueueLocation, JobError> {
        match text.map(str::trim) {
            None | Some("") | Some("sqlite") => Ok(QueueLocation::Sqlite),
            Some(url) if url.starts_with("postgres://") || url.starts_with("postgresql://") => {
                Ok(QueueLocation::Postgres(url.to_string()))
            }
            Some(other) => Err(JobError::InvalidArgument(format!(
                "job queue {:?} is neither \"sqlite\" nor a postgres://… URL",
                redact_url(other)
            ))),
        }
    }

    /// Whether many processes can share it (workers apart from the server).
    pub fn is_shared(&self) -> bool {
        matches!(self, QueueLocation::Postgres(_))
    }
}

/// Opens the queue `location` names: SQLite under `data_dir`, or PostgreSQL (schema
/// created or migrated on the way) with `lease` as each running job's lease.
pub fn open_queue(
    location: &QueueLocation,
    data_dir: &Path,
    lease: Duration,
) -> Result<Box<dyn JobQueue>, JobError> {
    Ok(match location {
        QueueLocation::Sqlite => {
            Box::new(super::SqliteQueue::open(&data_dir.join(super::DB_FILE))?)
        }
        QueueLocation::Postgres(url) => Box::new(super::PostgresQueue::connect(url, lease)?),
    })
}

/// `url` with its password replaced by `***`, for logs and errors.
pub fn redact_url(url: &str) -> String {
    let Some((scheme, rest)) = url.split_once("://") else {
        // The key=value form: drop a password=… pair's value.
        return url
            .split_whitespace()
            .map(|pair| {
                if pair.starts_with("password=") {
                    "password=***"
                } else {
                    pair
                }
            })
            .collect::<Vec<_>>()
            .join(" ");
    };
    let (authority, tail) = rest.split_at(rest.find(['/', '?']).unwrap_or(rest.len()));
    match authority.rsplit_once('@') {
        Some((user_info, host)) => {
            let user = user_info.split(':').next().unwrap_or("");
            if user_info.contains(':') {
                format!("{scheme}://{user}:***@{host}{tail}")
            } else {
                url.to_string()
            }
        }
        None => url.to_string(),
    }
}

#[cfg(test)]
#[test]
fn queue_locations_parse_and_passwords_are_redacted() {
    assert_eq!(QueueLocation::parse(None).unwrap(), QueueLocation::Sqlite);
    assert_eq!(
        QueueLocation::parse(Some("sqlite")).unwrap(),
        QueueLocation::Sqlite
    );
    assert!(
        QueueLocation::parse(Some("postgresql://u@h/db"))
            .unwrap()
            .is_shared()
    );
    let refused = QueueLocation::parse(Some("mysql://u:secret@h/db")).unwrap_err();
    assert!(!refused.to_string().contains("secret"), "{refused}");
    assert_eq!(
        redact_url("postgres://lesv:hunter2@db:5432/lesv?sslmode=disable"),
        "postgres://lesv:***@db:5432/lesv?sslmode=disable"
    );
    assert_eq!(
        redact_url("postgres://lesv@db/lesv"),
        "postgres://lesv@db/lesv"
    );
    assert_eq!(
        redact_url("host=db user=lesv password=hunter2"),
        "host=db user=lesv password=***"
    );
}
