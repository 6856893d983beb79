//! Hostile input, as an attacker would send it, against real `lesv serve` processes on
//! loopback. Servers that could be made to allocate without bound run under
//! `prlimit --as` (6 GiB of address space), so a failure kills the server, not the machine.

mod common;

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use common::*;
use lesv_proto::v1 as pb;
use lesv_proto::v1::scene_query_client::SceneQueryClient;
use tonic::Code;

const ADDRESS_SPACE: &str = "--as=6442450944";

/// `lesv serve --data DATA --addr 127.0.0.1:0 EXTRA…` under a 6 GiB address-space cap.
fn limited_server(data: &Path, extra: &[&str]) -> Server {
    let mut args = vec![
        ADDRESS_SPACE,
        "--",
        LESV,
        "serve",
        "--data",
        data.to_str().unwrap(),
        "--addr",
        "127.0.0.1:0",
        "--device",
        "cpu",
    ];
    args.extend(extra);
    Server::spawn_program("prlimit", &args)
}

async fn raw(server: &Server) -> SceneQueryClient<tonic::transport::Channel> {
    SceneQueryClient::connect(server.url()).await.unwrap()
}

fn alive(server: &mut Server) {
    assert!(
        server.child.try_wait().unwrap().is_none(),
        "the server died"
    );
}

fn unit(dim: usize, seed: u64) -> Vec<f32> {
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let v: Vec<f32> = (0..dim)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            (x % 2000) as f32 / 1000.0 - 1.0
        })
        .collect();
    let n = v.iter().map(|a| a * a).sum::<f32>().sqrt();
    v.into_iter().map(|a| a / n).collect()
}

fn embedding_query(e: Vec<f32>) -> Option<pb::Query> {
    Some(pb::Query {
        text: String::new(),
        embedding: e,
    })
}

fn top_k(scene: &str, query: Vec<f32>) -> pb::SimilarityRequest {
    pb::SimilarityRequest {
        scene: scene.into(),
        query: embedding_query(query),
        top_k: Some(5),
        ..Default::default()
    }
}

async fn similarity_code(
    client: &mut SceneQueryClient<tonic::transport::Channel>,
    request: pb::SimilarityRequest,
) -> Result<Vec<pb::SimilarityResponse>, tonic::Status> {
    let mut stream = client.similarity(request).await?.into_inner();
    let mut all = Vec::new();
    while let Some(m) = stream.message().await? {
        all.push(m);
    }
    Ok(all)
}

fn scores_of(chunks: &[pb::SimilarityResponse]) -> Vec<f32> {
    chunks
        .iter()
        .flat_map(|c| c.scores.iter().copied())
        .collect()
}

/// A room scene under `root/room` whose transforms.json is rewritten by `edit`.
fn scene_with(root: &Path, edit: impl Fn(&mut serde_json::Value)) -> PathBuf {
    let scene = root.join("room");
    lesv_ok(&[
        "demo-scene",
        "--out",
        scene.to_str().unwrap(),
        "--seed",
        "1",
    ]);
    let path = scene.join("transforms.json");
    let mut t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut t);
    std::fs::write(&path, serde_json::to_vec(&t).unwrap()).unwrap();
    scene
}

fn submit(url: &str, scene: &Path) -> std::process::Output {
    lesv(&[
        "jobs",
        "--server",
        url,
        "submit",
        scene.to_str().unwrap(),
        "--scene-id",
        "room",
    ])
}

