//! Store tests: round trips and every corruption case, each a typed error naming the file.

use std::fs;
use std::path::{Path, PathBuf};

use half::f16;

use super::*;

fn write_small(root: &Path, id: &str, dim: usize) -> Manifest {
    write_random_volume(root, id, 5_000, dim, 2_000, 7).unwrap()
}

/// A volume of 2-wide features over the unit cube.
fn unit_spec(id: &str, radiance_sh_degree: Option<usize>) -> VolumeSpec {
    VolumeSpec {
        scene_id: id.into(),
        feature_dim: 2,
        feature_encoding: FeatureEncoding::F16,
        embedding_space: "x".into(),
        root: RootCube {
            origin: glam::DVec3::ZERO,
            root_size: 1.0,
        },
        provenance: serde_json::Value::Null,
        radiance_sh_degree,
        base_level: None,
    }
}

fn shard_path(root: &Path, id: &str, n: usize) -> PathBuf {
    root.join(id).join(format!("shard-{n:05}.lsv"))
}

fn flip_byte(path: &Path, at: u64) {
    let mut bytes = fs::read(path).unwrap();
    bytes[at as usize] ^= 0x5a;
    fs::write(path, bytes).unwrap();
}

#[test]
fn round_trip_of_a_million_voxels() {
    let dir = tempfile::tempdir().unwrap();
    let dim = 64;
    let manifest = write_random_volume(dir.path(), "big", 1_000_000, dim, 262_144, 42).unwrap();
    assert_eq!(manifest.voxel_count, 1_000_000);
    assert_eq!(manifest.shards.len(), 4);
    let volume = Volume::open(&dir.path().join("big")).unwrap();
    assert_eq!(volume.voxel_count(), 1_000_000);
    assert_eq!(volume.feature_dim(), dim);

    // Regenerate the same stream and compare every column, voxel by voxel.
    let again = tempfile::tempdir().unwrap();
    write_random_volume(again.path(), "big", 1_000_000, dim, 1_000_000, 42).unwrap();
    let reference = Volume::open(&again.path().join("big")).unwrap();
    let ref_shard = &reference.shards()[0];
    let mut offset = 0;
    for shard in volume.shards() {
        let n = shard.len();
        assert_eq!(shard.keys(), &ref_shard.keys()[offset..offset + n]);
        assert_eq!(shard.geometry(), &ref_shard.geometry()[offset..offset + n]);
        assert_eq!(shard.colour(), &ref_shard.colour()[offset..offset + n]);
        assert_eq!(shard.weight(), &ref_shard.weight()[offset..offset + n]);
        assert_eq!(
            shard.features().as_f16().unwrap(),
            &ref_shard.features().as_f16().unwrap()[offset * dim..(offset + n) * dim]
        );
        offset += n;
    }
    // Features were stored normalised.
    let f = volume.shards()[2].feature(1234);
    let norm: f32 = f.iter().map(|v| v.powi(2)).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 5e-3, "norm {norm}");
    // Keys decode, in Morton order, across shards.
    let keys: Vec<u64> = volume.voxels().map(|(_, _, k)| k.encode()).collect();
    assert!(keys.windows(2).all(|w| w[0] < w[1]));
}

#[test]
fn columns_are_read_in_place_from_the_mapping() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 16);
    let volume = Volume::open(&dir.path().join("s")).unwrap();
    let shard = &volume.shards()[0];
    for ptr in [
        shard.keys().as_ptr() as usize,
        shard.features().as_f16().unwrap().as_ptr() as usize,
        shard.weight().as_ptr() as usize,
    ] {
        assert_eq!(
            ptr % ALIGN as usize,
            0,
            "column is 64-byte aligned in memory"
        );
    }
    // The feature slice lies inside the mapping: its address is within mapped_bytes of the keys'.
    let base = shard.keys().as_ptr() as usize;
    let feat = shard.features().as_f16().unwrap().as_ptr() as usize;
    assert!(feat > base && feat < base + shard.mapped_bytes());
}

