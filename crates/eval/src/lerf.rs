//! LERF-OVS's protocols on its own layout: per scene, `label/<scene>/frame_XXXXX.json`
//! (labelme-style: `info` with the image's `name`, `width`, `height`; `objects`, each a
//! `category`, a `bbox` `[x1, y1, x2, y2]` and a `segmentation` polygon of `[x, y]`
//! points), one per labelled frame.
//!
//! - 2D, as LangSplat's `eval/evaluate_iou_loc.py` scores it: each category's relevancy
//!   map over the labelled view is smoothed (a 30 x 30 mean filter, blended half and
//!   half with the raw map), min-max normalised, stretched to `2x - 1` and clipped to
//!   [0, 1], thresholded at 0.4, and majority-smoothed over 7 x 7 pixels; its IoU with
//!   the category's mask (all its polygons) is averaged over every (frame, category).
//!   Localisation: a hit when a maximum of the mean-filtered relevancy lies inside one of
//!   the category's boxes; accuracy over every (frame, category).
//! - 3D, as Dr. Splat scores it: the voxels the query selects, rendered alone into the
//!   view; IoU of that mask with the category's, averaged, and Acc@25, the share of
//!   (frame, category) pairs with IoU of at least 0.25.
//!
//! The filters follow OpenCV's conventions where LangSplat uses them (`filter2D`: the
//! window's anchor at its centre, `BORDER_REFLECT_101`; `fillPoly`: a polygon's
//! integer-rounded outline and inside).

use std::path::{Path, PathBuf};

use serde::Deserialize;

/// One labelled frame.
#[derive(Clone, Debug, PartialEq)]
pub struct LabelledFrame {
    pub path: PathBuf,
    /// The image's file name (`frame_00041.jpg`).
    pub image: String,
    pub width: u32,
    pub height: u32,
    /// Each category once, in the file's order, with all its objects' polygons and boxes.
    pub categories: Vec<Category>,
}

#[derive(Clone, Debug, PartialEq)]
pub struct Category {
    pub name: String,
    pub polygons: Vec<Vec<[f64; 2]>>,
    /// `[x_min, y_min, x_max, y_max]`, pixels.
    pub boxes: Vec<[f64; 4]>,
}

#[derive(Deserialize)]
struct RawFile {
    info: RawInfo,
    objects: Vec<RawObject>,
}

#[derive(Deserialize)]
struct RawInfo {
    name: String,
    width: u32,
    height: u32,
}

#[derive(Deserialize)]
struct RawObject {
    category: String,
    bbox: serde_json::Value,
    segmentation: Vec<[f64; 2]>,
}

/// The numbers of a box however it is nested (`[x1, y1, x2, y2]` or `[[x1, y1], [x2, y2]]`).
fn flat_numbers(value: &serde_json::Value, out: &mut Vec<f64>) {
    match value {
        serde_json::Value::Number(n) => out.extend(n.as_f64()),
        serde_json::Value::Array(items) => items.iter().for_each(|v| flat_numbers(v, out)),
        _ => {}
    }
}

/// Every `frame_*.json` of a scene's label directory, in name order.
pub fn read_labels(dir: &Path) -> anyhow::Result<Vec<LabelledFrame>> {
    let mut paths: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| anyhow::anyhow!("{}: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "json")
                && p.file_name()
                    .and_then(|n| n.to_str())
                    .is_some_and(|n| n.starts_with("frame_"))
        })
        .collect();
    paths.sort();
    if paths.is_empty() {
        anyhow::bail!(
            "{} holds no frame_*.json label files (LERF-OVS's label/<scene>/ layout)",
            dir.display()
        );
    }
    paths.into_iter().map(|p| read_label_file(&p)).collect()
}