#[test]
fn jobs_read_nothing_outside_their_root_and_do_not_say_what_exists_there() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let data = tmp.path().join("data");
    std::fs::create_dir_all(&root).unwrap();
    let outside = tmp.path().join("outside");
    std::fs::create_dir_all(&outside).unwrap();
    std::fs::write(outside.join("secret.npy"), b"not yours").unwrap();
    let server = Server::start_with(&data, &["--allow-root", root.to_str().unwrap()]);
    let url = server.url();

    let refused = |scene: &Path| -> String {
        let out = submit(&url, scene);
        assert!(
            !out.status.success(),
            "submission of {} was accepted",
            scene.display()
        );
        let err = String::from_utf8_lossy(&out.stderr).into_owned();
        assert!(
            err.contains("not a readable file inside the allowed root"),
            "{err}"
        );
        err
    };
    let set_frame0 = |key: &'static str, value: String| {
        move |t: &mut serde_json::Value| t["frames"][0][key] = value.clone().into()
    };
    // An absolute path out of the root, existing and not: the same answer.
    let a = refused(&scene_with(
        &root,
        set_frame0(
            "feature_file_path",
            outside.join("secret.npy").display().to_string(),
        ),
    ));
    let b = refused(&scene_with(
        &root,
        set_frame0(
            "feature_file_path",
            outside.join("absent.npy").display().to_string(),
        ),
    ));
    assert_eq!(a.replace("secret.npy", "X"), b.replace("absent.npy", "X"));
    refused(&scene_with(
        &root,
        set_frame0("feature_file_path", "/etc/passwd".into()),
    ));
    refused(&scene_with(
        &root,
        set_frame0("depth_file_path", "../../outside/secret.npy".into()),
    ));
    // A folder of the scene swapped for a symlink out of the root.
    let scene = scene_with(&root, |_| {});
    let features = scene.join("features");
    let moved = outside.join("features");
    std::fs::rename(&features, &moved).unwrap();
    std::os::unix::fs::symlink(&moved, &features).unwrap();
    refused(&scene);
    // The source itself: outside and existing, outside and missing, the same answer.
    let source_error = |source: &Path| {
        let out = submit(&url, source);
        assert!(!out.status.success());
        String::from_utf8_lossy(&out.stderr).replace(source.to_str().unwrap(), "SOURCE")
    };
    assert_eq!(
        source_error(&outside),
        source_error(&tmp.path().join("absent"))
    );
    assert!(source_error(&outside).contains("does not exist or is outside"));
    // A scene whose files are all inside still fuses.
    std::fs::remove_file(&features).unwrap();
    std::fs::rename(&moved, &features).unwrap();
    let out = lesv_ok(&[
        "jobs",
        "--server",
        &url,
        "submit",
        scene.to_str().unwrap(),
        "--scene-id",
        "room",
        "--watch",
    ]);
    assert!(out.lines().last().unwrap().contains("succeeded"), "{out}");
}

#[tokio::test(flavor = "multi_thread")]
async fn many_negatives_are_refused_or_scored_in_chunks_never_all_at_once() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "big", 200_000, 64, 65_536, 1).unwrap();
    let mut server = limited_server(tmp.path(), &["--max-negatives", "20000"]);
    let mut client = raw(&server).await;
    let negatives = |n: usize| -> Vec<pb::Query> {
        (0..n)
            .map(|i| pb::Query {
                text: String::new(),
                embedding: unit(64, i as u64 + 7),
            })
            .collect()
    };
    // Over the cap: refused at once.
    let mut r = top_k("big", unit(64, 1));
    r.mode = pb::ScoreMode::Relevancy as i32;
    r.negatives = negatives(20_001);
    let e = similarity_code(&mut client, r).await.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("max_negatives"), "{e:?}");
    // At the cap: 200 000 voxels x 20 001 cosines would be 16 GB at once; in chunks it
    // runs until its deadline and the server lives on.
    let mut r = top_k("big", unit(64, 1));
    r.mode = pb::ScoreMode::Relevancy as i32;
    r.negatives = negatives(20_000);
    let mut request = tonic::Request::new(r);
    request.set_timeout(Duration::from_secs(2));
    let started = Instant::now();
    let e = match client.similarity(request).await {
        Err(e) => e,
        Ok(s) => {
            let mut s = s.into_inner();
            loop {
                match s.message().await {
                    Err(e) => break e,
                    Ok(None) => panic!("20 000 negatives finished inside 2 s?"),
                    Ok(Some(_)) => {}
                }
            }
        }
    };
    // The server's DEADLINE_EXCEEDED, or the client's own timer firing first.
    assert!(
        matches!(e.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{e:?}"
    );
    assert!(started.elapsed() < Duration::from_secs(6));
    alive(&mut server);
    // A few negatives: scores are relevancies.
    let mut r = top_k("big", unit(64, 1));
    r.mode = pb::ScoreMode::Relevancy as i32;
    r.negatives = negatives(8);
    let scores = scores_of(&similarity_code(&mut client, r).await.unwrap());
    assert_eq!(scores.len(), 5);
    assert!(scores.iter().all(|s| (0.0..=1.0).contains(s)), "{scores:?}");
}

