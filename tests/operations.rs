//! End to end for operating the server: TLS and bearer tokens, the exposure rule, load
//! shedding, limits, metrics, JSON logs, the configuration file and `lesv config check`,
//! SIGTERM draining. Real `lesv serve` processes over loopback, real certificates.

mod common;

use std::io::{BufRead, BufReader, Read, Write};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

use common::*;
use lesv_client::{Client, ConnectOptions, Labels, SimilarityOptions};
use tonic::Code;

const TOKEN: &str = "test-token-0123456789abcdef";

#[tokio::test(flavor = "multi_thread")]
async fn with_a_client_ca_only_clients_with_its_certificates_get_in() {
    let tmp = tempfile::tempdir().unwrap();
    let (ca, cert, key) = certificates(tmp.path());
    let server = Server::start_with(
        &tmp.path().join("data"),
        &[
            "--no-jobs",
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
            "--tls-client-ca",
            tmp.path().join("ca.pem").to_str().unwrap(),
        ],
    );
    let url = format!("https://{}", server.addr);
    let options = |identity: bool| ConnectOptions {
        ca_pem: Some(ca.clone()),
        domain: Some("localhost".into()),
        identity: identity.then(|| {
            (
                std::fs::read(tmp.path().join("client.pem")).unwrap(),
                std::fs::read(tmp.path().join("client.key")).unwrap(),
            )
        }),
        ..Default::default()
    };
    let mut client = Client::connect_with(&url, options(true)).await.unwrap();
    assert!(client.list_scenes().await.unwrap().is_empty());
    let refused = match Client::connect_with(&url, options(false)).await {
        Err(_) => true,
        Ok(mut c) => c.list_scenes().await.is_err(),
    };
    assert!(refused, "a client without a certificate got in");
}

/// Kills a server started with a piped stderr and returns all it wrote there.
fn stop_and_read_stderr(child: &mut std::process::Child) -> String {
    child.kill().unwrap();
    let mut stderr = String::new();
    let mut pipe = child.stderr.take().unwrap();
    pipe.read_to_string(&mut stderr).unwrap();
    child.wait().unwrap();
    stderr
}

/// A data directory holding the fused demo room as scene "r".
fn room() -> Demo {
    let demo = demo_scene(0);
    fuse(&demo.scene, &demo.data, "r", &[]);
    demo
}

