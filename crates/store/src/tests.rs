//! The store over object_store's in-memory and local-directory siblings (the S3 sibling
//! is tested against a real S3-compatible server in tests/scale_out.rs).

use super::*;
use object_store::memory::InMemory;

fn volume(root: &Path, scene: &str, seed: u64) -> PathBuf {
    lesv_volume::write_random_volume(root, scene, 3000, 8, 1000, seed).unwrap();
    root.join(scene)
}

fn memory() -> (Arc<InMemory>, ObjectVolumes) {
    let store = Arc::new(InMemory::new());
    let volumes =
        ObjectVolumes::with_store(store.clone(), "team/volumes", "memory://test").unwrap();
    (store, volumes)
}

fn shard_bytes(dir: &Path) -> Vec<u8> {
    std::fs::read(dir.join("shard-00000.lsv")).unwrap()
}

#[test]
fn upload_then_download_gives_the_same_verified_volume() {
    let tmp = tempfile::tempdir().unwrap();
    let built = volume(&tmp.path().join("built"), "room", 1);
    let (_, volumes) = memory();
    assert!(volumes.latest().unwrap().is_empty());
    let version = volumes.upload("room", &built).unwrap();
    assert!(is_version_name(&version), "{version}");
    let latest = volumes.latest().unwrap();
    assert_eq!(
        latest,
        vec![StoredVersion {
            scene: "room".into(),
            version: version.clone()
        }]
    );
    let served = tmp.path().join("served");
    let dir = volumes.download(&latest[0], &served).unwrap();
    assert_eq!(dir, served.join("room"));
    assert_eq!(local_version(&dir).as_deref(), Some(version.as_str()));
    assert_eq!(shard_bytes(&dir), shard_bytes(&built));
    let volume = Volume::open(&dir).unwrap();
    assert_eq!(volume.voxel_count(), 3000);
    // Nothing but the volume is left in the scenes root (no staging directory).
    let names: Vec<_> = std::fs::read_dir(&served)
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names, vec![std::ffi::OsString::from("room")]);
}

#[test]
fn the_newest_committed_version_wins_and_uncommitted_uploads_are_not_listed() {
    let tmp = tempfile::tempdir().unwrap();
    let first = volume(&tmp.path().join("a"), "room", 1);
    let second = volume(&tmp.path().join("b"), "room", 2);
    let (store, volumes) = memory();
    let v1 = volumes.upload("room", &first).unwrap();
    std::thread::sleep(Duration::from_millis(3));
    let v2 = volumes.upload("room", &second).unwrap();
    assert!(v2 > v1);
    assert_eq!(volumes.latest().unwrap()[0].version, v2);
    // An upload in flight (shards, no manifest yet) is newer but not served.
    std::thread::sleep(Duration::from_millis(3));
    let in_flight = new_version();
    let shard = ObjectPath::from(format!("team/volumes/room/{in_flight}/shard-00000.lsv"));
    volumes
        .wait({
            let store = store.clone();
            async move { store.put(&shard, PutPayload::from(vec![1u8; 10])).await }
        })
        .unwrap();
    assert_eq!(volumes.latest().unwrap()[0].version, v2);
    // Objects outside the layout are ignored, not misread as scenes.
    let stray = ObjectPath::from("team/volumes/README.txt");
    volumes
        .wait(async move { store.put(&stray, PutPayload::from(vec![1u8])).await })
        .unwrap();
    assert_eq!(volumes.latest().unwrap().len(), 1);
}

#[test]
fn damaged_bytes_in_the_store_never_replace_the_served_copy() {
    let tmp = tempfile::tempdir().unwrap();
    let built = volume(&tmp.path().join("built"), "room", 1);
    let (store, volumes) = memory();
    let good = volumes.upload("room", &built).unwrap();
    let served = tmp.path().join("served");
    volumes
        .download(
            &StoredVersion {
                scene: "room".into(),
                version: good.clone(),
            },
            &served,
        )
        .unwrap();

    // A newer version whose second shard has one byte flipped in its data.
    std::thread::sleep(Duration::from_millis(3));
    let bad = volumes
        .upload("room", &volume(&tmp.path().join("next"), "room", 2))
        .unwrap();
    let shard = ObjectPath::from(format!("team/volumes/room/{bad}/shard-00001.lsv"));
    let mut bytes = volumes.get(&shard).unwrap().to_vec();
    let at = bytes.len() - 100;
    bytes[at] ^= 0x40;
    volumes
        .wait({
            let store = store.clone();
            async move { store.put(&shard, PutPayload::from(bytes)).await }
        })
        .unwrap();
    let err = volumes
        .download(
            &StoredVersion {
                scene: "room".into(),
                version: bad.clone(),
            },
            &served,
        )
        .unwrap_err();
    assert!(matches!(err, StoreError::Invalid { .. }), "{err}");
    assert!(err.to_string().contains(&bad), "{err}");
    // The good copy is still what is served, and no staging directory is left.
    assert_eq!(
        local_version(&served.join("room")).as_deref(),
        Some(good.as_str())
    );
    Volume::open(&served.join("room")).unwrap();
    assert_eq!(std::fs::read_dir(&served).unwrap().count(), 1);
}

