//! Tests on the tiny image tower that `scripts/setup-tools` generates, against the Python
//! onnxruntime and numpy reference outputs it computed.

use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicUsize, Ordering};

use super::*;
use lesv_scene::{Scene, npy, read_scene};
use lesv_synthetic::{self as synthetic, SyntheticOptions};

/// The generated tiny image tower and the runtime library, or a panic that says how to
/// make them (these tests must not pass vacuously).
fn tiny() -> (PathBuf, PathBuf) {
    let dir = dev_tiny_image_tower();
    let (_, runtime) = crate::text::dev_tiny_tower();
    assert!(
        dir.join(SPEC_FILE).exists() && runtime.exists(),
        "the tiny image tower or ONNX Runtime is missing ({} / {}): run scripts/setup-tools",
        dir.display(),
        runtime.display()
    );
    (dir, runtime)
}

fn tower() -> ImageTower {
    let (dir, runtime) = tiny();
    ImageTower::load(&dir, &runtime).unwrap()
}

#[derive(serde::Deserialize)]
struct Reference {
    height: usize,
    width: usize,
    image_rgb: Vec<u8>,
    tokens_shape: Vec<usize>,
    tokens: Vec<f32>,
    scga_scaling: f32,
    scga: Vec<f32>,
}

fn reference() -> Reference {
    let (dir, _) = tiny();
    serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap()).unwrap()
}

fn reference_image(r: &Reference) -> RgbImage {
    RgbImage {
        width: r.width as u32,
        height: r.height as u32,
        data: r
            .image_rgb
            .chunks_exact(3)
            .map(|p| [p[0], p[1], p[2]])
            .collect(),
    }
}

fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0.0, f32::max)
}

/// A synthetic room view: real structure (objects, edges, shading) for the seam test.
fn room_view(width: u32, height: u32) -> RgbImage {
    let options = SyntheticOptions {
        width,
        height,
        focal: 150.0 * width as f64 / 192.0,
        ..Default::default()
    };
    let layout = synthetic::layout(&options);
    let eye = glam::DVec3::new(0.3, 1.4, 1.2);
    let pose = synthetic::look_at(eye, glam::DVec3::new(-0.5, 0.6, -1.5));
    let view = synthetic::render(&layout, &pose, &options);
    RgbImage {
        width,
        height,
        data: view.rgb,
    }
}

#[test]
fn matches_python_onnxruntime_on_the_reference_image() {
    let tower = tower();
    let r = reference();
    let image = reference_image(&r);
    let pixels = tower.working_pixels(&image, r.width, r.height);
    let grids = tower.infer(&pixels, 1, r.height, r.width).unwrap();
    let grid = &grids[0];
    assert_eq!(
        [grid.width * grid.height, grid.dim],
        [r.tokens_shape[0], r.tokens_shape[1]]
    );
    let worst = max_abs_diff(&grid.data, &r.tokens);
    assert!(
        worst < 1e-4,
        "Rust vs Python onnxruntime: max |diff| {worst}"
    );
}

#[test]
fn batched_crops_equal_one_at_a_time() {
    let tower = tower();
    let image = room_view(128, 64);
    let pixels = tower.working_pixels(&image, 128, 64);
    // Two 64x64 crops side by side, as one batch and one by one.
    let crop = |x0: usize| -> Vec<f32> {
        let mut out = Vec::new();
        for c in 0..3 {
            for y in 0..64 {
                let row = &pixels[c * 128 * 64 + y * 128..];
                out.extend_from_slice(&row[x0..x0 + 64]);
            }
        }
        out
    };
    let (a, b) = (crop(0), crop(64));
    let both = tower
        .infer(&[a.clone(), b.clone()].concat(), 2, 64, 64)
        .unwrap();
    let one = tower.infer(&a, 1, 64, 64).unwrap();
    let two = tower.infer(&b, 1, 64, 64).unwrap();
    assert!(max_abs_diff(&both[0].data, &one[0].data) < 1e-5);
    assert!(max_abs_diff(&both[1].data, &two[0].data) < 1e-5);
    assert!(
        max_abs_diff(&both[0].data, &both[1].data) > 1e-2,
        "different crops, different tokens"
    );
}

