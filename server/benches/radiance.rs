//! Radiance-field benchmark: `cargo bench -p lesv-server --bench radiance`.
//!
//! On the synthetic room with depth withheld (48 views of 160 x 120, `lesv demo-scene
//! --no-depth`), measured in this run:
//! - training: iterations/s and rays/s over the default schedule's first 1000
//!   iterations, and the time until the training rays' PSNR (mean of 50 iterations)
//!   first reaches 25 dB;
//! - training's first 600 iterations with each ray kernel (the CPU's, timed inside its
//!   1000, and the GPU's when wgpu finds an adapter: lavapipe, a software one, where
//!   there is no GPU), and each one's time to 25 dB;
//! - one training iteration's batch of rays forward and backward through each kernel,
//!   with their largest differences;
//! - the forward pass alone, Rust against a numpy implementation of the same formulas
//!   (trilinear corner density, exp-linear, per-step alpha compositing) on the same rays
//!   and the same voxel chords, with the largest colour difference between the two (the
//!   check that they compute the same thing).
//!
//! The numpy peer needs `python3` with numpy (`.tools/venv/bin/python` from
//! `scripts/setup-tools`, else the system's); without one its rows are skipped.

use std::path::{Path, PathBuf};
use std::time::Instant;

use lesv_radiance::{
    CpuKernel, Forward, HitGrad, OutputGrad, RayBatch, RayKernel, RenderVoxel, Target, Trainer,
    reconstruct, render, trace,
};
use lesv_scene::npy;

mod common;

use common::lesv;

/// The peer: the same forward pass over padded hit lists, vectorised.
const NUMPY_FORWARD: &str = r#"
import sys, time, numpy as np
d = sys.argv[1]
centre = np.load(d + "/centre.npy"); size = np.load(d + "/size.npy")
density = np.load(d + "/density.npy"); rgb = np.load(d + "/rgb.npy")
origin = np.load(d + "/origin.npy"); direction = np.load(d + "/dir.npy")
voxel = np.load(d + "/hit_voxel.npy"); a = np.load(d + "/hit_a.npy"); b = np.load(d + "/hit_b.npy")
samples = int(sys.argv[2])
corner_bits = np.array([[c >> 2 & 1, c >> 1 & 1, c & 1] for c in range(8)], dtype=np.float32)
def forward():
    valid = voxel >= 0
    v = np.where(valid, voxel, 0)
    step = (b - a) / samples                                  # (R, H)
    k = (np.arange(samples, dtype=np.float32) + 0.5)          # (S,)
    t = a[..., None] + k * step[..., None]                    # (R, H, S)
    p = origin[:, None, None, :] + t[..., None] * direction[:, None, None, :]
    lo = centre[v] - 0.5 * size[v][..., None]                 # (R, H, 3)
    q = (p - lo[:, :, None, :]) / size[v][:, :, None, None]   # (R, H, S, 3)
    w = np.prod(np.where(corner_bits == 1, q[..., None, :], 1 - q[..., None, :]), axis=-1)  # (R,H,S,8)
    raw = np.einsum("rhsc,rhc->rhs", w, density[v])
    act = np.where(raw > 1.1, raw, np.exp(0.9090909 * raw - 0.9046898))
    optical = 100.0 * step[..., None] * act * valid[..., None]
    voxel_alpha = 1 - np.exp(-optical.sum(-1))
    optical = np.where((voxel_alpha < 1e-5)[..., None], 0.0, optical)
    alpha = np.minimum(1 - np.exp(-optical), 0.99999).reshape(len(v), -1)  # (R, H*S)
    keep = np.cumprod(1 - alpha, axis=1)
    before = np.concatenate([np.ones((len(v), 1), np.float32), keep[:, :-1]], axis=1)
    weight = (before * alpha).reshape(len(v), -1, samples).sum(-1)  # (R, H)
    return np.einsum("rh,rhc->rc", weight, rgb[v] * valid[..., None])
forward()
runs = 3
start = time.perf_counter()
for _ in range(runs):
    colour = forward()
ms = (time.perf_counter() - start) / runs * 1000
np.save(d + "/numpy_colour.npy", colour.astype(np.float32))
print(ms)
"#;

