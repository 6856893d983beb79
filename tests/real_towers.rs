//! The export scripts against the real architectures: random-weight SigLIP and SigLIP2
//! checkpoints written by transformers itself (`scripts/make-hf-checkpoints.py`), exported
//! by `deploy/models/export_siglip_text.py`, loaded by a real server and compared with
//! Hugging Face's own embeddings; and `deploy/models/export_radio.py` on a timm
//! VisionTransformer standing in for RADIO (`scripts/check-radio-export.py`);
//! `deploy/models/export_depth_anything.py` on a random Depth Anything checkpoint; and
//! `deploy/models/export_svraster.py` on a checkpoint in SVRaster's layout.
//!
//! They need PyTorch and transformers in `.tools/hf-venv` (`scripts/setup-tools --hf`, or
//! `LESV_HF_PYTHON`). Without them they say so and skip, unless `LESV_REQUIRE_HF=1`
//! (CI), where a missing venv is a failure.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use lesv_scene::npy;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .into()
}

/// The venv's python, or None (after saying why) when the tests may skip.
fn hf_python() -> Option<PathBuf> {
    let python = std::env::var_os("LESV_HF_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| repo().join(".tools/hf-venv/bin/python"));
    let usable = python.exists()
        && Command::new(&python)
            .args(["-c", "import torch, transformers, sentencepiece, timm"])
            .output()
            .is_ok_and(|o| o.status.success());
    if usable {
        return Some(python);
    }
    let why = format!(
        "{} has no torch/transformers/sentencepiece/timm: run scripts/setup-tools --hf",
        python.display()
    );
    assert!(
        std::env::var("LESV_REQUIRE_HF").as_deref() != Ok("1"),
        "LESV_REQUIRE_HF=1 but {why}"
    );
    eprintln!("skipping the real-architecture tests: {why}");
    None
}

fn run_python(python: &Path, args: &[&str]) -> String {
    let out = Command::new(python)
        .args(args)
        .current_dir(repo())
        .env("RUST_LOG", "warn")
        .output()
        .expect("run python");
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.status.success(), "python {args:?} failed:\n{text}");
    text
}

#[derive(serde::Deserialize)]
struct HfReference {
    texts: Vec<String>,
    embeddings: Vec<Vec<f32>>,
}

#[tokio::test(flavor = "multi_thread")]
async fn exported_siglip_and_siglip2_text_towers_give_hugging_faces_embeddings() {
    let Some(python) = hf_python() else { return };
    let (_, runtime) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let checkpoints = tmp.path().join("checkpoints");
    run_python(
        &python,
        &[
            "scripts/make-hf-checkpoints.py",
            checkpoints.to_str().unwrap(),
        ],
    );
    for (name, padding) in [("siglip", "right"), ("siglip2", "left")] {
        let out = tmp.path().join(format!("tower-{name}"));
        let said = run_python(
            &python,
            &[
                "deploy/models/export_siglip_text.py",
                checkpoints.join(name).to_str().unwrap(),
                out.to_str().unwrap(),
                "--lesv",
                LESV,
                "--onnxruntime",
                runtime.to_str().unwrap(),
            ],
        );
        assert!(said.contains("lesv vs HF cosine min"), "{said}");
        let spec: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(out.join("text_tower.json")).unwrap())
                .unwrap();
        assert_eq!(spec["padding_side"], padding, "{name}: {spec}");
        if name == "siglip" {
            // Shipped as SentencePiece only: the export converted it.
            assert!(!checkpoints.join(name).join("tokenizer.json").exists());
            assert!(said.contains("converted from SentencePiece"), "{said}");
        }
        // The server, loading the written directory, answers EncodeText with Hugging
        // Face's embeddings (the script's reference, from get_text_features).
        let reference: HfReference =
            serde_json::from_str(&std::fs::read_to_string(out.join("hf_reference.json")).unwrap())
                .unwrap();
        assert!(
            reference.texts.iter().any(|t| t.len() > 200),
            "a truncated probe"
        );
        assert!(
            reference.texts.iter().any(|t| t.contains("  ")),
            "a spaced probe"
        );
        let data = tmp.path().join(format!("data-{name}"));
        let server = Server::start_with(
            &data,
            &[
                "--text-model",
                out.to_str().unwrap(),
                "--onnxruntime",
                runtime.to_str().unwrap(),
                "--no-jobs",
            ],
        );
        let mut client = lesv_client::Client::connect(&server.url()).await.unwrap();
        let answer = client.encode_text(&reference.texts).await.unwrap();
        let dim = answer.dim as usize;
        for (i, (got, want)) in answer
            .embeddings
            .iter()
            .zip(&reference.embeddings)
            .enumerate()
        {
            assert_eq!(got.values.len(), dim);
            let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt();
            let cos = got.values.iter().zip(want).map(|(a, b)| a * b).sum::<f32>()
                / (norm(&got.values) * norm(want));
            assert!(
                cos >= 0.9999,
                "{name}: text {i} {:?}: cosine {cos} with Hugging Face",
                reference.texts[i]
            );
        }
    }
}

