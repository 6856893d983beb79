//! The workspace's shape, read from `cargo metadata` and the sources, so that a change that
//! bends the architecture fails here rather than in review: each crate depends only on the
//! crates below it (docs/ARCHITECTURE.md draws the layers), no Rust file grows past 900
//! lines, and no crate holds more than 40 % of the Rust code.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};
use std::process::Command;

/// The workspace crates each crate may depend on, for its library and binaries. Adding an
/// edge here is a design decision: update docs/ARCHITECTURE.md with it.
const ALLOWED: &[(&str, &[&str])] = &[
    ("lesv-proto", &[]),
    ("lesv-client", &["lesv-proto"]),
    ("lesv-volume", &[]),
    ("lesv-scene", &[]),
    ("lesv-gpu", &[]),
    ("lesv-radiance", &["lesv-gpu", "lesv-scene", "lesv-volume"]),
    (
        "lesv-render",
        &["lesv-radiance", "lesv-scene", "lesv-volume"],
    ),
    ("lesv-geometry", &["lesv-scene", "lesv-volume"]),
    ("lesv-models", &["lesv-scene"]),
    (
        "lesv-fusion",
        &["lesv-geometry", "lesv-gpu", "lesv-scene", "lesv-volume"],
    ),
    ("lesv-query", &["lesv-gpu", "lesv-models", "lesv-volume"]),
    (
        "lesv-jobs",
        &[
            "lesv-fusion",
            "lesv-geometry",
            "lesv-gpu",
            "lesv-models",
            "lesv-radiance",
            "lesv-scene",
            "lesv-volume",
        ],
    ),
    ("lesv-store", &["lesv-volume"]),
    ("lesv-synthetic", &["lesv-scene"]),
    ("lesv-eval", &["lesv-query", "lesv-scene"]),
    (
        "lesv-service",
        &[
            "lesv-proto",
            "lesv-volume",
            "lesv-scene",
            "lesv-models",
            "lesv-gpu",
            "lesv-query",
            "lesv-jobs",
            "lesv-radiance",
            "lesv-render",
            "lesv-store",
        ],
    ),
    (
        "lesv-server",
        &[
            "lesv-proto",
            "lesv-client",
            "lesv-volume",
            "lesv-scene",
            "lesv-geometry",
            "lesv-models",
            "lesv-gpu",
            "lesv-fusion",
            "lesv-query",
            "lesv-jobs",
            "lesv-radiance",
            "lesv-render",
            "lesv-service",
            "lesv-store",
            "lesv-synthetic",
            "lesv-eval",
        ],
    ),
];

/// What tests may use beyond `ALLOWED`: the generator and the evaluator, and a crate that
/// is not below this one (so the test links one copy of each library).
const ALLOWED_FOR_TESTS: &[(&str, &[&str])] = &[
    ("lesv-scene", &["lesv-synthetic"]),
    ("lesv-models", &["lesv-synthetic"]),
    (
        "lesv-fusion",
        &["lesv-query", "lesv-synthetic", "lesv-eval"],
    ),
    ("lesv-jobs", &["lesv-synthetic"]),
];

const MAX_FILE_LINES: usize = 900;
const MAX_CRATE_SHARE: f64 = 0.40;

struct Package {
    name: String,
    dir: PathBuf,
    /// (dependency name, is a dev-dependency)
    deps: Vec<(String, bool)>,
}

fn workspace() -> (PathBuf, Vec<Package>) {
    let output = Command::new(env!("CARGO"))
        .args([
            "metadata",
            "--format-version",
            "1",
            "--no-deps",
            "--offline",
        ])
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .output()
        .expect("cargo metadata runs");
    assert!(
        output.status.success(),
        "{}",
        String::from_utf8_lossy(&output.stderr)
    );
    let meta: serde_json::Value = serde_json::from_slice(&output.stdout).unwrap();
    let root = PathBuf::from(meta["workspace_root"].as_str().unwrap());
    let packages = meta["packages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| Package {
            name: p["name"].as_str().unwrap().to_string(),
            dir: Path::new(p["manifest_path"].as_str().unwrap())
                .parent()
                .unwrap()
                .to_path_buf(),
            deps: p["dependencies"]
                .as_array()
                .unwrap()
                .iter()
                .map(|d| {
                    (
                        d["name"].as_str().unwrap().to_string(),
                        d["kind"].as_str() == Some("dev"),
                    )
                })
                .collect(),
        })
        .collect();
    (root, packages)
}

