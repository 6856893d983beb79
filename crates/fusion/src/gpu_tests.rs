//! GPU kernels against their CPU siblings, on whatever adapter exists (lavapipe in CI).
//! A test skips, saying so, only when there is no adapter at all; with
//! `LESV_REQUIRE_GPU=1` (set by .ci/run) a missing adapter fails instead.

use crate::{FusionOptions, fuse};
use lesv_gpu::{ComputeDevice, adapter_for_test};
use lesv_query::SceneIndex;
use lesv_scene::read_scene;
use lesv_synthetic::{self as synthetic, SyntheticOptions};
use lesv_volume::Volume;

#[test]
fn gpu_fusion_equals_cpu_fusion_on_the_synthetic_room() {
    let Some(_gpu) = adapter_for_test("gpu fusion") else {
        return;
    };
    let scene_dir = tempfile::tempdir().unwrap();
    let data = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 10,
            gt_density: 50.0,
            // Each view's depth off by its own scale: the fitted scales differ from 1, so
            // the kernel's scaled depth and edge-aware taps are checked too.
            depth_faults: synthetic::DepthFaults {
                scale_error: 0.03,
                ..Default::default()
            },
            ..Default::default()
        },
    )
    .unwrap();
    let scene = read_scene(scene_dir.path()).unwrap();
    let run = |id: &str, device: ComputeDevice| {
        let options = FusionOptions {
            batch_voxels: 6000,
            device,
            ..Default::default()
        };
        let report = fuse(&scene, data.path(), id, &options, None, &|_| {}).unwrap();
        (report, Volume::open(&data.path().join(id)).unwrap())
    };
    let (cpu_report, cpu) = run("cpu", ComputeDevice::Cpu);
    let (gpu_report, gpu) = run("gpu", ComputeDevice::Gpu);
    assert_eq!(cpu_report.device, "cpu");
    assert_ne!(gpu_report.device, "cpu");
    assert!(cpu.shards().len() > 1, "several batches");
    // Projection runs in f32 on the GPU and f64 on the CPU: a sample whose pixel lies on
    // a raster boundary may land one pixel over, so a few voxels may differ in detail.
    // The GPU run renders its own mesh depth too (the geometry backend's kernels, each
    // checked on its own below): a pixel whose coverage flips at a mesh edge changes its
    // confidence, and with it the voxels that see it there.
    let samples = (cpu_report.samples as f64, gpu_report.samples as f64);
    assert!(
        (samples.0 - samples.1).abs() <= samples.0 * 1e-3,
        "samples {samples:?}"
    );
    let (mut voxels, mut close) = (0usize, 0usize);
    let cpu_keys: Vec<u64> = cpu
        .shards()
        .iter()
        .flat_map(|s| s.keys().to_vec())
        .collect();
    let gpu_keys: Vec<u64> = gpu
        .shards()
        .iter()
        .flat_map(|s| s.keys().to_vec())
        .collect();
    let shared = cpu_keys
        .iter()
        .filter(|k| gpu_keys.binary_search(k).is_ok())
        .count();
    assert!(
        shared as f64 >= cpu_keys.len() as f64 * 0.999,
        "{shared} of {} voxels in both",
        cpu_keys.len()
    );
    let gpu_index = SceneIndex::build(gpu);
    let cpu_index = SceneIndex::build(cpu);
    for (g, key) in cpu_keys.iter().enumerate() {
        let Ok(h) = gpu_keys.binary_search(key) else {
            continue;
        };
        voxels += 1;
        let (a, b) = (cpu_index.feature(g), gpu_index.feature(h));
        // f16 storage: half an ulp at 1 is 2.4e-4; allow a few.
        if a.iter().zip(&b).all(|(x, y)| (x - y).abs() <= 2e-3) {
            close += 1;
        }
    }
    eprintln!("{close} of {voxels} voxels agree to f16 tolerance; samples {samples:?}");
    assert!(
        close as f64 >= voxels as f64 * 0.995,
        "{close} of {voxels} voxels agree to f16 tolerance"
    );
}

