//! Voxel keys: `(level, i, j, k)` of an octree over a root cube, packed in a `u64`
//! whose order is Morton (Z-curve) order.
//!
//! Layout: `key = morton(I, J, K) << 5 | level`, where `(I, J, K) = (i, j, k) << (MAX_LEVEL - level)`
//! is the voxel's min corner at the finest representable level. Sorting keys therefore
//! sorts voxels along the Z-curve (an octree's depth-first order), and disjoint leaves
//! never share a key. Morton interleaving is three shifts-and-masks per axis; no crate
//! does just this for 19-bit axes, so it is written here.

use glam::{DVec3, Vec3};

/// Deepest level a key can hold: 3 x 19 bits of Morton code + 5 bits of level = 62 bits.
pub const MAX_LEVEL: u32 = 19;
const LEVEL_BITS: u32 = 5;

/// One voxel of the octree: the cell `(i, j, k)` of the `2^level` grid over the root cube.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub struct VoxelKey {
    pub level: u32,
    pub i: u32,
    pub j: u32,
    pub k: u32,
}

impl VoxelKey {
    /// `None` when the level is deeper than [`MAX_LEVEL`] or a coordinate is outside the grid.
    #[inline]
    pub fn new(level: u32, i: u32, j: u32, k: u32) -> Option<Self> {
        let cells = 1u64 << level.min(MAX_LEVEL);
        (level <= MAX_LEVEL && (i as u64) < cells && (j as u64) < cells && (k as u64) < cells)
            .then_some(Self { level, i, j, k })
    }

    // `#[inline]` on the key helpers: called per voxel from other crates (see
    // crates/scene/src/transforms.rs `project`).
    #[inline]
    pub fn encode(self) -> u64 {
        let shift = MAX_LEVEL - self.level;
        let morton = spread3(self.i << shift)
            | (spread3(self.j << shift) << 1)
            | (spread3(self.k << shift) << 2);
        (morton << LEVEL_BITS) | self.level as u64
    }

    /// `None` for a value no [`VoxelKey::encode`] produces (level too deep, or bits below
    /// the level's cell size set).
    #[inline]
    pub fn decode(key: u64) -> Option<Self> {
        let level = (key & ((1 << LEVEL_BITS) - 1)) as u32;
        if level > MAX_LEVEL || key >> 62 != 0 {
            return None;
        }
        let morton = key >> LEVEL_BITS;
        let shift = MAX_LEVEL - level;
        let (fi, fj, fk) = (
            compact3(morton),
            compact3(morton >> 1),
            compact3(morton >> 2),
        );
        let low_mask = (1u32 << shift) - 1;
        if (fi | fj | fk) & low_mask != 0 {
            return None;
        }
        Some(Self {
            level,
            i: fi >> shift,
            j: fj >> shift,
            k: fk >> shift,
        })
    }
}

/// The low 19 bits of `v` spread so that bit `b` lands at bit `3b`.
fn spread3(v: u32) -> u64 {
    crate::morton::spread3(u64::from(v & 0x7ffff))
}

/// Inverse of [`spread3`]: gather every third bit.
fn compact3(v: u64) -> u32 {
    (crate::morton::compact3(v) & 0x7ffff) as u32
}

/// The cube the octree subdivides: voxel `(level, i, j, k)` has edge
/// `root_size / 2^level` and centre `origin + (ijk + 0.5) * edge`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RootCube {
    pub origin: DVec3,
    pub root_size: f64,
}

impl RootCube {
    #[inline]
    pub fn voxel_size(&self, level: u32) -> f64 {
        self.root_size / (1u64 << level) as f64
    }

    #[inline]
    pub fn centre(&self, key: VoxelKey) -> DVec3 {
        let size = self.voxel_size(key.level);
        self.origin + (DVec3::new(key.i as f64, key.j as f64, key.k as f64) + 0.5) * size
    }

