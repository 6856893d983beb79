//! The scenes a server answers for: every volume under `DATA_DIR/scenes`, memory-mapped
//! and indexed, keyed by scene id. Packed volumes (`*.lesv.tar.zst`) dropped into
//! `scenes/` are unpacked into `DATA_DIR/cache/` and served from there.
//!
//! A volume that fails to open is remembered with its error (served as DATA_LOSS), never
//! a panic; `refresh` picks up volumes published after start and replaced ones.
//!
//! With a memory budget ([`Catalog::set_memory_budget`]), the mapped bytes of loaded
//! scenes are kept under it by unloading the least recently queried ones; an unloaded
//! scene stays listed (its summary is kept) and is mapped again by its next query.
//!
//! With a volume store ([`Catalog::set_volume_store`]), the scenes listed are also every
//! scene's newest version in the store. `scenes/` is then the store's local cache: a
//! scene is fetched (every checksum verified, see `lesv_store`) into `scenes/<id>` by its
//! first query, a loaded scene whose store version changed is fetched again at the rescan
//! that sees it, and store copies not loaded are deleted least recently used first while
//! the cache is over its disk budget (they stay listed and are fetched again on demand).

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, OnceLock};
use std::time::SystemTime;

use dashmap::DashMap;

use lesv_gpu::Gpu;
use lesv_query::SceneIndex;
use lesv_query::gpu::GpuFeatures;
use lesv_render::SceneRenderer;
use lesv_store::{ObjectVolumes, local_version};

mod store;
use lesv_volume::{self as volume, MANIFEST_FILE, Manifest, PACKED_EXTENSION, Volume, VolumeError};

/// What is known of a scene without its volume mapped: enough to list it.
#[derive(Clone, Debug)]
pub struct SceneSummary {
    pub manifest: Manifest,
    pub bounds: [[f32; 3]; 2],
    pub mapped_bytes: u64,
    pub finest_voxel_size: f64,
    /// Whether the volume is mapped now.
    pub loaded: bool,
}

pub struct LoadedScene {
    pub index: SceneIndex,
    /// Built on the scene's first Render call and kept while it stays loaded.
    renderer: OnceLock<SceneRenderer>,
    stamp: Option<Stamp>,
    dir: PathBuf,
    /// The catalog clock at the last query (for LRU unloading).
    last_used: AtomicU64,
}

impl LoadedScene {
    /// The scene made ready to render (built on first use: an octree index over every
    /// voxel, about 100 bytes a voxel).
    pub fn renderer(&self) -> &SceneRenderer {
        self.renderer
            .get_or_init(|| SceneRenderer::new(self.index.volume()))
    }

    pub fn summary(&self) -> SceneSummary {
        let volume = self.index.volume();
        SceneSummary {
            manifest: volume.manifest().clone(),
            bounds: self.index.bounds(),
            mapped_bytes: volume.mapped_bytes(),
            finest_voxel_size: self.index.finest_voxel_size(),
            loaded: true,
        }
    }
}

/// An unloaded scene: where it is, and its summary.
struct ColdScene {
    dir: PathBuf,
    stamp: Option<Stamp>,
    summary: SceneSummary,
    /// The store version this scene is (None: a local volume): fetched before it is
    /// opened when `dir` does not hold that version.
    remote: Option<String>,
    /// The catalog clock when it was last queried (for the disk cache's LRU).
    last_used: u64,
}

/// The volume store a catalog mirrors, and the disk its local copies may take.
struct StoreCache {
    volumes: Arc<ObjectVolumes>,
    /// Bytes of store copies allowed in `scenes/`; 0 = no bound.
    disk_budget: u64,
}

pub struct Catalog {
    data_dir: PathBuf,
    scenes: DashMap<String, Arc<LoadedScene>>,
    cold: DashMap<String, ColdScene>,
    /// Scene id -> why it could not be loaded, and the files' stamp it was tried at.
    broken: DashMap<String, (String, Option<Stamp>)>,
    /// Mapped bytes allowed for loaded scenes; 0 = no budget.
    budget: AtomicU64,
    clock: AtomicU64,
    /// Serialises loading on demand and unloading.
    loading: std::sync::Mutex<()>,
    /// Read shards into the page cache as scenes load.
    prefetch: AtomicBool,
    /// Scenes' features are uploaded here as they load (scans then run on it).
    gpu: std::sync::RwLock<Option<Arc<Gpu>>>,
    store: std::sync::RwLock<Option<StoreCache>>,
    /// Scene id -> the store version that failed its checks (not tried again).
    failed_versions: DashMap<String, String>,
}

