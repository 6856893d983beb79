//! `lesv bench`: measures this machine's read bandwidth, then the scan, fusion and
//! memory paths against it, and prints ratios measured in the same run (absolute times
//! swing with load on shared machines; ratios of neighbours do not).
//!
//! - scan: f16 and int8 top-100 scans of N x D random unit features against the
//!   multi-threaded streaming-read floor of the same bytes, numpy/OpenBLAS `F @ q` in f32
//!   (when python3 with numpy is at hand), and the GPU (when one is chosen);
//! - fusion: the synthetic room through `lesv fuse` (stage times, samples/s), the same
//!   room at about 8x the voxels (time per sample and peak RSS ratios), and point-transfer
//!   mIoU with f16 against int8 features;
//! - memory: resident memory of a loaded, idle scene, and the first query after load:
//!   page cache warm, cold, and cold with prefetch (`madvise(WILLNEED)`).
//!
//! `--quick` runs every part at small sizes (under a minute) so CI can keep it working;
//! the checks it makes (GPU equals CPU, int8 near f16) never look at timings.

mod fusion;
mod memory;
mod scan;

use std::path::PathBuf;
use std::time::{Duration, Instant};

use serde::Serialize;

use lesv_gpu::ComputeDevice;

pub use scan::read_floor;

/// What to run.
#[derive(Clone, Debug)]
pub struct BenchOptions {
    pub quick: bool,
    pub device: ComputeDevice,
    /// (voxels, D) of each scan row.
    pub sizes: Vec<(usize, usize)>,
    /// Timed runs per measurement (the median is reported; one warm-up first).
    pub runs: usize,
    /// Python with numpy for the peer comparison (`None`: look for one).
    pub python: Option<PathBuf>,
    pub skip_fusion: bool,
    pub skip_memory: bool,
    /// Where temporary scenes and volumes go (default: the system temp directory).
    pub scratch: Option<PathBuf>,
    /// The `lesv` binary the fusion runs start (one process each, for peak RSS).
    pub lesv: Option<PathBuf>,
}

impl BenchOptions {
    pub fn full() -> BenchOptions {
        BenchOptions {
            quick: false,
            device: ComputeDevice::Auto,
            sizes: [64, 256, 1152]
                .iter()
                .flat_map(|&d| [(1_000_000, d), (4_000_000, d)])
                .collect(),
            runs: 7,
            python: None,
            skip_fusion: false,
            skip_memory: false,
            scratch: None,
            lesv: std::env::current_exe().ok(),
        }
    }

    pub fn quick() -> BenchOptions {
        BenchOptions {
            quick: true,
            sizes: vec![(200_000, 64), (200_000, 256)],
            runs: 3,
            ..BenchOptions::full()
        }
    }
}

/// Everything one run measured.
#[derive(Clone, Debug, Serialize)]
pub struct Report {
    pub machine: Machine,
    pub scan: Vec<scan::ScanRow>,
    pub fusion: Option<fusion::FusionResult>,
    pub memory: Option<memory::MemoryResult>,
    /// Correctness checks made along the way (never about speed).
    pub checks: Vec<Check>,
}

#[derive(Clone, Debug, Serialize)]
pub struct Machine {
    pub cpu: String,
    pub threads: usize,
    pub kernel: &'static str,
    pub gpu: Option<String>,
    pub gpu_is_software: bool,
}

#[derive(Clone, Debug, Serialize)]
pub struct Check {
    pub name: String,
    pub ok: bool,
    pub detail: String,
}

impl Report {
    pub fn failed_checks(&self) -> Vec<&Check> {
        self.checks.iter().filter(|c| !c.ok).collect()
    }
}

/// Runs the benchmark, reporting progress on stderr.
pub fn run(options: &BenchOptions) -> anyhow::Result<Report> {
    let gpu = options.device.resolve()?;
    let machine = Machine {
        cpu: cpu_model(),
        threads: rayon::current_num_threads(),
        kernel: lesv_query::kernel::Isa::detect().name(),
        gpu: gpu.as_ref().map(|g| g.name()),
        gpu_is_software: gpu.as_ref().is_some_and(|g| g.is_software()),
    };
    let scratch = match &options.scratch {
        Some(dir) => tempfile::tempdir_in(dir)?,
        None => tempfile::tempdir()?,
    };
    let mut checks = Vec::new();
    // Fusion first: the scans allocate and free gigabytes, and on a small machine the
    // kernel's reclaim after them slowed the next process's fusion by up to 40 %.
    let fusion = if options.skip_fusion {
        None
    } else {
        Some(fusion::run(
            options,
            scratch.path(),
            gpu.is_some(),
            &mut checks,
        )?)
    };
    let scan = scan::run(options, gpu.clone(), &mut checks)?;
    let memory = if options.skip_memory {
        None
    } else {
        Some(memory::run(options, scratch.path())?)
    };
    Ok(Report {
        machine,
        scan,
        fusion,
        memory,
        checks,
    })
}

/// The table people read.
pub fn print(report: &Report) {
    let m = &report.machine;
    println!(
        "LESV bench: {}, {} threads, CPU kernel {}, GPU {}",
        m.cpu,
        m.threads,
        m.kernel,
        m.gpu.as_deref().unwrap_or("none")
    );
    if m.gpu_is_software {
        println!("  (the GPU is a software adapter: its times say nothing about GPU speed)");
    }
    scan::print(&report.scan);
    if let Some(f) = &report.fusion {
        fusion::print(f);
    }
    if let Some(mem) = &report.memory {
        memory::print(mem);
    }
    println!();
    for c in &report.checks {
        println!(
            "check {:<40} {}  {}",
            c.name,
            if c.ok { "ok" } else { "FAILED" },
            c.detail
        );
    }
}

/// Median of `runs` timed calls after one warm-up.
pub fn median(runs: usize, mut f: impl FnMut()) -> Duration {
    let [t] = medians_interleaved(runs, [&mut f]);
    t
}

/// The medians of several measurements taken in turn (a, b, a, b, ...), so that a
/// ratio between them is not skewed by the machine's state drifting between two blocks
/// of runs (on a shared 2-core machine the read bandwidth alone moves ±15 % over
/// seconds).
pub fn medians_interleaved<const N: usize>(
    runs: usize,
    mut measurements: [&mut dyn FnMut(); N],
) -> [Duration; N] {
    for f in measurements.iter_mut() {
        f();
    }
    let mut times = [(); N].map(|_| Vec::with_capacity(runs.max(1)));
    for _ in 0..runs.max(1) {
        for (f, times) in measurements.iter_mut().zip(&mut times) {
            let t = Instant::now();
            f();
            times.push(t.elapsed());
        }
    }
    times.map(|mut t| {
        t.sort();
        t[t.len() / 2]
    })
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn cpu_model() -> String {
    std::fs::read_to_string("/proc/cpuinfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("model name"))
                .and_then(|l| l.split(':').nth(1))
                .map(|m| m.trim().to_string())
        })
        .unwrap_or_else(|| std::env::consts::ARCH.to_string())
}

/// MemAvailable from /proc/meminfo, bytes.
fn available_memory() -> u64 {
    std::fs::read_to_string("/proc/meminfo")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("MemAvailable:"))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|kb| kb.parse::<u64>().ok())
        })
        .map_or(u64::MAX, |kb| kb * 1024)
}