#[tokio::test(flavor = "multi_thread")]
async fn tls_and_tokens_let_in_only_those_they_should() {
    let demo = room();
    let tmp = tempfile::tempdir().unwrap();
    let (ca, cert, key) = certificates(tmp.path());
    let tokens = tmp.path().join("tokens");
    std::fs::write(&tokens, format!("# robots\n{TOKEN}\n")).unwrap();
    let server = Server::start_with(
        &demo.data,
        &[
            "--tls-cert",
            cert.to_str().unwrap(),
            "--tls-key",
            key.to_str().unwrap(),
            "--tokens-file",
            tokens.to_str().unwrap(),
        ],
    );
    let url = format!("https://{}", server.addr);
    let with = |token: Option<&str>| ConnectOptions {
        token: token.map(String::from),
        ca_pem: Some(ca.clone()),
        domain: Some("localhost".into()),
        ..Default::default()
    };
    // The right token over TLS works.
    let mut client = Client::connect_with(&url, with(Some(TOKEN))).await.unwrap();
    assert_eq!(client.list_scenes().await.unwrap().len(), 1);
    // No token, or a wrong one: UNAUTHENTICATED, on every service.
    for token in [None, Some("wrong-token-0123456789abcdef")] {
        let mut client = Client::connect_with(&url, with(token)).await.unwrap();
        let err = client.list_scenes().await.unwrap_err();
        assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");
        let err = client
            .list_jobs(lesv_client::JobState::Unspecified, 10)
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(Code::Unauthenticated), "{err}");
    }
    // Health needs no token (probes).
    let channel = tonic::transport::Channel::from_shared(url.clone())
        .unwrap()
        .tls_config(
            tonic::transport::ClientTlsConfig::new()
                .ca_certificate(tonic::transport::Certificate::from_pem(&ca))
                .domain_name("localhost"),
        )
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let status = health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    assert_eq!(status.into_inner().status, 1); // SERVING
    // Plain text against the TLS port fails to connect or to call.
    let plain = Client::connect(&format!("http://{}", server.addr)).await;
    if let Ok(mut plain) = plain {
        assert!(plain.list_scenes().await.is_err());
    }
    // A client that does not trust the CA is refused.
    let untrusting = ConnectOptions {
        token: Some(TOKEN.into()),
        domain: Some("localhost".into()),
        ..Default::default()
    };
    let refused = match Client::connect_with(&url, untrusting).await {
        Err(_) => true,
        Ok(mut c) => c.list_scenes().await.is_err(),
    };
    assert!(refused);
    // The CLI takes the token and CA from the environment.
    let ca_file = tmp.path().join("ca.pem");
    std::fs::write(&ca_file, &ca).unwrap();
    let out = Command::new(LESV)
        .args(["scenes", "--server", &url, "--json"])
        .env("LESV_TOKEN", TOKEN)
        .env("LESV_CA_CERT", &ca_file)
        .env("LESV_TLS_DOMAIN", "localhost")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("\"r\""));
    // `lesv health` (the container probe) needs TLS settings but no token.
    let out = Command::new(LESV)
        .args(["health", "--server", &url])
        .env("LESV_CA_CERT", &ca_file)
        .env("LESV_TLS_DOMAIN", "localhost")
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_public_address_needs_tls_and_tokens_or_insecure() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let out = lesv(&[
        "serve",
        "--data",
        data.to_str().unwrap(),
        "--addr",
        "0.0.0.0:0",
        "--no-jobs",
    ]);
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        stderr.contains("refusing to listen on 0.0.0.0:0") && stderr.contains("--insecure"),
        "{stderr}"
    );
    // With --insecure it starts (and is killed on drop).
    let server = Server::spawn(&[
        "serve",
        "--data",
        data.to_str().unwrap(),
        "--addr",
        "0.0.0.0:0",
        "--no-jobs",
        "--insecure",
    ]);
    assert!(server.addr.starts_with("0.0.0.0:"), "{}", server.addr);
}

#[tokio::test(flavor = "multi_thread")]
async fn over_the_concurrency_limit_calls_are_shed_not_queued() {
    let (text_dir, runtime) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let server = Server::start_with(
        &tmp.path().join("data"),
        &[
            "--no-jobs",
            "--text-model",
            text_dir.to_str().unwrap(),
            "--onnxruntime",
            runtime.to_str().unwrap(),
            "--max-concurrent-requests",
            "1",
        ],
    );
    // Each call encodes 1024 texts no other call has asked for: tens of milliseconds.
    let mut calls = Vec::new();
    for c in 0..8 {
        let url = server.url();
        calls.push(tokio::spawn(async move {
            let mut client = Client::connect(&url).await.unwrap();
            let texts: Vec<String> = (0..1024).map(|i| format!("object {c} {i}")).collect();
            client
                .encode_text(&texts)
                .await
                .map(|_| ())
                .map_err(|e| e.code())
        }));
    }
    let mut ok = 0;
    let mut shed = 0;
    for call in calls {
        match call.await.unwrap() {
            Ok(()) => ok += 1,
            Err(Some(Code::ResourceExhausted)) => shed += 1,
            Err(other) => panic!("unexpected error {other:?}"),
        }
    }
    assert!(ok >= 1 && shed >= 1, "ok {ok}, shed {shed}");
    // Health is never shed.
    let mut client = Client::connect(&server.url()).await.unwrap();
    assert!(client.list_scenes().await.is_ok());
}