fn shard_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().path())
        .filter(|p| p.file_name().unwrap() != "manifest.json")
        .collect();
    files.sort();
    files
}

#[tokio::test(flavor = "multi_thread")]
async fn a_shard_truncated_under_a_loaded_scene_is_data_loss_for_that_scene_only() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    for (i, id) in ["victim", "bystander"].iter().enumerate() {
        lesv_volume::write_random_volume(&scenes, id, 40_000, 64, 20_000, i as u64).unwrap();
    }
    // No rescans: the query itself must meet the truncated mapping.
    let mut server = limited_server(tmp.path(), &["--rescan-secs", "0", "--prefetch", "false"]);
    let mut client = raw(&server).await;
    similarity_code(&mut client, top_k("victim", unit(64, 3)))
        .await
        .unwrap();
    let shard = shard_files(&scenes.join("victim")).pop().unwrap();
    let len = std::fs::metadata(&shard).unwrap().len();
    // Evict the page cache's copy so the mapping must fault the truncated pages in.
    std::fs::OpenOptions::new()
        .write(true)
        .open(&shard)
        .unwrap()
        .set_len(len / 4)
        .unwrap();
    let e = similarity_code(&mut client, top_k("victim", unit(64, 3)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DataLoss, "{e:?}");
    alive(&mut server);
    // Later calls too, at once; the other scene keeps serving.
    let e = similarity_code(&mut client, top_k("victim", unit(64, 4)))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DataLoss, "{e:?}");
    let ok = similarity_code(&mut client, top_k("bystander", unit(64, 3)))
        .await
        .unwrap();
    assert_eq!(scores_of(&ok).len(), 5);
    alive(&mut server);
}

#[tokio::test(flavor = "multi_thread")]
async fn a_shard_rewritten_in_place_is_caught_by_the_scan_and_by_the_rescan() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "victim", 40_000, 64, 40_000, 5).unwrap();
    lesv_volume::write_random_volume(&scenes, "other", 40_000, 64, 40_000, 6).unwrap();
    let mut server = limited_server(tmp.path(), &["--rescan-secs", "0"]);
    let mut client = raw(&server).await;
    // A query of all-positive components, so huge feature values give huge cosines.
    let positive: Vec<f32> = vec![1.0 / 8.0; 64];
    let before = scores_of(
        &similarity_code(&mut client, top_k("victim", positive.clone()))
            .await
            .unwrap(),
    );
    assert!(before.iter().all(|s| s.abs() <= 1.0));
    // f16 65504 written over the middle of the shard (the feature column), same size.
    let shard = shard_files(&scenes.join("victim")).pop().unwrap();
    let mut bytes = std::fs::read(&shard).unwrap();
    let n = bytes.len();
    for pair in bytes[n / 2..n / 2 + 64 * 1024].chunks_exact_mut(2) {
        pair.copy_from_slice(&[0xff, 0x7b]);
    }
    std::fs::OpenOptions::new()
        .write(true)
        .open(&shard)
        .unwrap()
        .write_all(&bytes)
        .unwrap();
    let e = similarity_code(&mut client, top_k("victim", positive.clone()))
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DataLoss, "{e:?}");
    // Normalized mode reads raw cosines too.
    let mut r = top_k("victim", positive.clone());
    r.mode = pb::ScoreMode::Normalized as i32;
    r.top_k = None;
    let e = similarity_code(&mut client, r).await.unwrap_err();
    assert_eq!(e.code(), Code::DataLoss, "{e:?}");
    // The catalog checked it again: every later call is DATA_LOSS, the other scene serves.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let e = client
        .get_scene(pb::GetSceneRequest {
            scene: "victim".into(),
        })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::DataLoss, "{e:?}");
    similarity_code(&mut client, top_k("other", positive.clone()))
        .await
        .unwrap();
    alive(&mut server);
    drop(server);

    // With rescans on, a changed shard is noticed from its file alone (size, time, inode).
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "victim", 20_000, 64, 20_000, 5).unwrap();
    let server = Server::start_with(tmp.path(), &[]);
    let mut client = raw(&server).await;
    client
        .get_scene(pb::GetSceneRequest {
            scene: "victim".into(),
        })
        .await
        .unwrap();
    let shard = shard_files(&scenes.join("victim")).pop().unwrap();
    let mut bytes = std::fs::read(&shard).unwrap();
    let n = bytes.len();
    bytes[n / 2] ^= 0x40; // one byte, replaced through a new file
    let replacement = shard.with_extension("new");
    std::fs::write(&replacement, &bytes).unwrap();
    std::fs::rename(&replacement, &shard).unwrap();
    let started = Instant::now();
    loop {
        match client
            .get_scene(pb::GetSceneRequest {
                scene: "victim".into(),
            })
            .await
        {
            Err(e) if e.code() == Code::DataLoss => break,
            other => {
                assert!(
                    started.elapsed() < Duration::from_secs(10),
                    "still {other:?}"
                );
                tokio::time::sleep(Duration::from_millis(100)).await;
            }
        }
    }
}

