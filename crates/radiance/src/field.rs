//! The trainable field: octree leaves with density on the grid points at their corners,
//! shared between the voxels that meet there (as SVRaster's `grid_pts`), and
//! spherical-harmonic colour per voxel; subdivision and pruning keep both consistent.
//!
//! A grid point is named by its position on the finest grid the keys allow
//! ([`MAX_LEVEL`]), so two voxels of different levels share a point exactly where their
//! corners coincide.

use glam::Vec3;
use lesv_volume::{MAX_LEVEL, RootCube, VoxelKey};
use rustc_hash::FxHashMap;

use crate::octree::LeafIndex;
use crate::render::RenderVoxel;
use crate::sh;

/// SVRaster's initial raw density (`geo_init`): empty space.
pub const DENSITY_INIT: f32 = -10.0;

#[derive(Clone, Debug, PartialEq)]
pub struct Field {
    pub root: RootCube,
    /// The leaves; voxel `n` is `keys[n]`.
    pub keys: Vec<VoxelKey>,
    /// Grid point of each voxel's corner `c` (corner order of `trilinear_weights`).
    pub corners: Vec<[u32; 8]>,
    /// Raw density per grid point.
    pub grid: Vec<f32>,
    /// The highest SH degree stored.
    pub sh_degree: usize,
    /// `sh::coefficients(sh_degree)` RGB triples per voxel, voxel-major; the first is
    /// the view-independent term (SVRaster's `sh0`).
    pub sh: Vec<[f32; 3]>,
}

/// Corner `c` of `key` on the finest grid, packed 21 bits per axis.
fn grid_point(key: VoxelKey, c: usize) -> u64 {
    let shift = MAX_LEVEL - key.level;
    let at = |v: u32, bit: usize| ((v as u64 + ((c >> bit) & 1) as u64) << shift) & 0x1f_ffff;
    (at(key.i, 2) << 42) | (at(key.j, 1) << 21) | at(key.k, 0)
}

impl Field {
    /// `keys` with every corner at `density` and every voxel grey (`sh0` 0: colour 0.5,
    /// SVRaster's `sh0_init` in colour terms), higher SH terms 0.
    pub fn new(root: RootCube, keys: Vec<VoxelKey>, sh_degree: usize, density: f32) -> Field {
        let corner_values = vec![[density; 8]; keys.len()];
        let sh = vec![[0.0; 3]; keys.len() * sh::coefficients(sh_degree.min(sh::MAX_DEGREE))];
        Field::from_corner_values(root, keys, &corner_values, sh_degree, sh)
    }

    /// Builds the shared grid from per-voxel corner values: a point several voxels
    /// share takes the mean of their values (SVRaster's `agg_voxel_into_grid_pts`).
    pub fn from_corner_values(
        root: RootCube,
        keys: Vec<VoxelKey>,
        values: &[[f32; 8]],
        sh_degree: usize,
        sh: Vec<[f32; 3]>,
    ) -> Field {
        let sh_degree = sh_degree.min(sh::MAX_DEGREE);
        debug_assert_eq!(sh.len(), keys.len() * sh::coefficients(sh_degree));
        let mut index: FxHashMap<u64, u32> = FxHashMap::default();
        let mut sums: Vec<(f32, u32)> = Vec::new();
        let corners = keys
            .iter()
            .zip(values)
            .map(|(&key, vals)| {
                std::array::from_fn(|c| {
                    let n = *index.entry(grid_point(key, c)).or_insert_with(|| {
                        sums.push((0.0, 0));
                        (sums.len() - 1) as u32
                    });
                    sums[n as usize].0 += vals[c];
                    sums[n as usize].1 += 1;
                    n
                })
            })
            .collect();
        Field {
            root,
            keys,
            corners,
            grid: sums.iter().map(|(s, n)| s / *n as f32).collect(),
            sh_degree,
            sh,
        }
    }

    pub fn len(&self) -> usize {
        self.keys.len()
    }

    pub fn is_empty(&self) -> bool {
        self.keys.is_empty()
    }

    /// The parameters' size in memory (grid points, corner links, keys, SH), bytes.
    pub fn bytes(&self) -> usize {
        self.grid.len() * 4 + self.corners.len() * 32 + self.keys.len() * 16 + self.sh.len() * 12
    }

    /// Coefficients per voxel.
    pub fn sh_per_voxel(&self) -> usize {
        sh::coefficients(self.sh_degree)
    }

    /// Voxel `n`'s SH coefficients.
    pub fn coefficients(&self, n: usize) -> &[[f32; 3]] {
        let per = self.sh_per_voxel();
        &self.sh[n * per..(n + 1) * per]
    }

    /// Voxel `n`'s corner values.
    pub fn corner_values(&self, n: usize) -> [f32; 8] {
        self.corners[n].map(|g| self.grid[g as usize])
    }

    /// What the renderer needs of every voxel; `rgb` is the view-independent colour.
    pub fn render_voxels(&self) -> Vec<RenderVoxel> {
        (0..self.len())
            .map(|n| RenderVoxel {
                centre: self.root.centre_f32(self.keys[n]),
                size: self.root.voxel_size(self.keys[n].level) as f32,
                density: self.corner_values(n),
                rgb: sh::colour(0, self.coefficients(n), Vec3::Z),
            })
            .collect()
    }

    pub fn leaf_index(&self) -> LeafIndex {
        LeafIndex::new(self.root, &self.keys)
    }

    /// Keeps the voxels where `keep` is true (SVRaster's pruning).
    pub fn retain(&mut self, keep: &[bool]) {
        let per = self.sh_per_voxel();
        let mut keys = Vec::new();
        let mut values = Vec::new();
        let mut sh = Vec::new();
        for n in (0..self.len()).filter(|&n| keep[n]) {
            keys.push(self.keys[n]);
            values.push(self.corner_values(n));
            sh.extend_from_slice(&self.sh[n * per..(n + 1) * per]);
        }
        *self = Field::from_corner_values(self.root, keys, &values, self.sh_degree, sh);
    }