#[test]
fn bad_magic_is_a_typed_error_naming_the_file() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    let path = shard_path(dir.path(), "s", 1);
    flip_byte(&path, 0);
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    assert!(matches!(err, VolumeError::BadMagic { .. }), "{err}");
    assert!(err.to_string().contains("shard-00001.lsv"), "{err}");
    assert!(err.is_corruption());
}

#[test]
fn truncated_shard_is_reported_with_sizes() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    let path = shard_path(dir.path(), "s", 0);
    let len = fs::metadata(&path).unwrap().len();
    fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(len - 1000)
        .unwrap();
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    assert!(matches!(err, VolumeError::Truncated { .. }), "{err}");
    assert!(
        err.to_string().contains("shard-00000.lsv") && err.to_string().contains("truncated"),
        "{err}"
    );
    // Cut into the header itself too.
    fs::OpenOptions::new()
        .write(true)
        .open(&path)
        .unwrap()
        .set_len(20)
        .unwrap();
    assert!(matches!(
        Volume::open(&dir.path().join("s")).unwrap_err(),
        VolumeError::Truncated { .. }
    ));
}

#[test]
fn flipped_feature_byte_is_a_checksum_mismatch_naming_the_column() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    let path = shard_path(dir.path(), "s", 2);
    let len = fs::metadata(&path).unwrap().len();
    // The feature column is the second largest; the weight column sits after it, so a byte
    // at 70% of the file lands in the features.
    flip_byte(&path, len * 7 / 10);
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    match &err {
        VolumeError::ChecksumMismatch { what, .. } => assert_eq!(what, "column feature"),
        other => panic!("expected checksum mismatch, got {other}"),
    }
    assert!(err.to_string().contains("shard-00002.lsv"));
}

#[test]
fn flipped_header_byte_is_a_header_checksum_mismatch() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    let path = shard_path(dir.path(), "s", 0);
    flip_byte(&path, 16); // voxel count
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    assert!(
        matches!(&err, VolumeError::ChecksumMismatch { what, .. } if what == "header"),
        "{err}"
    );
}

#[test]
fn shard_from_another_write_disagrees_with_the_manifest() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "a", 8);
    write_random_volume(dir.path(), "b", 5_000, 8, 2_000, 99).unwrap();
    fs::copy(
        shard_path(dir.path(), "b", 0),
        shard_path(dir.path(), "a", 0),
    )
    .unwrap();
    let err = Volume::open(&dir.path().join("a")).unwrap_err();
    assert!(matches!(err, VolumeError::ManifestMismatch { .. }), "{err}");
    assert!(err.to_string().contains("shard-00000.lsv"), "{err}");
}

#[test]
fn manifest_that_lies_about_counts_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    let path = dir.path().join("s").join(MANIFEST_FILE);
    let mut manifest: serde_json::Value =
        serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    manifest["shards"][0]["voxel_count"] = 1999.into();
    manifest["voxel_count"] = 4999.into();
    fs::write(&path, serde_json::to_vec(&manifest).unwrap()).unwrap();
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    assert!(matches!(err, VolumeError::ManifestMismatch { .. }), "{err}");

    fs::write(&path, b"{ not json").unwrap();
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    assert!(matches!(err, VolumeError::InvalidManifest { .. }), "{err}");
    assert!(err.to_string().contains("manifest.json"));
}

#[test]
fn a_base_level_is_kept_clamped_read_back_and_checked() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    let m = Volume::open(&dir.path().join("s"))
        .unwrap()
        .manifest()
        .clone();
    assert_eq!(
        (m.base_level, m.base_level()),
        (None, m.max_level),
        "absent: the deepest"
    );
    // Written: clamped into the levels the shards hold; read back as written.
    let mut writer = VolumeWriter::create(
        dir.path(),
        VolumeSpec {
            base_level: Some(9),
            ..unit_spec("b", None)
        },
        false,
    )
    .unwrap();
    let keys = [
        VoxelKey::new(2, 1, 1, 1).unwrap().encode(),
        VoxelKey::new(4, 15, 15, 15).unwrap().encode(),
    ];
    let feature = [f16::ONE; 4];
    writer
        .write_shard(&ShardColumns {
            keys: &keys,
            geometry: &[0.0; 2],
            colour: &[[0; 4]; 2],
            feature: FeatureRows::f16(2, &feature).unwrap(),
            weight: &[1.0; 2],
            radiance: None,
        })
        .unwrap();
    let written = writer.finish().unwrap();
    assert_eq!((written.min_level, written.max_level), (2, 4));
    assert_eq!(written.base_level, Some(written.max_level));
    let read = Volume::open(&dir.path().join("b")).unwrap();
    assert_eq!(read.manifest().base_level(), 4);
    // A manifest whose base level lies below its deepest level is refused.
    let path = dir.path().join("b").join(MANIFEST_FILE);
    let mut json: serde_json::Value = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    json["base_level"] = (written.max_level + 1).into();
    fs::write(&path, serde_json::to_vec(&json).unwrap()).unwrap();
    let err = Volume::open(&dir.path().join("b")).unwrap_err();
    assert!(err.to_string().contains("base_level"), "{err}");
}

