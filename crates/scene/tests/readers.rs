//! Bad scene input gets an error that names the frame and the file.

use std::fs;
use std::path::Path;

use lesv_scene::*;
use lesv_synthetic::{SyntheticOptions, generate};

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

/// Rewrites a synthetic nerfstudio scene in ScanNet's exported layout.
fn to_scannet(from: &Path, to: &Path, invalid_pose_at: Option<usize>) {
    let scene = read_scene(from).unwrap();
    for sub in ["color", "depth", "pose", "intrinsic", "features"] {
        fs::create_dir_all(to.join(sub)).unwrap();
    }
    let k = scene.frames[0].intrinsics;
    let intrinsic = format!(
        "{} 0 {} 0\n0 {} {} 0\n0 0 1 0\n0 0 0 1\n",
        k.fx, k.cx, k.fy, k.cy
    );
    fs::write(to.join("intrinsic/intrinsic_depth.txt"), intrinsic).unwrap();
    let flip = glam::DMat4::from_diagonal(glam::DVec4::new(1.0, -1.0, -1.0, 1.0));
    for (n, frame) in scene.frames.iter().enumerate() {
        let cv = frame.cam_to_world * flip;
        let mut text: String = (0..4)
            .map(|r| {
                let row = cv.row(r);
                format!("{} {} {} {}\n", row.x, row.y, row.z, row.w)
            })
            .collect();
        if invalid_pose_at == Some(n) {
            text = "-inf -inf -inf -inf\n".repeat(4);
        }
        fs::write(to.join(format!("pose/{n}.txt")), text).unwrap();
        fs::copy(&frame.image_path, to.join(format!("color/{n}.png"))).unwrap();
        fs::copy(
            frame.depth_path.as_ref().unwrap(),
            to.join(format!("depth/{n}.png")),
        )
        .unwrap();
        fs::copy(
            frame.feature_path.as_ref().unwrap(),
            to.join(format!("features/{n}.npy")),
        )
        .unwrap();
    }
    fs::write(to.join("features/embedding_space.txt"), "space-x\n").unwrap();
}

#[test]
fn a_scannet_export_reads_as_the_same_cameras() {
    let tmp = tempfile::tempdir().unwrap();
    let nerf = tmp.path().join("nerf");
    small_scene(&nerf);
    let scannet = tmp.path().join("scannet");
    to_scannet(&nerf, &scannet, Some(1));
    let a = read_scene(&nerf).unwrap();
    let b = read_scene(&scannet).unwrap();
    assert_eq!(
        b.frames.len(),
        a.frames.len() - 1,
        "the -inf pose is skipped"
    );
    assert_eq!(b.embedding_space.as_deref(), Some("space-x"));
    // Frame 2 of the export is frame 2 of the original (frame 1 was skipped).
    let (fa, fb) = (&a.frames[2], &b.frames[1]);
    assert_eq!(fa.intrinsics, fb.intrinsics);
    let p = fa.unproject(40.0, 30.0, 2.0);
    let (u, v, z) = fb.project(p).unwrap();
    assert!((u - 40.0).abs() < 1e-6 && (v - 30.0).abs() < 1e-6 && (z - 2.0).abs() < 1e-6);
    let depth_a = fa.load_depth().unwrap();
    let depth_b = fb.load_depth().unwrap();
    assert_eq!(depth_a.data.len(), depth_b.data.len());
    assert!(fb.load_features(None).is_ok() && fb.load_rgb().is_ok());

    // Broken pieces name the file.
    fs::write(scannet.join("pose/3.txt"), "1 2 3").unwrap();
    let err = read_scene(&scannet).unwrap_err().to_string();
    assert!(err.contains("pose/3.txt") && err.contains("16"), "{err}");
    fs::remove_file(scannet.join("intrinsic/intrinsic_depth.txt")).unwrap();
    let err = read_scene(&scannet).unwrap_err().to_string();
    assert!(err.contains("intrinsic_depth.txt"), "{err}");
}

