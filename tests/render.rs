//! Render: a training view of the synthetic room rendered by a real server, against the
//! room's own depth and label maps; `lesv render`'s files; the RPC's limits.

mod common;

use common::*;
use lesv_client::{Client, Labels, Query, RenderOptions};
use lesv_scene::npy;
use lesv_synthetic::{self as synthetic, SyntheticOptions};

/// The room `demo_scene(seed)` writes, and the view of frame `k` (depth, labels) from the
/// generator itself, at the frame's size.
fn truth(scene: &std::path::Path, k: usize, seed: u64) -> synthetic::View {
    let frames = lesv_scene::read_scene(scene).unwrap().frames;
    let options = SyntheticOptions {
        seed,
        ..Default::default()
    };
    assert_eq!(frames[k].intrinsics.width, options.width);
    synthetic::render(
        &synthetic::layout(&options),
        &frames[k].cam_to_world,
        &options,
    )
}

/// Training views of the room of `seed` rendered by a server: (pixels with depth within
/// one voxel of the truth, pixels with a true depth, within the finest voxel, labels
/// right, labelled pixels).
fn training_views(seed: u64, frames: &[usize]) -> [usize; 5] {
    let demo = demo_scene(seed);
    fuse(&demo.scene, &demo.data, "room", &[]);
    let server = Server::start(&demo.data);
    let gt = demo.scene.join("gt");
    // "Within one voxel": of the voxel the true surface point lies in (the octree is
    // coarser where pixels are larger), the finest where none holds it.
    let volume = lesv_volume::Volume::open(&demo.data.join("scenes/room")).unwrap();
    let root = volume.root_cube();
    let keys: Vec<lesv_volume::VoxelKey> = volume.voxels().map(|(_, _, key)| key).collect();
    let leaves = lesv_radiance::LeafIndex::new(root, &keys);
    let finest = root.voxel_size(volume.manifest().max_level);
    let voxel_at = |p: glam::DVec3| {
        leaves
            .leaf_at(p)
            .map_or(finest, |n| root.voxel_size(keys[n].level))
    };
    let out = demo.data.join("view");
    let file = |name: &str| out.join(name).to_str().unwrap().to_string();
    std::fs::create_dir_all(&out).unwrap();
    let (mut near, mut total, mut correct, mut labelled) = (0usize, 0usize, 0usize, 0usize);
    let mut within_finest = 0usize;
    for &k in frames {
        let frame = k.to_string();
        let summary: serde_json::Value = serde_json::from_str(&lesv_ok(&[
            "render",
            "--server",
            &server.url(),
            "--scene",
            "room",
            "--camera",
            demo.scene.join("transforms.json").to_str().unwrap(),
            "--frame",
            &frame,
            "--out",
            &file("view.png"),
            "--depth-out",
            &file("depth.npy"),
            "--label-embeddings",
            gt.join("label_embeddings.npy").to_str().unwrap(),
            "--labels-out",
            &file("labels.npy"),
            "--json",
        ]))
        .unwrap();
        assert_eq!(summary["geometry"], "voxels", "{summary}");
        assert_eq!(
            (summary["width"].as_u64(), summary["height"].as_u64()),
            (Some(192), Some(144))
        );
        let view = truth(&demo.scene, k, seed);
        let frame_k = &lesv_scene::read_scene(&demo.scene).unwrap().frames[k];
        let depth = npy::read_f32(std::path::Path::new(&file("depth.npy"))).unwrap();
        assert_eq!(depth.shape, vec![144, 192]);
        let (shape, labels) = npy::read_i32(std::path::Path::new(&file("labels.npy"))).unwrap();
        assert_eq!(shape, vec![144, 192]);
        for (p, (&want, &got)) in view.depth.iter().zip(&depth.data).enumerate() {
            if want.is_finite() {
                let (u, v) = ((p % 192) as f64 + 0.5, (p / 192) as f64 + 0.5);
                let voxel = voxel_at(frame_k.unproject(u, v, want as f64));
                total += 1;
                near += ((got - want).abs() as f64 <= voxel) as usize;
                within_finest += ((got - want).abs() as f64 <= finest) as usize;
            }
            if view.labels[p] != u32::MAX {
                labelled += 1;
                correct += (labels[p] == view.labels[p] as i32) as usize;
            }
        }
        let png = std::fs::read(file("view.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
    [near, total, within_finest, correct, labelled]
}

#[test]
fn a_training_view_renders_the_frames_depth_and_labels() {
    // Seed 0 is the room the renderer's surface estimate was chosen on; seed 7, another
    // layout, was not looked at before this test.
    let mut sums = [0usize; 5];
    for (seed, frames) in [(0, [3, 10, 17, 25, 31]), (7, [4, 11, 18, 26, 30])] {
        let counts = training_views(seed, &frames);
        let share = |a: usize, b: usize| a as f64 / b as f64;
        eprintln!(
            "seed {seed}: depth within one voxel {:.3} (within the finest: {:.3}); labels {:.3}",
            share(counts[0], counts[1]),
            share(counts[2], counts[1]),
            share(counts[3], counts[4])
        );
        assert!(
            share(counts[0], counts[1]) >= 0.93,
            "seed {seed}: {counts:?}"
        );
        for (s, c) in sums.iter_mut().zip(counts) {
            *s += c;
        }
    }
    let near = sums[0] as f64 / sums[1] as f64;
    let accuracy = sums[3] as f64 / sums[4] as f64;
    assert!(near >= 0.95, "{near}");
    assert!(accuracy >= 0.93, "{accuracy}");
}

#[test]
fn scores_heatmaps_bands_and_limits() {
    let demo = demo_scene(1);
    fuse(&demo.scene, &demo.data, "room", &[]);
    let server = Server::start_with(&demo.data, &["--max-render-pixels", "100000"]);
    let gt = demo.scene.join("gt");
    let (rows, dim, embeddings) =
        lesv_scene::read_matrix(&gt.join("label_embeddings.npy")).unwrap();
    let transforms = demo.scene.join("transforms.json");
    let runtime = tokio::runtime::Runtime::new().unwrap();
    runtime.block_on(async {
        let mut client = Client::connect(&server.url()).await.unwrap();
        let frames = lesv_scene::read_scene(&demo.scene).unwrap().frames;
        let camera = lesv_server_camera(&frames[9]);
        let view = truth(&demo.scene, 9, 1);
        // The sofa's (class 9 when seen, else the table, 3) embedding as the query: its
        // pixels score higher than the rest.
        let class = if view.labels.contains(&9) { 9 } else { 3 };
        let query = Query::Embedding(embeddings[class * dim..(class + 1) * dim].to_vec());
        let options = RenderOptions {
            query: Some(query.clone()),
            labels: Some(Labels::new(rows, dim, embeddings.clone()).unwrap()),
            ..Default::default()
        };
        let whole = client.render("room", &camera, &options).await.unwrap();
        let scores = whole.scores.clone().unwrap();
        let mean = |of: bool| {
            let picked: Vec<f32> = (0..scores.len())
                .filter(|&p| scores[p].is_finite() && (view.labels[p] == class as u32) == of)
                .map(|p| scores[p])
                .collect();
            picked.iter().sum::<f32>() / picked.len().max(1) as f32
        };
        assert!(
            mean(true) > mean(false) + 0.2,
            "{} vs {}",
            mean(true),
            mean(false)
        );
        // Bands of 7 rows make up the same view.
        let banded = client
            .render(
                "room",
                &camera,
                &RenderOptions {
                    chunk_rows: 7,
                    ..options.clone()
                },
            )
            .await
            .unwrap();
        assert_eq!(banded.colour, whole.colour);
        assert_eq!(banded.labels, whole.labels);
        let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&banded.depth), bits(&whole.depth));
        // Limits and bad cameras.
        let big = lesv_client::Camera {
            width: 1000,
            height: 1000,
            ..camera.clone()
        };
        let err = client
            .render("room", &big, &RenderOptions::default())
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::ResourceExhausted), "{err}");
        let skewed = lesv_client::Camera {
            camera_to_world: vec![1.0; 16],
            ..camera.clone()
        };
        let err = client
            .render("room", &skewed, &RenderOptions::default())
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
        assert!(err.to_string().contains("bottom row"), "{err}");
        let short = lesv_client::Camera {
            camera_to_world: vec![1.0; 12],
            ..camera.clone()
        };
        let err = client
            .render("room", &short, &RenderOptions::default())
            .await
            .unwrap_err();
        assert!(err.to_string().contains("16"), "{err}");
        let wrong = RenderOptions {
            query: Some(Query::Embedding(vec![1.0; dim + 1])),
            ..Default::default()
        };
        let err = client.render("room", &camera, &wrong).await.unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::InvalidArgument), "{err}");
        let err = client
            .render("nowhere", &camera, &RenderOptions::default())
            .await
            .unwrap_err();
        assert_eq!(err.code(), Some(tonic::Code::NotFound), "{err}");
        let mut hurried = client
            .clone()
            .with_timeout(std::time::Duration::from_micros(1));
        let err = hurried.render("room", &camera, &options).await.unwrap_err();
        // The server's deadline, or the client's own timer when it fires first.
        assert!(
            matches!(
                err.code(),
                Some(tonic::Code::DeadlineExceeded | tonic::Code::Cancelled)
            ),
            "{err}"
        );
    });

    // The CLI's score map and heatmap, at another size.
    let out = demo.data.join("heat");
    std::fs::create_dir_all(&out).unwrap();
    let file = |name: &str| out.join(name).to_str().unwrap().to_string();
    npy::write_f32(
        std::path::Path::new(&file("e.npy")),
        &[rows, dim],
        &embeddings,
    )
    .unwrap();
    lesv_ok(&[
        "render",
        "--server",
        &server.url(),
        "--scene",
        "room",
        "--camera",
        transforms.to_str().unwrap(),
        "--frame",
        "9",
        "--width",
        "96",
        "--height",
        "72",
        "--out",
        &file("v.png"),
        "--embedding",
        &file("e.npy"),
        "--row",
        "3",
        "--scores-out",
        &file("s.npy"),
        "--heatmap-out",
        &file("h.png"),
    ]);
    let scores = npy::read_f32(std::path::Path::new(&file("s.npy"))).unwrap();
    assert_eq!(scores.shape, vec![72, 96]);
    let heat = image_size(&file("h.png"));
    assert_eq!(heat.1, 72);
    assert!(
        heat.0 > 96 + 8,
        "the colour scale sits right of the view: {heat:?}"
    );
    // Outputs that need a query or labels say so.
    let bad = lesv(&[
        "render",
        "--server",
        &server.url(),
        "--scene",
        "room",
        "--camera",
        transforms.to_str().unwrap(),
        "--out",
        &file("x.png"),
        "--heatmap-out",
        &file("x2.png"),
    ]);
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("need a query"));
}

