//! `lesv store`: the volume store from the command line — what it holds, putting local
//! volumes in (seeding a store from an existing data directory), fetching one out
//! (verified), and removing superseded versions.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::{Args, Subcommand};
use lesv_store::{ObjectVolumes, StoredVersion};

#[derive(Args)]
pub struct StoreArgs {
    /// The store: s3://BUCKET/PREFIX (AWS environment for credentials) or file:///PATH.
    #[arg(long, env = "LESV_VOLUME_STORE", global = true)]
    volume_store: Option<String>,
    /// An S3-compatible server (MinIO, Ceph, moto) instead of AWS.
    #[arg(long, env = "LESV_S3_ENDPOINT", global = true)]
    s3_endpoint: Option<String>,
    #[command(subcommand)]
    command: StoreCommand,
}

#[derive(Subcommand)]
enum StoreCommand {
    /// Every scene's newest committed version.
    List {
        #[arg(long)]
        json: bool,
    },
    /// Upload local volumes as new versions: a volume directory, or a data directory
    /// (every scene under DATA_DIR/scenes).
    Push { path: PathBuf },
    /// Fetch a scene's newest version into DATA_DIR/scenes/<scene>, every checksum
    /// verified before it replaces anything.
    Pull {
        scene: String,
        #[arg(long)]
        data: PathBuf,
    },
    /// Remove versions superseded for longer than the grace period, and uploads that
    /// never committed.
    Gc {
        #[arg(long, default_value_t = 3600.0)]
        grace_secs: f64,
    },
}

pub fn run(args: StoreArgs) -> Result<()> {
    let Some(url) = args.volume_store.as_deref() else {
        bail!(
            "no volume store: pass --volume-store s3://BUCKET/PREFIX or file:///PATH (or set LESV_VOLUME_STORE)"
        );
    };
    let store = ObjectVolumes::connect(url, args.s3_endpoint.as_deref())?;
    match args.command {
        StoreCommand::List { json } => {
            let latest = store.latest()?;
            if json {
                let rows: Vec<_> = latest
                    .iter()
                    .map(|v| serde_json::json!({"scene": v.scene, "version": v.version}))
                    .collect();
                super::print_json(&rows);
            } else {
                for v in &latest {
                    println!("{}\t{}", v.scene, v.version);
                }
                eprintln!("{} scene(s) in {url}", latest.len());
            }
        }
        StoreCommand::Push { path } => {
            for dir in super::volume_dirs(&path)? {
                // The store takes only volumes that pass every check.
                let volume = lesv_volume::Volume::open(&dir)
                    .with_context(|| format!("{} is not a sound volume", dir.display()))?;
                let scene = volume.scene_id().to_string();
                let bytes = volume.mapped_bytes();
                drop(volume);
                let started = Instant::now();
                let version = store.upload(&scene, &dir)?;
                let secs = started.elapsed().as_secs_f64();
                println!("{scene}\t{version}");
                eprintln!(
                    "{scene}: {:.1} MB in {secs:.2} s ({:.0} MB/s)",
                    bytes as f64 / 1e6,
                    bytes as f64 / 1e6 / secs.max(1e-9)
                );
            }
        }
        StoreCommand::Pull { scene, data } => {
            let Some(version) = store.latest()?.into_iter().find(|v| v.scene == scene) else {
                bail!("no scene {scene:?} in {url} (lesv store list shows what is there)");
            };
            let started = Instant::now();
            let dir = store.download(
                &StoredVersion {
                    scene: scene.clone(),
                    version: version.version.clone(),
                },
                &data.join("scenes"),
            )?;
            eprintln!(
                "{scene} {} fetched and verified into {} in {:.2} s",
                version.version,
                dir.display(),
                started.elapsed().as_secs_f64()
            );
        }
        StoreCommand::Gc { grace_secs } => {
            if !(grace_secs.is_finite() && grace_secs >= 0.0) {
                bail!("--grace-secs {grace_secs} must be a number of seconds, 0 or more");
            }
            let report = store.collect_garbage(None, Duration::from_secs_f64(grace_secs))?;
            println!(
                "removed {} superseded version(s) and {} unfinished upload(s): {} object(s)",
                report.versions, report.incomplete, report.objects
            );
        }
    }
    Ok(())
}