pub enum Lookup {
    Found(Arc<LoadedScene>),
    Broken(String),
    Missing,
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

/// What a volume directory's files are now: name, length, modification time and inode of
/// each (sorted). Any change — a shard truncated, rewritten in place or replaced, not only
/// a new manifest — makes the catalog open and verify the scene again.
pub type Stamp = Vec<StampEntry>;

fn stamp_entry(name: std::ffi::OsString, m: &std::fs::Metadata) -> StampEntry {
    use std::os::unix::fs::MetadataExt;
    (name, m.len(), m.modified().ok(), m.ino())
}

type StampEntry = (std::ffi::OsString, u64, Option<SystemTime>, u64);

/// [`Stamp`] of one file (a packed volume).
fn file_stamp(path: &Path) -> Option<Stamp> {
    let m = std::fs::metadata(path).ok()?;
    Some(vec![stamp_entry(path.file_name()?.to_os_string(), &m)])
}

fn stamp_of(dir: &Path) -> Option<Stamp> {
    let mut files: Stamp = std::fs::read_dir(dir)
        .ok()?
        .filter_map(|e| {
            let e = e.ok()?;
            Some(stamp_entry(e.file_name(), &e.metadata().ok()?))
        })
        .collect();
    files.sort();
    Some(files)
}

impl Catalog {
    pub fn new(data_dir: &Path) -> Catalog {
        Catalog {
            data_dir: data_dir.into(),
            scenes: DashMap::new(),
            cold: DashMap::new(),
            broken: DashMap::new(),
            budget: AtomicU64::new(0),
            clock: AtomicU64::new(0),
            loading: std::sync::Mutex::new(()),
            prefetch: AtomicBool::new(false),
            gpu: std::sync::RwLock::new(None),
            store: std::sync::RwLock::new(None),
            failed_versions: DashMap::new(),
        }
    }

    /// Whether scenes loaded from now on are read into the page cache as they load.
    pub fn set_prefetch(&self, prefetch: bool) {
        self.prefetch.store(prefetch, Ordering::Relaxed);
    }

    /// Scenes loaded from now on keep their features on `gpu` and scan there.
    pub fn set_gpu(&self, gpu: Option<Arc<Gpu>>) {
        *self.gpu.write().unwrap() = gpu;
    }

    /// Keeps the mapped bytes of loaded scenes at or under `bytes` (0 = no budget) by
    /// unloading the least recently queried ones. One scene larger than the budget is
    /// still served (alone).
    pub fn set_memory_budget(&self, bytes: u64) {
        self.budget.store(bytes, Ordering::Relaxed);
        self.enforce_budget(None);
    }

    fn tick(&self) -> u64 {
        self.clock.fetch_add(1, Ordering::Relaxed) + 1
    }

    /// Opens `dir` as scene `id`: the loaded scene, or why it cannot be served.
    fn open(&self, id: &str, dir: &Path, stamp: Option<Stamp>) -> Result<LoadedScene, String> {
        match Volume::open(dir) {
            Ok(volume) if volume.scene_id() != id => Err(format!(
                "{}: manifest names scene {:?}, but the directory is {id:?}",
                dir.display(),
                volume.scene_id()
            )),
            Ok(volume) => {
                tracing::info!(scene = %id, voxels = volume.voxel_count(), dim = volume.feature_dim(), "scene loaded");
                if self.prefetch.load(Ordering::Relaxed) {
                    volume.prefetch();
                }
                let mut index = SceneIndex::build(volume);
                // Building the index read every key; the mapping need not stay resident.
                index.volume().release();
                if let Some(gpu) = self.gpu.read().unwrap().clone() {
                    let parts = index.volume().feature_rows();
                    match GpuFeatures::upload(gpu, &parts) {
                        Ok(features) => index.set_scan_backend(Box::new(features)),
                        Err(e) => {
                            tracing::warn!(scene = %id, error = %e, "features stay on the CPU")
                        }
                    }
                }
                Ok(LoadedScene {
                    index,
                    renderer: OnceLock::new(),
                    stamp,
                    dir: dir.into(),
                    last_used: AtomicU64::new(self.tick()),
                })
            }
            Err(e) => Err(e.to_string()),
        }
    }