pub fn read_label_file(path: &Path) -> anyhow::Result<LabelledFrame> {
    let bad = |why: String| anyhow::anyhow!("{}: {why}", path.display());
    let text = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
    let raw: RawFile = serde_json::from_slice(&text).map_err(|e| bad(e.to_string()))?;
    if raw.info.width == 0
        || raw.info.height == 0
        || raw.info.width > 16_384
        || raw.info.height > 16_384
    {
        return Err(bad(format!(
            "image size {} x {} is not 1 to 16384 a side",
            raw.info.width, raw.info.height
        )));
    }
    let mut categories: Vec<Category> = Vec::new();
    for (n, object) in raw.objects.into_iter().enumerate() {
        let mut numbers = Vec::new();
        flat_numbers(&object.bbox, &mut numbers);
        let [x1, y1, x2, y2] = numbers[..] else {
            return Err(bad(format!("object {n}: bbox is not four numbers")));
        };
        if object.segmentation.len() < 3
            || object.segmentation.iter().flatten().any(|v| !v.is_finite())
        {
            return Err(bad(format!(
                "object {n}: segmentation is not a polygon of 3 or more points"
            )));
        }
        let bbox = [x1.min(x2), y1.min(y2), x1.max(x2), y1.max(y2)];
        match categories.iter_mut().find(|c| c.name == object.category) {
            Some(c) => {
                c.polygons.push(object.segmentation);
                c.boxes.push(bbox);
            }
            None => categories.push(Category {
                name: object.category,
                polygons: vec![object.segmentation],
                boxes: vec![bbox],
            }),
        }
    }
    Ok(LabelledFrame {
        path: path.into(),
        image: raw.info.name,
        width: raw.info.width,
        height: raw.info.height,
        categories,
    })
}

/// Pixels `(x, y)` inside `polygon` or on its outline, its vertices rounded to integers
/// (as `cv2.fillPoly` rasterises LERF's polygons), row-major.
pub fn polygon_mask(width: u32, height: u32, polygon: &[[f64; 2]]) -> Vec<bool> {
    let (w, h) = (width as usize, height as usize);
    let points: Vec<[f64; 2]> = polygon
        .iter()
        .map(|p| [p[0].round(), p[1].round()])
        .collect();
    let mut mask = vec![false; w * h];
    let n = points.len();
    for y in 0..h {
        let yf = y as f64;
        // Crossings of the row with each edge (half-open in y, so a vertex counts once).
        let mut xs: Vec<f64> = Vec::new();
        for i in 0..n {
            let ([x0, y0], [x1, y1]) = (points[i], points[(i + 1) % n]);
            if (y0 <= yf && yf < y1) || (y1 <= yf && yf < y0) {
                xs.push(x0 + (yf - y0) * (x1 - x0) / (y1 - y0));
            }
        }
        xs.sort_by(f64::total_cmp);
        for pair in xs.chunks_exact(2) {
            let a = pair[0].ceil().max(0.0) as i64;
            let b = pair[1].floor().min(w as f64 - 1.0) as i64;
            for x in a..=b {
                mask[y * w + x as usize] = true;
            }
        }
    }
    // The outline itself (fillPoly draws it too: the top and bottom rows and edges).
    for i in 0..n {
        let ([x0, y0], [x1, y1]) = (points[i], points[(i + 1) % n]);
        let steps = (x1 - x0).abs().max((y1 - y0).abs()).max(1.0) as usize;
        for s in 0..=steps {
            let t = s as f64 / steps as f64;
            let (x, y) = ((x0 + t * (x1 - x0)).round(), (y0 + t * (y1 - y0)).round());
            if x >= 0.0 && y >= 0.0 && (x as usize) < w && (y as usize) < h {
                mask[y as usize * w + x as usize] = true;
            }
        }
    }
    mask
}

/// A category's mask: the union of its polygons.
pub fn category_mask(frame: &LabelledFrame, category: &Category) -> Vec<bool> {
    let mut mask = vec![false; frame.width as usize * frame.height as usize];
    for polygon in &category.polygons {
        for (m, p) in mask
            .iter_mut()
            .zip(polygon_mask(frame.width, frame.height, polygon))
        {
            *m |= p;
        }
    }
    mask
}

