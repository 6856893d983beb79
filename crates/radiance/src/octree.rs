//! The leaves of an octree along a ray, in ray order, without testing every voxel.
//!
//! SVRaster sorts each view's voxels once, by Morton order mirrored to the ray
//! direction's octant, and rasterises them per tile. A CPU trainer samples rays from all
//! views at random, so here each ray walks the octree instead: from the point where it
//! enters a leaf, the leaf containing it is found by looking the point up from the finest
//! level to the coarsest (a hash lookup each), its chord is taken, and the walk resumes
//! where the ray leaves it. Leaves are disjoint, so this visits exactly the leaves the
//! ray crosses, front to back; where no leaf holds the point (space the octree leaves
//! empty), the walk steps over one finest cell.

use glam::DVec3;
use lesv_volume::{RootCube, VoxelKey};
use rustc_hash::{FxHashMap, FxHashSet};

use crate::render::{Hit, Ray, RenderVoxel, ray_box};

/// Leaves by key, for point location, and the cells above them, to skip empty space.
pub struct LeafIndex {
    root: RootCube,
    leaves: FxHashMap<u64, usize>,
    /// Every proper ancestor of a leaf: a cell neither leaf nor ancestor is empty.
    ancestors: FxHashSet<u64>,
    /// The finest level present.
    finest: u32,
}

/// Nudge past a leaf's exit face, in units of the finest voxel edge: far below any voxel,
/// far above f32 rounding of distances of a few metres.
const NUDGE: f64 = 1e-4;

/// A cell's hash key: level and coordinates packed (cheaper than the volume's Morton
/// key, and only this index sees it).
#[inline]
fn pack(level: u32, i: u32, j: u32, k: u32) -> u64 {
    ((level as u64) << 57) | ((i as u64) << 38) | ((j as u64) << 19) | k as u64
}

/// What holds a point.
enum Cell {
    /// Leaf `n`, of this level.
    Leaf(usize, u32),
    /// No leaf: the largest empty cell around the point, at this level.
    Empty(VoxelKey),
    /// Outside the root cube.
    Outside,
}

impl LeafIndex {
    /// Indexes `keys` (the leaves of `root`'s octree; voxel `n` of a field is `keys[n]`).
    pub fn new(root: RootCube, keys: &[VoxelKey]) -> LeafIndex {
        let leaves = keys
            .iter()
            .enumerate()
            .map(|(n, k)| (pack(k.level, k.i, k.j, k.k), n))
            .collect();
        let mut ancestors = FxHashSet::default();
        for k in keys {
            for up in 1..=k.level {
                if !ancestors.insert(pack(k.level - up, k.i >> up, k.j >> up, k.k >> up)) {
                    break; // the rest are in already
                }
            }
        }
        LeafIndex {
            root,
            leaves,
            ancestors,
            finest: keys.iter().map(|k| k.level).max().unwrap_or(0),
        }
    }

    /// The leaf containing `point`, if any.
    pub fn leaf_at(&self, point: DVec3) -> Option<usize> {
        match self.cell_at(point, None) {
            Cell::Leaf(n, _) => Some(n),
            _ => None,
        }
    }

    /// What holds `point`: `level` (a walk's previous leaf's; neighbours mostly share a
    /// level) is tried first, then the octree is descended from the root, which also
    /// finds the largest empty cell when no leaf holds the point. Leaves are disjoint,
    /// so the order of the lookups changes nothing but their number.
    #[inline]
    fn cell_at(&self, point: DVec3, level: Option<u32>) -> Cell {
        let Some(finest) = self.root.locate(point, self.finest) else {
            return Cell::Outside;
        };
        let at = |l: u32| {
            let up = self.finest - l;
            (finest.i >> up, finest.j >> up, finest.k >> up)
        };
        if let Some(l) = level.filter(|&l| l <= self.finest) {
            let (i, j, k) = at(l);
            if let Some(&n) = self.leaves.get(&pack(l, i, j, k)) {
                return Cell::Leaf(n, l);
            }
        }
        for l in 0..=self.finest {
            let (i, j, k) = at(l);
            let key = pack(l, i, j, k);
            if let Some(&n) = self.leaves.get(&key) {
                return Cell::Leaf(n, l);
            }
            if !self.ancestors.contains(&key) {
                return Cell::Empty(VoxelKey { level: l, i, j, k });
            }
        }
        Cell::Empty(finest)
    }

    /// The leaves `ray` crosses inside the root cube, front to back, as [`Hit`]s on
    /// `voxels` (the field whose voxel `n` is the index's leaf `n`).
    pub fn hits(&self, voxels: &[RenderVoxel], ray: &Ray) -> Vec<Hit> {
        self.hits_until(voxels, ray, |_| false)
    }

