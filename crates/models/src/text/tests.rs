//! Tests on the tiny tower that `scripts/setup-tools` generates (with the Python reference
//! outputs it computed with onnxruntime on the same ids).

use std::path::{Path, PathBuf};

use super::*;

/// The generated tiny tower and the runtime library next to it, or a panic that says how
/// to make them (these tests must not pass vacuously).
pub(crate) fn tiny_tower() -> (PathBuf, PathBuf) {
    let (dir, runtime) = dev_tiny_tower();
    assert!(
        dir.join(SPEC_FILE).exists() && runtime.exists(),
        "the tiny text tower or ONNX Runtime is missing ({} / {}): run scripts/setup-tools",
        dir.display(),
        runtime.display()
    );
    (dir, runtime)
}

fn load(dir: &Path) -> Result<TextTower, TextError> {
    let (_, runtime) = tiny_tower();
    TextTower::load(dir, &runtime, 64)
}

#[derive(serde::Deserialize)]
struct Reference {
    texts: Vec<String>,
    ids: Vec<Vec<i64>>,
    embeddings: Vec<Vec<f32>>,
}

fn reference(dir: &Path) -> Reference {
    serde_json::from_str(&std::fs::read_to_string(dir.join("reference.json")).unwrap()).unwrap()
}

fn unit(v: &[f32]) -> Vec<f32> {
    let n = v.iter().map(|x| x * x).sum::<f32>().sqrt();
    v.iter().map(|x| x / n).collect()
}

#[test]
fn matches_python_onnxruntime_on_the_same_ids() {
    let (dir, _) = tiny_tower();
    let tower = load(&dir).unwrap();
    let reference = reference(&dir);
    assert!(reference.texts.len() >= 10);
    for (i, text) in reference.texts.iter().enumerate() {
        assert_eq!(
            tower.token_ids(text).unwrap(),
            reference.ids[i],
            "token ids of {text:?}"
        );
    }
    let rows: Vec<super::TokenRow> = reference
        .texts
        .iter()
        .map(|t| {
            tower
                .ids_of_canonical(&canonicalize(tower.spec(), t))
                .unwrap()
        })
        .collect();
    let raw = tower.run(&rows).unwrap();
    let encoded = tower.encode(&reference.texts).unwrap();
    let dim = tower.embedding_dim();
    let mut worst = 0f32;
    for (i, want) in reference.embeddings.iter().enumerate() {
        let got = &raw[i * dim..(i + 1) * dim];
        worst = want
            .iter()
            .zip(got)
            .map(|(a, b)| (a - b).abs())
            .fold(worst, f32::max);
        let want_unit = unit(want);
        let got_unit = &encoded[i * dim..(i + 1) * dim];
        let d = want_unit
            .iter()
            .zip(got_unit)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(
            d <= 1e-4,
            "normalised embedding of {:?} differs by {d}",
            reference.texts[i]
        );
    }
    assert!(
        worst <= 1e-4,
        "raw outputs differ from Python's by up to {worst}"
    );
}

#[test]
fn canonical_variants_share_one_cache_entry() {
    let (dir, _) = tiny_tower();
    let tower = load(&dir).unwrap();
    let a = tower.encode(&["coffee mug".into()]).unwrap();
    let (hits0, _) = tower.cache().stats();
    let b = tower.encode(&["  Coffee,   MUG! ".into()]).unwrap();
    assert_eq!(a, b);
    assert_eq!(
        tower.cache().stats().0,
        hits0 + 1,
        "second form should hit the cache"
    );
    let c = tower.encode(&["coffee table".into()]).unwrap();
    assert_ne!(a, c, "different texts must encode differently");
    let norm: f32 = a.iter().map(|v| v * v).sum::<f32>().sqrt();
    assert!((norm - 1.0).abs() < 1e-5);
}

