//! The Python client (`client/python`), installed as users install it, against a real
//! server: its own pytest suite, and the same labels from Python, the Rust client and the
//! CLI for the same requests.
//!
//! The venv is `.tools/client-venv` (`scripts/setup-tools` builds it); without it these
//! tests say so and skip, unless `LESV_REQUIRE_PYTHON=1` (CI) makes that a failure.

mod common;

use std::path::{Path, PathBuf};
use std::process::Command;

use common::*;
use lesv_client::{Client, Labels, TransferOptions};
use lesv_scene::npy;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .unwrap()
        .to_path_buf()
}

/// The venv's python, or `None` (after saying why) when the test should skip.
fn python() -> Option<PathBuf> {
    let python = repo().join(".tools/client-venv/bin/python");
    let installed = python.exists()
        && Command::new(&python)
            .args(["-c", "import lesv, pytest"])
            .status()
            .is_ok_and(|s| s.success());
    if installed {
        return Some(python);
    }
    assert!(
        std::env::var_os("LESV_REQUIRE_PYTHON").is_none(),
        "LESV_REQUIRE_PYTHON is set but {} cannot import lesv and pytest: run scripts/setup-tools",
        python.display()
    );
    eprintln!(
        "skipped: no Python client venv at {} (scripts/setup-tools builds it)",
        python.display()
    );
    None
}

/// `python -c script`'s standard output; the test fails with its stderr if it fails.
fn run_python(python: &Path, script: &str) -> Vec<u8> {
    let run = Command::new(python).args(["-c", script]).output().unwrap();
    assert!(
        run.status.success(),
        "python failed:\n{script}\n{}",
        String::from_utf8_lossy(&run.stderr)
    );
    run.stdout
}

#[test]
fn python_client_suite_passes_against_a_real_server() {
    let Some(python) = python() else { return };
    let out = Command::new(python)
        .args([
            "-m",
            "pytest",
            "-q",
            "-p",
            "no:cacheprovider",
            "client/python/tests",
        ])
        .current_dir(repo())
        .env("LESV_BIN", LESV)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "pytest failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    // Not vacuous: the suite ran tests, and none skipped.
    assert!(
        stdout.contains(" passed") && !stdout.contains("skipped"),
        "{stdout}"
    );
}

/// Python, the Rust client and `lesv transfer`, same points and label set, both label
/// forms (texts for the server's tower, and embeddings): identical labels.
#[tokio::test(flavor = "multi_thread")]
async fn python_rust_and_cli_give_identical_labels() {
    let Some(python) = python() else { return };
    let demo = demo_scene_with(0, &tower_flags());
    fuse(&demo.scene, &demo.data, "room", &[]);
    let server = Server::start_with(
        &demo.data,
        &tower_flags().iter().map(String::as_str).collect::<Vec<_>>(),
    );
    let gt = demo.scene.join("gt");
    let points = lesv_scene::read_points(&gt.join("points.npy")).unwrap();
    let classes: Vec<String> = serde_json::from_str::<serde_json::Value>(
        &std::fs::read_to_string(gt.join("classes.json")).unwrap(),
    )
    .unwrap()["classes"]
        .as_array()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap().to_string())
        .collect();
    let embeddings = npy::read_f32(&gt.join("label_embeddings.npy")).unwrap();
    let tmp = tempfile::tempdir().unwrap();

    let mut client = Client::connect(&server.url()).await.unwrap();
    for (form, labels, cli_flag, cli_value, py_arg) in [
        (
            "texts",
            Labels::texts(classes.clone()).unwrap(),
            "--labels",
            classes.join(","),
            format!("labels={classes:?}"),
        ),
        (
            "embeddings",
            Labels::new(
                embeddings.shape[0],
                embeddings.shape[1],
                embeddings.data.clone(),
            )
            .unwrap(),
            "--label-embeddings",
            gt.join("label_embeddings.npy").display().to_string(),
            format!(
                "label_embeddings=np.load({:?})",
                gt.join("label_embeddings.npy")
            ),
        ),
    ] {
        let rust = client
            .transfer_points("room", &points, &labels, TransferOptions::default())
            .await
            .unwrap()
            .labels;

        let cli_out = tmp.path().join(format!("cli-{form}.npy"));
        lesv_ok(&[
            "transfer",
            "--server",
            &server.url(),
            "--scene",
            "room",
            "--points",
            gt.join("points.npy").to_str().unwrap(),
            cli_flag,
            &cli_value,
            "--out",
            cli_out.to_str().unwrap(),
        ]);
        let (_, cli) = npy::read_i32(&cli_out).unwrap();

        let py_out = tmp.path().join(format!("py-{form}.npy"));
        let script = format!(
            "import lesv, numpy as np\n\
             with lesv.Client({addr:?}) as c:\n    \
                 labels = c.transfer('room', np.load({points:?}), {py_arg}, chunk_points=10000)\n\
             assert labels.dtype == np.int32\n\
             np.save({out:?}, labels)\n",
            addr = server.addr,
            points = gt.join("points.npy"),
            out = py_out,
        );
        run_python(&python, &script);
        let (_, py) = npy::read_i32(&py_out).unwrap();

        assert_eq!(rust.len(), points.len());
        assert!(
            rust.iter().any(|&l| l > 0),
            "{form}: a degenerate answer proves nothing"
        );
        assert_eq!(py, rust, "{form}: Python and Rust clients differ");
        assert_eq!(cli, rust, "{form}: the CLI and the Rust client differ");
    }

    // And a Similarity answer: the same voxels and scores, best first, from all three.
    let rust = client
        .similarity(
            "room",
            &lesv_client::Query::Text("sofa".into()),
            &lesv_client::SimilarityOptions {
                top_k: Some(50),
                ..Default::default()
            },
        )
        .await
        .unwrap()
        .voxels;
    let cli: serde_json::Value = serde_json::from_str(&lesv_ok(&[
        "query",
        "--server",
        &server.url(),
        "--scene",
        "room",
        "--text",
        "sofa",
        "--top-k",
        "50",
        "--json",
    ]))
    .unwrap();
    let script = format!(
        "import lesv, json\n\
         with lesv.Client({addr:?}) as c:\n    \
             v = c.similarity('room', text='sofa', top_k=50)\n\
         print(json.dumps({{'ids': [int(i) for i in v.ids], 'scores': [float(s) for s in v.scores]}}))\n",
        addr = server.addr,
    );
    let py: serde_json::Value = serde_json::from_slice(&run_python(&python, &script)).unwrap();
    assert_eq!(rust.len(), 50);
    for (i, voxel) in cli["voxels"].as_array().unwrap().iter().enumerate() {
        assert_eq!(voxel["id"].as_u64().unwrap(), rust.ids[i], "CLI voxel {i}");
        assert_eq!(
            py["ids"][i].as_u64().unwrap(),
            rust.ids[i],
            "Python voxel {i}"
        );
        assert_eq!(voxel["score"].as_f64().unwrap() as f32, rust.scores[i]);
        assert_eq!(py["scores"][i].as_f64().unwrap() as f32, rust.scores[i]);
    }
}