fn python_with_numpy() -> Option<PathBuf> {
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    [
        repo.join(".tools/venv/bin/python"),
        PathBuf::from("python3"),
    ]
    .into_iter()
    .find(|p| {
        std::process::Command::new(p)
            .args(["-c", "import numpy"])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

fn main() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path().join("room");
    eprintln!("building the depth-free room ...");
    lesv(&[
        "demo-scene",
        "--out",
        dir.to_str().unwrap(),
        "--frames",
        "48",
        "--width",
        "160",
        "--height",
        "120",
        "--no-depth",
    ]);
    let scene = lesv_scene::read_scene(&dir).unwrap();
    let images: Vec<Vec<[u8; 3]>> = scene
        .frames
        .iter()
        .map(|f| f.load_rgb().unwrap().data)
        .collect();
    let targets: Vec<Target> = scene
        .frames
        .iter()
        .zip(&images)
        .map(|(frame, rgb)| Target {
            frame,
            rgb,
            prior: None,
        })
        .collect();
    let options = lesv_radiance::ReconstructOptions::default();
    let root = reconstruct::initial_bound(&scene.frames, None, options.bound_scale);
    let field = reconstruct::initial_field(
        &scene.frames,
        root,
        options.init_level,
        options.sh_degree,
        options.density_init,
    );
    let rays_per_iteration = options.train.patches * (options.train.patch as usize).pow(2);
    // The CPU kernel over the first 1000 iterations, the GPU's (when there is one) over
    // the first 600, from the same start; both compared over their first 600.
    let mut trainer = Trainer::new(field.clone(), &targets, options.train.clone(), 0);
    let cpu = timed_training(&mut trainer, 1000);
    let (iterations, seconds) = (1000, cpu.seconds);
    println!(
        "training, {iterations} iterations of {rays_per_iteration} rays: {:.1} iterations/s, {:.0} rays/s ({} voxels at the end)",
        iterations as f64 / seconds,
        (iterations * rays_per_iteration) as f64 / seconds,
        trainer.field().len()
    );
    match cpu.to_25db {
        Some((s, i)) => println!(
            "time to 25 dB (training rays, mean of 50 iterations): {s:.1} s (iteration {i})"
        ),
        None => println!("25 dB not reached in {iterations} iterations"),
    }
    let gpu = lesv_gpu::ComputeDevice::Gpu.resolve().ok().flatten();
    let mut rows = vec![("cpu".to_string(), cpu)];
    if let Some(gpu) = &gpu {
        let kernel = lesv_radiance::gpu::GpuKernel::new(gpu.clone());
        let name = kernel.name();
        let mut on_gpu = Trainer::new(field.clone(), &targets, options.train.clone(), 0)
            .with_kernel(Box::new(kernel));
        rows.push((name, timed_training(&mut on_gpu, FIRST)));
    }
    for (name, run) in &rows {
        let reached = match run.to_25db {
            Some((s, i)) => format!("25 dB after {s:.1} s (iteration {i})"),
            None => "25 dB not reached".into(),
        };
        let rate = FIRST as f64 / run.first_seconds;
        println!(
            "training through the {name} kernel, first {FIRST} iterations: {rate:.1} iterations/s, {:.0} rays/s; {reached}",
            rate * rays_per_iteration as f64
        );
    }
    if let [(_, cpu), (_, gpu)] = &rows[..] {
        println!(
            "  GPU kernel / CPU kernel, iterations/s: {:.2}x",
            cpu.first_seconds / gpu.first_seconds
        );
    }

    // The forward pass on the trained field: every 4th pixel of 8 views.
    let field = trainer.into_field();
    let voxels = field.render_voxels();
    let leaves = field.leaf_index();
    let samples = options.train.samples;
    let mut rays = Vec::new();
    for frame in scene.frames.iter().step_by(6) {
        for row in (0..frame.intrinsics.height).step_by(2) {
            for col in (0..frame.intrinsics.width).step_by(2) {
                rays.push(lesv_radiance::pixel_ray(frame, col, row));
            }
        }
    }
    let hit_lists: Vec<_> = rays.iter().map(|r| leaves.hits(&voxels, r)).collect();
    let started = Instant::now();
    let walked: Vec<_> = rays.iter().map(|r| leaves.hits(&voxels, r)).collect();
    let walk_ms = started.elapsed().as_secs_f64() * 1000.0;
    assert_eq!(walked.len(), hit_lists.len());
    let started = Instant::now();
    let colours: Vec<[f32; 3]> = rays
        .iter()
        .zip(&hit_lists)
        .map(|(r, h)| render(&voxels, h, r, samples, [0.0; 3]).colour)
        .collect();
    let rust_ms = started.elapsed().as_secs_f64() * 1000.0;
    // Same steps through `trace`, as training runs them (a consistency check).
    let traced = trace(&voxels, &hit_lists[0], &rays[0], samples).render(
        &hit_lists[0]
            .iter()
            .map(|h| voxels[h.voxel].rgb)
            .collect::<Vec<_>>(),
        [0.0; 3],
        None,
    );
    assert_eq!(traced.colour, colours[0]);
    println!(
        "forward pass, {} rays (one thread): octree walk {walk_ms:.1} ms, compositing {rust_ms:.1} ms ({:.0} rays/s)",
        rays.len(),
        rays.len() as f64 / (rust_ms / 1000.0)
    );
    kernel_rows(&voxels, &rays, &hit_lists, samples, gpu);
    let Some(python) = python_with_numpy() else {
        println!("numpy peer: skipped (no python3 with numpy)");
        return;
    };
    let out = tmp.path().join("forward");
    std::fs::create_dir_all(&out).unwrap();
    let longest = hit_lists.iter().map(Vec::len).max().unwrap_or(1).max(1);
    let (n, h) = (rays.len(), longest);
    let (mut hv, mut ha, mut hb) = (vec![-1i32; n * h], vec![0f32; n * h], vec![0f32; n * h]);
    for (r, list) in hit_lists.iter().enumerate() {
        for (k, hit) in list.iter().enumerate() {
            hv[r * h + k] = hit.voxel as i32;
            ha[r * h + k] = hit.a;
            hb[r * h + k] = hit.b;
        }
    }
    let flat3 = |v: Vec<[f32; 3]>| v.into_iter().flatten().collect::<Vec<f32>>();
    let m = voxels.len();
    npy::write_f32(
        &out.join("centre.npy"),
        &[m, 3],
        &flat3(voxels.iter().map(|v| v.centre.to_array()).collect()),
    )
    .unwrap();
    npy::write_f32(
        &out.join("size.npy"),
        &[m],
        &voxels.iter().map(|v| v.size).collect::<Vec<_>>(),
    )
    .unwrap();
    npy::write_f32(
        &out.join("density.npy"),
        &[m, 8],
        &voxels.iter().flat_map(|v| v.density).collect::<Vec<_>>(),
    )
    .unwrap();
    npy::write_f32(
        &out.join("rgb.npy"),
        &[m, 3],
        &flat3(voxels.iter().map(|v| v.rgb).collect()),
    )
    .unwrap();
    npy::write_f32(
        &out.join("origin.npy"),
        &[n, 3],
        &flat3(rays.iter().map(|r| r.origin.to_array()).collect()),
    )
    .unwrap();
    npy::write_f32(
        &out.join("dir.npy"),
        &[n, 3],
        &flat3(rays.iter().map(|r| r.dir.to_array()).collect()),
    )
    .unwrap();
    npy::write_i32(&out.join("hit_voxel.npy"), &[n, h], &hv).unwrap();
    npy::write_f32(&out.join("hit_a.npy"), &[n, h], &ha).unwrap();
    npy::write_f32(&out.join("hit_b.npy"), &[n, h], &hb).unwrap();
    let result = std::process::Command::new(&python)
        .args([
            "-c",
            NUMPY_FORWARD,
            out.to_str().unwrap(),
            &samples.to_string(),
        ])
        .output()
        .unwrap();
    assert!(
        result.status.success(),
        "numpy peer failed: {}",
        String::from_utf8_lossy(&result.stderr)
    );
    let numpy_ms: f64 = String::from_utf8_lossy(&result.stdout)
        .trim()
        .parse()
        .unwrap();
    let theirs = npy::read_f32(&out.join("numpy_colour.npy")).unwrap();
    let worst = colours
        .iter()
        .flatten()
        .zip(&theirs.data)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    println!(
        "numpy peer, same rays and chords: {numpy_ms:.1} ms; Rust (one thread) is {:.1}x faster; largest colour difference {worst:.2e}",
        numpy_ms / rust_ms
    );
}

/// Iterations over which the kernels' training speeds are compared.
const FIRST: usize = 600;

/// How a training run went: seconds for its first [`FIRST`] iterations and in all, and
/// when the training rays' PSNR (mean of 50 iterations) first reached 25 dB (seconds,
/// iteration).
struct TimedTraining {
    first_seconds: f64,
    seconds: f64,
    to_25db: Option<(f64, usize)>,
}

/// Runs `iterations` (at least [`FIRST`]) of `trainer`, timed.
fn timed_training(trainer: &mut Trainer, iterations: usize) -> TimedTraining {
    let started = Instant::now();
    let (mut recent, mut to_25db, mut first_seconds) = (Vec::new(), None, 0.0);
    for n in 1..=iterations {
        let status = trainer.step().unwrap();
        recent.push(status.psnr);
        if recent.len() > 50 {
            recent.remove(0);
        }
        let mean = recent.iter().sum::<f32>() / recent.len() as f32;
        if to_25db.is_none() && recent.len() == 50 && mean >= 25.0 {
            to_25db = Some((started.elapsed().as_secs_f64(), status.iteration));
        }
        if n == FIRST {
            first_seconds = started.elapsed().as_secs_f64();
        }
    }
    TimedTraining {
        first_seconds,
        seconds: started.elapsed().as_secs_f64(),
        to_25db,
    }
}

/// One training iteration's worth of rays (4 096) forward and backward through each
/// kernel: the best of 3 runs each, and how far the GPU's results are from the CPU's.
fn kernel_rows(
    voxels: &[RenderVoxel],
    rays: &[lesv_radiance::Ray],
    hit_lists: &[Vec<lesv_radiance::Hit>],
    samples: usize,
    gpu: Option<std::sync::Arc<lesv_gpu::Gpu>>,
) {
    let mut batch = RayBatch::new();
    for (ray, hits) in rays.iter().zip(hit_lists).take(4096) {
        let colours: Vec<[f32; 3]> = hits.iter().map(|h| voxels[h.voxel].rgb).collect();
        batch.push(*ray, hits, &colours);
    }
    let grads = vec![
        OutputGrad {
            colour: [1e-3, -1e-3, 5e-4],
            depth: 1e-4,
            transmittance: -1e-4,
            distortion: 1e-4,
            ascending: 1e-4,
        };
        batch.len()
    ];
    let run = |kernel: &dyn RayKernel| {
        let (mut forward_ms, mut backward_ms) = (f64::MAX, f64::MAX);
        let mut result: Option<(Forward, Vec<HitGrad>)> = None;
        for _ in 0..3 {
            let started = Instant::now();
            let traced = kernel.trace(voxels, &batch, samples, [0.0; 3]).unwrap();
            forward_ms = forward_ms.min(started.elapsed().as_secs_f64() * 1000.0);
            let started = Instant::now();
            let per_hit = traced.backward(&grads).unwrap();
            backward_ms = backward_ms.min(started.elapsed().as_secs_f64() * 1000.0);
            result = Some((traced.forward().clone(), per_hit));
        }
        println!(
            "ray kernel {}: {} rays, {} hits: forward {forward_ms:.1} ms, backward {backward_ms:.1} ms ({:.0} rays/s both ways)",
            kernel.name(),
            batch.len(),
            batch.hits.len(),
            batch.len() as f64 / ((forward_ms + backward_ms) / 1000.0)
        );
        (forward_ms + backward_ms, result.unwrap())
    };
    let (cpu_ms, (cpu_forward, cpu_grads)) = run(&CpuKernel);
    let Some(gpu) = gpu else {
        println!("GPU kernel: skipped (no wgpu adapter)");
        return;
    };
    let (gpu_ms, (gpu_forward, gpu_grads)) = run(&lesv_radiance::gpu::GpuKernel::new(gpu));
    let colour = cpu_forward
        .outputs
        .iter()
        .zip(&gpu_forward.outputs)
        .flat_map(|(a, b)| (0..3).map(move |c| (a.colour[c] - b.colour[c]).abs()))
        .fold(0.0f32, f32::max);
    let largest = cpu_grads
        .iter()
        .flat_map(|g| g.density)
        .fold(0.0f32, |m, d| m.max(d.abs()));
    let density = cpu_grads
        .iter()
        .zip(&gpu_grads)
        .flat_map(|(a, b)| (0..8).map(move |k| (a.density[k] - b.density[k]).abs()))
        .fold(0.0f32, f32::max);
    println!(
        "  CPU / GPU time: {:.2}x; largest colour difference {colour:.1e}, largest density-gradient difference {:.1e} of the largest gradient",
        cpu_ms / gpu_ms,
        density / largest.max(f32::MIN_POSITIVE)
    );
}
