//! The durable job table of one process: SQLite in WAL mode with `synchronous = FULL`, so a job that was
//! acknowledged survives a crash or power loss. One connection behind a mutex: the queue
//! sees a handful of writes per second, far below what SQLite serialises comfortably.

use std::path::Path;
use std::sync::Mutex;

use rusqlite::{Connection, OptionalExtension, Row, params};

use super::queue::{COLUMNS, GAVE_UP_MESSAGE_SQL, JobQueue, StoredJob};
use super::{JobError, JobProgress, JobRecord, JobSpec, JobState, now};

/// The SQLite sibling of [`JobQueue`].
pub struct SqliteQueue {
    db: Mutex<Connection>,
}

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    seq          INTEGER PRIMARY KEY AUTOINCREMENT,
    id           TEXT NOT NULL UNIQUE,
    scene_id     TEXT NOT NULL,
    source       TEXT NOT NULL,
    options      TEXT NOT NULL,
    state        TEXT NOT NULL,
    stage        TEXT NOT NULL DEFAULT '',
    fraction     REAL NOT NULL DEFAULT 0,
    voxels       INTEGER NOT NULL DEFAULT 0,
    message      TEXT NOT NULL DEFAULT '',
    result       TEXT,
    attempts     INTEGER NOT NULL DEFAULT 0,
    cancel       INTEGER NOT NULL DEFAULT 0,
    created_at   REAL NOT NULL,
    started_at   REAL,
    finished_at  REAL,
    -- JSON: the last training iteration's numbers (TrainingProgress), while and after
    -- a reconstruction runs.
    training     TEXT
);
CREATE INDEX IF NOT EXISTS jobs_state ON jobs(state, seq);
";

fn db_error(e: rusqlite::Error) -> JobError {
    JobError::Store(e.to_string())
}

fn record(row: &Row<'_>) -> rusqlite::Result<JobRecord> {
    Ok(StoredJob {
        id: row.get(0)?,
        scene_id: row.get(1)?,
        source: row.get(2)?,
        options: row.get(3)?,
        state: row.get(4)?,
        stage: row.get(5)?,
        fraction: row.get(6)?,
        voxels: row.get(7)?,
        message: row.get(8)?,
        result: row.get(9)?,
        attempts: row.get(10)?,
        cancel: row.get::<_, i64>(11)? != 0,
        created_at: row.get(12)?,
        started_at: row.get(13)?,
        finished_at: row.get(14)?,
        training: row.get(15)?,
    }
    .into_record())
}

impl SqliteQueue {
    /// Opens (creating if needed) the job database at `path`.
    pub fn open(path: &Path) -> Result<SqliteQueue, JobError> {
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .map_err(|e| JobError::Store(format!("cannot create {}: {e}", parent.display())))?;
        }
        let db = Connection::open(path)
            .map_err(|e| JobError::Store(format!("{}: {e}", path.display())))?;
        db.busy_timeout(std::time::Duration::from_secs(5))
            .map_err(db_error)?;
        db.pragma_update(None, "journal_mode", "WAL")
            .map_err(db_error)?;
        db.pragma_update(None, "synchronous", "FULL")
            .map_err(db_error)?;
        db.execute_batch(SCHEMA).map_err(db_error)?;
        // Databases made before the training column get it (SQLite has no ADD COLUMN IF
        // NOT EXISTS).
        let has_training = db
            .prepare("SELECT 1 FROM pragma_table_info('jobs') WHERE name = 'training'")
            .and_then(|mut q| q.exists([]))
            .map_err(db_error)?;
        if !has_training {
            db.execute_batch("ALTER TABLE jobs ADD COLUMN training TEXT")
                .map_err(db_error)?;
        }
        Ok(SqliteQueue { db: Mutex::new(db) })
    }

    fn db(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.db.lock().unwrap_or_else(|p| p.into_inner())
    }
}

impl JobQueue for SqliteQueue {
    fn insert(&self, id: &str, spec: &JobSpec) -> Result<JobRecord, JobError> {
        let options = serde_json::to_string(&spec.options).expect("serialisable");
        // One lock for both statements: a worker must not claim the job in between, or
        // the caller would be told it is running before it was ever queued.
        let db = self.db();
        db.execute(
            "INSERT INTO jobs (id, scene_id, source, options, state, created_at) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![id, spec.scene_id, spec.source.display().to_string(), options, JobState::Queued.name(), now()],
        )
        .map_err(db_error)?;
        db.query_row(
            &format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"),
            [id],
            record,
        )
        .map_err(db_error)
    }

    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError> {
        self.db()
            .query_row(
                &format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"),
                [id],
                record,
            )
            .optional()
            .map_err(db_error)
    }

    /// How many jobs are in each state (states with none left out).
    fn state_counts(&self) -> Result<Vec<(String, u64)>, JobError> {
        let db = self.db();
        let mut statement = db
            .prepare("SELECT state, COUNT(*) FROM jobs GROUP BY state ORDER BY state")
            .map_err(db_error)?;
        let rows = statement
            .query_map([], |r| {
                Ok((r.get::<_, String>(0)?, r.get::<_, i64>(1)? as u64))
            })
            .map_err(db_error)?;
        rows.collect::<rusqlite::Result<_>>().map_err(db_error)
    }

