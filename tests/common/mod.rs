//! Helpers shared by the end-to-end test binaries: the real `lesv` binary, a real
//! server process on loopback, synthetic scenes in temporary directories.
#![allow(dead_code)] // each test binary uses its own subset

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};

pub mod postgres;
pub mod s3;

use lesv_scene::npy;
use lesv_synthetic as synthetic;

pub const LESV: &str = env!("CARGO_BIN_EXE_lesv");

pub fn lesv(args: &[&str]) -> std::process::Output {
    Command::new(LESV)
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("run lesv")
}

pub fn lesv_ok(args: &[&str]) -> String {
    let out = lesv(args);
    assert!(
        out.status.success(),
        "lesv {args:?} failed:\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8(out.stdout).unwrap()
}

/// `lesv fuse SCENE --data DATA --scene-id ID EXTRA...`: its output (the test fails with
/// lesv's message if the fusion does).
pub fn fuse(scene: &Path, data: &Path, id: &str, extra: &[&str]) -> String {
    let mut args = vec![
        "fuse",
        scene.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
        "--scene-id",
        id,
    ];
    args.extend_from_slice(extra);
    lesv_ok(&args)
}

/// A `lesv serve` process on an ephemeral port, killed on drop.
pub struct Server {
    pub child: Child,
    pub addr: String,
    /// The viewer's address, when started with `--http`.
    pub viewer: Option<String>,
}

impl Server {
    pub fn start(data: &Path) -> Server {
        Server::start_with(data, &[])
    }

    /// A server with extra `serve` flags (e.g. `--text-model DIR`).
    pub fn start_with(data: &Path, extra: &[&str]) -> Server {
        Server::start_env(data, extra, &[])
    }

    /// [`Server::start_with`] with extra environment variables.
    pub fn start_env(data: &Path, extra: &[&str], env: &[(&str, &str)]) -> Server {
        let mut args = vec![
            "serve",
            "--data",
            data.to_str().unwrap(),
            "--addr",
            "127.0.0.1:0",
            "--rescan-secs",
            "1",
        ];
        args.extend(extra);
        Server::spawn_env(&args, env)
    }

    /// `lesv ARGS` (a `serve` command line, addresses included), once it says where it
    /// listens.
    pub fn spawn(args: &[&str]) -> Server {
        Server::spawn_program_env(LESV, args, &[])
    }

    /// [`Server::spawn`] with extra environment variables.
    pub fn spawn_env(args: &[&str], env: &[(&str, &str)]) -> Server {
        Server::spawn_program_env(LESV, args, env)
    }

    /// `PROGRAM ARGS` that ends up running `lesv serve` (e.g. `prlimit … -- lesv serve …`).
    pub fn spawn_program(program: &str, args: &[&str]) -> Server {
        Server::spawn_program_env(program, args, &[])
    }

    fn spawn_program_env(program: &str, args: &[&str], env: &[(&str, &str)]) -> Server {
        let mut child = Command::new(program)
            .args(args)
            .env("RUST_LOG", "warn")
            .envs(env.iter().copied())
            .stdout(Stdio::piped())
            .spawn()
            .expect("start lesv serve");
        let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
        let mut viewer = None;
        let addr = loop {
            let line = lines
                .next()
                .expect("server exited before listening")
                .unwrap();
            if let Some(addr) = line.strip_prefix("lesv: listening on ") {
                break addr.to_string();
            }
            if let Some(url) = line.strip_prefix("lesv: viewer on ") {
                viewer = Some(url.trim_end_matches('/').to_string());
            }
        };
        Server {
            child,
            addr,
            viewer,
        }
    }

    pub fn url(&self) -> String {
        format!("http://{}", self.addr)
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct Demo {
    pub _tmp: tempfile::TempDir,
    pub scene: PathBuf,
    pub data: PathBuf,
}

pub fn demo_scene(seed: u64) -> Demo {
    demo_scene_with(seed, &[])
}

/// A synthetic room from `lesv demo-scene` with extra flags (e.g. `--text-model DIR`).
pub fn demo_scene_with(seed: u64, extra: &[String]) -> Demo {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("scene");
    let data = tmp.path().join("data");
    let seed = seed.to_string();
    let mut args = vec![
        "demo-scene",
        "--out",
        scene.to_str().unwrap(),
        "--seed",
        &seed,
    ];
    args.extend(extra.iter().map(String::as_str));
    lesv_ok(&args);
    Demo {
        _tmp: tmp,
        scene,
        data,
    }
}

/// Mean IoU of a served scene's transfer of `demo`'s ground-truth points.
pub fn served_miou(server: &Server, scene_id: &str, demo: &Demo) -> f64 {
    let gt = demo.scene.join("gt");
    let pred = demo.data.join(format!("{scene_id}.npy"));
    lesv_ok(&[
        "transfer",
        "--server",
        &server.url(),
        "--scene",
        scene_id,
        "--points",
        gt.join("points.npy").to_str().unwrap(),
        "--label-embeddings",
        gt.join("label_embeddings.npy").to_str().unwrap(),
        "--out",
        pred.to_str().unwrap(),
    ]);
    miou_of(&pred, &gt.join("labels.npy"))
}

pub fn miou_of(pred: &Path, truth: &Path) -> f64 {
    let (_, p) = npy::read_i32(pred).unwrap();
    let (_, t) = npy::read_i32(truth).unwrap();
    assert_eq!(p.len(), t.len());
    lesv_eval::mean_iou(&p, &t, synthetic::CLASS_NAMES.len()).0
}

/// The tiny text tower and ONNX Runtime that `scripts/setup-tools` makes, or a panic
/// saying so (text tests must not pass vacuously).
pub fn tiny_tower() -> (PathBuf, PathBuf) {
    let (dir, runtime) = lesv_models::text::dev_tiny_tower();
    assert!(
        dir.join("text_tower.json").exists() && runtime.exists(),
        "the tiny text tower or ONNX Runtime is missing ({} / {}): run scripts/setup-tools",
        dir.display(),
        runtime.display()
    );
    (dir, runtime)
}

/// The `--text-model` and `--onnxruntime` flags of the tiny text tower.
pub fn tower_flags() -> Vec<String> {
    let (dir, runtime) = tiny_tower();
    vec![
        "--text-model".into(),
        dir.display().to_string(),
        "--onnxruntime".into(),
        runtime.display().to_string(),
    ]
}

/// Where grpcurl is: on PATH, or in .tools/bin.
pub fn grpcurl() -> PathBuf {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let local = root.join(".tools/bin/grpcurl");
    if local.exists() {
        return local;
    }
    which("grpcurl").expect("grpcurl is missing: run scripts/setup-tools")
}

pub fn which(name: &str) -> Result<PathBuf, ()> {
    std::env::var_os("PATH")
        .and_then(|paths| {
            std::env::split_paths(&paths)
                .map(|d| d.join(name))
                .find(|p| p.is_file())
        })
        .ok_or(())
}

/// Polls job `id` until `done` holds, failing with `what` after `limit`.
pub async fn wait_for_job(
    client: &mut lesv_client::Client,
    id: &str,
    what: &str,
    limit: std::time::Duration,
    done: impl Fn(&lesv_client::Job) -> bool,
) -> lesv_client::Job {
    let started = std::time::Instant::now();
    loop {
        let job = client.get_job(id).await.unwrap();
        if done(&job) {
            return job;
        }
        assert!(
            started.elapsed() < limit,
            "timed out waiting for {what}: {job:?}"
        );
        tokio::time::sleep(std::time::Duration::from_millis(20)).await;
    }
}

/// A file of the repository, as text.
pub fn repo_file(path: &str) -> String {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    std::fs::read_to_string(root.join(path)).unwrap_or_else(|e| panic!("{path}: {e}"))
}

/// A CA, and a server certificate for 127.0.0.1 and localhost that it signed, as PEM
/// files in `dir`: (ca.pem, cert.pem, key.pem).
pub fn certificates(dir: &Path) -> (Vec<u8>, std::path::PathBuf, std::path::PathBuf) {
    let ca_key = rcgen::KeyPair::generate().unwrap();
    let mut ca_params = rcgen::CertificateParams::new(Vec::<String>::new()).unwrap();
    ca_params.is_ca = rcgen::IsCa::Ca(rcgen::BasicConstraints::Unconstrained);
    ca_params
        .distinguished_name
        .push(rcgen::DnType::CommonName, "lesv test CA");
    let ca = ca_params.self_signed(&ca_key).unwrap();
    let issuer = rcgen::Issuer::new(ca_params, ca_key);
    let key = rcgen::KeyPair::generate().unwrap();
    let params =
        rcgen::CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()])
            .unwrap();
    let cert = params.signed_by(&key, &issuer).unwrap();
    let (cert_path, key_path) = (dir.join("cert.pem"), dir.join("key.pem"));
    std::fs::write(&cert_path, cert.pem()).unwrap();
    std::fs::write(&key_path, key.serialize_pem()).unwrap();
    // A client certificate from the same CA, for the mTLS test.
    let client_key = rcgen::KeyPair::generate().unwrap();
    let client = rcgen::CertificateParams::new(vec!["robot-7".to_string()])
        .unwrap()
        .signed_by(&client_key, &issuer)
        .unwrap();
    std::fs::write(dir.join("client.pem"), client.pem()).unwrap();
    std::fs::write(dir.join("client.key"), client_key.serialize_pem()).unwrap();
    std::fs::write(dir.join("ca.pem"), ca.pem()).unwrap();
    (ca.pem().into_bytes(), cert_path, key_path)
}

/// Every volume a Kubernetes pod spec's first container mounts is one the pod declares.
pub fn assert_mounts_declared(pod: &yaml_rust2::Yaml) {
    let volumes: Vec<&str> = pod["volumes"]
        .as_vec()
        .unwrap()
        .iter()
        .map(|v| v["name"].as_str().unwrap())
        .collect();
    for mount in pod["containers"][0]["volumeMounts"].as_vec().unwrap() {
        assert!(
            volumes.contains(&mount["name"].as_str().unwrap()),
            "{mount:?} mounts a volume the pod does not declare"
        );
    }
}

/// A loopback port nothing listens on (just now).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// The names in a directory (its scenes, say), sorted.
pub fn dir_names(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .unwrap_or_else(|e| panic!("{}: {e}", dir.display()))
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    names.sort();
    names
}
