//! The job table shared by many processes: PostgreSQL, through the synchronous
//! rust-postgres client.
//!
//! - **Claiming** takes the oldest claimable row with `FOR UPDATE SKIP LOCKED`, so two
//!   workers claiming at once take different jobs and never wait on each other.
//! - **Leases.** A claimed job carries its worker's id (`lease_owner`) and an expiry
//!   (`lease_expires`, on the database's clock, so workers' clocks need not agree). The
//!   worker renews it while the job runs. Once it has run out, the job is claimable again
//!   (one more attempt), or it ends FAILED at `max_attempts` or CANCELLED when a cancel
//!   was asked. Progress and the final state are written only by the lease's holder, so a
//!   worker that lost its job (a long pause, a partition) cannot overwrite the outcome of
//!   the worker that took it over.
//! - **Schema** by versioned migrations (`MIGRATIONS`), applied in one transaction under
//!   an advisory lock, so workers starting together migrate once; a database migrated by
//!   a newer lesv is refused rather than misread.
//!
//! One connection per process, on a thread of its own: the client blocks on a Tokio
//! runtime of its own, which must not run inside the server's async tasks; callers here
//! may be either. A connection that broke is opened again on the next call.

use std::sync::mpsc;
use std::time::Duration;

use postgres::{Client, NoTls, Transaction};

use super::queue::{COLUMNS, GAVE_UP_MESSAGE_SQL, JobQueue, Lease, StoredJob, redact_url};
use super::{JobError, JobProgress, JobRecord, JobSpec, JobState};

/// Now, in Unix seconds, on the database's clock.
const NOW: &str = "EXTRACT(EPOCH FROM clock_timestamp())::float8";

/// Serialises migrations across processes (`pg_advisory_xact_lock`): "lesvjobs" in ASCII.
const MIGRATION_LOCK: i64 = 0x6c65_7376_6a6f_6273;

/// Versioned schema steps: (version, what it does, SQL). Append only: a database records
/// the versions it has, and each process applies the ones it lacks.
const MIGRATIONS: &[(i32, &str, &str)] = &[(
    1,
    "the job table with leases",
    "CREATE TABLE lesv_jobs (
        seq           BIGSERIAL PRIMARY KEY,
        id            TEXT NOT NULL UNIQUE,
        scene_id      TEXT NOT NULL,
        source        TEXT NOT NULL,
        options       TEXT NOT NULL,
        state         TEXT NOT NULL,
        stage         TEXT NOT NULL DEFAULT '',
        fraction      DOUBLE PRECISION NOT NULL DEFAULT 0,
        voxels        BIGINT NOT NULL DEFAULT 0,
        message       TEXT NOT NULL DEFAULT '',
        result        TEXT,
        attempts      BIGINT NOT NULL DEFAULT 0,
        cancel        BOOLEAN NOT NULL DEFAULT FALSE,
        created_at    DOUBLE PRECISION NOT NULL,
        started_at    DOUBLE PRECISION,
        finished_at   DOUBLE PRECISION,
        training      TEXT,
        -- The worker running the job (or that ran it last), and until when its lease
        -- lasts (Unix seconds, database clock; NULL once the job ended).
        lease_owner   TEXT,
        lease_expires DOUBLE PRECISION
    );
    CREATE INDEX lesv_jobs_state ON lesv_jobs (state, seq);",
)];

/// The PostgreSQL sibling of [`JobQueue`].
pub struct PostgresQueue {
    requests: mpsc::Sender<Request>,
    /// This process's id on the leases it takes: host, pid and a random suffix.
    owner: String,
    lease: Duration,
}

type Request = Box<dyn FnOnce(&mut Session) + Send>;

/// The connection thread's state.
struct Session {
    config: postgres::Config,
    /// Set when the URL asks for TLS (`sslmode=require`).
    tls: Option<tokio_postgres_rustls::MakeRustlsConnect>,
    client: Option<Client>,
}

impl Session {
    fn client(&mut self) -> Result<&mut Client, postgres::Error> {
        if self.client.as_ref().is_none_or(Client::is_closed) {
            self.client = None;
            self.client = Some(match &self.tls {
                Some(tls) => self.config.connect(tls.clone())?,
                None => self.config.connect(NoTls)?,
            });
        }
        Ok(self.client.as_mut().expect("connected above"))
    }
}