    /// [`hits`](Self::hits) up to the first prefix for which `enough` is true (a caller
    /// that needs only the nearest leaves stops the walk there).
    pub fn hits_until(
        &self,
        voxels: &[RenderVoxel],
        ray: &Ray,
        mut enough: impl FnMut(&[Hit]) -> bool,
    ) -> Vec<Hit> {
        let mut out = Vec::new();
        let size = self.root.root_size as f32;
        let centre = (self.root.origin + 0.5 * self.root.root_size).as_vec3();
        let Some((enter, exit)) = ray_box(ray, centre, size) else {
            return out;
        };
        let finest = self.root.voxel_size(self.finest);
        let (origin, dir) = (ray.origin.as_dvec3(), ray.dir.as_dvec3());
        let mut t = enter as f64;
        let mut level = None;
        while t < exit as f64 {
            let probe = origin + (t + NUDGE * finest) * dir;
            match self.cell_at(probe, level) {
                Cell::Leaf(n, found) => {
                    level = Some(found);
                    let voxel = &voxels[n];
                    match ray_box(ray, voxel.centre, voxel.size) {
                        Some((a, b)) if (b as f64) > t => {
                            out.push(Hit { voxel: n, a, b });
                            t = b as f64;
                            if enough(&out) {
                                break;
                            }
                        }
                        // Grazing an edge within rounding: step over it.
                        _ => t += NUDGE * finest * 10.0,
                    }
                }
                Cell::Empty(key) => {
                    // Leave the empty cell.
                    let c = self.root.centre(key).as_vec3();
                    let edge = self.root.voxel_size(key.level) as f32;
                    t = ray_box(ray, c, edge)
                        .map_or(t + finest, |(_, b)| (b as f64).max(t + NUDGE * finest));
                }
                Cell::Outside => t += finest,
            }
        }
        out
    }
}

/// The render voxels of `keys` with the given densities and colours.
pub fn voxels_of(
    root: &RootCube,
    keys: &[VoxelKey],
    density: f32,
    rgb: [f32; 3],
) -> Vec<RenderVoxel> {
    keys.iter()
        .map(|&k| RenderVoxel {
            centre: root.centre_f32(k),
            size: root.voxel_size(k.level) as f32,
            density: [density; 8],
            rgb,
        })
        .collect()
}

/// Every leaf of a `level`-deep uniform subdivision of a root cube.
pub fn uniform_leaves(level: u32) -> Vec<VoxelKey> {
    let n = 1u32 << level;
    let mut keys = Vec::with_capacity((n * n * n) as usize);
    for i in 0..n {
        for j in 0..n {
            for k in 0..n {
                keys.push(VoxelKey::new(level, i, j, k).expect("inside the grid"));
            }
        }
    }
    keys
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::hits as brute_force_hits;
    use glam::Vec3;
    use rand::{Rng, SeedableRng};

    /// A mixed-level partition of the root: level 2 everywhere, with some cells split to
    /// level 3 and one of those to level 4, and one level-2 cell removed (a hole).
    fn partition() -> Vec<VoxelKey> {
        let mut keys = Vec::new();
        for key in uniform_leaves(2) {
            let split = (key.i + 2 * key.j + key.k) % 3 == 0;
            if key.i == 1 && key.j == 2 && key.k == 0 {
                continue; // the hole
            }
            if !split {
                keys.push(key);
                continue;
            }
            for c in 0..8 {
                let child = VoxelKey::new(
                    3,
                    2 * key.i + (c >> 2),
                    2 * key.j + ((c >> 1) & 1),
                    2 * key.k + (c & 1),
                )
                .unwrap();
                if c == 5 {
                    for g in 0..8 {
                        keys.push(
                            VoxelKey::new(
                                4,
                                2 * child.i + (g >> 2),
                                2 * child.j + ((g >> 1) & 1),
                                2 * child.k + (g & 1),
                            )
                            .unwrap(),
                        );
                    }
                } else {
                    keys.push(child);
                }
            }
        }
        keys
    }

    #[test]
    fn the_walk_visits_exactly_the_leaves_a_ray_crosses_in_order() {
        let root = RootCube {
            origin: DVec3::new(-1.0, -2.0, 0.5),
            root_size: 2.0,
        };
        let keys = partition();
        let voxels = voxels_of(&root, &keys, 0.0, [0.5; 3]);
        let index = LeafIndex::new(root, &keys);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        let mut crossed = 0;
        for _ in 0..500 {
            // From outside or inside the root, towards a point inside it.
            let from = Vec3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-4.0..2.0),
                rng.random_range(-1.5..4.0),
            );
            let to = Vec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-2.0..0.0),
                rng.random_range(0.5..2.5),
            );
            let ray = Ray {
                origin: from,
                dir: (to - from).normalize(),
                depth_scale: 1.0,
            };
            let walked: Vec<usize> = index
                .hits(&voxels, &ray)
                .iter()
                .filter(|h| h.b - h.a > 1e-5)
                .map(|h| h.voxel)
                .collect();
            // Brute force, without chords shorter than rounding (edges grazed).
            let all: Vec<usize> = brute_force_hits(&voxels, 0..voxels.len(), &ray)
                .iter()
                .filter(|h| h.b - h.a > 1e-5)
                .map(|h| h.voxel)
                .collect();
            assert_eq!(walked, all, "ray {ray:?}");
            crossed += walked.len();
        }
        assert!(
            crossed > 2000,
            "the rays crossed only {crossed} leaves in all"
        );
    }
}
