//! A sparse 3D array of integer corners stored in dense 4 x 4 x 4 bricks.
//!
//! The TSDF band is a thin shell: a hash map of single corners spends most of its time in
//! cache misses (half a million scattered entries), while a map of bricks is small enough
//! to stay in cache and neighbours mostly fall in the same brick. Written here because
//! the sparse-grid crates (e.g. OpenVDB ports) bring far more than this needs.

use rayon::prelude::*;
use rustc_hash::FxHashMap;

use super::tsdf::Corner;

/// Corners per brick edge (a power of two) and per brick.
const EDGE: i32 = 4;
const SHIFT: i32 = 2;
const CELLS: usize = 64;

type Brick<T> = [T; CELLS];

/// Bricks a [`BrickReader`] remembers: a cell's 8 corners, or a corner's coarser
/// neighbours, fall in at most 8 bricks, and the work comes in Morton order.
const READER_SLOTS: usize = 16;

/// [`BrickMap::get`] through a small direct-mapped cache of bricks looked up last: most
/// lookups of a surface walk then cost a compare instead of hashing a brick key.
pub struct BrickReader<'a, T: Copy> {
    map: &'a BrickMap<T>,
    /// (brick key, its brick or none), by the key's low bits.
    slots: [(Corner, Option<&'a Brick<T>>); READER_SLOTS],
}

impl<T: Copy + Send + Sync + PartialEq> BrickReader<'_, T> {
    /// The value at corner `c` (the map's `empty` when unset).
    #[inline]
    pub fn get(&mut self, c: Corner) -> T {
        let key = brick_of(c);
        // Bricks adjacent along any axis take different slots.
        let at = ((key[0] & 1) | ((key[1] & 1) << 1) | ((key[2] & 3) << 2)) as usize;
        let slot = &mut self.slots[at];
        if slot.0 != key {
            *slot = (
                key,
                self.map
                    .index
                    .get(&key)
                    .map(|&b| &self.map.bricks[b as usize]),
            );
        }
        match slot.1 {
            Some(brick) => brick[slot_of(c)],
            None => self.map.empty,
        }
    }
}

/// Sparse values at corners; a corner never set reads as `empty`. A value that is not
/// equal to itself (NaN) counts as empty too.
pub struct BrickMap<T: Copy> {
    index: FxHashMap<Corner, u32>,
    keys: Vec<Corner>,
    bricks: Vec<Brick<T>>,
    empty: T,
}

fn brick_of(c: Corner) -> Corner {
    [c[0] >> SHIFT, c[1] >> SHIFT, c[2] >> SHIFT]
}

fn slot_of(c: Corner) -> usize {
    let m = EDGE - 1;
    ((c[0] & m) | ((c[1] & m) << SHIFT) | ((c[2] & m) << (2 * SHIFT))) as usize
}

impl<T: Copy + Send + Sync + PartialEq> BrickMap<T> {
    fn is_empty(&self, v: T) -> bool {
        #[allow(clippy::eq_op)] // NaN is the empty value of float maps
        let unequal = v != v;
        unequal || v == self.empty
    }

    pub fn new(empty: T) -> Self {
        BrickMap {
            index: FxHashMap::default(),
            keys: Vec::new(),
            bricks: Vec::new(),
            empty,
        }
    }

