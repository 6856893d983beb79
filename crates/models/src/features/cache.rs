//! Feature extraction for a scene's image-only frames, cached on disk beside the scene.
//!
//! A frame's map goes to `SCENE_DIR/.lesv-features/<key>/<frame>-<image crc>.npy` (f16,
//! `(h, w, D)`), where `<key>` names the tower (its graph and description) and the
//! extraction options: a re-run with the same tower, options and images reads the files
//! instead of running the model, and any change is a new file. Files are written to a
//! temporary name and renamed, so a killed extraction leaves no half file behind. When the
//! scene directory is read-only the cache goes under the fallback directory (the server's
//! `DATA_DIR/feature-cache`).
//!
//! Frames are extracted one at a time, so memory does not grow with the frame count.

use std::path::{Path, PathBuf};
use std::time::Instant;

use half::f16;
use serde::Serialize;

use super::{ExtractOptions, ExtractTimes, FeatureError, ImageTower};
use lesv_scene::{Scene, npy};

/// Name of the cache directory inside a scene directory.
pub const CACHE_DIR: &str = ".lesv-features";

/// What [`extract_scene`] did.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ExtractionReport {
    /// Frames whose features were computed now.
    pub extracted: usize,
    /// Frames whose features came from the cache.
    pub cached: usize,
    /// Frames that came with their own feature files (untouched).
    pub given: usize,
    pub cache_dir: PathBuf,
    pub embedding_space: String,
    pub seconds: f64,
    /// Summed over the extracted frames.
    pub times: ExtractTimes,
    /// Reading and decoding images (and hashing them for the cache), seconds.
    pub decode_seconds: f64,
    /// Writing the f16 maps, seconds.
    pub write_seconds: f64,
    /// Output map size of the last extracted or cached frame, `[h, w]`.
    pub map_size: [usize; 2],
    /// Whether the tower's graph has SCRA (from image_tower.json).
    pub scra: bool,
}

/// Whether any frame of `scene` has no feature file (so fusing it needs an image tower).
pub fn needs_extraction(scene: &Scene) -> bool {
    scene.frames.iter().any(|f| f.feature_path.is_none())
}

/// `scene` with a feature file for every frame: frames without one get the tower's
/// features, from the cache or computed now. `progress(done, total)` runs after each
/// frame; `cancelled()` is checked between frames.
pub fn extract_scene(
    scene: &Scene,
    tower: &ImageTower,
    options: &ExtractOptions,
    fallback_root: Option<&Path>,
    progress: &dyn Fn(usize, usize),
    cancelled: &dyn Fn() -> bool,
) -> Result<(Scene, ExtractionReport), FeatureError> {
    let started = Instant::now();
    if let Some(space) = &scene.embedding_space
        && scene.frames.iter().any(|f| f.feature_path.is_some())
        && space != tower.embedding_space()
    {
        return Err(FeatureError::InvalidInput(format!(
            "the scene's own feature files are in embedding space {space:?}, the image tower's in {:?}; \
             give every frame features of one space (or none, to extract them all)",
            tower.embedding_space()
        )));
    }
    let key = cache_key(tower, options);
    let access = scene
        .frames
        .first()
        .map(|f| f.access.clone())
        .unwrap_or_default();
    let cache_dir = open_cache_dir(&scene.dir, &access, &key, fallback_root, tower, options)?;
    let todo: Vec<usize> = (0..scene.frames.len())
        .filter(|&i| scene.frames[i].feature_path.is_none())
        .collect();
    let mut out = scene.clone();
    let mut report = ExtractionReport {
        given: scene.frames.len() - todo.len(),
        cache_dir: cache_dir.clone(),
        embedding_space: tower.embedding_space().into(),
        scra: tower.spec().scra,
        ..Default::default()
    };
    for (done, &index) in todo.iter().enumerate() {
        if cancelled() {
            return Err(FeatureError::Cancelled);
        }
        let frame = &scene.frames[index];
        let decode_started = Instant::now();
        let bytes = frame
            .access
            .read(&frame.image_path)
            .map_err(|e| FeatureError::Scene(frame.error(e.to_string())))?;
        let path = cache_dir.join(format!("{index:05}-{:08x}.npy", crc32fast::hash(&bytes)));
        drop(bytes);
        if cached_map_is_whole(&path, tower.embedding_dim()) {
            report.cached += 1;
            report.decode_seconds += decode_started.elapsed().as_secs_f64();
        } else {
            let image = frame.load_rgb()?;
            report.decode_seconds += decode_started.elapsed().as_secs_f64();
            let (map, times) = tower.extract(&image, options).map_err(|e| match e {
                FeatureError::InvalidInput(m) | FeatureError::Inference(m) => {
                    FeatureError::Scene(frame.error(format!("feature extraction: {m}")))
                }
                other => other,
            })?;
            report.times.add(&times);
            report.map_size = [map.height, map.width];
            let write_started = Instant::now();
            // The slice conversion uses F16C when the CPU has it (run-time detection).
            let mut half = vec![f16::ZERO; map.data.len()];
            half::slice::HalfFloatSliceExt::convert_from_f32_slice(&mut half[..], &map.data);
            let partial = cache_dir.join(format!(".{index:05}-{}.partial", std::process::id()));
            // Never write through something already there (a planted symlink).
            let _ = std::fs::remove_file(&partial);
            npy::write_f16(&partial, &[map.height, map.width, map.dim], &half)?;
            std::fs::rename(&partial, &path)
                .map_err(|e| FeatureError::Scene(lesv_scene::SceneError::io(&path, e)))?;
            report.write_seconds += write_started.elapsed().as_secs_f64();
            report.extracted += 1;
        }
        out.frames[index].feature_path = Some(path);
        progress(done + 1, todo.len());
    }
    if !todo.is_empty() {
        out.embedding_space = Some(tower.embedding_space().into());
    }
    report.seconds = started.elapsed().as_secs_f64();
    Ok((out, report))
}

