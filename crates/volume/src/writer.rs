//! Streaming volume writer: shards go to the store as they come (memory is bounded by one
//! shard), and the finished volume appears atomically under its final name.

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use glam::DVec3;

use super::directory::{Directory, LocalDirectory, PendingSync};
use super::encoding::{FeatureEncoding, FeatureRows, quantize_row};
use super::error::{Result, VolumeError};
use super::key::{RootCube, VoxelKey};
use super::manifest::{
    FORMAT_NAME, FORMAT_VERSION, MANIFEST_FILE, MESH_FILE, Manifest, MeshEntry, ShardEntry,
};
use super::mesh::MeshSink;
use super::shard::{ShardColumns, write_shard};

/// What a volume is, fixed before the first shard is written.
#[derive(Clone, Debug)]
pub struct VolumeSpec {
    pub scene_id: String,
    pub feature_dim: usize,
    /// How shards store features; f16 rows handed to an int8 writer are quantised.
    pub feature_encoding: FeatureEncoding,
    pub embedding_space: String,
    pub root: RootCube,
    pub provenance: serde_json::Value,
    /// SH degree of the radiance columns every shard then holds (`None`: no radiance).
    pub radiance_sh_degree: Option<usize>,
    /// The level of the voxel size asked for, when finer voxels may lie below it
    /// (`Manifest::base_level`); clamped to the levels written.
    pub base_level: Option<u32>,
}

pub struct VolumeWriter {
    directory: Arc<dyn Directory>,
    spec: VolumeSpec,
    staging: PathBuf,
    target: PathBuf,
    replace: bool,
    shards: Vec<ShardEntry>,
    mesh: Option<MeshEntry>,
    levels: Option<(u32, u32)>,
    /// The files written whose syncs may still be running ([`VolumeWriter::finish`]
    /// waits for them before it publishes).
    syncs: Vec<(PathBuf, PendingFile)>,
    finished: bool,
}

/// A written file's sync: on its thread, or done.
enum PendingFile {
    Syncing(std::thread::JoinHandle<std::io::Result<()>>),
    Done(std::io::Result<()>),
}

/// Scene ids become directory names: keep them to a safe alphabet.
pub fn validate_scene_id(scene_id: &str) -> Result<()> {
    let ok = !scene_id.is_empty()
        && scene_id.len() <= 128
        && !scene_id.starts_with('.')
        && scene_id
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_.".contains(c));
    if ok {
        Ok(())
    } else {
        Err(VolumeError::InvalidInput(format!(
            "scene id {scene_id:?} must be 1-128 characters of letters, digits, '-', '_' or '.', not starting with '.'"
        )))
    }
}

impl VolumeWriter {
    /// Starts a volume that will be published as `scenes_root/<scene_id>`. Work happens in
    /// a hidden staging directory beside it (same file system, so the final rename is
    /// atomic); a writer dropped before [`finish`](Self::finish) leaves nothing behind.
    pub fn create(scenes_root: &Path, spec: VolumeSpec, replace: bool) -> Result<VolumeWriter> {
        Self::create_in(Arc::new(LocalDirectory), scenes_root, spec, replace)
    }

    /// [`VolumeWriter::create`] in any store.
    pub fn create_in(
        directory: Arc<dyn Directory>,
        scenes_root: &Path,
        spec: VolumeSpec,
        replace: bool,
    ) -> Result<VolumeWriter> {
        validate_scene_id(&spec.scene_id)?;
        if spec.feature_dim == 0 {
            return Err(VolumeError::InvalidInput(
                "feature dimension must be at least 1".into(),
            ));
        }
        if spec.radiance_sh_degree.is_some_and(|d| d > 3) {
            return Err(VolumeError::InvalidInput(
                "the radiance SH degree must be 0 to 3".into(),
            ));
        }
        directory
            .create_dir_all(scenes_root)
            .map_err(VolumeError::io(scenes_root))?;
        let target = scenes_root.join(&spec.scene_id);
        if directory.exists(&target) && !replace {
            return Err(VolumeError::AlreadyExists { path: target });
        }
        let nonce = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_nanos();
        let staging = scenes_root.join(format!(
            "{STAGING_PREFIX}{}-{}-{nonce}",
            spec.scene_id,
            std::process::id()
        ));
        directory
            .create_dir(&staging)
            .map_err(VolumeError::io(&staging))?;
        Ok(VolumeWriter {
            directory,
            spec,
            staging,
            target,
            replace,
            shards: Vec::new(),
            mesh: None,
            levels: None,
            syncs: Vec::new(),
            finished: false,
        })
    }