    /// Unloads least recently used scenes (never `keep`) until the budget holds.
    fn enforce_budget(&self, keep: Option<&str>) {
        let budget = self.budget.load(Ordering::Relaxed);
        if budget == 0 {
            return;
        }
        let _guard = self.loading.lock().unwrap_or_else(|p| p.into_inner());
        loop {
            let total: u64 = self
                .scenes
                .iter()
                .map(|s| s.index.volume().mapped_bytes())
                .sum();
            if total <= budget {
                return;
            }
            let coldest = self
                .scenes
                .iter()
                .filter(|s| Some(s.key().as_str()) != keep)
                .min_by_key(|s| s.last_used.load(Ordering::Relaxed))
                .map(|s| s.key().clone());
            let Some(id) = coldest else {
                return;
            };
            if let Some((id, scene)) = self.scenes.remove(&id) {
                let mut summary = scene.summary();
                summary.loaded = false;
                tracing::info!(scene = %id, bytes = summary.mapped_bytes, "scene unloaded (memory budget)");
                self.cold.insert(
                    id,
                    ColdScene {
                        dir: scene.dir.clone(),
                        stamp: scene.stamp.clone(),
                        summary,
                        remote: local_version(&scene.dir),
                        last_used: scene.last_used.load(Ordering::Relaxed),
                    },
                );
            }
        }
    }

    pub fn scenes_dir(&self) -> PathBuf {
        self.data_dir.join("scenes")
    }

    fn cache_dir(&self) -> PathBuf {
        self.data_dir.join("cache")
    }

    /// Loads volumes that are new or changed since the last call and forgets removed ones.
    /// Returns how many scenes were (re)loaded.
    pub fn refresh(&self) -> std::io::Result<usize> {
        let scenes_dir = self.scenes_dir();
        std::fs::create_dir_all(&scenes_dir)?;
        let mut seen = Vec::new();
        let mut loaded = 0;
        let remote = self.store_listing(&mut seen);
        for entry in std::fs::read_dir(&scenes_dir)? {
            let path = entry?.path();
            let name = path
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("")
                .to_string();
            if name.starts_with('.') {
                continue; // staging directories of writers in flight
            }
            let dir = if let Some(stem) = name.strip_suffix(PACKED_EXTENSION) {
                // A broken archive is tried again only when the file changes (not logged
                // at every rescan).
                let archive_stamp = file_stamp(&path);
                if archive_stamp.is_some()
                    && self.broken.get(stem).is_some_and(|b| b.1 == archive_stamp)
                {
                    seen.push(stem.to_string());
                    continue;
                }
                match self.unpacked(&path, stem) {
                    Ok(dir) => dir,
                    Err(e) => {
                        tracing::error!(archive = %path.display(), error = %e, "cannot unpack scene");
                        self.broken
                            .insert(stem.to_string(), (e.to_string(), archive_stamp));
                        seen.push(stem.to_string());
                        continue;
                    }
                }
            } else if volume::is_volume_dir(&path) {
                path.clone()
            } else {
                continue;
            };
            let id = dir
                .file_name()
                .and_then(|n| n.to_str())
                .unwrap_or("")
                .to_string();
            seen.push(id.clone());
            // A copy of another store version: `adopt` below decides. (A volume without a
            // version was published here and is served as it is.)
            if let Some(version) = remote.as_ref().and_then(|r| r.get(&id))
                && local_version(&dir).is_some_and(|local| local != *version)
            {
                continue;
            }
            let stamp = stamp_of(&dir);
            if let Some(current) = self.scenes.get(&id)
                && current.stamp == stamp
            {
                continue;
            }
            // An unloaded scene waits for its next query, unless it was replaced.
            if self.cold.get(&id).is_some_and(|c| c.stamp == stamp) {
                continue;
            }
            // A broken scene is retried only when its manifest changes.
            if stamp.is_some() && self.broken.get(&id).is_some_and(|b| b.1 == stamp) {
                continue;
            }
            match self.open(&id, &dir, stamp.clone()) {
                Ok(scene) => {
                    self.scenes.insert(id.clone(), Arc::new(scene));
                    self.cold.remove(&id);
                    self.broken.remove(&id);
                    loaded += 1;
                    self.enforce_budget(Some(&id));
                }
                Err(reason) => {
                    tracing::error!(scene = %id, error = %reason, "scene cannot be served");
                    // Broken first, then gone: a query between the two steps must find
                    // it broken (DATA_LOSS), never missing.
                    self.broken.insert(id.clone(), (reason, stamp));
                    self.scenes.remove(&id);
                    self.cold.remove(&id);
                }
            }
        }
        for (id, version) in remote.unwrap_or_default() {
            loaded += usize::from(self.adopt(&id, &version));
        }
        self.scenes.retain(|id, _| seen.contains(id));
        self.cold.retain(|id, _| seen.contains(id));
        self.broken.retain(|id, _| seen.contains(id));
        self.enforce_disk_budget();
        Ok(loaded)
    }

