//! Scores as pictures: the colour ramp, and a view's heatmap with its colour scale.

/// A colour ramp for scores in [lo, hi]: dark blue -> cyan -> yellow -> red.
pub fn ramp(score: f32, lo: f32, hi: f32) -> [u8; 3] {
    let t = if hi > lo {
        ((score - lo) / (hi - lo)).clamp(0.0, 1.0)
    } else {
        1.0
    };
    const STOPS: [[f32; 3]; 4] = [
        [20.0, 30.0, 140.0],
        [0.0, 200.0, 220.0],
        [250.0, 220.0, 0.0],
        [220.0, 20.0, 20.0],
    ];
    let x = t * 3.0;
    let i = (x.floor() as usize).min(2);
    let f = x - i as f32;
    let (a, b) = (STOPS[i], STOPS[i + 1]);
    [0, 1, 2].map(|c| (a[c] + (b[c] - a[c]) * f).round() as u8)
}

/// (min, max) of the finite scores, `None` when there are none.
pub fn score_range(scores: &[f32]) -> Option<(f32, f32)> {
    let finite = scores.iter().copied().filter(|s| s.is_finite());
    let (lo, hi) = finite.fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), s| {
        (lo.min(s), hi.max(s))
    });
    (lo <= hi).then_some((lo, hi))
}

/// 3 x 5 glyphs of the characters a scale label uses, a row of 3 bits each (top first).
fn glyph(c: char) -> [u8; 5] {
    match c {
        '0' => [7, 5, 5, 5, 7],
        '1' => [2, 6, 2, 2, 7],
        '2' => [7, 1, 7, 4, 7],
        '3' => [7, 1, 7, 1, 7],
        '4' => [5, 5, 7, 1, 1],
        '5' => [7, 4, 7, 1, 7],
        '6' => [7, 4, 7, 5, 7],
        '7' => [7, 1, 1, 1, 1],
        '8' => [7, 5, 7, 5, 7],
        '9' => [7, 5, 7, 1, 7],
        '-' => [0, 0, 7, 0, 0],
        '.' => [0, 0, 0, 0, 2],
        _ => [0; 5],
    }
}

/// The heatmap of a view (`colour`: RGB, `scores`: one a pixel, NaN where nothing):
/// the view's colour, where a pixel has a score blended half and half with the score's
/// ramp colour over `range` (default [0, 1]), and on the right a colour scale from the
/// lowest score (bottom) to the highest (top), labelled with both. Returns the image's
/// width (the view's plus the scale) and its RGB pixels. Written by hand: a bar and two
/// numbers do not warrant a plotting or font crate.
pub fn heatmap(
    width: u32,
    height: u32,
    colour: &[u8],
    scores: &[f32],
    range: Option<(f32, f32)>,
) -> (u32, Vec<u8>) {
    let (w, h) = (width as usize, height as usize);
    let (lo, hi) = range.unwrap_or((0.0, 1.0));
    let scale = (h / 120).max(1); // glyph pixel size
    let label = |v: f32| format!("{v:.2}");
    let text_width = [label(lo), label(hi)]
        .iter()
        .map(|t| t.chars().count() * 4 * scale)
        .max()
        .unwrap_or(0);
    let bar = (w / 24).max(8);
    let margin = 2 * scale;
    let total = w + margin + bar + margin + text_width + margin;
    let mut out = vec![0u8; total * h * 3];
    for y in 0..h {
        for x in 0..w {
            let p = y * w + x;
            let base = [0, 1, 2].map(|c| colour[p * 3 + c]);
            let rgb = if scores[p].is_finite() {
                let heat = ramp(scores[p], lo, hi);
                [0, 1, 2].map(|c| ((base[c] as u16 + heat[c] as u16) / 2) as u8)
            } else {
                base
            };
            out[(y * total + x) * 3..][..3].copy_from_slice(&rgb);
        }
        // The bar: top = hi, bottom = lo.
        let t = if h > 1 {
            1.0 - y as f32 / (h - 1) as f32
        } else {
            1.0
        };
        let rgb = ramp(lo + t * (hi - lo), lo, hi);
        for x in w + margin..w + margin + bar {
            out[(y * total + x) * 3..][..3].copy_from_slice(&rgb);
        }
    }
    let left = w + margin + bar + margin;
    let mut text = |s: &str, top: usize| {
        for (n, c) in s.chars().enumerate() {
            for (r, bits) in glyph(c).iter().enumerate() {
                for b in 0..3 {
                    if bits >> (2 - b) & 1 == 0 {
                        continue;
                    }
                    for dy in 0..scale {
                        for dx in 0..scale {
                            let (x, y) = (left + (n * 4 + b) * scale + dx, top + r * scale + dy);
                            if x < total && y < h {
                                out[(y * total + x) * 3..][..3].fill(255);
                            }
                        }
                    }
                }
            }
        }
    };
    text(&label(hi), 0);
    text(&label(lo), h.saturating_sub(5 * scale));
    (total as u32, out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_heatmap_blends_scores_over_the_view_and_adds_a_labelled_scale() {
        // 4 x 2: a grey view, scores 0 .. 1 on the top row, nothing on the bottom row.
        let colour = vec![100u8; 4 * 2 * 3];
        let scores = [
            0.0,
            1.0 / 3.0,
            2.0 / 3.0,
            1.0,
            f32::NAN,
            f32::NAN,
            f32::NAN,
            f32::NAN,
        ];
        let (w, rgb) = heatmap(4, 2, &colour, &scores, score_range(&scores));
        assert!(w > 4 + 8, "the scale sits right of the view: {w}");
        assert_eq!(rgb.len(), w as usize * 2 * 3);
        let px = |x: usize, y: usize| [0, 1, 2].map(|c| rgb[(y * w as usize + x) * 3 + c]);
        // Top left: half grey, half the ramp's lowest (dark blue).
        assert_eq!(px(0, 0), [(100 + 20) / 2, (100 + 30) / 2, (100 + 140) / 2]);
        assert_eq!(px(3, 0), [160, 60, 60]); // (100 + 220) / 2, (100 + 20) / 2, ...
        // No score: the view as it is.
        assert_eq!(px(1, 1), [100, 100, 100]);
        // The bar: the highest score's colour on top, the lowest at the bottom.
        assert_eq!(px(4 + 2, 0), ramp(1.0, 0.0, 1.0));
        assert_eq!(px(4 + 2, 1), ramp(0.0, 0.0, 1.0));
        assert_eq!(ramp(0.5, 0.0, 1.0), [125, 210, 110]);
        assert_eq!(score_range(&[f32::NAN]), None);
    }
}