    pub fn spec(&self) -> &VolumeSpec {
        &self.spec
    }

    /// Writes one shard. Shards must come in Morton order, each after the last.
    pub fn write_shard(&mut self, columns: &ShardColumns) -> Result<()> {
        if columns.is_empty() {
            return Ok(());
        }
        columns.validate(self.spec.feature_dim)?;
        let want = self.spec.radiance_sh_degree.map(crate::sh_coefficients);
        if columns.radiance.map(|r| r.coefficients) != want {
            return Err(VolumeError::InvalidInput(format!(
                "the volume's radiance columns have {want:?} SH coefficients per channel, this shard {:?}",
                columns.radiance.map(|r| r.coefficients)
            )));
        }
        if let Some(prev) = self.shards.last()
            && columns.keys[0] <= prev.last_key
        {
            return Err(VolumeError::InvalidInput(
                "shards must be written in Morton order, each after the last".into(),
            ));
        }
        let (mut lo, mut hi) = (DVec3::splat(f64::INFINITY), DVec3::splat(f64::NEG_INFINITY));
        let (mut min_level, mut max_level) = self.levels.unwrap_or((u32::MAX, 0));
        for &raw in columns.keys {
            let key = VoxelKey::decode(raw).ok_or_else(|| {
                VolumeError::InvalidInput(format!("{raw:#x} is not a valid voxel key"))
            })?;
            let half = self.spec.root.voxel_size(key.level) * 0.5;
            let centre = self.spec.root.centre(key);
            lo = lo.min(centre - half);
            hi = hi.max(centre + half);
            min_level = min_level.min(key.level);
            max_level = max_level.max(key.level);
        }
        self.levels = Some((min_level, max_level));
        let file = format!("shard-{:05}.lsv", self.shards.len());
        let path = self.staging.join(&file);
        let (header_crc32, bytes, sync) = match (self.spec.feature_encoding, columns.feature) {
            (FeatureEncoding::Int8, FeatureRows::F16 { .. }) => {
                let dim = self.spec.feature_dim;
                let mut codes = vec![0i8; columns.len() * dim];
                let mut row = vec![0f32; dim];
                let scales: Vec<f32> = codes
                    .chunks_exact_mut(dim)
                    .enumerate()
                    .map(|(v, out)| {
                        columns.feature.decode_into(v, &mut row);
                        quantize_row(&row, out)
                    })
                    .collect();
                let quantised = ShardColumns {
                    feature: FeatureRows::Int8 {
                        dim,
                        codes: &codes,
                        scales: &scales,
                    },
                    ..*columns
                };
                write_shard(&*self.directory, &path, &quantised, dim)?
            }
            (FeatureEncoding::F16, FeatureRows::Int8 { .. }) => {
                return Err(VolumeError::InvalidInput(
                    "int8 feature rows cannot be written to an f16 volume".into(),
                ));
            }
            _ => write_shard(&*self.directory, &path, columns, self.spec.feature_dim)?,
        };
        self.sync_later(path, sync);
        self.shards.push(ShardEntry {
            file,
            voxel_count: columns.len() as u64,
            first_key: columns.keys[0],
            last_key: *columns.keys.last().unwrap(),
            bounds_min: lo.as_vec3().to_array(),
            bounds_max: hi.as_vec3().to_array(),
            bytes,
            header_crc32,
        });
        Ok(())
    }

    /// Keeps the scene's surface with the volume (`manifest.json` "mesh"); a second call
    /// replaces the first.
    pub fn write_mesh(&mut self, vertices: &[[f32; 3]], triangles: &[[u32; 3]]) -> Result<()> {
        self.write_mesh_with(vertices.len() as u64, triangles.len() as u64, &mut |sink| {
            sink.vertices(vertices)?;
            sink.triangles(triangles)
        })
    }

