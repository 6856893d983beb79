//! Query benchmark: `cargo bench -p lesv-server --bench query` (after scripts/setup-tools).
//!
//! Prints ratios measured in one run, so they compare like with like on whatever machine
//! runs it:
//! - similarity scan of V voxels x D (default 1M x 256, f16) against the memory-read
//!   floor of the same bytes;
//! - `Similarity` end to end from a client over loopback gRPC (top 100, and every voxel)
//!   against the pure scan;
//! - text encoding with the tiny tower, cached against uncached, and `EncodeText` over
//!   gRPC against in-process.
//!
//! `LESV_BENCH_VOXELS` and `LESV_BENCH_DIM` change the volume size.

use std::sync::Arc;
use std::time::Duration;

use lesv_client::{Client, Query, SimilarityOptions};
use lesv_models::text::TextTower;
use lesv_query::{self as query, Budget, ScoreMode};
use lesv_server::bench::{median, read_floor};
use lesv_service::api::{self, ServeOptions};
use lesv_service::catalog::{Catalog, Lookup};
use lesv_volume::write_random_volume;

fn env_usize(name: &str, default: usize) -> usize {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn ms(d: Duration) -> f64 {
    d.as_secs_f64() * 1e3
}

fn main() -> anyhow::Result<()> {
    let voxels = env_usize("LESV_BENCH_VOXELS", 1_000_000);
    let dim = env_usize("LESV_BENCH_DIM", 256);
    let tmp = tempfile::tempdir()?;
    eprintln!("writing a random volume of {voxels} voxels x D={dim} ...");
    write_random_volume(&tmp.path().join("scenes"), "bench", voxels, dim, 262_144, 7)?;
    let catalog = Arc::new(Catalog::new(tmp.path()));
    catalog.refresh()?;
    let Lookup::Found(scene) = catalog.get("bench") else {
        anyhow::bail!("the benchmark volume did not load");
    };
    let index = &scene.index;
    let feature_bytes: usize = index
        .volume()
        .shards()
        .iter()
        .map(|s| s.features().byte_len())
        .sum();

    // Floor: read every feature byte once, both cores, wide loads (as `lesv bench`).
    let floor = median(7, || {
        let sum: u64 = index
            .volume()
            .shards()
            .iter()
            .map(|s| read_floor(bytemuck::cast_slice(s.features().as_f16().unwrap())))
            .fold(0, |a, b| a ^ b);
        std::hint::black_box(sum);
    });
    let q: Vec<f32> = (0..dim).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
    let unit = query::unit_query(index, &q, "query")?;
    let scan = median(7, || {
        std::hint::black_box(
            query::scores(index, &unit, &ScoreMode::Cosine, &Budget::unlimited()).unwrap(),
        );
    });

    // End to end over loopback.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .build()?;
    let tower = tiny_tower();
    let (addr_tx, addr_rx) = std::sync::mpsc::channel();
    let server_catalog = catalog.clone();
    let server_tower = tower.clone();
    runtime.spawn(async move {
        let options = ServeOptions {
            tower: server_tower,
            ..ServeOptions::new("127.0.0.1:0".parse().unwrap())
        };
        let _ = api::serve(server_catalog, options, std::future::pending(), |a| {
            addr_tx.send(a).unwrap()
        })
        .await;
    });
    let addr = addr_rx.recv()?;
    let mut client = runtime.block_on(Client::connect(&format!("http://{addr}")))?;
    let query = Query::Embedding(q.clone());
    let top = SimilarityOptions {
        top_k: Some(100),
        ..Default::default()
    };
    let e2e_top = median(7, || {
        runtime
            .block_on(client.similarity("bench", &query, &top))
            .unwrap();
    });
    let e2e_all = median(3, || {
        let answer = runtime
            .block_on(client.similarity("bench", &query, &SimilarityOptions::default()))
            .unwrap();
        assert_eq!(answer.voxels.len(), voxels);
    });

    println!(
        "similarity, {voxels} voxels x D={dim} f16 ({} MB of features), 2 threads",
        feature_bytes / 1_000_000
    );
    println!(
        "  memory-read floor          {:8.1} ms  ({:.1} GB/s)",
        ms(floor),
        feature_bytes as f64 / floor.as_secs_f64() / 1e9
    );
    println!(
        "  scan (cosine, in process)  {:8.1} ms  = {:.2} x floor",
        ms(scan),
        scan.as_secs_f64() / floor.as_secs_f64()
    );
    println!(
        "  gRPC top 100, loopback     {:8.1} ms  = {:.2} x scan",
        ms(e2e_top),
        e2e_top.as_secs_f64() / scan.as_secs_f64()
    );
    println!(
        "  gRPC all voxels, loopback  {:8.1} ms  = {:.2} x scan",
        ms(e2e_all),
        e2e_all.as_secs_f64() / scan.as_secs_f64()
    );

    match tower {
        None => println!("text: no tiny tower (run scripts/setup-tools); skipped"),
        Some(tower) => {
            let texts: Vec<String> = (0..8).map(|i| format!("a red chair number {i}")).collect();
            let mut n = 0;
            let uncached = median(21, || {
                // A fresh text each time: a cache miss and one ONNX run.
                n += 1;
                std::hint::black_box(tower.encode(&[format!("mug {n}")]).unwrap());
            });
            let batch = median(11, || {
                n += 1;
                let fresh: Vec<String> = texts.iter().map(|t| format!("{t} {n}")).collect();
                std::hint::black_box(tower.encode(&fresh).unwrap());
            });
            let cached = median(101, || {
                std::hint::black_box(tower.encode(&["coffee mug".into()]).unwrap());
            });
            let grpc = median(21, || {
                runtime
                    .block_on(client.encode_text(&["coffee mug".into()]))
                    .unwrap();
            });
            println!("text, tiny tower (2 layers, width 64)");
            println!("  encode 1 text, uncached    {:8.3} ms", ms(uncached));
            println!(
                "  encode 8 texts, uncached   {:8.3} ms  = {:.2} x one text",
                ms(batch),
                batch.as_secs_f64() / uncached.as_secs_f64()
            );
            println!(
                "  encode 1 text, cached      {:8.4} ms  = 1/{:.0} of uncached",
                ms(cached),
                uncached.as_secs_f64() / cached.as_secs_f64()
            );
            println!(
                "  EncodeText over gRPC       {:8.3} ms  (cached text)",
                ms(grpc)
            );
        }
    }
    Ok(())
}

fn tiny_tower() -> Option<Arc<TextTower>> {
    let (dir, runtime) = lesv_models::text::dev_tiny_tower();
    if !dir.exists() || !runtime.exists() {
        return None;
    }
    match TextTower::load(&dir, &runtime, 4096) {
        Ok(t) => Some(Arc::new(t)),
        Err(e) => {
            eprintln!("cannot load the tiny tower: {e}");
            None
        }
    }
}
