//! The scenes a server answers for: every volume under `DATA_DIR/scenes`, memory-mapped
//! and indexed, keyed by scene id. Packed volumes (`*.lesv.tar.zst`) dropped into
//! `scenes/` are unpacked into `DATA_DIR/cache/` and served from there.
//!
//! A volume that fails to open is remembered with its error (served as DATA_LOSS), never
//! a panic; `refresh` picks up volumes published after start and replaced ones.

use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::SystemTime;

use dashmap::DashMap;

use crate::query::SceneIndex;
use crate::volume::{self, MANIFEST_FILE, PACKED_EXTENSION, Volume, VolumeError};

pub struct LoadedScene {
    pub index: SceneIndex,
    manifest_modified: Option<SystemTime>,
}

pub struct Catalog {
    data_dir: PathBuf,
    scenes: DashMap<String, Arc<LoadedScene>>,
    /// Scene id -> why it could not be loaded, and the manifest time it was tried at.
    broken: DashMap<String, (String, Option<SystemTime>)>,
}

pub enum Lookup {
    Found(Arc<LoadedScene>),
    Broken(String),
    Missing,
}

fn modified(path: &Path) -> Option<SystemTime> {
    std::fs::metadata(path).and_then(|m| m.modified()).ok()
}

impl Catalog {
    pub fn new(data_dir: &Path) -> Catalog {
        Catalog {
            data_dir: data_dir.into(),
            scenes: DashMap::new(),
            broken: DashMap::new(),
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
                match self.unpacked(&path, stem) {
                    Ok(dir) => dir,
                    Err(e) => {
                        tracing::error!(archive = %path.display(), error = %e, "cannot unpack scene");
                        self.broken.insert(stem.to_string(), (e.to_string(), None));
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
            let stamp = modified(&dir.join(MANIFEST_FILE));
            if let Some(current) = self.scenes.get(&id)
                && current.manifest_modified == stamp
            {
                continue;
            }
            // A broken scene is retried only when its manifest changes.
            if stamp.is_some() && self.broken.get(&id).is_some_and(|b| b.1 == stamp) {
                continue;
            }
            match Volume::open(&dir) {
                Ok(volume) if volume.scene_id() != id => {
                    let reason = format!(
                        "{}: manifest names scene {:?}, but the directory is {id:?}",
                        dir.display(),
                        volume.scene_id()
                    );
                    tracing::error!("{reason}");
                    self.broken.insert(id, (reason, stamp));
                }
                Ok(volume) => {
                    tracing::info!(scene = %id, voxels = volume.voxel_count(), dim = volume.feature_dim(), "scene loaded");
                    let index = SceneIndex::build(volume);
                    self.scenes.insert(
                        id.clone(),
                        Arc::new(LoadedScene {
                            index,
                            manifest_modified: stamp,
                        }),
                    );
                    self.broken.remove(&id);
                    loaded += 1;
                }
                Err(e) => {
                    tracing::error!(scene = %id, error = %e, "scene cannot be served");
                    self.broken.insert(id, (e.to_string(), stamp));
                }
            }
        }
        self.scenes.retain(|id, _| seen.contains(id));
        self.broken.retain(|id, _| seen.contains(id));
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
            let out = volume::unpack(archive, &cache, true)?;
            if out != dir {
                return Err(VolumeError::InvalidInput(format!(
                    "{}: holds scene {:?}; name packed volumes <scene id>{PACKED_EXTENSION}",
                    archive.display(),
                    out.file_name().unwrap_or_default()
                )));
            }
        }
        Ok(dir)
    }

    pub fn get(&self, id: &str) -> Lookup {
        if let Some(scene) = self.scenes.get(id) {
            return Lookup::Found(scene.clone());
        }
        match self.broken.get(id) {
            Some(broken) => Lookup::Broken(broken.0.clone()),
            None => Lookup::Missing,
        }
    }

    /// Loaded scenes, sorted by id.
    pub fn list(&self) -> Vec<Arc<LoadedScene>> {
        let mut scenes: Vec<_> = self.scenes.iter().map(|e| e.value().clone()).collect();
        scenes.sort_by(|a, b| a.index.volume().scene_id().cmp(b.index.volume().scene_id()));
        scenes
    }

    pub fn len(&self) -> usize {
        self.scenes.len()
    }

    pub fn is_empty(&self) -> bool {
        self.scenes.is_empty()
    }
}
