//! Published volumes kept beyond one machine, in an object store: S3 or an S3-compatible
//! server (`s3://BUCKET/PREFIX`), or a shared directory (`file:///PATH`), all through the
//! `object_store` crate's one trait, so each is a sibling chosen once by its URL.
//!
//! Layout: `PREFIX/<scene id>/<version>/` holds one volume's files as a local volume
//! directory holds them. A version is `v<unix ms, 13 digits>-<16 hex>`, so versions of
//! a scene sort by the time they were made. Uploading writes the shards and the mesh
//! first and `manifest.json` last: the manifest is the commit point, and a version
//! without one is an upload in flight (or abandoned). A scene's newest committed version
//! is the one served.
//!
//! Downloading (a server's cache fill) writes the files into a hidden staging directory
//! beside the target, opens it with every checksum verified, and only then publishes it
//! under the scene's name in one rename, with a `.lesv-store-version` file naming the
//! version it holds. Bytes that fail the checks never replace what was served.
//!
//! The sync API runs each call on this crate's own small tokio runtime and waits for it,
//! so it may be called from any thread, inside another runtime's blocking pool included.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

use futures::TryStreamExt;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use tokio::io::AsyncWriteExt;

use lesv_volume::{Directory, LocalDirectory, MANIFEST_FILE, Manifest, Volume};

/// The file in a downloaded volume directory naming the store version it holds.
pub const VERSION_FILE: &str = ".lesv-store-version";

/// How the hidden staging directories of downloads in flight begin:
/// `.store-<scene>-<pid>-<nonce>`.
const STAGING_PREFIX: &str = ".store-";

/// Removes the staging directories of fills under `scenes_root` whose process is gone.
pub fn remove_dead_fills(scenes_root: &Path) {
    lesv_volume::remove_dead_staging(scenes_root, STAGING_PREFIX);
}

/// Where a store is, as its URL says.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Location {
    /// `s3://BUCKET/PREFIX`.
    S3 { bucket: String, prefix: String },
    /// `file:///PATH`: a directory every node mounts.
    Directory(PathBuf),
}

impl Location {
    /// `url` checked; `endpoint` (an S3-compatible server) is for `s3://` only.
    pub fn parse(url: &str, endpoint: Option<&str>) -> Result<Location> {
        let bad = |why: &str| StoreError::Location(url.to_string(), why.to_string());
        if let Some(rest) = url.strip_prefix("s3://") {
            let (bucket, prefix) = rest.split_once('/').unwrap_or((rest, ""));
            if bucket.is_empty() {
                return Err(bad("no bucket: expected s3://BUCKET/PREFIX"));
            }
            if let Some(endpoint) = endpoint
                && !(endpoint.starts_with("http://") || endpoint.starts_with("https://"))
            {
                return Err(bad(&format!(
                    "S3 endpoint {endpoint:?}: expected http://HOST:PORT or https://HOST"
                )));
            }
            return Ok(Location::S3 {
                bucket: bucket.to_string(),
                prefix: prefix.to_string(),
            });
        }
        if let Some(path) = url.strip_prefix("file://") {
            if endpoint.is_some() {
                return Err(bad("an S3 endpoint was given for a file:// store"));
            }
            if !path.starts_with('/') {
                return Err(bad("a file:// store needs an absolute path"));
            }
            return Ok(Location::Directory(path.into()));
        }
        Err(bad(
            "expected s3://BUCKET/PREFIX or file:///PATH (no other scheme is supported)",
        ))
    }
}

/// Largest single PUT; larger files go up in parts of this size (S3 allows 5 GiB a PUT,
/// but parts retry cheaply and bound memory).
const PART_BYTES: usize = 16 << 20;