/// A frame as the wire's camera (what `lesv render --camera` sends).
fn lesv_server_camera(frame: &lesv_scene::Frame) -> lesv_client::Camera {
    let k = frame.intrinsics;
    lesv_client::Camera {
        width: k.width,
        height: k.height,
        fl_x: k.fx,
        fl_y: k.fy,
        cx: k.cx,
        cy: k.cy,
        camera_to_world: frame.cam_to_world.transpose().to_cols_array().to_vec(),
    }
}

/// (width, height) from a PNG's header.
fn image_size(path: &str) -> (u32, u32) {
    let bytes = std::fs::read(path).unwrap();
    let be = |at: usize| u32::from_be_bytes(bytes[at..at + 4].try_into().unwrap());
    (be(16), be(20))
}

#[test]
fn an_edit_is_a_new_version_the_server_renders() {
    let demo = demo_scene(3);
    fuse(&demo.scene, &demo.data, "room", &[]);
    let server = Server::start(&demo.data); // it rescans every second
    let gt = demo.scene.join("gt");
    let embeddings = gt.join("label_embeddings.npy");
    let (rows, dim, matrix) = lesv_scene::read_matrix(&embeddings).unwrap();
    let frames = lesv_scene::read_scene(&demo.scene).unwrap().frames;
    let runtime = tokio::runtime::Runtime::new().unwrap();
    let mut client = runtime.block_on(Client::connect(&server.url())).unwrap();
    let labels = Labels::new(rows, dim, matrix).unwrap();
    let options = RenderOptions {
        labels: Some(labels),
        ..Default::default()
    };
    let render = |client: &mut Client, scene: &str, k: usize| {
        runtime
            .block_on(client.render(scene, &lesv_server_camera(&frames[k]), &options))
            .unwrap()
    };
    // The view that shows the most sofa (class 5) and table (class 3).
    let count = |v: &lesv_client::RenderedView, c: i32| {
        v.labels
            .as_ref()
            .unwrap()
            .iter()
            .filter(|&&l| l == c)
            .count()
    };
    let views: Vec<_> = (0..frames.len())
        .step_by(4)
        .map(|k| (k, render(&mut client, "room", k)))
        .collect();
    let (sofa_k, sofa_view) = views.iter().max_by_key(|(_, v)| count(v, 5)).unwrap();
    let (table_k, table_view) = views.iter().max_by_key(|(_, v)| count(v, 3)).unwrap();
    let sofa_before = count(sofa_view, 5);
    assert!(sofa_before > 500, "{sofa_before}");

    let voxels_before = runtime
        .block_on(client.get_scene("room"))
        .unwrap()
        .voxel_count;
    let edit = |extra: &[&str]| {
        let mut args = vec![
            "edit",
            "--data",
            demo.data.to_str().unwrap(),
            "--scene",
            "room",
            "--embedding",
            embeddings.to_str().unwrap(),
            "--json",
        ];
        args.extend_from_slice(extra);
        serde_json::from_str::<serde_json::Value>(&lesv_ok(&args)).unwrap()
    };
    let pink = edit(&["--row", "3", "--recolor", "255,0,255", "--as", "room-pink"]);
    assert!(pink["recoloured"].as_u64().unwrap() > 0, "{pink}");
    let removed = edit(&["--row", "5", "--delete"]);
    let n = removed["removed"].as_u64().unwrap();
    assert!(
        n > 0 && removed["voxels"].as_u64().unwrap() == voxels_before - n,
        "{removed}"
    );
    // The server picks the new version up at its next rescan.
    let deadline = std::time::Instant::now() + std::time::Duration::from_secs(30);
    let wait_for = |client: &mut Client, scene: &str, voxels: Option<u64>| loop {
        let info = runtime.block_on(client.get_scene(scene));
        if info.is_ok_and(|i| voxels.is_none_or(|v| i.voxel_count == v)) {
            return;
        }
        assert!(
            std::time::Instant::now() < deadline,
            "{scene}: the edit was not served"
        );
        std::thread::sleep(std::time::Duration::from_millis(200));
    };
    wait_for(&mut client, "room", Some(voxels_before - n));
    let after = render(&mut client, "room", *sofa_k);
    let sofa_after = count(&after, 5);
    assert!(
        sofa_after * 10 < sofa_before,
        "{sofa_after} of {sofa_before} sofa pixels left"
    );
    // Behind the sofa: what was sofa is now something farther away.
    let (before_depth, after_depth) = (&sofa_view.depth, &after.depth);
    let sofa_pixels: Vec<usize> = (0..before_depth.len())
        .filter(|&p| sofa_view.labels.as_ref().unwrap()[p] == 5)
        .collect();
    let farther = sofa_pixels
        .iter()
        .filter(|&&p| after_depth[p].is_nan() || after_depth[p] > before_depth[p] + 0.05)
        .count();
    assert!(
        farther * 10 >= sofa_pixels.len() * 9,
        "{farther} of {}",
        sofa_pixels.len()
    );
    // The recoloured copy: the table's pixels are pink.
    wait_for(&mut client, "room-pink", None);
    let pink_view = render(&mut client, "room-pink", *table_k);
    let table: Vec<usize> = (0..table_view.depth.len())
        .filter(|&p| table_view.labels.as_ref().unwrap()[p] == 3)
        .collect();
    let pinked = table
        .iter()
        .filter(|&&p| pink_view.colour[3 * p..3 * p + 3] == [255, 0, 255])
        .count();
    assert!(
        pinked * 10 >= table.len() * 8,
        "{pinked} of {} table pixels pink",
        table.len()
    );
}
