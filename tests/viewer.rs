//! The browser viewer: its endpoints over real HTTP, and the page itself in headless
//! Chromium (Debian's `chromium`), whose screenshots' pixels are checked.
//! Without Chromium these tests skip and say so; with `LESV_REQUIRE_BROWSER=1` (set by
//! .ci/run, which installs it) a missing browser fails instead.

mod common;

use std::io::{Read, Write};
use std::path::{Path, PathBuf};

use common::*;

/// A synthetic room with text-tower features, served with the viewer.
fn viewer_server() -> (Demo, Server) {
    let flags = tower_flags();
    let demo = demo_scene_with(0, &flags);
    fuse(&demo.scene, &demo.data, "room", &[]);
    let mut args: Vec<&str> = flags.iter().map(String::as_str).collect();
    args.extend(["--http", "127.0.0.1:0"]);
    let server = Server::start_with(&demo.data, &args);
    (demo, server)
}

/// `GET path` over plain HTTP/1.1: (status, headers, body).
fn get(base: &str, path: &str) -> (u16, String, Vec<u8>) {
    let addr = base.trim_start_matches("http://");
    let mut stream = std::net::TcpStream::connect(addr).unwrap();
    write!(
        stream,
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nConnection: close\r\n\r\n"
    )
    .unwrap();
    let mut raw = Vec::new();
    stream.read_to_end(&mut raw).unwrap();
    let split = raw.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
    let head = String::from_utf8_lossy(&raw[..split]).to_string();
    let mut body = raw[split + 4..].to_vec();
    if head
        .to_ascii_lowercase()
        .contains("transfer-encoding: chunked")
    {
        body = dechunk(&body);
    }
    let status = head.split_whitespace().nth(1).unwrap().parse().unwrap();
    (status, head, body)
}

fn dechunk(mut body: &[u8]) -> Vec<u8> {
    let mut out = Vec::new();
    loop {
        let line_end = body.windows(2).position(|w| w == b"\r\n").unwrap();
        let size =
            usize::from_str_radix(std::str::from_utf8(&body[..line_end]).unwrap().trim(), 16)
                .unwrap();
        if size == 0 {
            return out;
        }
        out.extend_from_slice(&body[line_end + 2..line_end + 2 + size]);
        body = &body[line_end + 2 + size + 2..];
    }
}

fn header<'a>(head: &'a str, name: &str) -> Option<&'a str> {
    head.lines().find_map(|l| {
        let (k, v) = l.split_once(':')?;
        k.trim().eq_ignore_ascii_case(name).then(|| v.trim())
    })
}

#[test]
fn the_endpoints_answer_what_the_page_reads() {
    let (_demo, server) = viewer_server();
    let base = server.viewer.clone().expect("the viewer's address");
    let (status, _, body) = get(&base, "/api/scenes");
    assert_eq!(status, 200);
    let scenes: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(scenes["scenes"][0]["id"], "room");
    assert_eq!(scenes["text"], true);
    let voxels = scenes["scenes"][0]["voxels"].as_u64().unwrap() as usize;

    let (status, head, body) = get(&base, "/api/voxels?scene=room&max=5000");
    assert_eq!(status, 200);
    let n = u32::from_le_bytes(body[..4].try_into().unwrap()) as usize;
    let stride: usize = header(&head, "x-lesv-stride").unwrap().parse().unwrap();
    assert_eq!(n, voxels.div_ceil(stride));
    assert!(n <= 5000 && n > 2500, "{n}");
    assert_eq!(body.len(), 4 + n * 12 + n * 4 + n * 4);

    let (status, head, body) = get(&base, "/api/scores?scene=room&text=sofa&max=5000");
    assert_eq!(status, 200);
    assert_eq!(body.len(), n * 4);
    let scores: Vec<f32> = body
        .chunks_exact(4)
        .map(|b| f32::from_le_bytes(b.try_into().unwrap()))
        .collect();
    assert!(
        scores.iter().all(|s| (0.0..=1.0).contains(s)),
        "normalized scores"
    );
    assert_eq!(header(&head, "x-lesv-max"), Some("1"));

    let (status, _, body) = get(&base, "/api/cameras?scene=room");
    assert_eq!(status, 200);
    let cameras: serde_json::Value = serde_json::from_slice(&body).unwrap();
    assert_eq!(cameras["cameras"].as_array().unwrap().len(), 32);

    let (status, head, body) = get(
        &base,
        "/api/render?scene=room&text=sofa&frame=3&width=96&height=72",
    );
    assert_eq!(status, 200);
    assert_eq!(header(&head, "content-type"), Some("image/png"));
    assert_eq!(&body[1..4], b"PNG");

    for (path, code, says) in [
        ("/api/voxels?scene=nowhere", 404, "no scene"),
        ("/api/scores?scene=room", 400, "text"),
        ("/api/scores?scene=room&text=sofa&mode=loud", 400, "mode"),
        ("/api/voxels?scene=room&max=0", 400, "max"),
        (
            "/api/render?scene=room&text=sofa&width=64&height=48&fl_x=50&fl_y=50&cx=32&cy=24&pose=1,2,3",
            400,
            "pose",
        ),
        ("/api/render?scene=room&text=sofa&frame=99", 400, "frame"),
    ] {
        let (status, _, body) = get(&base, path);
        let error: serde_json::Value = serde_json::from_slice(&body).unwrap();
        assert_eq!(status, code, "{path}: {error}");
        assert!(
            error["error"].as_str().unwrap().contains(says),
            "{path}: {error}"
        );
    }
    let (status, head, body) = get(&base, "/");
    assert_eq!(status, 200);
    assert!(
        header(&head, "content-type")
            .unwrap()
            .starts_with("text/html")
    );
    assert!(String::from_utf8_lossy(&body).contains("viewer.js"));
}