    /// [`VolumeWriter::write_mesh`] of a mesh of `vertices` and `triangles` that `fill`
    /// hands to the sink piece by piece (vertices first).
    pub fn write_mesh_with(
        &mut self,
        vertices: u64,
        triangles: u64,
        fill: &mut dyn FnMut(&mut MeshSink<'_>) -> std::io::Result<()>,
    ) -> Result<()> {
        let path = self.staging.join(MESH_FILE);
        let mut sums = None;
        let written = self.directory.write_unsynced(&path, &mut |out| {
            let mut sink = MeshSink::new(out, vertices, triangles)?;
            fill(&mut sink)?;
            sums = Some(sink.finish()?);
            Ok(())
        });
        let (bytes, crc32) = match (written, sums) {
            (Ok((_, sync)), Some(sums)) => {
                self.sync_later(path, sync);
                sums
            }
            (Err(e), _) if e.kind() == std::io::ErrorKind::InvalidInput => {
                return Err(VolumeError::InvalidInput(e.to_string()));
            }
            (Err(e), _) => return Err(VolumeError::io(&path)(e)),
            (Ok(_), None) => unreachable!("the sink finished"),
        };
        self.mesh = Some(MeshEntry {
            file: MESH_FILE.into(),
            vertices,
            triangles,
            bytes,
            crc32,
        });
        Ok(())
    }

    /// Has `sync` make the file at `path` durable on a thread of its own, so that the
    /// caller goes on (fusing the next tile, meshing) while the disk takes it; `finish`
    /// waits for it. On the 48-view room the shard's fsync took 39 ms and the mesh's
    /// 14 ms, on the job's path before this.
    fn sync_later(&mut self, path: PathBuf, sync: PendingSync) {
        // Whoever takes the sync out of the slot runs it: the thread, or this one when no
        // thread could be started.
        let slot = Arc::new(Mutex::new(Some(sync)));
        let take = |slot: &Mutex<Option<PendingSync>>| {
            let sync = slot.lock().unwrap_or_else(|e| e.into_inner()).take();
            sync.map_or(Ok(()), |sync| sync())
        };
        let theirs = Arc::clone(&slot);
        let spawned = std::thread::Builder::new()
            .name("lesv-fsync".into())
            .spawn(move || take(&theirs));
        let pending = match spawned {
            Ok(handle) => PendingFile::Syncing(handle),
            Err(_) => PendingFile::Done(take(&slot)),
        };
        self.syncs.push((path, pending));
    }

    /// Waits for every file's sync; the first error, if any.
    fn wait_for_syncs(&mut self) -> Result<()> {
        let mut first = Ok(());
        for (path, pending) in self.syncs.drain(..) {
            let done = match pending {
                PendingFile::Syncing(handle) => handle
                    .join()
                    .unwrap_or_else(|_| Err(std::io::Error::other("the sync's thread panicked"))),
                PendingFile::Done(done) => done,
            };
            if let (Ok(()), Err(e)) = (&first, done) {
                first = Err(VolumeError::io(&path)(e));
            }
        }
        first
    }

    /// Writes the manifest, syncs everything, and moves the volume into place in one
    /// rename (an existing volume of the same id is swapped out atomically when replacing).
    pub fn finish(mut self) -> Result<Manifest> {
        self.wait_for_syncs()?;
        let (min_level, max_level) = self.levels.unwrap_or((0, 0));
        let manifest = Manifest {
            format: FORMAT_NAME.into(),
            format_version: FORMAT_VERSION,
            scene_id: self.spec.scene_id.clone(),
            feature_dim: self.spec.feature_dim as u32,
            feature_encoding: self.spec.feature_encoding,
            embedding_space: self.spec.embedding_space.clone(),
            origin: self.spec.root.origin.to_array(),
            root_size: self.spec.root.root_size,
            min_level,
            max_level,
            base_level: self.spec.base_level.map(|b| b.clamp(min_level, max_level)),
            voxel_count: self.shards.iter().map(|s| s.voxel_count).sum(),
            shards: std::mem::take(&mut self.shards),
            radiance: self.spec.radiance_sh_degree.map(|d| crate::RadianceInfo {
                sh_degree: d as u32,
            }),
            mesh: self.mesh.take(),
            provenance: self.spec.provenance.clone(),
        };
        let path = self.staging.join(MANIFEST_FILE);
        let json = serde_json::to_vec_pretty(&manifest).expect("manifest serialises");
        self.directory
            .write(&path, &mut |out| out.write_all(&json))
            .map_err(VolumeError::io(&path))?;
        self.directory
            .publish(&self.staging, &self.target, self.replace)?;
        self.finished = true;
        Ok(manifest)
    }
}

impl Drop for VolumeWriter {
    fn drop(&mut self) {
        if !self.finished {
            let _ = self.directory.remove_dir_all(&self.staging);
        }
    }
}

pub(crate) fn sync_dir(dir: &Path) -> Result<()> {
    File::open(dir)
        .and_then(|f| f.sync_all())
        .map_err(VolumeError::io(dir))
}

/// Syncs `staging` and moves it to `target` so that readers see either the old volume or
/// the new one, never a mix (the local store's publish). Replacing uses `renameat2(RENAME_EXCHANGE)`,
/// which std does not expose, to swap the two directories in one step.
/// How a writer's staging directory begins: `.staging-<scene>-<pid>-<nonce>`.
pub const STAGING_PREFIX: &str = ".staging-";

/// Removes the staging directories under `scenes_root` named `<prefix>…-<pid>-<nonce>`
/// whose process is gone (writers or fills that never finished). A live process's own
/// are kept, this one's included.
pub fn remove_dead_staging(scenes_root: &Path, prefix: &str) {
    let Ok(entries) = fs::read_dir(scenes_root) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().into_owned();
        let Some(rest) = name.strip_prefix(prefix) else {
            continue;
        };
        let pid = rest.rsplit('-').nth(1).and_then(|p| p.parse::<u32>().ok());
        let alive = pid
            .is_some_and(|p| p == std::process::id() || Path::new(&format!("/proc/{p}")).exists());
        if !alive {
            tracing::info!(dir = %entry.path().display(), "removing an unfinished staging directory");
            let _ = fs::remove_dir_all(entry.path());
        }
    }
}

