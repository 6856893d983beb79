//! Multi-level TSDF fusion (README.md, "Formats", **Fusion** step 2): the finest level's holes and
//! low-confidence corners are filled from the next coarser level, coarsest first.
//!
//! At every corner of the finer level:
//! `tau = quantile(W_fine[valid], tau_q)`; `alpha = 0` where fine is NaN, `1` where
//! coarse is NaN, else `sigmoid((W_fine - tau) / (tau * T))`;
//! `phi = alpha * phi_fine + (1 - alpha) * phi_coarse` (NaN where both are).
//! `phi_coarse` is the coarser (already blended) field interpolated trilinearly at the
//! fine corner; it is NaN when a corner it needs is NaN. The finer level's domain is its
//! own corners plus every fine corner inside a coarse cell that holds a surface, which is
//! how holes of the fine level get filled.

use rayon::prelude::*;

use super::bricks::{BrickMap, BrickReader};
use super::tsdf::{Corner, TsdfGrid};

/// The blended value at one corner; see the module documentation for the rules.
pub fn blend_value(
    phi_fine: f32,
    weight_fine: f32,
    phi_coarse: f32,
    tau: f32,
    temperature: f32,
) -> f32 {
    if phi_fine.is_nan() {
        return phi_coarse; // alpha = 0 (NaN too when the coarse one is)
    }
    if phi_coarse.is_nan() {
        return phi_fine; // alpha = 1
    }
    let alpha = 1.0 / (1.0 + (-(weight_fine - tau) / (tau * temperature)).exp());
    alpha * phi_fine + (1.0 - alpha) * phi_coarse
}

/// The `q` quantile (0..=1) of `values` by the nearest-rank rule; NaN when empty.
pub fn quantile(values: &mut [f32], q: f64) -> f32 {
    if values.is_empty() {
        return f32::NAN;
    }
    let rank = ((q.clamp(0.0, 1.0) * (values.len() - 1) as f64).round()) as usize;
    *values.select_nth_unstable_by(rank, f32::total_cmp).1
}

/// A scalar field at the corners of one level (the blended TSDF); NaN where unknown.
pub struct Field {
    pub voxel_size: f64,
    values: BrickMap<f32>,
}

impl Field {
    /// From `corners` in Morton order (as [`TsdfGrid::corners`] and the blend's domain
    /// are) with `value(i)` at `corners[i]`.
    pub fn from_sorted(
        voxel_size: f64,
        corners: &[Corner],
        value: impl Fn(usize) -> f32 + Sync,
    ) -> Field {
        Field {
            voxel_size,
            values: BrickMap::from_grouped(corners, f32::NAN, value),
        }
    }

    /// From corner/value pairs in any order (tests and small fields).
    pub fn from_pairs(voxel_size: f64, pairs: impl IntoIterator<Item = (Corner, f32)>) -> Field {
        let mut values = BrickMap::new(f32::NAN);
        for (c, v) in pairs {
            values.insert(c, v);
        }
        Field { voxel_size, values }
    }

    /// The value at corner `c`: NaN when unknown.
    pub fn get(&self, c: Corner) -> f32 {
        self.values.get(c)
    }

    /// A reader for many nearby lookups (one parallel task's), through a cache of bricks.
    pub fn reader(&self) -> FieldReader<'_> {
        FieldReader {
            voxel_size: self.voxel_size,
            values: self.values.reader(),
        }
    }

    #[cfg(test)]
    fn at_finer_corner(&self, c: Corner) -> f32 {
        self.reader().at_finer_corner(c)
    }

    /// Cells (by min corner) whose 8 corners are all known and not all of one sign.
    pub fn surface_cells(&self) -> Vec<Corner> {
        self.values.par_filter_map(|c, v, near| {
            let (mut neg, mut pos) = (v < 0.0, v >= 0.0);
            for d in 1..8 {
                let w = near.get([c[0] + (d & 1), c[1] + ((d >> 1) & 1), c[2] + ((d >> 2) & 1)]);
                if w.is_nan() {
                    return None;
                }
                neg |= w < 0.0;
                pos |= w >= 0.0;
            }
            (neg && pos).then_some(c)
        })
    }
}

/// [`Field`] lookups through a [`BrickReader`](super::bricks::BrickReader).
pub struct FieldReader<'a> {
    pub(crate) voxel_size: f64,
    values: BrickReader<'a, f32>,
}

