use glam::{DMat4, DVec3};
use lesv_volume::{
    FeatureEncoding, FeatureRows, RadianceRows, RootCube, ShardColumns, Volume, VolumeSpec,
    VolumeWriter, VoxelKey,
};

use super::*;

/// Level 5 of a 4 m cube at -2: 12.5 cm voxels.
const LEVEL: u32 = 5;
const SIZE: f64 = 4.0 / 32.0;

fn root() -> RootCube {
    RootCube {
        origin: DVec3::splat(-2.0),
        root_size: 4.0,
    }
}

/// A voxel of the test volume: its cell, colour and, for radiance volumes, raw density.
struct TestVoxel {
    key: VoxelKey,
    rgb: [u8; 3],
    /// TSDF at the centre, truncation units.
    tsdf: f32,
}

/// A wall of voxels in the plane z = -1.5 + SIZE/2 (cells k = 4), x in [-1, 1), y in
/// [-1, 1): red on the left half (x < 0), blue on the right; and a green block one cell
/// thick (k = 13; its front face at z = -0.25) over x, y in [0, 0.5).
fn scene() -> Vec<TestVoxel> {
    let mut out = Vec::new();
    for i in 8..24 {
        for j in 8..24 {
            let rgb = if i < 16 { [255, 0, 0] } else { [0, 0, 255] };
            out.push(TestVoxel {
                key: VoxelKey::new(LEVEL, i, j, 4).unwrap(),
                rgb,
                tsdf: 0.0,
            });
        }
    }
    for i in 16..20 {
        for j in 16..20 {
            out.push(TestVoxel {
                key: VoxelKey::new(LEVEL, i, j, 13).unwrap(),
                rgb: [0, 255, 0],
                // Its front face (z = -0.25) as the surface, truncation 3 voxels: the
                // cell's centre is half a voxel behind it.
                tsdf: -0.5 / 3.0,
            });
        }
    }
    out.sort_by_key(|v| v.key.encode());
    out
}

/// Writes `voxels` as a volume (with radiance columns of the given raw density when
/// `radiance` is set) and opens it.
fn volume(dir: &std::path::Path, voxels: &[TestVoxel], radiance: Option<f32>) -> Volume {
    let spec = VolumeSpec {
        scene_id: "wall".into(),
        feature_dim: 2,
        feature_encoding: FeatureEncoding::F16,
        embedding_space: "test".into(),
        root: root(),
        provenance: serde_json::Value::Null,
        radiance_sh_degree: radiance.map(|_| 0),
        base_level: None,
    };
    let keys: Vec<u64> = voxels.iter().map(|v| v.key.encode()).collect();
    let n = keys.len();
    let colour: Vec<[u8; 4]> = voxels
        .iter()
        .map(|v| [v.rgb[0], v.rgb[1], v.rgb[2], 255])
        .collect();
    let features = vec![half::f16::ONE; 2 * n];
    let density: Vec<[f32; 8]> = vec![[radiance.unwrap_or(0.0); 8]; n];
    // SH DC term c with colour 0.5 + C0 c: the voxel's colour.
    let sh: Vec<half::f16> = voxels
        .iter()
        .flat_map(|v| {
            v.rgb
                .map(|c| half::f16::from_f32((c as f32 / 255.0 - 0.5) / sh::SH_C0))
        })
        .collect();
    let mut writer = VolumeWriter::create(dir, spec, false).unwrap();
    writer
        .write_shard(&ShardColumns {
            keys: &keys,
            geometry: &voxels.iter().map(|v| v.tsdf).collect::<Vec<_>>(),
            colour: &colour,
            feature: FeatureRows::F16 {
                dim: 2,
                values: &features,
            },
            weight: &vec![1.0; n],
            radiance: radiance.map(|_| RadianceRows {
                coefficients: 1,
                density: &density,
                sh: &sh,
            }),
        })
        .unwrap();
    writer.finish().unwrap();
    Volume::open(&dir.join("wall")).unwrap()
}

/// 64 x 64 pixels, 90° field of view, at the origin looking down -Z.
fn camera() -> Camera {
    let intrinsics = Intrinsics {
        fx: 32.0,
        fy: 32.0,
        cx: 32.0,
        cy: 32.0,
        width: 64,
        height: 64,
    };
    Camera::new(intrinsics, DMat4::IDENTITY).unwrap()
}