/// The connection settings of `url`, and its TLS when it asks for TLS. Takes libpq's
/// forms that rust-postgres does not: `sslmode=verify-ca`/`verify-full` (TLS with the
/// certificate verified, which every TLS connection here is) and `sslrootcert=PATH`
/// (the CA to verify against; else `PGSSLROOTCERT`, else the public web roots).
fn connection_settings(
    url: &str,
) -> Result<
    (
        postgres::Config,
        Option<tokio_postgres_rustls::MakeRustlsConnect>,
    ),
    JobError,
> {
    let bad =
        |what: String| JobError::InvalidArgument(format!("job queue {}: {what}", redact_url(url)));
    let mut root_cert = std::env::var_os("PGSSLROOTCERT").map(std::path::PathBuf::from);
    let mut kept = Vec::new();
    let (base, query) = url.split_once('?').unwrap_or((url, ""));
    for pair in query.split('&').filter(|p| !p.is_empty()) {
        match pair.split_once('=') {
            Some(("sslrootcert", path)) => root_cert = Some(path.into()),
            Some(("sslmode", "verify-ca" | "verify-full")) => {
                kept.push("sslmode=require".to_string())
            }
            _ => kept.push(pair.to_string()),
        }
    }
    let cleaned = if kept.is_empty() {
        base.to_string()
    } else {
        format!("{base}?{}", kept.join("&"))
    };
    let config: postgres::Config = cleaned
        .parse()
        .map_err(|e| bad(format!("not a PostgreSQL connection string: {e}")))?;
    if config.get_ssl_mode() != postgres::config::SslMode::Require {
        return Ok((config, None));
    }
    let mut roots = rustls::RootCertStore::empty();
    match &root_cert {
        Some(path) => {
            use rustls::pki_types::{CertificateDer, pem::PemObject};
            let certs = CertificateDer::pem_file_iter(path)
                .and_then(|certs| certs.collect::<Result<Vec<_>, _>>())
                .map_err(|e| bad(format!("sslrootcert {}: {e}", path.display())))?;
            if certs.is_empty() {
                return Err(bad(format!(
                    "sslrootcert {}: no certificate in it",
                    path.display()
                )));
            }
            for cert in certs {
                roots
                    .add(cert)
                    .map_err(|e| bad(format!("sslrootcert {}: {e}", path.display())))?;
            }
        }
        None => roots.extend(webpki_roots::TLS_SERVER_ROOTS.iter().cloned()),
    }
    let tls = rustls::ClientConfig::builder()
        .with_root_certificates(roots)
        .with_no_client_auth();
    Ok((
        config,
        Some(tokio_postgres_rustls::MakeRustlsConnect::new(tls)),
    ))
}

fn pg_error(e: postgres::Error) -> JobError {
    // The server's own message says what is wrong; the client's `Display` alone is often
    // just "db error".
    let detail = match e.as_db_error() {
        Some(db) => format!("{}: {}", db.severity(), db.message()),
        None => {
            let mut text = e.to_string();
            let mut source = std::error::Error::source(&e);
            while let Some(s) = source {
                text = format!("{text}: {s}");
                source = s.source();
            }
            text
        }
    };
    JobError::Store(format!("PostgreSQL: {detail}"))
}

fn decode(row: &postgres::Row) -> Result<JobRecord, postgres::Error> {
    Ok(StoredJob {
        id: row.try_get(0)?,
        scene_id: row.try_get(1)?,
        source: row.try_get(2)?,
        options: row.try_get(3)?,
        state: row.try_get(4)?,
        stage: row.try_get(5)?,
        fraction: row.try_get(6)?,
        voxels: row.try_get(7)?,
        message: row.try_get(8)?,
        result: row.try_get(9)?,
        attempts: row.try_get(10)?,
        cancel: row.try_get(11)?,
        created_at: row.try_get(12)?,
        started_at: row.try_get(13)?,
        finished_at: row.try_get(14)?,
        training: row.try_get(15)?,
    }
    .into_record())
}

fn decode_all(rows: &[postgres::Row]) -> Result<Vec<JobRecord>, postgres::Error> {
    rows.iter().map(decode).collect()
}