impl FieldReader<'_> {
    /// [`Field::get`].
    #[inline]
    pub fn get(&mut self, c: Corner) -> f32 {
        self.values.get(c)
    }

    /// The field at fine-level corner `c`, where this field is one level coarser: the
    /// trilinear interpolation of the coarse corners around `c / 2`, NaN when a corner
    /// with non-zero weight is missing or NaN.
    fn at_finer_corner(&mut self, c: Corner) -> f32 {
        let base = [c[0].div_euclid(2), c[1].div_euclid(2), c[2].div_euclid(2)];
        let odd = [
            c[0].rem_euclid(2) == 1,
            c[1].rem_euclid(2) == 1,
            c[2].rem_euclid(2) == 1,
        ];
        let mut sum = 0f32;
        for d in 0..8 {
            let step = [d & 1, (d >> 1) & 1, (d >> 2) & 1];
            // On an even axis only the lower corner counts; on an odd one both, half each.
            if (0..3).any(|a| step[a] == 1 && !odd[a]) {
                continue;
            }
            let w: f32 = (0..3).map(|a| if odd[a] { 0.5 } else { 1.0 }).product();
            let v = self.get([base[0] + step[0], base[1] + step[1], base[2] + step[2]]);
            if v.is_nan() {
                return f32::NAN;
            }
            sum += w * v;
        }
        sum
    }
}

/// The field of one level on its own: phi where observed, NaN elsewhere.
pub fn single_level(grid: &TsdfGrid) -> Field {
    Field::from_sorted(grid.voxel_size, grid.corners(), |i| grid.at(i).0)
}

/// `tau` of one fine level: the `tau_q` quantile of its observed corners' weights.
pub fn level_tau(grid: &TsdfGrid, tau_q: f64) -> f32 {
    let mut weights: Vec<f32> = grid
        .weights()
        .iter()
        .copied()
        .filter(|&w| w > 0.0)
        .collect();
    quantile(&mut weights, tau_q).max(1e-6)
}

/// How many corners of a level have each weight. Weights count the views that saw a
/// corner (whole numbers), so counts give the exact quantile of corners that were never
/// in memory together (a scene fused tile by tile).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct WeightHistogram {
    counts: Vec<u64>,
}

impl WeightHistogram {
    /// Counts an observed corner's weight (0 = unobserved: not counted).
    pub fn add(&mut self, weight: f32) {
        if weight > 0.0 {
            let w = weight.round() as usize;
            if self.counts.len() <= w {
                self.counts.resize(w + 1, 0);
            }
            self.counts[w] += 1;
        }
    }

    /// [`quantile`] of the counted weights, as [`level_tau`] takes it.
    pub fn tau(&self, tau_q: f64) -> f32 {
        let total: u64 = self.counts.iter().sum();
        if total == 0 {
            return 1e-6; // as quantile: NaN, floored
        }
        let rank = (tau_q.clamp(0.0, 1.0) * (total - 1) as f64).round() as u64;
        let mut seen = 0;
        for (w, &n) in self.counts.iter().enumerate() {
            seen += n;
            if seen > rank {
                return (w as f32).max(1e-6);
            }
        }
        unreachable!("rank < total")
    }
}

/// Blends `levels` (finest first, each twice the previous cell size) into one field at
/// the finest level.
pub fn blend_levels(levels: &[TsdfGrid], tau_q: f64, temperature: f64) -> Field {
    let taus: Vec<f32> = levels[..levels.len().saturating_sub(1)]
        .iter()
        .map(|l| level_tau(l, tau_q))
        .collect();
    blend_levels_with(levels, &taus, temperature)
}