#[test]
fn missing_shard_is_an_io_error_naming_it() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 8);
    fs::remove_file(shard_path(dir.path(), "s", 1)).unwrap();
    let err = Volume::open(&dir.path().join("s")).unwrap_err();
    assert!(
        matches!(err, VolumeError::Io { .. }) && err.to_string().contains("shard-00001.lsv"),
        "{err}"
    );
}

#[test]
fn writer_rejects_unsorted_keys_and_ragged_columns_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let spec = unit_spec("w", None);
    let key = |i| VoxelKey::new(3, i, 0, 0).unwrap().encode();
    let feature = [f16::ONE; 4];
    {
        let mut writer = VolumeWriter::create(dir.path(), spec.clone(), false).unwrap();
        let unsorted = ShardColumns {
            keys: &[key(2), key(1)],
            geometry: &[0.0; 2],
            colour: &[[0; 4]; 2],
            feature: FeatureRows::F16 {
                dim: 2,
                values: &feature,
            },
            weight: &[1.0; 2],
            radiance: None,
        };
        assert!(matches!(
            writer.write_shard(&unsorted),
            Err(VolumeError::InvalidInput(_))
        ));
        let ragged = ShardColumns {
            keys: &[key(1), key(2)],
            geometry: &[0.0; 1],
            colour: &[[0; 4]; 2],
            feature: FeatureRows::F16 {
                dim: 2,
                values: &feature,
            },
            weight: &[1.0; 2],
            radiance: None,
        };
        assert!(matches!(
            writer.write_shard(&ragged),
            Err(VolumeError::InvalidInput(_))
        ));
    }
    // The dropped writer removed its staging directory and published nothing.
    assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
    assert!(matches!(
        VolumeWriter::create(
            dir.path(),
            VolumeSpec {
                scene_id: "../evil".into(),
                ..spec
            },
            false
        ),
        Err(VolumeError::InvalidInput(_))
    ));
}

#[test]
fn replacing_a_volume_swaps_it_whole_and_refuses_without_replace() {
    let dir = tempfile::tempdir().unwrap();
    write_random_volume(dir.path(), "s", 3_000, 8, 1_000, 1).unwrap();
    write_random_volume(dir.path(), "s", 1_500, 4, 1_000, 2).unwrap();
    let volume = Volume::open(&dir.path().join("s")).unwrap();
    assert_eq!(
        (
            volume.voxel_count(),
            volume.feature_dim(),
            volume.shards().len()
        ),
        (1_500, 4, 2)
    );
    let names: Vec<_> = fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(
        names,
        vec![std::ffi::OsString::from("s")],
        "no staging leftovers"
    );
    let spec = VolumeSpec {
        feature_dim: 4,
        ..unit_spec("s", None)
    };
    assert!(matches!(
        VolumeWriter::create(dir.path(), spec, false),
        Err(VolumeError::AlreadyExists { .. })
    ));
}

