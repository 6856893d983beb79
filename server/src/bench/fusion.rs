//! Fusion rows: the synthetic room through the real `lesv fuse` (one process per run,
//! so each peak RSS is its own), at 1x and about 8x the voxels, f16 and int8, CPU and GPU.

use std::path::Path;
use std::process::Command;

use serde::Serialize;

use super::{BenchOptions, Check};
use lesv_query::SceneIndex;
use lesv_volume::Volume;

#[derive(Clone, Debug, Serialize)]
pub struct FusionRun {
    pub label: String,
    pub frames: u64,
    /// Feature width.
    pub dim: usize,
    pub voxels: u64,
    pub samples: u64,
    /// Geometry and fusion together, as `lesv fuse` reports it (for the room: the median
    /// of three runs, one with `--quick`).
    pub seconds: f64,
    pub stage_seconds: Vec<(String, f64)>,
    /// Peak RSS of the process (for the room: the lowest of its runs).
    pub peak_rss_bytes: u64,
    pub device: String,
    /// Spatial tiles the scene was fused in.
    pub tiles: u64,
    /// Point-transfer mIoU on the room's ground truth, 0..1.
    pub miou: f64,
}

impl FusionRun {
    fn stage(&self, name: &str) -> f64 {
        self.stage_seconds
            .iter()
            .find(|(s, _)| s == name)
            .map_or(0.0, |(_, t)| *t)
    }

    /// Samples per second of the fusing stage.
    pub fn samples_per_second(&self) -> f64 {
        self.samples as f64 / self.stage(lesv_fusion::Stage::Fusing.name()).max(1e-9)
    }
}

#[derive(Clone, Debug, Serialize)]
pub struct FusionResult {
    pub room: FusionRun,
    pub room_int8: FusionRun,
    pub room_gpu: Option<FusionRun>,
    pub large: FusionRun,
    /// (seconds / sample) at 8x over the same at 1x: 1.0 = linear in voxels x views.
    pub time_per_sample_ratio: f64,
    pub voxel_ratio: f64,
    pub peak_rss_ratio: f64,
    /// f16 mIoU - int8 mIoU, in mIoU points (0..100).
    pub int8_miou_drop: f64,
    /// What the room's fusing stage could reach at most, at its D.
    pub floors: FusingFloors,
}

/// Two ceilings on the fusing stage's samples/s (a sample: one voxel seen in one view,
/// four feature taps blended into the voxel's sums).
#[derive(Clone, Debug, Serialize)]
pub struct FusingFloors {
    pub dim: usize,
    /// The tap blend alone (`lesv_fusion::taps::add_taps`) with its rows in cache, on
    /// every thread: the arithmetic ceiling.
    pub blend_samples_per_second: f64,
    /// The streaming-read floor's bytes/s over the `8 D` bytes a sample moves (its sums
    /// row read and written back): the memory ceiling when the sums are out of cache.
    pub sums_samples_per_second: f64,
}

impl FusingFloors {
    fn measure(dim: usize) -> FusingFloors {
        use rayon::prelude::*;
        let map = lesv_scene::FeatureMap {
            width: 2,
            height: 2,
            dim,
            data: (0..4 * dim)
                .map(|i| half::f16::from_f32((i % 7) as f32 * 0.1))
                .collect(),
        };
        let taps = map.bilinear_taps(1.0, 1.0, 2, 2);
        let per_thread = 400_000usize;
        let threads = rayon::current_num_threads();
        let started = std::time::Instant::now();
        let sink: f32 = (0..threads)
            .into_par_iter()
            .map(|_| {
                let mut out = vec![0f32; dim];
                for _ in 0..per_thread {
                    lesv_fusion::taps::add_taps(&map, taps, 1e-6, &mut out);
                }
                out[0]
            })
            .sum();
        let blend = (threads * per_thread) as f64 / started.elapsed().as_secs_f64();
        std::hint::black_box(sink);
        let bytes = vec![1u8; 256 << 20];
        let started = std::time::Instant::now();
        std::hint::black_box(super::read_floor(&bytes));
        let bandwidth = bytes.len() as f64 / started.elapsed().as_secs_f64();
        FusingFloors {
            dim,
            blend_samples_per_second: blend,
            sums_samples_per_second: bandwidth / (8 * dim) as f64,
        }
    }
}

