//! Volume store: the on-disk form of a fused scene and its reader and writer.
//!
//! Owns the format (see `FORMAT.md` beside this file): `manifest.json` plus shard files
//! of 64-byte-aligned little-endian columns, memory-mapped and read in place. Depends on
//! nothing else in the crate; `fusion` writes volumes, `query` and `api` read them.

#[cfg(target_endian = "big")]
compile_error!(
    "the volume format is little-endian and read in place; big-endian targets are not supported"
);

mod encoding;
mod error;
mod fault;
mod key;
mod manifest;
pub mod morton;
mod pack;
mod random;
mod reader;
mod shard;
mod writer;

pub use encoding::{FeatureEncoding, FeatureRows, quantize_row};
pub use error::{Result, VolumeError};
pub use key::{MAX_LEVEL, RootCube, VoxelKey};
pub use manifest::{FORMAT_VERSION, MANIFEST_FILE, Manifest, ShardEntry};
pub use pack::{PACKED_EXTENSION, pack, unpack};
pub use random::{write_random_volume, write_random_volume_as};
pub use reader::{Volume, is_volume_dir};
pub use shard::{ALIGN, Column, SHARD_MAGIC, SHARD_VERSION, Shard, ShardColumns};
pub use writer::{VolumeSpec, VolumeWriter, validate_scene_id};

#[cfg(test)]
mod tests;