    /// The cache directory holding `archive` unpacked, unpacking it when the archive is
    /// newer than the cached copy.
    fn unpacked(&self, archive: &Path, stem: &str) -> Result<PathBuf, VolumeError> {
        let cache = self.cache_dir();
        let dir = cache.join(stem);
        let fresh = match (modified(archive), modified(&dir.join(MANIFEST_FILE))) {
            (Some(a), Some(c)) => c >= a,
            _ => false,
        };
        if !fresh {
            volume::unpack(archive, &cache, true, Some(stem))?;
        }
        Ok(dir)
    }

    /// [`Catalog::get`] from an async task: a scene that must first be mapped or fetched
    /// from the volume store (seconds) is loaded with the task's worker thread handed
    /// over (`block_in_place`), so the runtime's other calls keep running meanwhile.
    pub fn get_from_task(&self, id: &str) -> Lookup {
        use tokio::runtime::{Handle, RuntimeFlavor};
        let multi_thread =
            Handle::try_current().is_ok_and(|h| h.runtime_flavor() == RuntimeFlavor::MultiThread);
        if self.scenes.contains_key(id) || !multi_thread {
            return self.get(id);
        }
        tokio::task::block_in_place(|| self.get(id))
    }

    /// The scene, mapped again first when the memory budget had unloaded it (fetched
    /// first when it is a store scene without a local copy).
    pub fn get(&self, id: &str) -> Lookup {
        if let Some(scene) = self.scenes.get(id).map(|s| s.clone()) {
            if scene.index.volume().faulted() {
                self.reverify(id);
                return match self.broken.get(id) {
                    Some(broken) => Lookup::Broken(broken.0.clone()),
                    None => Lookup::Missing,
                };
            }
            scene.last_used.store(self.tick(), Ordering::Relaxed);
            return Lookup::Found(scene);
        }
        if self.cold.contains_key(id) {
            let loaded = {
                let _guard = self.loading.lock().unwrap_or_else(|p| p.into_inner());
                // Another caller may have loaded it while we waited.
                if let Some(scene) = self.scenes.get(id) {
                    Ok(scene.clone())
                } else if let Some((_, cold)) = self.cold.remove(id) {
                    let opened = match &cold.remote {
                        Some(version) if local_version(&cold.dir).as_ref() != Some(version) => self
                            .fetch(id, version)
                            .and_then(|(dir, stamp)| self.open(id, &dir, stamp)),
                        _ => self.open(id, &cold.dir, cold.stamp.clone()),
                    };
                    match opened {
                        Ok(scene) => {
                            let scene = Arc::new(scene);
                            self.scenes.insert(id.to_string(), scene.clone());
                            Ok(scene)
                        }
                        Err(reason) => {
                            tracing::error!(scene = %id, error = %reason, "unloaded scene cannot be mapped again");
                            self.broken
                                .insert(id.to_string(), (reason.clone(), cold.stamp));
                            Err(reason)
                        }
                    }
                } else {
                    Err(String::new())
                }
            };
            return match loaded {
                Ok(scene) => {
                    self.enforce_budget(Some(id));
                    self.enforce_disk_budget();
                    Lookup::Found(scene)
                }
                Err(reason) if !reason.is_empty() => Lookup::Broken(reason),
                Err(_) => self.get(id),
            };
        }
        match self.broken.get(id) {
            Some(broken) => Lookup::Broken(broken.0.clone()),
            None => Lookup::Missing,
        }
    }