#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("volume store {0:?}: {1}")]
    Location(String, String),
    #[error("volume store {store}: {what}: {source}")]
    Object {
        store: String,
        what: String,
        #[source]
        source: object_store::Error,
    },
    #[error("{what}: {source}")]
    Io {
        what: String,
        #[source]
        source: std::io::Error,
    },
    #[error("volume store {store}: {scene} version {version} failed its checks: {reason}")]
    Invalid {
        store: String,
        scene: String,
        version: String,
        reason: String,
    },
    #[error("{0}")]
    Volume(#[from] lesv_volume::VolumeError),
}

pub type Result<T> = std::result::Result<T, StoreError>;

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> StoreError {
    let what = what.into();
    move |source| StoreError::Io { what, source }
}

/// One committed version of a scene in the store.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct StoredVersion {
    pub scene: String,
    pub version: String,
}

impl StoredVersion {
    /// When the version was made (from its name).
    pub fn made_at(&self) -> Option<SystemTime> {
        version_time(&self.version)
    }
}

/// What one garbage collection removed.
#[derive(Debug, Default, PartialEq, Eq)]
pub struct GarbageReport {
    /// Superseded committed versions removed.
    pub versions: usize,
    /// Uploads that never committed, removed.
    pub incomplete: usize,
    pub objects: usize,
}

/// The versions of scenes in an object store: upload, list, verified download and
/// garbage collection.
pub struct ObjectVolumes {
    store: Arc<dyn ObjectStore>,
    prefix: ObjectPath,
    /// The URL as given, for messages.
    shown: String,
    /// Taken only by `drop`.
    runtime: Option<tokio::runtime::Runtime>,
}

impl Drop for ObjectVolumes {
    /// Without waiting: a runtime dropped inside another's async context would panic.
    fn drop(&mut self) {
        if let Some(runtime) = self.runtime.take() {
            runtime.shutdown_background();
        }
    }
}

impl std::fmt::Debug for ObjectVolumes {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "ObjectVolumes({})", self.shown)
    }
}

/// A version name made now: sorts after every version made earlier (to the millisecond).
fn new_version() -> String {
    let ms = SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap_or_default()
        .as_millis();
    format!("v{ms:013}-{:016x}", rand::random::<u64>())
}

fn version_time(version: &str) -> Option<SystemTime> {
    let ms: u64 = version.strip_prefix('v')?.split('-').next()?.parse().ok()?;
    Some(UNIX_EPOCH + Duration::from_millis(ms))
}

fn is_version_name(name: &str) -> bool {
    version_time(name).is_some() && name.len() == 31
}

impl ObjectVolumes {
    /// Opens the store at `url`: `s3://BUCKET[/PREFIX]` (credentials and region from the
    /// standard AWS environment; `endpoint` for an S3-compatible server) or
    /// `file:///ABSOLUTE/PATH` (a directory every node mounts).
    pub fn connect(url: &str, endpoint: Option<&str>) -> Result<ObjectVolumes> {
        ObjectVolumes::connect_as(url, endpoint, None)
    }

    /// [`ObjectVolumes::connect`] with an S3 access key and secret given here rather than
    /// taken from the environment.
    pub fn connect_as(
        url: &str,
        endpoint: Option<&str>,
        credentials: Option<(&str, &str)>,
    ) -> Result<ObjectVolumes> {
        let bad = |why: &str| StoreError::Location(url.to_string(), why.to_string());
        let (store, prefix): (Arc<dyn ObjectStore>, String) = match Location::parse(url, endpoint)?
        {
            Location::S3 { bucket, prefix } => {
                // Retries bounded well inside a job's or a query's patience (the crate's
                // default retries for 3 minutes); an unreachable host fails in seconds.
                let retry = object_store::RetryConfig {
                    backoff: Default::default(),
                    max_retries: 4,
                    retry_timeout: Duration::from_secs(60),
                };
                let client =
                    object_store::ClientOptions::new().with_connect_timeout(Duration::from_secs(5));
                let mut builder = object_store::aws::AmazonS3Builder::from_env()
                    .with_bucket_name(&bucket)
                    .with_retry(retry)
                    .with_client_options(client);
                if let Some((key, secret)) = credentials {
                    builder = builder
                        .with_access_key_id(key)
                        .with_secret_access_key(secret);
                }
                if let Some(endpoint) = endpoint {
                    builder = builder
                        .with_endpoint(endpoint)
                        .with_allow_http(endpoint.starts_with("http://"));
                }
                if std::env::var_os("AWS_REGION").is_none()
                    && std::env::var_os("AWS_DEFAULT_REGION").is_none()
                {
                    builder = builder.with_region("us-east-1");
                }
                let s3 = builder.build().map_err(|e| bad(&e.to_string()))?;
                (Arc::new(s3), prefix)
            }
            Location::Directory(path) => {
                std::fs::create_dir_all(&path).map_err(|e| bad(&e.to_string()))?;
                let local = object_store::local::LocalFileSystem::new_with_prefix(&path)
                    .map_err(|e| bad(&e.to_string()))?;
                (Arc::new(local), String::new())
            }
        };
        ObjectVolumes::with_store(store, &prefix, url)
    }

