//! The seam between the job runner and where jobs are kept: a durable queue that
//! submissions insert into and workers claim from. Implementations are siblings, chosen
//! once when the server starts (`Jobs::start` opens the SQLite one; `Jobs::start_with`
//! takes any): `store::SqliteQueue` today; another engine (PostgreSQL with many workers)
//! is a new sibling, never a change to `Jobs`.
//!
//! Every method is one atomic step: a crash between two calls loses nothing that was
//! acknowledged.

use super::{JobError, JobProgress, JobRecord, JobSpec, JobState};

pub trait JobQueue: Send + Sync {
    /// Adds a queued job and returns it.
    fn insert(&self, id: &str, spec: &JobSpec) -> Result<JobRecord, JobError>;
    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError>;
    /// Jobs per state name.
    fn state_counts(&self) -> Result<Vec<(String, u64)>, JobError>;
    /// Newest first; `state` filters.
    fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, JobError>;
    /// Marks the oldest queued job running (one more attempt) and returns it.
    fn claim_next(&self) -> Result<Option<JobRecord>, JobError>;
    /// Records where a running job is.
    fn progress(&self, id: &str, progress: &JobProgress) -> Result<(), JobError>;
    /// Ends a job in `state` with its message and (on success) its report.
    fn finish(
        &self,
        id: &str,
        state: JobState,
        message: &str,
        result: Option<&serde_json::Value>,
    ) -> Result<(), JobError>;
    /// Cancels a queued job at once, or flags a running one; `None` when there is no job.
    fn request_cancel(&self, id: &str) -> Result<Option<JobRecord>, JobError>;
    /// At start: jobs a dead process left running go back to the queue, to cancelled (a
    /// cancel was asked) or to failed (started `max_attempts` times). Returns the requeued.
    fn recover(&self, max_attempts: u32) -> Result<Vec<String>, JobError>;
}
