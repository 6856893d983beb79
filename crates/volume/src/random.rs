//! Random volumes of any size, written shard by shard: test data for the store and the
//! memory benchmark (a fused scene cannot be grown at will, random columns can).

use std::path::Path;

use half::f16;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::encoding::{FeatureEncoding, FeatureRows};
use super::error::Result;
use super::key::{MAX_LEVEL, RootCube};
use super::manifest::Manifest;
use super::shard::ShardColumns;
use super::writer::{VolumeSpec, VolumeWriter};

/// Level of the random voxels: a 1024^3 grid, room for ~10^9 sparse voxels.
const LEVEL: u32 = 10;

/// Writes `voxels` random level-10 voxels of random unit `dim`-wide features under
/// `scenes_root/scene_id`, `shard_voxels` per shard. Deterministic in `seed`.
pub fn write_random_volume(
    scenes_root: &Path,
    scene_id: &str,
    voxels: usize,
    dim: usize,
    shard_voxels: usize,
    seed: u64,
) -> Result<Manifest> {
    write_random_volume_as(
        scenes_root,
        scene_id,
        voxels,
        dim,
        shard_voxels,
        seed,
        FeatureEncoding::F16,
    )
}

/// [`write_random_volume`] with features stored as `encoding`.
pub fn write_random_volume_as(
    scenes_root: &Path,
    scene_id: &str,
    voxels: usize,
    dim: usize,
    shard_voxels: usize,
    seed: u64,
    encoding: FeatureEncoding,
) -> Result<Manifest> {
    write_random_volume_in(
        std::sync::Arc::new(crate::LocalDirectory),
        scenes_root,
        scene_id,
        voxels,
        dim,
        shard_voxels,
        seed,
        encoding,
    )
}

/// [`write_random_volume_as`] into any store.
#[allow(clippy::too_many_arguments)]
pub fn write_random_volume_in(
    directory: std::sync::Arc<dyn crate::Directory>,
    scenes_root: &Path,
    scene_id: &str,
    voxels: usize,
    dim: usize,
    shard_voxels: usize,
    seed: u64,
    encoding: FeatureEncoding,
) -> Result<Manifest> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let spec = VolumeSpec {
        scene_id: scene_id.into(),
        feature_dim: dim,
        feature_encoding: encoding,
        embedding_space: "random".into(),
        root: RootCube {
            origin: glam::DVec3::new(-5.0, -5.0, -1.0),
            root_size: 10.24,
        },
        provenance: serde_json::json!({ "generator": "random", "seed": seed }),
        radiance_sh_degree: None,
        base_level: None,
    };
    let mut writer = VolumeWriter::create_in(directory, scenes_root, spec, true)?;
    // Mean gap between codes keeps the keys inside the 2^30-cell grid for any count we use.
    let max_gap = ((1u64 << 30) / (voxels as u64 + 1)).clamp(1, 200);
    let mut morton = 0u64;
    let mut written = 0;
    let (mut keys, mut geometry, mut colour, mut feature, mut weight) =
        (vec![], vec![], vec![], vec![], vec![]);
    let mut row = vec![0f32; dim];
    while written < voxels {
        let n = shard_voxels.min(voxels - written);
        keys.clear();
        geometry.clear();
        colour.clear();
        feature.clear();
        weight.clear();
        for _ in 0..n {
            morton += rng.random_range(1..=max_gap);
            keys.push(((morton << (3 * (MAX_LEVEL - LEVEL))) << 5) | LEVEL as u64);
            geometry.push(rng.random::<f32>());
            colour.push(rng.random::<[u8; 4]>());
            weight.push(rng.random::<f32>() * 10.0);
            for v in row.iter_mut() {
                *v = rng.random::<f32>() - 0.5;
            }
            let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
            feature.extend(row.iter().map(|v| f16::from_f32(v / norm)));
        }
        writer.write_shard(&ShardColumns {
            keys: &keys,
            geometry: &geometry,
            colour: &colour,
            feature: FeatureRows::F16 {
                dim,
                values: &feature,
            },
            weight: &weight,
            radiance: None,
        })?;
        written += n;
    }
    writer.finish()
}