#[tokio::test(flavor = "multi_thread")]
async fn limits_on_results_and_points_are_enforced_with_clear_codes() {
    let demo = room();
    let server = Server::start_with(
        &demo.data,
        &[
            "--no-jobs",
            "--max-results",
            "50",
            "--max-points-per-request",
            "1000",
        ],
    );
    let mut client = Client::connect(&server.url()).await.unwrap();
    let info = client.get_scene("r").await.unwrap();
    let query = lesv_client::Query::Embedding(vec![0.1; info.feature_dim as usize]);
    let err = client
        .similarity("r", &query, &SimilarityOptions::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::ResourceExhausted), "{err}");
    assert!(err.to_string().contains("max_results"), "{err}");
    let too_many = SimilarityOptions {
        top_k: Some(51),
        ..Default::default()
    };
    let err = client.similarity("r", &query, &too_many).await.unwrap_err();
    assert_eq!(err.code(), Some(Code::InvalidArgument), "{err}");
    let fine = SimilarityOptions {
        top_k: Some(50),
        ..Default::default()
    };
    assert_eq!(
        client
            .similarity("r", &query, &fine)
            .await
            .unwrap()
            .voxels
            .len(),
        50
    );
    let labels = Labels::new(
        1,
        info.feature_dim as usize,
        vec![1.0; info.feature_dim as usize],
    )
    .unwrap();
    let points = vec![[1.0f32, 1.0, 1.0]; 1500];
    let err = client
        .transfer_points("r", &points, &labels, Default::default())
        .await
        .unwrap_err();
    assert_eq!(err.code(), Some(Code::ResourceExhausted), "{err}");
    assert!(
        client
            .transfer_points("r", &points[..1000], &labels, Default::default())
            .await
            .is_ok()
    );
}

/// `GET path` over plain HTTP/1.1: the body.
fn http_get(addr: &str, path: &str) -> String {
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut response = String::new();
    stream.read_to_string(&mut response).unwrap();
    assert!(response.starts_with("HTTP/1.1 200"), "{response}");
    response
        .split("\r\n\r\n")
        .nth(1)
        .unwrap_or_default()
        .to_string()
}

#[tokio::test(flavor = "multi_thread")]
async fn metrics_count_calls_scans_scenes_and_jobs_and_logs_can_be_json() {
    let demo = room();
    let mut child = Command::new(LESV)
        .args([
            "serve",
            "--data",
            demo.data.to_str().unwrap(),
            "--addr",
            "127.0.0.1:0",
            "--metrics-addr",
            "127.0.0.1:0",
            "--log-format",
            "json",
        ])
        .env("RUST_LOG", "info,lesv_service::api=debug")
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    let (mut metrics_addr, mut addr) = (None, None);
    while addr.is_none() {
        let line = lines.next().unwrap().unwrap();
        if let Some(a) = line.strip_prefix("lesv: metrics on ") {
            metrics_addr = Some(a.to_string());
        }
        if let Some(a) = line.strip_prefix("lesv: listening on ") {
            addr = Some(a.to_string());
        }
    }
    let (metrics_addr, addr) = (metrics_addr.unwrap(), addr.unwrap());
    let mut client = Client::connect(&format!("http://{addr}")).await.unwrap();
    let info = client.get_scene("r").await.unwrap();
    let query = lesv_client::Query::Embedding(vec![0.1; info.feature_dim as usize]);
    let top = SimilarityOptions {
        top_k: Some(5),
        ..Default::default()
    };
    client.similarity("r", &query, &top).await.unwrap();
    assert!(client.get_scene("nope").await.is_err());
    let text = tokio::task::spawn_blocking(move || http_get(&metrics_addr, "/metrics"))
        .await
        .unwrap();
    let scan_bytes = info.voxel_count * info.feature_dim as u64 * 2;
    for want in [
        "lesv_calls_total{rpc=\"lesv.v1.SceneQuery/Similarity\",code=\"Ok\"} 1".to_string(),
        "lesv_calls_total{rpc=\"lesv.v1.SceneQuery/GetScene\",code=\"NotFound\"} 1".to_string(),
        "lesv_call_seconds_bucket".to_string(),
        format!("lesv_scan_bytes_total {scan_bytes}"),
        "lesv_scenes_loaded 1".to_string(),
        format!("lesv_scene_bytes{{scene=\"r\"}} {}", info.mapped_bytes),
    ] {
        assert!(text.contains(&want), "{want} missing from\n{text}");
    }
    let stderr = stop_and_read_stderr(&mut child);
    let logged: Vec<serde_json::Value> = stderr
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("not JSON ({e}): {l}")))
        .collect();
    assert!(
        logged
            .iter()
            .any(|l| l["fields"]["message"] == "catalog ready"),
        "{stderr}"
    );
    // Each call has its span, named after the RPC.
    assert!(
        logged
            .iter()
            .any(|l| l["fields"]["message"] == "call answered"
                && l["span"]["name"] == "rpc"
                && l["span"]["rpc"] == "lesv.v1.SceneQuery/Similarity"),
        "{stderr}"
    );
}

