//! The registry: every stored model has a `Slot` in a map behind a read-write lock,
//! made at start from the database's index alone. A model's data and weights are loaded
//! by its first request and leave memory again after `idle_unload_secs` without one
//! ([`Registry::unload_idle`]).
//!
//! The map's lock is only ever held to look up, insert or remove a slot, never across
//! I/O: a create inserts a placeholder slot, commits the model to SQLite holding only that
//! slot's own lock (so requests for other models never wait on the fsync), then fills it
//! in; a delete commits holding only its slot's lock. Lock order: a slot's lock before the
//! map's, never the other way round.

use std::collections::HashMap;
use std::sync::atomic::Ordering;
use std::sync::{Arc, Mutex, RwLock};
use std::time::Instant;

use hotgp_model::model::{Dims, HotGpModel};
use prost::Message;

use crate::error::ServiceError;
use crate::model::{lock, Batch, Data, Meta, Model, Recovery, Stats};
use crate::modelconf::ModelSettings;
use crate::pb::{self, ErrorCode};
use crate::storage::{now_unix, Store};

/// Where a slot's model is.
enum SlotState {
    /// A create is committing it (its creator holds the slot's lock meanwhile).
    Creating,
    /// In the database only.
    Unloaded,
    Loaded(Arc<Model>),
    /// Deleted, or its create failed; no longer in the registry.
    Gone,
}

/// A registry entry: what is known without loading the model, and the model if loaded.
struct Slot {
    meta: Arc<Meta>,
    stats: Arc<Stats>,
    state: Mutex<SlotState>,
}

impl Slot {
    fn info(&self) -> pb::ModelInfo {
        let s = &self.stats;
        let rows = s.rows.load(Ordering::Relaxed);
        let evicted = s.evicted.load(Ordering::Relaxed);
        pb::ModelInfo {
            model: self.meta.name.clone(),
            state_dim: self.meta.dims.state as u32,
            action_dim: self.meta.dims.action as u32,
            num_transitions: rows,
            version: s.version.load(Ordering::Relaxed),
            created_unix: self.meta.created_unix,
            last_used_unix: s.last_used(),
            bytes: rows * self.meta.row_bytes() + s.snapshot_bytes.load(Ordering::Relaxed),
            loaded: s.loaded.load(Ordering::Relaxed),
            num_evicted: evicted,
            num_received: rows + evicted,
            recovery: s.recovery(),
        }
    }
}

/// The stored models by name, loaded on demand from the [`Store`].
pub struct Registry {
    store: Arc<Store>,
    models: RwLock<HashMap<String, Arc<Slot>>>,
    max_models: usize,
}