/// Both geometry backends over the same marked levels of the synthetic room: the TSDF
/// sums per corner, then the blended field's mesh rendered into every view (whole and
/// through a window), depth and incidence. The GPU projects in f32 where the CPU uses
/// f64, so a corner or pixel centre on a raster boundary may land one pixel over: a
/// small share may differ, the rest must agree to f32 rounding.
#[test]
fn gpu_tsdf_integration_and_mesh_depth_equal_the_cpu_on_the_synthetic_room() {
    use crate::geometry_backend::{
        CpuGeometry, GeometryBackend, GpuGeometry, RasterView, Rendered,
    };
    use lesv_geometry::{self as geometry, CellBox, GeometryOptions, Window};

    let Some(gpu) = adapter_for_test("gpu geometry") else {
        return;
    };
    let scene_dir = tempfile::tempdir().unwrap();
    synthetic::generate(
        scene_dir.path(),
        &SyntheticOptions {
            frames: 8,
            ..Default::default()
        },
    )
    .unwrap();
    let scene = read_scene(scene_dir.path()).unwrap();
    let depths: Vec<_> = scene
        .frames
        .iter()
        .map(|f| f.load_depth().unwrap())
        .collect();
    let options = GeometryOptions::default();
    let origin = glam::DVec3::new(-0.1, -0.1, -0.1);
    let marked = || {
        let mut levels = geometry::tsdf_levels(origin, 0.05, &options, CellBox::ALL, None);
        for (frame, depth) in scene.frames.iter().zip(&depths) {
            levels.iter_mut().for_each(|l| l.allocate(frame, depth));
        }
        levels.iter_mut().for_each(|l| l.prepare());
        levels
    };
    let backends: [Box<dyn GeometryBackend>; 2] =
        [Box::new(CpuGeometry), Box::new(GpuGeometry::new(gpu))];
    let integrated: Vec<Vec<geometry::TsdfGrid>> = backends
        .iter()
        .map(|backend| {
            let mut levels = marked();
            let mut batch = backend.begin_tsdf(&mut levels).unwrap();
            // In groups of three, as fusion adds them.
            let views: Vec<_> = scene.frames.iter().zip(&depths).collect();
            for group in views.chunks(3) {
                batch.add_views(group).unwrap();
            }
            batch.finish().unwrap();
            levels
        })
        .collect();
    let (mut corners, mut same) = (0usize, 0usize);
    for (cpu, gpu) in integrated[0].iter().zip(&integrated[1]) {
        let ((c0, phi0, w0), (c1, phi1, w1)) = (cpu.parts(), gpu.parts());
        assert_eq!(c0, c1, "the same corners");
        corners += c0.len();
        same += (0..c0.len())
            .filter(|&i| w0[i] == w1[i] && (phi0[i] - phi1[i]).abs() <= 1e-4 * w0[i].max(1.0))
            .count();
    }
    let seen: f32 = integrated[1].iter().flat_map(|l| l.parts().2).sum();
    eprintln!("tsdf: {same} of {corners} corners agree; {seen} corner-views");
    assert!(seen > corners as f32, "the views reached the corners");
    assert!(
        same as f64 >= corners as f64 * 0.999,
        "{same} of {corners} corners agree"
    );

    let field = geometry::blend_levels(&integrated[0], options.tau_q, options.temperature);
    let mesh = geometry::surface_nets(&field, origin);
    assert!(mesh.triangles.len() > 1000, "a mesh to render");
    let mut views = Vec::new();
    for (frame, depth) in scene.frames.iter().zip(&depths) {
        let (w, h) = (depth.width, depth.height);
        views.push(RasterView {
            frame,
            width: w,
            height: h,
            window: Window::full(w, h),
        });
        views.push(RasterView {
            frame,
            width: w,
            height: h,
            window: Window {
                x0: w / 5,
                y0: h / 3,
                width: w / 2,
                height: h / 3,
            },
        });
    }
    let rendered: Vec<Vec<Rendered>> = backends
        .iter()
        .map(|b| b.mesh_depth(&mesh).unwrap().render(&views, true).unwrap())
        .collect();
    let (mut pixels, mut covered, mut agree) = (0usize, 0usize, 0usize);
    for ((d0, i0), (d1, i1)) in rendered[0].iter().zip(&rendered[1]) {
        let (i0, i1) = (i0.as_ref().unwrap(), i1.as_ref().unwrap());
        assert_eq!(d0.len(), d1.len());
        for p in 0..d0.len() {
            pixels += 1;
            covered += usize::from(d0[p].is_finite());
            let depth_agrees =
                (d0[p].is_nan() && d1[p].is_nan()) || (d0[p] - d1[p]).abs() <= 1e-4 * d0[p].abs();
            let incidence_agrees =
                (i0[p].is_nan() && i1[p].is_nan()) || (i0[p] - i1[p]).abs() <= 1e-3;
            agree += usize::from(depth_agrees && incidence_agrees);
        }
    }
    eprintln!("mesh depth: {agree} of {pixels} pixels agree, {covered} covered");
    assert!(
        covered as f64 > pixels as f64 * 0.5,
        "the mesh fills the views"
    );
    assert!(
        agree as f64 >= pixels as f64 * 0.998,
        "{agree} of {pixels} pixels agree"
    );
}