    /// Builds the map from `corners` in an order that keeps each brick's corners together
    /// (Morton order does), with `value(i)` for `corners[i]`. Runs in parallel.
    pub fn from_grouped(corners: &[Corner], empty: T, value: impl Fn(usize) -> T + Sync) -> Self {
        // Chunks end where a brick ends, so no brick is split between two chunks.
        let mut bounds = vec![0];
        let step = 1 << 14;
        let mut at = step;
        while at < corners.len() {
            let brick = brick_of(corners[at - 1]);
            while at < corners.len() && brick_of(corners[at]) == brick {
                at += 1;
            }
            bounds.push(at);
            at += step;
        }
        bounds.push(corners.len());
        bounds.dedup();
        let parts: Vec<(Vec<Corner>, Vec<Brick<T>>)> = bounds
            .par_windows(2)
            .map(|w| {
                let (mut keys, mut bricks) = (Vec::new(), Vec::new());
                for (i, &c) in corners.iter().enumerate().take(w[1]).skip(w[0]) {
                    let brick = brick_of(c);
                    if keys.last() != Some(&brick) {
                        keys.push(brick);
                        bricks.push([empty; CELLS]);
                    }
                    bricks.last_mut().expect("pushed above")[slot_of(c)] = value(i);
                }
                (keys, bricks)
            })
            .collect();
        let mut map = BrickMap::new(empty);
        for (keys, bricks) in parts {
            for (key, brick) in keys.into_iter().zip(bricks) {
                match map.index.get(&key) {
                    // The order only groups bricks, it does not forbid a brick coming back.
                    Some(&b) => {
                        let slot = &mut map.bricks[b as usize];
                        for (old, new) in slot.iter_mut().zip(brick) {
                            #[allow(clippy::eq_op)]
                            let set = new == new && new != empty;
                            if set {
                                *old = new;
                            }
                        }
                    }
                    None => {
                        map.index.insert(key, map.bricks.len() as u32);
                        map.keys.push(key);
                        map.bricks.push(brick);
                    }
                }
            }
        }
        map
    }

    pub fn insert(&mut self, c: Corner, value: T) {
        let key = brick_of(c);
        let b = *self.index.entry(key).or_insert_with(|| {
            self.keys.push(key);
            self.bricks.push([self.empty; CELLS]);
            (self.bricks.len() - 1) as u32
        });
        self.bricks[b as usize][slot_of(c)] = value;
    }

    pub fn get(&self, c: Corner) -> T {
        match self.index.get(&brick_of(c)) {
            Some(&b) => self.bricks[b as usize][slot_of(c)],
            None => self.empty,
        }
    }

    /// A reader for many nearby [`get`](Self::get)s, e.g. one parallel task's.
    pub fn reader(&self) -> BrickReader<'_, T> {
        BrickReader {
            map: self,
            slots: [([i32::MIN; 3], None); READER_SLOTS],
        }
    }

    /// Every set corner with its value (in no particular order).
    #[cfg(test)]
    pub fn iter(&self) -> impl Iterator<Item = (Corner, T)> + '_ {
        self.keys
            .iter()
            .zip(&self.bricks)
            .flat_map(move |(key, brick)| self.brick_entries(*key, brick))
    }

    fn brick_entries<'a>(
        &'a self,
        key: Corner,
        brick: &'a Brick<T>,
    ) -> impl Iterator<Item = (Corner, T)> + 'a {
        let base = [key[0] << SHIFT, key[1] << SHIFT, key[2] << SHIFT];
        brick
            .iter()
            .enumerate()
            .filter(move |(_, v)| !self.is_empty(**v))
            .map(move |(s, &v)| {
                let s = s as i32;
                let m = EDGE - 1;
                (
                    [
                        base[0] + (s & m),
                        base[1] + ((s >> SHIFT) & m),
                        base[2] + ((s >> (2 * SHIFT)) & m),
                    ],
                    v,
                )
            })
    }

    /// `visit(corner, value, neighbourhood)` for every set corner, bricks in parallel;
    /// the neighbourhood reads the corners `c + (0..=1)^3` without hash lookups.
    pub fn par_filter_map<R: Send>(
        &self,
        visit: impl Fn(Corner, T, &Neighbourhood<'_, T>) -> Option<R> + Sync,
    ) -> Vec<R> {
        (0..self.bricks.len())
            .into_par_iter()
            .flat_map_iter(|b| {
                let key = self.keys[b];
                let mut near = [None; 8];
                for (d, slot) in near.iter_mut().enumerate() {
                    let d = d as i32;
                    let k = [
                        key[0] + (d & 1),
                        key[1] + ((d >> 1) & 1),
                        key[2] + ((d >> 2) & 1),
                    ];
                    *slot = self.index.get(&k).map(|&i| &self.bricks[i as usize]);
                }
                let hood = Neighbourhood {
                    base: [key[0] << SHIFT, key[1] << SHIFT, key[2] << SHIFT],
                    near,
                    empty: self.empty,
                };
                let out: Vec<R> = self
                    .brick_entries(key, &self.bricks[b])
                    .filter_map(|(c, v)| visit(c, v, &hood))
                    .collect();
                out
            })
            .collect()
    }
}