/// Where pixel `(col, row)` of [`camera`]'s view meets the plane at z-depth `z`.
fn ground(col: u32, row: u32, z: f64) -> (f64, f64) {
    (
        (col as f64 + 0.5 - 32.0) / 32.0 * z,
        -(row as f64 + 0.5 - 32.0) / 32.0 * z,
    )
}

#[test]
fn voxels_render_by_their_surface_with_the_nearest_in_front() {
    let dir = tempfile::tempdir().unwrap();
    let voxels = scene();
    let renderer = SceneRenderer::new(&volume(dir.path(), &voxels, None));
    assert_eq!(renderer.geometry(), Geometry::Voxels);
    let labels: Vec<i32> = voxels
        .iter()
        .map(|v| {
            if v.rgb == [0, 255, 0] {
                2
            } else {
                (v.key.i >= 16) as i32
            }
        })
        .collect();
    let scores: Vec<f32> = labels.iter().map(|&l| 0.25 * l as f32).collect();
    let view = renderer
        .render(
            &camera(),
            &VoxelLayers {
                scores: Some(&scores),
                labels: Some(&labels),
                visible: None,
            },
        )
        .unwrap();
    let (wall, block) = (2.0 - 4.5 * SIZE, 2.0 - 13.5 * SIZE); // the nearest cells' centres
    let (scores, labels) = (view.scores.unwrap(), view.labels.unwrap());
    let mut seen = [0; 4];
    for row in 0..64 {
        for col in 0..64 {
            let p = (row * 64 + col) as usize;
            let (x, y) = ground(col, row, wall);
            // Away from the edges (a pixel's footprint), what must be seen there.
            let (bx, by) = ground(col, row, block);
            let margin = 0.05;
            let inside = |v: f64, lo: f64, hi: f64| v > lo + margin && v < hi - margin;
            let outside = |v: f64, lo: f64, hi: f64| v < lo - margin || v > hi + margin;
            let (depth, label, rgb) = if inside(bx, 0.0, 0.5) && inside(by, 0.0, 0.5) {
                (Some(block), 2, [0, 255, 0])
            } else if !(outside(bx, 0.0, 0.5) || outside(by, 0.0, 0.5)) {
                continue; // the block's silhouette
            } else if inside(x, -1.0, 1.0) && inside(y, -1.0, 1.0) && x.abs() > margin {
                let right = x > 0.0;
                (
                    Some(wall),
                    right as i32,
                    if right { [0, 0, 255] } else { [255, 0, 0] },
                )
            } else if outside(x, -1.0, 1.0) || outside(y, -1.0, 1.0) {
                (None, -1, [0, 0, 0])
            } else {
                continue;
            };
            match depth {
                // TSDF 0: the surface through the nearest cell's centre.
                Some(z) => {
                    let d = view.depth[p] as f64;
                    assert!(
                        (d - z).abs() <= 0.5 * SIZE + 1e-6,
                        "{col},{row}: {d} vs {z}"
                    );
                    assert_eq!(scores[p], 0.25 * label as f32);
                }
                None => assert!(view.depth[p].is_nan() && scores[p].is_nan()),
            }
            assert_eq!(labels[p], label, "{col},{row}");
            assert_eq!(view.colour[p], rgb, "{col},{row}");
            seen[(label + 1) as usize] += 1;
        }
    }
    assert!(seen.iter().all(|&n| n > 20), "{seen:?}");
}

#[test]
fn radiance_columns_render_by_density_and_sh_colour() {
    let dir = tempfile::tempdir().unwrap();
    let voxels = scene();
    // Dense enough that one voxel is opaque: the median depth lies inside the first.
    let renderer = SceneRenderer::new(&volume(dir.path(), &voxels, Some(50.0)));
    assert_eq!(renderer.geometry(), Geometry::Radiance);
    let view = renderer.render(&camera(), &VoxelLayers::default()).unwrap();
    assert!(view.scores.is_none() && view.labels.is_none());
    let wall_front = 2.0 - 5.0 * SIZE;
    let p = (40 * 64 + 16) as usize; // lower left: the red wall
    assert!(view.depth[p] as f64 > wall_front && (view.depth[p] as f64) < wall_front + SIZE);
    let [r, g, b] = view.colour[p];
    assert!(r > 245 && g < 10 && b < 10, "{:?}", view.colour[p]);
    // Thin density lets the wall show through: nothing reaches half opacity.
    let dir = tempfile::tempdir().unwrap();
    let faint = SceneRenderer::new(&volume(dir.path(), &voxels, Some(-20.0)));
    let view = faint.render(&camera(), &VoxelLayers::default()).unwrap();
    assert!(view.depth.iter().all(|d| d.is_nan()));
}

