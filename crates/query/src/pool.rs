//! The candidates of a streaming scan: each parallel work item offers its chunk's
//! scores to a [`Pool`], which keeps those that can still be selected (top k, a score
//! floor, or all) and the scene's score range; pools merge pairwise.

use std::sync::atomic::{AtomicU32, Ordering};

use rayon::prelude::*;

use crate::kernel::{self, Isa};
use crate::similarity::Ranked;

/// Candidates of a streaming scan. With a `top_k`, `cut` is a lower bound of the k-th
/// best score seen (so most voxels are rejected with one comparison) and the pool is
/// pruned back to k whenever it reaches twice that.
pub(crate) struct Pool<'a> {
    top_k: Option<usize>,
    floor: f32,
    cut: f32,
    /// The best cut of every pool of this scan: each pool holds k scores at or above its
    /// own cut, so the k-th best of the whole scan is at least the largest of them. A
    /// pool started by a later parallel split rejects with it at once instead of taking
    /// its first 2k scores in (which was most of the pool's cost at small D).
    shared: &'a SharedCut,
    candidates: Vec<(f32, usize)>,
    lo: f32,
    hi: f32,
}

/// A score raised by many threads at once: an `f32` kept as `u32` bits mapped so that
/// unsigned order is the floats' order (sign bit flipped for positives, every bit for
/// negatives), so `fetch_max` is a float maximum.
pub(crate) struct SharedCut(AtomicU32);

impl Default for SharedCut {
    fn default() -> Self {
        SharedCut(AtomicU32::new(Self::order_bits(f32::NEG_INFINITY)))
    }
}

impl SharedCut {
    fn order_bits(v: f32) -> u32 {
        let bits = v.to_bits();
        if bits >> 31 == 0 {
            bits | 1 << 31
        } else {
            !bits
        }
    }

    fn from_order_bits(bits: u32) -> f32 {
        f32::from_bits(if bits >> 31 == 1 {
            bits & !(1 << 31)
        } else {
            !bits
        })
    }

    fn get(&self) -> f32 {
        Self::from_order_bits(self.0.load(Ordering::Relaxed))
    }

    /// Raises the cut to `v` (a number; never lowered).
    fn raise(&self, v: f32) {
        self.0.fetch_max(Self::order_bits(v), Ordering::Relaxed);
    }
}

/// Best score first, then the lower voxel index (deterministic ties).
pub(crate) fn best_first(a: &(f32, usize), b: &(f32, usize)) -> std::cmp::Ordering {
    b.0.total_cmp(&a.0).then(a.1.cmp(&b.1))
}