#[tokio::test(flavor = "multi_thread")]
async fn transfers_and_texts_are_bounded_and_stop_at_their_deadline() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "s", 50_000, 64, 50_000, 2).unwrap();
    let mut server = limited_server(tmp.path(), &["--max-label-point-pairs", "4000000000"]);
    let mut client = raw(&server).await;
    let info = client
        .get_scene(pb::GetSceneRequest { scene: "s".into() })
        .await
        .unwrap()
        .into_inner();
    let (lo, hi) = (info.bounds[..3].to_vec(), info.bounds[3..].to_vec());
    // Points spread through the scene's box, so each has voxels in reach.
    let chunk = |points: usize, labels: usize| {
        let mut pts: Vec<f32> = Vec::with_capacity(points * 3);
        for i in 0..points {
            for a in 0..3 {
                let t = ((i * (a + 7) * 2654435761) % 1000) as f32 / 1000.0;
                pts.push(lo[a] + t * (hi[a] - lo[a]));
            }
        }
        let data: Vec<f32> = (0..labels).flat_map(|c| unit(64, c as u64 + 1)).collect();
        pb::TransferPointsRequest {
            scene: "s".into(),
            labels: Some(pb::LabelEmbeddings {
                data,
                count: labels as u32,
                dim: 64,
            }),
            points: pts,
            ..Default::default()
        }
    };
    // 20 000 points x 20 000 labels x 64 is 25 G multiply-adds: with a 1 s deadline the
    // server stops scoring soon after it, not many seconds later.
    let mut request = tonic::Request::new(tokio_stream::iter(vec![chunk(20_000, 20_000)]));
    request.set_timeout(Duration::from_secs(1));
    let started = Instant::now();
    let result = async {
        let mut s = client.transfer_points(request).await?.into_inner();
        while s.message().await?.is_some() {}
        Ok::<_, tonic::Status>(())
    }
    .await;
    let e = result.unwrap_err();
    assert!(
        matches!(e.code(), Code::DeadlineExceeded | Code::Cancelled),
        "{e:?}"
    );
    assert!(started.elapsed() < Duration::from_secs(3));
    // The server stopped scoring: over a second after the deadline it uses (almost) no
    // CPU, where the abandoned transfer would keep both cores busy for many seconds.
    tokio::time::sleep(Duration::from_millis(500)).await;
    let before = cpu_seconds(server.child.id());
    tokio::time::sleep(Duration::from_secs(1)).await;
    let used = cpu_seconds(server.child.id()) - before;
    assert!(
        used < 0.3,
        "the server used {used:.2} s of CPU in the second after the deadline"
    );
    similarity_code(&mut client, top_k("s", unit(64, 9)))
        .await
        .unwrap();
    alive(&mut server);
    drop(client);
    drop(server);

    // Default caps: too many label-point pairs in a chunk, too many texts.
    let mut server = limited_server(tmp.path(), &[]);
    let mut client = raw(&server).await;
    let result = async {
        let stream = tokio_stream::iter(vec![chunk(20_000, 10_000)]);
        let mut s = client.transfer_points(stream).await?.into_inner();
        while s.message().await?.is_some() {}
        Ok::<_, tonic::Status>(())
    }
    .await;
    let e = result.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    assert!(e.message().contains("max_label_point_pairs"), "{e:?}");
    let texts: Vec<String> = (0..1025).map(|i| format!("thing {i}")).collect();
    let mut first = chunk(10, 1);
    first.labels = None;
    first.label_texts = texts.clone();
    let result = async {
        let mut s = client
            .transfer_points(tokio_stream::iter(vec![first]))
            .await?
            .into_inner();
        while s.message().await?.is_some() {}
        Ok::<_, tonic::Status>(())
    }
    .await;
    let e = result.unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    let e = client
        .encode_text(pb::EncodeTextRequest { texts })
        .await
        .unwrap_err();
    // No tower here: the count is not what refuses it, the missing tower is.
    assert!(
        matches!(e.code(), Code::FailedPrecondition | Code::ResourceExhausted),
        "{e:?}"
    );
    alive(&mut server);
}