#[test]
fn f16_npy_files_round_trip_with_an_aligned_header() {
    let tmp = tempfile::tempdir().unwrap();
    for shape in [vec![5], vec![3, 4, 2], vec![0, 7]] {
        let n: usize = shape.iter().product();
        let values: Vec<half::f16> = (0..n)
            .map(|i| half::f16::from_f32(i as f32 * 0.25 - 1.0))
            .collect();
        let path = tmp.path().join(format!("{}.npy", shape.len()));
        npy::write_f16(&path, &shape, &values).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0, "data starts 64-byte aligned");
        assert_eq!(bytes.len(), 10 + header_len + 2 * n);
        let array = npy::read_f32(&path).unwrap();
        assert_eq!(array.shape, shape);
        assert_eq!(array.dtype, "f2");
        let want: Vec<f32> = values.iter().map(|v| v.to_f32()).collect();
        assert_eq!(array.data, want);
    }
}

#[test]
fn headers_claiming_more_than_the_file_holds_or_the_pixel_cap_allows_are_refused_before_allocating()
{
    let tmp = tempfile::tempdir().unwrap();
    // An .npy header claiming 60 000 x 60 000 float32 over a few bytes of data.
    let path = tmp.path().join("huge.npy");
    let header = "{'descr': '<f4', 'fortran_order': False, 'shape': (60000, 60000), }";
    let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
    let padded = format!("{header:<118}\n");
    bytes.extend((padded.len() as u16).to_le_bytes());
    bytes.extend(padded.as_bytes());
    bytes.extend([0u8; 64]);
    fs::write(&path, &bytes).unwrap();
    let e = npy::read_f32(&path).unwrap_err().to_string();
    assert!(e.contains("more data than the file's"), "{e}");
    // A real depth map of a scene, over a frame's pixel cap: refused, naming the cap.
    small_scene(tmp.path());
    let scene = read_scene_with(tmp.path(), &Access::with_max_pixels(100)).unwrap();
    let e = scene.frames[0].load_depth().unwrap_err().to_string();
    assert!(e.contains("jobs.max_image_pixels"), "{e}");
    let e = scene.frames[0].load_features(None).unwrap_err().to_string();
    assert!(e.contains("jobs.max_image_pixels"), "{e}");
    let e = scene.frames[0].load_rgb().unwrap_err().to_string();
    assert!(e.contains("jobs.max_image_pixels"), "{e}");
    // Under the default cap the same frame reads.
    read_scene(tmp.path()).unwrap().frames[0]
        .load_depth()
        .unwrap();
}

#[test]
fn features_load_as_f16_verbatim_from_f16_files_and_rounded_from_wider_ones() {
    let dir = tempfile::tempdir().unwrap();
    small_scene(dir.path());
    let scene = read_scene(dir.path()).unwrap();
    // The generated features are f16 on disk: the f16 map holds exactly their bits.
    let wide = scene.frames[0].load_features(None).unwrap();
    let half = scene.frames[0].load_features_f16(None).unwrap();
    assert_eq!(
        (half.width, half.height, half.dim),
        (wide.width, wide.height, wide.dim)
    );
    assert!(
        half.data
            .iter()
            .zip(&wide.data)
            .all(|(h, w)| h.to_f32() == *w)
    );
    // An f32 file is rounded to the nearest f16; a NaN is refused as in f32.
    let path = dir.path().join("features/frame_00001.npy");
    let values: Vec<f32> = (0..2 * 3 * 4).map(|i| 0.1 + i as f32 / 3.0).collect();
    npy::write_f32(&path, &[2, 3, 4], &values).unwrap();
    let rounded = scene.frames[1].load_features_f16(None).unwrap();
    assert_eq!((rounded.height, rounded.width, rounded.dim), (2, 3, 4));
    for (h, v) in rounded.data.iter().zip(&values) {
        assert_eq!(*h, ::half::f16::from_f32(*v));
    }
    let mut broken = values.clone();
    broken[5] = f32::NAN;
    npy::write_f32(&path, &[2, 3, 4], &broken).unwrap();
    let err = scene.frames[1]
        .load_features_f16(None)
        .unwrap_err()
        .to_string();
    assert!(err.contains("NaN") && err.contains("channel 1"), "{err}");
}