impl PostgresQueue {
    /// Connects to `url` (creating or migrating the schema) with `lease` as each running
    /// job's lease: a job whose worker stops renewing it is claimed again that long after.
    pub fn connect(url: &str, lease: Duration) -> Result<PostgresQueue, JobError> {
        let (mut config, tls) = connection_settings(url)?;
        if config.get_connect_timeout().is_none() {
            config.connect_timeout(Duration::from_secs(10));
        }
        if config.get_application_name().is_none() {
            config.application_name("lesv");
        }
        let (requests, incoming) = mpsc::channel::<Request>();
        std::thread::Builder::new()
            .name("lesv-postgres".into())
            .spawn(move || {
                let mut session = Session {
                    config,
                    tls,
                    client: None,
                };
                // Ends when the queue (the only sender) is dropped.
                for request in incoming {
                    request(&mut session);
                }
            })
            .map_err(|e| JobError::Store(format!("cannot start the PostgreSQL thread: {e}")))?;
        let queue = PostgresQueue {
            requests,
            owner: lease_owner(),
            lease: lease.max(Duration::from_secs(1)),
        };
        queue
            .call(migrate)
            .map_err(|e| JobError::Store(format!("{} ({})", e, redact_url(url))))??;
        Ok(queue)
    }

    /// This process's name on the leases it holds.
    pub fn owner(&self) -> &str {
        &self.owner
    }

    /// Runs `work` on the connection thread and waits for its answer.
    fn call<T: Send + 'static>(
        &self,
        work: impl FnOnce(&mut Client) -> Result<T, postgres::Error> + Send + 'static,
    ) -> Result<T, JobError> {
        let (reply, answer) = mpsc::sync_channel(1);
        self.requests
            .send(Box::new(move |session: &mut Session| {
                let _ = reply.send(session.client().and_then(work));
            }))
            .map_err(|_| JobError::Store("the PostgreSQL connection thread stopped".into()))?;
        answer
            .recv()
            .map_err(|_| JobError::Store("the PostgreSQL connection thread stopped".into()))?
            .map_err(pg_error)
    }

    fn lease_secs(&self) -> f64 {
        self.lease.as_secs_f64()
    }
}

/// `host-pid-random`: unique per process without coordination, and says where it runs.
fn lease_owner() -> String {
    use rand::Rng;
    let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
        .ok()
        .or_else(|| std::env::var("HOSTNAME").ok())
        .map(|h| h.trim().to_string())
        .filter(|h| !h.is_empty())
        .unwrap_or_else(|| "host".into());
    format!(
        "{host}-{}-{:06x}",
        std::process::id(),
        rand::rng().random_range(0..0x100_0000u32)
    )
}

/// Applies the migrations the database lacks; refuses one a newer lesv migrated.
fn migrate(client: &mut Client) -> Result<Result<(), JobError>, postgres::Error> {
    let mut tx = client.transaction()?;
    tx.execute("SELECT pg_advisory_xact_lock($1)", &[&MIGRATION_LOCK])?;
    tx.batch_execute(
        "CREATE TABLE IF NOT EXISTS lesv_schema_migrations (
            version     INTEGER PRIMARY KEY,
            description TEXT NOT NULL,
            applied_at  DOUBLE PRECISION NOT NULL
        )",
    )?;
    let current: i32 = tx
        .query_one(
            "SELECT COALESCE(MAX(version), 0) FROM lesv_schema_migrations",
            &[],
        )?
        .get(0);
    let known = MIGRATIONS.last().map_or(0, |m| m.0);
    if current > known {
        return Ok(Err(JobError::Store(format!(
            "the job database is at schema version {current}, newer than this lesv knows ({known}); upgrade lesv"
        ))));
    }
    for (version, description, sql) in MIGRATIONS.iter().filter(|m| m.0 > current) {
        tx.batch_execute(sql)?;
        tx.execute(
            &format!(
                "INSERT INTO lesv_schema_migrations (version, description, applied_at) VALUES ($1, $2, {NOW})"
            ),
            &[version, description],
        )?;
        tracing::info!(version, description, "migrated the PostgreSQL job database");
    }
    tx.commit()?;
    Ok(Ok(()))
}

/// Jobs whose lease ran out and that must not run again: cancelled when a cancel was
/// asked, failed once started `max_attempts` times.
fn end_expired(tx: &mut Transaction<'_>, max_attempts: u32) -> Result<(), postgres::Error> {
    tx.execute(
        &format!(
            "UPDATE lesv_jobs SET state = 'cancelled', finished_at = {NOW}, stage = '', lease_expires = NULL, \
             message = 'cancelled (its worker stopped while it ran)' \
             WHERE state = 'running' AND lease_expires < {NOW} AND cancel"
        ),
        &[],
    )?;
    tx.execute(
        &format!(
            "UPDATE lesv_jobs SET state = 'failed', finished_at = {NOW}, lease_expires = NULL, \
             message = {GAVE_UP_MESSAGE_SQL} \
             WHERE state = 'running' AND lease_expires < {NOW} AND attempts >= $1"
        ),
        &[&i64::from(max_attempts.max(1))],
    )?;
    Ok(())
}

