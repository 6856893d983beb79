use super::*;
use glam::DVec3;
use lesv_query::SceneIndex;
use lesv_scene::read_scene;
use lesv_synthetic::{self as synthetic, SyntheticOptions};
use lesv_volume::{Volume, VoxelKey};

fn fused_miou(dir: &Path, data: &Path, id: &str, options: &FusionOptions) -> (f64, FusionReport) {
    let scene = read_scene(dir).unwrap();
    let report = fuse(&scene, data, id, options, None, &|_| {}).unwrap();
    let index = SceneIndex::build(Volume::open(&data.join(id)).unwrap());
    (lesv_eval::ground_truth_miou(dir, &index).unwrap(), report)
}

#[test]
fn depth_weighted_fusion_labels_the_synthetic_room_and_beats_the_ablation() {
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(scene_dir.path(), &SyntheticOptions::default()).unwrap();
    let options = FusionOptions {
        batch_voxels: 20_000,
        ..Default::default()
    };
    let (with_weight, report) = fused_miou(scene_dir.path(), data.path(), "a", &options);
    let (without, _) = fused_miou(
        scene_dir.path(),
        data.path(),
        "b",
        &FusionOptions {
            depth_weight: false,
            ..options
        },
    );
    eprintln!("mIoU with depth weight {with_weight:.3}, without {without:.3}; {report:?}");
    assert!(report.shard_count > 1, "several spatial batches were used");
    assert!(with_weight >= 0.70, "mIoU {with_weight}");
    assert!(
        with_weight > without + 0.02,
        "depth weight {with_weight} vs none {without}"
    );
}

#[test]
fn tiles_give_the_whole_scene_geometry_and_nearly_its_features() {
    // Small tiles build their TSDF over a margin and render their own mesh; one tile is
    // the whole-scene method. The geometry must be the same; the features may differ
    // only where a view's confidence came from a neighbour's surface.
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(scene_dir.path(), &SyntheticOptions::default()).unwrap();
    let small = FusionOptions {
        batch_voxels: 12_000,
        ..Default::default()
    };
    let whole = FusionOptions {
        batch_voxels: usize::MAX,
        ..Default::default()
    };
    let (miou_tiled, tiled) = fused_miou(scene_dir.path(), data.path(), "small", &small);
    let (miou_whole, one) = fused_miou(scene_dir.path(), data.path(), "whole", &whole);
    assert!(tiled.tiles > 8 && one.tiles == 1, "{} tiles", tiled.tiles);
    let (a, b) = (tiled.geometry.unwrap(), one.geometry.unwrap());
    assert_eq!(
        (a.mesh_triangles, a.mesh_vertices, a.mesh_boundary),
        (b.mesh_triangles, b.mesh_vertices, b.mesh_boundary),
        "the tiles' meshes join into the whole scene's"
    );
    let (a, b) = (
        Volume::open(&data.path().join("small")).unwrap(),
        Volume::open(&data.path().join("whole")).unwrap(),
    );
    assert!(a.shards().len() > 3 && b.shards().len() == 1);
    // The stored meshes: the tiles' parts, spilled and joined by cell, are the whole
    // scene's mesh (vertices in the same cell order; triangles the same set).
    let (mesh_a, mesh_b) = (a.mesh().unwrap().unwrap(), b.mesh().unwrap().unwrap());
    assert_eq!(
        mesh_a.vertices.len(),
        b.manifest().mesh.as_ref().unwrap().vertices as usize
    );
    assert!(mesh_a.triangles.len() > 10_000);
    assert_eq!(mesh_a.vertices, mesh_b.vertices);
    let sorted = |mut t: Vec<[u32; 3]>| {
        t.sort_unstable();
        t
    };
    assert_eq!(sorted(mesh_a.triangles), sorted(mesh_b.triangles));
    let rows = |v: &Volume| -> std::collections::HashMap<u64, (f32, Vec<f32>)> {
        let mut out = std::collections::HashMap::new();
        for s in v.shards() {
            for (i, &key) in s.keys().iter().enumerate() {
                out.insert(key, (s.geometry()[i], s.feature(i)));
            }
        }
        out
    };
    let (a, b) = (rows(&a), rows(&b));
    let common: Vec<u64> = b.keys().filter(|k| a.contains_key(k)).copied().collect();
    assert!(
        common.len() as f64 >= 0.999 * b.len() as f64,
        "{} of {}",
        common.len(),
        b.len()
    );
    let mut close = 0;
    for key in &common {
        let ((ga, fa), (gb, fb)) = (&a[key], &b[key]);
        assert!(
            ga.to_bits() == gb.to_bits(),
            "geometry at {key}: {ga} vs {gb}"
        );
        let cos: f32 = fa.iter().zip(fb).map(|(x, y)| x * y).sum();
        close += usize::from(cos > 0.999);
    }
    assert!(
        close as f64 >= 0.98 * common.len() as f64,
        "{close} of {} features close",
        common.len()
    );
    assert!(
        (miou_tiled - miou_whole).abs() < 0.005,
        "mIoU {miou_tiled} vs {miou_whole}"
    );
}