    /// Over any object store (tests use the in-memory one).
    pub fn with_store(
        store: Arc<dyn ObjectStore>,
        prefix: &str,
        shown: &str,
    ) -> Result<ObjectVolumes> {
        let runtime = tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("lesv-store")
            .enable_all()
            .build()
            .map_err(io("cannot start the volume store's runtime"))?;
        let prefix = ObjectPath::parse(prefix.trim_matches('/'))
            .map_err(|e| StoreError::Location(shown.to_string(), e.to_string()))?;
        Ok(ObjectVolumes {
            store,
            prefix,
            shown: shown.to_string(),
            runtime: Some(runtime),
        })
    }

    /// Runs `work` on this store's runtime and waits for it.
    fn wait<T: Send + 'static>(&self, work: impl Future<Output = T> + Send + 'static) -> T {
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let runtime = self.runtime.as_ref().expect("taken only by drop");
        runtime.spawn(async move {
            let _ = tx.send(work.await);
        });
        rx.recv()
            .expect("the volume store's task ended without an answer")
    }

    fn object_error(&self, what: String) -> impl FnOnce(object_store::Error) -> StoreError {
        let store = self.shown.clone();
        move |source| StoreError::Object {
            store,
            what,
            source,
        }
    }

    fn scene_prefix(&self, scene: &str) -> ObjectPath {
        self.prefix.clone().join(scene)
    }

    fn version_prefix(&self, scene: &str, version: &str) -> ObjectPath {
        self.scene_prefix(scene).join(version)
    }

    /// Uploads the published volume directory `dir` as a new version of `scene`: every
    /// file the manifest names, then the manifest; then marks `dir` with the version
    /// ([`VERSION_FILE`]). Returns the version.
    pub fn upload(&self, scene: &str, dir: &Path) -> Result<String> {
        lesv_volume::validate_scene_id(scene)?;
        let manifest = Manifest::read(dir)?;
        let version = new_version();
        let base = self.version_prefix(scene, &version);
        let mut files = manifest.files();
        files.push(MANIFEST_FILE.to_string()); // last: the commit point
        for name in files {
            let path = dir.join(&name);
            let target = base.clone().join(name.as_str());
            let fail = self.object_error(format!("uploading {}", target));
            let store = self.store.clone();
            self.wait(async move { put_file(store, &path, target).await })
                .map_err(|e| {
                    e.into_store_error(format!("reading {}", dir.join(&name).display()), fail)
                })?;
        }
        // The local directory now holds that version's bytes: say so, so that a server
        // reading it does not fetch them again.
        if let Err(e) = std::fs::write(dir.join(VERSION_FILE), &version) {
            tracing::warn!(dir = %dir.display(), error = %e, "cannot mark the uploaded volume with its version");
        }
        tracing::info!(scene, %version, store = %self.shown, "volume uploaded");
        Ok(version)
    }

    /// Every scene's newest committed version, sorted by scene.
    pub fn latest(&self) -> Result<Vec<StoredVersion>> {
        let listing = self.list_versions(None)?;
        Ok(listing
            .into_iter()
            .filter_map(|(scene, versions)| {
                let newest = versions.into_iter().rev().find(|v| v.committed)?;
                Some(StoredVersion {
                    scene,
                    version: newest.name,
                })
            })
            .collect())
    }

    /// Each scene's versions (sorted oldest first), from one listing of the prefix
    /// (or of one scene's).
    fn list_versions(&self, scene: Option<&str>) -> Result<Vec<(String, Vec<VersionEntry>)>> {
        let root = match scene {
            Some(scene) => self.scene_prefix(scene),
            None => self.prefix.clone(),
        };
        let store = self.store.clone();
        let listed = root.clone();
        let objects: Vec<object_store::ObjectMeta> = self
            .wait(async move { store.list(Some(&listed)).try_collect().await })
            .map_err(self.object_error(format!("listing {root}")))?;
        let depth = self.prefix.parts().count();
        let mut scenes: std::collections::BTreeMap<
            String,
            std::collections::BTreeMap<String, VersionEntry>,
        > = Default::default();
        for object in objects {
            let parts: Vec<String> = object
                .location
                .parts()
                .skip(depth)
                .map(|p| p.as_ref().to_string())
                .collect();
            // <scene>/<version>/<file>; anything else under the prefix is not ours.
            let [scene, version, file] = parts.as_slice() else {
                continue;
            };
            if lesv_volume::validate_scene_id(scene).is_err() || !is_version_name(version) {
                continue;
            }
            let entry = scenes
                .entry(scene.clone())
                .or_default()
                .entry(version.clone())
                .or_insert_with(|| VersionEntry {
                    name: version.clone(),
                    committed: false,
                    objects: Vec::new(),
                });
            entry.committed |= file == MANIFEST_FILE;
            entry.objects.push(object.location);
        }
        Ok(scenes
            .into_iter()
            .map(|(scene, versions)| (scene, versions.into_values().collect()))
            .collect())
    }

    /// The manifest of a stored version, checked.
    pub fn manifest(&self, version: &StoredVersion) -> Result<Manifest> {
        let bytes = self.get(
            &self
                .version_prefix(&version.scene, &version.version)
                .join(MANIFEST_FILE),
        )?;
        let invalid = |reason: String| StoreError::Invalid {
            store: self.shown.clone(),
            scene: version.scene.clone(),
            version: version.version.clone(),
            reason,
        };
        Manifest::parse(&bytes, Path::new(MANIFEST_FILE)).map_err(|e| invalid(e.to_string()))
    }

    fn get(&self, path: &ObjectPath) -> Result<bytes::Bytes> {
        let store = self.store.clone();
        let location = path.clone();
        self.wait(async move { store.get(&location).await?.bytes().await })
            .map_err(self.object_error(format!("reading {path}")))
    }

    /// Copies `version` into `scenes_root/<scene>`, replacing what is there, once every
    /// byte passed the volume's checks. Returns the directory.
    pub fn download(&self, version: &StoredVersion, scenes_root: &Path) -> Result<PathBuf> {
        lesv_volume::validate_scene_id(&version.scene)?;
        std::fs::create_dir_all(scenes_root)
            .map_err(io(format!("creating {}", scenes_root.display())))?;
        let staging = scenes_root.join(format!(
            "{STAGING_PREFIX}{}-{}-{:016x}",
            version.scene,
            std::process::id(),
            rand::random::<u64>()
        ));
        let result = self.fill(version, &staging, scenes_root);
        if result.is_err() {
            let _ = std::fs::remove_dir_all(&staging);
        }
        result
    }

    fn fill(&self, version: &StoredVersion, staging: &Path, scenes_root: &Path) -> Result<PathBuf> {
        let invalid = |reason: String| StoreError::Invalid {
            store: self.shown.clone(),
            scene: version.scene.clone(),
            version: version.version.clone(),
            reason,
        };
        std::fs::create_dir(staging).map_err(io(format!("creating {}", staging.display())))?;
        let manifest = self.manifest(version)?;
        let base = self.version_prefix(&version.scene, &version.version);
        let mut files = manifest.files();
        files.push(MANIFEST_FILE.to_string());
        for name in files {
            let source = base.clone().join(name.as_str());
            let target = staging.join(&name);
            let store = self.store.clone();
            let fail = self.object_error(format!("reading {source}"));
            self.wait(async move { get_file(store, source, &target).await })
                .map_err(|e| {
                    e.into_store_error(format!("writing {}", staging.join(&name).display()), fail)
                })?;
        }
        // Every checksum, before the copy may replace anything.
        let volume = Volume::open(staging).map_err(|e| invalid(e.to_string()))?;
        if volume.scene_id() != version.scene {
            return Err(invalid(format!(
                "its manifest names scene {:?}",
                volume.scene_id()
            )));
        }
        drop(volume);
        std::fs::write(staging.join(VERSION_FILE), &version.version)
            .map_err(io(format!("writing {}", staging.display())))?;
        let target = scenes_root.join(&version.scene);
        LocalDirectory.publish(staging, &target, true)?;
        tracing::info!(scene = %version.scene, version = %version.version, bytes = manifest.shards.iter().map(|s| s.bytes).sum::<u64>(), "volume fetched from the store and verified");
        Ok(target)
    }

    /// Removes versions of `scene` (every scene with `None`) superseded by a committed
    /// version made more than `grace` ago, and uploads that never committed and are older
    /// than the newest committed version and than `grace`. The newest committed version
    /// always stays, as does anything younger than `grace` (a server may be fetching it).
    pub fn collect_garbage(&self, scene: Option<&str>, grace: Duration) -> Result<GarbageReport> {
        let now = SystemTime::now();
        let old = |version: &str| {
            version_time(version).is_some_and(|t| now.duration_since(t).unwrap_or_default() > grace)
        };
        let mut report = GarbageReport::default();
        let mut doomed = Vec::new();
        for (_, versions) in self.list_versions(scene)? {
            let Some(newest) = versions.iter().rposition(|v| v.committed) else {
                continue; // nothing committed yet: every upload may still be in flight
            };
            // Committed versions superseded by one made more than `grace` ago.
            let mut superseded_by_old = false;
            for (i, entry) in versions.iter().enumerate().take(newest + 1).rev() {
                if i < newest && superseded_by_old && entry.committed {
                    report.versions += 1;
                    doomed.extend(entry.objects.iter().cloned());
                } else if i < newest && !entry.committed && old(&entry.name) {
                    report.incomplete += 1;
                    doomed.extend(entry.objects.iter().cloned());
                }
                if entry.committed && old(&entry.name) {
                    superseded_by_old = true;
                }
            }
        }
        report.objects = doomed.len();
        for location in doomed {
            let store = self.store.clone();
            let shown = location.to_string();
            self.wait(async move { store.delete(&location).await })
                .or_else(|e| match e {
                    object_store::Error::NotFound { .. } => Ok(()),
                    e => Err(e),
                })
                .map_err(self.object_error(format!("deleting {shown}")))?;
        }
        if report.objects > 0 {
            tracing::info!(versions = report.versions, incomplete = report.incomplete, store = %self.shown, "old volume versions removed");
        }
        Ok(report)
    }

    /// The store's URL as given.
    pub fn url(&self) -> &str {
        &self.shown
    }
}