/// User + system CPU seconds of process `pid` so far (`/proc/PID/stat`).
fn cpu_seconds(pid: u32) -> f64 {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap();
    // Fields after the command name (which may hold spaces) start after the last ')'.
    let fields: Vec<&str> = stat[stat.rfind(')').unwrap() + 2..].split(' ').collect();
    let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
    ticks / unsafe { libc::sysconf(libc::_SC_CLK_TCK) } as f64
}

fn http_get(addr: &str, path: &str, token: Option<&str>) -> String {
    use std::io::Read;
    let mut s = std::net::TcpStream::connect(addr).unwrap();
    let auth = token
        .map(|t| format!("Authorization: Bearer {t}\r\n"))
        .unwrap_or_default();
    write!(
        s,
        "GET {path} HTTP/1.1\r\nHost: x\r\n{auth}Connection: close\r\n\r\n"
    )
    .unwrap();
    let mut out = String::new();
    s.read_to_string(&mut out).unwrap();
    out
}

#[tokio::test(flavor = "multi_thread")]
async fn metrics_cannot_be_inflated_and_can_require_a_token() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "s", 300_000, 64, 300_000, 2).unwrap();
    let token = "a-long-enough-token-0123456789";
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap();
    let metrics_addr = port.to_string();
    let server = Server::spawn_env(
        &[
            "serve",
            "--data",
            tmp.path().to_str().unwrap(),
            "--addr",
            "127.0.0.1:0",
            "--metrics-addr",
            &metrics_addr,
            "--metrics-require-token",
        ],
        &[("LESV_TOKENS", token)],
    );
    let channel = tonic::transport::Channel::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    // 300 unauthenticated calls to made-up 4 000-character paths.
    for i in 0..300 {
        let path = format!("/{}{i}/{}", "x".repeat(2000), "y".repeat(2000));
        let mut grpc = tonic::client::Grpc::new(channel.clone());
        grpc.ready().await.unwrap();
        let codec = tonic_prost::ProstCodec::<pb::GetSceneRequest, pb::SceneInfo>::default();
        let _ = grpc
            .unary(
                tonic::Request::new(pb::GetSceneRequest { scene: "s".into() }),
                http::uri::PathAndQuery::try_from(path).unwrap(),
                codec,
            )
            .await;
    }
    assert!(http_get(&metrics_addr, "/metrics", None).starts_with("HTTP/1.1 401"));
    let text = http_get(&metrics_addr, "/metrics", Some(token));
    assert!(text.starts_with("HTTP/1.1 200"), "{text}");
    assert!(text.len() < 64 * 1024, "{} bytes of metrics", text.len());
    assert!(
        text.contains("lesv_calls_total{rpc=\"other\",code=\"Unauthenticated\"} 300"),
        "{text}"
    );
    assert!(!text.contains("xxxx"));

    // A stream its deadline ends is counted with that code, not as OK.
    let mut client =
        SceneQueryClient::with_interceptor(channel.clone(), move |mut r: tonic::Request<()>| {
            r.metadata_mut()
                .insert("authorization", format!("Bearer {token}").parse().unwrap());
            Ok(r)
        });
    let mut request = tonic::Request::new(pb::SimilarityRequest {
        scene: "s".into(),
        query: embedding_query(unit(64, 1)),
        chunk_voxels: 64,
        ..Default::default()
    });
    request.set_timeout(Duration::from_millis(800));
    let mut stream = client.similarity(request).await.unwrap().into_inner();
    // Read one chunk, then stall past the deadline.
    stream.message().await.unwrap();
    tokio::time::sleep(Duration::from_millis(1500)).await;
    while let Ok(Some(_)) = stream.message().await {}
    drop(stream);
    tokio::time::sleep(Duration::from_millis(300)).await;
    let text = http_get(&metrics_addr, "/metrics", Some(token));
    assert!(
        text.contains(
            "lesv_calls_total{rpc=\"lesv.v1.SceneQuery/Similarity\",code=\"DeadlineExceeded\"} 1"
        ),
        "{text}"
    );

    // config check flags metrics on a public address without a token.
    let out = lesv(&[
        "config",
        "check",
        "--data",
        tmp.path().to_str().unwrap(),
        "--metrics-addr",
        "0.0.0.0:9464",
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("metrics_addr"),
        "{out:?}"
    );
}