#[test]
fn frames_that_cannot_see_a_box_are_culled_and_others_are_not() {
    let scene_dir = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 1,
            gt_density: 10.0,
            ..Default::default()
        },
    )
    .unwrap();
    let frame = &read_scene(scene_dir.path()).unwrap().frames[0];
    let ahead = frame.unproject(96.0, 72.0, 2.0);
    assert!(frame.may_see_box(ahead - 0.1, ahead + 0.1));
    let behind = frame.unproject(96.0, 72.0, -2.0);
    assert!(!frame.may_see_box(behind - 0.1, behind + 0.1));
    let left = frame.unproject(-300.0, 72.0, 2.0);
    assert!(!frame.may_see_box(left - 0.1, left + 0.1));
    // A box around the camera itself (corners behind it) is never culled.
    assert!(frame.may_see_box(frame.position() - 1.0, frame.position() + 1.0));
}

#[test]
fn octree_leaves_are_disjoint_and_coarser_far_from_the_cameras() {
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 12,
            ..Default::default()
        },
    )
    .unwrap();
    let scene = read_scene(scene_dir.path()).unwrap();
    // A fine finest level, so that most samples ask for coarser voxels.
    let options = FusionOptions {
        voxel_size: Some(0.01),
        octree_levels: 4,
        confidence: false,
        refine_share: 0.0,
        ..Default::default()
    };
    fuse(&scene, data.path(), "oct", &options, None, &|_| {}).unwrap();
    let volume = Volume::open(&data.path().join("oct")).unwrap();
    let keys: Vec<VoxelKey> = volume.voxels().map(|(_, _, k)| k).collect();
    let set: std::collections::HashSet<u64> = keys.iter().map(|k| k.encode()).collect();
    let levels: std::collections::BTreeSet<u32> = keys.iter().map(|k| k.level).collect();
    assert!(levels.len() >= 2, "one level only: {levels:?}");
    let (min, max) = (*levels.first().unwrap(), *levels.last().unwrap());
    assert!(max - min <= 3);
    for k in &keys {
        for up in min..k.level {
            let s = k.level - up;
            let parent = VoxelKey::new(up, k.i >> s, k.j >> s, k.k >> s).unwrap();
            assert!(
                !set.contains(&parent.encode()),
                "{k:?} lies inside leaf {parent:?}"
            );
        }
    }
    // Coarse leaves sit farther from the nearest camera than fine ones.
    let root = volume.root_cube();
    let cameras: Vec<DVec3> = scene.frames.iter().map(|f| f.position()).collect();
    let mean_distance = |level: u32| {
        let d: Vec<f64> = keys
            .iter()
            .filter(|k| k.level == level)
            .map(|k| {
                cameras
                    .iter()
                    .map(|c| (root.centre(*k) - *c).length())
                    .fold(f64::INFINITY, f64::min)
            })
            .collect();
        d.iter().sum::<f64>() / d.len() as f64
    };
    assert!(
        mean_distance(min) > mean_distance(max),
        "coarse {} vs fine {}",
        mean_distance(min),
        mean_distance(max)
    );
}

#[test]
fn views_off_by_their_own_scale_are_fitted_back_and_clean_ones_left_alone() {
    let data = tempfile::tempdir().unwrap();
    let fitted = |scale_error: f64| {
        let scene_dir = tempfile::tempdir().unwrap();
        let options = SyntheticOptions {
            frames: 12,
            gt_density: 100.0,
            depth_faults: synthetic::DepthFaults {
                scale_error,
                ..Default::default()
            },
            ..Default::default()
        };
        synthetic::generate(scene_dir.path(), &options).unwrap();
        let scene = read_scene(scene_dir.path()).unwrap();
        let id = format!("s{}", (scale_error * 1000.0) as u32);
        let run = |refinements| {
            let options = FusionOptions {
                refinements,
                replace: true,
                ..Default::default()
            };
            fuse(&scene, data.path(), &id, &options, None, &|_| {}).unwrap()
        };
        let on = run(Refinements::default());
        let off = run(Refinements {
            fit_depth_scale: false,
            ..Default::default()
        });
        assert!(off.depth_fit.is_none(), "nothing fitted when switched off");
        on.depth_fit.expect("fitted")
    };
    // The synthetic views are off by N(0, 3 %) each: the largest correction of 12 is
    // well above 1 %, and the clean views (depth exact to the mm) need almost none.
    let noisy = fitted(0.03);
    let clean = fitted(0.0);
    eprintln!("scale error 3 %: {noisy:?}; clean: {clean:?}");
    assert!(noisy.fits >= 12, "{noisy:?}");
    assert!(
        noisy.max_correction > 0.015 && noisy.median_correction > 0.005,
        "{noisy:?}"
    );
    assert!(clean.max_correction < 0.005, "{clean:?}");
}

