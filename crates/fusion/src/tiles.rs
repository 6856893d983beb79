//! Tiles: fusion works on one spatial tile of the scene at a time, so that the TSDF, its
//! mesh and the feature sums are only ever held for one tile and memory stays flat as
//! scenes grow.
//!
//! A tile is an octree node whose subtree holds at most a batch of voxels: the voxel
//! keys are in Morton order, so a node's voxels are one contiguous run of them. Each
//! tile builds its geometry over the cells of its node plus a margin wide enough that
//! every value inside the node is the one a whole-scene TSDF would give, and owns the
//! mesh cells of its node (cells beyond the root cube belong to the tile at that face).

use std::borrow::Cow;
use std::ops::Range;
use std::path::Path;

use super::frames::Scratch;
use lesv_geometry::CellBox;
use lesv_scene::SceneError;
use lesv_volume::{MAX_LEVEL, VoxelKey};

pub struct Tile {
    /// Its voxels: a run of the Morton-sorted keys.
    pub keys: Range<usize>,
    /// The finest-level cells it owns.
    pub core: CellBox,
}

/// Splits `keys` (sorted) into tiles of at most `max_voxels` voxels, in Morton order;
/// `finest` is the octree level of the finest voxels (= the finest TSDF cells).
pub fn plan(keys: &[u64], finest: u32, max_voxels: usize) -> Vec<Tile> {
    let mut tiles = Vec::new();
    let mut stack = vec![VoxelKey::new(0, 0, 0, 0).expect("the root")];
    while let Some(node) = stack.pop() {
        let first = node.encode() >> 5;
        let span = 1u64 << (3 * (MAX_LEVEL - node.level));
        let (lo, hi) = (first << 5, (first + span) << 5);
        let range = keys.partition_point(|&k| k < lo)..keys.partition_point(|&k| k < hi);
        if range.is_empty() {
            continue;
        }
        // A node holding a leaf as large as itself holds nothing else, so every node split
        // here has its leaves strictly inside its children.
        if range.len() <= max_voxels.max(1) || node.level >= finest {
            let shift = finest - node.level;
            let last = (1u32 << node.level) - 1;
            let side = |v: u32, lo: bool| -> i32 {
                match (lo, v) {
                    (true, 0) => i32::MIN,
                    (false, v) if v == last => i32::MAX,
                    (true, v) => (v << shift) as i32,
                    (false, v) => ((v + 1) << shift) as i32,
                }
            };
            let core = CellBox {
                lo: [side(node.i, true), side(node.j, true), side(node.k, true)],
                hi: [
                    side(node.i, false),
                    side(node.j, false),
                    side(node.k, false),
                ],
            };
            tiles.push(Tile { keys: range, core });
            continue;
        }
        // Children in reverse Morton order, so they pop in order.
        for d in (0..8u32).rev() {
            stack.push(
                VoxelKey::new(
                    node.level + 1,
                    node.i * 2 + (d & 1),
                    node.j * 2 + ((d >> 1) & 1),
                    node.k * 2 + ((d >> 2) & 1),
                )
                .expect("a child inside the root"),
            );
        }
    }
    tiles
}

/// The scene's sorted voxel keys, as the tile pass reads them: one tile's run at a time.
/// With several tiles they wait in a scratch file (the page cache), so the process holds
/// one tile's keys rather than the scene's (8 bytes a voxel).
pub struct TileKeys {
    len: usize,
    memory: Option<Vec<u64>>,
    spill: Scratch,
}

impl TileKeys {
    pub fn new(keys: Vec<u64>, tiles: usize, scratch_dir: &Path) -> Result<TileKeys, SceneError> {
        let mut spill = Scratch::new(Some(scratch_dir));
        let len = keys.len();
        let memory = if tiles > 1 {
            spill.append(&[bytemuck::cast_slice(&keys)])?;
            None
        } else {
            Some(keys)
        };
        Ok(TileKeys { len, memory, spill })
    }

    /// Voxels in the scene.
    pub fn len(&self) -> usize {
        self.len
    }

    /// The keys of `range` (a tile's [`Tile::keys`]).
    pub fn get(&self, range: Range<usize>) -> Result<Cow<'_, [u64]>, SceneError> {
        if let Some(keys) = &self.memory {
            return Ok(Cow::Borrowed(&keys[range]));
        }
        let mut keys = vec![0u64; range.len()];
        self.spill
            .read(range.start as u64 * 8, bytemuck::cast_slice_mut(&mut keys))?;
        Ok(Cow::Owned(keys))
    }
}

