//! Decoded models of recently used objects within a byte budget: the least recently used goes
//! first. A model larger than the whole budget is still kept (alone), so that its object keeps
//! answering at warm speed.
//!
//! Invalidation and loading race: a load that started before an invalidation must not insert
//! what it read. Every invalidation bumps an epoch; [`ModelCache::insert`] takes the epoch seen
//! before the load and refuses when it moved.

use std::collections::{BTreeMap, HashMap};
use std::sync::{Arc, Mutex};

/// One cached model.
struct Entry<M> {
    model: Arc<M>,
    model_version: u64,
    bytes: usize,
    last_used: u64,
}

struct State<M> {
    entries: HashMap<String, Entry<M>>,
    /// `last_used` → object id, oldest first.
    by_use: BTreeMap<u64, String>,
    tick: u64,
    bytes: usize,
    epoch: u64,
}

/// What an insert or invalidation did, for the metrics.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub(crate) struct CacheChange {
    /// Models dropped to stay within the budget.
    pub evicted: usize,
}

/// The cache; cheap operations under one short lock, never held across `.await`.
pub(crate) struct ModelCache<M> {
    budget_bytes: usize,
    state: Mutex<State<M>>,
}

impl<M> ModelCache<M> {
    /// An empty cache holding at most `budget_bytes` of models (soft for a single model).
    pub fn new(budget_bytes: usize) -> Self {
        Self {
            budget_bytes,
            state: Mutex::new(State {
                entries: HashMap::new(),
                by_use: BTreeMap::new(),
                tick: 0,
                bytes: 0,
                epoch: 0,
            }),
        }
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State<M>> {
        self.state.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// The model and its version, marking it used.
    pub fn get(&self, object_id: &str) -> Option<(Arc<M>, u64)> {
        let mut s = self.lock();
        s.tick += 1;
        let tick = s.tick;
        let (model, version, old) = {
            let e = s.entries.get_mut(object_id)?;
            let old = std::mem::replace(&mut e.last_used, tick);
            (e.model.clone(), e.model_version, old)
        };
        s.by_use.remove(&old);
        s.by_use.insert(tick, object_id.to_owned());
        Some((model, version))
    }

    /// The epoch to pass to [`ModelCache::insert`] after a load.
    pub fn epoch(&self) -> u64 {
        self.lock().epoch
    }

    /// Caches a model loaded while the epoch was `epoch`; refused (returns `None`) when an
    /// invalidation happened since or a newer version is cached.
    pub fn insert(
        &self,
        object_id: &str,
        model: Arc<M>,
        model_version: u64,
        bytes: usize,
        epoch: u64,
    ) -> Option<CacheChange> {
        let mut s = self.lock();
        if s.epoch != epoch {
            return None;
        }
        if let Some(e) = s.entries.get(object_id) {
            if e.model_version >= model_version {
                return None;
            }
        }
        remove(&mut s, object_id);
        s.tick += 1;
        let tick = s.tick;
        s.entries.insert(
            object_id.to_owned(),
            Entry {
                model,
                model_version,
                bytes,
                last_used: tick,
            },
        );
        s.by_use.insert(tick, object_id.to_owned());
        s.bytes += bytes;
        let mut change = CacheChange::default();
        while s.bytes > self.budget_bytes && s.entries.len() > 1 {
            let (_, oldest) = s.by_use.pop_first().expect("entries and by_use agree");
            if let Some(e) = s.entries.remove(&oldest) {
                s.bytes -= e.bytes;
                change.evicted += 1;
            }
        }
        Some(change)
    }

    /// Drops the object's model unless it is at least `model_version` (`None`: drop any).
    pub fn invalidate(&self, object_id: &str, keep_from_version: Option<u64>) {
        let mut s = self.lock();
        s.epoch += 1;
        let stale = s
            .entries
            .get(object_id)
            .is_some_and(|e| keep_from_version.is_none_or(|v| e.model_version < v));
        if stale {
            remove(&mut s, object_id);
        }
    }

    /// Drops every model.
    pub fn clear(&self) {
        let mut s = self.lock();
        s.epoch += 1;
        s.entries.clear();
        s.by_use.clear();
        s.bytes = 0;
    }

    /// (models, bytes) held.
    pub fn usage(&self) -> (usize, usize) {
        let s = self.lock();
        (s.entries.len(), s.bytes)
    }
}

fn remove<M>(s: &mut State<M>, object_id: &str) {
    if let Some(e) = s.entries.remove(object_id) {
        s.by_use.remove(&e.last_used);
        s.bytes -= e.bytes;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn least_recently_used_goes_first() {
        let c = ModelCache::new(250);
        let e = c.epoch();
        c.insert("a", Arc::new(1), 1, 100, e).unwrap();
        c.insert("b", Arc::new(2), 1, 100, e).unwrap();
        assert!(c.get("a").is_some()); // b is now the oldest
        let change = c.insert("c", Arc::new(3), 1, 100, e).unwrap();
        assert_eq!(change.evicted, 1);
        assert!(c.get("b").is_none());
        assert!(c.get("a").is_some() && c.get("c").is_some());
        assert_eq!(c.usage(), (2, 200));
    }

    #[test]
    fn a_model_over_budget_stays_alone() {
        let c = ModelCache::new(50);
        let e = c.epoch();
        c.insert("a", Arc::new(1), 1, 10, e).unwrap();
        c.insert("big", Arc::new(2), 1, 100, e).unwrap();
        assert_eq!(c.usage(), (1, 100));
        assert!(c.get("big").is_some());
    }

    #[test]
    fn a_load_that_raced_an_invalidation_is_refused() {
        let c = ModelCache::new(1000);
        let before = c.epoch();
        c.invalidate("a", None);
        assert!(c.insert("a", Arc::new(1), 3, 10, before).is_none());
        assert!(c.get("a").is_none());
    }

    #[test]
    fn invalidation_keeps_a_model_as_new_as_announced() {
        let c = ModelCache::new(1000);
        c.insert("a", Arc::new(1), 4, 10, c.epoch()).unwrap();
        c.invalidate("a", Some(4));
        assert_eq!(c.get("a").unwrap().1, 4);
        c.invalidate("a", Some(5));
        assert!(c.get("a").is_none());
        c.insert("a", Arc::new(1), 5, 10, c.epoch()).unwrap();
        assert!(c.insert("a", Arc::new(1), 4, 10, c.epoch()).is_none());
        c.clear();
        assert_eq!(c.usage(), (0, 0));
    }
}
