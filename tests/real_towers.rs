//! The export scripts against the real architectures: random-weight SigLIP and SigLIP2
//! checkpoints written by transformers itself (`scripts/make-hf-checkpoints.py`), exported
//! by `deploy/models/export_siglip_text.py`, loaded by a real server and compared with
//! Hugging Face's own embeddings; and `deploy/models/export_radio.py` on a timm
//! VisionTransformer standing in for RADIO (`scripts/check-radio-export.py`).
//!
//! They need PyTorch and transformers in `.tools/hf-venv` (`scripts/setup-tools --hf`, or
//! `LESV_HF_PYTHON`). Without them they say so and skip, unless `LESV_REQUIRE_HF=1`
//! (CI), where a missing venv is a failure.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;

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
