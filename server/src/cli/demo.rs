//! `lesv demo`: build a synthetic room, fuse it, check it, serve it; and the shared
//! construction of a demo scene whose class embeddings come from a text tower.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use anyhow::Result;
use clap::Args;
use lesv_fusion::{self as fusion, FusionOptions};
use lesv_models::text::TextTower;
use lesv_query::SceneIndex;
use lesv_scene as scene_io;
use lesv_synthetic::{self as synthetic, ClassEmbeddings, SyntheticOptions, SyntheticSummary};
use lesv_volume as volume;

use super::progress::Progress;
use super::query::TextModelArgs;

#[derive(Args)]
pub struct DemoArgs {
    /// Working directory for the scene and the data directory.
    #[arg(long, default_value = "lesv-demo")]
    dir: PathBuf,
    #[arg(long, default_value = "127.0.0.1:50051")]
    addr: SocketAddr,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// The browser viewer's address (another free port when this one is taken).
    #[arg(long, default_value = "127.0.0.1:8080")]
    http: SocketAddr,
    /// Build, fuse and check, then exit instead of serving.
    #[arg(long)]
    no_serve: bool,
    /// With a text tower, the room's class features are the tower's encodings of the
    /// class names, so text queries work on the demo scene.
    #[command(flatten)]
    model: TextModelArgs,
    /// With an image tower, the demo also writes an image-only copy of the room (no
    /// feature files) and serves fusion jobs that extract its features.
    #[command(flatten)]
    image: super::features::ImageModelArgs,
}

/// Writes a synthetic scene; with a tower, its class embeddings are the tower's own
/// encodings of the class names (text and features then share one space).
pub fn generate_scene(
    out: &Path,
    mut options: SyntheticOptions,
    tower: Option<&TextTower>,
) -> Result<SyntheticSummary> {
    if let Some(tower) = tower {
        let names: Vec<String> = options
            .geometry
            .class_names()
            .iter()
            .map(|s| s.to_string())
            .collect();
        options.dim = tower.embedding_dim();
        options.class_embeddings = Some(ClassEmbeddings {
            rows: tower.encode(&names)?,
            embedding_space: tower.embedding_space().into(),
        });
    }
    Ok(synthetic::generate(out, &options)?)
}