#[test]
fn pack_and_unpack_round_trip_and_reject_corrupt_archives() {
    let dir = tempfile::tempdir().unwrap();
    write_small(dir.path(), "s", 16);
    let archive = dir.path().join(format!("s{PACKED_EXTENSION}"));
    let packed = pack(&dir.path().join("s"), &archive, 3).unwrap();
    assert!(packed > 0);
    let dest = tempfile::tempdir().unwrap();
    let out = unpack(&archive, dest.path(), false, None).unwrap();
    assert_eq!(out, dest.path().join("s"));
    let (a, b) = (
        Volume::open(&dir.path().join("s")).unwrap(),
        Volume::open(&out).unwrap(),
    );
    assert_eq!(a.manifest(), b.manifest());
    for (x, y) in a.shards().iter().zip(b.shards()) {
        assert_eq!(x.features(), y.features());
    }
    // Unpacking again without replace refuses and leaves the existing copy alone.
    assert!(matches!(
        unpack(&archive, dest.path(), false, None),
        Err(VolumeError::AlreadyExists { .. })
    ));
    // A damaged archive never publishes.
    let mut bytes = fs::read(&archive).unwrap();
    let mid = bytes.len() / 2;
    bytes.truncate(mid);
    let broken = dir.path().join("broken.lesv.tar.zst");
    fs::write(&broken, bytes).unwrap();
    let dest2 = tempfile::tempdir().unwrap();
    assert!(unpack(&broken, dest2.path(), false, None).is_err());
    assert_eq!(
        fs::read_dir(dest2.path()).unwrap().count(),
        0,
        "nothing published, no staging left"
    );
}

#[test]
fn int8_volumes_round_trip_within_a_code_step_and_record_their_encoding() {
    let dir = tempfile::tempdir().unwrap();
    let f16_manifest = write_random_volume(dir.path(), "a", 3000, 24, 1000, 9).unwrap();
    let int8_manifest =
        write_random_volume_as(dir.path(), "b", 3000, 24, 1000, 9, FeatureEncoding::Int8).unwrap();
    assert_eq!(f16_manifest.feature_encoding, FeatureEncoding::F16);
    assert_eq!(int8_manifest.feature_encoding, FeatureEncoding::Int8);
    let (a, b) = (
        Volume::open(&dir.path().join("a")).unwrap(),
        Volume::open(&dir.path().join("b")).unwrap(),
    );
    // Same seed, same voxels; int8 files are smaller (D + 4 bytes of features, not 2D).
    let bytes = |v: &Volume| v.shards().iter().map(|s| s.mapped_bytes()).sum::<usize>();
    assert!(bytes(&b) < bytes(&a));
    for (sa, sb) in a.shards().iter().zip(b.shards()) {
        assert_eq!(sa.keys(), sb.keys());
        assert_eq!(sb.feature_encoding(), FeatureEncoding::Int8);
        for v in [0, 17, sa.len() - 1] {
            let (x, y) = (sa.feature(v), sb.feature(v));
            let step = x.iter().fold(0f32, |m, v| m.max(v.abs())) / 127.0;
            for (p, q) in x.iter().zip(&y) {
                assert!((p - q).abs() <= step * 0.5 + 1e-3, "{p} vs {q}");
            }
        }
    }
    // A manifest that disagrees with its shards' encoding is caught on open.
    let path = dir.path().join("b").join(MANIFEST_FILE);
    let text = fs::read_to_string(&path).unwrap();
    assert!(text.contains("\"feature_encoding\": \"int8\""));
    fs::write(&path, text.replace("\"int8\"", "\"f16\"")).unwrap();
    let err = Volume::open(&dir.path().join("b")).unwrap_err();
    assert!(
        matches!(err, VolumeError::ManifestMismatch { .. }) && err.to_string().contains("int8"),
        "{err}"
    );
    // Old manifests without the field read as f16.
    let path = dir.path().join("a").join(MANIFEST_FILE);
    let text = fs::read_to_string(&path).unwrap();
    fs::write(&path, text.replace("\"feature_encoding\": \"f16\",", "")).unwrap();
    assert_eq!(
        Volume::open(&dir.path().join("a"))
            .unwrap()
            .manifest()
            .feature_encoding,
        FeatureEncoding::F16
    );
}