/// One brick and its seven neighbours towards +x, +y, +z.
pub struct Neighbourhood<'a, T> {
    base: Corner,
    near: [Option<&'a Brick<T>>; 8],
    empty: T,
}

impl<T: Copy> Neighbourhood<'_, T> {
    /// The value at `c`, which must lie in the brick or one step beyond it along +x/+y/+z.
    pub fn get(&self, c: Corner) -> T {
        let local = [
            c[0] - self.base[0],
            c[1] - self.base[1],
            c[2] - self.base[2],
        ];
        debug_assert!(local.iter().all(|&l| (0..=EDGE).contains(&l)));
        let d = ((local[0] >> SHIFT) | ((local[1] >> SHIFT) << 1) | ((local[2] >> SHIFT) << 2))
            as usize;
        match self.near[d] {
            Some(brick) => brick[slot_of(c)],
            None => self.empty,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn values_round_trip_across_bricks_and_negative_corners() {
        let mut corners: Vec<Corner> = Vec::new();
        for x in -6..7 {
            for y in -5..3 {
                for z in [-9, -1, 0, 3, 4, 11] {
                    corners.push([x, y, z]);
                }
            }
        }
        let value = |c: Corner| (c[0] * 10_000 + c[1] * 100 + c[2]) as f32;
        // Grouped by brick (as Morton order would), but from_grouped must also cope with a
        // brick that comes back later.
        corners.sort_by_key(|&c| (brick_of(c), c));
        corners.push([0, 0, 0]);
        let map = BrickMap::from_grouped(&corners, f32::NAN, |i| value(corners[i]));
        let mut inserted = BrickMap::new(f32::NAN);
        for &c in &corners {
            inserted.insert(c, value(c));
        }
        let mut reader = map.reader();
        for &c in &corners {
            assert_eq!(map.get(c), value(c), "{c:?}");
            assert_eq!(reader.get(c), value(c), "{c:?}");
            assert_eq!(inserted.get(c), value(c), "{c:?}");
        }
        assert!(map.get([0, 0, 5]).is_nan());
        assert!(map.get([100, 0, 0]).is_nan());
        // The reader in a scattered order, unset corners and bricks among them: every
        // answer is the map's, whatever its cache held.
        for i in 0..5000i32 {
            let c = [(i * 7) % 29 - 12, (i * 13) % 17 - 8, (i * 5) % 31 - 14];
            let (a, b) = (reader.get(c), map.get(c));
            assert!(a == b || (a.is_nan() && b.is_nan()), "{c:?}: {a} vs {b}");
        }
        assert_eq!(map.iter().count(), corners.len() - 1, "one repeat");
        // The neighbourhood sees the same values as get(), inside the brick and past it.
        let checked = map.par_filter_map(|c, v, near| {
            assert_eq!(v, value(c));
            for d in 0..8 {
                let n = [c[0] + (d & 1), c[1] + ((d >> 1) & 1), c[2] + ((d >> 2) & 1)];
                let (a, b) = (near.get(n), map.get(n));
                assert!(a == b || (a.is_nan() && b.is_nan()), "{n:?}: {a} vs {b}");
            }
            Some(())
        });
        assert_eq!(checked.len(), corners.len() - 1);
    }
}