#[test]
fn every_configuration_key_has_a_serve_flag() {
    let help = String::from_utf8(lesv(&["serve", "--help"]).stdout).unwrap();
    for (_, key) in lesv_service::config::KEYS {
        // Tokens come from a file or the environment only: a flag would show them in `ps`.
        if *key == "tokens" {
            continue;
        }
        let flag = match *key {
            "allow_roots" => "--allow-root".to_string(),
            k => format!("--{}", k.replace('_', "-")),
        };
        assert!(help.contains(&flag), "no {flag} flag for {key}");
    }
}

#[test]
fn config_files_and_config_check() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let file = tmp.path().join("lesv.toml");
    std::fs::write(
        &file,
        format!(
            "[server]\ndata = \"{}\"\naddr = \"127.0.0.1:0\"\n[jobs]\nno_jobs = true\n[limits]\nmax_results = 77\n",
            data.display()
        ),
    )
    .unwrap();
    let out = lesv(&["config", "check", "--config", file.to_str().unwrap()]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let shown = String::from_utf8_lossy(&out.stdout);
    assert!(
        shown.contains("max_results = 77") && shown.contains("max_concurrent_requests = 256"),
        "{shown}"
    );
    // Environment and flags override the file.
    let out = Command::new(LESV)
        .args([
            "config",
            "check",
            "--config",
            file.to_str().unwrap(),
            "--max-results",
            "88",
            "--json",
        ])
        .env("LESV_MAX_CONCURRENT_REQUESTS", "5")
        .output()
        .unwrap();
    assert!(out.status.success());
    let json: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(json["limits"]["max_results"], 88);
    assert_eq!(json["limits"]["max_concurrent_requests"], 5);
    // Problems are listed and fail the check.
    let out = Command::new(LESV)
        .args([
            "config",
            "check",
            "--config",
            file.to_str().unwrap(),
            "--addr",
            "0.0.0.0:1",
            "--text-model",
            "/nonexistent",
        ])
        .env("LESV_TOKENS", "short")
        .output()
        .unwrap();
    assert!(!out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    for want in ["refusing to listen", "too short", "/nonexistent"] {
        assert!(stderr.contains(want), "{want} missing from {stderr}");
    }
    // An unknown key is an error that names the file.
    std::fs::write(&file, "[server]\nport = 1\n").unwrap();
    let out = lesv(&["config", "check", "--config", file.to_str().unwrap()]);
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("unknown field `port`"));
    // serve reads the file too.
    std::fs::write(
        &file,
        format!(
            "[server]\ndata = \"{}\"\naddr = \"127.0.0.1:0\"\n[jobs]\nno_jobs = true\n",
            data.display()
        ),
    )
    .unwrap();
    let server = Server::spawn(&["serve", "--config", file.to_str().unwrap()]);
    assert!(server.addr.starts_with("127.0.0.1:"), "{}", server.addr);
}