#[test]
fn rejects_unusable_texts() {
    let (dir, _) = tiny_tower();
    let tower = load(&dir).unwrap();
    for bad in ["", "   ", "?!.", &"x".repeat(MAX_TEXT_BYTES + 1)] {
        let err = tower.encode(&[bad.to_string()]).unwrap_err();
        assert!(matches!(err, TextError::InvalidInput(_)), "{bad:?}: {err}");
    }
    let many = vec!["mug".to_string(); MAX_TEXTS + 1];
    assert!(matches!(
        tower.encode(&many),
        Err(TextError::InvalidInput(_))
    ));
    // A long text is truncated to max_length, keeping the end-of-sequence token.
    let ids = tower.token_ids(&"chair ".repeat(200)).unwrap();
    assert_eq!(ids.len(), 64);
    assert_eq!(ids[63], tower.spec().eos_id.unwrap() as i64);
}

fn copy_dir(from: &Path, to: &Path) {
    std::fs::create_dir_all(to).unwrap();
    for entry in std::fs::read_dir(from).unwrap() {
        let entry = entry.unwrap();
        std::fs::copy(entry.path(), to.join(entry.file_name())).unwrap();
    }
}

fn edit_spec(dir: &Path, edit: impl FnOnce(&mut serde_json::Value)) {
    let path = dir.join(SPEC_FILE);
    let mut spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    edit(&mut spec);
    std::fs::write(&path, serde_json::to_string(&spec).unwrap()).unwrap();
}

#[test]
fn templates_average_normalised_prompts() {
    let (dir, _) = tiny_tower();
    let plain = load(&dir).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    copy_dir(&dir, tmp.path());
    edit_spec(tmp.path(), |s| {
        s["templates"] = serde_json::json!(["a photo of a {}", "the {}"])
    });
    let templated = load(tmp.path()).unwrap();
    let got = templated.encode(&["mug".into()]).unwrap();
    let parts = plain
        .encode(&["a photo of a mug".into(), "the mug".into()])
        .unwrap();
    let dim = plain.embedding_dim();
    let mean: Vec<f32> = (0..dim).map(|d| parts[d] + parts[dim + d]).collect();
    let want = unit(&mean);
    let diff = want
        .iter()
        .zip(&got)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(diff < 1e-5, "templated embedding differs by {diff}");
}

#[test]
fn model_problems_are_errors_that_name_the_fix() {
    let (dir, _) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();

    let wrong_dim = tmp.path().join("wrong-dim");
    copy_dir(&dir, &wrong_dim);
    edit_spec(&wrong_dim, |s| s["embedding_dim"] = 32.into());
    let err = load(&wrong_dim).unwrap_err().to_string();
    assert!(err.contains("[1, 64]") && err.contains("32"), "{err}");

    let wrong_output = tmp.path().join("wrong-output");
    copy_dir(&dir, &wrong_output);
    edit_spec(&wrong_output, |s| s["output"] = "text_embeds".into());
    let err = load(&wrong_output).unwrap_err().to_string();
    assert!(
        err.contains("no output \"text_embeds\"") && err.contains("pooler_output"),
        "{err}"
    );

    let unknown_key = tmp.path().join("unknown-key");
    copy_dir(&dir, &unknown_key);
    edit_spec(&unknown_key, |s| s["pooling_mode"] = "mean".into());
    let err = load(&unknown_key).unwrap_err().to_string();
    assert!(err.contains("pooling_mode"), "{err}");

    for file in [MODEL_FILE, TOKENIZER_FILE, SPEC_FILE] {
        let missing = tmp.path().join(format!("no-{file}"));
        copy_dir(&dir, &missing);
        std::fs::remove_file(missing.join(file)).unwrap();
        let err = load(&missing).unwrap_err().to_string();
        assert!(err.contains(file), "missing {file}: {err}");
    }

    let corrupt = tmp.path().join("corrupt");
    copy_dir(&dir, &corrupt);
    std::fs::write(corrupt.join(MODEL_FILE), b"not a model").unwrap();
    let err = load(&corrupt).unwrap_err().to_string();
    assert!(err.contains("cannot load"), "{err}");
}

