//! The server's configuration: `lesv.toml`, every key overridable by an environment
//! variable `LESV_<KEY>` (keys are unique across sections) and by a `serve` flag.
//! Precedence: flag > environment > file > default. See `deploy/lesv.toml` for a
//! commented example with every key and its default.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Config {
    pub server: ServerSection,
    pub models: ModelsSection,
    pub jobs: JobsSection,
    pub store: StoreSection,
    pub auth: AuthSection,
    pub tls: TlsSection,
    pub limits: Limits,
    pub observability: ObservabilitySection,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ServerSection {
    /// Data directory: volumes in `data/scenes/<id>/`, the job database, caches.
    pub data: Option<PathBuf>,
    pub addr: SocketAddr,
    /// Seconds between scans for new or replaced volumes (0: only at start).
    pub rescan_secs: u64,
    /// Listen on a non-loopback address without TLS and tokens anyway.
    pub insecure: bool,
    /// Where scans, fusion and reconstruction's ray kernels run: `auto` (a real GPU when
    /// present, else the CPU), `cpu`, or `gpu` (any adapter, software ones included; an
    /// error without one).
    pub device: lesv_gpu::ComputeDevice,
    /// Ask the kernel to read a scene's shards into the page cache as it loads
    /// (`madvise(WILLNEED)`), so the first query does not wait on the disk.
    pub prefetch: bool,
    /// Where the browser viewer is served (plain HTTP: the page and its JSON endpoints);
    /// unset = no viewer.
    pub http: Option<SocketAddr>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelsSection {
    pub text_model: Option<PathBuf>,
    pub image_model: Option<PathBuf>,
    /// Depth tower: the monocular prior of reconstruction jobs.
    pub depth_model: Option<PathBuf>,
    pub onnxruntime: Option<PathBuf>,
    pub text_cache: usize,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobsSection {
    /// Directories fusion jobs may read scenes from (default `data/inbox`).
    pub allow_roots: Vec<PathBuf>,
    pub max_running_jobs: usize,
    /// Queries only: no Reconstruction service, no job database.
    pub no_jobs: bool,
    /// Times a job may be started: one whose worker died that often (killed, out of
    /// memory) ends FAILED instead of being re-run at every start.
    pub max_job_attempts: u32,
    /// Largest image a job decodes (colour, depth or feature map), in pixels; checked
    /// from the file's header before anything is allocated.
    pub max_image_pixels: u64,
    /// Where jobs are kept: unset (or `sqlite`) is `data/jobs.db`, owned by this one
    /// process; `postgres://…` is a PostgreSQL database shared with other servers and
    /// `lesv worker`s (its password is redacted wherever the configuration is shown;
    /// `?sslmode=require` connects over verified TLS).
    pub job_queue: Option<String>,
    /// Run no jobs here (a shared queue only): this server takes submissions and answers
    /// for jobs, `lesv worker` processes run them.
    pub no_workers: bool,
    /// Seconds a running job's lease lasts on a shared queue: a worker renews it every
    /// third of that, and a job whose worker stopped renewing (killed, machine gone) is
    /// run again by another that long after.
    pub job_lease_secs: f64,
}

/// Where published volumes are kept for every node (`lesv_store`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct StoreSection {
    /// Unset: volumes live in `data/scenes` only. `s3://BUCKET/PREFIX` (an S3 bucket;
    /// credentials and region from the standard AWS environment) or `file:///PATH` (a
    /// directory every node mounts): workers upload each volume they publish there,
    /// servers list its scenes and keep verified copies in `data/scenes`.
    pub volume_store: Option<String>,
    /// An S3-compatible server to use instead of AWS (MinIO, Ceph, moto), e.g.
    /// `http://127.0.0.1:9000`.
    pub s3_endpoint: Option<String>,
    /// Disk a server's copies of store scenes may take in `data/scenes`; copies of
    /// scenes not loaded go, least recently queried first (0 = no bound).
    pub store_cache_bytes: u64,
    /// Seconds a superseded version stays in the store before a worker deletes it (a
    /// server may be fetching it).
    pub store_gc_grace_secs: f64,
}

impl Default for StoreSection {
    fn default() -> Self {
        StoreSection {
            volume_store: None,
            s3_endpoint: None,
            store_cache_bytes: 50 << 30,
            store_gc_grace_secs: 3600.0,
        }
    }
}

#[derive(Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AuthSection {
    /// A file with one bearer token per line (`#` comments and blank lines ignored).
    pub tokens_file: Option<PathBuf>,
    /// Tokens given directly (meant for `LESV_TOKENS=a,b`, not for the file).
    pub tokens: Vec<String>,
}