#[tokio::test(flavor = "multi_thread")]
async fn streams_hold_their_permit_and_watch_streams_are_capped() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("scenes");
    lesv_volume::write_random_volume(&scenes, "s", 300_000, 64, 300_000, 2).unwrap();
    let server = Server::start_with(
        tmp.path(),
        &["--max-concurrent-requests", "1", "--max-watch-streams", "3"],
    );
    let mut client = raw(&server).await;
    // A streaming answer read slowly still counts against the limit of one call.
    let mut stream = client
        .similarity(pb::SimilarityRequest {
            scene: "s".into(),
            query: embedding_query(unit(64, 1)),
            chunk_voxels: 64,
            ..Default::default()
        })
        .await
        .unwrap()
        .into_inner();
    stream.message().await.unwrap().unwrap();
    let mut other = raw(&server).await;
    let e = other
        .get_scene(pb::GetSceneRequest { scene: "s".into() })
        .await
        .unwrap_err();
    assert_eq!(e.code(), Code::ResourceExhausted, "{e:?}");
    drop(stream);
    let started = Instant::now();
    while other
        .get_scene(pb::GetSceneRequest { scene: "s".into() })
        .await
        .is_err()
    {
        assert!(
            started.elapsed() < Duration::from_secs(5),
            "the permit was not given back"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
    // Health/Watch: three open at once, the fourth refused; Check still answers.
    let channel = tonic::transport::Channel::from_shared(server.url())
        .unwrap()
        .connect()
        .await
        .unwrap();
    let mut health = tonic_health::pb::health_client::HealthClient::new(channel);
    let mut open = Vec::new();
    for _ in 0..3 {
        let mut s = health
            .watch(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await
            .unwrap()
            .into_inner();
        s.message().await.unwrap().unwrap();
        open.push(s);
    }
    let fourth = async {
        let mut s = health
            .watch(tonic_health::pb::HealthCheckRequest {
                service: String::new(),
            })
            .await?
            .into_inner();
        s.message().await
    }
    .await;
    assert_eq!(fourth.unwrap_err().code(), Code::ResourceExhausted);
    health
        .check(tonic_health::pb::HealthCheckRequest {
            service: String::new(),
        })
        .await
        .unwrap();
    // The watches do not take call permits.
    other
        .get_scene(pb::GetSceneRequest { scene: "s".into() })
        .await
        .unwrap();
}

/// A 16-bit greyscale PNG whose header claims `w x h` but whose one IDAT chunk holds 16
/// bytes: a decoder that sizes its buffer from the header alone allocates w * h * 2.
fn lying_png(path: &Path, w: u32, h: u32) {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let mut body = kind.to_vec();
        body.extend(data);
        out.extend(&body);
        out.extend(crc32fast::hash(&body).to_be_bytes());
    }
    let mut png = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([16, 0, 0, 0, 0]); // 16-bit greyscale, deflate, no filter, no interlace
    chunk(&mut png, b"IHDR", &ihdr);
    // zlib: one stored block of 16 zeros, then its Adler-32.
    let mut idat = vec![0x78, 0x01, 0x01, 16, 0, 0xef, 0xff];
    idat.extend([0u8; 16]);
    idat.extend(0x0010_0001u32.to_be_bytes());
    chunk(&mut png, b"IDAT", &idat);
    chunk(&mut png, b"IEND", &[]);
    std::fs::write(path, png).unwrap();
}

#[test]
fn an_image_whose_header_claims_billions_of_pixels_fails_the_job_not_the_server() {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().join("root");
    let data = tmp.path().join("data");
    std::fs::create_dir_all(&root).unwrap();
    let scene = scene_with(&root, |_| {});
    let t: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(scene.join("transforms.json")).unwrap())
            .unwrap();
    let depth = scene.join(t["frames"][0]["depth_file_path"].as_str().unwrap());
    lying_png(&depth, 60_000, 60_000);
    let mut server = limited_server(&data, &["--allow-root", root.to_str().unwrap()]);
    let out = lesv(&[
        "jobs",
        "--server",
        &server.url(),
        "submit",
        scene.to_str().unwrap(),
        "--scene-id",
        "room",
        "--watch",
    ]);
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(!out.status.success(), "{text}");
    assert!(text.contains("failed"), "{text}");
    assert!(text.contains("pixels, more than"), "{text}");
    alive(&mut server);
}

