//! The monocular depth prior, after SVRaster's `DepthAnythingv2Loss`
//! (`src/utils/loss_utils.py`): a monocular model's relative inverse depth `Y` (any scale
//! and shift) is mapped onto the field's own inverse depth `X`, the mapping fitted to the
//! field's inverse median depth and held constant, and the loss is `(X - target)^2` on
//! the rendered `X = opacity / max(expected depth, near)`, where the ray is more than half
//! opaque and the target is beyond 100 units' disparity.
//!
//! SVRaster maps by the medians and mean absolute deviations over the whole image it
//! renders: `target = (Y - med Y) * dev X / dev Y + med X`. Two differences here:
//! - the deviations leave out the 10 % of values farthest from the median on each side
//!   of it: a field early in a CPU budget has floaters right in front of the cameras,
//!   whose inverse depths would otherwise set the scale. (A fitted line would not do: it
//!   follows the field's geometry where that is still wrong, even inverted, while the
//!   deviations' ratio only takes its scale, so the prior can still correct its shape);
//! - the field's side is rendered past [`NEAR_SHARE`] of the scene's extent, not from
//!   the camera, and the loss's depth is clamped there;
//! - training renders small patches, so the statistics come from a grid over each view,
//!   refreshed at every adaptation ([`Alignment::fit`]), and the medians may be each
//!   patch's own instead (`depth_prior_patchwise`): a monocular map is right about local
//!   shape far more often than about how distant regions relate.

/// The prior's near distance, as a share of the scene's extent. A view paints floaters
/// right before its own camera, seen by no other view, which early in training cover
/// whole views: the alignment renders past them (they would pass for the scene's
/// depth), and the loss clamps the depth there (their inverse depth would outweigh
/// everything else, and grow without bound as they approach the camera).
pub const NEAR_SHARE: f32 = 0.05;

use glam::Vec3;

/// Inverse depths at or below this (depth beyond 100 units) give no loss.
pub const MIN_TARGET: f32 = 0.01;

/// How a view's prior maps onto the field's inverse depth.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Alignment {
    pub x_median: f32,
    pub x_spread: f32,
    pub y_median: f32,
    pub y_spread: f32,
}

/// The median of `values` (reordered); NaN when empty.
pub fn median(values: &mut [f32]) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let mid = values.len() / 2;
    *values.select_nth_unstable_by(mid, f32::total_cmp).1
}

/// The median and the mean absolute deviation from it over the values between the 10th
/// and the 90th percentile (`values` is reordered).
pub fn median_spread(values: &mut [f32]) -> (f32, f32) {
    let centre = median(values);
    values.sort_unstable_by(f32::total_cmp);
    let cut = values.len() / 10;
    let kept = &values[cut..values.len() - cut];
    let spread = kept.iter().map(|v| (v - centre).abs()).sum::<f32>() / kept.len().max(1) as f32;
    (centre, spread)
}

impl Alignment {
    /// From pairs `(x, y)` of the field's inverse median depth and the prior at the same
    /// pixels; `None` unless there are enough of them and both sides vary.
    pub fn fit(pairs: &[(f32, f32)]) -> Option<Alignment> {
        if pairs.len() < 16 {
            return None;
        }
        let (mut xs, mut ys): (Vec<f32>, Vec<f32>) = pairs.iter().copied().unzip();
        let (x_median, x_spread) = median_spread(&mut xs);
        let (y_median, y_spread) = median_spread(&mut ys);
        let positive = |v: f32| v.is_finite() && v > 0.0;
        (positive(x_spread) && positive(y_spread) && x_median.is_finite() && y_median.is_finite())
            .then_some(Alignment {
                x_median,
                x_spread,
                y_median,
                y_spread,
            })
    }

    /// The inverse depth the prior asks for where it says `y`.
    pub fn target(&self, y: f32) -> f32 {
        self.target_around(y, self.x_median, self.y_median)
    }

