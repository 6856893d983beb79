//! The packed form of a volume, for transport and cold storage: a zstd-compressed tar
//! (`.tar.zst`, readable with `tar --zstd -xf`) holding `manifest.json` and the shards.
//! Unpacking verifies the whole volume before publishing it atomically.

use std::fs::{self, File};
use std::io::{BufReader, BufWriter, Read};
use std::path::{Path, PathBuf};

use super::error::{Result, VolumeError};
use super::manifest::MANIFEST_FILE;
use super::reader::Volume;
use super::writer::{publish, sync_dir, validate_scene_id};

pub const PACKED_EXTENSION: &str = ".lesv.tar.zst";

/// Packs the volume at `volume_dir` into `out` (checked first: a corrupt volume is not packed).
pub fn pack(volume_dir: &Path, out: &Path, level: i32) -> Result<u64> {
    let volume = Volume::open(volume_dir)?;
    let tmp = out.with_extension("partial");
    let file = File::create(&tmp).map_err(VolumeError::io(&tmp))?;
    let encoder = zstd::Encoder::new(BufWriter::new(file), level).map_err(VolumeError::io(&tmp))?;
    let mut tar = tar::Builder::new(encoder);
    let mut names = vec![MANIFEST_FILE.to_string()];
    names.extend(volume.manifest().files());
    for name in &names {
        let path = volume_dir.join(name);
        tar.append_path_with_name(&path, name)
            .map_err(VolumeError::io(&path))?;
    }
    let encoder = tar.into_inner().map_err(VolumeError::io(&tmp))?;
    let writer = encoder.finish().map_err(VolumeError::io(&tmp))?;
    let file = writer.into_inner().map_err(|e| VolumeError::Io {
        path: tmp.clone(),
        cause: e.into_error(),
    })?;
    file.sync_all().map_err(VolumeError::io(&tmp))?;
    fs::rename(&tmp, out).map_err(VolumeError::io(out))?;
    Ok(fs::metadata(out).map_err(VolumeError::io(out))?.len())
}

/// Largest manifest an archive may carry (a real one is a few KiB per shard).
pub const MAX_MANIFEST_BYTES: u64 = 16 << 20;
/// Largest shard an archive may carry.
pub const MAX_SHARD_BYTES: u64 = 64 << 30;

/// Unpacks `archive` into `scenes_root/<scene id>` (the id from the archive's manifest),
/// verifying every checksum before publishing. With `expected_id`, an archive holding
/// another scene is refused before anything is published (a file named `a.lesv.tar.zst`
/// must not replace scene `b`).
pub fn unpack(
    archive: &Path,
    scenes_root: &Path,
    replace: bool,
    expected_id: Option<&str>,
) -> Result<PathBuf> {
    fs::create_dir_all(scenes_root).map_err(VolumeError::io(scenes_root))?;
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos();
    let staging = scenes_root.join(format!(".unpack-{}-{nonce}", std::process::id()));
    fs::create_dir(&staging).map_err(VolumeError::io(&staging))?;
    let result = unpack_into(archive, &staging).and_then(|scene_id| {
        if let Some(expected) = expected_id
            && expected != scene_id
        {
            return Err(VolumeError::InvalidInput(format!(
                "{}: holds scene {scene_id:?}, not {expected:?}; name packed volumes <scene id>{PACKED_EXTENSION}",
                archive.display()
            )));
        }
        let target = scenes_root.join(&scene_id);
        publish(&staging, &target, replace).map(|()| target)
    });
    if result.is_err() {
        let _ = fs::remove_dir_all(&staging);
    }
    result
}

/// Writes the archive's manifest, then the shards it lists, into `staging`. Anything
/// else is refused: an entry before the manifest, a name it does not list, a repeat, an
/// entry over its size cap ([`MAX_MANIFEST_BYTES`], [`MAX_SHARD_BYTES`]), or more entries
/// than the manifest has shards. So a small archive cannot publish files nobody listed,
/// nor fill the disk with one huge entry.
fn unpack_into(archive: &Path, staging: &Path) -> Result<String> {
    let file = File::open(archive).map_err(VolumeError::io(archive))?;
    let decoder = zstd::Decoder::new(BufReader::new(file)).map_err(VolumeError::io(archive))?;
    let mut tar = tar::Archive::new(decoder);
    let corrupt = |reason: String| VolumeError::MalformedShard {
        path: archive.into(),
        reason,
    };
    // Shard file names the manifest lists and not yet seen; None until the manifest.
    let mut expected: Option<std::collections::BTreeSet<String>> = None;
    for entry in tar.entries().map_err(|e| corrupt(e.to_string()))? {
        let mut entry = entry.map_err(|e| corrupt(format!("unreadable archive entry: {e}")))?;
        let name = entry
            .path()
            .map_err(|e| corrupt(e.to_string()))?
            .into_owned();
        // Only plain file names: an archive must not write outside the staging directory.
        let plain = name.components().count() == 1 && name.file_name().is_some();
        let file_name = name.to_string_lossy().into_owned();
        if !plain || file_name.starts_with('.') || !entry.header().entry_type().is_file() {
            return Err(corrupt(format!(
                "archive entry {file_name:?} is not a plain file name"
            )));
        }
        let cap = match &mut expected {
            None if file_name == MANIFEST_FILE => MAX_MANIFEST_BYTES,
            None => {
                return Err(corrupt(format!(
                    "archive entry {file_name:?} comes before {MANIFEST_FILE}; packed volumes start with their manifest (lesv pack)"
                )));
            }
            Some(names) => {
                if !names.remove(&file_name) {
                    return Err(corrupt(format!(
                        "archive entry {file_name:?} is not a file its manifest lists (or is repeated)"
                    )));
                }
                MAX_SHARD_BYTES
            }
        };
        let size = entry.header().size().map_err(|e| corrupt(e.to_string()))?;
        if size > cap {
            return Err(corrupt(format!(
                "archive entry {file_name:?} is {size} bytes, more than the {cap} allowed"
            )));
        }
        let dest = staging.join(&file_name);
        let mut out = File::create(&dest).map_err(VolumeError::io(&dest))?;
        let copied = std::io::copy(&mut (&mut entry).take(cap + 1), &mut out)
            .map_err(|e| corrupt(format!("entry {file_name}: {e}")))?;
        if copied > cap {
            return Err(corrupt(format!(
                "archive entry {file_name:?} holds more than the {cap} bytes allowed"
            )));
        }
        out.sync_all().map_err(VolumeError::io(&dest))?;
        if expected.is_none() {
            let manifest = super::manifest::Manifest::read(staging)?;
            expected = Some(manifest.files().into_iter().collect());
        }
    }
    sync_dir(staging)?;
    let volume = Volume::open(staging)?;
    let scene_id = volume.scene_id().to_string();
    validate_scene_id(&scene_id)?;
    Ok(scene_id)
}