#[tokio::test(flavor = "multi_thread")]
async fn sigterm_lets_calls_in_flight_finish_then_stops() {
    let (text_dir, runtime) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    let mut server = Server::start_with(
        &tmp.path().join("data"),
        &[
            "--no-jobs",
            "--text-model",
            text_dir.to_str().unwrap(),
            "--onnxruntime",
            runtime.to_str().unwrap(),
        ],
    );
    let url = server.url();
    // A slow call: 1024 uncached texts.
    let call = tokio::spawn(async move {
        let mut client = Client::connect(&url).await.unwrap();
        let texts: Vec<String> = (0..1024).map(|i| format!("thing {i}")).collect();
        let answer = client.encode_text(&texts).await.map(|r| r.embeddings.len());
        (answer, Instant::now())
    });
    tokio::time::sleep(Duration::from_millis(60)).await;
    let pid = server.child.id() as i32;
    let terminated_at = Instant::now();
    unsafe { libc::kill(pid, libc::SIGTERM) };
    let (answered, answered_at) = call.await.unwrap();
    assert_eq!(answered.unwrap(), 1024, "the call in flight was answered");
    assert!(
        answered_at > terminated_at,
        "the call was still in flight at SIGTERM"
    );
    let started = Instant::now();
    let status = loop {
        if let Some(status) = server.child.try_wait().unwrap() {
            break status;
        }
        assert!(
            started.elapsed() < Duration::from_secs(20),
            "did not stop after SIGTERM"
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "exit status {status:?}");
    // New connections are refused once it stopped.
    assert!(Client::connect(&server.url()).await.is_err());
}

#[test]
fn deploy_files_parse_and_agree_with_the_code() {
    use yaml_rust2::{Yaml, YamlLoader};
    let docs = YamlLoader::load_from_str(&repo_file("deploy/k8s/lesv.yaml")).expect("valid YAML");
    let kind = |d: &Yaml| d["kind"].as_str().unwrap_or_default().to_string();
    let kinds: Vec<String> = docs.iter().map(kind).collect();
    for want in [
        "ConfigMap",
        "Secret",
        "PersistentVolumeClaim",
        "Deployment",
        "Service",
    ] {
        assert!(kinds.iter().any(|k| k == want), "no {want} in {kinds:?}");
    }
    for d in &docs {
        assert!(
            d["apiVersion"].as_str().is_some(),
            "{d:?} has no apiVersion"
        );
        assert!(
            d["metadata"]["name"].as_str().is_some(),
            "{d:?} has no name"
        );
    }
    let find = |k: &str| docs.iter().find(|d| kind(d) == k).unwrap();
    // The ConfigMap's lesv.toml is a configuration this server accepts.
    let tmp = tempfile::tempdir().unwrap();
    let toml_path = tmp.path().join("lesv.toml");
    std::fs::write(
        &toml_path,
        find("ConfigMap")["data"]["lesv.toml"].as_str().unwrap(),
    )
    .unwrap();
    let config = lesv_service::config::Config::resolve(Some(&toml_path), |_| None, &[]).unwrap();
    assert!(config.tls_enabled() && config.auth_enabled() && config.exposure_problem().is_none());
    // The Deployment mounts what it declares, exposes what the Service targets, and
    // probes with a verb the binary has.
    let pod = &find("Deployment")["spec"]["template"]["spec"];
    let container = &pod["containers"][0];
    assert_mounts_declared(pod);
    let ports: Vec<&str> = container["ports"]
        .as_vec()
        .unwrap()
        .iter()
        .map(|p| p["name"].as_str().unwrap())
        .collect();
    for port in find("Service")["spec"]["ports"].as_vec().unwrap() {
        assert!(
            ports.contains(&port["targetPort"].as_str().unwrap()),
            "{port:?}"
        );
    }
    let probe: Vec<&str> = container["readinessProbe"]["exec"]["command"]
        .as_vec()
        .unwrap()
        .iter()
        .map(|c| c.as_str().unwrap())
        .collect();
    assert_eq!(&probe[..2], ["lesv", "health"]);
    assert!(lesv(&["health", "--help"]).status.success());
    assert_eq!(container["args"][0].as_str(), Some("serve"));

    // deploy/lesv.toml is accepted and names every key.
    let example = repo_file("deploy/lesv.toml");
    std::fs::write(&toml_path, &example).unwrap();
    lesv_service::config::Config::resolve(Some(&toml_path), |_| None, &[]).unwrap();
    for (_, key) in lesv_service::config::KEYS {
        assert!(
            example.contains(key),
            "deploy/lesv.toml does not mention {key}"
        );
    }
    // The systemd unit runs the real verbs.
    let unit = repo_file("deploy/systemd/lesv.service");
    for want in [
        "[Unit]",
        "[Service]",
        "[Install]",
        "ExecStart=/usr/local/bin/lesv serve",
        "ExecStartPre=/usr/local/bin/lesv config check",
        "User=lesv",
    ] {
        assert!(unit.contains(want), "lesv.service lacks {want}");
    }
    // The Dockerfile is multi-stage, runs unprivileged, and carries ONNX Runtime.
    let dockerfile = repo_file("deploy/Dockerfile");
    assert!(
        dockerfile.matches("\nFROM ").count() + usize::from(dockerfile.starts_with("FROM ")) >= 3
    );
    for want in [
        "USER lesv",
        "libonnxruntime.so",
        "ENTRYPOINT [\"/usr/local/bin/lesv\"]",
        "VOLUME [\"/data\", \"/models\"]",
    ] {
        assert!(dockerfile.contains(want), "Dockerfile lacks {want}");
    }
}

/// A newcomer's first commands on a machine without a GPU (and without the runtime dir a
/// desktop session sets) print no driver noise: `device = auto` does not wake Mesa's
/// Vulkan drivers where no GPU device node exists.
#[test]
fn first_contact_without_a_gpu_is_quiet() {
    if lesv_gpu::hardware_gpu_may_exist() {
        eprintln!("skipped: this machine has a GPU device node, so `auto` probes it");
        return;
    }
    let demo = demo_scene(0);
    let quiet = |args: &[&str]| {
        let mut cmd = Command::new(LESV);
        cmd.args(args)
            .env_remove("XDG_RUNTIME_DIR")
            .env_remove("WGPU_BACKEND")
            .env_remove("RUST_LOG");
        cmd
    };
    let scene = demo.scene.to_str().unwrap();
    let data = demo.data.to_str().unwrap();
    let out = quiet(&["fuse", scene, "--data", data, "--scene-id", "q"])
        .output()
        .unwrap();
    assert!(out.status.success());
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !stderr.contains("XDG_RUNTIME_DIR"),
        "fuse printed: {stderr}"
    );
    assert!(
        !stderr.to_lowercase().contains("error"),
        "fuse printed: {stderr}"
    );

    let mut child = quiet(&["serve", "--data", data, "--addr", "127.0.0.1:0"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut lines = BufReader::new(child.stdout.take().unwrap()).lines();
    while let Some(Ok(line)) = lines.next() {
        if line.starts_with("lesv: listening on ") {
            break;
        }
    }
    let stderr = stop_and_read_stderr(&mut child);
    assert!(
        stderr.contains("scans run on the CPU"),
        "serve said: {stderr}"
    );
    assert!(
        !stderr.contains("XDG_RUNTIME_DIR"),
        "serve printed: {stderr}"
    );
    assert!(
        !stderr.contains("ERROR") && !stderr.contains("error:"),
        "serve printed: {stderr}"
    );
}
