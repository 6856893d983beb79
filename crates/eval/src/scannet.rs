//! ScanNet's semantic-segmentation protocols on the scan's own files: the vertices of
//! `SCAN_vh_clean_2.labels.ply` (its vertex property `label` is the NYU40 class id), or
//! of the ScanNet200 preprocessing's output (`label` is the ScanNet200 category id),
//! labelled by point transfer with the benchmark's class names as text prompts.
//!
//! The class sets, as the open-vocabulary 3D papers score them (OpenGaussian, Dr. Splat,
//! LESV): 19 = the ScanNet 20 benchmark without "otherfurniture"; 15 and 10 = subsets of
//! it; 200 = the ScanNet200 benchmark (`scannet200.tsv`). Points of other classes (and
//! unannotated ones) are not scored; mIoU and mAcc are means over the classes present
//! in the scan.

use std::path::Path;

use lesv_scene::{SceneError, ply};

/// A class set to score with.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ClassSet {
    Classes19,
    Classes15,
    Classes10,
    ScanNet200,
}

/// The ScanNet 20 benchmark's classes: NYU40 id and the benchmark's name.
const SCANNET20: [(u32, &str); 20] = [
    (1, "wall"),
    (2, "floor"),
    (3, "cabinet"),
    (4, "bed"),
    (5, "chair"),
    (6, "sofa"),
    (7, "table"),
    (8, "door"),
    (9, "window"),
    (10, "bookshelf"),
    (11, "picture"),
    (12, "counter"),
    (14, "desk"),
    (16, "curtain"),
    (24, "refrigerator"),
    (28, "shower curtain"),
    (33, "toilet"),
    (34, "sink"),
    (36, "bathtub"),
    (39, "otherfurniture"),
];

/// NYU40 ids of the 15- and 10-class subsets.
const SUBSET15: [u32; 15] = [1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 12, 14, 16, 33, 34];
const SUBSET10: [u32; 10] = [1, 2, 4, 5, 6, 7, 8, 9, 10, 33];

impl ClassSet {
    /// `19`, `15`, `10` or `200`.
    pub fn parse(text: &str) -> Option<ClassSet> {
        Some(match text.trim() {
            "19" => ClassSet::Classes19,
            "15" => ClassSet::Classes15,
            "10" => ClassSet::Classes10,
            "200" => ClassSet::ScanNet200,
            _ => return None,
        })
    }

    /// What the ply's `label` property holds for this set.
    pub fn label_meaning(self) -> &'static str {
        match self {
            ClassSet::ScanNet200 => "the ScanNet200 category id",
            _ => "the NYU40 class id",
        }
    }

    /// (id in the ply's `label`, class name), in the benchmark's order.
    pub fn classes(self) -> Vec<(u32, String)> {
        let of = |ids: &[u32]| {
            SCANNET20
                .iter()
                .filter(|(id, _)| ids.contains(id))
                .map(|&(id, name)| (id, name.to_string()))
                .collect()
        };
        match self {
            ClassSet::Classes19 => of(&SCANNET20[..19].iter().map(|c| c.0).collect::<Vec<_>>()),
            ClassSet::Classes15 => of(&SUBSET15),
            ClassSet::Classes10 => of(&SUBSET10),
            ClassSet::ScanNet200 => include_str!("scannet200.tsv")
                .lines()
                .filter(|l| !l.starts_with('#') && !l.trim().is_empty())
                .map(|l| {
                    let (id, name) = l.split_once('\t').expect("id<TAB>name");
                    (id.parse().expect("a numeric id"), name.to_string())
                })
                .collect(),
        }
    }
}

/// A scan's vertices of the set's classes, with their class rows (indices into
/// [`ClassSet::classes`]), and how many vertices were left out.
#[derive(Clone, Debug, PartialEq)]
pub struct ScoredVertices {
    pub points: Vec<[f32; 3]>,
    pub truth: Vec<i32>,
    pub ignored: usize,
}

/// Reads `labels_ply` and keeps the vertices whose `label` is one of `classes`' ids.
pub fn scored_vertices(
    labels_ply: &Path,
    classes: &[(u32, String)],
) -> Result<ScoredVertices, SceneError> {
    let (points, labels) = ply::read_labelled_points(labels_ply, "label")?;
    let mut out = ScoredVertices {
        points: Vec::new(),
        truth: Vec::new(),
        ignored: 0,
    };
    for (p, label) in points.into_iter().zip(labels) {
        match classes.iter().position(|(id, _)| label == *id as i64) {
            Some(row) => {
                out.points.push(p);
                out.truth.push(row as i32);
            }
            None => out.ignored += 1,
        }
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_class_sets_are_the_benchmarks() {
        let names =
            |set: ClassSet| -> Vec<String> { set.classes().into_iter().map(|(_, n)| n).collect() };
        let c19 = names(ClassSet::Classes19);
        assert_eq!(c19.len(), 19);
        assert!(!c19.contains(&"otherfurniture".to_string()));
        assert_eq!(c19[15], "shower curtain");
        let c15 = names(ClassSet::Classes15);
        assert_eq!(c15.len(), 15);
        for gone in ["picture", "refrigerator", "shower curtain", "bathtub"] {
            assert!(!c15.contains(&gone.to_string()), "{gone}");
        }
        assert_eq!(
            names(ClassSet::Classes10),
            [
                "wall",
                "floor",
                "bed",
                "chair",
                "sofa",
                "table",
                "door",
                "window",
                "bookshelf",
                "toilet"
            ]
        );
        let c200 = ClassSet::ScanNet200.classes();
        assert_eq!(c200.len(), 200);
        assert_eq!(c200[0], (1, "wall".to_string()));
        assert_eq!(c200[2], (3, "floor".to_string()));
        let mut ids: Vec<u32> = c200.iter().map(|c| c.0).collect();
        ids.dedup();
        assert_eq!(ids.len(), 200);
        assert_eq!(ClassSet::parse("15"), Some(ClassSet::Classes15));
        assert_eq!(ClassSet::parse("20"), None);
    }
}