#[test]
fn sharp_voxels_are_split_within_the_budget_on_small_things_and_nothing_else_moves() {
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 24,
            geometry: synthetic::Geometry::Cluttered,
            ..Default::default()
        },
    )
    .unwrap();
    let scene = read_scene(scene_dir.path()).unwrap();
    let options = |share: f64| FusionOptions {
        refine_share: share,
        batch_voxels: 30_000,
        ..Default::default()
    };
    let plain = fuse(&scene, data.path(), "plain", &options(0.0), None, &|_| {}).unwrap();
    // A share small enough to bind: more voxels are sharp than 0.5 % of the finest.
    let share = 0.005;
    let fine = fuse(&scene, data.path(), "fine", &options(share), None, &|_| {}).unwrap();
    assert_eq!(plain.refined.split, 0);
    let keys = |id: &str| -> Vec<VoxelKey> {
        let volume = Volume::open(&data.path().join(id)).unwrap();
        volume.voxels().map(|(_, _, k)| k).collect()
    };
    let (before, after) = (keys("plain"), keys("fine"));
    let level = plain.level;
    let finest = before.iter().filter(|k| k.level == level).count() as u64;
    let r = fine.refined;
    eprintln!("{r:?} of {finest} finest voxels; {} tiles", fine.tiles);
    assert!(r.split > 100);
    // The budget counts the finest voxels allocated, a few of which no view then saw.
    let budget = finest as f64 * share;
    assert!(
        (r.split as f64) >= budget.floor() && (r.split as f64) < budget * 1.05,
        "{} split, a budget of {budget} for {finest} finest voxels",
        r.split
    );
    assert!(r.children >= r.split && r.children <= 8 * r.split);
    // The split voxels' children replace them; every other leaf is where it was. (A
    // voxel no view saw is dropped when stored, a child as any other, so the stored
    // counts may fall a little short of the report's.)
    let children: Vec<&VoxelKey> = after.iter().filter(|k| k.level == level + 1).collect();
    assert!(children.len() as u64 <= r.children && children.len() as u64 * 100 >= r.children * 98);
    let parent = |k: &VoxelKey| VoxelKey::new(level, k.i >> 1, k.j >> 1, k.k >> 1).unwrap();
    let parents: std::collections::BTreeSet<VoxelKey> =
        children.iter().map(|k| parent(k)).collect();
    assert!(parents.len() as u64 <= r.split && parents.len() as u64 * 100 >= r.split * 98);
    let before_set: std::collections::HashSet<VoxelKey> = before.iter().copied().collect();
    let kept: Vec<&VoxelKey> = after.iter().filter(|k| k.level <= level).collect();
    assert!(
        kept.iter()
            .all(|k| before_set.contains(k) && !parents.contains(k)),
        "an unsplit leaf moved"
    );
    let gone = before.len() - kept.len();
    assert!(
        gone as u64 * 100 >= r.split * 97 && gone as u64 <= r.split,
        "{gone} leaves gone for {} split",
        r.split
    );
    // The volume says which level is the voxel size, so query defaults do not shrink.
    let volume = Volume::open(&data.path().join("fine")).unwrap();
    assert_eq!(
        (volume.manifest().base_level, volume.manifest().max_level),
        (Some(level), level + 1)
    );
    let index = SceneIndex::build(volume);
    assert!((index.base_voxel_size() - fine.voxel_size).abs() < 1e-9);
    assert!((index.finest_voxel_size() - fine.voxel_size / 2.0).abs() < 1e-9);
    // Splits go to small and thin things: label each voxel by the ground-truth points
    // nearest it; the split ones are objects (not floor, walls or ceiling) far more
    // often than voxels are in general.
    let points: Vec<[f32; 3]> =
        lesv_scene::read_points(&scene_dir.path().join("gt/points.npy")).unwrap();
    let (_, truth) = lesv_scene::npy::read_i32(&scene_dir.path().join("gt/labels.npy")).unwrap();
    let mut object = vec![None; index.volume().voxel_count()];
    for (voxel, label) in index.nearest_voxels(&points).into_iter().zip(&truth) {
        object[voxel] = Some(*label > 2);
    }
    let share_of_objects = |pick: &dyn Fn(&VoxelKey) -> bool| {
        let picked: Vec<bool> = after
            .iter()
            .zip(&object)
            .filter(|(k, o)| pick(k) && o.is_some())
            .map(|(_, o)| o.unwrap())
            .collect();
        picked.iter().filter(|&&o| o).count() as f64 / picked.len() as f64
    };
    let (split, all) = (
        share_of_objects(&|k| k.level > level),
        share_of_objects(&|_| true),
    );
    eprintln!("objects: {split:.3} of split voxels, {all:.3} of all");
    assert!(split > 1.5 * all, "split {split:.3} vs all {all:.3}");
    // A share outside [0, 1] is refused.
    let err = fuse(&scene, data.path(), "bad", &options(1.5), None, &|_| {}).unwrap_err();
    assert!(err.to_string().contains("refine share"), "{err}");
}
