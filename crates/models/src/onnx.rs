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