fn lesv(binary: &Path, args: &[&str]) -> anyhow::Result<String> {
    let out = Command::new(binary).args(args).output()?;
    if !out.status.success() {
        anyhow::bail!(
            "lesv {}: {}",
            args.join(" "),
            String::from_utf8_lossy(&out.stderr).trim()
        );
    }
    Ok(String::from_utf8(out.stdout)?)
}

fn fuse(
    binary: &Path,
    scene: &Path,
    data: &Path,
    label: &str,
    extra: &[&str],
) -> anyhow::Result<FusionRun> {
    eprintln!("fusion: {label} ...");
    let mut args = vec![
        "fuse",
        scene.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--scene-id",
        label,
        "--force",
        "--json",
    ];
    args.extend_from_slice(extra);
    let report: serde_json::Value = serde_json::from_str(&lesv(binary, &args)?)?;
    let index = SceneIndex::build(Volume::open(&data.join("scenes").join(label))?);
    let number = |k: &str| report[k].as_f64().unwrap_or(0.0);
    Ok(FusionRun {
        label: label.into(),
        frames: number("frames") as u64,
        dim: number("feature_dim") as usize,
        voxels: number("voxel_count") as u64,
        samples: number("samples") as u64,
        seconds: number("seconds"),
        stage_seconds: serde_json::from_value(report["stage_seconds"].clone()).unwrap_or_default(),
        peak_rss_bytes: number("peak_rss_bytes") as u64,
        device: report["device"].as_str().unwrap_or("cpu").into(),
        tiles: number("tiles") as u64,
        miou: lesv_eval::ground_truth_miou(scene, &index)?,
    })
}

/// The room fused `runs` times (its time is under a second, so one run is at the mercy
/// of whatever else the machine does): the run of median time, with the lowest peak RSS
/// of all runs, so that the 8x run's RSS ratio is not flattered by an unlucky room.
fn fuse_median(binary: &Path, room: &Path, data: &Path, runs: usize) -> anyhow::Result<FusionRun> {
    let mut all = (0..runs.max(1))
        .map(|_| fuse(binary, room, data, "room", &["--device", "cpu"]))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let lowest_rss = all.iter().map(|r| r.peak_rss_bytes).min().unwrap_or(0);
    all.sort_by(|a, b| a.seconds.total_cmp(&b.seconds));
    let mut median = all.swap_remove(all.len() / 2);
    median.peak_rss_bytes = lowest_rss;
    Ok(median)
}