#[test]
fn one_window_over_the_whole_image_is_direct_inference() {
    let tower = tower();
    let r = reference();
    let image = reference_image(&r);
    let plan = tower
        .plan(r.width, r.height, &ExtractOptions::default())
        .unwrap();
    assert_eq!(
        plan.crops.len(),
        1,
        "a 64x48 image fits one native 64x64 window"
    );
    assert!(!plan.scga, "SCGA runs only with several windows");
    let (map, times) = tower.extract(&image, &ExtractOptions::default()).unwrap();
    assert_eq!(times.windows, 1);
    assert_eq!(
        [map.height, map.width],
        [r.height, r.width],
        "capped at the image size"
    );
    // Direct inference, from the Python tokens: normalise, upsample, normalise.
    let patch = tower.spec().patch_size;
    let mut tokens = FeatureMap {
        width: r.width / patch,
        height: r.height / patch,
        dim: r.tokens_shape[1],
        data: r.tokens.clone(),
    };
    window::normalize_cells(&mut tokens);
    let mut direct = window::resample(tokens.clone(), r.width, r.height);
    window::normalize_cells(&mut direct);
    let worst = max_abs_diff(&map.data, &direct.data);
    assert!(
        worst < 1e-4,
        "one window vs direct inference: max |diff| {worst}"
    );
    // And at a lower output resolution.
    let small = ExtractOptions {
        resolution: 32,
        ..Default::default()
    };
    let (map, _) = tower.extract(&image, &small).unwrap();
    assert_eq!([map.height, map.width], [24, 32]);
    let mut direct = window::resample(tokens.clone(), 32, 24);
    window::normalize_cells(&mut direct);
    assert!(max_abs_diff(&map.data, &direct.data) < 1e-4);
}

#[test]
fn gaussian_blending_has_smaller_seams_than_uniform_averaging() {
    let tower = tower();
    let image = room_view(192, 144);
    let gaussian = ExtractOptions {
        scga: false,
        ..Default::default()
    };
    let uniform = ExtractOptions {
        uniform: true,
        ..gaussian.clone()
    };
    let plan = tower.plan(192, 144, &gaussian).unwrap();
    assert!(plan.crops.len() >= 9, "{} crops", plan.crops.len());
    let (g, _) = tower.extract(&image, &gaussian).unwrap();
    let (u, _) = tower.extract(&image, &uniform).unwrap();
    let (g_across, g_rest) = window::seam_jumps(&g, &plan.crops, plan.work_w, plan.work_h);
    let (u_across, u_rest) = window::seam_jumps(&u, &plan.crops, plan.work_w, plan.work_h);
    eprintln!(
        "seam jump (across crop borders / elsewhere): gaussian {g_across:.4} / {g_rest:.4}, uniform {u_across:.4} / {u_rest:.4}"
    );
    assert!(
        g_across < 0.9 * u_across,
        "gaussian seams {g_across} not clearly below uniform {u_across}"
    );
    // With uniform weights the borders stand out from the rest of the map.
    assert!(u_across > u_rest, "uniform {u_across} vs rest {u_rest}");
}

#[test]
fn scga_matches_the_numpy_reference() {
    let r = reference();
    let n = r.tokens_shape[0];
    let dim = r.tokens_shape[1];
    let got = scga::aggregate(&r.tokens, n, dim, r.scga_scaling);
    let worst = max_abs_diff(&got, &r.scga);
    assert!(worst < 1e-4, "SCGA vs numpy: max |diff| {worst}");
    // It changed the tokens (the reference is not the identity).
    assert!(max_abs_diff(&r.tokens, &r.scga) > 1e-2);
}

#[test]
fn scga_runs_with_several_windows_and_changes_the_map() {
    let tower = tower();
    let image = room_view(192, 144);
    let with = ExtractOptions::default();
    let without = ExtractOptions {
        scga: false,
        ..Default::default()
    };
    let (a, times) = tower.extract(&image, &with).unwrap();
    let (b, _) = tower.extract(&image, &without).unwrap();
    assert!(times.windows > 1 && times.scga > 0.0);
    assert_eq!([a.height, a.width, a.dim], [144, 192, 64]);
    assert!(a.data.iter().all(|v| v.is_finite()));
    for cell in a.data.chunks_exact(a.dim).step_by(97) {
        let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
        assert!(
            (norm - 1.0).abs() < 1e-4,
            "cells are unit vectors, found {norm}"
        );
    }
    assert!(max_abs_diff(&a.data, &b.data) > 1e-2);
}

#[test]
fn crop_positions_cover_the_image_with_the_last_flush() {
    assert_eq!(window::positions(192, 64, 40), vec![0, 40, 80, 120, 128]);
    assert_eq!(window::positions(64, 64, 40), vec![0]);
    assert_eq!(window::positions(48, 64, 40), vec![0]);
    assert_eq!(window::positions(128, 64, 64), vec![0, 64]);
    for (len, crop, stride) in [(500, 64, 48), (1296, 512, 336), (65, 64, 8)] {
        let starts = window::positions(len, crop, stride);
        let mut covered = vec![false; len];
        for s in &starts {
            covered[*s..s + crop].iter_mut().for_each(|c| *c = true);
        }
        assert!(
            covered.iter().all(|&c| c),
            "{len} {crop} {stride}: {starts:?}"
        );
        assert!(
            starts
                .windows(2)
                .all(|w| w[1] > w[0] && w[1] - w[0] <= stride)
        );
    }
}

