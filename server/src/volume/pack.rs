//! The packed form of a volume, for transport and cold storage: a zstd-compressed tar
//! (`.tar.zst`, readable with `tar --zstd -xf`) holding `manifest.json` and the shards.
//! Unpacking verifies the whole volume before publishing it atomically.

use std::fs::{self, File};
use std::io::{BufReader, BufWriter};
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
    names.extend(volume.manifest().shards.iter().map(|s| s.file.clone()));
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

/// Unpacks `archive` into `scenes_root/<scene id>` (the id from the archive's manifest
/// unless `scene_id` renames it), verifying every checksum before publishing.
pub fn unpack(archive: &Path, scenes_root: &Path, replace: bool) -> Result<PathBuf> {
    fs::create_dir_all(scenes_root).map_err(VolumeError::io(scenes_root))?;
    let nonce = std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .unwrap_or_default()
        .as_nanos();
    let staging = scenes_root.join(format!(".unpack-{}-{nonce}", std::process::id()));
    fs::create_dir(&staging).map_err(VolumeError::io(&staging))?;
    let result = unpack_into(archive, &staging).and_then(|scene_id| {
        let target = scenes_root.join(&scene_id);
        publish(&staging, &target, replace).map(|()| target)
    });
    if result.is_err() {
        let _ = fs::remove_dir_all(&staging);
    }
    result
}

fn unpack_into(archive: &Path, staging: &Path) -> Result<String> {
    let file = File::open(archive).map_err(VolumeError::io(archive))?;
    let decoder = zstd::Decoder::new(BufReader::new(file)).map_err(VolumeError::io(archive))?;
    let mut tar = tar::Archive::new(decoder);
    let corrupt = |reason: String| VolumeError::MalformedShard {
        path: archive.into(),
        reason,
    };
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
        let dest = staging.join(&file_name);
        entry
            .unpack(&dest)
            .map_err(|e| corrupt(format!("entry {file_name}: {e}")))?;
        File::open(&dest)
            .and_then(|f| f.sync_all())
            .map_err(VolumeError::io(&dest))?;
    }
    sync_dir(staging)?;
    let volume = Volume::open(staging)?;
    let scene_id = volume.scene_id().to_string();
    validate_scene_id(&scene_id)?;
    Ok(scene_id)
}
