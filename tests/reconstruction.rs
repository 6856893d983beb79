//! Depth-free scenes end to end (issue 17): the real CLI and a real server train a
//! radiance field on the colours, fuse its rendered depth, and resume training after
//! SIGKILL from the checkpoint.

mod common;

use std::path::Path;
use std::time::{Duration, Instant};

use common::*;
use lesv_client::{Client, FusionOptions, JobState};

/// A small depth-free synthetic room: 12 views of 64 x 48.
fn depth_free_room() -> Demo {
    let extra: Vec<String> = [
        "--no-depth",
        "--frames",
        "12",
        "--width",
        "64",
        "--height",
        "48",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    demo_scene_with(3, &extra)
}

#[test]
fn a_depth_free_scene_trains_through_the_gpu_kernel_as_through_the_cpu() {
    let Some(_gpu) = lesv_gpu::adapter_for_test("reconstruction --device gpu") else {
        return;
    };
    let demo = depth_free_room();
    let run = |id: &str, device: &str| -> serde_json::Value {
        let out = fuse(
            &demo.scene,
            &demo.data,
            id,
            &[
                "--iterations",
                "120",
                "--adapt-every",
                "60",
                "--device",
                device,
                "--json",
            ],
        );
        serde_json::from_str(&out).unwrap()
    };
    let (cpu, gpu) = (run("on-cpu", "cpu"), run("on-gpu", "gpu"));
    let (cpu, gpu) = (&cpu["reconstruction"], &gpu["reconstruction"]);
    assert_eq!(cpu["device"], "cpu", "{cpu}");
    let device = gpu["device"].as_str().unwrap();
    assert!(device != "cpu" && !device.is_empty(), "{gpu}");
    // The same rays composited on either: the same adaptation, about the same fit.
    assert_eq!(cpu["voxels"], gpu["voxels"], "{cpu} {gpu}");
    let (a, b) = (cpu["psnr"].as_f64().unwrap(), gpu["psnr"].as_f64().unwrap());
    assert!(
        (a - b).abs() < 0.1 && a > 10.0,
        "PSNR {a} on the CPU, {b} on {device}"
    );
}

#[test]
fn a_depth_free_scene_fuses_through_the_cli_and_its_field_fuses_again_without_training() {
    let demo = depth_free_room();
    let transforms = std::fs::read_to_string(demo.scene.join("transforms.json")).unwrap();
    assert!(!transforms.contains("depth_file_path"));
    let out = fuse(
        &demo.scene,
        &demo.data,
        "trained",
        &[
            "--iterations",
            "300",
            "--adapt-every",
            "100",
            "--hold-out-every",
            "4",
            "--json",
        ],
    );
    let report: serde_json::Value = serde_json::from_str(&out).unwrap();
    let r = &report["reconstruction"];
    // Frames 3, 7 and 11 were left out of training and scored: better than an empty
    // field (black) would do on them, and not better than the training rays.
    let held_out = r["held_out_psnr"].as_f64().unwrap();
    let scene = lesv_scene::read_scene(&demo.scene).unwrap();
    let (mut squared, mut values) = (0.0f64, 0usize);
    for n in [3, 7, 11] {
        let image = scene.frames[n].load_rgb().unwrap();
        squared += image
            .data
            .iter()
            .flatten()
            .map(|&c| (c as f64 / 255.0).powi(2))
            .sum::<f64>();
        values += image.data.len() * 3;
    }
    let black = -10.0 * (squared / values as f64).log10();
    assert!(
        held_out > black + 2.0,
        "held out {held_out} dB, black {black} dB"
    );
    assert!(held_out < r["psnr"].as_f64().unwrap() + 5.0, "{report}");
    assert_eq!(r["iterations"], 300, "{report}");
    assert_eq!(r["frames_rendered"], 12, "{report}");
    assert!(r["psnr"].as_f64().unwrap() > 10.0, "{report}");
    assert!(report["voxel_count"].as_u64().unwrap() > 1000, "{report}");
    lesv_ok(&["verify", demo.data.join("scenes/trained").to_str().unwrap()]);
    // The manifest records how the depth came about.
    let manifest: serde_json::Value = serde_json::from_slice(
        &std::fs::read(demo.data.join("scenes/trained/manifest.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        manifest["provenance"]["job"]["reconstruction"]["frames_rendered"],
        12
    );
    // The volume holds the field as its radiance columns (format version 2): at every
    // voxel, the trained field's density at its corners and SH colour at its centre.
    let volume = lesv_volume::Volume::open(&demo.data.join("scenes/trained")).unwrap();
    assert_eq!(volume.manifest().format_version, 2);
    assert_eq!(volume.manifest().radiance.map(|r| r.sh_degree), Some(3));
    let trained =
        lesv_radiance::store::load(&demo.data.join("reconstruction/trained/field")).unwrap();
    let sampler = lesv_radiance::FieldSampler::new(&trained);
    let root = volume.manifest().root_cube();
    let (mut checked, mut inside) = (0, 0);
    for shard in volume.shards() {
        let rows = shard.radiance().unwrap();
        for v in (0..shard.len()).step_by(97) {
            let key = lesv_volume::VoxelKey::decode(shard.keys()[v]).unwrap();
            let size = root.voxel_size(key.level);
            let min = root.centre(key) - glam::DVec3::splat(0.5 * size);
            for c in 0..8 {
                let offset =
                    glam::DVec3::new(((c >> 2) & 1) as f64, ((c >> 1) & 1) as f64, (c & 1) as f64);
                let corner = min + offset * size;
                let want = sampler.density_at(corner + (root.centre(key) - corner) * 1e-6);
                assert!(
                    (rows.density[v][c] - want).abs() < 1e-4,
                    "voxel {v} corner {c}"
                );
            }
            let sh = rows.coefficients_of(v);
            assert_eq!(sh.len(), 16);
            inside += usize::from(rows.density[v][0] > lesv_volume::EMPTY_DENSITY);
            checked += 1;
        }
    }
    assert!(
        checked > 50 && inside * 2 > checked,
        "{inside} of {checked} inside the field"
    );
    // The columns render colour, though only as far as the volume's voxels reach (the
    // shell around the fused surfaces; README "Reconstruction").
    let from_volume = lesv_radiance::field_of_volume(&volume).unwrap();
    assert_eq!(from_volume.len() as u64, volume.manifest().voxel_count);
    // Every trained frame's depth map is valid somewhere, and inside the room (6 x 5 x 2.8 m).
    let field = demo.data.join("reconstruction/trained/field");
    let (mut valid, mut total) = (0, 0);
    for n in 0..12 {
        let depth = lesv_scene::npy::read_f32(
            &demo
                .data
                .join(format!("reconstruction/trained/depth/{n:06}.npy")),
        )
        .unwrap();
        let seen: Vec<f32> = depth
            .data
            .iter()
            .copied()
            .filter(|d| d.is_finite())
            .collect();
        // A held-out frame may look where no trained frame did (11 faces a wall alone).
        assert!(!seen.is_empty() || n % 4 == 3, "frame {n} has no depth");
        assert!(seen.iter().all(|&d| d > 0.0 && d < 9.0), "frame {n}");
        (valid, total) = (valid + seen.len(), total + depth.data.len());
    }
    assert!(valid * 5 > total, "{valid} of {total} pixels have a depth");
    // The trained field, given back: depth rendered again, no training.
    let again = fuse(
        &demo.scene,
        &demo.data,
        "imported",
        &["--svraster", field.to_str().unwrap(), "--json"],
    );
    let again: serde_json::Value = serde_json::from_str(&again).unwrap();
    assert_eq!(again["reconstruction"]["iterations"], 0, "{again}");
    assert_eq!(again["reconstruction"]["voxels"], r["voxels"], "{again}");
    // The same field and the same fusion: the same volume.
    assert_eq!(again["voxel_count"], report["voxel_count"]);
    // A field that is not one is refused with its reason; so is a depth tower that is
    // not one, before any training.
    for (flag, reason) in [
        ("--svraster", "field.json"),
        ("--depth-model", "depth_tower.json"),
    ] {
        let bad = lesv(&[
            "fuse",
            demo.scene.to_str().unwrap(),
            "--data",
            demo.data.to_str().unwrap(),
            "--scene-id",
            "bad",
            flag,
            demo.scene.to_str().unwrap(),
        ]);
        assert!(!bad.status.success());
        let stderr = String::from_utf8_lossy(&bad.stderr);
        assert!(stderr.contains(reason), "{flag}: {stderr}");
    }
}

/// How long the job test waits for a state.
const WAIT: Duration = Duration::from_secs(180);

/// A server whose jobs may read `root`, with the tiny depth tower as their prior.
fn server(data: &Path, root: &Path) -> Server {
    let depth = lesv_models::depth::dev_tiny_depth_tower();
    let (_, runtime) = tiny_tower();
    Server::start_with(
        data,
        &[
            "--allow-root",
            root.to_str().unwrap(),
            "--depth-model",
            depth.to_str().unwrap(),
            "--onnxruntime",
            runtime.to_str().unwrap(),
        ],
    )
}

#[tokio::test(flavor = "multi_thread")]
async fn a_reconstruction_job_shows_its_training_and_resumes_from_its_checkpoint_after_sigkill() {
    let demo = depth_free_room();
    let root = demo.scene.parent().unwrap();
    let mut server = server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let options = FusionOptions {
        reconstruction: Some(lesv_proto::v1::ReconstructionOptions {
            iterations: Some(240),
            adapt_every: Some(40),
            checkpoint_every: Some(40),
            patches: Some(16),
            ..Default::default()
        }),
        ..Default::default()
    };
    let submitted = client
        .submit_fusion(demo.scene.to_str().unwrap(), "room", options)
        .await
        .unwrap();
    // Training reports its iteration, loss and PSNR in the stage, and as numbers.
    let training = wait_for_job(&mut client, &submitted.id, "training", WAIT, |j| {
        j.stage.starts_with("reconstructing (iteration") && j.fraction > 0.3
    })
    .await;
    assert!(training.stage.contains("PSNR"), "{training:?}");
    let numbers = training
        .training
        .expect("the job carries its training numbers");
    assert_eq!(numbers.iterations, 240, "{numbers:?}");
    assert!(
        numbers.iteration > 0 && numbers.iteration <= 240,
        "{numbers:?}"
    );
    assert!(numbers.loss > 0.0 && numbers.psnr > 5.0, "{numbers:?}");
    // The same numbers as the stage text, which is written at the same moment.
    assert!(
        training
            .stage
            .contains(&format!("PSNR {:.1} dB", numbers.psnr)),
        "{training:?}"
    );
    let checkpoint = demo
        .data
        .join("feature-cache/reconstruction/room/checkpoint");
    let started = Instant::now();
    while !checkpoint.join("state.json").exists() {
        assert!(started.elapsed() < Duration::from_secs(60), "no checkpoint");
        tokio::time::sleep(Duration::from_millis(10)).await;
    }
    server.child.kill().unwrap(); // SIGKILL mid-training
    server.child.wait().unwrap();
    drop(server);
    let state: serde_json::Value =
        serde_json::from_slice(&std::fs::read(checkpoint.join("state.json")).unwrap()).unwrap();
    let saved_at = state["iteration"].as_u64().unwrap();
    assert!(saved_at >= 40 && saved_at.is_multiple_of(40), "{state}");

    let server = self::server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let done = wait_for_job(&mut client, &submitted.id, "the re-run", WAIT, |j| {
        !matches!(j.state(), JobState::Queued | JobState::Running)
    })
    .await;
    assert_eq!(done.state(), JobState::Succeeded, "{}", done.message);
    assert_eq!(done.attempts, 2);
    let manifest: serde_json::Value = serde_json::from_slice(
        &std::fs::read(demo.data.join("scenes/room/manifest.json")).unwrap(),
    )
    .unwrap();
    let r = &manifest["provenance"]["job"]["reconstruction"];
    // Resumed where it was saved (or at a later checkpoint the first run still wrote),
    // the server's depth tower the prior of every frame.
    assert!(r["resumed_at"].as_u64().unwrap() >= saved_at, "{r}");
    assert_eq!(r["frames_with_prior"], 12, "{r}");
    assert_eq!(r["iterations"], 240);
    // Finished: the checkpoint is gone, the field stays for reuse.
    assert!(!checkpoint.exists());
    assert!(
        demo.data
            .join("feature-cache/reconstruction/room/field/field.json")
            .exists()
    );
    assert!(client.get_scene("room").await.unwrap().voxel_count > 1000);
}

#[tokio::test(flavor = "multi_thread")]
async fn reconstruction_options_out_of_range_are_refused_at_submission() {
    let demo = depth_free_room();
    let root = demo.scene.parent().unwrap();
    let server = server(&demo.data, root);
    let mut client = Client::connect(&server.url()).await.unwrap();
    let cases = [
        (
            lesv_proto::v1::ReconstructionOptions {
                iterations: Some(0),
                ..Default::default()
            },
            "iterations 0",
        ),
        (
            lesv_proto::v1::ReconstructionOptions {
                sh_degree: Some(4),
                ..Default::default()
            },
            "sh_degree 4",
        ),
        (
            lesv_proto::v1::ReconstructionOptions {
                init_level: Some(12),
                ..Default::default()
            },
            "init_level 12",
        ),
        (
            lesv_proto::v1::ReconstructionOptions {
                photometric: "huber".into(),
                ..Default::default()
            },
            "photometric",
        ),
    ];
    for (reconstruction, said) in cases {
        let e = client
            .submit_fusion(
                demo.scene.to_str().unwrap(),
                "room",
                FusionOptions {
                    reconstruction: Some(reconstruction),
                    ..Default::default()
                },
            )
            .await
            .unwrap_err();
        assert_eq!(e.code(), Some(tonic::Code::InvalidArgument), "{e:?}");
        assert!(e.to_string().contains(said), "{said}: {e}");
    }
    // A field outside the allowed roots reads as missing.
    let e = client
        .submit_fusion(
            demo.scene.to_str().unwrap(),
            "room",
            FusionOptions {
                svraster: "/etc".into(),
                ..Default::default()
            },
        )
        .await
        .unwrap_err();
    assert!(e.to_string().contains("svraster"), "{e}");
}

/// The method's check, at test size: the synthetic room with every depth map withheld
/// (colours and features given) next to the same room with depth, both fused through
/// the real CLI and scored by point transfer over gRPC. README "Reconstruction" has the
/// full-size numbers (48 views of 160 x 120, 4000 iterations).
#[test]
fn the_depth_free_room_is_labelled_well_above_chance_next_to_its_depth_given_twin() {
    let size: Vec<String> = ["--frames", "24", "--width", "96", "--height", "72"]
        .iter()
        .map(|s| s.to_string())
        .collect();
    let given = demo_scene_with(0, &size);
    let mut no_depth = size.clone();
    no_depth.push("--no-depth".into());
    let free = demo_scene_with(0, &no_depth);
    // The same, with a monocular prior per frame (true disparity under a random scale and
    // shift per frame, warped and noisy, as `lesv demo-scene --mono-depth` simulates it).
    no_depth.push("--mono-depth".into());
    let mono = demo_scene_with(0, &no_depth);
    fuse(&given.scene, &given.data, "given", &[]);
    let train = ["--iterations", "1500", "--json"];
    let report: serde_json::Value =
        serde_json::from_str(&fuse(&free.scene, &free.data, "free", &train)).unwrap();
    let mono_report: serde_json::Value =
        serde_json::from_str(&fuse(&mono.scene, &mono.data, "mono", &train)).unwrap();
    assert_eq!(mono_report["reconstruction"]["frames_with_prior"], 24);
    assert_eq!(report["reconstruction"]["frames_with_prior"], 0);
    // Every view fits its prior to the field, so every view fuses the sharpened depth.
    assert_eq!(mono_report["reconstruction"]["frames_depth_from_prior"], 24);
    assert_eq!(report["reconstruction"]["frames_depth_from_prior"], 0);
    let given_server = Server::start(&given.data);
    let free_server = Server::start(&free.data);
    let mono_server = Server::start(&mono.data);
    let with_depth = served_miou(&given_server, "given", &given);
    let without = served_miou(&free_server, "free", &free);
    let with_prior = served_miou(&mono_server, "mono", &mono);
    eprintln!(
        "mIoU with depth {with_depth:.3}, without {without:.3}, without but with a monocular prior {with_prior:.3} (chance {:.3}); reconstruction {}",
        1.0 / lesv_synthetic::CLASS_NAMES.len() as f64,
        report["reconstruction"]
    );
    assert!(with_depth > 0.45, "{with_depth}");
    assert!(without > MIN_DEPTH_FREE_MIOU, "{without}");
    assert!(with_prior > MIN_DEPTH_FREE_MIOU, "{with_prior}");
    // The prior's sharp depth is what fusion takes: it labels markedly better than the
    // field's depth alone (0.466 against 0.384 when this was written; without the
    // sharpening the prior gave about 0.37).
    assert!(with_prior > without + 0.04, "{with_prior} vs {without}");
    // The prior's work is the depth: against the twin's true depth maps (the same
    // cameras), the rendered depth is markedly closer with it than without.
    let (plain, guided) = (
        depth_error(&free, "free", &given),
        depth_error(&mono, "mono", &given),
    );
    eprintln!(
        "rendered depth: median relative error {plain:.3} without the prior, {guided:.3} with it"
    );
    assert!(guided < 0.8 * plain, "{guided} vs {plain}");
}

/// The median relative error of the depth `demo`'s reconstruction `id` rendered, against
/// the depth maps of `truth` (the same scene with depth), over pixels both have.
fn depth_error(demo: &Demo, id: &str, truth: &Demo) -> f64 {
    let scene = lesv_scene::read_scene(&truth.scene).unwrap();
    let mut errors = Vec::new();
    for frame in &scene.frames {
        let want = frame.load_depth().unwrap();
        let got = lesv_scene::npy::read_f32(
            &demo
                .data
                .join(format!("reconstruction/{id}/depth/{:06}.npy", frame.index)),
        )
        .unwrap();
        let (gh, gw) = (got.shape[0], got.shape[1]);
        let (w, h) = (frame.intrinsics.width, frame.intrinsics.height);
        for (p, &d) in got.data.iter().enumerate() {
            let u = ((p % gw) as f64 + 0.5) * w as f64 / gw as f64;
            let v = ((p / gw) as f64 + 0.5) * h as f64 / gh as f64;
            let t = want.at_image_pixel(u, v, w, h);
            if d.is_finite() && t.is_finite() && t > 0.0 {
                errors.push(((d - t) / t).abs() as f64);
            }
        }
    }
    assert!(!errors.is_empty());
    errors.sort_by(f64::total_cmp);
    errors[errors.len() / 2]
}

/// What the test-size depth-free room must reach: measured 0.346 (with depth 0.539, chance
/// 0.083) on a 2-core Xeon; an untrained or misplaced field scores near chance.
const MIN_DEPTH_FREE_MIOU: f64 = 0.25;
