//! Scan rows: the read floor, the f16 and int8 kernels, numpy, and the GPU, per size.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;

use half::f16;
use rayon::prelude::*;
use serde::Serialize;

use super::{BenchOptions, Check, available_memory, median, medians_interleaved, ms};
use lesv_gpu::Gpu;
use lesv_query::gpu::GpuFeatures;
use lesv_query::{Budget, CpuScan, ScanSource, ScoreMode, Selection, cosines_in, search_in};
use lesv_volume::{FeatureRows, quantize_row};

/// One size, every kernel. Times are medians in milliseconds; `None` = not run (with
/// the reason in `skipped`).
#[derive(Clone, Debug, Serialize)]
pub struct ScanRow {
    pub voxels: usize,
    pub dim: usize,
    pub f16_bytes: usize,
    pub floor_ms: f64,
    pub floor_gb_s: f64,
    /// Streaming top-100, cosine.
    pub f16_top_ms: f64,
    /// Every score materialised (what `Similarity` with no selection needs).
    pub f16_all_ms: f64,
    pub int8_floor_ms: Option<f64>,
    pub int8_top_ms: Option<f64>,
    pub numpy_f32_ms: Option<f64>,
    pub gpu_ms: Option<f64>,
    /// floor / f16 scan: 1.0 = at the bandwidth floor.
    pub f16_efficiency: f64,
    pub int8_efficiency: Option<f64>,
    /// numpy f32 / f16 scan.
    pub numpy_over_f16: Option<f64>,
    /// f16 scan / int8 scan.
    pub f16_over_int8: Option<f64>,
    /// CPU f16 scan / GPU scan.
    pub cpu_over_gpu: Option<f64>,
    pub skipped: Vec<String>,
}

/// Multi-threaded streaming read of `bytes`: the floor any scan of them has.
pub fn read_floor(bytes: &[u8]) -> u64 {
    // Eight independent lanes so the loop vectorises; XOR so nothing is optimised out.
    // SAFETY: every bit pattern is a valid u64; the unaligned head and tail are skipped
    // (at most 14 bytes of a buffer this size).
    let (_, words, _) = unsafe { bytes.align_to::<u64>() };
    words
        .par_chunks(1 << 17)
        .map(|chunk| {
            let mut acc = [0u64; 8];
            for w in chunk.chunks_exact(8) {
                for l in 0..8 {
                    acc[l] ^= w[l];
                }
            }
            acc.iter().fold(0, |a, b| a ^ b)
        })
        .reduce(|| 0, |a, b| a ^ b)
}

/// Asks for transparent huge pages on a fresh, untouched buffer, as numpy does for
/// its large arrays: with 4 KiB pages the hardware prefetchers stop at every page edge
/// and a streaming read loses about a third of the bandwidth. Advice only; harmless
/// where refused.
fn advise_huge_pages<T>(buffer: &mut [T]) {
    // madvise wants a page-aligned start: advise the whole pages inside the buffer.
    let start = buffer.as_mut_ptr() as usize;
    let end = start + std::mem::size_of_val(buffer);
    let first = start.next_multiple_of(4096);
    if end > first {
        // SAFETY: madvise on whole pages this slice owns; HUGEPAGE changes no contents.
        unsafe {
            libc::madvise(
                first as *mut libc::c_void,
                (end - first) / 4096 * 4096,
                libc::MADV_HUGEPAGE,
            );
        }
    }
}

/// A zeroed buffer whose pages are not yet touched (so huge-page advice still applies).
fn fresh_buffer<T: bytemuck::Pod + bytemuck::Zeroable>(len: usize) -> Vec<T> {
    // `vec![0u8; n]` maps zeroed pages lazily; the cast keeps that allocation.
    let mut raw: Vec<T> = bytemuck::zeroed_vec(len);
    advise_huge_pages(&mut raw);
    raw
}