/// The in-memory store writes the bytes the local one does, reads them back through the
/// same checks, and publishes atomically; a damaged file is caught as on disk.
#[test]
fn an_in_memory_directory_holds_the_same_volume_as_a_local_one() {
    let local = tempfile::tempdir().unwrap();
    let ram = std::sync::Arc::new(RamDirectory::new());
    let root = Path::new("/mem/scenes");
    for encoding in [FeatureEncoding::F16, FeatureEncoding::Int8] {
        let id = format!("v-{encoding}");
        write_random_volume_as(local.path(), &id, 3000, 24, 1000, 5, encoding).unwrap();
        write_random_volume_in(ram.clone(), root, &id, 3000, 24, 1000, 5, encoding).unwrap();
        let on_disk = Volume::open(&local.path().join(&id)).unwrap();
        let in_memory = Volume::open_in(&*ram, &root.join(&id), true).unwrap();
        assert_eq!(in_memory.shards().len(), 3);
        for (a, b) in on_disk.shards().iter().zip(in_memory.shards()) {
            let name = a.path().file_name().unwrap();
            let disk_bytes = fs::read(a.path()).unwrap();
            assert_eq!(
                disk_bytes,
                ram.read(&root.join(&id).join(name)).unwrap(),
                "{id}/{name:?}"
            );
            assert_eq!(a.keys(), b.keys());
            assert_eq!(a.features().len(), b.features().len());
        }
    }
    // Nothing of the writers' staging is left, and only the two volumes are there.
    let files = ram.files();
    assert!(
        files
            .iter()
            .all(|f| !f.to_string_lossy().contains(".staging")),
        "{files:?}"
    );
    assert_eq!(files.len(), 2 * 4, "{files:?}");
    // Replacing swaps the volume whole; without replace it is refused.
    let id = "v-f16";
    let spec = |seed: u64| VolumeSpec {
        scene_id: id.into(),
        feature_dim: 24,
        feature_encoding: FeatureEncoding::F16,
        embedding_space: "random".into(),
        root: RootCube {
            origin: glam::DVec3::ZERO,
            root_size: 1.0,
        },
        provenance: serde_json::json!({ "seed": seed }),
        radiance_sh_degree: None,
        base_level: None,
    };
    assert!(matches!(
        VolumeWriter::create_in(ram.clone(), root, spec(1), false),
        Err(VolumeError::AlreadyExists { .. })
    ));
    write_random_volume_in(
        ram.clone(),
        root,
        id,
        500,
        24,
        1000,
        9,
        FeatureEncoding::F16,
    )
    .unwrap();
    let replaced = Volume::open_in(&*ram, &root.join(id), true).unwrap();
    assert_eq!((replaced.shards().len(), replaced.voxel_count()), (1, 500));
    // A flipped feature byte is a checksum mismatch, as on disk.
    let shard = root.join(id).join("shard-00000.lsv");
    let mut bytes = ram.read(&shard).unwrap();
    let last = bytes.len() - 100;
    bytes[last] ^= 0x40;
    ram.put(&shard, bytes);
    let err = Volume::open_in(&*ram, &root.join(id), true).unwrap_err();
    assert!(matches!(err, VolumeError::ChecksumMismatch { .. }), "{err}");
}

/// A store whose files fail to become durable when their names contain `fail`: the
/// in-memory store otherwise, its syncs run on the writer's sync threads.
#[derive(Debug)]
struct FailingSyncs {
    inner: RamDirectory,
    fail: &'static str,
}

impl Directory for FailingSyncs {
    fn open(&self, path: &Path) -> std::io::Result<Box<dyn FileBytes>> {
        self.inner.open(path)
    }
    fn write(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn std::io::Write) -> std::io::Result<()>,
    ) -> std::io::Result<u64> {
        crate::directory::synced(self.write_unsynced(path, fill))
    }
    fn write_unsynced(
        &self,
        path: &Path,
        fill: &mut dyn FnMut(&mut dyn std::io::Write) -> std::io::Result<()>,
    ) -> std::io::Result<(u64, PendingSync)> {
        let len = self.inner.write(path, fill)?;
        let fails = path.to_string_lossy().contains(self.fail);
        let sync: PendingSync = Box::new(move || {
            // Later than the writer's next steps, as a disk's flush would be.
            std::thread::sleep(std::time::Duration::from_millis(20));
            if fails {
                Err(std::io::Error::other("the disk refused the flush"))
            } else {
                Ok(())
            }
        });
        Ok((len, sync))
    }
    fn exists(&self, path: &Path) -> bool {
        self.inner.exists(path)
    }
    fn create_dir_all(&self, path: &Path) -> std::io::Result<()> {
        self.inner.create_dir_all(path)
    }
    fn create_dir(&self, path: &Path) -> std::io::Result<()> {
        self.inner.create_dir(path)
    }
    fn remove_dir_all(&self, path: &Path) -> std::io::Result<()> {
        self.inner.remove_dir_all(path)
    }
    fn publish(&self, staging: &Path, target: &Path, replace: bool) -> Result<()> {
        self.inner.publish(staging, target, replace)
    }
}