/// OpenCV's `BORDER_REFLECT_101` index: `gfedcb|abcdefgh|gfedcba`.
fn reflect101(i: isize, n: usize) -> usize {
    let n = n as isize;
    if n == 1 {
        return 0;
    }
    let period = 2 * (n - 1);
    let mut i = i.rem_euclid(period);
    if i >= n {
        i = period - i;
    }
    i as usize
}

/// `cv2.filter2D` with a `size x size` box of `1 / size²` (anchor at `size / 2`), row-major.
pub fn mean_filter(values: &[f32], width: u32, height: u32, size: usize) -> Vec<f32> {
    let (w, h) = (width as usize, height as usize);
    let lo = (size / 2) as isize;
    let hi = size as isize - lo; // offsets -lo ..< hi
    // Separable: rows, then columns, in f64.
    let mut rows = vec![0f64; w * h];
    for y in 0..h {
        for x in 0..w {
            rows[y * w + x] = (-lo..hi)
                .map(|d| values[y * w + reflect101(x as isize + d, w)] as f64)
                .sum();
        }
    }
    let mut out = vec![0f32; w * h];
    let area = (size * size) as f64;
    for y in 0..h {
        for x in 0..w {
            let sum: f64 = (-lo..hi)
                .map(|d| rows[reflect101(y as isize + d, h) * w + x])
                .sum();
            out[y * w + x] = (sum / area) as f32;
        }
    }
    out
}

/// LangSplat's `smooth`: each pixel takes the majority of a window of radius 3 (ties to
/// false), the window clipped as there (`[i - 3, min(i + 4, h - 1))`, which leaves out
/// the last row and column).
pub fn majority_smooth(mask: &[bool], width: u32, height: u32) -> Vec<bool> {
    let (w, h) = (width as usize, height as usize);
    let mut out = mask.to_vec();
    for i in 0..h {
        for j in 0..w {
            let (r0, r1) = (i.saturating_sub(3), (i + 4).min(h.saturating_sub(1)));
            let (c0, c1) = (j.saturating_sub(3), (j + 4).min(w.saturating_sub(1)));
            let (mut on, mut total) = (0usize, 0usize);
            for r in r0..r1 {
                for c in c0..c1 {
                    on += mask[r * w + c] as usize;
                    total += 1;
                }
            }
            if total > 0 {
                out[i * w + j] = 2 * on > total;
            }
        }
    }
    out
}

/// Relevancy with NaN (pixels that see nothing) as 0.
fn finite(relevancy: &[f32]) -> Vec<f32> {
    relevancy
        .iter()
        .map(|&v| if v.is_finite() { v } else { 0.0 })
        .collect()
}

/// LangSplat's predicted mask of one category from its relevancy map.
pub fn langsplat_mask(relevancy: &[f32], width: u32, height: u32, threshold: f32) -> Vec<bool> {
    let raw = finite(relevancy);
    let smoothed = mean_filter(&raw, width, height, 30);
    let blended: Vec<f32> = raw
        .iter()
        .zip(&smoothed)
        .map(|(r, s)| 0.5 * (r + s))
        .collect();
    let lo = blended.iter().copied().fold(f32::INFINITY, f32::min);
    let hi = blended.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let mask: Vec<bool> = blended
        .iter()
        .map(|&v| {
            let unit = (v - lo) / (hi - lo + 1e-9);
            (2.0 * unit - 1.0).clamp(0.0, 1.0) > threshold
        })
        .collect();
    majority_smooth(&mask, width, height)
}