    /// Newest first.
    fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, JobError> {
        let db = self.db();
        let sql = format!(
            "SELECT {COLUMNS} FROM jobs WHERE (?1 IS NULL OR state = ?1) ORDER BY seq DESC LIMIT ?2"
        );
        let mut statement = db.prepare(&sql).map_err(db_error)?;
        let rows = statement
            .query_map(params![state.map(JobState::name), limit as i64], record)
            .map_err(db_error)?;
        rows.collect::<rusqlite::Result<_>>().map_err(db_error)
    }

    /// Moves the oldest queued job to running (one transaction, so two workers never
    /// take the same job) and returns it.
    /// (No leases: a job is never taken from the process that owns this file, so
    /// `max_attempts` applies at `recover`.)
    fn claim_next(&self, _max_attempts: u32) -> Result<Option<JobRecord>, JobError> {
        let mut db = self.db();
        let tx = db.transaction().map_err(db_error)?;
        let id: Option<String> = tx
            .query_row(
                "SELECT id FROM jobs WHERE state = 'queued' ORDER BY seq LIMIT 1",
                [],
                |r| r.get(0),
            )
            .optional()
            .map_err(db_error)?;
        let Some(id) = id else {
            return Ok(None);
        };
        tx.execute(
            "UPDATE jobs SET state = 'running', attempts = attempts + 1, started_at = ?2, stage = 'starting', \
             fraction = 0, voxels = 0, message = '' WHERE id = ?1",
            params![id, now()],
        )
        .map_err(db_error)?;
        let job = tx
            .query_row(
                &format!("SELECT {COLUMNS} FROM jobs WHERE id = ?1"),
                [&id],
                record,
            )
            .map_err(db_error)?;
        tx.commit().map_err(db_error)?;
        Ok(Some(job))
    }

    fn progress(&self, id: &str, progress: &JobProgress) -> Result<(), JobError> {
        let training = progress
            .training
            .as_ref()
            .map(|t| serde_json::to_string(t).expect("serialisable"));
        // A stage without training keeps the last training numbers: they say how the
        // reconstruction ended.
        self.db()
            .execute(
                "UPDATE jobs SET stage = ?2, fraction = ?3, voxels = ?4, training = COALESCE(?5, training) \
                 WHERE id = ?1 AND state = 'running'",
                params![
                    id,
                    progress.stage,
                    progress.fraction,
                    progress.voxels as i64,
                    training
                ],
            )
            .map_err(db_error)?;
        Ok(())
    }

    /// Records a final state. `result` is the fusion report (JSON) of a succeeded job.
    fn finish(
        &self,
        id: &str,
        state: JobState,
        message: &str,
        result: Option<&serde_json::Value>,
    ) -> Result<bool, JobError> {
        let result = result.map(|r| r.to_string());
        let fraction_sql = if state == JobState::Succeeded {
            ", fraction = 1"
        } else {
            ""
        };
        let changed = self
            .db()
            .execute(
                &format!(
                    "UPDATE jobs SET state = ?2, message = ?3, result = ?4, finished_at = ?5, stage = ''{fraction_sql} \
                     WHERE id = ?1"
                ),
                params![id, state.name(), message, result, now()],
            )
            .map_err(db_error)?;
        Ok(changed > 0)
    }

    /// Marks a job for cancellation; a queued one is cancelled at once. Returns the job
    /// as it is afterwards.
    fn request_cancel(&self, id: &str) -> Result<Option<JobRecord>, JobError> {
        {
            let db = self.db();
            db.execute(
                "UPDATE jobs SET state = 'cancelled', finished_at = ?2, message = 'cancelled before it started' \
                 WHERE id = ?1 AND state = 'queued'",
                params![id, now()],
            )
            .map_err(db_error)?;
            db.execute(
                "UPDATE jobs SET cancel = 1 WHERE id = ?1 AND state = 'running'",
                [id],
            )
            .map_err(db_error)?;
        }
        self.get(id)
    }

    /// At start: jobs left `running` by a process that died go back to the queue (or to
    /// cancelled, when a cancel was asked, or to failed once they have been started
    /// `max_attempts` times: a job that kills its worker must not do so forever). Returns
    /// the requeued ids.
    fn recover(&self, max_attempts: u32) -> Result<Vec<String>, JobError> {
        let db = self.db();
        db.execute(
            "UPDATE jobs SET state = 'cancelled', finished_at = ?1, message = 'cancelled (the server stopped while it ran)' \
             WHERE state = 'running' AND cancel = 1",
            [now()],
        )
        .map_err(db_error)?;
        db.execute(
            &format!(
                "UPDATE jobs SET state = 'failed', finished_at = ?1, message = {GAVE_UP_MESSAGE_SQL} \
                 WHERE state = 'running' AND attempts >= ?2"
            ),
            params![now(), max_attempts],
        )
        .map_err(db_error)?;
        let mut statement = db
            .prepare("SELECT id FROM jobs WHERE state = 'running' ORDER BY seq")
            .map_err(db_error)?;
        let ids: Vec<String> = statement
            .query_map([], |r| r.get(0))
            .map_err(db_error)?
            .collect::<rusqlite::Result<_>>()
            .map_err(db_error)?;
        db.execute(
            "UPDATE jobs SET state = 'queued', stage = '', message = 'interrupted by a server restart; re-running' \
             WHERE state = 'running'",
            [],
        )
        .map_err(db_error)?;
        Ok(ids)
    }
}