    /// The same around other medians of the field's and the prior's values (a patch's).
    pub fn target_around(&self, y: f32, x_median: f32, y_median: f32) -> f32 {
        (y - y_median) * (self.x_spread / self.y_spread) + x_median
    }
}

/// How far (relative) a view's aligned prior may stray from the field's depth at a pixel
/// and still be the depth fusion takes there ([`depth_from_prior`]): wider than the
/// prior's own smooth errors after alignment (a few per cent), narrower than where a
/// monocular model is plainly wrong (a mirror, a window, a thin object missed).
pub const PRIOR_DEPTH_TOLERANCE: f32 = 0.25;

/// Fewest pixels with both a field depth and a prediction that a view's fit needs.
const MIN_FIT_PIXELS: usize = 64;

/// `x ~ a * y + b` by least squares on `pairs` `(x, y)`, refitted three times on the 80 %
/// of pairs nearest the last line: the field's floaters and the prior's wrong regions
/// are the far residuals, and must not set the line. `None` with too few pairs, a
/// degenerate fit, or a scale that is not positive (the two disagree on which is near).
pub fn fit_line_trimmed(pairs: &[(f32, f32)]) -> Option<(f64, f64)> {
    if pairs.len() < MIN_FIT_PIXELS {
        return None;
    }
    let solve = |kept: &mut dyn Iterator<Item = &(f32, f32)>| {
        let (mut n, mut sx, mut sy, mut syy, mut sxy) = (0.0f64, 0.0, 0.0, 0.0, 0.0);
        for &(x, y) in kept {
            let (x, y) = (x as f64, y as f64);
            n += 1.0;
            sx += x;
            sy += y;
            syy += y * y;
            sxy += x * y;
        }
        let det = n * syy - sy * sy;
        // det = n^2 var(y): a prior that does not vary fits no line.
        (det > 1e-9 * n * syy).then(|| {
            let a = (n * sxy - sx * sy) / det;
            (a, (sx - a * sy) / n)
        })
    };
    let mut line = solve(&mut pairs.iter())?;
    let mut residuals = vec![0f32; pairs.len()];
    for _ in 0..3 {
        let (a, b) = line;
        for (r, &(x, y)) in residuals.iter_mut().zip(pairs) {
            *r = (a * y as f64 + b - x as f64).abs() as f32;
        }
        let mut sorted = residuals.clone();
        let cut = (sorted.len() * 4 / 5).min(sorted.len() - 1);
        let limit = *sorted.select_nth_unstable_by(cut, f32::total_cmp).1;
        line = solve(
            &mut pairs
                .iter()
                .zip(&residuals)
                .filter(|(_, r)| **r <= limit)
                .map(|(p, _)| p),
        )?;
    }
    (line.0.is_finite() && line.1.is_finite() && line.0 > 0.0).then_some(line)
}

/// A view's depth for fusion from its monocular prior, sharpened where the field is
/// soft: the prior (inverse depth of unknown scale and shift, at the depth map's
/// resolution) is mapped onto the field's inverse depth `field` by [`fit_line_trimmed`],
/// and taken wherever it lies within [`PRIOR_DEPTH_TOLERANCE`] of the field's depth; the
/// field's depth is kept elsewhere, and NaN (nothing there) wherever the field has none.
///
/// Why: a field trained for a few CPU minutes has voxels of 10 cm or more on a room's
/// surfaces, so its depth is right in the large (the views agree on it) but rounds off
/// edges and flattens objects into the walls behind them, while a monocular map is sharp
/// in the small and wrong only smoothly across the view. `None` when the view cannot be
/// fitted (too few pixels with both, or the two disagree on which way is near): the
/// field's depth stands.
///
/// # Panics
/// When `field` and `prior` differ in length (resample the prior to the map first).
pub fn depth_from_prior(field: &[f32], prior: &[f32]) -> Option<Vec<f32>> {
    assert_eq!(
        field.len(),
        prior.len(),
        "depth_from_prior: maps of two sizes"
    );
    let pairs: Vec<(f32, f32)> = field
        .iter()
        .zip(prior)
        .filter(|(d, y)| d.is_finite() && **d > 0.0 && is_prediction(**y))
        .map(|(d, y)| (1.0 / d, *y))
        .collect();
    let (a, b) = fit_line_trimmed(&pairs)?;
    Some(
        field
            .iter()
            .zip(prior)
            .map(|(&d, &y)| {
                let inverse = a * y as f64 + b;
                if !(d.is_finite() && is_prediction(y) && inverse > 0.0) {
                    return d;
                }
                let sharpened = (1.0 / inverse) as f32;
                if (sharpened - d).abs() <= PRIOR_DEPTH_TOLERANCE * d {
                    sharpened
                } else {
                    d
                }
            })
            .collect(),
    )
}

