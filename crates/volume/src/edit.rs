//! Editing a volume: a copy with some voxels recoloured or removed, published as a new
//! version of the scene (atomically, as fusion publishes: readers see the old volume or
//! the new one, never a mix). Which voxels is the caller's choice (`lesv edit` selects
//! them by a query's score).

use std::path::Path;

use half::f16;

use crate::encoding::FeatureRows;
use crate::radiance::RadianceRows;
use crate::shard::ShardColumns;
use crate::{Manifest, Result, Volume, VolumeSpec, VolumeWriter};

/// The zeroth SH basis function (SVRaster's `C0`), which the radiance columns' colour
/// uses: a voxel whose coefficients are all zero but the first, `c`, has colour
/// `0.5 + C0 * c` from every direction.
pub const SH_C0: f32 = 0.282_094_8;

/// The rows `kept` of `column`.
fn pick<T: Copy>(column: &[T], kept: &[usize]) -> Vec<T> {
    kept.iter().map(|&v| column[v]).collect()
}

/// What becomes of one voxel.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum VoxelEdit {
    Keep,
    Remove,
    /// This colour (RGB): the colour column, and with radiance columns the SH colour
    /// (the view-independent term set to it, the rest zero).
    Recolour([u8; 3]),
}

/// What an edit did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct EditCounts {
    pub kept: u64,
    pub removed: u64,
    pub recoloured: u64,
}