impl<'a> Pool<'a> {
    pub(crate) fn new(top_k: Option<usize>, floor: f32, shared: &'a SharedCut) -> Pool<'a> {
        Pool {
            top_k,
            floor,
            cut: f32::NEG_INFINITY,
            shared,
            candidates: Vec::new(),
            lo: f32::INFINITY,
            hi: f32::NEG_INFINITY,
        }
    }

    /// Offers the scores of the voxels `first..first + scores.len()`.
    pub(crate) fn offer(&mut self, first: usize, scores: &[f32]) {
        // One vector sweep widens the range and finds each block's best; only a block
        // whose best reaches the bar is looked at score by score (a compare and branch
        // per score cost a tenth of the scan at D = 64).
        self.cut = self.cut.max(self.shared.get());
        let (lo, hi) = kernel::scan_bounds(Isa::detect(), scores, |start, best| {
            if best >= self.bar() {
                let block = &scores[start..scores.len().min(start + kernel::SCORE_BLOCK)];
                self.take(first + start, block);
            }
        });
        self.lo = self.lo.min(lo);
        self.hi = self.hi.max(hi);
    }

    /// The least score a candidate needs. Both bounds are numbers (the floor may be
    /// -inf), so one comparison with the larger is the two; NaN scores fail it.
    fn bar(&self) -> f32 {
        self.floor.max(self.cut)
    }

    /// Takes in the scores at or above the bar, pruning whenever the pool doubles.
    fn take(&mut self, first: usize, scores: &[f32]) {
        let mut bar = self.bar();
        for (v, &score) in scores.iter().enumerate() {
            if score >= bar {
                self.candidates.push((score, first + v));
                if let Some(k) = self.top_k
                    && self.candidates.len() >= 2 * k.max(512)
                {
                    self.prune(k);
                    bar = self.bar();
                }
            }
        }
    }

    fn prune(&mut self, k: usize) {
        if self.candidates.len() > k {
            self.candidates.select_nth_unstable_by(k - 1, best_first);
            self.candidates.truncate(k);
            self.cut = self.cut.max(self.candidates[k - 1].0);
            if !self.cut.is_nan() {
                self.shared.raise(self.cut);
                self.cut = self.cut.max(self.shared.get());
            }
        }
    }

    pub(crate) fn merge(mut self, mut other: Pool<'a>) -> Pool<'a> {
        if other.candidates.len() > self.candidates.len() {
            std::mem::swap(&mut self.candidates, &mut other.candidates);
        }
        self.candidates.append(&mut other.candidates);
        // Each cut bounds the k-th best of its own pool, so the larger bounds the union's.
        self.cut = self.cut.max(other.cut);
        self.lo = self.lo.min(other.lo);
        self.hi = self.hi.max(other.hi);
        if let Some(k) = self.top_k
            && self.candidates.len() >= 2 * k.max(512)
        {
            self.prune(k);
        }
        self
    }

    pub(crate) fn finish(mut self) -> Ranked {
        match self.top_k {
            Some(k) => {
                self.prune(k);
                self.candidates.par_sort_unstable_by(best_first);
            }
            None => self.candidates.par_sort_unstable_by_key(|c| c.1),
        }
        Ranked {
            scores: self.candidates.iter().map(|c| c.0).collect(),
            voxels: self.candidates.iter().map(|c| c.1).collect(),
            scene_min: self.lo,
            scene_max: self.hi,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_shared_cut_orders_like_the_floats_and_only_rises() {
        let values = [
            f32::NEG_INFINITY,
            -3.5,
            -1.0,
            -f32::MIN_POSITIVE,
            -0.0,
            0.0,
            1e-30,
            0.25,
            1.0,
            f32::INFINITY,
        ];
        for pair in values.windows(2) {
            assert!(
                SharedCut::order_bits(pair[0]) <= SharedCut::order_bits(pair[1]),
                "{pair:?}"
            );
        }
        for &v in &values {
            assert_eq!(
                SharedCut::from_order_bits(SharedCut::order_bits(v)).to_bits(),
                v.to_bits()
            );
        }
        let cut = SharedCut::default();
        assert_eq!(cut.get(), f32::NEG_INFINITY);
        std::thread::scope(|s| {
            for t in 0..4 {
                let cut = &cut;
                s.spawn(move || {
                    for i in 0..1000 {
                        cut.raise(-1.0 + (i * 4 + t) as f32 / 4000.0);
                    }
                });
            }
        });
        assert_eq!(cut.get(), -1.0 + 3999.0 / 4000.0);
        cut.raise(-2.0);
        assert_eq!(cut.get(), -1.0 + 3999.0 / 4000.0);
    }

    /// Scores with NaN, infinities and ties, offered in uneven pieces (block edges
    /// anywhere), keep what a plain filter and sort keeps, and the range ignores NaN.
    #[test]
    fn offered_pieces_keep_the_plain_selection_and_range() {
        let mut state = 0x2545_F491_4F6C_DD1Du64;
        let scores: Vec<f32> = (0..5000)
            .map(|i| {
                state ^= state << 13;
                state ^= state >> 7;
                state ^= state << 17;
                match i % 997 {
                    5 => f32::NAN,
                    11 => f32::NEG_INFINITY,
                    400 => f32::INFINITY,
                    // Coarse values, so many scores tie.
                    _ => (state % 2000) as f32 / 1000.0 - 1.0,
                }
            })
            .collect();
        let pieces = [0usize, 1, 63, 64, 65, 7, 128, 1000, 2500, 1172];
        assert_eq!(pieces.iter().sum::<usize>(), scores.len());
        for (top_k, floor) in [
            (Some(1), f32::NEG_INFINITY),
            (Some(10), f32::NEG_INFINITY),
            (Some(600), f32::NEG_INFINITY),
            (Some(10_000), f32::NEG_INFINITY),
            (None, 0.5),
            (Some(50), 0.9),
        ] {
            let shared = SharedCut::default();
            let mut pool = Pool::new(top_k, floor, &shared);
            let mut first = 0;
            for &n in &pieces {
                pool.offer(first, &scores[first..first + n]);
                first += n;
            }
            let ranked = pool.finish();
            let mut want: Vec<(f32, usize)> = scores
                .iter()
                .copied()
                .enumerate()
                .filter(|&(_, s)| s >= floor)
                .map(|(i, s)| (s, i))
                .collect();
            match top_k {
                Some(k) => {
                    want.sort_by(best_first);
                    want.truncate(k);
                }
                None => want.sort_by_key(|c| c.1),
            }
            assert_eq!(ranked.voxels, want.iter().map(|c| c.1).collect::<Vec<_>>());
            assert_eq!(ranked.scores, want.iter().map(|c| c.0).collect::<Vec<_>>());
            assert_eq!(
                (ranked.scene_min, ranked.scene_max),
                (f32::NEG_INFINITY, f32::INFINITY)
            );
        }
        // Without the infinities the bounds are the finite extremes, NaN still ignored.
        let finite: Vec<f32> = scores
            .iter()
            .map(|s| if s.is_infinite() { 0.0 } else { *s })
            .collect();
        let shared = SharedCut::default();
        let mut pool = Pool::new(Some(3), f32::NEG_INFINITY, &shared);
        pool.offer(0, &finite);
        let plain = finite
            .iter()
            .filter(|s| !s.is_nan())
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(lo, hi), &s| {
                (lo.min(s), hi.max(s))
            });
        let ranked = pool.finish();
        assert_eq!((ranked.scene_min, ranked.scene_max), plain);
    }
}