/// Whether a prior value marks a prediction (0 and non-finite values mark none).
pub fn is_prediction(y: f32) -> bool {
    y.is_finite() && y > 0.0
}

/// One pixel's prior loss `(X - target)^2` with `X = (1 - T) / max(depth, near)` from the
/// ray's expected (not normalised) depth and transmittance, and its derivatives with
/// respect to them: `(loss, d/d depth, d/d T)`. `None` where the mask excludes the pixel:
/// a ray at most half opaque, a target beyond 100 units' disparity or nearer than `near`.
pub fn pixel_loss(
    depth: f32,
    transmittance: f32,
    target: f32,
    near: f32,
) -> Option<(f32, f32, f32)> {
    let opacity = 1.0 - transmittance;
    // A target nearer than the clamp is one no depth past it can meet: the alignment's
    // scale was off for this view, and the pixel says nothing.
    if opacity <= 0.5 || target <= MIN_TARGET || !target.is_finite() || target >= 1.0 / near {
        return None;
    }
    let clamped = depth.max(near);
    let x = opacity / clamped;
    let error = x - target;
    let d_x = 2.0 * error;
    let d_depth = if depth > near {
        -d_x * opacity / (clamped * clamped)
    } else {
        0.0
    };
    Some((error * error, d_depth, -d_x / clamped))
}