#[test]
fn bands_of_rows_make_up_the_whole_view() {
    let dir = tempfile::tempdir().unwrap();
    let renderer = SceneRenderer::new(&volume(dir.path(), &scene(), None));
    let whole = renderer.render(&camera(), &VoxelLayers::default()).unwrap();
    let mut depth = Vec::new();
    for start in (0..64).step_by(20) {
        let band = renderer
            .render_rows(&camera(), start..start + 20, &VoxelLayers::default())
            .unwrap();
        assert_eq!(band.rows, start..(start + 20).min(64));
        depth.extend(band.depth);
    }
    assert_eq!(depth.len(), whole.depth.len());
    assert!(
        depth
            .iter()
            .zip(&whole.depth)
            .all(|(a, b)| a.to_bits() == b.to_bits())
    );
}

#[test]
fn bad_cameras_and_layers_are_refused() {
    let k = camera().intrinsics;
    let bad = |k: Intrinsics, pose: DMat4| Camera::new(k, pose).unwrap_err().to_string();
    assert!(bad(Intrinsics { width: 0, ..k }, DMat4::IDENTITY).contains("width"));
    assert!(
        bad(
            Intrinsics {
                height: MAX_SIDE + 1,
                ..k
            },
            DMat4::IDENTITY
        )
        .contains("height")
    );
    assert!(bad(Intrinsics { fx: -1.0, ..k }, DMat4::IDENTITY).contains("focal"));
    assert!(bad(Intrinsics { cy: f64::NAN, ..k }, DMat4::IDENTITY).contains("principal"));
    let mut pose = DMat4::IDENTITY;
    pose.x_axis.x = f64::NAN;
    assert!(bad(k, pose).contains("NaN"));
    let mut pose = DMat4::IDENTITY;
    pose.x_axis.w = 1.0;
    assert!(bad(k, pose).contains("bottom row"));
    assert!(bad(k, DMat4::ZERO).contains("bottom row"));
    let mut flat = DMat4::IDENTITY;
    flat.z_axis = glam::DVec4::ZERO;
    assert!(bad(k, flat).contains("invertible"));
    // Resizing scales the intrinsics per axis.
    let half = camera().resized(32, 16).unwrap();
    assert_eq!(
        (half.intrinsics.fx, half.intrinsics.fy, half.intrinsics.cy),
        (16.0, 8.0, 8.0)
    );
    let dir = tempfile::tempdir().unwrap();
    let renderer = SceneRenderer::new(&volume(dir.path(), &scene(), None));
    let short = [0.0f32; 3];
    let err = renderer
        .render(
            &camera(),
            &VoxelLayers {
                scores: Some(&short),
                labels: None,
                visible: None,
            },
        )
        .unwrap_err();
    assert!(err.to_string().contains("3 values for"), "{err}");
}

#[test]
fn the_tsdf_places_the_surface_inside_the_band() {
    let at = |voxels: &[TestVoxel]| {
        let dir = tempfile::tempdir().unwrap();
        let renderer = SceneRenderer::new(&volume(dir.path(), voxels, None));
        let view = renderer.render(&camera(), &VoxelLayers::default()).unwrap();
        view.depth[31 * 64 + 33] as f64 // a ray next to the axis: nearly head on
    };
    let cell = |k: u32, tsdf: f32| TestVoxel {
        key: VoxelKey::new(LEVEL, 16, 16, k).unwrap(),
        rgb: [9, 9, 9],
        tsdf,
    };
    let centre = |k: u32| 2.0 - (k as f64 + 0.5) * SIZE; // depth of cell k's centre
    // One cell, TSDF +0.1 (truncation 3 voxels, the default): the surface lies 0.3
    // voxels beyond its centre.
    let one = at(&[cell(8, 0.1)]);
    assert!((one - (centre(8) + 0.3 * SIZE)).abs() < 3e-3, "{one}");
    // TSDF -0.1: 0.3 voxels nearer; past the cell's face it stays on the face.
    let one = at(&[cell(8, -0.1)]);
    assert!((one - (centre(8) - 0.3 * SIZE)).abs() < 3e-3, "{one}");
    let clipped = at(&[cell(8, 0.9)]);
    assert!(
        (clipped - (centre(8) + 0.5 * SIZE)).abs() < 3e-3,
        "{clipped}"
    );
    // Two touching cells, +0.3 in front and -0.1 behind: the first says 0.9 voxels
    // beyond its centre (kept in its chord: 0.5), the second 0.3 before its own (0.7
    // beyond the first's); the surface is their mean, 0.6 beyond the first centre.
    let mut two = vec![cell(9, 0.3), cell(8, -0.1)];
    two.sort_by_key(|v| v.key.encode());
    let mean = at(&two);
    assert!((mean - (centre(9) + 0.6 * SIZE)).abs() < 3e-3, "{mean}");
}

