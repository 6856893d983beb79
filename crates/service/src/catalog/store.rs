//! The catalog's side of a volume store (`lesv_store`): listing its scenes, fetching
//! them into `scenes/` (verified), picking up new versions, and the disk budget of the
//! copies. See the catalog's module comment for the rules.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use lesv_store::{ObjectVolumes, StoredVersion, local_version};
use lesv_volume::{self as volume, Manifest};

use super::{Catalog, ColdScene, SceneSummary, Stamp, StoreCache, stamp_of};

impl Catalog {
    /// Lists and serves the scenes of `volumes` as well, keeping at most `disk_budget`
    /// bytes (0 = no bound) of their copies in `scenes/`. Takes effect at the next refresh.
    pub fn set_volume_store(&self, volumes: Arc<ObjectVolumes>, disk_budget: u64) {
        // Fills cut short by a crash leave hidden staging directories; nothing reads them.
        lesv_store::remove_dead_fills(&self.scenes_dir());
        *self.store.write().unwrap() = Some(StoreCache {
            volumes,
            disk_budget,
        });
    }

    /// The volume store, when one is configured.
    fn volumes(&self) -> Option<Arc<ObjectVolumes>> {
        self.store
            .read()
            .unwrap()
            .as_ref()
            .map(|s| s.volumes.clone())
    }

    /// Every scene's newest version in the volume store (None without a store), their
    /// ids added to `seen`. A store that cannot be listed now keeps what was listed.
    pub(super) fn store_listing(
        &self,
        seen: &mut Vec<String>,
    ) -> Option<std::collections::HashMap<String, String>> {
        match self.volumes()?.latest() {
            Ok(latest) => {
                let latest: std::collections::HashMap<_, _> =
                    latest.into_iter().map(|v| (v.scene, v.version)).collect();
                seen.extend(latest.keys().cloned());
                Some(latest)
            }
            Err(e) => {
                tracing::warn!(error = %e, "cannot list the volume store; serving what was listed before");
                seen.extend(
                    self.cold
                        .iter()
                        .filter(|c| c.remote.is_some())
                        .map(|c| c.key().clone()),
                );
                None
            }
        }
    }

    /// Takes store scene `id` at `version` into the catalog when it is not already: a
    /// loaded scene is fetched now (its queries then see the new version), any other is
    /// listed from its manifest and fetched by its first query. Whether it was loaded.
    pub(super) fn adopt(&self, id: &str, version: &str) -> bool {
        let dir = self.scenes_dir().join(id);
        let here = local_version(&dir);
        if here.as_deref() == Some(version)
            || (here.is_none() && volume::is_volume_dir(&dir))
            || self
                .cold
                .get(id)
                .is_some_and(|c| c.remote.as_deref() == Some(version))
            || self.failed_versions.get(id).is_some_and(|v| *v == version)
        {
            return false;
        }
        let Some(volumes) = self.volumes() else {
            return false;
        };
        if self.scenes.contains_key(id) {
            let _guard = self.loading.lock().unwrap_or_else(|p| p.into_inner());
            return match self
                .fetch(id, version)
                .and_then(|(dir, stamp)| self.open(id, &dir, stamp))
            {
                Ok(scene) => {
                    self.scenes.insert(id.to_string(), Arc::new(scene));
                    true
                }
                Err(reason) => {
                    tracing::error!(scene = %id, %version, error = %reason, "new store version cannot be served; the loaded one stays");
                    self.failed_versions
                        .insert(id.to_string(), version.to_string());
                    false
                }
            };
        }
        let stored = StoredVersion {
            scene: id.to_string(),
            version: version.to_string(),
        };
        match volumes.manifest(&stored) {
            Ok(manifest) => {
                self.broken.remove(id);
                self.cold.insert(
                    id.to_string(),
                    ColdScene {
                        dir,
                        stamp: None,
                        summary: listed_summary(manifest),
                        remote: Some(version.to_string()),
                        last_used: 0,
                    },
                );
            }
            Err(e) => {
                tracing::error!(scene = %id, %version, error = %e, "store scene cannot be listed");
                self.failed_versions
                    .insert(id.to_string(), version.to_string());
                if !self.cold.contains_key(id) {
                    self.broken.insert(id.to_string(), (e.to_string(), None));
                }
            }
        }
        false
    }

    /// Fetches `version` of store scene `id` into `scenes/<id>` (verified).
    pub(super) fn fetch(
        &self,
        id: &str,
        version: &str,
    ) -> Result<(PathBuf, Option<Stamp>), String> {
        let volumes = self
            .volumes()
            .ok_or_else(|| "no volume store is configured".to_string())?;
        let stored = StoredVersion {
            scene: id.to_string(),
            version: version.to_string(),
        };
        let dir = volumes.download(&stored, &self.scenes_dir()).map_err(|e| {
            // Bytes that failed the checks are not fetched again; a store that could
            // not be reached is tried again after the next rescan.
            if matches!(e, lesv_store::StoreError::Invalid { .. }) {
                self.failed_versions
                    .insert(id.to_string(), version.to_string());
            }
            e.to_string()
        })?;
        let stamp = stamp_of(&dir);
        Ok((dir, stamp))
    }