#[test]
fn the_radio_export_patches_scra_applies_the_head_and_writes_a_tower_lesv_runs() {
    let Some(python) = hf_python() else { return };
    let (_, runtime) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("image-tower");
    let said = run_python(
        &python,
        &[
            "scripts/check-radio-export.py",
            out.to_str().unwrap(),
            "--lesv",
            LESV,
            "--onnxruntime",
            runtime.to_str().unwrap(),
        ],
    );
    for step in [
        "scra: equals its definition",
        "head: applied to each of 20 spatial tokens",
        "64x80: 20 tokens of 32",
        "32x144: 18 tokens of 32",
        "lesv extract: 2 frames",
    ] {
        assert!(said.contains(step), "missing {step:?} in:\n{said}");
    }
    let spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("image_tower.json")).unwrap())
            .unwrap();
    assert_eq!(spec["scra"], true);
    assert_eq!(spec["input_size"], serde_json::json!([64, 80]));
}

/// `deploy/models/export_svraster.py` on a checkpoint in the reference layout: a field
/// this repository trained, written the way SVRaster's `SVInOut.save` writes one
/// (`scripts/make-svraster-checkpoint.py`: octpaths, sorted grid points, sh0 / shs), comes
/// back as the same field, and `lesv fuse --svraster` fuses the same volume from it.
#[test]
fn an_svraster_checkpoint_exports_to_the_field_it_was_made_from() {
    let Some(python) = hf_python() else { return };
    let extra: Vec<String> = [
        "--no-depth",
        "--frames",
        "8",
        "--width",
        "48",
        "--height",
        "36",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let demo = demo_scene_with(5, &extra);
    let trained = fuse(
        &demo.scene,
        &demo.data,
        "trained",
        &["--iterations", "120", "--adapt-every", "40", "--json"],
    );
    let trained: serde_json::Value = serde_json::from_str(&trained).unwrap();
    let field = demo.data.join("reconstruction/trained/field");
    let checkpoint = demo.data.join("iter000120_model.pt");
    let exported = demo.data.join("exported");
    run_python(
        &python,
        &[
            "scripts/make-svraster-checkpoint.py",
            field.to_str().unwrap(),
            checkpoint.to_str().unwrap(),
        ],
    );
    run_python(
        &python,
        &[
            "deploy/models/export_svraster.py",
            checkpoint.to_str().unwrap(),
            exported.to_str().unwrap(),
        ],
    );
    let (_, keys) = npy::read_i32(&exported.join("keys.npy")).unwrap();
    let (_, original_keys) = npy::read_i32(&field.join("keys.npy")).unwrap();
    assert_eq!(keys, original_keys);
    for file in ["density.npy", "sh.npy"] {
        let a = npy::read_f32(&exported.join(file)).unwrap();
        let b = npy::read_f32(&field.join(file)).unwrap();
        assert_eq!(a.shape, b.shape, "{file}");
        assert_eq!(a.data, b.data, "{file}");
    }
    let imported = fuse(
        &demo.scene,
        &demo.data,
        "imported",
        &["--svraster", exported.to_str().unwrap(), "--json"],
    );
    let imported: serde_json::Value = serde_json::from_str(&imported).unwrap();
    assert_eq!(
        imported["voxel_count"], trained["voxel_count"],
        "{imported}"
    );
    assert_eq!(imported["reconstruction"]["frames_rendered"], 8);
}

/// `deploy/models/export_depth_anything.py` on a random-weight Depth Anything checkpoint
/// written by transformers itself (DINOv2 backbone, DPT neck, relative-depth head, DPT
/// processor): the graph keeps its input size dynamic, and LESV's depth tower gives the
/// PyTorch model's output on the script's probe image.
#[test]
fn a_depth_anything_export_runs_in_lesv_as_in_pytorch() {
    let Some(python) = hf_python() else { return };
    let (_, runtime) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let checkpoints = tmp.path().join("hf");
    run_python(
        &python,
        &[
            "scripts/make-hf-checkpoints.py",
            checkpoints.to_str().unwrap(),
            "--only",
            "depth-anything",
        ],
    );
    let out = tmp.path().join("depth-tower");
    let said = run_python(
        &python,
        &[
            "deploy/models/export_depth_anything.py",
            checkpoints.join("depth-anything").to_str().unwrap(),
            out.to_str().unwrap(),
        ],
    );
    for step in [
        "onnxruntime vs torch at 98x70",
        "onnxruntime vs torch at 42x70",
        "correlation",
    ] {
        assert!(said.contains(step), "missing {step:?} in:\n{said}");
    }
    let tower = lesv_models::depth::DepthTower::load(&out, &runtime).unwrap();
    let (image, reference) = lesv_models::depth::read_reference(&out).unwrap();
    let got = tower.predict(&image).unwrap();
    assert_eq!((got.width, got.height), (98, 70));
    assert_eq!((reference.width, reference.height), (98, 70));
    let want = reference.data;
    let scale = want.iter().fold(0.0f32, |m, v| m.max(v.abs())).max(1e-6);
    let worst = got
        .data
        .iter()
        .zip(&want)
        .map(|(a, b)| (a - b).abs() / scale)
        .fold(0.0f32, f32::max);
    assert!(
        worst < 1e-3,
        "largest difference {worst} of the output's range"
    );
}