/// Chromium, or `None` (with a message) where it is not installed and not required.
fn chromium() -> Option<PathBuf> {
    for name in ["chromium", "chromium-browser", "google-chrome"] {
        if let Ok(path) = which(name) {
            return Some(path);
        }
    }
    assert!(
        std::env::var("LESV_REQUIRE_BROWSER").as_deref() != Ok("1"),
        "LESV_REQUIRE_BROWSER=1 but no chromium on PATH (apt-get install chromium)"
    );
    eprintln!("skipping: no chromium on PATH (apt-get install chromium)");
    None
}

/// A screenshot of `url` at 1000 x 520 as RGB rows.
fn screenshot(browser: &Path, url: &str, out: &Path) -> Vec<[u8; 3]> {
    let status = std::process::Command::new(browser)
        .args([
            "--headless=new",
            "--no-sandbox",
            "--disable-gpu",
            "--hide-scrollbars",
        ])
        .arg(format!("--screenshot={}", out.display()))
        .args(["--window-size=1000,520", "--virtual-time-budget=20000", url])
        .stderr(std::process::Stdio::null())
        .stdout(std::process::Stdio::null())
        .status()
        .unwrap();
    assert!(status.success(), "chromium failed on {url}");
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(out).unwrap()));
    let mut reader = decoder.read_info().unwrap();
    let mut buf = vec![0; reader.output_buffer_size().unwrap()];
    let info = reader.next_frame(&mut buf).unwrap();
    assert_eq!((info.width, info.height), (1000, 520));
    let channels = info.line_size / info.width as usize;
    buf[..info.buffer_size()]
        .chunks_exact(channels)
        .map(|p| [p[0], p[1], p[2]])
        .collect()
}

#[test]
fn the_page_draws_the_scene_colours_a_query_and_shows_its_heatmap() {
    let Some(browser) = chromium() else { return };
    let (demo, server) = viewer_server();
    let base = server.viewer.clone().unwrap();
    let plain = screenshot(
        &browser,
        &format!("{base}/?scene=room"),
        &demo.data.join("plain.png"),
    );
    let sofa = screenshot(
        &browser,
        &format!("{base}/?scene=room&text=sofa&threshold=0.8"),
        &demo.data.join("sofa.png"),
    );
    let at = |shot: &[[u8; 3]], x: usize, y: usize| shot[y * 1000 + x];
    // The canvas: 640 x 480 below the bar.
    let canvas: Vec<(usize, usize)> = (45..515)
        .flat_map(|y| (0..640).map(move |x| (x, y)))
        .collect();
    let lit = |shot: &[[u8; 3]]| {
        canvas
            .iter()
            .filter(|&&(x, y)| at(shot, x, y) != [0, 0, 0])
            .count()
    };
    assert!(
        lit(&plain) * 4 > canvas.len(),
        "the scene covers a quarter of the canvas: {}",
        lit(&plain)
    );
    // The room's own colours: the floor (class colour 150, 120, 90, fused and lit as is).
    let floor = canvas
        .iter()
        .filter(|&&(x, y)| {
            let p = at(&plain, x, y);
            p[0].abs_diff(150) < 25 && p[1].abs_diff(120) < 25 && p[2].abs_diff(90) < 25
        })
        .count();
    assert!(floor * 50 > canvas.len(), "floor pixels: {floor}");
    // With the query: the sofa's voxels in the ramp's hot colours where the plain view
    // had the sofa's blue, and the rest dimmed.
    let hot = |p: [u8; 3]| p[0] > 180 && p[2] < 90;
    let newly_hot = canvas
        .iter()
        .filter(|&&(x, y)| hot(at(&sofa, x, y)) && !hot(at(&plain, x, y)))
        .count();
    assert!(newly_hot > 300, "pixels coloured by the query: {newly_hot}");
    let brightness = |shot: &[[u8; 3]]| -> f64 {
        canvas
            .iter()
            .map(|&(x, y)| at(shot, x, y).iter().map(|&c| c as f64).sum::<f64>())
            .sum()
    };
    assert!(
        brightness(&sofa) < 0.7 * brightness(&plain),
        "the unselected voxels are dimmed"
    );
    // The heatmap panel: a rendered view (many coloured pixels) with its colour scale.
    let panel: Vec<[u8; 3]> = (85..330)
        .flat_map(|y| (648..990).map(move |x| (x, y)))
        .map(|(x, y)| at(&sofa, x, y))
        .collect();
    let coloured = panel
        .iter()
        .filter(|p| p.iter().max().unwrap() - p.iter().min().unwrap() > 40)
        .count();
    assert!(
        coloured * 10 > panel.len(),
        "heatmap pixels: {coloured} of {}",
        panel.len()
    );
    let plain_panel = (85..330)
        .flat_map(|y| (648..990).map(move |x| (x, y)))
        .filter(|&(x, y)| {
            let p = at(&plain, x, y);
            p.iter().max().unwrap() - p.iter().min().unwrap() > 40
        });
    assert!(
        plain_panel.count() * 100 < panel.len(),
        "no heatmap without a query"
    );
}