impl Registry {
    /// The registry of every model in `store`'s index (definitions and counters; no data,
    /// no snapshot). A model whose stored definition does not parse is logged and left on
    /// disk, untouched; the others are served.
    pub fn open(store: Arc<Store>, max_models: usize) -> anyhow::Result<Self> {
        let mut models = HashMap::new();
        let index = store.index().map_err(|e| {
            // Not even the model definitions: nothing can be served from this data dir.
            anyhow::anyhow!(
                "{}: the models table is unreadable ({e}); nothing can be served from it: restore the data dir from a copy, or move it away to start empty",
                store.path().display()
            )
        })?;
        // What the data dir holds, in one line (damage is logged per model above/below).
        tracing::info!(
            database = %store.path().display(),
            models = index.len(),
            transitions = index.iter().map(|e| e.rows).sum::<u64>(),
            fitted = index.iter().filter(|e| e.version > 0).count(),
            unreadable_counters = index.iter().filter(|e| e.damage.is_some()).count(),
            "found in the data dir"
        );
        for entry in index {
            let row = &entry.row;
            let settings = match ModelSettings::parse(&row.config_json) {
                Ok(s) => s,
                Err(e) => {
                    tracing::error!(model = %row.name, "stored config does not parse ({e}); not serving it");
                    continue;
                }
            };
            let default_rule = match pb::Rule::decode(&row.default_rule[..]) {
                Ok(r) => r,
                Err(e) => {
                    tracing::error!(model = %row.name, "stored default rule does not decode ({e}); not serving it");
                    continue;
                }
            };
            let meta = Meta {
                name: row.name.clone(),
                dims: Dims {
                    state: row.state_dim,
                    action: row.action_dim,
                },
                config_json: settings.to_json(),
                settings,
                default_rule,
                uid: row.uid,
                created_unix: entry.created_unix,
            };
            if let Some(damage) = &entry.damage {
                tracing::error!(model = %row.name, "its counters are unreadable ({damage}); its load will keep what is intact");
            }
            let stats = Stats::default();
            stats.rows.store(entry.rows, Ordering::Relaxed);
            stats.evicted.store(entry.evicted, Ordering::Relaxed);
            stats.version.store(entry.version, Ordering::Relaxed);
            let data_bytes = entry.rows * meta.row_bytes();
            stats
                .snapshot_bytes
                .store(entry.bytes.saturating_sub(data_bytes), Ordering::Relaxed);
            stats.last_used.store(entry.last_used_unix.to_bits(), Ordering::Relaxed);
            stats.live.store(true, Ordering::Relaxed);
            let slot = Slot {
                meta: Arc::new(meta),
                stats: Arc::new(stats),
                state: Mutex::new(SlotState::Unloaded),
            };
            models.insert(row.name.clone(), Arc::new(slot));
        }
        Ok(Self {
            store,
            models: RwLock::new(models),
            max_models,
        })
    }

    fn slot(&self, name: &str) -> Option<Arc<Slot>> {
        self.models.read().unwrap_or_else(|p| p.into_inner()).get(name).cloned()
    }

    fn slots(&self) -> Vec<Arc<Slot>> {
        self.models
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .cloned()
            .collect()
    }

    /// Removes `slot` from the registry if it is still the entry of its name (the caller
    /// holds the slot's lock: slot before map).
    fn remove_slot(&self, slot: &Arc<Slot>) {
        let mut models = self.models.write().unwrap_or_else(|p| p.into_inner());
        if models.get(&slot.meta.name).is_some_and(|s| Arc::ptr_eq(s, slot)) {
            models.remove(&slot.meta.name);
        }
    }

    /// The definition of `name` if it is stored (never loads the model).
    pub fn meta(&self, name: &str) -> Option<Arc<Meta>> {
        self.slot(name).map(|s| Arc::clone(&s.meta))
    }

    /// The current version of `name`, 0 if unknown (never loads the model).
    pub fn version_of(&self, name: &str) -> u64 {
        self.slot(name).map_or(0, |s| s.stats.version.load(Ordering::Relaxed))
    }

    /// The model, loading it from SQLite if it is not in memory; `None` if there is none
    /// of that name. Counts as a use of the model (idle unloading).
    pub fn acquire(&self, name: &str) -> Result<Option<Arc<Model>>, ServiceError> {
        loop {
            let Some(slot) = self.slot(name) else {
                return Ok(None);
            };
            slot.stats.touch();
            let mut state = lock(&slot.state);
            match &*state {
                SlotState::Loaded(m) => return Ok(Some(Arc::clone(m))),
                SlotState::Unloaded => {
                    let model = Arc::new(self.load(&slot)?);
                    *state = SlotState::Loaded(Arc::clone(&model));
                    slot.stats.loaded.store(true, Ordering::Relaxed);
                    return Ok(Some(model));
                }
                // Whoever set Gone took the slot out of the registry before letting go of
                // its lock: look again.
                SlotState::Gone => continue,
                // Only seen if a creator panicked while holding the lock.
                SlotState::Creating => {
                    *state = SlotState::Gone;
                    self.remove_slot(&slot);
                }
            }
        }
    }