#[test]
fn plans_follow_the_options_and_refuse_bad_ones() {
    let tower = tower();
    let plan = tower.plan(192, 144, &ExtractOptions::default()).unwrap();
    assert_eq!([plan.work_w, plan.work_h], [192, 144]);
    assert_eq!(plan.crops.len(), 5 * 3);
    assert_eq!([plan.out_w, plan.out_h], [192, 144]);
    assert!(plan.scga);
    // A size off the step is rounded up; the output keeps the image's aspect.
    let plan = tower
        .plan(
            1000,
            750,
            &ExtractOptions {
                resolution: 256,
                ..Default::default()
            },
        )
        .unwrap();
    assert_eq!([plan.work_w, plan.work_h], [1000, 752]);
    assert_eq!([plan.out_w, plan.out_h], [256, 192]);
    let bad = |options: ExtractOptions| match tower.plan(192, 144, &options) {
        Err(FeatureError::InvalidInput(m)) => m,
        other => panic!("expected InvalidInput, got {other:?}"),
    };
    assert!(
        bad(ExtractOptions {
            crop: Some([60, 64]),
            ..Default::default()
        })
        .contains("multiples")
    );
    assert!(
        bad(ExtractOptions {
            stride: Some([80, 80]),
            ..Default::default()
        })
        .contains("stride")
    );
    assert!(
        bad(ExtractOptions {
            sigma: Some(f64::NAN),
            ..Default::default()
        })
        .contains("sigma")
    );
    assert!(
        bad(ExtractOptions {
            resolution: 0,
            ..Default::default()
        })
        .contains("resolution")
    );
}

fn copy_tower(to: &Path) {
    let (dir, _) = tiny();
    std::fs::create_dir_all(to).unwrap();
    for file in [MODEL_FILE, SPEC_FILE] {
        std::fs::copy(dir.join(file), to.join(file)).unwrap();
    }
}

fn load_error(dir: &Path) -> String {
    let (_, runtime) = tiny();
    match ImageTower::load(dir, &runtime) {
        Ok(_) => panic!("{} loaded", dir.display()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn broken_model_directories_are_clear_errors() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("m");
    copy_tower(&dir);
    let spec_path = dir.join(SPEC_FILE);
    let spec: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&spec_path).unwrap()).unwrap();
    let with = |key: &str, value: serde_json::Value| {
        let mut s = spec.clone();
        s[key] = value;
        std::fs::write(&spec_path, serde_json::to_vec(&s).unwrap()).unwrap();
        load_error(&dir)
    };
    assert!(with("output", "nope".into()).contains("no output \"nope\""));
    assert!(with("input", "image".into()).contains("inputs are"));
    assert!(with("embedding_dim", 32.into()).contains("embedding_dim 32"));
    assert!(with("patch_size", 16.into()).contains("resolution_step"));
    assert!(with("language_aligned", false.into()).contains("head.onnx"));
    assert!(with("colour", "x".into()).contains("unknown field"));
    std::fs::write(&spec_path, serde_json::to_vec(&spec).unwrap()).unwrap();
    std::fs::write(dir.join(MODEL_FILE), b"not onnx").unwrap();
    assert!(load_error(&dir).contains("cannot load"));
    std::fs::remove_file(dir.join(MODEL_FILE)).unwrap();
    assert!(load_error(&dir).contains("missing"));
    std::fs::remove_file(&spec_path).unwrap();
    assert!(load_error(&dir).contains(SPEC_FILE));
}

fn image_only_scene(dir: &Path, frames: usize) -> Scene {
    synthetic::generate(
        dir,
        &SyntheticOptions {
            frames,
            write_features: false,
            ..Default::default()
        },
    )
    .unwrap();
    read_scene(dir).unwrap()
}