/// Writes `volume` with `edit(v)` applied to each voxel `v` (volume order, as scans
/// number them) as `scenes_root/<scene_id>` (replacing the volume there), with `note`
/// appended to the provenance's `edits` list. The stored mesh is kept only when no voxel
/// is removed.
pub fn write_edited(
    volume: &Volume,
    scenes_root: &Path,
    scene_id: &str,
    note: serde_json::Value,
    edit: impl Fn(usize) -> VoxelEdit,
) -> Result<(Manifest, EditCounts)> {
    let manifest = volume.manifest();
    let mut provenance = manifest.provenance.clone();
    if !provenance.is_object() {
        provenance = serde_json::json!({ "earlier": provenance });
    }
    let edits = provenance
        .as_object_mut()
        .expect("an object")
        .entry("edits")
        .or_insert_with(|| serde_json::json!([]));
    if let Some(list) = edits.as_array_mut() {
        list.push(note);
    }
    let spec = VolumeSpec {
        scene_id: scene_id.into(),
        feature_dim: volume.feature_dim(),
        feature_encoding: manifest.feature_encoding,
        embedding_space: manifest.embedding_space.clone(),
        root: volume.root_cube(),
        provenance,
        radiance_sh_degree: manifest.radiance.map(|r| r.sh_degree as usize),
        base_level: manifest.base_level,
    };
    let mut writer = VolumeWriter::create(scenes_root, spec, true)?;
    let mut counts = EditCounts::default();
    let mut first = 0;
    for shard in volume.shards() {
        let n = shard.len();
        let actions: Vec<VoxelEdit> = (first..first + n).map(&edit).collect();
        first += n;
        let kept: Vec<usize> = (0..n)
            .filter(|&v| actions[v] != VoxelEdit::Remove)
            .collect();
        counts.removed += (n - kept.len()) as u64;
        let keys: Vec<u64> = pick(shard.keys(), &kept);
        let geometry: Vec<f32> = pick(shard.geometry(), &kept);
        let weight: Vec<f32> = pick(shard.weight(), &kept);
        let colour: Vec<[u8; 4]> = kept
            .iter()
            .map(|&v| match actions[v] {
                VoxelEdit::Recolour([r, g, b]) => [r, g, b, shard.colour()[v][3]],
                _ => shard.colour()[v],
            })
            .collect();
        let dim = shard.feature_dim();
        let (f16_rows, int8_rows) = match shard.features() {
            FeatureRows::F16 { values, .. } => (
                kept.iter()
                    .flat_map(|&v| values[v * dim..(v + 1) * dim].iter().copied())
                    .collect::<Vec<f16>>(),
                None,
            ),
            FeatureRows::Int8 { codes, scales, .. } => (
                Vec::new(),
                Some((
                    kept.iter()
                        .flat_map(|&v| codes[v * dim..(v + 1) * dim].iter().copied())
                        .collect::<Vec<i8>>(),
                    pick(scales, &kept),
                )),
            ),
        };
        let feature = match &int8_rows {
            None => FeatureRows::F16 {
                dim,
                values: &f16_rows,
            },
            Some((codes, scales)) => FeatureRows::Int8 { dim, codes, scales },
        };
        let radiance = shard.radiance().map(|rows| {
            let per = 3 * rows.coefficients;
            let density: Vec<[f32; 8]> = pick(rows.density, &kept);
            let sh: Vec<f16> = kept
                .iter()
                .flat_map(|&v| match actions[v] {
                    VoxelEdit::Recolour(rgb) => {
                        let mut out = vec![f16::ZERO; per];
                        for (c, &channel) in rgb.iter().enumerate() {
                            out[c] = f16::from_f32((channel as f32 / 255.0 - 0.5) / SH_C0);
                        }
                        out
                    }
                    _ => rows.sh[v * per..(v + 1) * per].to_vec(),
                })
                .collect();
            (rows.coefficients, density, sh)
        });
        counts.recoloured += kept
            .iter()
            .filter(|&&v| matches!(actions[v], VoxelEdit::Recolour(_)))
            .count() as u64;
        counts.kept += kept.len() as u64;
        writer.write_shard(&ShardColumns {
            keys: &keys,
            geometry: &geometry,
            colour: &colour,
            feature,
            weight: &weight,
            radiance: radiance
                .as_ref()
                .map(|(coefficients, density, sh)| RadianceRows {
                    coefficients: *coefficients,
                    density,
                    sh,
                }),
        })?;
    }
    // Recolouring keeps the surface (its colours come from the voxels when exported);
    // removing voxels drops it, since it would still show what was removed.
    if counts.removed == 0
        && let Some(mesh) = volume.mesh()?
    {
        writer.write_mesh(&mesh.vertices, &mesh.triangles)?;
    }
    Ok((writer.finish()?, counts))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{FeatureEncoding, write_random_volume_as};

    #[test]
    fn an_edit_removes_and_recolours_exactly_the_chosen_voxels_in_place() {
        for encoding in [FeatureEncoding::F16, FeatureEncoding::Int8] {
            let dir = tempfile::tempdir().unwrap();
            write_random_volume_as(dir.path(), "v", 2_500, 8, 1_000, 5, encoding).unwrap();
            let before = Volume::open(&dir.path().join("v")).unwrap();
            let rows: Vec<(u64, [u8; 4], Vec<f32>)> = before
                .shards()
                .iter()
                .flat_map(|s| (0..s.len()).map(move |v| (s.keys()[v], s.colour()[v], s.feature(v))))
                .collect();
            let action = |v: usize| match v % 5 {
                0 => VoxelEdit::Remove,
                1 => VoxelEdit::Recolour([1, 2, 3]),
                _ => VoxelEdit::Keep,
            };
            let note = serde_json::json!({"action": "test"});
            let (manifest, counts) =
                write_edited(&before, dir.path(), "v", note.clone(), action).unwrap();
            assert_eq!(counts.removed, 500);
            assert_eq!((counts.kept, counts.recoloured), (2_000, 500));
            assert_eq!(manifest.voxel_count, 2_000);
            // The old mapping still reads the old volume; a fresh open reads the new one.
            assert_eq!(before.voxel_count(), 2_500);
            let after = Volume::open(&dir.path().join("v")).unwrap();
            assert_eq!(
                after.manifest().provenance["edits"],
                serde_json::json!([note])
            );
            let kept: Vec<&(u64, [u8; 4], Vec<f32>)> = rows
                .iter()
                .enumerate()
                .filter(|(v, _)| v % 5 != 0)
                .map(|(_, r)| r)
                .collect();
            let mut n = 0;
            for shard in after.shards() {
                for v in 0..shard.len() {
                    let (key, colour, feature) = kept[n];
                    assert_eq!(shard.keys()[v], *key);
                    assert_eq!(shard.feature(v), *feature);
                    let recoloured = rows.iter().position(|r| r.0 == *key).unwrap() % 5 == 1;
                    let want = if recoloured {
                        [1, 2, 3, colour[3]]
                    } else {
                        *colour
                    };
                    assert_eq!(shard.colour()[v], want);
                    n += 1;
                }
            }
            assert_eq!(n, kept.len());
        }
    }
}