/// [`blend_levels`] with each fine level's `tau` given (`taus[i]` for `levels[i]`).
pub fn blend_levels_with(levels: &[TsdfGrid], taus: &[f32], temperature: f64) -> Field {
    let coarsest = levels.last().expect("at least one level");
    let mut field = single_level(coarsest);
    let temperature = temperature as f32;
    for (l, fine) in levels.iter().enumerate().rev().skip(1) {
        let tau = taus[l];
        // Domain: the fine corners, plus the 3^3 fine corners of each coarse surface cell.
        let bases: Vec<Corner> = field
            .surface_cells()
            .into_iter()
            .map(|c| [c[0] * 2, c[1] * 2, c[2] * 2])
            .collect();
        let filled = super::tsdf::corner_blocks(&bases, 3);
        drop(bases);
        // The fine corners first, each blended with the coarse field there ...
        let values: Vec<f32> = fine
            .corners()
            .par_iter()
            .enumerate()
            .map_init(
                || field.reader(),
                |coarse, (i, &c)| {
                    let (phi, weight) = fine.at(i);
                    let phi_coarse = coarse.at_finer_corner(c);
                    blend_value(phi, weight, phi_coarse, tau, temperature)
                },
            )
            .collect();
        let mut blended = Field::from_sorted(fine.voxel_size, fine.corners(), |i| values[i]);
        drop(values);
        // ... then the filled corners still without a value: the coarse field there,
        // which is the blend where the fine phi is NaN. (Merging the two corner lists
        // into one sorted domain first was a serial walk that took a third of the
        // blend.)
        let fills: Vec<(Corner, f32)> = filled
            .par_iter()
            .map_init(
                || (field.reader(), blended.reader()),
                |(coarse, so_far), &c| {
                    if !so_far.get(c).is_nan() {
                        return None;
                    }
                    Some((c, coarse.at_finer_corner(c))).filter(|(_, v)| !v.is_nan())
                },
            )
            .flatten_iter()
            .collect();
        drop(filled);
        for (c, v) in fills {
            blended.values.insert(c, v);
        }
        field = blended;
    }
    field
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blend_follows_the_nan_rules_and_the_sigmoid() {
        // Fine NaN: alpha 0, the coarse value (or NaN).
        assert_eq!(blend_value(f32::NAN, 0.0, 0.25, 4.0, 0.5), 0.25);
        assert!(blend_value(f32::NAN, 0.0, f32::NAN, 4.0, 0.5).is_nan());
        // Coarse NaN: alpha 1, the fine value whatever its weight.
        assert_eq!(blend_value(-0.5, 0.1, f32::NAN, 4.0, 0.5), -0.5);
        // W = tau: alpha = 0.5, the mean.
        assert!((blend_value(0.8, 4.0, 0.2, 4.0, 0.5) - 0.5).abs() < 1e-6);
        // W = 6, tau = 4, T = 0.5: alpha = sigmoid((6 - 4) / 2) = sigmoid(1) = 0.731059.
        let alpha = 0.731_058_6f32;
        let want = alpha - (1.0 - alpha); // phi_fine 1, phi_coarse -1
        assert!((blend_value(1.0, 6.0, -1.0, 4.0, 0.5) - want).abs() < 1e-5);
        // W = 2: sigmoid(-1) = 0.268941.
        let alpha = 0.268_941_4f32;
        assert!((blend_value(1.0, 2.0, 0.0, 4.0, 0.5) - alpha).abs() < 1e-5);
        // A low temperature makes it a step at tau.
        assert!((blend_value(1.0, 4.4, 0.0, 4.0, 0.01) - 1.0).abs() < 1e-4);
        assert!(blend_value(1.0, 3.6, 0.0, 4.0, 0.01).abs() < 1e-4);
    }

    #[test]
    fn quantile_is_nearest_rank() {
        let mut v = vec![5.0, 1.0, 4.0, 2.0, 3.0];
        assert_eq!(quantile(&mut v, 0.0), 1.0);
        assert_eq!(quantile(&mut v, 0.5), 3.0);
        assert_eq!(quantile(&mut v, 1.0), 5.0);
        assert_eq!(quantile(&mut v, 0.3), 2.0); // rank round(0.3 * 4) = 1
        assert!(quantile(&mut [], 0.5).is_nan());
    }

    fn field(values: &[(Corner, f32)]) -> Field {
        Field::from_pairs(2.0, values.iter().copied())
    }

    #[test]
    fn coarse_values_interpolate_at_fine_corners() {
        let mut values = Vec::new();
        for d in 0..8 {
            let c = [d & 1, (d >> 1) & 1, (d >> 2) & 1];
            values.push((c, c[0] as f32 + 2.0 * c[1] as f32 + 4.0 * c[2] as f32)); // linear
        }
        let coarse = field(&values);
        // Fine corner (2, 2, 2) is coarse corner (1, 1, 1) exactly.
        assert_eq!(coarse.at_finer_corner([2, 2, 2]), 7.0);
        // (1, 0, 0): halfway along x.
        assert_eq!(coarse.at_finer_corner([1, 0, 0]), 0.5);
        // (1, 1, 1): the cell centre, the mean of all eight.
        assert_eq!(coarse.at_finer_corner([1, 1, 1]), 3.5);
        // A needed corner missing -> NaN; an unneeded one does not matter.
        let partial = field(&values[..7]);
        assert!(partial.at_finer_corner([1, 1, 1]).is_nan());
        assert_eq!(partial.at_finer_corner([0, 0, 0]), 0.0);
        assert_eq!(
            coarse.surface_cells(),
            Vec::<Corner>::new(),
            "all >= 0: no surface"
        );
        let mut signed = values.clone();
        signed[0].1 = -1.0;
        assert_eq!(field(&signed).surface_cells(), vec![[0, 0, 0]]);
    }

    #[test]
    fn a_hole_in_the_fine_level_is_filled_from_the_coarse_one() {
        use glam::DVec3;
        // Two levels over a plane z = 0.5 seen from above, the fine one missing a patch.
        let frame =
            lesv_scene::Frame::looking_down_for_tests(DVec3::new(0.5, 0.5, 3.0), 64, 64, 40.0);
        let plane = |skip: bool| {
            let mut data = vec![2.5f32; 64 * 64];
            if skip {
                for r in 24..40 {
                    for c in 24..40 {
                        data[r * 64 + c] = f32::NAN;
                    }
                }
            }
            lesv_scene::DepthMap {
                width: 64,
                height: 64,
                data,
            }
        };
        let mut fine = TsdfGrid::new(DVec3::ZERO, 0.05, 0.15);
        let mut coarse = TsdfGrid::new(DVec3::ZERO, 0.1, 0.3);
        fine.allocate(&frame, &plane(true));
        fine.integrate(&frame, &plane(true));
        coarse.allocate(&frame, &plane(false));
        coarse.integrate(&frame, &plane(false));
        let alone = single_level(&fine);
        let blended = blend_levels(&[fine, coarse], 0.3, 0.5);
        // The corner at the centre of the hole, just below the plane: (0.5, 0.5, 0.45).
        // Coarse phi there interpolates -1/3 (z = 0.4) and 0 (z = 0.5): -1/6.
        let centre = [10, 10, 9];
        assert!(alone.get(centre).is_nan());
        let v = blended.get(centre);
        assert!((v + 1.0 / 6.0).abs() < 1e-4, "filled value {v}");
        assert!(blended.surface_cells().len() > alone.surface_cells().len());
    }

    #[test]
    fn the_blend_is_its_definition_at_every_corner_of_its_domain() {
        use glam::DVec3;
        // Three levels of a tilted, bumpy surface seen from two views, the fine level
        // with a hole: the fine corners, the filled ones and the corners beyond both.
        let frames = [
            lesv_scene::Frame::looking_down_for_tests(DVec3::new(0.5, 0.5, 3.0), 64, 64, 40.0),
            lesv_scene::Frame::looking_down_for_tests(DVec3::new(0.8, 0.3, 2.6), 64, 64, 45.0),
        ];
        let depth = |hole: bool| lesv_scene::DepthMap {
            width: 64,
            height: 64,
            data: (0..64 * 64)
                .map(|i| {
                    let (r, c) = (i / 64, i % 64);
                    if hole && (20..36).contains(&r) && (18..40).contains(&c) {
                        f32::NAN
                    } else {
                        2.4 + 0.004 * c as f32 + 0.03 * ((r as f32) * 0.4).sin()
                    }
                })
                .collect(),
        };
        let mut levels: Vec<TsdfGrid> = [(0.04, true), (0.08, false), (0.16, false)]
            .iter()
            .map(|&(size, hole)| {
                let mut grid = TsdfGrid::new(DVec3::ZERO, size, 3.0 * size);
                for f in &frames {
                    grid.allocate(f, &depth(hole));
                }
                for f in &frames {
                    grid.integrate(f, &depth(hole));
                }
                grid
            })
            .collect();
        let taus = [1.3f32, 1.7];
        let blended = blend_levels_with(&levels, &taus, 0.5);
        // The definition, one level at a time from the coarsest, with plain lookups.
        let mut coarse = single_level(levels.last().unwrap());
        for l in (0..levels.len() - 1).rev() {
            let fine = &levels[l];
            let mut domain: Vec<Corner> = fine.corners().to_vec();
            for cell in coarse.surface_cells() {
                for d in 0..27 {
                    domain.push([
                        cell[0] * 2 + d % 3,
                        cell[1] * 2 + d / 3 % 3,
                        cell[2] * 2 + d / 9,
                    ]);
                }
            }
            crate::tsdf::sort_dedup_corners(&mut domain);
            let want = Field::from_pairs(
                fine.voxel_size,
                domain.iter().map(|&c| {
                    let (phi, weight) = fine.get(c);
                    (
                        c,
                        blend_value(phi, weight, coarse.at_finer_corner(c), taus[l], 0.5),
                    )
                }),
            );
            coarse = want;
        }
        levels.clear();
        let got: Vec<(Corner, u32)> = sorted(blended.values.iter());
        let want: Vec<(Corner, u32)> = sorted(coarse.values.iter());
        assert!(want.len() > 1000, "{} corners", want.len());
        assert_eq!(got, want);
    }

    fn sorted(entries: impl Iterator<Item = (Corner, f32)>) -> Vec<(Corner, u32)> {
        let mut out: Vec<(Corner, u32)> = entries.map(|(c, v)| (c, v.to_bits())).collect();
        out.sort();
        out
    }
}
