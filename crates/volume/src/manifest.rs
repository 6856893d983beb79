//! `manifest.json`: what a volume holds and which shard files make it up.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::encoding::FeatureEncoding;
use super::error::{Result, VolumeError};
use super::key::RootCube;

pub const MANIFEST_FILE: &str = "manifest.json";
pub const FORMAT_NAME: &str = "lesv-volume";
/// The version written. Version 2 added the optional radiance columns; version 1
/// volumes (which never have them) are read as they are.
pub const FORMAT_VERSION: u32 = 2;
/// The oldest version read.
pub const OLDEST_FORMAT_VERSION: u32 = 1;

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    /// Always `"lesv-volume"`.
    pub format: String,
    pub format_version: u32,
    pub scene_id: String,
    pub feature_dim: u32,
    /// How the feature column is stored: `"f16"` (the default when absent) or `"int8"`.
    #[serde(default)]
    pub feature_encoding: FeatureEncoding,
    /// Which encoder the features are aligned with; text queries need the same one.
    pub embedding_space: String,
    /// Octree root cube: min corner (metres) and edge length.
    pub origin: [f64; 3],
    pub root_size: f64,
    /// Shallowest and deepest level of any voxel.
    pub min_level: u32,
    pub max_level: u32,
    /// The level whose voxels have the edge fusion was asked for (`--voxel-size`); levels
    /// below it hold voxels split finer where the scene is sharp. Absent (older volumes,
    /// other writers): `max_level`. Queries scale their defaults by this level's edge.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub base_level: Option<u32>,
    pub voxel_count: u64,
    pub shards: Vec<ShardEntry>,
    /// Present when every shard holds the radiance columns (format version 2).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub radiance: Option<RadianceInfo>,
    /// The scene's surface as fusion extracted it (a PLY file beside the shards), when it
    /// was kept. Optional: readers that do not know it ignore it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh: Option<MeshEntry>,
    /// How the volume was made (free-form, for people; never read back as settings).
    #[serde(default)]
    pub provenance: serde_json::Value,
}

/// What the radiance columns hold.
#[derive(Clone, Copy, Debug, Serialize, Deserialize, PartialEq, Eq)]
#[serde(deny_unknown_fields)]
pub struct RadianceInfo {
    /// Spherical-harmonic degree of the colour (0 to 3): `3 (degree + 1)^2` values a voxel.
    pub sh_degree: u32,
}

/// The stored surface mesh: a binary little-endian PLY of float `x y z` vertices and
/// triangle faces, checked like a shard.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct MeshEntry {
    /// File name inside the volume directory.
    pub file: String,
    pub vertices: u64,
    pub triangles: u64,
    /// File length in bytes, and the CRC32 of the whole file.
    pub bytes: u64,
    pub crc32: u32,
}

/// The stored mesh's file name.
pub const MESH_FILE: &str = "mesh.ply";

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ShardEntry {
    /// File name inside the volume directory.
    pub file: String,
    pub voxel_count: u64,
    /// First and last voxel key (Morton order), as in the shard.
    pub first_key: u64,
    pub last_key: u64,
    /// Axis-aligned bounds of the shard's voxels (min corner, max corner), metres.
    pub bounds_min: [f32; 3],
    pub bounds_max: [f32; 3],
    /// File length in bytes.
    pub bytes: u64,
    /// CRC32 of the shard header, which itself holds a CRC32 per column.
    pub header_crc32: u32,
}

impl Manifest {
    pub fn root_cube(&self) -> RootCube {
        RootCube {
            origin: self.origin.into(),
            root_size: self.root_size,
        }
    }

    /// Every file the volume consists of besides the manifest: the shards, then the mesh.
    pub fn files(&self) -> Vec<String> {
        let shards = self.shards.iter().map(|s| s.file.clone());
        shards
            .chain(self.mesh.iter().map(|m| m.file.clone()))
            .collect()
    }

    pub fn read(dir: &Path) -> Result<Manifest> {
        Self::read_in(&crate::LocalDirectory, dir)
    }

    /// The manifest of the volume at `dir` in `directory`, checked.
    pub fn read_in(directory: &dyn crate::Directory, dir: &Path) -> Result<Manifest> {
        let path = dir.join(MANIFEST_FILE);
        let text = directory.read(&path).map_err(VolumeError::io(&path))?;
        Manifest::parse(&text, &path)
    }

    /// A manifest from its bytes (read from `path`, named in errors), checked.
    pub fn parse(text: &[u8], path: &Path) -> Result<Manifest> {
        let manifest: Manifest =
            serde_json::from_slice(text).map_err(|e| VolumeError::InvalidManifest {
                path: path.to_path_buf(),
                reason: e.to_string(),
            })?;
        manifest.check(path)?;
        Ok(manifest)
    }

    /// The level of the voxel size the volume was made at: `base_level`, else the deepest.
    pub fn base_level(&self) -> u32 {
        self.base_level.unwrap_or(self.max_level)
    }

    fn check(&self, path: &Path) -> Result<()> {
        let invalid = |reason: String| {
            Err(VolumeError::InvalidManifest {
                path: path.into(),
                reason,
            })
        };
        if self.format != FORMAT_NAME {
            return invalid(format!(
                "format is {:?}, expected {FORMAT_NAME:?}",
                self.format
            ));
        }
        if !(OLDEST_FORMAT_VERSION..=FORMAT_VERSION).contains(&self.format_version) {
            return invalid(format!(
                "format version {} is not supported (this build reads versions {OLDEST_FORMAT_VERSION} to {FORMAT_VERSION}); re-fuse the scene",
                self.format_version
            ));
        }
        if let Some(r) = self.radiance
            && (self.format_version < 2 || r.sh_degree > 3)
        {
            return invalid(format!(
                "radiance with SH degree {} in a version-{} volume (radiance needs version 2 and a degree of 0 to 3)",
                r.sh_degree, self.format_version
            ));
        }
        if self.feature_dim == 0 {
            return invalid("feature_dim is 0".into());
        }
        if !(self.root_size.is_finite()
            && self.root_size > 0.0
            && self.origin.iter().all(|v| v.is_finite()))
        {
            return invalid("the root cube (origin, root_size) is not finite and positive".into());
        }
        if let Some(base) = self.base_level
            && base > self.max_level
        {
            return invalid(format!(
                "base_level {base} is deeper than max_level {}",
                self.max_level
            ));
        }
        let total: u64 = self.shards.iter().map(|s| s.voxel_count).sum();
        if total != self.voxel_count {
            return invalid(format!(
                "voxel_count is {} but the shards hold {total}",
                self.voxel_count
            ));
        }
        for pair in self.shards.windows(2) {
            if pair[0].last_key >= pair[1].first_key {
                return invalid(format!(
                    "shards {} and {} overlap or are out of Morton order",
                    pair[0].file, pair[1].file
                ));
            }
        }
        let mut names: Vec<String> = self.files();
        for name in &names {
            if name.contains(['/', '\\']) || name.starts_with('.') || name == MANIFEST_FILE {
                return invalid(format!(
                    "file name {name:?} must be a plain name inside the volume directory"
                ));
            }
        }
        names.sort();
        if names.windows(2).any(|w| w[0] == w[1]) {
            return invalid("two entries name the same file".into());
        }
        Ok(())
    }
}