/// Whether a cached map is there and whole: an f16 `(h, w, D)` header and exactly the
/// data it announces (our writer aligns the data to 64 bytes). Anything else, e.g. a file
/// cut short by a full disk, is computed again.
fn cached_map_is_whole(path: &Path, dim: usize) -> bool {
    let Ok(meta) = std::fs::metadata(path) else {
        return false;
    };
    let whole = match npy::header(path) {
        Ok((shape, dtype)) if dtype == "f2" && shape.len() == 3 && shape[2] == dim => {
            let data = (shape.iter().product::<usize>() * 2) as u64;
            meta.len() >= data + 10 && (meta.len() - data).is_multiple_of(64)
        }
        _ => false,
    };
    if !whole {
        tracing::warn!(file = %path.display(), "cached feature map is damaged; extracting it again");
    }
    whole
}

/// `<space>-<crc of tower fingerprint and options>`, safe as a file name.
fn cache_key(tower: &ImageTower, options: &ExtractOptions) -> String {
    let options_json = serde_json::to_string(options).expect("serialisable");
    let crc = crc32fast::hash(format!("{}|{options_json}", tower.fingerprint()).as_bytes());
    let space: String = tower
        .embedding_space()
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .take(64)
        .collect();
    format!("{space}-{crc:08x}")
}

/// Creates the cache directory beside the scene, or under `fallback_root` when the scene
/// directory cannot be written, with a `cache.json` saying what made its files.
fn open_cache_dir(
    scene_dir: &Path,
    access: &lesv_scene::Access,
    key: &str,
    fallback_root: Option<&Path>,
    tower: &ImageTower,
    options: &ExtractOptions,
) -> Result<PathBuf, FeatureError> {
    let describe = serde_json::json!({
        "image_tower": tower.dir().display().to_string(),
        "fingerprint": tower.fingerprint(),
        "embedding_space": tower.embedding_space(),
        "options": options,
    });
    // A confined job (its frames' access) must not write through a symlink out of its
    // root: the deepest existing part of the directory must resolve inside, before and
    // after it is created.
    let inside = |dir: &Path| -> bool {
        let mut at = Some(dir);
        while let Some(p) = at {
            if let Ok(real) = p.canonicalize() {
                return access.contains(&real);
            }
            at = p.parent();
        }
        false
    };
    let try_dir = |dir: PathBuf| -> std::io::Result<PathBuf> {
        let refuse = || std::io::Error::other("it leads outside the allowed root (a symlink?)");
        if !inside(&dir) {
            return Err(refuse());
        }
        std::fs::create_dir_all(&dir)?;
        if !inside(&dir) {
            return Err(refuse());
        }
        let note = dir.join("cache.json");
        if std::fs::symlink_metadata(&note).is_err() {
            std::fs::write(&note, serde_json::to_vec_pretty(&describe).expect("json"))?;
        }
        Ok(dir)
    };
    let beside = scene_dir.join(CACHE_DIR).join(key);
    match try_dir(beside.clone()) {
        Ok(dir) => Ok(dir),
        Err(first) => {
            let Some(root) = fallback_root else {
                return Err(FeatureError::InvalidInput(format!(
                    "cannot write the feature cache {}: {first}",
                    beside.display()
                )));
            };
            let canonical = scene_dir
                .canonicalize()
                .unwrap_or_else(|_| scene_dir.to_path_buf());
            let scene_key = crc32fast::hash(canonical.as_os_str().as_encoded_bytes());
            let other = root.join(format!("{scene_key:08x}")).join(key);
            tracing::warn!(
                scene = %scene_dir.display(), error = %first, cache = %other.display(),
                "the scene directory is not writable; caching features elsewhere"
            );
            try_dir(other.clone()).map_err(|e| {
                FeatureError::InvalidInput(format!(
                    "cannot write the feature cache {} ({first}) nor {} ({e})",
                    beside.display(),
                    other.display()
                ))
            })
        }
    }
}
