//! ONNX Runtime, shared by the text tower and the image tower.
//!
//! The runtime is a shared library loaded at run time (`ort`'s `load-dynamic`): nothing is
//! downloaded. ONNX Runtime allows one environment per process (and loads its library
//! once), so the first tower loaded fixes both; later loads share them.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ort::environment::Environment;

/// How to install the runtime, for error messages.
pub const RUNTIME_HINT: &str = "install ONNX Runtime >= 1.31: `scripts/setup-tools` puts it in \
    .tools/lib/libonnxruntime.so, or take `onnxruntime/capi/libonnxruntime.so.*` from the \
    PyPI wheel (`pip download onnxruntime==1.31.1 --no-deps --only-binary=:all: \
    --python-version 3.12 --platform manylinux_2_28_x86_64`), and pass its path with \
    --onnxruntime or ORT_DYLIB_PATH";

/// Where the ONNX Runtime library is looked for, first match wins: `explicit` (the
/// `--onnxruntime` flag), `ORT_DYLIB_PATH`, `libonnxruntime.so` in the model directory,
/// `.tools/lib/libonnxruntime.so` under the current directory (what `scripts/setup-tools`
/// makes), and finally the bare name for the system loader (`/usr/lib`, `LD_LIBRARY_PATH`).
pub fn find_runtime(explicit: Option<&Path>, model_dir: &Path) -> PathBuf {
    if let Some(path) = explicit {
        return path.into();
    }
    if let Some(path) = std::env::var_os("ORT_DYLIB_PATH").filter(|p| !p.is_empty()) {
        return path.into();
    }
    let candidates = [
        model_dir.join("libonnxruntime.so"),
        PathBuf::from(".tools/lib/libonnxruntime.so"),
    ];
    candidates
        .into_iter()
        .find(|p| p.exists())
        .unwrap_or_else(|| PathBuf::from("libonnxruntime.so.1"))
}

/// The process's ONNX environment, loading the library at `runtime` on first use. The
/// error is a sentence without the install hint (callers add [`RUNTIME_HINT`]).
pub fn environment(runtime: &Path) -> Result<Environment, String> {
    static RUNTIME: Mutex<Option<(PathBuf, Environment)>> = Mutex::new(None);
    let mut loaded = RUNTIME.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((path, environment)) = loaded.as_ref() {
        if path != runtime {
            tracing::warn!(
                "ONNX Runtime is already loaded from {}; ignoring {}",
                path.display(),
                runtime.display()
            );
        }
        return Ok(environment.clone());
    }
    let environment = ort::init_from(runtime)
        .map_err(|e| e.to_string())?
        .with_name("lesv")
        .build()
        .map_err(|e| e.to_string())?;
    *loaded = Some((runtime.into(), environment.clone()));
    Ok(environment)
}

/// `image` resized (bilinear) to `width x height` as planar RGB, `(x / 255 - mean) /
/// std` per channel: the `(3, H, W)` input of an image graph. Written here because only
/// small resizes to a model's resolution step are needed, not an image library's.
pub fn planar_rgb(
    image: &lesv_scene::RgbImage,
    width: usize,
    height: usize,
    mean: [f32; 3],
    std: [f32; 3],
) -> Vec<f32> {
    let (w, h) = (image.width as usize, image.height as usize);
    let mut out = vec![0f32; 3 * width * height];
    let plane = width * height;
    let source = |x: usize, y: usize, c: usize| image.data[y * w + x][c] as f32 / 255.0;
    for y in 0..height {
        let fy = ((y as f64 + 0.5) * h as f64 / height as f64 - 0.5).clamp(0.0, (h - 1) as f64);
        let (y0, ty) = (fy.floor() as usize, (fy - fy.floor()) as f32);
        let y1 = (y0 + 1).min(h - 1);
        for x in 0..width {
            let fx = ((x as f64 + 0.5) * w as f64 / width as f64 - 0.5).clamp(0.0, (w - 1) as f64);
            let (x0, tx) = (fx.floor() as usize, (fx - fx.floor()) as f32);
            let x1 = (x0 + 1).min(w - 1);
            for c in 0..3 {
                let top = source(x0, y0, c) * (1.0 - tx) + source(x1, y0, c) * tx;
                let bottom = source(x0, y1, c) * (1.0 - tx) + source(x1, y1, c) * tx;
                out[c * plane + y * width + x] =
                    (top * (1.0 - ty) + bottom * ty - mean[c]) / std[c];
            }
        }
    }
    out
}

/// Identifies a model by its bytes (graphs and description): CRC32 and length, hex.
pub fn fingerprint(bytes: &[u8]) -> String {
    format!("{:08x}{:08x}", crc32fast::hash(bytes), bytes.len() as u32)
}

/// The input and output names of a loaded graph.
pub fn io_names(session: &ort::session::Session) -> (Vec<String>, Vec<String>) {
    (
        session
            .inputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect(),
        session
            .outputs()
            .iter()
            .map(|o| o.name().to_string())
            .collect(),
    )
}

/// Paths that `scripts/setup-tools` fills in this checkout, for tests and benchmarks:
/// `.tools/<rel>` under the workspace root, unless the environment variable `var` names
/// another place.
#[doc(hidden)]
pub fn dev_tool_path(var: &str, rel: &str) -> PathBuf {
    std::env::var_os(var).map(PathBuf::from).unwrap_or_else(|| {
        // This crate is `crates/models`, two levels under the workspace root.
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("../..")
            .join(".tools")
            .join(rel)
    })
}