/// Which tile owns a cell (finest level): the tile whose node holds it, else (a cell of
/// a node no voxel reached, near the surface of a neighbour) the first tile whose
/// margin reaches it, else none.
pub struct Ownership {
    cores: Vec<CellBox>,
    reach: i32,
}

impl Ownership {
    pub fn new(tiles: &[Tile], reach: i32) -> Ownership {
        Ownership {
            cores: tiles.iter().map(|t| t.core).collect(),
            reach,
        }
    }

    pub fn owner(&self, cell: [i32; 3]) -> Option<usize> {
        self.cores
            .iter()
            .position(|core| core.contains(cell))
            .or_else(|| {
                self.cores
                    .iter()
                    .position(|core| core.grown(self.reach).contains(cell))
            })
    }

    /// Whether `tile` owns `cell`; cheap for the tile's own cells.
    pub fn owns(&self, tile: usize, cell: [i32; 3]) -> bool {
        self.cores[tile].contains(cell)
            || (self.cores[tile].grown(self.reach).contains(cell) && self.owner(cell) == Some(tile))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tiles_split_the_keys_in_order_and_own_disjoint_boxes_covering_everything() {
        let finest = 6;
        let mut keys: Vec<u64> = Vec::new();
        for i in 0..64u32 {
            for j in [3u32, 40] {
                for k in 0..(i % 9) {
                    keys.push(VoxelKey::new(finest, i, j, k * 7).unwrap().encode());
                }
            }
        }
        keys.push(VoxelKey::new(finest - 2, 15, 15, 15).unwrap().encode()); // a coarser leaf
        keys.sort_unstable();
        let tiles = plan(&keys, finest, 50);
        assert!(tiles.len() > 4);
        let mut next = 0;
        for t in &tiles {
            assert_eq!(t.keys.start, next, "contiguous, in order");
            assert!(t.keys.len() <= 50);
            next = t.keys.end;
            for &key in &keys[t.keys.clone()] {
                let v = VoxelKey::decode(key).unwrap();
                let s = finest - v.level;
                let cell = [(v.i << s) as i32, (v.j << s) as i32, (v.k << s) as i32];
                assert!(t.core.contains(cell), "{v:?} in {:?}", t.core);
            }
        }
        assert_eq!(next, keys.len());
        // Any cell, inside the root or beyond it, has exactly one owner among the
        // tiles and the nodes no voxel reached.
        for cell in [
            [-5, 3, 2],
            [0, 0, 0],
            [63, 40, 8],
            [70, -1, 100],
            [17, 17, 17],
        ] {
            let owners = tiles.iter().filter(|t| t.core.contains(cell)).count();
            assert!(owners <= 1, "{cell:?} owned {owners} times");
        }
        // A cell of a node without voxels, next to a tile, is owned once, by a tile whose
        // margin reaches it.
        let own = Ownership::new(&tiles, 4);
        let mut checked = 0;
        for x in (-8..72).step_by(3) {
            for y in (-8..72).step_by(5) {
                for z in (-8..72).step_by(7) {
                    let cell = [x, y, z];
                    if tiles.iter().any(|t| t.core.contains(cell)) {
                        continue;
                    }
                    let owners: Vec<usize> =
                        (0..tiles.len()).filter(|&t| own.owns(t, cell)).collect();
                    let near = tiles.iter().any(|t| t.core.grown(4).contains(cell));
                    assert_eq!(owners.len(), usize::from(near), "{cell:?}: {owners:?}");
                    checked += usize::from(near);
                }
            }
        }
        assert!(checked > 10, "{checked} cells of empty nodes near tiles");
        let single = plan(&keys, finest, keys.len());
        assert_eq!(single.len(), 1);
        assert_eq!(single[0].core, CellBox::ALL);
    }

    #[test]
    fn tile_keys_read_back_each_run_as_it_was_in_memory_or_spilled() {
        let dir = tempfile::tempdir().unwrap();
        let keys: Vec<u64> = (0..10_000u64).map(|k| k * k + 7).collect();
        let ranges = [0..1, 17..4_113, 9_000..10_000, 5..5];
        for tiles in [1, 3] {
            let stored = TileKeys::new(keys.clone(), tiles, dir.path()).unwrap();
            assert_eq!(stored.len(), keys.len());
            assert_eq!(stored.memory.is_some(), tiles == 1);
            for range in ranges.clone() {
                assert_eq!(&*stored.get(range.clone()).unwrap(), &keys[range]);
            }
        }
    }
}
