//! Opening a published volume: the manifest, then every shard opened from its
//! `Directory` (memory-mapped on a local disk) and checked against it.

use std::path::{Path, PathBuf};

use super::directory::{Directory, LocalDirectory};
use super::error::{Result, VolumeError};
use super::key::{RootCube, VoxelKey};
use super::manifest::{MANIFEST_FILE, Manifest};
use super::shard::Shard;

#[derive(Debug)]
pub struct Volume {
    dir: PathBuf,
    manifest: Manifest,
    shards: Vec<Shard>,
}

impl Volume {
    /// Opens and fully verifies a volume (every column checksum: one pass over the bytes).
    pub fn open(dir: &Path) -> Result<Volume> {
        Self::open_with(dir, true)
    }

    /// `verify_data = false` checks structure, sizes and header checksums only, for callers
    /// that verified the same files moments ago.
    pub fn open_with(dir: &Path, verify_data: bool) -> Result<Volume> {
        Self::open_in(&LocalDirectory, dir, verify_data)
    }

    /// [`Volume::open_with`] from any store.
    pub fn open_in(directory: &dyn Directory, dir: &Path, verify_data: bool) -> Result<Volume> {
        let manifest = Manifest::read_in(directory, dir)?;
        let mut shards = Vec::with_capacity(manifest.shards.len());
        for entry in &manifest.shards {
            let path = dir.join(&entry.file);
            let shard = Shard::open_in(directory, &path, verify_data)?;
            let mismatch = |what: String| {
                Err(VolumeError::ManifestMismatch {
                    path: path.clone(),
                    what,
                })
            };
            if shard.len() as u64 != entry.voxel_count {
                return mismatch(format!(
                    "shard holds {} voxels, manifest says {}",
                    shard.len(),
                    entry.voxel_count
                ));
            }
            if shard.feature_dim() as u32 != manifest.feature_dim {
                return mismatch(format!(
                    "feature dimension {} vs manifest {}",
                    shard.feature_dim(),
                    manifest.feature_dim
                ));
            }
            if shard.feature_encoding() != manifest.feature_encoding {
                return mismatch(format!(
                    "features are stored as {}, manifest says {}",
                    shard.feature_encoding(),
                    manifest.feature_encoding
                ));
            }
            let coefficients = shard.radiance().map_or(0, |r| r.coefficients);
            let expected = manifest
                .radiance
                .map_or(0, |r| crate::sh_coefficients(r.sh_degree as usize));
            if coefficients != expected {
                return mismatch(format!(
                    "shard has {coefficients} radiance SH coefficients per channel, the manifest {expected}"
                ));
            }
            if shard.mapped_bytes() as u64 != entry.bytes {
                return mismatch(format!(
                    "file is {} bytes, manifest says {}",
                    shard.mapped_bytes(),
                    entry.bytes
                ));
            }
            if shard.header_crc() != entry.header_crc32 {
                return mismatch(format!(
                    "header checksum {:08x}, manifest says {:08x}",
                    shard.header_crc(),
                    entry.header_crc32
                ));
            }
            let keys = shard.keys();
            if let (Some(&first), Some(&last)) = (keys.first(), keys.last())
                && (first != entry.first_key || last != entry.last_key)
            {
                return mismatch("first/last voxel key differ from the manifest's".into());
            }
            // The key checks above faulted pages (and their neighbours) back in.
            shard.release();
            shards.push(shard);
        }
        if let Some(mesh) = &manifest.mesh {
            let path = dir.join(&mesh.file);
            let file = directory.open(&path).map_err(VolumeError::io(&path))?;
            let bytes = file.bytes();
            if bytes.len() as u64 != mesh.bytes {
                return Err(VolumeError::ManifestMismatch {
                    path,
                    what: format!(
                        "mesh is {} bytes, manifest says {}",
                        bytes.len(),
                        mesh.bytes
                    ),
                });
            }
            let computed = crc32fast::hash(bytes);
            if verify_data && computed != mesh.crc32 {
                return Err(VolumeError::ChecksumMismatch {
                    path,
                    what: "mesh".into(),
                    stored: mesh.crc32,
                    computed,
                });
            }
        }
        Ok(Volume {
            dir: dir.into(),
            manifest,
            shards,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }

    /// Starts reading every shard into the page cache (`madvise(WILLNEED)`, async).
    pub fn prefetch(&self) {
        self.shards.iter().for_each(Shard::prefetch);
    }

    /// Mean fraction of the shards' pages in the page cache (`mincore`).
    pub fn cached_fraction(&self) -> f64 {
        let total: f64 = self.shards.iter().map(Shard::cached_fraction).sum();
        total / self.shards.len().max(1) as f64
    }

    /// Drops this process's resident pages of the volume (the page cache keeps them).
    pub fn release(&self) {
        self.shards.iter().for_each(Shard::release);
    }

    /// Every shard's feature rows, in volume order.
    pub fn feature_rows(&self) -> Vec<super::FeatureRows<'_>> {
        self.shards.iter().map(Shard::features).collect()
    }

    /// Whether a shard's file shrank under its mapping (see `volume::fault`).
    pub fn faulted(&self) -> bool {
        self.shards.iter().any(Shard::faulted)
    }

    pub fn shards(&self) -> &[Shard] {
        &self.shards
    }

    /// The stored surface mesh (`None` when the volume keeps none), read from `directory`
    /// and checked against the manifest's length and checksum.
    pub fn mesh_in(&self, directory: &dyn Directory) -> Result<Option<crate::StoredMesh>> {
        let Some(entry) = &self.manifest.mesh else {
            return Ok(None);
        };
        let path = self.dir.join(&entry.file);
        let bytes = directory.read(&path).map_err(VolumeError::io(&path))?;
        let computed = crc32fast::hash(&bytes);
        if bytes.len() as u64 != entry.bytes || computed != entry.crc32 {
            return Err(VolumeError::ChecksumMismatch {
                path,
                what: "mesh".into(),
                stored: entry.crc32,
                computed,
            });
        }
        crate::mesh::decode(&bytes, entry, &path).map(Some)
    }

    /// [`Volume::mesh_in`] on the local file system.
    pub fn mesh(&self) -> Result<Option<crate::StoredMesh>> {
        self.mesh_in(&LocalDirectory)
    }

    pub fn scene_id(&self) -> &str {
        &self.manifest.scene_id
    }

    pub fn feature_dim(&self) -> usize {
        self.manifest.feature_dim as usize
    }

    pub fn voxel_count(&self) -> usize {
        self.manifest.voxel_count as usize
    }

    pub fn root_cube(&self) -> RootCube {
        self.manifest.root_cube()
    }

    /// Bytes mapped (on disk, paged in on demand; not heap).
    pub fn mapped_bytes(&self) -> u64 {
        self.shards
            .iter()
            .map(|s| s.mapped_bytes() as u64)
            .sum::<u64>()
    }

    /// Every voxel in Morton order as `(shard index, index in shard, key)`.
    pub fn voxels(&self) -> impl Iterator<Item = (usize, usize, VoxelKey)> + '_ {
        self.shards.iter().enumerate().flat_map(|(s, shard)| {
            shard
                .keys()
                .iter()
                .enumerate()
                .map(move |(v, &k)| (s, v, VoxelKey::decode(k).expect("keys verified on open")))
        })
    }
}

/// True when `dir` looks like a volume (has a manifest); used to tell volumes from
/// staging leftovers and stray files.
pub fn is_volume_dir(dir: &Path) -> bool {
    dir.join(MANIFEST_FILE).is_file()
}
