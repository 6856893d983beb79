//! Memory rows: what a loaded, idle scene costs in resident memory, and how long the
//! first query after loading takes with the page cache warm, cold, and cold with prefetch.

use std::path::Path;
use std::time::{Duration, Instant};

use serde::Serialize;

use super::{BenchOptions, ms};
use lesv_query::{Budget, ScoreMode, Selection, search};
use lesv_service::catalog::{Catalog, Lookup};
use lesv_volume::{Volume, write_random_volume};

#[derive(Clone, Debug, Serialize)]
pub struct MemoryResult {
    pub voxels: usize,
    pub dim: usize,
    pub shard_bytes: u64,
    /// Resident bytes of the scene's mappings right after it loaded (checksums verified).
    pub idle_resident_bytes: u64,
    /// idle resident / shard bytes (target: at most 0.05).
    pub idle_resident_fraction: f64,
    /// First top-100 query after loading, page cache warm (just verified).
    pub first_query_warm_ms: f64,
    /// First query with the shards evicted from the page cache.
    pub first_query_cold_ms: f64,
    /// First query with the shards evicted, then prefetched (`madvise(WILLNEED)`).
    pub first_query_prefetched_ms: f64,
    /// Time the prefetch took to bring the shards in (polled with `mincore`).
    pub prefetch_ms: f64,
    /// Later queries (median).
    pub steady_query_ms: f64,
    /// Whether eviction worked (`posix_fadvise(DONTNEED)` may be refused); when false
    /// the cold numbers are warm ones.
    pub eviction_worked: bool,
}

/// Resident bytes of this process's mappings of files under `dir` (/proc/self/smaps).
fn resident_under(dir: &Path) -> u64 {
    let Ok(smaps) = std::fs::read_to_string("/proc/self/smaps") else {
        return 0;
    };
    let dir = dir.to_string_lossy();
    let mut inside = false;
    let mut total = 0;
    for line in smaps.lines() {
        let first = line.split_whitespace().next().unwrap_or("");
        if first.contains('-') && first.chars().all(|c| c.is_ascii_hexdigit() || c == '-') {
            inside = line.contains(dir.as_ref());
        } else if inside && let Some(kb) = line.strip_prefix("Rss:") {
            total += kb
                .trim()
                .trim_end_matches("kB")
                .trim()
                .parse::<u64>()
                .unwrap_or(0)
                * 1024;
        }
    }
    total
}

/// Drops the volume from this process and from the page cache.
fn evict(volume: &Volume) -> bool {
    volume.release();
    for shard in volume.shards() {
        if let Ok(file) = std::fs::File::open(shard.path()) {
            use std::os::fd::AsRawFd;
            // SAFETY: a plain syscall on a valid descriptor.
            unsafe { libc::posix_fadvise(file.as_raw_fd(), 0, 0, libc::POSIX_FADV_DONTNEED) };
        }
    }
    volume.cached_fraction() < 0.5
}

