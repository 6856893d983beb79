//! Bad scene input gets an error that names the frame and the file.

use std::fs;
use std::path::Path;

use super::*;
use crate::synthetic::{SyntheticOptions, generate};

fn small_scene(dir: &Path) {
    generate(
        dir,
        &SyntheticOptions {
            frames: 3,
            gt_density: 50.0,
            ..Default::default()
        },
    )
    .unwrap();
}

fn edit_transforms(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join("transforms.json");
    let mut value: serde_json::Value = serde_json::from_slice(&fs::read(&path).unwrap()).unwrap();
    edit(&mut value);
    fs::write(&path, serde_json::to_vec(&value).unwrap()).unwrap();
}

#[test]
fn distorted_camera_models_are_rejected_with_what_to_do() {
    let dir = tempfile::tempdir().unwrap();
    small_scene(dir.path());
    edit_transforms(dir.path(), |t| {
        t["camera_model"] = "OPENCV".into();
        t["k1"] = 0.1.into();
    });
    let err = read_scene(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("frame 0") && err.contains("OPENCV") && err.contains("undistort"),
        "{err}"
    );
    // OPENCV with zero distortion is a pinhole camera and is accepted.
    edit_transforms(dir.path(), |t| t["k1"] = 0.0.into());
    assert!(read_scene(dir.path()).is_ok());
}

#[test]
fn per_frame_intrinsics_override_the_global_ones() {
    let dir = tempfile::tempdir().unwrap();
    small_scene(dir.path());
    edit_transforms(dir.path(), |t| t["frames"][1]["fl_x"] = 222.0.into());
    let scene = read_scene(dir.path()).unwrap();
    assert_eq!(scene.frames[0].intrinsics.fx, 150.0);
    assert_eq!(scene.frames[1].intrinsics.fx, 222.0);
    assert_eq!(scene.frames[1].intrinsics.fy, 150.0);
}

#[test]
fn nan_pose_and_bad_matrix_name_the_frame() {
    let dir = tempfile::tempdir().unwrap();
    small_scene(dir.path());
    // Python's json module writes NaN as a bare `NaN` token, which is not JSON.
    edit_transforms(dir.path(), |_| {}); // compact form
    let path = dir.path().join("transforms.json");
    let text = fs::read_to_string(&path).unwrap().replacen(
        "\"transform_matrix\":[[",
        "\"transform_matrix\":[[NaN,",
        1,
    );
    fs::write(&path, text).unwrap();
    let err = read_scene(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("transforms.json") && err.contains("not a valid"),
        "{err}"
    );
    small_scene(dir.path());
    edit_transforms(dir.path(), |t| {
        t["frames"][2]["transform_matrix"] = serde_json::json!([[1, 0, 0], [0, 1, 0]])
    });
    let err = read_scene(dir.path()).unwrap_err().to_string();
    assert!(err.contains("frame 2") && err.contains("4x4"), "{err}");
}

#[test]
fn missing_and_misshapen_files_name_frame_and_path() {
    let dir = tempfile::tempdir().unwrap();
    small_scene(dir.path());
    let scene = read_scene(dir.path()).unwrap();
    fs::remove_file(dir.path().join("depth/frame_00001.png")).unwrap();
    let err = scene.frames[1].load_depth().unwrap_err().to_string();
    assert!(
        err.contains("frame 1") && err.contains("frame_00001.png"),
        "{err}"
    );

    npy::write_f32(
        &dir.path().join("features/frame_00000.npy"),
        &[4, 64],
        &vec![0.0; 256],
    )
    .unwrap();
    let err = scene.frames[0].load_features(None).unwrap_err().to_string();
    assert!(
        err.contains("frame 0") && err.contains("(h, w, D)"),
        "{err}"
    );

    let err = scene.frames[2]
        .load_features(Some(32))
        .unwrap_err()
        .to_string();
    assert!(err.contains("64 wide") && err.contains("32"), "{err}");

    fs::write(dir.path().join("features/frame_00002.npy"), b"not an npy").unwrap();
    let err = scene.frames[2].load_features(None).unwrap_err().to_string();
    assert!(err.contains("frame 2") && err.contains(".npy"), "{err}");
}

#[test]
fn depth_npy_in_metres_marks_nan_invalid_and_rejects_negative() {
    let dir = tempfile::tempdir().unwrap();
    small_scene(dir.path());
    let mut depth = vec![2.5f32; 144 * 192];
    depth[10] = f32::NAN;
    depth[11] = 0.0;
    npy::write_f32(&dir.path().join("depth/d.npy"), &[144, 192], &depth).unwrap();
    edit_transforms(dir.path(), |t| {
        t["frames"][0]["depth_file_path"] = "depth/d.npy".into()
    });
    let scene = read_scene(dir.path()).unwrap();
    let map = scene.frames[0].load_depth().unwrap();
    assert_eq!(map.valid_count(), 144 * 192 - 2);
    assert_eq!(map.at_image_pixel(50.0, 50.0, 192, 144), 2.5);
    depth[12] = -1.0;
    npy::write_f32(&dir.path().join("depth/d.npy"), &[144, 192], &depth).unwrap();
    let err = scene.frames[0].load_depth().unwrap_err().to_string();
    assert!(err.contains("negative depth"), "{err}");
}

#[test]
fn ply_points_read_from_ascii_and_binary() {
    let dir = tempfile::tempdir().unwrap();
    let ascii = dir.path().join("a.ply");
    fs::write(
        &ascii,
        "ply\nformat ascii 1.0\ncomment x\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n1 2 3 255\n-4.5 5 6e-1 0\n3 0 1 1\n",
    )
    .unwrap();
    assert_eq!(
        read_points(&ascii).unwrap(),
        vec![[1.0, 2.0, 3.0], [-4.5, 5.0, 0.6]]
    );
    let binary = dir.path().join("b.ply");
    ply::write_coloured_points(
        &binary,
        &[[1.0, 2.0, 3.0], [7.0, 8.0, 9.0]],
        &[[1, 2, 3], [4, 5, 6]],
    )
    .unwrap();
    assert_eq!(
        read_points(&binary).unwrap(),
        vec![[1.0, 2.0, 3.0], [7.0, 8.0, 9.0]]
    );
    // Truncated binary body.
    let bytes = fs::read(&binary).unwrap();
    fs::write(&binary, &bytes[..bytes.len() - 5]).unwrap();
    assert!(
        read_points(&binary)
            .unwrap_err()
            .to_string()
            .contains("ends inside vertex 1")
    );
    fs::write(&binary, b"solid stl\n").unwrap();
    assert!(
        read_points(&binary)
            .unwrap_err()
            .to_string()
            .contains("not a PLY")
    );
}

#[test]
fn point_npy_must_be_n_by_3() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("p.npy");
    npy::write_f32(&path, &[4, 2], &[0.0; 8]).unwrap();
    assert!(
        read_points(&path)
            .unwrap_err()
            .to_string()
            .contains("(N, 3)")
    );
}