/// The normal prior at one pixel: `1 - n . m` between the normal `n` of the surface the
/// rendered depths `z` make at the pixel and its right and lower neighbours (camera-space
/// points `z_k * r_k`, `r_k` each pixel's ray scaled to unit depth) and the normal `m` the
/// prior's depths make there. Returns the loss and its derivatives with respect to the
/// three depths; `None` where either triangle is degenerate.
pub fn normal_loss(z: [f32; 3], rays: [Vec3; 3], prior_z: [f32; 3]) -> Option<(f32, [f32; 3])> {
    let normal = |z: [f32; 3]| {
        let p = [rays[0] * z[0], rays[1] * z[1], rays[2] * z[2]];
        let (a, b) = (p[1] - p[0], p[2] - p[0]);
        let c = a.cross(b);
        let length = c.length();
        (length > 1e-12).then_some((c / length, length, a, b))
    };
    let (m, _, _, _) = normal(prior_z)?;
    let (n, length, a, b) = normal(z)?;
    let loss = 1.0 - n.dot(m);
    // d loss / d n = -m; through the normalisation, then the cross product c = a x b.
    let g_n = -m;
    let g_c = (g_n - n * n.dot(g_n)) / length;
    let (g_a, g_b) = (b.cross(g_c), g_c.cross(a));
    let g_p = [-(g_a + g_b), g_a, g_b];
    Some((loss, std::array::from_fn(|k| g_p[k].dot(rays[k]))))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_pixel_gradient_matches_finite_differences() {
        for &(depth, t, target) in &[(2.0f32, 0.2f32, 0.7f32), (0.8, 0.05, 0.9), (3.0, 0.4, 0.1)] {
            let (_, d_depth, d_t) = pixel_loss(depth, t, target, 0.01).unwrap();
            let h = 1e-3;
            let at = |d: f32, t: f32| pixel_loss(d, t, target, 0.01).unwrap().0 as f64;
            let fd_depth = (at(depth + h, t) - at(depth - h, t)) / (2.0 * h as f64);
            let fd_t = (at(depth, t + h) - at(depth, t - h)) / (2.0 * h as f64);
            assert!(
                (fd_depth - d_depth as f64).abs() < 1e-3,
                "{fd_depth} vs {d_depth}"
            );
            assert!((fd_t - d_t as f64).abs() < 1e-3, "{fd_t} vs {d_t}");
        }
        // Masked: a mostly transparent ray, a target at infinity.
        assert!(pixel_loss(2.0, 0.6, 0.5, 0.01).is_none());
        assert!(pixel_loss(2.0, 0.1, 0.005, 0.01).is_none());
        assert!(pixel_loss(2.0, 0.1, 150.0, 0.01).is_none());
        // Nearer than the clamp: the depth gets no gradient, the opacity still does.
        let (_, d_depth, d_t) = pixel_loss(0.001, 0.1, 0.5, 0.01).unwrap();
        assert_eq!(d_depth, 0.0);
        assert!(d_t != 0.0);
    }

    #[test]
    fn the_normal_gradient_matches_finite_differences() {
        let rays = [
            Vec3::new(0.1, -0.05, -1.0),
            Vec3::new(0.12, -0.05, -1.0),
            Vec3::new(0.1, -0.07, -1.0),
        ];
        let prior = [2.0, 2.1, 1.95];
        let z = [2.3, 2.25, 2.4];
        let (loss, grad) = normal_loss(z, rays, prior).unwrap();
        assert!(loss > 0.0 && loss < 2.0);
        for k in 0..3 {
            let h = 1e-3;
            let (mut plus, mut minus) = (z, z);
            plus[k] += h;
            minus[k] -= h;
            let fd = (normal_loss(plus, rays, prior).unwrap().0 as f64
                - normal_loss(minus, rays, prior).unwrap().0 as f64)
                / (2.0 * h as f64);
            assert!(
                (fd - grad[k] as f64).abs() < 2e-3 * fd.abs().max(0.1),
                "{k}: {fd} vs {}",
                grad[k]
            );
        }
        // The same plane at another distance: no loss (normals ignore the prior's scale).
        let scaled = prior.map(|p| 1.7 * p);
        assert!(normal_loss(scaled, rays, prior).unwrap().0.abs() < 1e-5);
        // Degenerate: all three on one ray.
        assert!(normal_loss(z, [rays[0]; 3], prior).is_none());
    }

    #[test]
    fn an_affine_prior_maps_onto_the_true_inverse_depth() {
        // A prior that is 3 x the true disparity + 0.4 maps back onto the truth.
        let truth: Vec<f32> = (0..100).map(|i| 0.2 + 0.01 * i as f32).collect();
        let pairs: Vec<(f32, f32)> = truth.iter().map(|&x| (x, 3.0 * x + 0.4)).collect();
        let a = Alignment::fit(&pairs).unwrap();
        for &(x, y) in &pairs {
            assert!((a.target(y) - x).abs() < 1e-4, "{a:?}");
        }
        // A prior that does not vary, too few pixels: no alignment.
        let flat: Vec<(f32, f32)> = truth.iter().map(|&x| (x, 1.0)).collect();
        assert!(Alignment::fit(&flat).is_none());
        assert!(Alignment::fit(&pairs[..8]).is_none());
        // One in twelve pixels a floater right before the camera (inverse depth 50), and
        // most of the view one flat floor: the scale holds.
        let mut hard: Vec<(f32, f32)> = (0..240)
            .map(|i| {
                if i % 4 == 0 {
                    (0.8, 3.0 * 0.8 + 0.4)
                } else {
                    (0.5, 3.0 * 0.5 + 0.4)
                }
            })
            .collect();
        for p in hard.iter_mut().step_by(12) {
            p.0 = 50.0;
        }
        let b = Alignment::fit(&hard).unwrap();
        assert!((b.x_spread / b.y_spread - 1.0 / 3.0).abs() < 0.01, "{b:?}");
        assert!((b.target(1.9) - 0.5).abs() < 0.01, "{b:?}");
        let mut odd = [3.0, 1.0, 2.0, 100.0, 2.5];
        assert_eq!(median(&mut odd), 2.5);
    }

    #[test]
    fn a_prior_sharpens_the_field_where_they_agree_and_nowhere_else() {
        // A 40 x 30 view: a floor receding from 2 to 3.5 m up the view, a box standing
        // on it 0.6 m nearer. The field saw it soft (the box flattened 60 % of the way
        // into what is behind, everything off by a smooth ±3 %); the prior is 2 x the
        // true disparity + 0.3.
        let (w, h) = (40usize, 30usize);
        let truth: Vec<f32> = (0..w * h)
            .map(|p| {
                let (x, y) = (p % w, p / w);
                let floor = 3.5 - 1.5 * y as f32 / h as f32;
                if (12..28).contains(&x) && (8..22).contains(&y) {
                    floor - 0.6
                } else {
                    floor
                }
            })
            .collect();
        let mut field: Vec<f32> = truth
            .iter()
            .enumerate()
            .map(|(p, &t)| {
                let (x, y) = (p % w, p / w);
                let behind = 3.5 - 1.5 * y as f32 / h as f32;
                let inside = (12..28).contains(&x) && (8..22).contains(&y);
                let soft = if inside { t + 0.6 * (behind - t) } else { t };
                soft * (1.0 + 0.03 * ((p % w) as f32 / w as f32 - 0.5))
            })
            .collect();
        let mut prior: Vec<f32> = truth.iter().map(|t| 2.0 / t + 0.3).collect();
        // Where the field saw nothing, nothing is made up; where the prior has no
        // prediction, or is wildly wrong (a mirror's reflection), the field stands.
        field[0] = f32::NAN;
        prior[1] = 0.0;
        prior[2] = 2.0 / 30.0 + 0.3;
        let out = depth_from_prior(&field, &prior).unwrap();
        assert!(out[0].is_nan());
        assert_eq!((out[1], out[2]), (field[1], field[2]));
        let worst = (3..w * h)
            .map(|p| (out[p] - truth[p]).abs() / truth[p])
            .fold(0f32, f32::max);
        assert!(worst < 0.02, "worst relative error {worst}");
        let field_worst = (3..w * h)
            .map(|p| (field[p] - truth[p]).abs() / truth[p])
            .fold(0f32, f32::max);
        assert!(field_worst > 0.1, "{field_worst}");
        // A prior inverted against the field, one that does not vary, or too few
        // pixels: no fit, the field's depth stands.
        let inverted: Vec<f32> = truth.iter().map(|t| 5.0 - 2.0 / t).collect();
        assert!(depth_from_prior(&field, &inverted).is_none());
        assert!(depth_from_prior(&field, &vec![1.0; w * h]).is_none());
        assert!(depth_from_prior(&field[..40], &prior[..40]).is_none());
    }

    #[test]
    fn the_trimmed_line_ignores_a_fifth_of_outliers() {
        let mut pairs: Vec<(f32, f32)> = (0..500)
            .map(|i| {
                let y = 0.2 + 0.002 * i as f32;
                (0.5 * y + 0.1, y)
            })
            .collect();
        for p in pairs.iter_mut().step_by(6) {
            p.0 = 20.0; // floaters before the camera
        }
        let (a, b) = fit_line_trimmed(&pairs).unwrap();
        assert!((a - 0.5).abs() < 1e-4 && (b - 0.1).abs() < 1e-4, "{a} {b}");
    }
}