pub fn run(options: &BenchOptions, scratch: &Path) -> anyhow::Result<MemoryResult> {
    let (voxels, dim) = if options.quick {
        (100_000, 256)
    } else {
        (1_000_000, 256)
    };
    let data = scratch.join("memory");
    eprintln!("memory: writing a {voxels} x {dim} volume ...");
    write_random_volume(&data.join("scenes"), "m", voxels, dim, 262_144, 11)?;
    let catalog = Catalog::new(&data);
    catalog.set_prefetch(false);
    catalog.refresh()?;
    let Lookup::Found(scene) = catalog.get("m") else {
        anyhow::bail!("the memory benchmark's volume did not load");
    };
    let index = &scene.index;
    let volume = index.volume();
    let shard_bytes: u64 = volume
        .shards()
        .iter()
        .map(|s| s.mapped_bytes() as u64)
        .sum();
    let scene_dir = data.join("scenes/m");
    let idle = resident_under(&scene_dir);
    let q: Vec<f32> = (0..dim).map(|i| if i == 0 { 1.0 } else { 0.0 }).collect();
    let budget = Budget::unlimited();
    let query = || {
        let t = Instant::now();
        std::hint::black_box(
            search(
                index,
                &q,
                &ScoreMode::Cosine,
                Selection::top_k(100),
                &budget,
            )
            .unwrap(),
        );
        t.elapsed()
    };
    let warm = query();
    let steady = super::median(options.runs, || {
        query();
    });
    let eviction_worked = evict(volume);
    let cold = query();
    evict(volume);
    let started = Instant::now();
    volume.prefetch();
    while volume.cached_fraction() < 0.99 && started.elapsed() < Duration::from_secs(10) {
        std::thread::sleep(Duration::from_millis(2));
    }
    let prefetch = started.elapsed();
    let prefetched = query();
    Ok(MemoryResult {
        voxels,
        dim,
        shard_bytes,
        idle_resident_bytes: idle,
        idle_resident_fraction: idle as f64 / shard_bytes as f64,
        first_query_warm_ms: ms(warm),
        first_query_cold_ms: ms(cold),
        first_query_prefetched_ms: ms(prefetched),
        prefetch_ms: ms(prefetch),
        steady_query_ms: ms(steady),
        eviction_worked,
    })
}

pub fn print(m: &MemoryResult) {
    println!();
    println!(
        "memory: a loaded scene of {} x {} ({} MB of shards)",
        m.voxels,
        m.dim,
        m.shard_bytes >> 20
    );
    println!(
        "  idle resident {:.1} MB = {:.2}% of the shard bytes",
        m.idle_resident_bytes as f64 / 1e6,
        m.idle_resident_fraction * 100.0
    );
    println!(
        "  first query: page cache warm {:.1} ms, cold {:.1} ms, cold + prefetch {:.1} ms (prefetch took {:.0} ms); steady {:.1} ms{}",
        m.first_query_warm_ms,
        m.first_query_cold_ms,
        m.first_query_prefetched_ms,
        m.prefetch_ms,
        m.steady_query_ms,
        if m.eviction_worked {
            ""
        } else {
            " (eviction was refused: cold = warm)"
        }
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_opened_volume_keeps_almost_nothing_resident_until_it_is_scanned() {
        let dir = tempfile::tempdir().unwrap();
        write_random_volume(dir.path(), "v", 40_000, 64, 10_000, 2).unwrap();
        let volume = Volume::open(&dir.path().join("v")).unwrap(); // verifies every byte
        let bytes: u64 = volume
            .shards()
            .iter()
            .map(|s| s.mapped_bytes() as u64)
            .sum();
        let idle = resident_under(dir.path());
        assert!(idle * 20 <= bytes, "idle resident {idle} of {bytes} bytes");
        // Reading the features maps them in (so the measure sees residency)...
        let sum: f32 = volume
            .shards()
            .iter()
            .map(|s| {
                s.features()
                    .as_f16()
                    .unwrap()
                    .iter()
                    .map(|v| v.to_f32())
                    .sum::<f32>()
            })
            .sum();
        std::hint::black_box(sum);
        let touched = resident_under(dir.path());
        assert!(
            touched * 2 > bytes,
            "after a scan {touched} of {bytes} bytes resident"
        );
        // ...and releasing lets go of them again.
        volume.release();
        assert!(resident_under(dir.path()) * 20 <= bytes);
        // Prefetch brings every page of an evicted volume back into the page cache.
        if evict(&volume) {
            volume.prefetch();
            let started = Instant::now();
            let cached = || volume.shards().iter().all(|s| s.cached_fraction() > 0.99);
            while !cached() && started.elapsed() < Duration::from_secs(10) {
                std::thread::sleep(Duration::from_millis(5));
            }
            assert!(cached(), "prefetch left pages out");
            assert!(
                resident_under(dir.path()) * 20 <= bytes,
                "prefetch maps nothing in"
            );
        } else {
            eprintln!("eviction refused here: the prefetch half of this test did not run");
        }
    }
}