    /// Opens and verifies scene `id` again (every checksum), now: a scene whose files no
    /// longer pass becomes broken (DATA_LOSS) and the others are untouched. Called when a
    /// query found the scene's data implausible or its mapping faulted.
    pub fn reverify(&self, id: &str) {
        let Some(current) = self.scenes.get(id).map(|s| s.clone()) else {
            return;
        };
        let _guard = self.loading.lock().unwrap_or_else(|p| p.into_inner());
        let stamp = stamp_of(&current.dir);
        let faulted = current.index.volume().faulted();
        let result = if faulted {
            Err("a shard shrank on disk while it was mapped (read past its end)".to_string())
        } else {
            self.open(id, &current.dir, stamp.clone())
        };
        match result {
            Ok(scene) => {
                tracing::warn!(scene = %id, "scene checked again and served again");
                self.scenes.insert(id.to_string(), Arc::new(scene));
            }
            Err(reason) => {
                let has_store = self.store.read().unwrap().is_some();
                match local_version(&current.dir).filter(|_| has_store) {
                    // A copy of a store scene: the store still has the good bytes.
                    Some(version) => {
                        tracing::error!(scene = %id, error = %reason, "the local copy of a store scene failed its checks; removed, fetched again by the next query");
                        if let Err(e) = std::fs::remove_dir_all(&current.dir) {
                            tracing::warn!(scene = %id, error = %e, "cannot remove the damaged copy");
                        }
                        let mut summary = current.summary();
                        summary.loaded = false;
                        self.cold.insert(
                            id.to_string(),
                            ColdScene {
                                dir: current.dir.clone(),
                                stamp: None,
                                summary,
                                remote: Some(version),
                                last_used: current.last_used.load(Ordering::Relaxed),
                            },
                        );
                        // Unloaded before removed: the next query fetches it.
                        self.scenes.remove(id);
                    }
                    None => {
                        tracing::error!(scene = %id, error = %reason, "scene failed its checks; answering DATA_LOSS");
                        // Broken before removed, as in `refresh`.
                        self.broken.insert(id.to_string(), (reason, stamp));
                        self.scenes.remove(id);
                    }
                }
            }
        }
    }

    /// Loaded scenes, sorted by id.
    pub fn list(&self) -> Vec<Arc<LoadedScene>> {
        let mut scenes: Vec<_> = self.scenes.iter().map(|e| e.value().clone()).collect();
        scenes.sort_by(|a, b| a.index.volume().scene_id().cmp(b.index.volume().scene_id()));
        scenes
    }

    /// Every servable scene, loaded or unloaded by the budget, sorted by id.
    pub fn summaries(&self) -> Vec<SceneSummary> {
        let mut all: Vec<SceneSummary> = self
            .scenes
            .iter()
            .map(|s| s.summary())
            .chain(self.cold.iter().map(|c| c.summary.clone()))
            .collect();
        all.sort_by(|a, b| a.manifest.scene_id.cmp(&b.manifest.scene_id));
        all
    }

    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_memory_budget_unloads_the_least_recently_used_scenes_and_reloads_on_demand() {
        let tmp = tempfile::tempdir().unwrap();
        let scenes = tmp.path().join("scenes");
        for (i, id) in ["a", "b", "c"].iter().enumerate() {
            volume::write_random_volume(&scenes, id, 2000, 16, 4096, i as u64).unwrap();
        }
        let catalog = Catalog::new(tmp.path());
        assert_eq!(catalog.refresh().unwrap(), 3);
        let one = catalog.list()[0].index.volume().mapped_bytes();
        // Room for two scenes: the coldest goes.
        let found = |id: &str| matches!(catalog.get(id), Lookup::Found(_));
        assert!(found("b") && found("c"));
        catalog.set_memory_budget(one * 2 + one / 2);
        let loaded = |c: &Catalog| {
            c.list()
                .iter()
                .map(|s| s.index.volume().scene_id().to_string())
                .collect::<Vec<_>>()
        };
        assert_eq!(loaded(&catalog), vec!["b", "c"]);
        // Still listed, marked unloaded.
        let summaries = catalog.summaries();
        assert_eq!(summaries.len(), 3);
        assert!(!summaries[0].loaded && summaries[0].manifest.scene_id == "a");
        assert_eq!(summaries[0].manifest.voxel_count, 2000);
        // A query maps it again, and the least recently used other scene goes.
        assert!(found("c"));
        assert!(found("a"));
        assert_eq!(loaded(&catalog), vec!["a", "c"]);
        // A rescan does not reload an unloaded scene.
        catalog.refresh().unwrap();
        assert_eq!(loaded(&catalog), vec!["a", "c"]);
        // A budget below one scene still serves the one asked for.
        catalog.set_memory_budget(1);
        assert!(found("b"));
        assert_eq!(loaded(&catalog), vec!["b"]);
        // No budget: everything stays once loaded.
        catalog.set_memory_budget(0);
        assert!(found("a") && found("c"));
        assert_eq!(loaded(&catalog).len(), 3);
    }
}