/// The version a downloaded volume directory holds (None: not from a store).
pub fn local_version(dir: &Path) -> Option<String> {
    std::fs::read_to_string(dir.join(VERSION_FILE))
        .ok()
        .map(|v| v.trim().to_string())
}

struct VersionEntry {
    name: String,
    committed: bool,
    objects: Vec<ObjectPath>,
}

/// What went wrong moving one file: the local side or the store's.
enum TransferError {
    Io(std::io::Error),
    Store(object_store::Error),
}

impl TransferError {
    /// `local` says what was being done to the local file; `store` wraps the store's.
    fn into_store_error(
        self,
        local: String,
        store: impl FnOnce(object_store::Error) -> StoreError,
    ) -> StoreError {
        match self {
            TransferError::Io(source) => StoreError::Io {
                what: local,
                source,
            },
            TransferError::Store(source) => store(source),
        }
    }
}

/// Uploads one local file: one PUT when small, parts of [`PART_BYTES`] otherwise.
async fn put_file(
    store: Arc<dyn ObjectStore>,
    path: &Path,
    target: ObjectPath,
) -> std::result::Result<(), TransferError> {
    let len = tokio::fs::metadata(path)
        .await
        .map_err(TransferError::Io)?
        .len();
    if len as usize <= PART_BYTES {
        let bytes = tokio::fs::read(path).await.map_err(TransferError::Io)?;
        store
            .put(&target, PutPayload::from(bytes))
            .await
            .map_err(TransferError::Store)?;
        return Ok(());
    }
    let mut writer = object_store::buffered::BufWriter::with_capacity(store, target, PART_BYTES);
    let mut file = tokio::fs::File::open(path)
        .await
        .map_err(TransferError::Io)?;
    let copied = tokio::io::copy(&mut file, &mut writer).await;
    let closed = match copied {
        Ok(_) => writer.shutdown().await,
        Err(e) => Err(e),
    };
    if let Err(e) = closed {
        let _ = writer.abort().await;
        // BufWriter reports the store's errors as io::Error; keep the text either way.
        return Err(TransferError::Io(e));
    }
    Ok(())
}