    #[inline]
    pub fn centre_f32(&self, key: VoxelKey) -> Vec3 {
        self.centre(key).as_vec3()
    }

    /// The voxel of `level` that contains `point`, or `None` outside the root cube.
    #[inline]
    pub fn locate(&self, point: DVec3, level: u32) -> Option<VoxelKey> {
        let cell = (point - self.origin) / self.voxel_size(level);
        if !(cell.is_finite() && cell.min_element() >= 0.0) {
            return None;
        }
        let cells = (1u64 << level) as f64;
        if cell.max_element() >= cells {
            return None;
        }
        VoxelKey::new(level, cell.x as u32, cell.y as u32, cell.z as u32)
    }

    /// The smallest root cube whose level-`level` voxels have edge `voxel_size` and that
    /// holds `[min, max]`, with the scene centred in it: `None` if no level up to
    /// [`MAX_LEVEL`] is deep enough.
    pub fn covering(min: DVec3, max: DVec3, voxel_size: f64) -> Option<(RootCube, u32)> {
        let extent = (max - min).max_element().max(voxel_size);
        let level = (extent / voxel_size).log2().ceil().max(0.0) as u32 + 1;
        if level > MAX_LEVEL || !extent.is_finite() {
            return None;
        }
        let root_size = voxel_size * (1u64 << level) as f64;
        let origin = (min + max) * 0.5 - DVec3::splat(root_size * 0.5);
        Some((RootCube { origin, root_size }, level))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_round_trip_at_every_level() {
        for level in 0..=MAX_LEVEL {
            let top = (1u32 << level) - 1;
            for (i, j, k) in [
                (0, 0, 0),
                (top, 0, top / 2),
                (top / 3, top, 1.min(top)),
                (top, top, top),
            ] {
                let key = VoxelKey::new(level, i, j, k).unwrap();
                assert_eq!(VoxelKey::decode(key.encode()), Some(key), "level {level}");
            }
        }
    }

    #[test]
    fn key_order_is_morton_order_of_the_fine_corner() {
        // Within one 2x2x2 block, Morton order is x fastest, then y, then z.
        let order: Vec<u64> = [(0, 0, 0), (1, 0, 0), (0, 1, 0), (1, 1, 0), (0, 0, 1)]
            .iter()
            .map(|&(i, j, k)| VoxelKey::new(3, i, j, k).unwrap().encode())
            .collect();
        assert!(order.windows(2).all(|w| w[0] < w[1]));
        // A coarse voxel sorts before the fine voxels of the next block, after those before it.
        let coarse = VoxelKey::new(2, 1, 0, 0).unwrap().encode(); // covers fine (2..4, 0..2, 0..2)
        assert!(VoxelKey::new(3, 1, 1, 1).unwrap().encode() < coarse);
        assert!(coarse < VoxelKey::new(3, 0, 2, 0).unwrap().encode());
    }

    #[test]
    fn decode_rejects_values_no_key_encodes() {
        assert_eq!(VoxelKey::decode(20), None); // level 20 > MAX_LEVEL
        assert_eq!(VoxelKey::decode((1 << 5) | 2), None); // level 2 with a fine bit set
        assert_eq!(VoxelKey::new(2, 4, 0, 0), None);
    }

    #[test]
    fn locate_and_centre_agree() {
        let (cube, level) =
            RootCube::covering(DVec3::new(-1.0, 0.0, 2.0), DVec3::new(3.0, 2.5, 4.0), 0.05)
                .unwrap();
        assert!((cube.voxel_size(level) - 0.05).abs() < 1e-12);
        let p = DVec3::new(0.123, 1.777, 3.01);
        let key = cube.locate(p, level).unwrap();
        assert!((cube.centre(key) - p).abs().max_element() <= 0.025 + 1e-9);
        assert_eq!(cube.locate(DVec3::splat(f64::NAN), level), None);
        assert_eq!(cube.locate(DVec3::splat(1e9), level), None);
    }
}