fn table(rows: &[(&str, &[&str])]) -> BTreeMap<String, BTreeSet<String>> {
    rows.iter()
        .map(|(k, v)| (k.to_string(), v.iter().map(|s| s.to_string()).collect()))
        .collect()
}

#[test]
fn each_crate_depends_only_on_the_crates_below_it() {
    let (_, packages) = workspace();
    let allowed = table(ALLOWED);
    let for_tests = table(ALLOWED_FOR_TESTS);
    let names: BTreeSet<String> = packages.iter().map(|p| p.name.clone()).collect();
    let mut problems = Vec::new();
    for p in &packages {
        let Some(own) = allowed.get(&p.name) else {
            problems.push(format!("{} is not in ALLOWED: give it a layer", p.name));
            continue;
        };
        let empty = BTreeSet::new();
        let test_only = for_tests.get(&p.name).unwrap_or(&empty);
        for (dep, dev) in &p.deps {
            if !names.contains(dep) {
                continue; // a registry crate
            }
            let ok = own.contains(dep) || (*dev && test_only.contains(dep));
            if !ok {
                let kind = if *dev { "dev-dependency" } else { "dependency" };
                problems.push(format!(
                    "{} has {dep} as a {kind}, outside its allowed set",
                    p.name
                ));
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
    // The table itself has no cycle (so Cargo's order is the documented one).
    fn reaches(from: &str, to: &str, allowed: &BTreeMap<String, BTreeSet<String>>) -> bool {
        allowed[from]
            .iter()
            .any(|d| d == to || reaches(d, to, allowed))
    }
    for name in allowed.keys() {
        assert!(!reaches(name, name, &allowed), "{name} reaches itself");
    }
}

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let name = path.file_name().unwrap().to_string_lossy().to_string();
        if path.is_dir() {
            if name != "target" && !name.starts_with('.') {
                rust_files(&path, out);
            }
        } else if name.ends_with(".rs") {
            out.push(path);
        }
    }
}

fn lines(path: &Path) -> usize {
    std::fs::read_to_string(path).unwrap().lines().count()
}

#[test]
fn no_file_is_too_long_and_no_crate_holds_most_of_the_code() {
    let (root, packages) = workspace();
    let mut per_crate = Vec::new();
    let mut long = Vec::new();
    for p in &packages {
        let mut files = Vec::new();
        rust_files(&p.dir, &mut files);
        let mut total = 0;
        for f in &files {
            let n = lines(f);
            total += n;
            if n > MAX_FILE_LINES {
                long.push(format!(
                    "{} has {n} lines",
                    f.strip_prefix(&root).unwrap().display()
                ));
            }
        }
        per_crate.push((p.name.clone(), total));
    }
    // The integration tests belong to the server package (server/Cargo.toml) but live in
    // tests/ at the root.
    let mut shared = Vec::new();
    rust_files(&root.join("tests"), &mut shared);
    for f in &shared {
        let n = lines(f);
        if n > MAX_FILE_LINES {
            long.push(format!(
                "{} has {n} lines",
                f.strip_prefix(&root).unwrap().display()
            ));
        }
        per_crate
            .iter_mut()
            .find(|(n, _)| n == "lesv-server")
            .unwrap()
            .1 += n;
    }
    assert!(
        long.is_empty(),
        "over {MAX_FILE_LINES} lines:\n{}",
        long.join("\n")
    );
    let all: usize = per_crate.iter().map(|(_, n)| n).sum();
    for (name, n) in &per_crate {
        let share = *n as f64 / all as f64;
        eprintln!("{name}: {n} lines ({:.1} %)", 100.0 * share);
        assert!(
            share <= MAX_CRATE_SHARE,
            "{name} holds {:.1} % of the {all} Rust lines (at most {:.0} %)",
            100.0 * share,
            100.0 * MAX_CRATE_SHARE
        );
    }
}