pub fn demo(args: DemoArgs) -> Result<()> {
    let scene_dir = args.dir.join("scene");
    let data = args.dir.join("data");
    let tower = args.model.load()?;
    let image_tower = args
        .image
        .load(args.model.onnxruntime.as_deref(), tower.as_deref())?;
    println!(
        "1/3  building a synthetic room in {} (seed {}) ...",
        scene_dir.display(),
        args.seed
    );
    let options = SyntheticOptions {
        seed: args.seed,
        ..Default::default()
    };
    let summary = generate_scene(&scene_dir, options, tower.as_deref())?;
    println!(
        "     {} frames, {} classes, {} ground-truth points, D={}{}",
        summary.frames,
        summary.classes.len(),
        summary.gt_points,
        summary.dim,
        match &tower {
            Some(t) => format!(
                ", features in the text tower's space {}",
                t.embedding_space()
            ),
            None => String::from(" (random class embeddings: no --text-model, so no text queries)"),
        }
    );
    println!(
        "2/3  fusing it into {} ...",
        data.join("scenes/demo").display()
    );
    let scene = scene_io::read_scene(&scene_dir)?;
    let progress = Progress::new();
    let options = FusionOptions {
        replace: true,
        ..Default::default()
    };
    let report = fusion::fuse(&scene, &data.join("scenes"), "demo", &options, None, &|p| {
        progress.update(p.stage.name(), p.stage.name(), p.done, p.total)
    })?;
    progress.finish();
    println!(
        "     {} voxels of {} m in {:.2} s",
        report.voxel_count, report.voxel_size, report.seconds
    );
    // Self-check in process: label the ground-truth points and score them.
    let index = SceneIndex::build(volume::Volume::open(&data.join("scenes/demo"))?);
    let miou = lesv_eval::ground_truth_miou(&scene_dir, &index)?;
    println!(
        "     point-transfer mIoU on the ground truth: {:.1}",
        miou * 100.0
    );
    let rgb_dir = args.dir.join("scene-rgb");
    if image_tower.is_some() {
        let options = SyntheticOptions {
            seed: args.seed,
            write_features: false,
            ..Default::default()
        };
        synthetic::generate(&rgb_dir, &options)?;
        println!(
            "     and an image-only copy in {} for a fusion job with the image tower",
            rgb_dir.display()
        );
    }
    if args.no_serve {
        return Ok(());
    }
    println!("3/3  serving on {} (Ctrl-C stops)", args.addr);
    let (dir, addr, has_text) = (args.dir.clone(), args.addr, tower.is_some());
    let has_image = image_tower.is_some();
    let mut config = lesv_service::config::Config::default();
    config.server.data = Some(data.clone());
    config.server.addr = args.addr;
    // A demo should not fail because something else holds the viewer's usual port.
    config.server.http = Some(match std::net::TcpListener::bind(args.http) {
        Ok(_) => args.http,
        Err(_) => SocketAddr::new(args.http.ip(), 0),
    });
    if has_image {
        config.jobs.allow_roots = vec![args.dir.clone()];
    }
    let rgb_dir = std::path::absolute(&rgb_dir).unwrap_or(rgb_dir);
    let data_dir = std::path::absolute(&data).unwrap_or(data);
    let towers = super::serve::Loaded {
        text: tower,
        image: image_tower,
        depth: None,
    };
    super::serve::serve(&config, towers, move |_| {
        let gt = dir.join("scene/gt");
        let lesv = "cargo run --release --";
        println!();
        println!("Try, from another terminal:");
        println!("  grpcurl -plaintext {addr} list");
        println!("  grpcurl -plaintext {addr} grpc.health.v1.Health/Check");
        println!(
            "  grpcurl -plaintext -d '{{\"scene\":\"demo\"}}' {addr} lesv.v1.SceneQuery/GetScene"
        );
        if has_text {
            println!("  the viewer: open the address above with /?scene=demo&text=sofa");
            println!(
                "  grpcurl -plaintext -d '{{\"scene\":\"demo\",\"query\":{{\"text\":\"sofa\"}},\"top_k\":3}}' {addr} lesv.v1.SceneQuery/Similarity"
            );
            println!(
                "  {lesv} render --server http://{addr} --scene demo --camera {} --frame 3 --out view.png --text sofa --heatmap-out sofa.png",
                dir.join("scene/transforms.json").display()
            );
            println!(
                "  {lesv} mask --server http://{addr} --scene demo --text globe --ply globe.ply"
            );
            println!(
                "  {lesv} export --data {} --scene demo --text sofa --server http://{addr} --out demo.ply --mesh-out demo-mesh.ply",
                data_dir.display()
            );
            println!(
                "  .tools/client-venv/bin/python -c \"import lesv; print(lesv.Client('{addr}').similarity('demo', text='sofa', top_k=3).scores)\"   # the Python client (pip install ./client/python)"
            );
            println!(
                "  {lesv} transfer --server http://{addr} --scene demo --points {} --labels \"{}\" --out pred.npy",
                gt.join("points.npy").display(),
                synthetic::CLASS_NAMES.join(",")
            );
        } else {
            println!(
                "  {lesv} transfer --server http://{addr} --scene demo --points {} --label-embeddings {} --out pred.npy",
                gt.join("points.npy").display(),
                gt.join("label_embeddings.npy").display()
            );
        }
        if has_image {
            println!(
                "  {lesv} jobs submit {} --scene-id rgb --watch --server http://{addr}   # image features, then fusion",
                rgb_dir.display()
            );
            println!("  {lesv} query --server http://{addr} --scene rgb --text sofa --top-k 5");
        }
        println!(
            "  {lesv} miou pred.npy {} --classes \"{}\"",
            gt.join("labels.npy").display(),
            synthetic::CLASS_NAMES.join(",")
        );
        println!();
    })
}
