//! Cells marked for a TSDF level, as bit masks of 4 x 4 x 4 bricks: brick key (a cell's
//! Morton key >> 6) -> bit `key & 63` set per marked cell.
//!
//! A band of cells is hit many times per view and by most views. Bricks inside a compact
//! box (a tile, or a small scene) are kept in a dense array of masks, which marking sets
//! in place from every thread; bricks outside it go to a map through a small cache.
//! Either way the marked set is the same: the box only chooses where a brick's mask lives.

use std::sync::atomic::{AtomicU64, Ordering};

use rustc_hash::FxHashMap;

use crate::tsdf::{Corner, morton, unmorton};

/// Most bricks kept dense (8 bytes each): 16 MiB, a box of 512^3 cells.
const DENSE_BRICKS: i64 = 1 << 21;

/// The marked cells of one level.
#[derive(Default)]
pub(crate) struct Marks {
    /// Bricks outside the dense box (all of them when there is none).
    map: FxHashMap<u64, u64>,
    dense: Option<DenseBricks>,
}

impl Marks {
    /// Marks whose bricks within the cells `[lo, hi)` are kept dense, when that box is
    /// small enough; none are otherwise.
    pub(crate) fn with_dense_box(lo: Corner, hi: Corner) -> Marks {
        Marks {
            map: FxHashMap::default(),
            dense: DenseBricks::new(lo, hi),
        }
    }

    /// The dense part, for marking from many threads at once.
    pub(crate) fn dense(&self) -> Option<&DenseBricks> {
        self.dense.as_ref()
    }

    /// ORs `mask` into brick `brick`'s bits.
    pub(crate) fn or_brick(&mut self, brick: u64, mask: u64) {
        let base = unmorton(brick << 6);
        match self.dense.as_mut().and_then(|d| d.word_at(base)) {
            Some(word) => *word.get_mut() |= mask,
            None => *self.map.entry(brick).or_default() |= mask,
        }
    }

    /// ORs every brick of `bricks` in.
    pub(crate) fn or_bricks(&mut self, bricks: FxHashMap<u64, u64>) {
        if self.dense.is_none() {
            self.map = merge_bricks(std::mem::take(&mut self.map), bricks);
            return;
        }
        for (brick, mask) in bricks {
            self.or_brick(brick, mask);
        }
    }

    /// Every brick with a marked cell, once, with its mask (in no particular order).
    pub(crate) fn bricks(&self) -> Vec<(u64, u64)> {
        let mut out: Vec<(u64, u64)> = self.map.iter().map(|(&b, &m)| (b, m)).collect();
        if let Some(dense) = &self.dense {
            dense.append_to(&mut out);
        }
        out
    }
}

/// Masks of the bricks in a box, x fastest; a mask's bit `key & 63` is its cell's.
pub(crate) struct DenseBricks {
    /// The box's first brick (cell >> 2 on each axis) and its bricks per axis.
    lo: [i32; 3],
    dims: [i32; 3],
    words: Vec<AtomicU64>,
}

impl DenseBricks {
    /// The bricks covering the cells `[lo, hi)`; `None` when that box is empty, open
    /// (`i32::MIN` / `i32::MAX` sides) or has more than [`DENSE_BRICKS`].
    fn new(lo: Corner, hi: Corner) -> Option<DenseBricks> {
        if (0..3).any(|a| lo[a] == i32::MIN || hi[a] == i32::MAX || lo[a] >= hi[a]) {
            return None;
        }
        let first = lo.map(|v| v >> 2);
        let dims = [0, 1, 2].map(|a| ((hi[a] - 1) >> 2) - first[a] + 1);
        let count = dims.iter().map(|&d| d as i64).product::<i64>();
        (count <= DENSE_BRICKS).then(|| DenseBricks {
            lo: first,
            dims,
            words: (0..count).map(|_| AtomicU64::new(0)).collect(),
        })
    }

    /// Index of the brick at brick coordinates `b`, if it is in the box.
    #[inline]
    fn index(&self, b: [i32; 3]) -> Option<usize> {
        let [x, y, z] = [0, 1, 2].map(|a| b[a].wrapping_sub(self.lo[a]));
        let inside = (x as u32) < self.dims[0] as u32
            && (y as u32) < self.dims[1] as u32
            && (z as u32) < self.dims[2] as u32;
        inside.then(|| ((z * self.dims[1] + y) * self.dims[0] + x) as usize)
    }

    /// The mask of the brick whose first cell is `base`, if it is in the box.
    fn word_at(&mut self, base: Corner) -> Option<&mut AtomicU64> {
        let at = self.index(base.map(|v| v >> 2))?;
        Some(&mut self.words[at])
    }

    /// Marks `cell` when it lies in the box (false, and nothing marked, when not). Safe
    /// from many threads: a bit already set is only read, so the few first marks of a
    /// cell are the only writes.
    #[inline]
    pub(crate) fn set(&self, cell: Corner) -> bool {
        let Some(at) = self.index(cell.map(|v| v >> 2)) else {
            return false;
        };
        // The bit within the brick: the cell's Morton key & 63 (the Morton offset is a
        // multiple of 4, so the low two bits of each coordinate are its own).
        let spread = |v: i32| ((v & 1) | ((v & 2) << 2)) as u64;
        let bit = 1u64 << (spread(cell[0]) | (spread(cell[1]) << 1) | (spread(cell[2]) << 2));
        let word = &self.words[at];
        if word.load(Ordering::Relaxed) & bit == 0 {
            word.fetch_or(bit, Ordering::Relaxed);
        }
        true
    }

