//! Volume store: the stored form of a fused scene, its reader and writer, and the store
//! they go through.
//!
//! Owns the format (see `FORMAT.md` beside this file): `manifest.json` plus shard files
//! of 64-byte-aligned little-endian columns, read in place. Files are reached through the
//! [`Directory`] seam (`directory.rs`): [`LocalDirectory`] memory-maps a local disk,
//! [`RamDirectory`] holds files in memory. Depends on no other LESV crate;
//! `lesv-fusion` writes volumes, `lesv-query` and `lesv-service` read them.

#[cfg(target_endian = "big")]
compile_error!(
    "the volume format is little-endian and read in place; big-endian targets are not supported"
);

mod directory;
mod edit;
mod encoding;
mod error;
mod fault;
mod key;
mod manifest;
mod mesh;
pub mod morton;
mod pack;
mod radiance;
mod random;
mod reader;
mod shard;
mod writer;

pub use directory::{Directory, FileBytes, LocalDirectory, PendingSync, RamDirectory};
pub use edit::{EditCounts, SH_C0, VoxelEdit, write_edited};
pub use encoding::{FeatureEncoding, FeatureRows, quantize_row};
pub use error::{Result, VolumeError};
pub use key::{MAX_LEVEL, RootCube, VoxelKey};
pub use manifest::{
    FORMAT_VERSION, MANIFEST_FILE, MESH_FILE, Manifest, MeshEntry, OLDEST_FORMAT_VERSION,
    RadianceInfo, ShardEntry,
};
pub use mesh::{MeshSink, StoredMesh};
pub use pack::{PACKED_EXTENSION, pack, unpack};
pub use radiance::{EMPTY_DENSITY, RadianceRows, RadianceSampler, sh_coefficients};
pub use random::{write_random_volume, write_random_volume_as, write_random_volume_in};
pub use reader::{Volume, is_volume_dir};
pub use shard::{ALIGN, Column, SHARD_MAGIC, SHARD_VERSION, Shard, ShardColumns};
pub use writer::{
    STAGING_PREFIX, VolumeSpec, VolumeWriter, remove_dead_staging, validate_scene_id,
};

#[cfg(test)]
mod tests;