/// Shards and the mesh are synced on threads of their own while the writer goes on; a
/// sync that fails, shard or mesh, fails `finish` with the file's name and nothing is
/// published. When every sync succeeds the volume is published whole.
#[test]
fn a_file_that_fails_to_sync_fails_the_publish_and_publishes_nothing() {
    let root = Path::new("/mem/scenes");
    for fail in ["shard-00001", "mesh", "none"] {
        let store = std::sync::Arc::new(FailingSyncs {
            inner: RamDirectory::new(),
            fail,
        });
        let directory: std::sync::Arc<dyn Directory> = store.clone();
        let mut spec = unit_spec("synced", None);
        spec.feature_dim = 2;
        let mut writer = VolumeWriter::create_in(directory, root, spec, false).unwrap();
        for s in 0..3u32 {
            let keys: Vec<u64> = (0..4)
                .map(|i| {
                    VoxelKey {
                        level: 4,
                        i: s * 4 + i,
                        j: 0,
                        k: 0,
                    }
                    .encode()
                })
                .collect();
            let features: Vec<f16> = (0..8).map(|i| f16::from_f32(i as f32 / 8.0)).collect();
            writer
                .write_shard(&ShardColumns {
                    radiance: None,
                    keys: &keys,
                    geometry: &[0.0; 4],
                    colour: &[[1, 2, 3, 255]; 4],
                    feature: FeatureRows::F16 {
                        dim: 2,
                        values: &features,
                    },
                    weight: &[1.0; 4],
                })
                .unwrap();
        }
        writer
            .write_mesh(&[[0.0; 3], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], &[[0, 1, 2]])
            .unwrap();
        let published = writer.finish();
        let target = root.join("synced");
        if fail == "none" {
            let manifest = published.unwrap();
            assert_eq!((manifest.shards.len(), manifest.voxel_count), (3, 12));
            let volume = Volume::open_in(&*store, &target, true).unwrap();
            assert_eq!(volume.voxel_count(), 12);
            continue;
        }
        let err = published.unwrap_err();
        assert!(
            matches!(&err, VolumeError::Io { path, .. } if path.to_string_lossy().contains(fail)),
            "{fail}: {err}"
        );
        assert!(!store.exists(&target), "{fail}: a volume was published");
    }
}

/// A two-voxel volume with radiance columns of SH degree 1, written through the writer.
fn write_with_radiance(
    root: &Path,
    degree: Option<usize>,
    shard_coefficients: Option<usize>,
) -> Result<Manifest> {
    let spec = unit_spec("lit", degree);
    let keys = [
        VoxelKey::new(3, 1, 0, 0).unwrap().encode(),
        VoxelKey::new(3, 2, 0, 0).unwrap().encode(),
    ];
    let feature = [f16::ONE; 4];
    let density = [[1.5f32; 8], [-2.0; 8]];
    let sh: Vec<f16> = (0..2 * 3 * 16)
        .map(|i| f16::from_f32(i as f32 * 0.25))
        .collect();
    let mut writer = VolumeWriter::create(root, spec, true)?;
    writer.write_shard(&ShardColumns {
        keys: &keys,
        geometry: &[0.0; 2],
        colour: &[[0; 4]; 2],
        feature: FeatureRows::F16 {
            dim: 2,
            values: &feature,
        },
        weight: &[1.0; 2],
        radiance: shard_coefficients.map(|coefficients| RadianceRows {
            coefficients,
            density: &density,
            sh: &sh[..2 * 3 * coefficients],
        }),
    })?;
    writer.finish()
}

