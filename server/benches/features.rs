//! Image-feature benchmark: `cargo bench -p lesv-server --bench features` (needs
//! `scripts/setup-tools` for the tiny image tower and ONNX Runtime).
//!
//! With the real `lesv extract` binary on synthetic image-only scenes, prints, measured in
//! this run: frames per second and where the time goes (inference, blending, SCGA,
//! writing the cache), peak RSS at 8 and 64 frames (the ratio shows memory stays flat),
//! the cost of SCGA and of the windows at 640 x 480, and the seam measure of Gaussian vs
//! uniform blending.

use lesv_models::features::{ExtractOptions, ImageTower, window};
use lesv_scene::RgbImage;
use lesv_synthetic::{self as synthetic, SyntheticOptions};

mod common;

use common::lesv;

fn main() {
    let tower_dir = lesv_models::features::dev_tiny_image_tower();
    let (_, runtime) = lesv_models::text::dev_tiny_tower();
    assert!(
        tower_dir.join("image_tower.json").exists() && runtime.exists(),
        "run scripts/setup-tools first (tiny image tower and ONNX Runtime)"
    );
    let tmp = tempfile::tempdir().unwrap();
    let scene = |name: &str, frames: usize, width: u32, height: u32| {
        let dir = tmp.path().join(name);
        eprintln!("building {name} ...");
        lesv(&[
            "demo-scene",
            "--out",
            dir.to_str().unwrap(),
            "--no-features",
            "--frames",
            &frames.to_string(),
            "--width",
            &width.to_string(),
            "--height",
            &height.to_string(),
        ]);
        dir
    };
    let extract = |dir: &std::path::Path, extra: &[&str]| -> serde_json::Value {
        let _ = std::fs::remove_dir_all(dir.join(lesv_models::features::CACHE_DIR));
        let mut args = vec![
            "extract",
            dir.to_str().unwrap(),
            "--image-model",
            tower_dir.to_str().unwrap(),
            "--onnxruntime",
            runtime.to_str().unwrap(),
            "--json",
        ];
        args.extend(extra);
        serde_json::from_str(&lesv(&args)).unwrap()
    };
    let f = |v: &serde_json::Value, k: &str| v[k].as_f64().unwrap();
    let t = |v: &serde_json::Value, k: &str| v["times"][k].as_f64().unwrap();
    let mib = |v: &serde_json::Value| f(v, "peak_rss_bytes") / (1 << 20) as f64;

    let small = scene("8 frames", 8, 192, 144);
    let many = scene("64 frames", 64, 192, 144);
    let vga = scene("vga", 4, 640, 480);
    let runs = [
        ("192x144, 8 frames", extract(&small, &[])),
        ("192x144, 64 frames", extract(&many, &[])),
        ("640x480, 4 frames", extract(&vga, &[])),
        ("640x480, no SCGA", extract(&vga, &["--no-scga"])),
        ("640x480, crop 128", extract(&vga, &["--crop", "128"])),
    ];
    println!(
        "\n{:<22} {:>8} {:>8} {:>7} {:>7} {:>7} {:>7} {:>7} {:>9}",
        "run", "frames/s", "windows", "infer%", "blend%", "scga%", "write%", "other%", "peak MiB"
    );
    for (name, r) in &runs {
        let total = f(r, "seconds");
        let frames = r["extracted"].as_f64().unwrap();
        let share = |s: f64| 100.0 * s / total;
        let known = t(r, "inference") + t(r, "blend") + t(r, "scga") + f(r, "write_seconds");
        println!(
            "{name:<22} {:>8.1} {:>8} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>7.1} {:>9.1}",
            frames / total,
            r["times"]["windows"],
            share(t(r, "inference")),
            share(t(r, "blend")),
            share(t(r, "scga")),
            share(f(r, "write_seconds")),
            share(total - known),
            mib(r)
        );
    }
    let (eight, sixty_four) = (&runs[0].1, &runs[1].1);
    println!(
        "\npeak RSS 64 / 8 frames: {:.2}x (frames 8x); frames/s 64 / 8 frames: {:.2}x",
        mib(sixty_four) / mib(eight),
        (64.0 / f(sixty_four, "seconds")) / (8.0 / f(eight, "seconds"))
    );
    let (with, without) = (&runs[2].1, &runs[3].1);
    println!(
        "SCGA at 640x480 ({} tokens): {:.2}x the extraction time without it",
        (640 / 8) * (480 / 8),
        f(with, "seconds") / f(without, "seconds")
    );

    // Seams: the same view blended with Gaussian and with uniform weights.
    let tower = ImageTower::load(&tower_dir, &runtime).unwrap();
    let options = SyntheticOptions {
        width: 640,
        height: 480,
        focal: 500.0,
        ..Default::default()
    };
    let layout = synthetic::layout(&options);
    let pose = synthetic::look_at(
        glam::DVec3::new(0.3, 1.4, 1.2),
        glam::DVec3::new(-0.5, 0.6, -1.5),
    );
    let view = synthetic::render(&layout, &pose, &options);
    let image = RgbImage {
        width: 640,
        height: 480,
        data: view.rgb,
    };
    let gaussian = ExtractOptions {
        scga: false,
        resolution: 640,
        ..Default::default()
    };
    let uniform = ExtractOptions {
        uniform: true,
        ..gaussian.clone()
    };
    let plan = tower.plan(640, 480, &gaussian).unwrap();
    let seams = |o: &ExtractOptions| {
        let (map, _) = tower.extract(&image, o).unwrap();
        window::seam_jumps(&map, &plan.crops, plan.work_w, plan.work_h)
    };
    let (g_across, g_rest) = seams(&gaussian);
    let (u_across, u_rest) = seams(&uniform);
    println!(
        "seams at 640x480 ({} windows): mean jump across crop borders / elsewhere: gaussian {:.2}x, uniform {:.2}x; gaussian / uniform across borders {:.2}",
        plan.crops.len(),
        g_across / g_rest,
        u_across / u_rest,
        g_across / u_across
    );
}