#[test]
fn a_manifest_naming_files_outside_its_version_is_refused() {
    let tmp = tempfile::tempdir().unwrap();
    let built = volume(&tmp.path().join("built"), "room", 1);
    let (store, volumes) = memory();
    let version = volumes.upload("room", &built).unwrap();
    let manifest = ObjectPath::from(format!("team/volumes/room/{version}/manifest.json"));
    let text = String::from_utf8(volumes.get(&manifest).unwrap().to_vec()).unwrap();
    let hostile = text.replace("\"shard-00000.lsv\"", "\"../../../etc/passwd\"");
    assert_ne!(text, hostile);
    volumes
        .wait(async move {
            store
                .put(&manifest, PutPayload::from(hostile.into_bytes()))
                .await
        })
        .unwrap();
    let served = tmp.path().join("served");
    let err = volumes
        .download(
            &StoredVersion {
                scene: "room".into(),
                version,
            },
            &served,
        )
        .unwrap_err();
    assert!(err.to_string().contains("plain name"), "{err}");
    assert_eq!(std::fs::read_dir(&served).unwrap().count(), 0);
}

#[test]
fn garbage_collection_keeps_the_newest_and_anything_inside_the_grace_period() {
    let tmp = tempfile::tempdir().unwrap();
    let built = volume(&tmp.path().join("built"), "room", 1);
    let other = volume(&tmp.path().join("built"), "hall", 3);
    let (store, volumes) = memory();
    let abandoned = new_version();
    let part = ObjectPath::from(format!("team/volumes/room/{abandoned}/shard-00000.lsv"));
    volumes
        .wait({
            let store = store.clone();
            async move { store.put(&part, PutPayload::from(vec![0u8; 8])).await }
        })
        .unwrap();
    std::thread::sleep(Duration::from_millis(3));
    let v1 = volumes.upload("room", &built).unwrap();
    std::thread::sleep(Duration::from_millis(3));
    let v2 = volumes.upload("room", &built).unwrap();
    let hall = volumes.upload("hall", &other).unwrap();

    // Within the grace period nothing goes.
    let kept = volumes
        .collect_garbage(None, Duration::from_secs(3600))
        .unwrap();
    assert_eq!(kept, GarbageReport::default());
    std::thread::sleep(Duration::from_millis(20));
    let report = volumes
        .collect_garbage(None, Duration::from_millis(10))
        .unwrap();
    assert_eq!((report.versions, report.incomplete), (1, 1), "{report:?}");
    let listing = volumes.list_versions(None).unwrap();
    let names: Vec<(String, Vec<String>)> = listing
        .into_iter()
        .map(|(s, v)| (s, v.into_iter().map(|e| e.name).collect()))
        .collect();
    assert_eq!(
        names,
        vec![("hall".into(), vec![hall]), ("room".into(), vec![v2])]
    );
    let _ = v1;
}

#[test]
fn a_shared_directory_is_a_store_too() {
    let tmp = tempfile::tempdir().unwrap();
    let built = volume(&tmp.path().join("built"), "room", 1);
    let url = format!("file://{}", tmp.path().join("shared").display());
    let volumes = ObjectVolumes::connect(&url, None).unwrap();
    let version = volumes.upload("room", &built).unwrap();
    assert!(
        tmp.path()
            .join("shared/room")
            .join(&version)
            .join(MANIFEST_FILE)
            .is_file()
    );
    let latest = volumes.latest().unwrap();
    let dir = volumes
        .download(&latest[0], &tmp.path().join("served"))
        .unwrap();
    assert_eq!(shard_bytes(&dir), shard_bytes(&built));
}

#[test]
fn bad_locations_say_what_is_expected() {
    for (url, expected) in [
        ("s3://", "no bucket"),
        ("gs://bucket/x", "expected s3://BUCKET/PREFIX"),
        ("file://relative/path", "absolute path"),
    ] {
        let err = ObjectVolumes::connect(url, None).unwrap_err().to_string();
        assert!(err.contains(expected), "{url}: {err}");
    }
}