#[test]
fn unpack_publishes_only_what_the_manifest_lists_and_never_another_scenes_cache() {
    let tmp = tempfile::tempdir().unwrap();
    let scenes = tmp.path().join("src");
    lesv_volume::write_random_volume(&scenes, "b", 2_000, 16, 2_000, 1).unwrap();
    let dir = scenes.join("b");
    // An archive with the volume plus a file nobody listed.
    let crafted = tmp.path().join("b.lesv.tar.zst");
    {
        let file = std::fs::File::create(&crafted).unwrap();
        let mut tar = tar::Builder::new(zstd::Encoder::new(file, 1).unwrap().auto_finish());
        tar.append_path_with_name(dir.join("manifest.json"), "manifest.json")
            .unwrap();
        for shard in shard_files(&dir) {
            tar.append_path_with_name(&shard, shard.file_name().unwrap())
                .unwrap();
        }
        let zeros = vec![0u8; 8 << 20];
        let mut header = tar::Header::new_gnu();
        header.set_size(zeros.len() as u64);
        header.set_mode(0o644);
        header.set_cksum();
        tar.append_data(&mut header, "extra.bin", &zeros[..])
            .unwrap();
        tar.finish().unwrap();
    }
    let data = tmp.path().join("data");
    let out = lesv(&[
        "unpack",
        crafted.to_str().unwrap(),
        "--data",
        data.to_str().unwrap(),
    ]);
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("not a file its manifest lists"),
        "{out:?}"
    );
    assert!(!data.join("scenes/b").exists());

    // An archive named `a` that holds scene `b`, dropped beside a served `b`: refused,
    // and `b`'s unpacked copy is untouched.
    let good = tmp.path().join("good.lesv.tar.zst");
    lesv_ok(&["pack", dir.to_str().unwrap(), good.to_str().unwrap()]);
    let served = tmp.path().join("served");
    std::fs::create_dir_all(served.join("scenes")).unwrap();
    std::fs::copy(&good, served.join("scenes/b.lesv.tar.zst")).unwrap();
    let server = Server::start_with(&served, &[]);
    let cached = served.join("cache/b/manifest.json");
    let started = Instant::now();
    while !cached.exists() {
        assert!(started.elapsed() < Duration::from_secs(10));
        std::thread::sleep(Duration::from_millis(50));
    }
    let before = std::fs::metadata(&cached).unwrap().modified().unwrap();
    std::thread::sleep(Duration::from_millis(20));
    std::fs::copy(&good, served.join("scenes/a.lesv.tar.zst")).unwrap();
    std::thread::sleep(Duration::from_millis(2500));
    assert_eq!(
        std::fs::metadata(&cached).unwrap().modified().unwrap(),
        before
    );
    assert!(!served.join("cache/a").exists());
    drop(server);
}