impl JobQueue for PostgresQueue {
    fn insert(&self, id: &str, spec: &JobSpec) -> Result<JobRecord, JobError> {
        let values = [
            id.to_string(),
            spec.scene_id.clone(),
            spec.source.display().to_string(),
            serde_json::to_string(&spec.options).expect("serialisable"),
        ];
        self.call(move |c| {
            let row = c.query_one(
                &format!(
                    "INSERT INTO lesv_jobs (id, scene_id, source, options, state, created_at) \
                     VALUES ($1, $2, $3, $4, 'queued', {NOW}) RETURNING {COLUMNS}"
                ),
                &[&values[0], &values[1], &values[2], &values[3]],
            )?;
            decode(&row)
        })
    }

    fn get(&self, id: &str) -> Result<Option<JobRecord>, JobError> {
        let id = id.to_string();
        self.call(move |c| {
            c.query_opt(
                &format!("SELECT {COLUMNS} FROM lesv_jobs WHERE id = $1"),
                &[&id],
            )?
            .as_ref()
            .map(decode)
            .transpose()
        })
    }

    fn state_counts(&self) -> Result<Vec<(String, u64)>, JobError> {
        self.call(|c| {
            let rows = c.query(
                "SELECT state, COUNT(*) FROM lesv_jobs GROUP BY state ORDER BY state",
                &[],
            )?;
            rows.iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get::<_, i64>(1)? as u64)))
                .collect()
        })
    }

    fn list(&self, state: Option<JobState>, limit: usize) -> Result<Vec<JobRecord>, JobError> {
        let state = state.map(|s| s.name().to_string());
        let limit = limit.min(i64::MAX as usize) as i64;
        self.call(move |c| {
            let rows = c.query(
                &format!(
                    "SELECT {COLUMNS} FROM lesv_jobs WHERE ($1::text IS NULL OR state = $1) \
                     ORDER BY seq DESC LIMIT $2"
                ),
                &[&state, &limit],
            )?;
            decode_all(&rows)
        })
    }

    fn claim_next(&self, max_attempts: u32) -> Result<Option<JobRecord>, JobError> {
        let (owner, lease) = (self.owner.clone(), self.lease_secs());
        self.call(move |c| {
            let mut tx = c.transaction()?;
            end_expired(&mut tx, max_attempts)?;
            let row = tx.query_opt(
                &format!(
                    "UPDATE lesv_jobs SET state = 'running', attempts = attempts + 1, started_at = {NOW}, \
                     stage = 'starting', fraction = 0, voxels = 0, message = '', \
                     lease_owner = $1, lease_expires = {NOW} + $2 \
                     WHERE seq = (SELECT seq FROM lesv_jobs \
                                  WHERE state = 'queued' OR (state = 'running' AND lease_expires < {NOW}) \
                                  ORDER BY seq LIMIT 1 FOR UPDATE SKIP LOCKED) \
                     RETURNING {COLUMNS}"
                ),
                &[&owner, &lease],
            )?;
            let job = row.as_ref().map(decode).transpose()?;
            tx.commit()?;
            Ok(job)
        })
    }

    fn progress(&self, id: &str, progress: &JobProgress) -> Result<(), JobError> {
        let (id, owner, stage) = (id.to_string(), self.owner.clone(), progress.stage.clone());
        let (fraction, voxels) = (
            progress.fraction,
            progress.voxels.min(i64::MAX as u64) as i64,
        );
        let training = progress
            .training
            .as_ref()
            .map(|t| serde_json::to_string(t).expect("serialisable"));
        // A stage without training keeps the last training numbers: they say how the
        // reconstruction ended.
        self.call(move |c| {
            c.execute(
                "UPDATE lesv_jobs SET stage = $3, fraction = $4, voxels = $5, training = COALESCE($6, training) \
                 WHERE id = $1 AND state = 'running' AND lease_owner = $2",
                &[&id, &owner, &stage, &fraction, &voxels, &training],
            )
        })?;
        Ok(())
    }

    fn finish(
        &self,
        id: &str,
        state: JobState,
        message: &str,
        result: Option<&serde_json::Value>,
    ) -> Result<bool, JobError> {
        let (id, owner) = (id.to_string(), self.owner.clone());
        let (state, message) = (state.name().to_string(), message.to_string());
        let result = result.map(|r| r.to_string());
        let changed = self.call(move |c| {
            c.execute(
                &format!(
                    "UPDATE lesv_jobs SET state = $3, message = $4, result = $5, finished_at = {NOW}, stage = '', \
                     fraction = CASE WHEN $3 = 'succeeded' THEN 1 ELSE fraction END, lease_expires = NULL \
                     WHERE id = $1 AND state = 'running' AND lease_owner = $2"
                ),
                &[&id, &owner, &state, &message, &result],
            )
        })?;
        Ok(changed > 0)
    }

    fn request_cancel(&self, id: &str) -> Result<Option<JobRecord>, JobError> {
        let id = id.to_string();
        self.call(move |c| {
            let mut tx = c.transaction()?;
            tx.execute(
                &format!(
                    "UPDATE lesv_jobs SET state = 'cancelled', finished_at = {NOW}, \
                     message = 'cancelled before it started' WHERE id = $1 AND state = 'queued'"
                ),
                &[&id],
            )?;
            tx.execute(
                "UPDATE lesv_jobs SET cancel = TRUE WHERE id = $1 AND state = 'running'",
                &[&id],
            )?;
            let job = tx
                .query_opt(
                    &format!("SELECT {COLUMNS} FROM lesv_jobs WHERE id = $1"),
                    &[&id],
                )?
                .as_ref()
                .map(decode)
                .transpose()?;
            tx.commit()?;
            Ok(job)
        })
    }

    /// Only jobs whose lease ran out: the others belong to live workers.
    fn recover(&self, max_attempts: u32) -> Result<Vec<String>, JobError> {
        self.call(move |c| {
            let mut tx = c.transaction()?;
            end_expired(&mut tx, max_attempts)?;
            let rows = tx.query(
                &format!(
                    "UPDATE lesv_jobs SET state = 'queued', stage = '', lease_owner = NULL, lease_expires = NULL, \
                     message = 'its worker stopped while it ran; re-running' \
                     WHERE state = 'running' AND lease_expires < {NOW} RETURNING id"
                ),
                &[],
            )?;
            tx.commit()?;
            rows.iter().map(|r| r.try_get(0)).collect()
        })
    }

    /// A third of the lease: two renewals may fail (a slow database, a pause) before
    /// another worker could take the job.
    fn lease_renewal(&self) -> Option<Duration> {
        Some(self.lease / 3)
    }

    fn renew(&self, running: &[String]) -> Result<Vec<(String, Lease)>, JobError> {
        let (ids, owner, lease) = (running.to_vec(), self.owner.clone(), self.lease_secs());
        let held: Vec<(String, bool)> = self.call(move |c| {
            let rows = c.query(
                &format!(
                    "UPDATE lesv_jobs SET lease_expires = {NOW} + $3 \
                     WHERE id = ANY($1) AND state = 'running' AND lease_owner = $2 RETURNING id, cancel"
                ),
                &[&ids, &owner, &lease],
            )?;
            rows.iter()
                .map(|r| Ok((r.try_get(0)?, r.try_get(1)?)))
                .collect()
        })?;
        Ok(running
            .iter()
            .map(|id| {
                let lease = match held.iter().find(|(held, _)| held == id) {
                    Some(&(_, cancel)) => Lease::Held { cancel },
                    None => Lease::Lost,
                };
                (id.clone(), lease)
            })
            .collect())
    }

    fn release(&self, running: &[String]) -> Result<(), JobError> {
        let (ids, owner) = (running.to_vec(), self.owner.clone());
        self.call(move |c| {
            c.execute(
                &format!(
                    "UPDATE lesv_jobs SET \
                     state = CASE WHEN cancel THEN 'cancelled' ELSE 'queued' END, \
                     finished_at = CASE WHEN cancel THEN {NOW} END, \
                     message = CASE WHEN cancel THEN 'cancelled while its worker stopped' \
                               ELSE 'its worker stopped; waiting for another' END, \
                     attempts = GREATEST(attempts - 1, 0), stage = '', fraction = 0, voxels = 0, \
                     lease_owner = NULL, lease_expires = NULL \
                     WHERE id = ANY($1) AND state = 'running' AND lease_owner = $2"
                ),
                &[&ids, &owner],
            )
        })?;
        Ok(())
    }

    fn is_shared(&self) -> bool {
        true
    }
}