    /// Splits the voxels where `split` is true into their 8 children, whose corner
    /// densities interpolate the parent's trilinearly and whose colour is the parent's
    /// (SVRaster's `subdividing`). Voxels at [`MAX_LEVEL`] stay whole.
    pub fn subdivide(&mut self, split: &[bool]) {
        let per = self.sh_per_voxel();
        let mut keys = Vec::new();
        let mut values = Vec::new();
        let mut sh = Vec::new();
        for (n, &split) in split.iter().enumerate().take(self.len()) {
            let (key, parent) = (self.keys[n], self.corner_values(n));
            let coefficients = &self.sh[n * per..(n + 1) * per];
            if !split || key.level >= MAX_LEVEL {
                keys.push(key);
                values.push(parent);
                sh.extend_from_slice(coefficients);
                continue;
            }
            for child in 0..8 {
                let (cx, cy, cz) = (child >> 2, (child >> 1) & 1, child & 1);
                let Some(child_key) = VoxelKey::new(
                    key.level + 1,
                    2 * key.i + cx as u32,
                    2 * key.j + cy as u32,
                    2 * key.k + cz as u32,
                ) else {
                    continue;
                };
                let corner_values = std::array::from_fn(|c| {
                    let q = Vec3::new(
                        (cx + ((c >> 2) & 1)) as f32,
                        (cy + ((c >> 1) & 1)) as f32,
                        (cz + (c & 1)) as f32,
                    ) * 0.5;
                    crate::render::trilinear_weights(q)
                        .iter()
                        .zip(&parent)
                        .map(|(w, v)| w * v)
                        .sum()
                });
                keys.push(child_key);
                values.push(corner_values);
                sh.extend_from_slice(coefficients);
            }
        }
        *self = Field::from_corner_values(self.root, keys, &values, self.sh_degree, sh);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::octree::uniform_leaves;
    use glam::DVec3;

    fn root() -> RootCube {
        RootCube {
            origin: DVec3::new(-1.0, 0.0, 2.0),
            root_size: 2.0,
        }
    }

    #[test]
    fn neighbours_share_the_grid_points_of_their_common_face() {
        let field = Field::new(root(), uniform_leaves(2), 1, -3.0);
        // A 4^3 grid of voxels has 5^3 corner points.
        assert_eq!(field.grid.len(), 125);
        assert_eq!(field.sh.len(), 64 * 4);
        let a = field
            .keys
            .iter()
            .position(|k| (k.i, k.j, k.k) == (1, 1, 1))
            .unwrap();
        let b = field
            .keys
            .iter()
            .position(|k| (k.i, k.j, k.k) == (2, 1, 1))
            .unwrap();
        // a's +x face (corners 4..8) is b's -x face (corners 0..4).
        assert_eq!(field.corners[a][4..], field.corners[b][..4]);
    }

    #[test]
    fn subdividing_keeps_the_density_everywhere_and_pruning_keeps_the_rest() {
        // A linear density ramp is reproduced exactly by trilinear interpolation, so
        // splitting must not change the density at any point.
        let keys = uniform_leaves(1);
        let values: Vec<[f32; 8]> = keys
            .iter()
            .map(|k| {
                std::array::from_fn(|c| {
                    let x = (k.i + ((c >> 2) & 1) as u32) as f32;
                    let z = (k.k + (c & 1) as u32) as f32;
                    2.0 * x - z
                })
            })
            .collect();
        let sh = vec![[0.1, 0.2, 0.3]; keys.len()];
        let mut field = Field::from_corner_values(root(), keys, &values, 0, sh);
        let density_at = |f: &Field, p: DVec3| {
            let n = f.leaf_index().leaf_at(p).unwrap();
            let v = f.render_voxels()[n];
            let q = ((p.as_vec3() - v.centre) / v.size) + 0.5;
            crate::render::trilinear_weights(q)
                .iter()
                .zip(&v.density)
                .map(|(w, d)| w * d)
                .sum::<f32>()
        };
        let probes: Vec<DVec3> = (0..20)
            .map(|n| {
                DVec3::new(
                    -0.95 + 0.09 * n as f64,
                    0.3 + 0.07 * n as f64,
                    3.9 - 0.09 * n as f64,
                )
            })
            .collect();
        let before: Vec<f32> = probes.iter().map(|&p| density_at(&field, p)).collect();
        let split: Vec<bool> = (0..field.len()).map(|n| n % 3 == 0).collect();
        field.subdivide(&split);
        assert_eq!(field.len(), 8 + 3 * 7);
        for (p, b) in probes.iter().zip(&before) {
            let a = density_at(&field, *p);
            assert!((a - b).abs() < 1e-5, "{p}: {b} -> {a}");
        }
        assert!(field.sh.iter().all(|c| *c == [0.1, 0.2, 0.3]));
        let keep: Vec<bool> = (0..field.len()).map(|n| field.keys[n].level == 2).collect();
        let kept_keys: Vec<VoxelKey> = field
            .keys
            .iter()
            .copied()
            .filter(|k| k.level == 2)
            .collect();
        let values_before: Vec<[f32; 8]> = (0..field.len())
            .filter(|&n| keep[n])
            .map(|n| field.corner_values(n))
            .collect();
        field.retain(&keep);
        assert_eq!(field.keys, kept_keys);
        let values_after: Vec<[f32; 8]> =
            (0..field.len()).map(|n| field.corner_values(n)).collect();
        assert_eq!(values_after, values_before);
    }
}