#[test]
fn radiance_columns_round_trip_and_version_1_volumes_still_read() {
    let dir = tempfile::tempdir().unwrap();
    let manifest = write_with_radiance(dir.path(), Some(1), Some(4)).unwrap();
    assert_eq!(
        (manifest.format_version, manifest.radiance),
        (2, Some(RadianceInfo { sh_degree: 1 }))
    );
    let volume = Volume::open(&dir.path().join("lit")).unwrap();
    let rows = volume.shards()[0].radiance().unwrap();
    assert_eq!(rows.coefficients, 4);
    assert_eq!(rows.density, &[[1.5f32; 8], [-2.0; 8]]);
    // Voxel 1's coefficients start after voxel 0's 12 values.
    assert_eq!(rows.coefficients_of(1)[0], [3.0, 3.25, 3.5]);

    // A shard that disagrees with the volume's radiance is refused by the writer.
    for (degree, coefficients) in [(Some(1), None), (None, Some(4)), (Some(1), Some(9))] {
        let other = tempfile::tempdir().unwrap();
        let err = write_with_radiance(other.path(), degree, coefficients).unwrap_err();
        assert!(matches!(err, VolumeError::InvalidInput(_)), "{err}");
        assert_eq!(fs::read_dir(other.path()).unwrap().count(), 0);
    }

    // A manifest that claims no radiance while the shards hold it: a mismatch, named.
    let path = dir.path().join("lit").join(MANIFEST_FILE);
    let mut json: serde_json::Value = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    json.as_object_mut().unwrap().remove("radiance");
    fs::write(&path, json.to_string()).unwrap();
    let err = Volume::open(&dir.path().join("lit")).unwrap_err();
    assert!(matches!(err, VolumeError::ManifestMismatch { .. }), "{err}");
    // Radiance in a version-1 manifest cannot be.
    json["radiance"] = serde_json::json!({ "sh_degree": 1 });
    json["format_version"] = 1.into();
    fs::write(&path, json.to_string()).unwrap();
    let err = Volume::open(&dir.path().join("lit")).unwrap_err();
    assert!(matches!(err, VolumeError::InvalidManifest { .. }), "{err}");

    // A version-1 volume (no radiance; its shards' reserved header word 0) reads as before.
    let old = tempfile::tempdir().unwrap();
    write_small(old.path(), "old", 8);
    let path = old.path().join("old").join(MANIFEST_FILE);
    let mut json: serde_json::Value = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    json["format_version"] = 1.into();
    fs::write(&path, json.to_string()).unwrap();
    let volume = Volume::open_with(&old.path().join("old"), true).unwrap();
    assert_eq!(volume.manifest().format_version, 1);
    assert!(volume.shards().iter().all(|s| s.radiance().is_none()));
    // A version from the future is refused with the versions this build reads.
    json["format_version"] = 3.into();
    fs::write(&path, json.to_string()).unwrap();
    let err = Volume::open(&old.path().join("old"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("versions 1 to 2"), "{err}");
}

/// A two-voxel volume that keeps a one-triangle mesh.
fn write_with_mesh(root: &Path, id: &str) -> Manifest {
    let keys = [
        VoxelKey::new(3, 1, 0, 0).unwrap().encode(),
        VoxelKey::new(3, 2, 0, 0).unwrap().encode(),
    ];
    let mut writer = VolumeWriter::create(root, unit_spec(id, None), true).unwrap();
    writer
        .write_shard(&ShardColumns {
            keys: &keys,
            geometry: &[0.0; 2],
            colour: &[[9; 4]; 2],
            feature: FeatureRows::F16 {
                dim: 2,
                values: &[f16::ONE; 4],
            },
            weight: &[1.0; 2],
            radiance: None,
        })
        .unwrap();
    // Out-of-range indices and non-finite positions are refused, leaving the volume whole.
    assert!(writer.write_mesh(&[[0.0; 3]], &[[0, 1, 0]]).is_err());
    assert!(writer.write_mesh(&[[f32::NAN, 0.0, 0.0]], &[]).is_err());
    writer.write_mesh(&MESH.0, &MESH.1).unwrap();
    writer.finish().unwrap()
}

const MESH: ([[f32; 3]; 3], [[u32; 3]; 1]) = (
    [[0.1, 0.2, 0.3], [0.4, 0.2, 0.3], [0.1, 0.6, 0.3]],
    [[0, 1, 2]],
);

#[test]
fn a_stored_mesh_round_trips_is_checked_and_travels_with_the_volume() {
    let tmp = tempfile::tempdir().unwrap();
    let manifest = write_with_mesh(tmp.path(), "m");
    let entry = manifest.mesh.clone().unwrap();
    assert_eq!(
        (entry.file.as_str(), entry.vertices, entry.triangles),
        (MESH_FILE, 3, 1)
    );
    let dir = tmp.path().join("m");
    let volume = Volume::open(&dir).unwrap();
    let mesh = volume.mesh().unwrap().unwrap();
    assert_eq!(
        (mesh.vertices, mesh.triangles),
        (MESH.0.to_vec(), MESH.1.to_vec())
    );

    // Packed and unpacked, the mesh comes along.
    let archive = tmp.path().join("m.lesv.tar.zst");
    pack(&dir, &archive, 3).unwrap();
    let other = tmp.path().join("other");
    let unpacked = unpack(&archive, &other, false, Some("m")).unwrap();
    let again = Volume::open(&unpacked).unwrap().mesh().unwrap().unwrap();
    assert_eq!(again.triangles, MESH.1.to_vec());

    // Recolouring keeps it; removing a voxel drops it.
    let (recoloured, _) = write_edited(
        &volume,
        tmp.path(),
        "m-red",
        serde_json::Value::Null,
        |_| VoxelEdit::Recolour([255, 0, 0]),
    )
    .unwrap();
    assert_eq!(recoloured.mesh, manifest.mesh);
    let (cut, counts) = write_edited(&volume, tmp.path(), "m-cut", serde_json::Value::Null, |v| {
        if v == 0 {
            VoxelEdit::Remove
        } else {
            VoxelEdit::Keep
        }
    })
    .unwrap();
    assert_eq!(counts.removed, 1);
    assert!(cut.mesh.is_none() && !tmp.path().join("m-cut").join(MESH_FILE).exists());

    // A changed byte is a checksum mismatch naming the mesh; a cut file a size mismatch.
    let mesh_path = dir.join(MESH_FILE);
    let len = fs::metadata(&mesh_path).unwrap().len();
    flip_byte(&mesh_path, len - 2);
    match Volume::open(&dir) {
        Err(VolumeError::ChecksumMismatch { what, .. }) => assert_eq!(what, "mesh"),
        other => panic!(
            "expected a mesh checksum mismatch, got {:?}",
            other.map(|_| ())
        ),
    }
    let unverified = Volume::open_with(&dir, false).unwrap();
    assert!(matches!(
        unverified.mesh(),
        Err(VolumeError::ChecksumMismatch { .. })
    ));
    let bytes = fs::read(&mesh_path).unwrap();
    fs::write(&mesh_path, &bytes[..bytes.len() - 5]).unwrap();
    assert!(matches!(
        Volume::open(&dir),
        Err(VolumeError::ManifestMismatch { .. })
    ));
}

#[test]
fn a_manifest_whose_mesh_name_escapes_or_repeats_is_invalid() {
    let tmp = tempfile::tempdir().unwrap();
    write_with_mesh(tmp.path(), "m");
    let path = tmp.path().join("m").join(MANIFEST_FILE);
    let original = fs::read_to_string(&path).unwrap();
    for name in ["../mesh.ply", "shard-00000.lsv", ".hidden", "manifest.json"] {
        fs::write(
            &path,
            original.replace("\"mesh.ply\"", &format!("{name:?}")),
        )
        .unwrap();
        assert!(
            matches!(
                Manifest::read(&tmp.path().join("m")),
                Err(VolumeError::InvalidManifest { .. })
            ),
            "a mesh named {name:?} was accepted"
        );
    }
}