/// `voxels` random unit rows of width `dim`, as f16 (deterministic, in parallel).
fn random_rows(voxels: usize, dim: usize) -> Vec<f16> {
    let mut values: Vec<f16> = fresh_buffer(voxels * dim);
    values
        .par_chunks_mut(dim * 4096)
        .enumerate()
        .for_each(|(c, block)| {
            let mut state =
                0x9E37_79B9_7F4A_7C15u64 ^ (c as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
            let mut row = vec![0f32; dim];
            for out in block.chunks_exact_mut(dim) {
                for v in row.iter_mut() {
                    // xorshift64*: fast, and plenty for benchmark data.
                    state ^= state >> 12;
                    state ^= state << 25;
                    state ^= state >> 27;
                    let r = state.wrapping_mul(0x2545_F491_4F6C_DD1D) >> 40;
                    *v = r as f32 / (1u64 << 24) as f32 - 0.5;
                }
                let norm = row.iter().map(|v| v * v).sum::<f32>().sqrt().max(1e-12);
                for (o, v) in out.iter_mut().zip(&row) {
                    *o = f16::from_f32(v / norm);
                }
            }
        });
    values
}

fn quantise(values: &[f16], dim: usize) -> (Vec<i8>, Vec<f32>) {
    let mut codes: Vec<i8> = fresh_buffer(values.len());
    let scales: Vec<f32> = codes
        .par_chunks_mut(dim)
        .zip(values.par_chunks(dim))
        .map(|(out, row)| {
            let row: Vec<f32> = row.iter().map(|v| v.to_f32()).collect();
            quantize_row(&row, out)
        })
        .collect();
    (codes, scales)
}

fn query(dim: usize) -> Vec<f32> {
    let q: Vec<f32> = (0..dim).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
    let norm = q.iter().map(|v| v * v).sum::<f32>().sqrt();
    q.iter().map(|v| v / norm).collect()
}

pub fn run(
    options: &BenchOptions,
    gpu: Option<Arc<Gpu>>,
    checks: &mut Vec<Check>,
) -> anyhow::Result<Vec<ScanRow>> {
    let python = find_python(options.python.clone());
    let mut rows = Vec::new();
    for &(voxels, dim) in &options.sizes {
        let f16_bytes = voxels * dim * 2;
        let mut skipped = Vec::new();
        // f16 + int8 copies live together for a moment.
        let need = (f16_bytes + f16_bytes / 2) as u64 + (256 << 20);
        if need > available_memory() {
            eprintln!(
                "scan {voxels} x {dim}: skipped, needs {} GB free",
                need >> 30
            );
            continue;
        }
        eprintln!(
            "scan {voxels} x {dim}: generating {} MB of f16 features ...",
            f16_bytes >> 20
        );
        let values = random_rows(voxels, dim);
        let q = query(dim);
        let runs = options.runs;
        let budget = Budget::unlimited();
        let top = Selection::top_k(100);
        let f16_parts = [FeatureRows::F16 {
            dim,
            values: &values,
        }];
        let f16_source = ScanSource {
            parts: &f16_parts,
            backend: &CpuScan,
        };
        // In turn, so that their ratio sees the same machine.
        let [floor, f16_top] = medians_interleaved(
            runs,
            [
                &mut || {
                    std::hint::black_box(read_floor(bytemuck::cast_slice(&values)));
                },
                &mut || {
                    std::hint::black_box(
                        search_in(f16_source, &q, &ScoreMode::Cosine, top, &budget).unwrap(),
                    );
                },
            ],
        );
        let f16_all = median(runs.min(3), || {
            std::hint::black_box(
                cosines_in(f16_source, std::slice::from_ref(&q), &budget).unwrap(),
            );
        });
        let cpu_top = search_in(f16_source, &q, &ScoreMode::Cosine, top, &budget)?;

        // GPU: correctness always; a time only when it can hold the scene.
        let mut gpu_ms = None;
        if let Some(gpu) = &gpu {
            let cap = if gpu.is_software() { 1 << 30 } else { 64 << 30 };
            if f16_bytes > cap {
                skipped.push(format!(
                    "gpu: {} MB is over this adapter's bench cap",
                    f16_bytes >> 20
                ));
            } else {
                eprintln!("scan {voxels} x {dim}: GPU upload ...");
                let resident = GpuFeatures::upload(gpu.clone(), &f16_parts)?;
                let source = ScanSource {
                    parts: &f16_parts,
                    backend: &resident,
                };
                let t = median(runs.min(3), || {
                    std::hint::black_box(
                        search_in(source, &q, &ScoreMode::Cosine, top, &budget).unwrap(),
                    );
                });
                gpu_ms = Some(ms(t));
                let cpu = cosines_in(f16_source, std::slice::from_ref(&q), &budget)?;
                let got = resident.dots(std::slice::from_ref(&q))?;
                let worst = got
                    .iter()
                    .zip(&cpu)
                    .map(|(a, b)| (a - b).abs())
                    .fold(0f32, f32::max);
                let gpu_top = search_in(source, &q, &ScoreMode::Cosine, top, &budget)?;
                checks.push(Check {
                    name: format!("gpu scan = cpu scan, {voxels} x {dim}"),
                    ok: worst < 1e-3 && gpu_top.voxels[0] == cpu_top.voxels[0],
                    detail: format!(
                        "max |gpu - cpu| cosine {worst:.2e}, same best voxel: {}",
                        gpu_top.voxels[0] == cpu_top.voxels[0]
                    ),
                });
            }
        }

        eprintln!("scan {voxels} x {dim}: int8 ...");
        let (codes, scales) = quantise(&values, dim);
        let int8_parts = [FeatureRows::Int8 {
            dim,
            codes: &codes,
            scales: &scales,
        }];
        let int8_source = ScanSource {
            parts: &int8_parts,
            backend: &CpuScan,
        };
        let [int8_floor, int8_top] = medians_interleaved(
            runs,
            [
                &mut || {
                    std::hint::black_box(
                        read_floor(bytemuck::cast_slice(&codes))
                            ^ read_floor(bytemuck::cast_slice(&scales)),
                    );
                },
                &mut || {
                    std::hint::black_box(
                        search_in(int8_source, &q, &ScoreMode::Cosine, top, &budget).unwrap(),
                    );
                },
            ],
        );
        let int8_ranked = search_in(int8_source, &q, &ScoreMode::Cosine, top, &budget)?;
        let overlap = int8_ranked
            .voxels
            .iter()
            .filter(|v| cpu_top.voxels.contains(v))
            .count();
        checks.push(Check {
            name: format!("int8 top-100 ~ f16 top-100, {voxels} x {dim}"),
            ok: overlap >= 50,
            detail: format!("{overlap} of 100 shared"),
        });
        drop((codes, scales));
        drop(values);

        let numpy = match &python {
            None => {
                skipped.push("numpy: no python3 with numpy found".into());
                None
            }
            Some(_) if (voxels * dim * 4) as u64 + (512 << 20) > available_memory() => {
                skipped.push(format!(
                    "numpy: f32 copy needs {} MB",
                    (voxels * dim * 4) >> 20
                ));
                None
            }
            Some(python) => {
                eprintln!("scan {voxels} x {dim}: numpy f32 F @ q ...");
                match numpy_matvec(python, voxels, dim, runs) {
                    Ok(t) => Some(t),
                    Err(e) => {
                        skipped.push(format!("numpy: {e}"));
                        None
                    }
                }
            }
        };
        let f16_top_ms = ms(f16_top);
        let int8_top_ms = ms(int8_top);
        rows.push(ScanRow {
            voxels,
            dim,
            f16_bytes,
            floor_ms: ms(floor),
            floor_gb_s: f16_bytes as f64 / floor.as_secs_f64() / 1e9,
            f16_top_ms,
            f16_all_ms: ms(f16_all),
            int8_floor_ms: Some(ms(int8_floor)),
            int8_top_ms: Some(int8_top_ms),
            numpy_f32_ms: numpy,
            gpu_ms,
            f16_efficiency: ms(floor) / f16_top_ms,
            int8_efficiency: Some(ms(int8_floor) / int8_top_ms),
            numpy_over_f16: numpy.map(|n| n / f16_top_ms),
            f16_over_int8: Some(f16_top_ms / int8_top_ms),
            cpu_over_gpu: gpu_ms.map(|g| f16_top_ms / g),
            skipped,
        });
    }
    Ok(rows)
}

/// python3 (or `LESV_PYTHON`, or the repo's `.tools/venv`) that can import numpy.
fn find_python(given: Option<PathBuf>) -> Option<PathBuf> {
    // A python the user names is the only candidate.
    let candidates: Vec<PathBuf> =
        match given.or_else(|| std::env::var_os("LESV_PYTHON").map(PathBuf::from)) {
            Some(python) => vec![python],
            None => vec![
                PathBuf::from(".tools/venv/bin/python"),
                PathBuf::from("python3"),
            ],
        };
    candidates.into_iter().find(|p| {
        Command::new(p)
            .args(["-c", "import numpy"])
            .output()
            .is_ok_and(|o| o.status.success())
    })
}

/// Median seconds of numpy's `F @ q` over a random f32 `voxels x dim` matrix, as ms.
fn numpy_matvec(python: &PathBuf, voxels: usize, dim: usize, runs: usize) -> anyhow::Result<f64> {
    let script = format!(
        "import numpy as np, time\n\
         rng = np.random.default_rng(0)\n\
         F = rng.random(({voxels}, {dim}), dtype=np.float32)\n\
         F -= 0.5\n\
         q = rng.random({dim}, dtype=np.float32)\n\
         F @ q\n\
         ts = []\n\
         for _ in range({runs}):\n    t = time.perf_counter(); s = F @ q; ts.append(time.perf_counter() - t)\n\
         ts.sort(); print(ts[len(ts) // 2] * 1e3)\n"
    );
    let out = Command::new(python).args(["-c", &script]).output()?;
    if !out.status.success() {
        let stderr = String::from_utf8_lossy(&out.stderr);
        anyhow::bail!(
            "python exited with {} {}",
            out.status,
            stderr.lines().last().unwrap_or("")
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().parse()?)
}

pub fn print(rows: &[ScanRow]) {
    println!();
    println!(
        "scan: cosine top-100 over N x D unit features (times are medians; ratios > 1 favour the left name)"
    );
    println!(
        "{:>9} {:>5} {:>8} {:>9} {:>8} {:>10} {:>9} {:>10} {:>9} {:>10} {:>8} {:>9}",
        "voxels",
        "D",
        "f16 MB",
        "floor GB/s",
        "f16 ms",
        "floor/f16",
        "int8 ms",
        "f16/int8",
        "numpy ms",
        "numpy/f16",
        "gpu ms",
        "cpu/gpu"
    );
    let opt =
        |v: Option<f64>, digits: usize| v.map_or("-".to_string(), |v| format!("{v:.digits$}"));
    for r in rows {
        println!(
            "{:>9} {:>5} {:>8} {:>9.1} {:>8.2} {:>10.2} {:>9} {:>10} {:>9} {:>10} {:>8} {:>9}",
            r.voxels,
            r.dim,
            r.f16_bytes >> 20,
            r.floor_gb_s,
            r.f16_top_ms,
            r.f16_efficiency,
            opt(r.int8_top_ms, 2),
            opt(r.f16_over_int8, 2),
            opt(r.numpy_f32_ms, 2),
            opt(r.numpy_over_f16, 2),
            opt(r.gpu_ms, 2),
            opt(r.cpu_over_gpu, 2),
        );
        for s in &r.skipped {
            println!("{:>15} {s}", "");
        }
    }
    println!(
        "  floor/f16: the scan's share of the streaming-read floor of the same bytes (1.0 = at the floor)"
    );
    println!(
        "  all scores materialised, f16: {}",
        rows.iter()
            .map(|r| format!("{:.2} ms at {} x {}", r.f16_all_ms, r.voxels, r.dim))
            .collect::<Vec<_>>()
            .join(", ")
    );
}
