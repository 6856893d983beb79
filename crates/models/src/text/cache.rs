//! A bounded cache of text embeddings keyed by canonical text. Robots repeat the same few
//! prompts, and an encode of a real tower costs milliseconds to tens of milliseconds.
//!
//! Eviction is approximate LRU: each entry remembers the tick it was last used at; when the
//! map outgrows its bound, the older half goes. That costs O(n) once per n/2 inserts,
//! so O(1) amortised, with no lock beyond dashmap's shards.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};

use dashmap::DashMap;

pub struct EmbeddingCache {
    capacity: usize,
    entries: DashMap<String, (Arc<[f32]>, AtomicU64)>,
    clock: AtomicU64,
    hits: AtomicU64,
    misses: AtomicU64,
}

impl EmbeddingCache {
    /// A cache of at most `capacity` embeddings (0 disables it).
    pub fn new(capacity: usize) -> EmbeddingCache {
        EmbeddingCache {
            capacity,
            entries: DashMap::new(),
            clock: AtomicU64::new(0),
            hits: AtomicU64::new(0),
            misses: AtomicU64::new(0),
        }
    }

    pub fn get(&self, key: &str) -> Option<Arc<[f32]>> {
        let tick = self.clock.fetch_add(1, Ordering::Relaxed);
        match self.entries.get(key) {
            Some(entry) => {
                entry.1.store(tick, Ordering::Relaxed);
                self.hits.fetch_add(1, Ordering::Relaxed);
                Some(entry.0.clone())
            }
            None => {
                self.misses.fetch_add(1, Ordering::Relaxed);
                None
            }
        }
    }

    pub fn insert(&self, key: String, embedding: &[f32]) {
        if self.capacity == 0 {
            return;
        }
        let tick = self.clock.fetch_add(1, Ordering::Relaxed);
        self.entries
            .insert(key, (embedding.into(), AtomicU64::new(tick)));
        if self.entries.len() > self.capacity {
            self.evict_older_half();
        }
    }

    fn evict_older_half(&self) {
        let mut ticks: Vec<u64> = self
            .entries
            .iter()
            .map(|e| e.1.load(Ordering::Relaxed))
            .collect();
        let keep = self.capacity / 2;
        if ticks.len() <= keep {
            return;
        }
        let cut = ticks.len() - keep;
        let (_, &mut threshold, _) = ticks.select_nth_unstable(cut - 1);
        self.entries
            .retain(|_, v| v.1.load(Ordering::Relaxed) > threshold);
    }

    pub fn len(&self) -> usize {
        self.entries.len()
    }

    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// (hits, misses) since start.
    pub fn stats(&self) -> (u64, u64) {
        (
            self.hits.load(Ordering::Relaxed),
            self.misses.load(Ordering::Relaxed),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stays_bounded_and_keeps_recent_entries() {
        let cache = EmbeddingCache::new(10);
        for i in 0..10 {
            cache.insert(format!("t{i}"), &[i as f32]);
        }
        // Touch t0 so it is the most recent, then overflow.
        assert_eq!(&*cache.get("t0").unwrap(), &[0.0]);
        cache.insert("t10".into(), &[10.0]);
        assert!(cache.len() <= 10, "{} entries", cache.len());
        assert!(cache.get("t0").is_some(), "recently used entry was evicted");
        assert!(cache.get("t10").is_some(), "newest entry was evicted");
        assert!(cache.get("t1").is_none(), "oldest entry survived");
        for i in 0..1000 {
            cache.insert(format!("u{i}"), &[0.0]);
            assert!(cache.len() <= 10);
        }
        let (hits, misses) = cache.stats();
        assert_eq!((hits, misses), (3, 1));
    }

    #[test]
    fn zero_capacity_caches_nothing() {
        let cache = EmbeddingCache::new(0);
        cache.insert("a".into(), &[1.0]);
        assert!(cache.get("a").is_none());
    }
}