    /// Deletes store copies of scenes not loaded, least recently queried first, while the
    /// copies take more than the disk budget. They stay listed, fetched again on demand.
    pub(super) fn enforce_disk_budget(&self) {
        let budget = match self.store.read().unwrap().as_ref() {
            Some(store) if store.disk_budget > 0 => store.disk_budget,
            _ => return,
        };
        let _guard = self.loading.lock().unwrap_or_else(|p| p.into_inner());
        let mut total: u64 = self
            .scenes
            .iter()
            .filter(|s| local_version(&s.dir).is_some())
            .map(|s| dir_bytes(&s.dir))
            .sum();
        let mut evictable: Vec<(u64, String, PathBuf, u64)> = self
            .cold
            .iter()
            .filter(|c| local_version(&c.dir).is_some())
            .map(|c| {
                (
                    c.last_used,
                    c.key().clone(),
                    c.dir.clone(),
                    dir_bytes(&c.dir),
                )
            })
            .collect();
        total += evictable.iter().map(|e| e.3).sum::<u64>();
        evictable.sort();
        for (_, id, dir, bytes) in evictable {
            if total <= budget {
                break;
            }
            let Some(mut cold) = self.cold.get_mut(&id) else {
                continue;
            };
            cold.remote = cold.remote.take().or_else(|| local_version(&dir));
            cold.stamp = None;
            match std::fs::remove_dir_all(&dir) {
                Ok(()) => {
                    total = total.saturating_sub(bytes);
                    tracing::info!(scene = %id, bytes, "store copy removed from the local cache (disk budget)");
                }
                Err(e) => {
                    tracing::warn!(scene = %id, error = %e, "cannot remove a cached store copy")
                }
            }
        }
    }
}

/// What a store scene's manifest says of it, to list it before it is fetched (bounds
/// are its shards' boxes rather than voxel centres).
fn listed_summary(manifest: Manifest) -> SceneSummary {
    let mut bounds = [[f32::INFINITY; 3], [f32::NEG_INFINITY; 3]];
    for shard in &manifest.shards {
        let [low, high] = &mut bounds;
        for (axis, (low, high)) in low.iter_mut().zip(high.iter_mut()).enumerate() {
            *low = low.min(shard.bounds_min[axis]);
            *high = high.max(shard.bounds_max[axis]);
        }
    }
    if manifest.shards.is_empty() {
        bounds = [[0.0; 3]; 2];
    }
    SceneSummary {
        mapped_bytes: manifest.shards.iter().map(|s| s.bytes).sum(),
        finest_voxel_size: manifest.root_size / f64::from(1u32 << manifest.max_level.min(30)),
        bounds,
        manifest,
        loaded: false,
    }
}

/// Bytes of the files directly in `dir`.
fn dir_bytes(dir: &Path) -> u64 {
    std::fs::read_dir(dir)
        .map(|entries| {
            entries
                .flatten()
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::catalog::Lookup;

    #[test]
    fn store_scenes_are_listed_fetched_on_demand_and_evicted_least_recently_used() {
        let tmp = tempfile::tempdir().unwrap();
        let built = tmp.path().join("built");
        let url = format!("file://{}", tmp.path().join("store").display());
        let volumes = Arc::new(ObjectVolumes::connect(&url, None).unwrap());
        for (i, id) in ["a", "b", "c"].iter().enumerate() {
            volume::write_random_volume(&built, id, 2000, 16, 4096, i as u64).unwrap();
            volumes.upload(id, &built.join(id)).unwrap();
        }
        let one = dir_bytes(&built.join("a"));
        let data = tmp.path().join("server");
        let catalog = Catalog::new(&data);
        // Room in memory for one scene, on disk for two.
        catalog.set_memory_budget(1);
        catalog.set_volume_store(volumes.clone(), one * 2 + one / 2);
        // Listed from the store, nothing fetched yet.
        assert_eq!(catalog.refresh().unwrap(), 0);
        let listed: Vec<_> = catalog
            .summaries()
            .into_iter()
            .map(|s| s.manifest.scene_id)
            .collect();
        assert_eq!(listed, vec!["a", "b", "c"]);
        let cached = || {
            let mut names: Vec<String> = std::fs::read_dir(data.join("scenes"))
                .unwrap()
                .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
                .collect();
            names.sort();
            names
        };
        assert!(cached().is_empty());
        let found = |id: &str| matches!(catalog.get(id), Lookup::Found(_));
        assert!(found("a") && found("b"));
        assert_eq!(cached(), vec!["a", "b"]);
        // The third fills the disk budget: the least recently queried copy not loaded goes.
        assert!(found("c"));
        assert_eq!(cached(), vec!["b", "c"]);
        assert_eq!(
            catalog.summaries().len(),
            3,
            "an evicted scene stays listed"
        );
        // ... and is fetched again (verified) by its next query.
        assert!(found("a"));
        assert_eq!(cached(), vec!["a", "c"]);
        assert_eq!(
            local_version(&data.join("scenes/a")),
            volumes.latest().unwrap().first().map(|v| v.version.clone())
        );
        // A new version of the loaded scene is picked up at the next rescan.
        volume::write_random_volume(&built.join("next"), "a", 1500, 16, 4096, 9).unwrap();
        volumes.upload("a", &built.join("next/a")).unwrap();
        assert_eq!(catalog.refresh().unwrap(), 1);
        let Lookup::Found(a) = catalog.get("a") else {
            panic!("a is not served")
        };
        assert_eq!(a.index.volume().voxel_count(), 1500);
        // A store copy damaged on this disk is fetched again, not served broken.
        let shard = data.join("scenes/a/shard-00000.lsv");
        let good = std::fs::read(&shard).unwrap();
        let mut bad = good.clone();
        let at = bad.len() - 64;
        bad[at] ^= 1;
        std::fs::write(&shard, &bad).unwrap();
        drop(a);
        catalog.reverify("a");
        assert!(!data.join("scenes/a").exists());
        assert!(found("a"));
        assert_eq!(std::fs::read(&shard).unwrap(), good);
        // A volume published on this server (no store version) is served as it is.
        volume::write_random_volume(&data.join("scenes"), "d", 100, 16, 4096, 4).unwrap();
        catalog.refresh().unwrap();
        assert!(found("d"));
    }
}