    /// Appends each brick with a marked cell, keyed as the map is.
    fn append_to(&self, out: &mut Vec<(u64, u64)>) {
        let [nx, ny, _] = self.dims.map(|d| d as usize);
        out.extend(self.words.iter().enumerate().filter_map(|(i, word)| {
            let mask = word.load(Ordering::Relaxed);
            (mask != 0).then(|| {
                let b = [i % nx, (i / nx) % ny, i / (nx * ny)];
                let base = [0, 1, 2].map(|a| (self.lo[a] + b[a] as i32) * 4);
                (morton(&base) >> 6, mask)
            })
        }));
    }
}

/// Sets corners' bits (by Morton key) in a map of brick masks, through a small
/// direct-mapped cache of recently touched bricks: a ray's steps and its neighbours'
/// fall in a handful of bricks, so bits gather in the cache and the map is looked up
/// once per brick evicted instead of once per key (a single last-brick slot flushed on
/// every alternation between two bricks, which most rays cross).
pub(crate) struct BrickBits {
    /// (brick, bits) by the brick key's low bits; bits 0 = empty slot.
    slots: [(u64, u64); BRICK_SLOTS],
}

/// Slots of [`BrickBits`]: the low six bits of a brick key are its position in a 4 x 4
/// x 4 block of bricks (16 cells a side), so neighbouring bricks never share a slot.
const BRICK_SLOTS: usize = 64;

impl Default for BrickBits {
    fn default() -> Self {
        BrickBits {
            slots: [(0, 0); BRICK_SLOTS],
        }
    }
}

impl BrickBits {
    #[inline]
    pub(crate) fn set(&mut self, key: u64, out: &mut FxHashMap<u64, u64>) {
        let brick = key >> 6;
        let slot = &mut self.slots[brick as usize % BRICK_SLOTS];
        if slot.0 != brick {
            if slot.1 != 0 {
                *out.entry(slot.0).or_default() |= slot.1;
            }
            *slot = (brick, 0);
        }
        slot.1 |= 1 << (key & 63);
    }

    /// Hands the gathered bits to `out` (call once at the end).
    pub(crate) fn flush(&mut self, out: &mut FxHashMap<u64, u64>) {
        for slot in &mut self.slots {
            if slot.1 != 0 {
                *out.entry(slot.0).or_default() |= slot.1;
            }
            *slot = (0, 0);
        }
    }
}

/// ORs the masks of `b` into `a` (the larger one is kept and grown).
pub(crate) fn merge_bricks(a: FxHashMap<u64, u64>, b: FxHashMap<u64, u64>) -> FxHashMap<u64, u64> {
    let (mut big, small) = if a.len() >= b.len() { (a, b) } else { (b, a) };
    for (brick, mask) in small {
        *big.entry(brick).or_default() |= mask;
    }
    big
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The marks as sorted (brick, mask) pairs.
    fn sorted(marks: &Marks) -> Vec<(u64, u64)> {
        let mut bricks = marks.bricks();
        bricks.sort_unstable();
        bricks
    }

    #[test]
    fn dense_and_mapped_marks_hold_the_same_cells() {
        // Cells on both sides of a box's faces, negative coordinates included; some
        // repeated, some bricks set whole through or_brick.
        let cells = crate::test_util::random_lattice(4000, 11, 40, -17);
        let mut mapped = Marks::default();
        let mut dense = Marks::with_dense_box([-9, -5, -13], [10, 7, 3]);
        assert!(dense.dense().is_some());
        let mut outside = FxHashMap::default();
        for c in &cells {
            let key = morton(c);
            mapped.or_brick(key >> 6, 1 << (key & 63));
            if !dense.dense().unwrap().set(*c) {
                *outside.entry(key >> 6).or_default() |= 1u64 << (key & 63);
            }
        }
        assert!(!outside.is_empty() && outside.len() < sorted(&mapped).len());
        dense.or_bricks(outside);
        let whole = morton(&[-8, -4, -12]) >> 6;
        mapped.or_brick(whole, u64::MAX);
        dense.or_brick(whole, u64::MAX);
        assert_eq!(sorted(&dense), sorted(&mapped));
        // Each brick once: a brick inside the box never also sits in the map.
        let bricks = sorted(&dense);
        assert!(bricks.windows(2).all(|w| w[0].0 < w[1].0));
    }

    #[test]
    fn an_open_empty_or_huge_box_keeps_nothing_dense() {
        assert!(
            Marks::with_dense_box([0, 0, i32::MIN], [4, 4, 4])
                .dense()
                .is_none()
        );
        assert!(
            Marks::with_dense_box([0, 0, 0], [4, 4, i32::MAX])
                .dense()
                .is_none()
        );
        assert!(
            Marks::with_dense_box([0, 0, 0], [4, 0, 4])
                .dense()
                .is_none()
        );
        assert!(
            Marks::with_dense_box([0; 3], [1 << 12; 3])
                .dense()
                .is_none()
        );
        assert!(Marks::with_dense_box([0; 3], [512; 3]).dense().is_some());
    }
}