#[test]
fn a_camera_from_transforms_rows_sits_where_its_last_column_says() {
    let k = camera().intrinsics;
    let rows = [
        1.0, 0.0, 0.0, 0.25, //
        0.0, 1.0, 0.0, -0.5, //
        0.0, 0.0, 1.0, 0.75, //
        0.0, 0.0, 0.0, 1.0,
    ];
    let c = Camera::from_rows(k, rows).unwrap();
    assert_eq!(c.frame().position(), DVec3::new(0.25, -0.5, 0.75));
}

#[test]
fn an_edit_recolours_the_radiance_field_and_removes_voxels_from_the_view() {
    let dir = tempfile::tempdir().unwrap();
    let voxels = scene();
    let before = volume(dir.path(), &voxels, Some(50.0));
    // Recolour the red half green, remove the green block.
    let edit = |v: usize| {
        let voxel = &voxels[v];
        if voxel.rgb == [0, 255, 0] {
            lesv_volume::VoxelEdit::Remove
        } else if voxel.rgb == [255, 0, 0] {
            lesv_volume::VoxelEdit::Recolour([0, 200, 0])
        } else {
            lesv_volume::VoxelEdit::Keep
        }
    };
    lesv_volume::write_edited(&before, dir.path(), "edited", serde_json::json!({}), edit).unwrap();
    let after = Volume::open(&dir.path().join("edited")).unwrap();
    let renderer = SceneRenderer::new(&after);
    assert_eq!(renderer.geometry(), Geometry::Radiance);
    let view = renderer.render(&camera(), &VoxelLayers::default()).unwrap();
    let [r, g, b] = view.colour[40 * 64 + 16]; // lower left: the red wall, now green
    assert!(
        r < 10 && (195..=205).contains(&g) && b < 10,
        "{:?}",
        [r, g, b]
    );
    // Where the block was (upper right, in front of the blue wall), the wall shows.
    let p = 20 * 64 + 36;
    let wall_front = 2.0 - 5.0 * SIZE;
    assert!((view.depth[p] as f64) > wall_front, "{}", view.depth[p]);
    let [r, g, b] = view.colour[p];
    assert!(r < 10 && g < 10 && b > 245, "{:?}", [r, g, b]);
}

#[test]
fn a_selection_renders_alone() {
    let dir = tempfile::tempdir().unwrap();
    let voxels = scene();
    let renderer = SceneRenderer::new(&volume(dir.path(), &voxels, None));
    // Only the wall: the block in front of it is not drawn, the wall shows through.
    let wall: Vec<bool> = voxels.iter().map(|v| v.key.k == 4).collect();
    let layers = VoxelLayers {
        visible: Some(&wall),
        ..Default::default()
    };
    let view = renderer.render(&camera(), &layers).unwrap();
    let p = 20 * 64 + 36; // the block's pixel, in front of the blue wall
    assert!((view.depth[p] as f64 - (2.0 - 4.5 * SIZE)).abs() <= 0.5 * SIZE + 1e-6);
    assert_eq!(view.colour[p], [0, 0, 255]);
    // Only the block: the wall around it is empty.
    let block: Vec<bool> = wall.iter().map(|w| !w).collect();
    let layers = VoxelLayers {
        visible: Some(&block),
        ..Default::default()
    };
    let view = renderer.render(&camera(), &layers).unwrap();
    assert_eq!(view.colour[p], [0, 255, 0]);
    assert!(view.depth[40 * 64 + 16].is_nan());
}