/// Downloads one object into a new local file, synced.
async fn get_file(
    store: Arc<dyn ObjectStore>,
    source: ObjectPath,
    target: &Path,
) -> std::result::Result<(), TransferError> {
    let got = store.get(&source).await.map_err(TransferError::Store)?;
    if let object_store::GetResultPayload::File(file, _) = got.payload {
        // A directory store hands over the open file: copy it in one blocking pass rather
        // than as the 8 KiB chunks its stream would give.
        let (range, target) = (got.range, target.to_path_buf());
        return tokio::task::spawn_blocking(move || copy_range(file, range, &target))
            .await
            .map_err(|e| TransferError::Io(std::io::Error::other(e)))?
            .map_err(TransferError::Io);
    }
    let mut stream = got.into_stream();
    let file = tokio::fs::File::create(target)
        .await
        .map_err(TransferError::Io)?;
    // Each write of a tokio file is a trip to the blocking pool, and stores stream small
    // chunks: gather them into large writes.
    let mut file = tokio::io::BufWriter::with_capacity(4 << 20, file);
    while let Some(chunk) = stream.try_next().await.map_err(TransferError::Store)? {
        file.write_all(&chunk).await.map_err(TransferError::Io)?;
    }
    file.flush().await.map_err(TransferError::Io)?;
    file.get_ref().sync_all().await.map_err(TransferError::Io)?;
    Ok(())
}

/// Bytes `range` of `file` into a new file at `target`, synced.
fn copy_range(
    mut file: std::fs::File,
    range: std::ops::Range<u64>,
    target: &Path,
) -> std::io::Result<()> {
    use std::io::{Read, Seek, SeekFrom};
    file.seek(SeekFrom::Start(range.start))?;
    let mut out = std::fs::File::create(target)?;
    let want = range.end - range.start;
    let copied = std::io::copy(&mut file.take(want), &mut out)?;
    if copied != want {
        return Err(std::io::Error::new(
            std::io::ErrorKind::UnexpectedEof,
            format!("the stored file ended after {copied} of {want} bytes"),
        ));
    }
    out.sync_all()
}

#[cfg(test)]
mod tests;