/// LangSplat's localisation: whether a maximum of the 30 x 30 mean-filtered relevancy
/// lies inside one of `boxes`.
pub fn localised(relevancy: &[f32], width: u32, height: u32, boxes: &[[f64; 4]]) -> bool {
    let smoothed = mean_filter(&finite(relevancy), width, height, 30);
    let best = smoothed.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    let w = width as usize;
    smoothed.iter().enumerate().any(|(p, &v)| {
        let (x, y) = ((p % w) as f64, (p / w) as f64);
        v == best
            && boxes
                .iter()
                .any(|b| x >= b[0] && x <= b[2] && y >= b[1] && y <= b[3])
    })
}

/// Intersection over union of two masks (0 when both are empty).
pub fn iou(a: &[bool], b: &[bool]) -> f64 {
    let both = a.iter().zip(b).filter(|(x, y)| **x && **y).count();
    let either = a.iter().zip(b).filter(|(x, y)| **x || **y).count();
    if either == 0 {
        0.0
    } else {
        both as f64 / either as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polygons_fill_like_fillpoly() {
        // A rectangle from (1, 1) to (3, 2), corners included: 3 x 2 pixels.
        let m = polygon_mask(5, 4, &[[1.0, 1.0], [3.0, 1.0], [3.0, 2.0], [1.0, 2.0]]);
        let on: Vec<usize> = (0..20).filter(|&p| m[p]).collect();
        assert_eq!(on, vec![6, 7, 8, 11, 12, 13]);
        // A right triangle (0,0) (4,0) (0,4): x + y <= 4 -> 15 pixels.
        let t = polygon_mask(6, 6, &[[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]]);
        for y in 0..6 {
            for x in 0..6 {
                assert_eq!(t[y * 6 + x], x + y <= 4, "{x},{y}");
            }
        }
        // Vertices are rounded; outside the image is clipped.
        let c = polygon_mask(3, 3, &[[-5.0, -5.0], [9.4, -5.0], [9.4, 9.0], [-5.0, 9.0]]);
        assert!(c.iter().all(|&v| v));
    }

    #[test]
    fn the_mean_filter_is_opencvs_box_with_reflect_101() {
        // 1-D by hand: a 4-wide row [0 1 2 3], box of 3 (offsets -1..=1), reflect 101:
        // x=0: (1 + 0 + 1)/3, x=1: (0+1+2)/3, x=2: (1+2+3)/3, x=3: (2+3+2)/3; the column
        // direction (one row) reflects onto itself: each column sum is 3 times the value.
        let out = mean_filter(&[0.0, 1.0, 2.0, 3.0], 4, 1, 3);
        let want = [2.0 / 3.0, 1.0, 2.0, 7.0 / 3.0];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-6, "{out:?}");
        }
        // An even box of 2: offsets -1..=0.
        let out = mean_filter(&[0.0, 4.0, 8.0], 3, 1, 2);
        // x=0: (v[1] + v[0]) / 2 ... each row sum is twice (rows reflect), / 4.
        let want = [(4.0 + 0.0) / 2.0, (0.0 + 4.0) / 2.0, (4.0 + 8.0) / 2.0];
        for (o, w) in out.iter().zip(want) {
            assert!((o - w).abs() < 1e-6, "{out:?}");
        }
        assert_eq!(reflect101(-1, 4), 1);
        assert_eq!(reflect101(4, 4), 2);
        assert_eq!(reflect101(-3, 4), 3);
    }

    #[test]
    fn langsplat_masks_and_localisation_by_hand() {
        // An 80 x 80 map: relevancy 1 in the square x, y in [35, 45), 0 elsewhere (away
        // from the borders, which the filter reflects).
        let (w, h) = (80u32, 80u32);
        let map: Vec<f32> = (0..6400)
            .map(|p| ((35..45).contains(&(p % 80)) && (35..45).contains(&(p / 80))) as u8 as f32)
            .collect();
        let mask = langsplat_mask(&map, w, h, 0.4);
        // Blended: 0.5 (1 + s) inside, 0.5 s outside, s <= 100 / 900 the share of a
        // window on the square: normalised, at least 0.9 inside and at most 0.1 outside,
        // so the threshold keeps the square; the majority filter then rounds its corners.
        assert!(mask[40 * 80 + 40] && mask[36 * 80 + 40]);
        assert!(!mask[35 * 80 + 35], "a corner loses its majority");
        assert!(mask.iter().enumerate().all(|(p, &m)| !m || map[p] == 1.0));
        // By hand: a 7 x 7 window needs 25 of 49. On the square's first row, 4 rows of the
        // window are in: 4 x 7 = 28 needs 7 columns, x in [38, 42) -> 4 pixels; on its
        // second row 5 rows: 5 x 5 = 25 -> x in [36, 44), 8; third row 6 rows: 6 x 5 = 30,
        // 6 x 4 = 24 -> 8; the middle four rows keep all 10. Symmetric below:
        // 4 + 8 + 8 + 4 x 10 + 8 + 8 + 4 = 80.
        assert_eq!(mask.iter().filter(|&&m| m).count(), 80);
        // The mean-filtered map is flat at its maximum wherever a window holds the whole
        // square (x, y in [30, 50]): inside a box around the square, not elsewhere.
        assert!(localised(&map, w, h, &[[28.0, 28.0, 52.0, 52.0]]));
        assert!(!localised(&map, w, h, &[[60.0, 60.0, 79.0, 79.0]]));
        // IoU by hand.
        let a = [true, true, false, false];
        let b = [true, false, true, false];
        assert!((iou(&a, &b) - 1.0 / 3.0).abs() < 1e-12);
        assert_eq!(iou(&[false; 4], &[false; 4]), 0.0);
    }

    #[test]
    fn label_files_read_lerfs_layout_and_refuse_broken_ones() {
        let dir = tempfile::tempdir().unwrap();
        let good = serde_json::json!({
            "info": {"name": "frame_00007.jpg", "width": 8, "height": 6},
            "objects": [
                {"category": "mug", "bbox": [1, 1, 3, 3], "segmentation": [[1, 1], [3, 1], [3, 3], [1, 3]]},
                {"category": "mug", "bbox": [[5, 2], [6, 4]], "segmentation": [[5, 2], [6, 2], [6, 4]]},
                {"category": "plate", "bbox": [0, 0, 7, 5], "segmentation": [[0, 0], [7, 0], [7, 5]]}
            ]
        });
        std::fs::write(dir.path().join("frame_00007.json"), good.to_string()).unwrap();
        let frames = read_labels(dir.path()).unwrap();
        assert_eq!(frames.len(), 1);
        let f = &frames[0];
        assert_eq!(
            (f.image.as_str(), f.width, f.height),
            ("frame_00007.jpg", 8, 6)
        );
        assert_eq!(f.categories.len(), 2);
        assert_eq!(
            f.categories[0].boxes,
            vec![[1.0, 1.0, 3.0, 3.0], [5.0, 2.0, 6.0, 4.0]]
        );
        let mug = category_mask(f, &f.categories[0]);
        // The square: 3 x 3. The triangle (5,2) (6,2) (6,4): row 2 x 5..=6, row 3 x 6
        // (its slanted edge crosses at 5.5), row 4 x 6: 4.
        assert_eq!(mug.iter().filter(|&&m| m).count(), 9 + 4);
        std::fs::write(
            dir.path().join("frame_00008.json"),
            r#"{"info": {"name": "x", "width": 8, "height": 6}, "objects": [{"category": "a", "bbox": [1, 2], "segmentation": [[0,0],[1,0],[1,1]]}]}"#,
        )
        .unwrap();
        let err = read_labels(dir.path()).unwrap_err().to_string();
        assert!(
            err.contains("frame_00008.json") && err.contains("bbox"),
            "{err}"
        );
        let empty = tempfile::tempdir().unwrap();
        assert!(
            read_labels(empty.path())
                .unwrap_err()
                .to_string()
                .contains("no frame_")
        );
    }
}