pub(crate) fn publish(staging: &Path, target: &Path, replace: bool) -> Result<()> {
    sync_dir(staging)?;
    let parent = target.parent().unwrap_or(Path::new("."));
    if target.exists() {
        if !replace {
            return Err(VolumeError::AlreadyExists {
                path: target.into(),
            });
        }
        exchange(staging, target)?;
        sync_dir(parent)?;
        // `staging` now holds the old volume.
        fs::remove_dir_all(staging).map_err(VolumeError::io(staging))?;
    } else {
        fs::rename(staging, target).map_err(VolumeError::io(target))?;
        sync_dir(parent)?;
    }
    Ok(())
}

#[cfg(target_os = "linux")]
fn exchange(a: &Path, b: &Path) -> Result<()> {
    use std::ffi::CString;
    use std::os::unix::ffi::OsStrExt;
    let ca = CString::new(a.as_os_str().as_bytes())
        .map_err(|e| VolumeError::InvalidInput(e.to_string()))?;
    let cb = CString::new(b.as_os_str().as_bytes())
        .map_err(|e| VolumeError::InvalidInput(e.to_string()))?;
    // SAFETY: both are valid NUL-terminated paths; renameat2 only reads them.
    let rc = unsafe {
        libc::renameat2(
            libc::AT_FDCWD,
            ca.as_ptr(),
            libc::AT_FDCWD,
            cb.as_ptr(),
            libc::RENAME_EXCHANGE,
        )
    };
    if rc == 0 {
        Ok(())
    } else {
        Err(VolumeError::Io {
            path: b.into(),
            cause: std::io::Error::last_os_error(),
        })
    }
}

#[cfg(not(target_os = "linux"))]
fn exchange(a: &Path, b: &Path) -> Result<()> {
    // Not atomic: a reader may briefly find no volume. Linux is the supported platform.
    let old = b.with_extension("old");
    fs::rename(b, &old).map_err(VolumeError::io(b))?;
    fs::rename(a, b).map_err(VolumeError::io(b))?;
    fs::rename(&old, a).map_err(VolumeError::io(a))
}