pub fn run(
    options: &BenchOptions,
    scratch: &Path,
    has_gpu: bool,
    checks: &mut Vec<Check>,
) -> anyhow::Result<FusionResult> {
    let binary = options
        .lesv
        .clone()
        .ok_or_else(|| anyhow::anyhow!("the fusion bench needs the lesv binary"))?;
    let (room, large) = (scratch.join("room"), scratch.join("room-8x"));
    let data = scratch.join("data");
    eprintln!("fusion: writing the synthetic rooms ...");
    lesv(&binary, &["demo-scene", "--out", room.to_str().unwrap()])?;
    // About 8x the voxels: a voxel edge 1/sqrt(8) as long over twice the pixels, twice
    // the frames (the quick run: the same voxels, fewer frames and pixels).
    let (frames, width, height) = if options.quick {
        ("24", "256", "192")
    } else {
        ("96", "384", "288")
    };
    lesv(
        &binary,
        &[
            "demo-scene",
            "--out",
            large.to_str().unwrap(),
            "--frames",
            frames,
            "--width",
            width,
            "--height",
            height,
        ],
    )?;
    let base = fuse_median(&binary, &room, &data, if options.quick { 1 } else { 3 })?;
    let room_voxel_size = Volume::open(&data.join("scenes/room"))?
        .manifest()
        .provenance["voxel_size"]
        .as_f64()
        .unwrap_or(0.026);
    let room_int8 = fuse(
        &binary,
        &room,
        &data,
        "room-int8",
        &["--device", "cpu", "--feature-encoding", "int8"],
    )?;
    let room_gpu = if has_gpu {
        let run = fuse(&binary, &room, &data, "room-gpu", &["--device", "gpu"])?;
        checks.push(Check {
            name: "gpu fusion mIoU = cpu fusion mIoU".into(),
            ok: (run.miou - base.miou).abs() < 0.005,
            detail: format!("{:.2} vs {:.2} mIoU", run.miou * 100.0, base.miou * 100.0),
        });
        Some(run)
    } else {
        None
    };
    let fine = format!("{:.5}", room_voxel_size / 8f64.sqrt());
    let eight = fuse(
        &binary,
        &large,
        &data,
        "room-8x",
        &["--device", "cpu", "--voxel-size", &fine],
    )?;
    let drop = (base.miou - room_int8.miou) * 100.0;
    checks.push(Check {
        name: "int8 point-transfer mIoU within 0.5 of f16".into(),
        ok: drop <= 0.5,
        detail: format!(
            "f16 {:.2}, int8 {:.2} mIoU",
            base.miou * 100.0,
            room_int8.miou * 100.0
        ),
    });
    let floors = FusingFloors::measure(base.dim);
    Ok(FusionResult {
        floors,
        time_per_sample_ratio: (eight.seconds / eight.samples as f64)
            / (base.seconds / base.samples as f64),
        voxel_ratio: eight.voxels as f64 / base.voxels as f64,
        peak_rss_ratio: eight.peak_rss_bytes as f64 / base.peak_rss_bytes.max(1) as f64,
        int8_miou_drop: drop,
        room: base,
        room_int8,
        room_gpu,
        large: eight,
    })
}

pub fn print(f: &FusionResult) {
    println!();
    println!("fusion: synthetic room, D = 64 (seconds are geometry and fusion together)");
    let mut runs = vec![&f.room, &f.room_int8];
    runs.extend(f.room_gpu.as_ref());
    runs.push(&f.large);
    println!(
        "{:>10} {:>6} {:>8} {:>9} {:>6} {:>8} {:>12} {:>9} {:>7}  device",
        "run", "frames", "voxels", "samples", "tiles", "seconds", "samples/s", "peak MiB", "mIoU"
    );
    for r in &runs {
        println!(
            "{:>10} {:>6} {:>8} {:>9} {:>6} {:>8.3} {:>12.3e} {:>9.0} {:>7.2}  {}",
            r.label,
            r.frames,
            r.voxels,
            r.samples,
            r.tiles,
            r.seconds,
            r.samples_per_second(),
            r.peak_rss_bytes as f64 / 1048576.0,
            r.miou * 100.0,
            r.device
        );
    }
    let stages: Vec<String> = f
        .room
        .stage_seconds
        .iter()
        .map(|(s, t)| format!("{s} {t:.3}"))
        .collect();
    println!("  room stages (s): {}", stages.join(", "));
    println!(
        "  8x run: {:.2}x the voxels, time per sample {:.2}x (1.0 = linear), peak RSS {:.2}x",
        f.voxel_ratio, f.time_per_sample_ratio, f.peak_rss_ratio
    );
    println!("  int8 mIoU drop: {:.2} points", f.int8_miou_drop);
    let (fl, rate) = (&f.floors, f.room.samples_per_second());
    println!(
        "  room fusing {rate:.3e} samples/s at D = {}: {:.3} of the tap blend's in-cache rate ({:.3e}/s, the arithmetic ceiling), {:.3} of the sums rows' read-floor rate ({:.3e}/s, the memory ceiling)",
        fl.dim,
        rate / fl.blend_samples_per_second,
        fl.blend_samples_per_second,
        rate / fl.sums_samples_per_second,
        fl.sums_samples_per_second
    );
}