impl std::fmt::Debug for AuthSection {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("AuthSection")
            .field("tokens_file", &self.tokens_file)
            .field("tokens", &format!("<{} redacted>", self.tokens.len()))
            .finish()
    }
}

#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TlsSection {
    /// PEM certificate chain and private key; both or neither.
    pub tls_cert: Option<PathBuf>,
    pub tls_key: Option<PathBuf>,
    /// PEM CA bundle: when set, clients must present a certificate it signed (mTLS).
    pub tls_client_ca: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Limits {
    /// Largest request or response message, bytes.
    pub max_message_bytes: usize,
    /// Most points one TransferPoints call may send (all chunks together).
    pub max_points_per_request: usize,
    /// Most voxels one Similarity or Mask answer may hold (`top_k` above it is refused;
    /// an answer that would exceed it is RESOURCE_EXHAUSTED).
    pub max_results: usize,
    /// Deadline given to calls that bring none, and the longest one honoured, seconds.
    pub default_deadline_secs: f64,
    pub max_deadline_secs: f64,
    /// Calls in flight at once (health checks excepted); more are shed with
    /// RESOURCE_EXHAUSTED instead of queueing.
    pub max_concurrent_requests: usize,
    /// Bytes of loaded scenes kept mapped; beyond it the least recently used scenes are
    /// unloaded (and mapped again on their next query). 0 = no budget.
    pub scene_memory_budget_bytes: u64,
    /// WatchJob and Health/Watch streams open at once (they take no call permit).
    pub max_watch_streams: usize,
    /// Negatives one RELEVANCY query may bring.
    pub max_negatives: usize,
    /// Texts one EncodeText call, or one TransferPoints label set, may encode.
    pub max_texts_per_request: usize,
    /// Labels x points one TransferPoints chunk may score (its cost is this times D).
    pub max_label_point_pairs: u64,
    /// Pixels one Render call may ask for (width x height).
    pub max_render_pixels: u64,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LogFormat {
    Text,
    Json,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ObservabilitySection {
    pub log_format: LogFormat,
    /// Where Prometheus scrapes `GET /metrics` (plain HTTP); unset = no metrics endpoint.
    pub metrics_addr: Option<SocketAddr>,
    /// `GET /metrics` needs `authorization: Bearer <token>` with one of the server's tokens.
    pub metrics_require_token: bool,
}

impl Default for Config {
    fn default() -> Self {
        Config {
            server: ServerSection {
                data: None,
                addr: SocketAddr::from(([127, 0, 0, 1], 50051)),
                rescan_secs: 2,
                insecure: false,
                device: lesv_gpu::ComputeDevice::Auto,
                prefetch: true,
                http: None,
            },
            models: ModelsSection {
                text_model: None,
                image_model: None,
                depth_model: None,
                onnxruntime: None,
                text_cache: lesv_models::text::DEFAULT_CACHE_ENTRIES,
            },
            jobs: JobsSection {
                allow_roots: Vec::new(),
                max_running_jobs: 1,
                no_jobs: false,
                max_job_attempts: 3,
                max_image_pixels: lesv_scene::DEFAULT_MAX_IMAGE_PIXELS,
                job_queue: None,
                no_workers: false,
                job_lease_secs: 30.0,
            },
            store: StoreSection::default(),
            auth: AuthSection::default(),
            tls: TlsSection::default(),
            limits: Limits::default(),
            observability: ObservabilitySection {
                log_format: LogFormat::Text,
                metrics_addr: None,
                metrics_require_token: false,
            },
        }
    }
}

impl Default for ServerSection {
    fn default() -> Self {
        Config::default().server
    }
}

impl Default for JobsSection {
    fn default() -> Self {
        Config::default().jobs
    }
}

impl Default for ModelsSection {
    fn default() -> Self {
        Config::default().models
    }
}

impl Default for ObservabilitySection {
    fn default() -> Self {
        Config::default().observability
    }
}

impl Default for Limits {
    fn default() -> Self {
        Limits {
            max_message_bytes: 64 << 20,
            max_points_per_request: 50_000_000,
            max_results: 10_000_000,
            default_deadline_secs: 300.0,
            max_deadline_secs: 3600.0,
            max_concurrent_requests: 256,
            scene_memory_budget_bytes: 0,
            max_watch_streams: 64,
            max_negatives: 64,
            max_texts_per_request: 1024,
            max_label_point_pairs: 1 << 26,
            max_render_pixels: 1 << 24,
        }
    }
}

/// Every key, with its section: the environment variable of `key` is `LESV_<KEY>`.
pub const KEYS: &[(&str, &str)] = &[
    ("server", "data"),
    ("server", "addr"),
    ("server", "rescan_secs"),
    ("server", "insecure"),
    ("server", "device"),
    ("server", "prefetch"),
    ("server", "http"),
    ("models", "text_model"),
    ("models", "image_model"),
    ("models", "depth_model"),
    ("models", "onnxruntime"),
    ("models", "text_cache"),
    ("jobs", "allow_roots"),
    ("jobs", "max_running_jobs"),
    ("jobs", "no_jobs"),
    ("jobs", "max_job_attempts"),
    ("jobs", "max_image_pixels"),
    ("jobs", "job_queue"),
    ("jobs", "no_workers"),
    ("jobs", "job_lease_secs"),
    ("store", "volume_store"),
    ("store", "s3_endpoint"),
    ("store", "store_cache_bytes"),
    ("store", "store_gc_grace_secs"),
    ("auth", "tokens_file"),
    ("auth", "tokens"),
    ("tls", "tls_cert"),
    ("tls", "tls_key"),
    ("tls", "tls_client_ca"),
    ("limits", "max_message_bytes"),
    ("limits", "max_points_per_request"),
    ("limits", "max_results"),
    ("limits", "default_deadline_secs"),
    ("limits", "max_deadline_secs"),
    ("limits", "max_concurrent_requests"),
    ("limits", "scene_memory_budget_bytes"),
    ("limits", "max_watch_streams"),
    ("limits", "max_negatives"),
    ("limits", "max_texts_per_request"),
    ("limits", "max_label_point_pairs"),
    ("limits", "max_render_pixels"),
    ("observability", "log_format"),
    ("observability", "metrics_addr"),
    ("observability", "metrics_require_token"),
];

/// Keys whose values are lists: their environment variables are comma-separated.
const LIST_KEYS: &[&str] = &["allow_roots", "tokens"];

#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    #[error("environment variable {var}: {message}")]
    Env { var: String, message: String },
    #[error("{0}")]
    Invalid(String),
}

/// A value as it appears in TOML, from an environment variable or a flag's text:
/// booleans and numbers as such, anything else a string.
fn value_of(key: &str, raw: &str) -> toml::Value {
    if LIST_KEYS.contains(&key) {
        return toml::Value::Array(
            raw.split(',')
                .map(str::trim)
                .filter(|s| !s.is_empty())
                .map(|s| toml::Value::String(s.into()))
                .collect(),
        );
    }
    // `raw` alone is not a TOML document: parse it as the value of a key.
    match toml::from_str::<toml::Table>(&format!("v = {raw}")) {
        Ok(mut t) => match t.remove("v") {
            Some(
                v @ (toml::Value::Boolean(_) | toml::Value::Integer(_) | toml::Value::Float(_)),
            ) => v,
            _ => toml::Value::String(raw.into()),
        },
        Err(_) => toml::Value::String(raw.into()),
    }
}

impl Config {
    /// Defaults, then `file` (if any), then `LESV_<KEY>` variables from `env`, then
    /// `overrides` (`(key, value)` from flags); checked for consistency.
    pub fn resolve(
        file: Option<&Path>,
        env: impl Fn(&str) -> Option<String>,
        overrides: &[(&str, toml::Value)],
    ) -> Result<Config, ConfigError> {
        let mut table = match file {
            Some(path) => {
                let bad = |message: String| ConfigError::File {
                    path: path.into(),
                    message,
                };
                let text = std::fs::read_to_string(path)
                    .map_err(|e| bad(format!("cannot read it: {e}")))?;
                let table: toml::Table =
                    toml::from_str(&text).map_err(|e| bad(format!("not valid TOML: {e}")))?;
                // Unknown sections or keys are refused here, with the file's name.
                table
                    .clone()
                    .try_into::<Config>()
                    .map_err(|e| bad(e.message().to_string()))?;
                table
            }
            None => toml::Table::new(),
        };
        fn set(table: &mut toml::Table, section: &str, key: &str, value: toml::Value) {
            let entry = table
                .entry(section)
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            if let toml::Value::Table(t) = entry {
                t.insert(key.into(), value);
            }
        }
        let before_env = table.clone();
        let mut from_env: Vec<(String, &str, &str, toml::Value)> = Vec::new();
        for (section, key) in KEYS {
            let var = format!("LESV_{}", key.to_ascii_uppercase());
            if let Some(raw) = env(&var).filter(|v| !v.is_empty()) {
                let value = value_of(key, &raw);
                set(&mut table, section, key, value.clone());
                from_env.push((var, section, key, value));
            }
        }
        for (key, value) in overrides {
            let (section, _) = KEYS
                .iter()
                .find(|(_, k)| k == key)
                .ok_or_else(|| ConfigError::Invalid(format!("no configuration key {key:?}")))?;
            set(&mut table, section, key, value.clone());
        }
        let config: Config =
            toml::Value::Table(table)
                .try_into()
                .map_err(|e: toml::de::Error| {
                    // serde does not say which key was wrong: find the environment variable
                    // (file errors were caught above) whose value alone fails.
                    let message = e.message().to_string();
                    from_env
                        .iter()
                        .find(|(_, section, key, value)| {
                            let mut alone = before_env.clone();
                            set(&mut alone, section, key, value.clone());
                            toml::Value::Table(alone).try_into::<Config>().is_err()
                        })
                        .map(|(var, ..)| ConfigError::Env {
                            var: var.clone(),
                            message: message.clone(),
                        })
                        .unwrap_or(ConfigError::Invalid(message))
                })?;
        config.check()?;
        Ok(config)
    }

    /// Consistency that does not need the file system.
    fn check(&self) -> Result<(), ConfigError> {
        let invalid = |m: String| Err(ConfigError::Invalid(m));
        let l = &self.limits;
        if l.max_message_bytes < 1024 {
            return invalid(format!(
                "max_message_bytes {} is below 1024",
                l.max_message_bytes
            ));
        }
        if l.max_points_per_request == 0
            || l.max_results == 0
            || l.max_concurrent_requests == 0
            || l.max_watch_streams == 0
            || l.max_negatives == 0
            || l.max_texts_per_request == 0
            || l.max_label_point_pairs == 0
            || l.max_render_pixels == 0
        {
            return invalid(
                "max_points_per_request, max_results, max_concurrent_requests, max_watch_streams, max_negatives, max_texts_per_request, max_label_point_pairs and max_render_pixels must be at least 1"
                    .into(),
            );
        }
        if self.jobs.max_job_attempts == 0 || self.jobs.max_image_pixels == 0 {
            return invalid("max_job_attempts and max_image_pixels must be at least 1".into());
        }
        if self.observability.metrics_require_token && !self.auth_enabled() {
            return invalid(
                "metrics_require_token needs bearer tokens (tokens_file or LESV_TOKENS)".into(),
            );
        }
        if !(l.default_deadline_secs > 0.0
            && l.max_deadline_secs >= l.default_deadline_secs
            && l.max_deadline_secs.is_finite())
        {
            return invalid(format!(
                "deadlines must satisfy 0 < default_deadline_secs ({}) <= max_deadline_secs ({})",
                l.default_deadline_secs, l.max_deadline_secs
            ));
        }
        if self.tls.tls_cert.is_some() != self.tls.tls_key.is_some() {
            return invalid("tls_cert and tls_key go together".into());
        }
        if self.tls.tls_client_ca.is_some() && self.tls.tls_cert.is_none() {
            return invalid("tls_client_ca needs tls_cert and tls_key".into());
        }
        if self.jobs.max_running_jobs == 0 {
            return invalid("max_running_jobs must be at least 1".into());
        }
        let queue = lesv_jobs::QueueLocation::parse(self.jobs.job_queue.as_deref())
            .map_err(|e| ConfigError::Invalid(e.to_string()))?;
        if self.jobs.no_workers && !queue.is_shared() {
            return invalid(
                "no_workers needs a shared job queue (job_queue = \"postgres://…\"): with the SQLite queue nothing else could run the jobs"
                    .into(),
            );
        }
        let store = &self.store;
        match &store.volume_store {
            Some(url) => {
                lesv_store::Location::parse(url, store.s3_endpoint.as_deref())
                    .map_err(|e| ConfigError::Invalid(e.to_string()))?;
            }
            None if store.s3_endpoint.is_some() => {
                return invalid("s3_endpoint needs an s3:// volume_store".into());
            }
            None => {}
        }
        if !(store.store_gc_grace_secs.is_finite() && store.store_gc_grace_secs >= 0.0) {
            return invalid(format!(
                "store_gc_grace_secs {} must be a number of seconds, 0 or more",
                store.store_gc_grace_secs
            ));
        }
        if !(self.jobs.job_lease_secs.is_finite() && self.jobs.job_lease_secs >= 3.0) {
            return invalid(format!(
                "job_lease_secs {} must be at least 3 seconds",
                self.jobs.job_lease_secs
            ));
        }
        Ok(())
    }

    pub fn tls_enabled(&self) -> bool {
        self.tls.tls_cert.is_some()
    }

    pub fn auth_enabled(&self) -> bool {
        self.auth.tokens_file.is_some() || !self.auth.tokens.is_empty()
    }

    /// Why the server must not listen as configured, if it must not: a non-loopback
    /// address without both TLS and tokens, unless `insecure`.
    pub fn exposure_problem(&self) -> Option<String> {
        if self.server.addr.ip().is_loopback() || self.server.insecure {
            return None;
        }
        let missing: Vec<&str> = [
            (!self.tls_enabled()).then_some("TLS (tls_cert, tls_key)"),
            (!self.auth_enabled()).then_some("bearer tokens (tokens_file or LESV_TOKENS)"),
        ]
        .into_iter()
        .flatten()
        .collect();
        (!missing.is_empty()).then(|| {
            format!(
                "refusing to listen on {} (not loopback) without {}: anyone who can reach it could read every scene and submit jobs; configure them, or pass --insecure (server.insecure) if the network is trusted",
                self.server.addr,
                missing.join(" and ")
            )
        })
    }

    /// Why the viewer is exposed, if it is: plain HTTP on a non-loopback address without
    /// tokens (its endpoints answer queries on every scene), and not `insecure`.
    pub fn http_exposure_problem(&self) -> Option<String> {
        let addr = self.server.http?;
        (!addr.ip().is_loopback() && !self.auth_enabled() && !self.server.insecure).then(|| {
            format!(
                "the viewer's address {addr} (server.http) is not loopback and no tokens are set: anyone who can reach it can query every scene; set tokens (the page then asks for one), serve it on 127.0.0.1, or pass --insecure"
            )
        })
    }

    /// Why `/metrics` is exposed, if it is: served on a non-loopback address with no token
    /// required (it names scenes and shows traffic to anyone who can reach it).
    pub fn metrics_exposure_problem(&self) -> Option<String> {
        let addr = self.observability.metrics_addr?;
        (!addr.ip().is_loopback() && !self.observability.metrics_require_token).then(|| {
            format!(
                "metrics_addr {addr} is not loopback and /metrics needs no token: anyone who can reach it sees scene names and traffic; set metrics_require_token (with tokens), or serve metrics on 127.0.0.1"
            )
        })
    }

    /// The effective configuration as TOML, with tokens and the job queue's password
    /// redacted.
    pub fn to_toml_redacted(&self) -> String {
        let mut shown = self.clone();
        shown.jobs.job_queue = shown.jobs.job_queue.as_deref().map(lesv_jobs::redact_url);
        shown.auth.tokens = shown
            .auth
            .tokens
            .iter()
            .map(|_| "<redacted>".to_string())
            .collect();
        toml::to_string_pretty(&shown).expect("a config serialises")
    }
}

/// The bearer tokens: `tokens` plus the lines of `tokens_file`.
pub fn load_tokens(auth: &AuthSection) -> Result<Vec<String>, ConfigError> {
    let mut tokens = auth.tokens.clone();
    if let Some(path) = &auth.tokens_file {
        let text = std::fs::read_to_string(path).map_err(|e| ConfigError::File {
            path: path.clone(),
            message: format!("cannot read the tokens file: {e}"),
        })?;
        tokens.extend(
            text.lines()
                .map(str::trim)
                .filter(|l| !l.is_empty() && !l.starts_with('#'))
                .map(String::from),
        );
    }
    if let Some(short) = tokens.iter().find(|t| t.len() < 16) {
        return Err(ConfigError::Invalid(format!(
            "a bearer token of {} characters is too short to be secret; use at least 16 (e.g. `openssl rand -hex 32`)",
            short.len()
        )));
    }
    if (auth.tokens_file.is_some() || !auth.tokens.is_empty()) && tokens.is_empty() {
        return Err(ConfigError::Invalid(
            "auth is configured but no token was found".into(),
        ));
    }
    Ok(tokens)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn no_env(_: &str) -> Option<String> {
        None
    }

    #[test]
    fn every_field_is_a_listed_key() {
        let mut all = Config::default();
        all.server.data = Some("d".into());
        all.models.text_model = Some("t".into());
        all.models.image_model = Some("i".into());
        all.models.depth_model = Some("dm".into());
        all.models.onnxruntime = Some("o".into());
        all.auth.tokens_file = Some("f".into());
        all.auth.tokens = vec!["x".repeat(16)];
        all.tls.tls_cert = Some("c".into());
        all.tls.tls_key = Some("k".into());
        all.tls.tls_client_ca = Some("ca".into());
        all.observability.metrics_addr = Some("127.0.0.1:9000".parse().unwrap());
        all.server.http = Some("127.0.0.1:8080".parse().unwrap());
        all.jobs.allow_roots = vec!["r".into()];
        all.jobs.job_queue = Some("postgres://db/lesv".into());
        all.store.volume_store = Some("s3://bucket/volumes".into());
        all.store.s3_endpoint = Some("http://127.0.0.1:9000".into());
        let table: toml::Table = toml::from_str(&toml::to_string(&all).unwrap()).unwrap();
        let mut found: Vec<(String, String)> = Vec::new();
        for (section, value) in &table {
            for key in value.as_table().unwrap().keys() {
                found.push((section.clone(), key.clone()));
            }
        }
        found.sort();
        let mut listed: Vec<(String, String)> = KEYS
            .iter()
            .map(|(s, k)| (s.to_string(), k.to_string()))
            .collect();
        listed.sort();
        assert_eq!(found, listed);
    }

    #[test]
    fn a_shared_queue_is_checked_and_its_password_never_shown() {
        let env = |var: &str| {
            (var == "LESV_JOB_QUEUE").then(|| "postgres://lesv:hunter2@db:5432/lesv".to_string())
        };
        let no_workers = [("no_workers", toml::Value::Boolean(true))];
        let config = Config::resolve(None, env, &no_workers).unwrap();
        assert_eq!(
            config.jobs.job_queue.as_deref(),
            Some("postgres://lesv:hunter2@db:5432/lesv")
        );
        let shown = config.to_toml_redacted();
        assert!(
            !shown.contains("hunter2") && shown.contains("postgres://lesv:***@db:5432/lesv"),
            "{shown}"
        );
        // Without a shared queue nothing would run the jobs.
        let refused = Config::resolve(None, |_| None, &no_workers).unwrap_err();
        assert!(
            refused.to_string().contains("shared job queue"),
            "{refused}"
        );
        let bad = |var: &str| (var == "LESV_JOB_QUEUE").then(|| "redis://x:hunter2@h".to_string());
        let refused = Config::resolve(None, bad, &[]).unwrap_err().to_string();
        assert!(
            !refused.contains("hunter2") && refused.contains("postgres://"),
            "{refused}"
        );
        let short = [("job_lease_secs", toml::Value::Float(0.5))];
        assert!(Config::resolve(None, env, &short).is_err());
    }

    #[test]
    fn flags_beat_environment_beat_file_beat_defaults() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("lesv.toml");
        std::fs::write(
            &file,
            "[server]\ndata = \"/from/file\"\nrescan_secs = 7\n[limits]\nmax_results = 100\nmax_concurrent_requests = 9\n",
        )
        .unwrap();
        let env = |var: &str| match var {
            "LESV_RESCAN_SECS" => Some("11".to_string()),
            "LESV_MAX_RESULTS" => Some("200".to_string()),
            "LESV_ALLOW_ROOTS" => Some("/a, /b".to_string()),
            "LESV_INSECURE" => Some("true".to_string()),
            _ => None,
        };
        let config = Config::resolve(
            Some(&file),
            env,
            &[("max_results", toml::Value::Integer(300))],
        )
        .unwrap();
        assert_eq!(config.server.data, Some(PathBuf::from("/from/file")));
        assert_eq!(config.server.rescan_secs, 11);
        assert_eq!(config.limits.max_results, 300);
        assert_eq!(config.limits.max_concurrent_requests, 9);
        assert_eq!(
            config.limits.max_points_per_request,
            Limits::default().max_points_per_request
        );
        assert_eq!(
            config.jobs.allow_roots,
            vec![PathBuf::from("/a"), PathBuf::from("/b")]
        );
        assert!(config.server.insecure);
    }

    #[test]
    fn bad_configs_are_clear_errors() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("lesv.toml");
        let error = |text: &str| {
            std::fs::write(&file, text).unwrap();
            Config::resolve(Some(&file), no_env, &[])
                .unwrap_err()
                .to_string()
        };
        assert!(error("[server]\nport = 1\n").contains("unknown field `port`"));
        assert!(error("[nonsense]\n").contains("unknown field `nonsense`"));
        assert!(error("[server\n").contains("not valid TOML"));
        assert!(error("[limits]\nmax_results = \"many\"\n").contains("lesv.toml"));
        assert!(error("[tls]\ntls_cert = \"c.pem\"\n").contains("go together"));
        assert!(
            error("[limits]\ndefault_deadline_secs = 10.0\nmax_deadline_secs = 5.0\n")
                .contains("deadlines")
        );
        let env = |var: &str| (var == "LESV_MAX_RESULTS").then(|| "lots".to_string());
        let e = Config::resolve(None, env, &[]).unwrap_err().to_string();
        assert!(e.contains("LESV_MAX_RESULTS"), "{e}");
        let missing =
            Config::resolve(Some(&tmp.path().join("none.toml")), no_env, &[]).unwrap_err();
        assert!(missing.to_string().contains("cannot read"));
    }

    #[test]
    fn non_loopback_needs_tls_and_tokens_unless_insecure() {
        let mut config = Config::default();
        assert_eq!(config.exposure_problem(), None);
        config.server.addr = "0.0.0.0:50051".parse().unwrap();
        let problem = config.exposure_problem().unwrap();
        assert!(
            problem.contains("TLS") && problem.contains("tokens") && problem.contains("--insecure")
        );
        config.tls.tls_cert = Some("c".into());
        config.tls.tls_key = Some("k".into());
        let problem = config.exposure_problem().unwrap();
        assert!(!problem.contains("TLS (") && problem.contains("tokens"));
        config.auth.tokens = vec!["t".repeat(20)];
        assert_eq!(config.exposure_problem(), None);
        config.tls = TlsSection::default();
        config.server.insecure = true;
        assert_eq!(config.exposure_problem(), None);
        assert!(!config.to_toml_redacted().contains(&"t".repeat(20)));
    }

    #[test]
    fn tokens_come_from_the_file_and_the_list() {
        let tmp = tempfile::tempdir().unwrap();
        let file = tmp.path().join("tokens");
        std::fs::write(&file, "# robots\nabcdefghijklmnopqrstuvwxyz\n\n").unwrap();
        let auth = AuthSection {
            tokens_file: Some(file.clone()),
            tokens: vec!["0123456789abcdef0123".into()],
        };
        assert_eq!(load_tokens(&auth).unwrap().len(), 2);
        let short = AuthSection {
            tokens_file: None,
            tokens: vec!["short".into()],
        };
        assert!(
            load_tokens(&short)
                .unwrap_err()
                .to_string()
                .contains("too short")
        );
        std::fs::write(&file, "# nothing\n").unwrap();
        let empty = AuthSection {
            tokens_file: Some(file),
            tokens: vec![],
        };
        assert!(
            load_tokens(&empty)
                .unwrap_err()
                .to_string()
                .contains("no token")
        );
    }
}