#[test]
fn scene_extraction_writes_f16_maps_and_a_rerun_reads_them() {
    let tower = tower();
    let tmp = tempfile::tempdir().unwrap();
    let scene = image_only_scene(tmp.path(), 3);
    assert!(needs_extraction(&scene));
    let calls = AtomicUsize::new(0);
    let progress = |done: usize, total: usize| {
        assert!(done <= total && total == 3);
        calls.fetch_add(1, Ordering::Relaxed);
    };
    let options = ExtractOptions::default();
    let (out, report) =
        extract_scene(&scene, &tower, &options, None, &progress, &|| false).unwrap();
    assert_eq!((report.extracted, report.cached, report.given), (3, 0, 0));
    assert_eq!(calls.load(Ordering::Relaxed), 3);
    assert!(!needs_extraction(&out));
    assert_eq!(
        out.embedding_space.as_deref(),
        Some(tower.embedding_space())
    );
    assert!(report.cache_dir.starts_with(tmp.path().join(CACHE_DIR)));
    let first = out.frames[0].feature_path.clone().unwrap();
    let array = npy::read_f32(&first).unwrap();
    assert_eq!(array.dtype, "f2");
    assert_eq!(array.shape, vec![144, 192, 64]);
    let map = out.frames[0].load_features(Some(64)).unwrap();
    assert_eq!((map.width, map.height), (192, 144));

    // Same tower and options: nothing is recomputed.
    let (again, report) =
        extract_scene(&scene, &tower, &options, None, &|_, _| {}, &|| false).unwrap();
    assert_eq!((report.extracted, report.cached), (0, 3));
    assert_eq!(again.frames[0].feature_path, Some(first.clone()));
    // A damaged cache file (cut short) is extracted again, the others are read.
    let bytes = std::fs::read(&first).unwrap();
    std::fs::write(&first, &bytes[..bytes.len() / 2]).unwrap();
    let (_, report) = extract_scene(&scene, &tower, &options, None, &|_, _| {}, &|| false).unwrap();
    assert_eq!((report.extracted, report.cached), (1, 2));
    assert_eq!(std::fs::read(&first).unwrap(), bytes);
    // Other options: another cache directory.
    let other = ExtractOptions {
        resolution: 96,
        ..Default::default()
    };
    let (_, report) = extract_scene(&scene, &tower, &other, None, &|_, _| {}, &|| false).unwrap();
    assert_eq!(report.extracted, 3);
    assert_eq!(report.map_size, [72, 96]);
    // A changed image gets a new map.
    let image = &scene.frames[1].image_path;
    let mut rgb = scene.frames[1].load_rgb().unwrap();
    rgb.data[0] = [255, 0, 255];
    let bytes: Vec<u8> = rgb.data.iter().flatten().copied().collect();
    let mut encoder = png::Encoder::new(std::fs::File::create(image).unwrap(), 192, 144);
    encoder.set_color(png::ColorType::Rgb);
    encoder
        .write_header()
        .unwrap()
        .write_image_data(&bytes)
        .unwrap();
    let (_, report) = extract_scene(&scene, &tower, &options, None, &|_, _| {}, &|| false).unwrap();
    assert_eq!((report.extracted, report.cached), (1, 2));
}

#[test]
fn an_unwritable_scene_directory_caches_under_the_fallback() {
    let tower = tower();
    let tmp = tempfile::tempdir().unwrap();
    let scene = image_only_scene(&tmp.path().join("scene"), 1);
    // A file where the cache directory should go: it cannot be created there.
    std::fs::write(scene.dir.join(CACHE_DIR), b"in the way").unwrap();
    let err = extract_scene(
        &scene,
        &tower,
        &ExtractOptions::default(),
        None,
        &|_, _| {},
        &|| false,
    )
    .unwrap_err();
    assert!(
        err.to_string().contains("cannot write the feature cache"),
        "{err}"
    );
    let fallback = tmp.path().join("data/feature-cache");
    let (out, report) = extract_scene(
        &scene,
        &tower,
        &ExtractOptions::default(),
        Some(&fallback),
        &|_, _| {},
        &|| false,
    )
    .unwrap();
    assert!(report.cache_dir.starts_with(&fallback));
    assert!(out.frames[0].feature_path.as_ref().unwrap().is_file());
}

#[test]
fn extraction_stops_when_cancelled_and_leaves_no_partial_files() {
    let tower = tower();
    let tmp = tempfile::tempdir().unwrap();
    let scene = image_only_scene(tmp.path(), 3);
    let seen = AtomicUsize::new(0);
    let err = extract_scene(
        &scene,
        &tower,
        &ExtractOptions::default(),
        None,
        &|_, _| {
            seen.fetch_add(1, Ordering::Relaxed);
        },
        &|| seen.load(Ordering::Relaxed) >= 1,
    )
    .unwrap_err();
    assert!(matches!(err, FeatureError::Cancelled));
    let dir = std::fs::read_dir(tmp.path().join(CACHE_DIR))
        .unwrap()
        .next()
        .unwrap()
        .unwrap()
        .path();
    let files: Vec<String> = std::fs::read_dir(&dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    assert_eq!(
        files.iter().filter(|f| f.ends_with(".npy")).count(),
        1,
        "{files:?}"
    );
    assert!(!files.iter().any(|f| f.ends_with(".partial")), "{files:?}");
}

#[test]
fn a_frame_with_a_broken_image_names_the_frame() {
    let tower = tower();
    let tmp = tempfile::tempdir().unwrap();
    let scene = image_only_scene(tmp.path(), 2);
    std::fs::write(&scene.frames[1].image_path, b"not a png").unwrap();
    let err = extract_scene(
        &scene,
        &tower,
        &ExtractOptions::default(),
        None,
        &|_, _| {},
        &|| false,
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("frame 1") && err.contains("PNG"), "{err}");
}