#[test]
fn canonicalisation_follows_the_spec() {
    let (dir, _) = tiny_tower();
    let mut spec = TowerSpec::read(&dir).unwrap();
    assert_eq!(
        canonicalize(&spec, "  A Red-Car, please!  "),
        "a redcar please"
    );
    spec.lowercase = false;
    spec.strip_punctuation = false;
    assert_eq!(
        canonicalize(&spec, "  A Red-Car,\tplease! "),
        "A Red-Car, please!"
    );
}

/// The tiny tower with `edit` applied to its description, in a directory of its own.
fn edited_tower(edit: impl Fn(&mut serde_json::Value)) -> (tempfile::TempDir, TextTower) {
    let (dir, _) = tiny_tower();
    let tmp = tempfile::tempdir().unwrap();
    for file in [MODEL_FILE, TOKENIZER_FILE] {
        std::fs::copy(dir.join(file), tmp.path().join(file)).unwrap();
    }
    let mut spec: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.join(SPEC_FILE)).unwrap()).unwrap();
    edit(&mut spec);
    std::fs::write(tmp.path().join(SPEC_FILE), spec.to_string()).unwrap();
    let tower = load(tmp.path()).unwrap();
    (tmp, tower)
}

#[test]
fn padding_and_truncation_sides_and_the_mask_follow_the_description() {
    let (_, right) = edited_tower(|_| {});
    let (_, left) = edited_tower(|s| {
        s["padding_side"] = "left".into();
        s["truncation_side"] = "left".into();
    });
    let len = right.spec().max_length;
    let row =
        |t: &TextTower, text: &str| t.ids_of_canonical(&canonicalize(t.spec(), text)).unwrap();
    let (r, l) = (row(&right, "a red chair"), row(&left, "a red chair"));
    let n: usize = r.mask.iter().sum::<i64>() as usize;
    assert!(n > 2 && n < len);
    // The same tokens, at the other end; the mask covers exactly them.
    assert_eq!(&l.ids[len - n..], &r.ids[..n]);
    assert!(
        l.ids[..len - n]
            .iter()
            .all(|&i| i == right.spec().pad_id as i64)
    );
    assert_eq!(l.mask, [vec![0; len - n], vec![1; n]].concat());
    assert_eq!(r.mask, [vec![1; n], vec![0; len - n]].concat());
    // The pad id is also a real token here? The mask still marks it (positions, not ids).
    let (_, pad_is_eos) = edited_tower(|s| s["pad_id"] = 1.into());
    let p = row(&pad_is_eos, "a red chair");
    assert_eq!(p.ids[n - 1], 1, "the appended end-of-sequence");
    assert_eq!(p.mask, r.mask);
    // Too long: right truncation keeps the start, left keeps the end (eos still last).
    let long: String = (0..200).map(|i| format!("word{i} ")).collect();
    let (rl, ll) = (row(&right, &long), row(&left, &long));
    assert_eq!(
        (rl.mask.iter().sum::<i64>(), ll.mask.iter().sum::<i64>()),
        (len as i64, len as i64)
    );
    assert_ne!(rl.ids[..8], ll.ids[..8]);
    assert_eq!(rl.ids[len - 1], 1);
    assert_eq!(ll.ids[len - 1], 1);
    let tail = row(&right, "word199");
    let tail_tokens = tail.mask.iter().sum::<i64>() as usize - 1; // without the eos
    assert_eq!(
        ll.ids[len - 1 - tail_tokens..len - 1],
        tail.ids[..tail_tokens]
    );
}

#[test]
fn whitespace_is_kept_when_the_description_says_so() {
    let (_, keep) = edited_tower(|s| {
        s["collapse_whitespace"] = false.into();
        s["strip_punctuation"] = false.into();
    });
    assert_eq!(
        canonicalize(keep.spec(), "  Bear   NOSE!  "),
        "  bear   nose!  "
    );
    let (_, collapse) = edited_tower(|_| {});
    assert_eq!(
        canonicalize(collapse.spec(), "  Bear   NOSE!  "),
        "bear nose"
    );
    // Whitespace alone is still an empty text.
    assert!(keep.encode(&["   ".to_string()]).is_err());
}