    /// The names of the stored models, sorted (not a create still committing).
    pub fn names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .models
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .iter()
            .filter(|(_, slot)| slot.stats.live.load(Ordering::Relaxed))
            .map(|(name, _)| name.clone())
            .collect();
        names.sort();
        names
    }

    /// The stored models whose names `keep` accepts, sorted by name, from the index only
    /// (no model is loaded or counted as used).
    pub fn infos(&self, keep: &dyn Fn(&str) -> bool) -> Vec<pb::ModelInfo> {
        // A placeholder of a create still committing is not a model yet.
        let mut models: Vec<pb::ModelInfo> = self
            .slots()
            .iter()
            .filter(|s| s.stats.live.load(Ordering::Relaxed) && keep(&s.meta.name))
            .map(|s| s.info())
            .collect();
        models.sort_by(|a, b| a.model.cmp(&b.model));
        models
    }

    /// Builds a slot's model from SQLite: its intact batches and last snapshot. What is
    /// damaged (an unreadable or CRC-failing batch or snapshot, a snapshot this build
    /// cannot decode) is logged as an error, left out and named in the model's status; the
    /// rest is served.
    fn load(&self, slot: &Slot) -> Result<Model, ServiceError> {
        let meta = &slot.meta;
        let started = Instant::now();
        let stored = self.store.load(&meta.name, meta.uid)?;
        let dims = meta.dims;
        let mut problems = stored.problems;
        let mut lost_version = stored.lost_snapshot;
        let restored = match &stored.snapshot {
            None => None,
            Some((version, bytes)) => {
                slot.stats.snapshot_bytes.store(bytes.len() as u64, Ordering::Relaxed);
                match HotGpModel::from_bytes(bytes) {
                    Ok(m) if m.dims() == dims && m.version() == *version => Some(m),
                    Ok(m) => {
                        problems.push(format!(
                            "the snapshot of version {version} holds a {}x{} model of version {}",
                            m.dims().state,
                            m.dims().action,
                            m.version()
                        ));
                        lost_version = *version;
                        None
                    }
                    // Keep serving the data (a refit recovers) rather than refusing it.
                    Err(e) => {
                        problems.push(format!("the snapshot of version {version} does not decode ({e})"));
                        lost_version = *version;
                        None
                    }
                }
            }
        };
        let hot = match restored {
            Some(m) => m,
            None => HotGpModel::new(dims, meta.settings.model.clone())?,
        };
        let mut data = Data {
            evicted: stored.evicted,
            ..Data::default()
        };
        for (i, b) in stored.batches.iter().enumerate() {
            match Batch::from_row(b, dims) {
                Ok(batch) => data.append(&batch),
                Err(e) => problems.push(format!("stored batch {i} is malformed ({e})")),
            }
        }
        let note = problems.join("; ");
        if !problems.is_empty() {
            tracing::error!(
                model = %meta.name,
                transitions = data.rows,
                lost_batches = stored.lost_batches,
                lost_rows_known = stored.lost_rows,
                lost_version,
                "restored with damage: {note}"
            );
        }
        tracing::info!(
            model = %meta.name,
            transitions = data.rows,
            version = hot.version(),
            seconds = started.elapsed().as_secs_f64(),
            "loaded"
        );
        *lock(&slot.stats.recovery) = note;
        let mut model = Model::new(Arc::clone(&slot.meta), Arc::clone(&slot.stats), hot, data);
        model.recovery = Recovery { lost_version };
        Ok(model)
    }

    /// Unloads every model that no request used for `idle_secs` and that no request or
    /// fit holds now (its data and weights are in SQLite: a later request loads them
    /// back). Returns how many were unloaded.
    pub fn unload_idle(&self, idle_secs: f64) -> usize {
        let now = now_unix();
        let mut unloaded = 0;
        for slot in self.slots() {
            if now - slot.stats.last_used() < idle_secs {
                continue;
            }
            // A slot being loaded, created or deleted is in use.
            let Ok(mut state) = slot.state.try_lock() else {
                continue;
            };
            let idle = matches!(&*state, SlotState::Loaded(m) if Arc::strong_count(m) == 1 && !m.fitting());
            if idle {
                *state = SlotState::Unloaded;
                slot.stats.loaded.store(false, Ordering::Relaxed);
                drop(state);
                self.persist_last_used(&slot);
                tracing::debug!(model = %slot.meta.name, "unloaded (idle)");
                unloaded += 1;
            }
        }
        unloaded
    }

    fn persist_last_used(&self, slot: &Slot) {
        if let Err(e) = self.store.touch(&slot.meta.name, slot.meta.uid, slot.stats.last_used()) {
            tracing::warn!(model = %slot.meta.name, "recording the last-used time: {e}");
        }
    }

    /// Records every model's last-used time (at shutdown).
    pub fn persist_all_last_used(&self) {
        for slot in self.slots() {
            self.persist_last_used(&slot);
        }
    }

    /// Registers a new model in a placeholder slot, runs `durable` (the SQLite commit)
    /// holding only that slot's lock, and then serves the model; on failure the
    /// placeholder goes away. `Ok(None)`: a model of that name appeared meanwhile (the
    /// caller looks again). TOO_MANY_MODELS at the registry's limit.
    pub fn create_with<T>(
        &self,
        meta: Meta,
        hot: HotGpModel,
        durable: impl FnOnce(&Model) -> Result<T, ServiceError>,
    ) -> Result<Option<(Arc<Model>, T)>, ServiceError> {
        let name = meta.name.clone();
        let slot = Arc::new(Slot {
            meta: Arc::new(meta),
            stats: Arc::new(Stats::default()),
            state: Mutex::new(SlotState::Creating),
        });
        slot.stats.touch();
        let mut state = lock(&slot.state);
        {
            let mut models = self.models.write().unwrap_or_else(|p| p.into_inner());
            if models.contains_key(&name) {
                return Ok(None);
            }
            if models.len() >= self.max_models {
                return Err(ServiceError::new(
                    ErrorCode::TooManyModels,
                    format!(
                        "this server stores {} models, its limit (--max-models); delete some first",
                        models.len()
                    ),
                ));
            }
            models.insert(name, Arc::clone(&slot));
        }
        let model = Arc::new(Model::new(
            Arc::clone(&slot.meta),
            Arc::clone(&slot.stats),
            hot,
            Data::default(),
        ));
        match durable(&model) {
            Ok(t) => {
                *state = SlotState::Loaded(Arc::clone(&model));
                slot.stats.loaded.store(true, Ordering::Relaxed);
                slot.stats.live.store(true, Ordering::Relaxed);
                Ok(Some((model, t)))
            }
            Err(e) => {
                *state = SlotState::Gone;
                self.remove_slot(&slot);
                Err(e)
            }
        }
    }

    /// Deletes the model durably (its rows, snapshot and definition in one transaction),
    /// holding only its own slot's lock across the commit, then drops it from the
    /// registry; returns the transitions removed. A fit still running on it fails instead
    /// of writing a snapshot.
    pub fn delete(&self, name: &str) -> Result<u64, ServiceError> {
        loop {
            let slot = self.slot(name).ok_or_else(|| ServiceError::unknown_model(name))?;
            let mut state = lock(&slot.state);
            match *state {
                SlotState::Gone => continue,
                // Only seen if a creator panicked while holding the lock.
                SlotState::Creating => {
                    *state = SlotState::Gone;
                    self.remove_slot(&slot);
                    continue;
                }
                SlotState::Loaded(_) | SlotState::Unloaded => {}
            }
            let removed = self.store.delete_model(name, slot.meta.uid)?;
            slot.stats.deleted.store(true, Ordering::Relaxed);
            slot.stats.loaded.store(false, Ordering::Relaxed);
            slot.stats.live.store(false, Ordering::Relaxed);
            *state = SlotState::Gone;
            self.remove_slot(&slot);
            return Ok(removed);
        }
    }
}
