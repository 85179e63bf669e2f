//! The request handlers, independent of Zenoh: bytes in, a response message out.
//!
//! Every handler here blocks (SQLite commits, model math); the server calls them from
//! blocking threads. A fit runs on a worker thread that holds one of the global fit slots
//! (see [`Service::fit`]) and answers through a oneshot channel, so no thread waits on it
//! except its own.
//!
//! **The registry.** Every stored model has a `Slot` in a map behind a read-write lock,
//! made at start from the database's index alone: a model's data and weights are loaded
//! by its first request and leave memory again after `idle_unload_secs` without one
//! ([`Service::unload_idle`]). The map's lock is only ever held to look up, insert or
//! remove a slot, never across I/O: a create inserts a placeholder slot, commits the model
//! to SQLite holding only that slot's own lock (so requests for other models never wait
//! on the fsync), then fills it in. Lock order: a slot's lock before the map's, never the
//! other way round.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::Instant;

use arc_swap::ArcSwap;
use hotgp_model::model::{Dims, HotGpModel, Rollout, RolloutRule};
use hotgp_model::normalize::Transitions;
use prost::Message;
use tokio::sync::oneshot;

use crate::array::{self, ArrayView};
use crate::config::Limits;
use crate::error::ServiceError;
use crate::fitqueue::FitQueue;
use crate::gate::{Admission, FitSlots, Gate};
use crate::modelconf::{needs_full_cov, ModelSettings};
use crate::pb::{self, ErrorCode};
use crate::report;
use crate::rules;
use crate::storage::{now_unix, BatchRow, Eviction, ModelRow, Store};

/// The operations on one model, one queryable each: `<prefix>/<model>/<op>`. (Listing
/// is not per model: `<prefix>/list`, see [`list_key`].)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Create,
    Transitions,
    Fit,
    Rollout,
    Status,
    Delete,
}

impl Op {
    pub const ALL: [Op; 6] = [
        Op::Create,
        Op::Transitions,
        Op::Fit,
        Op::Rollout,
        Op::Status,
        Op::Delete,
    ];

    pub fn as_str(self) -> &'static str {
        match self {
            Op::Create => "create",
            Op::Transitions => "transitions",
            Op::Fit => "fit",
            Op::Rollout => "rollout",
            Op::Status => "status",
            Op::Delete => "delete",
        }
    }

    fn parse(s: &str) -> Option<Op> {
        Op::ALL.into_iter().find(|op| op.as_str() == s)
    }
}

/// The key of the model listing: `<prefix>/list` (two chunks, so it never parses as a
/// model's `<prefix>/<model>/<op>`).
pub fn list_key(prefix: &str) -> String {
    format!("{prefix}/list")
}

/// Model names are one key-expression chunk with no wildcard or special characters.
pub fn valid_model_name(name: &str) -> bool {
    (1..=64).contains(&name.len())
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || matches!(b, b'_' | b'.' | b'-'))
}

/// Splits `<prefix>/<model>/<op>`; anything else is BAD_KEY.
pub fn parse_key<'k>(prefix: &str, key: &'k str) -> Result<(&'k str, Op), ServiceError> {
    let bad = || {
        ServiceError::new(
            ErrorCode::BadKey,
            format!("key {key:?} is not {prefix}/<model>/<operation> or {prefix}/list"),
        )
    };
    let rest = key
        .strip_prefix(prefix)
        .and_then(|r| r.strip_prefix('/'))
        .ok_or_else(bad)?;
    let (model, op) = rest.split_once('/').ok_or_else(bad)?;
    let op = Op::parse(op).ok_or_else(bad)?;
    if !valid_model_name(model) {
        return Err(ServiceError::new(
            ErrorCode::BadKey,
            format!("model name {model:?} must match [A-Za-z0-9_.-]{{1,64}}"),
        ));
    }
    Ok((model, op))
}

/// All transitions a model keeps (at most its `max_transitions`, oldest first),
/// row-major, in commit order.
#[derive(Default)]
struct Data {
    rows: usize,
    states: Vec<f64>,
    actions: Vec<f64>,
    next_states: Vec<f64>,
    rewards: Vec<f64>,
    /// Rows dropped from the front so far.
    evicted: u64,
}

impl Data {
    fn append(&mut self, b: &Batch) {
        self.rows += b.rows;
        self.states.extend_from_slice(&b.states);
        self.actions.extend_from_slice(&b.actions);
        self.next_states.extend_from_slice(&b.next_states);
        self.rewards.extend_from_slice(&b.rewards);
    }

    /// Drops the oldest `k ≤ rows` rows.
    fn evict_front(&mut self, k: usize, dims: Dims) {
        let k = k.min(self.rows);
        self.states.drain(..k * dims.state);
        self.actions.drain(..k * dims.action);
        self.next_states.drain(..k * dims.state);
        self.rewards.drain(..k);
        self.rows -= k;
        self.evicted += k as u64;
    }

    fn to_transitions(&self, dims: Dims) -> Transitions {
        Transitions {
            states: array::to_mat(self.rows, dims.state, &self.states),
            actions: array::to_mat(self.rows, dims.action, &self.actions),
            next_states: array::to_mat(self.rows, dims.state, &self.next_states),
            rewards: self.rewards.clone(),
        }
    }
}

/// A validated transitions batch.
struct Batch {
    rows: usize,
    dims: Dims,
    states: Vec<f64>,
    actions: Vec<f64>,
    next_states: Vec<f64>,
    rewards: Vec<f64>,
}

impl Batch {
    fn to_row(&self) -> BatchRow {
        BatchRow {
            rows: self.rows,
            states: array::f64s_to_le_bytes(&self.states),
            actions: array::f64s_to_le_bytes(&self.actions),
            next_states: array::f64s_to_le_bytes(&self.next_states),
            rewards: array::f64s_to_le_bytes(&self.rewards),
        }
    }

    fn from_row(b: &BatchRow, dims: Dims) -> Result<Self, String> {
        let batch = Self {
            rows: b.rows,
            dims,
            states: array::le_bytes_to_f64s(&b.states),
            actions: array::le_bytes_to_f64s(&b.actions),
            next_states: array::le_bytes_to_f64s(&b.next_states),
            rewards: array::le_bytes_to_f64s(&b.rewards),
        };
        let ok = batch.states.len() == b.rows * dims.state
            && batch.actions.len() == b.rows * dims.action
            && batch.next_states.len() == b.rows * dims.state
            && batch.rewards.len() == b.rows;
        if ok {
            Ok(batch)
        } else {
            Err(format!("a stored batch of {} rows has inconsistent blob sizes", b.rows))
        }
    }
}

/// One request waiting for a fit.
struct FitWaiter {
    from_scratch: bool,
    queued_at: Instant,
    reply: oneshot::Sender<pb::FitResponse>,
}

/// What defines a model apart from its data and weights; fixed at creation.
#[derive(Debug)]
pub struct Meta {
    pub name: String,
    pub dims: Dims,
    pub settings: ModelSettings,
    /// The resolved config as JSON (every default filled in).
    pub config_json: String,
    pub default_rule: pb::Rule,
    /// Tells this model from one of the same name created after a delete.
    pub uid: u64,
    pub created_unix: f64,
}

impl Meta {
    fn new(name: &str, dims: Dims, settings: ModelSettings, default_rule: pb::Rule) -> Self {
        Self {
            name: name.to_string(),
            dims,
            config_json: settings.to_json(),
            settings,
            default_rule,
            uid: fresh_uid(),
            created_unix: now_unix(),
        }
    }

    fn row(&self) -> ModelRow {
        ModelRow {
            name: self.name.clone(),
            state_dim: self.dims.state,
            action_dim: self.dims.action,
            config_json: self.config_json.clone(),
            default_rule: self.default_rule.encode_to_vec(),
            uid: self.uid,
        }
    }

    /// Bytes of one stored transition (states, actions, next states, reward).
    fn row_bytes(&self) -> u64 {
        (8 * (2 * self.dims.state + self.dims.action + 1)) as u64
    }
}

/// A uid no other model of this server has had (random; 0 is kept for models from
/// before uids).
fn fresh_uid() -> u64 {
    loop {
        let u: u64 = rand::random();
        if u != 0 {
            return u;
        }
    }
}

/// A model's counters, read by the listing without loading the model or taking its lock.
#[derive(Debug, Default)]
struct Stats {
    rows: AtomicU64,
    evicted: AtomicU64,
    version: AtomicU64,
    snapshot_bytes: AtomicU64,
    /// f64 seconds since the epoch, as bits.
    last_used: AtomicU64,
    loaded: AtomicBool,
    /// Committed to the database (false while its create commits).
    live: AtomicBool,
    /// Deleted: a fit still holding the model must not run.
    deleted: AtomicBool,
}

impl Stats {
    fn touch(&self) {
        self.last_used.store(now_unix().to_bits(), Ordering::Relaxed);
    }

    fn last_used(&self) -> f64 {
        f64::from_bits(self.last_used.load(Ordering::Relaxed))
    }
}

/// One loaded model: its definition, its data, and the version rollouts are served from.
pub struct Model {
    pub meta: Arc<Meta>,
    stats: Arc<Stats>,
    /// Held across the SQLite commit of a batch so memory and disk keep the same order.
    data: Mutex<Data>,
    /// The immutable version rollouts read; a fit swaps in a new one when done.
    current: ArcSwap<HotGpModel>,
    fits: Mutex<FitQueue<FitWaiter>>,
    /// What its load from SQLite could not restore (empty: everything).
    recovery: Recovery,
}

/// What a model's load found damaged (see `storage`'s module docs), shown in its status.
#[derive(Clone, Debug, Default)]
struct Recovery {
    /// One line per problem, for the status and the log.
    note: String,
    /// The version of a stored snapshot that could not be restored (0: none). The model
    /// is served unfitted until its next fit, which is version `lost_version + 1`.
    lost_version: u64,
}

impl Recovery {
    /// The note for a status served from `version`.
    fn status_note(&self, version: u64) -> String {
        if version < self.lost_version {
            format!(
                "{}; serving unfitted until the next fit, which will be version {}",
                self.note,
                self.lost_version + 1
            )
        } else {
            self.note.clone()
        }
    }
}

/// Locks a mutex whose holder panicked anyway: every critical section here leaves the
/// protected value consistent at each step (appends after a successful commit).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Model {
    fn new(meta: Arc<Meta>, stats: Arc<Stats>, model: HotGpModel, data: Data) -> Self {
        stats.version.store(model.version(), Ordering::Relaxed);
        stats.rows.store(data.rows as u64, Ordering::Relaxed);
        stats.evicted.store(data.evicted, Ordering::Relaxed);
        Self {
            meta,
            stats,
            data: Mutex::new(data),
            current: ArcSwap::from_pointee(model),
            fits: Mutex::new(FitQueue::default()),
            recovery: Recovery::default(),
        }
    }

    pub fn name(&self) -> &str {
        &self.meta.name
    }

    pub fn dims(&self) -> Dims {
        self.meta.dims
    }

    /// The version rollouts are served from now.
    pub fn current(&self) -> Arc<HotGpModel> {
        self.current.load_full()
    }

    pub fn version(&self) -> u64 {
        self.current.load().version()
    }

    pub fn num_transitions(&self) -> usize {
        lock(&self.data).rows
    }

    pub fn fitting(&self) -> bool {
        lock(&self.fits).is_running()
    }

    /// `k` states and actions of stored transitions (rows chosen by the caller).
    pub fn sample_inputs(&self, rows: &[usize]) -> (Vec<f64>, Vec<f64>) {
        let data = lock(&self.data);
        let (d, m) = (self.meta.dims.state, self.meta.dims.action);
        let mut s = Vec::with_capacity(rows.len() * d);
        let mut a = Vec::with_capacity(rows.len() * m);
        for &i in rows {
            s.extend_from_slice(&data.states[i * d..(i + 1) * d]);
            a.extend_from_slice(&data.actions[i * m..(i + 1) * m]);
        }
        (s, a)
    }

    fn status(&self) -> pb::ModelStatus {
        // Both under the fits lock, which a fit holds to swap its version in and stop
        // `fitting` (see `Service::fit_model`): never the new version with its fit running.
        let (current, fitting) = {
            let fits = lock(&self.fits);
            (self.current(), fits.is_running())
        };
        let (rows, evicted) = {
            let data = lock(&self.data);
            (data.rows as u64, data.evicted)
        };
        pb::ModelStatus {
            model: self.meta.name.clone(),
            state_dim: self.meta.dims.state as u32,
            action_dim: self.meta.dims.action as u32,
            num_transitions: rows,
            version: current.version(),
            fitting,
            last_fit: current.last_report().map(report::to_pb),
            config_json: self.meta.config_json.clone(),
            default_rule: Some(self.meta.default_rule),
            num_evicted: evicted,
            num_received: rows + evicted,
            server_build: crate::BUILD.to_string(),
            recovery: self.recovery.status_note(current.version()),
            acknowledged_version: current.version().max(self.recovery.lost_version),
        }
    }
}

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
        }
    }
}

/// The models and their storage.
pub struct Service {
    store: Store,
    limits: Limits,
    models: RwLock<HashMap<String, Arc<Slot>>>,
    fit_slots: FitSlots<Arc<Model>>,
    rollouts: Gate,
}

/// Runs `f`, turning a panic (a bug: inputs are validated first) into an INTERNAL error so
/// the request still gets its one reply.
fn guarded<T>(what: &str, f: impl FnOnce() -> Result<T, ServiceError>) -> Result<T, ServiceError> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_default();
            tracing::error!("panic in {what}: {msg}");
            Err(ServiceError::internal(format!("{what} panicked: {msg}")))
        }
    }
}

/// Decodes a request; garbage is DECODE.
fn decode<M: Message + Default>(payload: &[u8], what: &str) -> Result<M, ServiceError> {
    M::decode(payload).map_err(|e| ServiceError::decode(format!("not a valid {what}: {e}")))
}

impl Service {
    /// Opens the data directory and reads the index of its models (definitions and
    /// counters; no data, no snapshot: a model is loaded by its first request).
    pub fn open(data_dir: &Path, limits: Limits) -> anyhow::Result<Self> {
        let store = Store::open(data_dir)?;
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
                    // Keep serving the others; this one stays on disk, untouched.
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
            fit_slots: FitSlots::new(limits.max_concurrent_fits, limits.max_queued_fits),
            rollouts: Gate::new("rollouts", limits.max_concurrent_rollouts, limits.max_queued_rollouts),
            limits,
            models: RwLock::new(models),
        })
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    pub fn limits(&self) -> &Limits {
        &self.limits
    }

    /// The rollout slots (tests fill them to show BUSY).
    pub fn rollout_gate(&self) -> &Gate {
        &self.rollouts
    }

    /// `(running, waiting)` fits.
    pub fn fit_load(&self) -> (usize, usize) {
        self.fit_slots.load()
    }

    fn slot(&self, name: &str) -> Option<Arc<Slot>> {
        self.models.read().unwrap_or_else(|p| p.into_inner()).get(name).cloned()
    }

    /// Removes `slot` from the registry if it is still the entry of its name (the caller
    /// holds the slot's lock: slot before map).
    fn remove_slot(&self, slot: &Arc<Slot>) {
        let mut models = self.models.write().unwrap_or_else(|p| p.into_inner());
        if models.get(&slot.meta.name).is_some_and(|s| Arc::ptr_eq(s, slot)) {
            models.remove(&slot.meta.name);
        }
    }

    /// The model, loading it from SQLite if it is not in memory; `None` if there is none
    /// of that name. Counts as a use of the model (idle unloading).
    fn acquire(&self, name: &str) -> Result<Option<Arc<Model>>, ServiceError> {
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

    /// The model named `name`, or UNKNOWN_MODEL.
    fn lookup(&self, name: &str) -> Result<Arc<Model>, ServiceError> {
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
        self.acquire(name)?.ok_or_else(|| ServiceError::unknown_model(name))
    }

    /// The model named `name` if it exists (loaded if needed).
    pub fn model(&self, name: &str) -> Option<Arc<Model>> {
        self.acquire(name).ok().flatten()
    }

    /// The names of the stored models, sorted (not a create still committing).
    pub fn model_names(&self) -> Vec<String> {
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
        let mut recovery = Recovery {
            note: String::new(),
            lost_version,
        };
        if !problems.is_empty() {
            recovery.note = problems.join("; ");
            tracing::error!(
                model = %meta.name,
                transitions = data.rows,
                lost_batches = stored.lost_batches,
                lost_rows_known = stored.lost_rows,
                lost_version,
                "restored with damage: {}",
                recovery.note
            );
        }
        tracing::info!(
            model = %meta.name,
            transitions = data.rows,
            version = hot.version(),
            seconds = started.elapsed().as_secs_f64(),
            "loaded"
        );
        let mut model = Model::new(Arc::clone(&slot.meta), Arc::clone(&slot.stats), hot, data);
        model.recovery = recovery;
        Ok(model)
    }

    /// Unloads every model that no request used for `idle_secs` and that no request or
    /// fit holds now (its data and weights are in SQLite: a later request loads them
    /// back). Returns how many were unloaded.
    pub fn unload_idle(&self, idle_secs: f64) -> usize {
        let now = now_unix();
        let slots: Vec<Arc<Slot>> = self
            .models
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .cloned()
            .collect();
        let mut unloaded = 0;
        for slot in slots {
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
        let slots: Vec<Arc<Slot>> = self
            .models
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .values()
            .cloned()
            .collect();
        for slot in slots {
            self.persist_last_used(&slot);
        }
    }

    fn check_request(&self, payload: &[u8]) -> Result<(), ServiceError> {
        check_request_size(payload.len(), &self.limits)
    }

    fn check_rows(&self, rows: usize) -> Result<(), ServiceError> {
        if rows == 0 {
            return Err(ServiceError::new(ErrorCode::EmptyBatch, "the batch has no rows"));
        }
        if rows > self.limits.max_batch {
            return Err(ServiceError::new(
                ErrorCode::BatchTooLarge,
                format!(
                    "{rows} rows exceed this server's limit of {} (--max-batch)",
                    self.limits.max_batch
                ),
            ));
        }
        Ok(())
    }

    /// The current version of `name`, 0 if unknown (never loads the model).
    fn version_of(&self, name: &str) -> u64 {
        self.slot(name).map_or(0, |s| s.stats.version.load(Ordering::Relaxed))
    }

    /// Registers a new model in a placeholder slot, runs `durable` (the SQLite commit)
    /// holding only that slot's lock, and then serves the model; on failure the
    /// placeholder goes away. `Ok(None)`: a model of that name appeared meanwhile (the
    /// caller looks again).
    fn create_with<T>(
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
            if models.len() >= self.limits.max_models {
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

    // ---- create ----------------------------------------------------------------------

    pub fn create(&self, name: &str, payload: &[u8]) -> pb::CreateResponse {
        let result = guarded("create", || self.try_create(name, payload));
        let (result, version) = match result {
            Ok(r) => {
                let v = r.status.as_ref().map_or(0, |s| s.version);
                (pb::create_response::Result::Ok(r), v)
            }
            Err(e) => (pb::create_response::Result::Error(e.to_pb()), self.version_of(name)),
        };
        pb::CreateResponse {
            version,
            result: Some(result),
        }
    }

    fn try_create(&self, name: &str, payload: &[u8]) -> Result<pb::CreateResult, ServiceError> {
        self.check_request(payload)?;
        let req: pb::CreateRequest = decode(payload, "CreateRequest")?;
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
        if req.state_dim == 0 {
            return Err(ServiceError::invalid("state_dim must be at least 1"));
        }
        let settings = ModelSettings::parse(&req.config_json)?;
        let default_rule = rules::resolve(req.default_rule.as_ref(), &rules::default_rule());
        self.check_rule(&rules::to_model(&default_rule)?)?;
        let dims = Dims {
            state: req.state_dim as usize,
            action: req.action_dim as usize,
        };
        // Sizes first: nothing below allocates more than the limits allow.
        self.limits.check_model(dims, &settings)?;
        loop {
            if let Some(slot) = self.slot(name) {
                let m = &slot.meta;
                let mut diffs = Vec::new();
                if m.dims != dims {
                    diffs.push(format!(
                        "dims {}x{} vs {}x{}",
                        m.dims.state, m.dims.action, dims.state, dims.action
                    ));
                }
                if m.settings != settings {
                    diffs.push("config".to_string());
                }
                if m.default_rule != default_rule {
                    diffs.push("default_rule".to_string());
                }
                if !diffs.is_empty() {
                    return Err(ServiceError::new(
                        ErrorCode::AlreadyExists,
                        format!("model {name:?} exists with a different {}", diffs.join(", ")),
                    ));
                }
                match self.acquire(name)? {
                    Some(model) if Arc::ptr_eq(&model.meta, &slot.meta) => {
                        return Ok(pb::CreateResult {
                            created: false,
                            status: Some(model.status()),
                        })
                    }
                    // Deleted (or replaced) meanwhile: start over.
                    _ => continue,
                }
            }
            let hot = HotGpModel::new(dims, settings.model.clone())?;
            let meta = Meta::new(name, dims, settings.clone(), default_rule);
            let created = self.create_with(meta, hot, |model| {
                self.store.create_model(&model.meta.row())?;
                Ok(())
            })?;
            if let Some((model, ())) = created {
                tracing::info!(
                    model = name,
                    state_dim = dims.state,
                    action_dim = dims.action,
                    "created"
                );
                return Ok(pb::CreateResult {
                    created: true,
                    status: Some(model.status()),
                });
            }
        }
    }

    // ---- transitions -----------------------------------------------------------------

    pub fn transitions(&self, name: &str, payload: &[u8]) -> pb::TransitionsResponse {
        let result = guarded("transitions", || self.try_transitions(name, payload));
        let version = self.version_of(name);
        pb::TransitionsResponse {
            version,
            result: Some(match result {
                Ok(r) => pb::transitions_response::Result::Ok(r),
                Err(e) => pb::transitions_response::Result::Error(e.to_pb()),
            }),
        }
    }

    fn validate_batch(&self, req: &pb::TransitionsRequest) -> Result<Batch, ServiceError> {
        let s = array::matrix(req.states.as_ref(), "states")?;
        let a = array::matrix(req.actions.as_ref(), "actions")?;
        let s2 = array::matrix(req.next_states.as_ref(), "next_states")?;
        let r = array::vector(req.rewards.as_ref(), "rewards")?;
        let n = s.rows;
        for (what, v) in [("actions", &a), ("next_states", &s2), ("rewards", &r)] {
            if v.rows != n {
                return Err(ServiceError::dimension(format!(
                    "{what} has {} rows, states has {n}",
                    v.rows
                )));
            }
        }
        if s.cols == 0 {
            return Err(ServiceError::dimension("states must have at least one column"));
        }
        if s2.cols != s.cols {
            return Err(ServiceError::dimension(format!(
                "next_states has {} columns, states has {}",
                s2.cols, s.cols
            )));
        }
        self.check_rows(n)?;
        let decode = |v: &ArrayView<'_>, what: &str| -> Result<Vec<f64>, ServiceError> {
            let x = v.to_f64s();
            array::check_finite(&x, what)?;
            Ok(x)
        };
        Ok(Batch {
            rows: n,
            dims: Dims {
                state: s.cols,
                action: a.cols,
            },
            states: decode(&s, "states")?,
            actions: decode(&a, "actions")?,
            next_states: decode(&s2, "next_states")?,
            rewards: decode(&r, "rewards")?,
        })
    }

    fn try_transitions(&self, name: &str, payload: &[u8]) -> Result<pb::TransitionsResult, ServiceError> {
        self.check_request(payload)?;
        let req: pb::TransitionsRequest = decode(payload, "TransitionsRequest")?;
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
        let batch = self.validate_batch(&req)?;
        let row = batch.to_row();
        loop {
            if let Some(model) = self.acquire(name)? {
                return self.append(&model, &batch, &row);
            }
            // Unknown model: create it with defaults and this batch in one transaction;
            // two first batches racing for one name create it once (the loser appends).
            let settings = ModelSettings::default();
            self.limits.check_model(batch.dims, &settings)?;
            let hot = HotGpModel::new(batch.dims, settings.model.clone())?;
            let meta = Meta::new(name, batch.dims, settings, rules::default_rule());
            let created = self.create_with(meta, hot, |model| {
                let create = model.meta.row();
                self.commit(model, Some(&create), &batch, &row, true)
            })?;
            if let Some((_, result)) = created {
                tracing::info!(
                    model = name,
                    state_dim = batch.dims.state,
                    action_dim = batch.dims.action,
                    "created by its first transitions batch"
                );
                return Ok(result);
            }
        }
    }

    fn append(&self, model: &Model, batch: &Batch, row: &BatchRow) -> Result<pb::TransitionsResult, ServiceError> {
        let dims = model.meta.dims;
        if batch.dims != dims {
            return Err(ServiceError::dimension(format!(
                "batch is {}x{} (state x action), model {:?} is {}x{}",
                batch.dims.state, batch.dims.action, model.meta.name, dims.state, dims.action
            )));
        }
        self.commit(model, None, batch, row, false)
    }

    /// Commit (with the eviction of the oldest rows past the model's capacity), then (only
    /// then) make the batch visible to fits.
    fn commit(
        &self,
        model: &Model,
        create: Option<&ModelRow>,
        batch: &Batch,
        row: &BatchRow,
        created: bool,
    ) -> Result<pb::TransitionsResult, ServiceError> {
        let meta = &model.meta;
        let mut data = lock(&model.data);
        let over = (data.rows + batch.rows).saturating_sub(meta.settings.max_transitions);
        let evict = (over > 0).then_some(Eviction {
            rows: over,
            state_dim: meta.dims.state,
            action_dim: meta.dims.action,
        });
        self.store.append_batch(&meta.name, meta.uid, create, row, evict)?;
        data.append(batch);
        data.evict_front(over, meta.dims);
        model.stats.rows.store(data.rows as u64, Ordering::Relaxed);
        model.stats.evicted.store(data.evicted, Ordering::Relaxed);
        Ok(pb::TransitionsResult {
            accepted: batch.rows as u64,
            num_transitions: data.rows as u64,
            created,
            num_evicted: data.evicted,
            num_received: data.rows as u64 + data.evicted,
        })
    }

    // ---- fit -------------------------------------------------------------------------

    /// Queues a fit. The returned receiver gets the response when the fit that answers
    /// this request is done; an immediate error comes back as `Err`.
    ///
    /// One fit per model runs at a time, requests arriving meanwhile are answered by the
    /// next one ([`FitQueue`]); over all models at most `max_concurrent_fits` run, and at
    /// most `max_queued_fits` models wait for a slot; past that the request is BUSY.
    pub fn fit(
        self: &Arc<Self>,
        name: &str,
        payload: &[u8],
    ) -> Result<oneshot::Receiver<pb::FitResponse>, Box<pb::FitResponse>> {
        let response = |e: ServiceError| pb::FitResponse {
            version: self.version_of(name),
            result: Some(pb::fit_response::Result::Error(e.to_pb())),
        };
        // Boxed: the response is large and this is the rare path.
        let fail = |e: ServiceError| Box::new(response(e));
        self.check_request(payload).map_err(fail)?;
        let req: pb::FitRequest = decode(payload, "FitRequest").map_err(fail)?;
        let model = self.lookup(name).map_err(fail)?;
        let (tx, rx) = oneshot::channel();
        let start = lock(&model.fits).push(FitWaiter {
            from_scratch: req.from_scratch,
            queued_at: Instant::now(),
            reply: tx,
        });
        if start {
            match self.fit_slots.admit(Arc::clone(&model)) {
                Admission::Run => self.spawn_fit_worker(model),
                Admission::Queued => {}
                Admission::Busy => {
                    let (running, waiting) = self.fit_slots.load();
                    let err = ServiceError::new(
                        ErrorCode::Busy,
                        format!(
                            "{running} fits running and {waiting} models waiting to fit (the most this \
                             server allows, --max-concurrent-fits / --max-queued-fits); retry later"
                        ),
                    );
                    Self::answer_all(&model, &err, self.version_of(name));
                }
            }
        }
        Ok(rx)
    }

    /// Answers every request waiting on `model`'s fits with `err` and marks it idle.
    fn answer_all(model: &Model, err: &ServiceError, version: u64) {
        let mut q = lock(&model.fits);
        while let Some(batch) = q.next_batch() {
            for w in batch {
                let _ = w.reply.send(pb::FitResponse {
                    version,
                    result: Some(pb::fit_response::Result::Error(err.to_pb())),
                });
            }
        }
    }

    fn spawn_fit_worker(self: &Arc<Self>, model: Arc<Model>) {
        let service = Arc::clone(self);
        let name = model.meta.name.clone();
        let worker = Arc::clone(&model);
        let spawned = std::thread::Builder::new()
            .name(format!("fit-{name}"))
            .spawn(move || service.fit_worker(worker));
        if let Err(e) = spawned {
            // Nobody will serve the queue: answer everyone waiting, give the slot back.
            let err = ServiceError::internal(format!("cannot start a fit thread: {e}"));
            Self::answer_all(&model, &err, model.version());
            while let Some(next) = self.fit_slots.next() {
                Self::answer_all(&next, &err, next.version());
            }
        }
    }

    /// Holds a fit slot: runs the fits of `model` until no request waits, then those of
    /// the next model waiting for a slot, until none does.
    fn fit_worker(&self, mut model: Arc<Model>) {
        loop {
            self.fit_model(&model);
            match self.fit_slots.next() {
                Some(next) => model = next,
                None => return,
            }
        }
    }

    /// Runs fits for `model` until no request waits.
    fn fit_model(&self, model: &Model) {
        let Some(mut waiters) = lock(&model.fits).next_batch() else {
            return;
        };
        loop {
            let started = Instant::now();
            let from_scratch = waiters.iter().any(|w| w.from_scratch);
            let outcome = guarded("fit", || self.fit_once(model, from_scratch));
            // Swap the new version in and take the next batch (or clear `fitting`) under
            // one lock, before replying: a status (which reads both under it) never shows
            // this finished fit running, neither after its reply nor with its new version.
            let (outcome, next) = {
                let mut fits = lock(&model.fits);
                let outcome = outcome.map(|(report, fitted)| {
                    model.stats.version.store(fitted.version(), Ordering::Relaxed);
                    model.current.store(Arc::new(fitted));
                    report
                });
                (outcome, fits.next_batch())
            };
            let version = model.version();
            for w in waiters {
                let result = match &outcome {
                    Ok(r) => {
                        let mut r = r.clone();
                        r.seconds_queued = started.saturating_duration_since(w.queued_at).as_secs_f64();
                        pb::fit_response::Result::Ok(r)
                    }
                    Err(e) => pb::fit_response::Result::Error(e.to_pb()),
                };
                // The requester may have gone (shutdown); nothing to do then.
                let _ = w.reply.send(pb::FitResponse {
                    version,
                    result: Some(result),
                });
            }
            match next {
                Some(batch) => waiters = batch,
                None => return,
            }
        }
    }

    /// One fit on all data committed so far: fit a copy and persist it; the caller swaps
    /// it in.
    fn fit_once(&self, model: &Model, from_scratch: bool) -> Result<(pb::FitReport, HotGpModel), ServiceError> {
        if model.stats.deleted.load(Ordering::Relaxed) {
            return Err(ServiceError::unknown_model(&model.meta.name));
        }
        let data = lock(&model.data).to_transitions(model.meta.dims);
        let current = model.current();
        let mut next = if from_scratch {
            current.fresh()?
        } else {
            (*current).clone()
        };
        drop(current);
        // After a lost snapshot the count goes on from the version that was acknowledged.
        if next.version() < model.recovery.lost_version {
            next = next.continuing_from(model.recovery.lost_version);
        }
        let report = next.fit(&data)?;
        drop(data);
        let bytes = next.to_bytes()?;
        // Persist before serving, so a served version is always a recoverable one.
        self.store
            .put_snapshot(&model.meta.name, model.meta.uid, next.version(), &bytes)?;
        model.stats.snapshot_bytes.store(bytes.len() as u64, Ordering::Relaxed);
        tracing::info!(
            model = %model.meta.name,
            version = report.version,
            transitions = report.num_transitions,
            seconds = report.seconds,
            "fitted"
        );
        Ok((report::to_pb(&report), next))
    }

    // ---- rollout ---------------------------------------------------------------------

    pub fn rollout(&self, name: &str, payload: &[u8]) -> pb::RolloutResponse {
        let mut version = 0;
        let result = guarded("rollout", || self.try_rollout(name, payload, &mut version));
        pb::RolloutResponse {
            version: if version == 0 { self.version_of(name) } else { version },
            result: Some(match result {
                Ok(r) => pb::rollout_response::Result::Ok(r),
                Err(e) => pb::rollout_response::Result::Error(e.to_pb()),
            }),
        }
    }

    /// The cost knobs of a rule against the limits.
    fn check_rule(&self, rule: &RolloutRule) -> Result<(), ServiceError> {
        match rule {
            RolloutRule::HucrlSearch { num_samples, .. } => self.limits.check_rule_cost(*num_samples),
            RolloutRule::Draw(_) => Ok(()),
        }
    }

    fn try_rollout(&self, name: &str, payload: &[u8], version: &mut u64) -> Result<pb::RolloutResult, ServiceError> {
        self.check_request(payload)?;
        // A slot first: at most max_concurrent_rollouts compute, max_queued_rollouts wait.
        let _permit = self.rollouts.enter()?;
        let req: pb::RolloutRequest = decode(payload, "RolloutRequest")?;
        let model = self.lookup(name)?;
        // Pin the version first: the reply names the version that computed it.
        let current = model.current();
        *version = current.version();
        let dims = model.meta.dims;
        let s = array::matrix(req.states.as_ref(), "states")?;
        let a = array::matrix(req.actions.as_ref(), "actions")?;
        let (d, m) = (dims.state, dims.action);
        if s.cols != d || a.cols != m {
            return Err(ServiceError::dimension(format!(
                "states x actions columns are {}x{}, model {name:?} is {d}x{m}",
                s.cols, a.cols
            )));
        }
        if a.rows != s.rows {
            return Err(ServiceError::dimension(format!(
                "actions has {} rows, states has {}",
                a.rows, s.rows
            )));
        }
        let n = s.rows;
        self.check_rows(n)?;
        let rule = rules::to_model(&rules::resolve(req.rule.as_ref(), &model.meta.default_rule))?;
        self.check_rule(&rule)?;
        // Memory and reply size, before anything is computed.
        let full_cov = req.return_prediction || needs_full_cov(&rule);
        let work = Limits::rollout_bytes(n, dims, full_cov, req.return_prediction);
        if work > self.limits.max_rollout_bytes {
            return Err(ServiceError::new(
                ErrorCode::BatchTooLarge,
                format!(
                    "a rollout of {n} rows at state_dim {d}{} needs about {work} bytes, over this server's \
                     limit of {} (--max-rollout-bytes); send fewer rows",
                    if full_cov { " with the full covariance" } else { "" },
                    self.limits.max_rollout_bytes
                ),
            ));
        }
        let reply = Limits::rollout_reply_bytes(n, dims, req.return_prediction);
        if reply > self.limits.max_reply_bytes {
            return Err(reply_too_large(reply, self.limits.max_reply_bytes));
        }
        let states = s.to_f64s();
        array::check_finite(&states, "states")?;
        let actions = a.to_f64s();
        array::check_finite(&actions, "actions")?;
        let eta = if rules::needs_eta(&rule) {
            let e = array::matrix(req.eta.as_ref(), "eta")?;
            if e.rows != n || e.cols != d {
                return Err(ServiceError::dimension(format!(
                    "eta is {}x{}, expected {n}x{d}",
                    e.rows, e.cols
                )));
            }
            let eta = e.to_f64s();
            array::check_finite(&eta, "eta")?;
            Some(eta)
        } else {
            None
        };
        if current.version() == 0 {
            return Err(ServiceError::new(
                ErrorCode::NotFitted,
                format!("model {name:?} has not been fitted yet"),
            ));
        }
        let sm = array::to_mat(n, d, &states);
        let am = array::to_mat(n, m, &actions);
        drop((states, actions));
        let Rollout {
            next_states,
            rewards,
            prediction,
        } = current.rollout(
            sm.as_ref(),
            am.as_ref(),
            &rule,
            eta.as_deref(),
            req.seed,
            req.return_prediction,
        )?;
        let t = dims.output();
        let (mean, cov) = match prediction {
            Some(p) => (
                Some(array::encode(&p.mean, &[n, t])),
                Some(array::encode(&p.cov, &[n, t, t])),
            ),
            None => (None, None),
        };
        Ok(pb::RolloutResult {
            next_states: Some(array::encode_mat(&next_states)),
            rewards: Some(array::encode(&rewards, &[n])),
            mean,
            cov,
        })
    }

    // ---- status, delete, list --------------------------------------------------------

    pub fn status(&self, name: &str, payload: &[u8]) -> pb::StatusResponse {
        let result = self
            .check_request(payload)
            .and_then(|()| decode::<pb::StatusRequest>(payload, "StatusRequest"))
            .and_then(|_| self.lookup(name));
        match result {
            Ok(model) => {
                let status = model.status();
                pb::StatusResponse {
                    version: status.version,
                    result: Some(pb::status_response::Result::Ok(status)),
                }
            }
            Err(e) => pb::StatusResponse {
                version: 0,
                result: Some(pb::status_response::Result::Error(e.to_pb())),
            },
        }
    }

    pub fn delete(&self, name: &str, payload: &[u8]) -> pb::DeleteResponse {
        let version = self.version_of(name);
        let result = guarded("delete", || self.try_delete(name, payload));
        pb::DeleteResponse {
            version,
            result: Some(match result {
                Ok(r) => pb::delete_response::Result::Ok(r),
                Err(e) => pb::delete_response::Result::Error(e.to_pb()),
            }),
        }
    }

    /// Deletes the model durably (its rows, snapshot and definition in one transaction),
    /// holding only its own slot's lock across the commit, then drops it from the
    /// registry. A fit still running on it fails instead of writing a snapshot.
    fn try_delete(&self, name: &str, payload: &[u8]) -> Result<pb::DeleteResult, ServiceError> {
        self.check_request(payload)?;
        decode::<pb::DeleteRequest>(payload, "DeleteRequest")?;
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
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
            drop(state);
            tracing::info!(model = name, transitions = removed, "deleted");
            return Ok(pb::DeleteResult {
                num_transitions: removed,
            });
        }
    }

    /// Every stored model, sorted by name ([`Service::list_where`] keeping all).
    pub fn list(&self, payload: &[u8]) -> pb::ListResponse {
        self.list_where(payload, &|_| true)
    }

    /// The stored models whose names `keep` accepts (a daemon lists only the models it
    /// owns under the listing's prefix), sorted by name. Reads the index only: no model
    /// is loaded or counted as used.
    pub fn list_where(&self, payload: &[u8], keep: &dyn Fn(&str) -> bool) -> pb::ListResponse {
        let result = self
            .check_request(payload)
            .and_then(|()| decode::<pb::ListRequest>(payload, "ListRequest"));
        match result {
            Ok(_) => {
                let slots: Vec<Arc<Slot>> = self
                    .models
                    .read()
                    .unwrap_or_else(|p| p.into_inner())
                    .values()
                    .cloned()
                    .collect();
                // A placeholder of a create still committing is not a model yet.
                let mut models: Vec<pb::ModelInfo> = slots
                    .iter()
                    .filter(|s| s.stats.live.load(Ordering::Relaxed) && keep(&s.meta.name))
                    .map(|s| s.info())
                    .collect();
                models.sort_by(|a, b| a.model.cmp(&b.model));
                pb::ListResponse {
                    version: 0,
                    result: Some(pb::list_response::Result::Ok(pb::ModelList { models })),
                }
            }
            Err(e) => pb::ListResponse {
                version: 0,
                result: Some(pb::list_response::Result::Error(e.to_pb())),
            },
        }
    }

    /// Any synchronous operation, encoded (within the reply limit). `Op::Fit` is not one
    /// (see [`Service::fit`]).
    pub fn handle_sync(&self, op: Op, name: &str, payload: &[u8]) -> Vec<u8> {
        let limit = self.limits.max_reply_bytes;
        match op {
            Op::Create => encode_within(Some(op), &self.create(name, payload), limit),
            Op::Transitions => encode_within(Some(op), &self.transitions(name, payload), limit),
            Op::Rollout => encode_within(Some(op), &self.rollout(name, payload), limit),
            Op::Status => encode_within(Some(op), &self.status(name, payload), limit),
            Op::Delete => encode_within(Some(op), &self.delete(name, payload), limit),
            Op::Fit => pb::FitResponse {
                version: self.version_of(name),
                result: Some(pb::fit_response::Result::Error(
                    ServiceError::internal("fit is not synchronous").to_pb(),
                )),
            }
            .encode_to_vec(),
        }
    }

    /// The listing of the models `keep` accepts, encoded (within the reply limit).
    pub fn handle_list(&self, payload: &[u8], keep: &dyn Fn(&str) -> bool) -> Vec<u8> {
        encode_within(None, &self.list_where(payload, keep), self.limits.max_reply_bytes)
    }

    /// A fit response, encoded (within the reply limit).
    pub fn encode_fit(&self, resp: &pb::FitResponse) -> Vec<u8> {
        encode_within(Some(Op::Fit), resp, self.limits.max_reply_bytes)
    }

    /// An error reply for `op` (a bad key, or a failure before the handler ran).
    pub fn error_reply(op: Option<Op>, err: &ServiceError) -> Vec<u8> {
        let e = err.to_pb();
        match op {
            Some(Op::Create) => pb::CreateResponse {
                version: 0,
                result: Some(pb::create_response::Result::Error(e)),
            }
            .encode_to_vec(),
            Some(Op::Transitions) => pb::TransitionsResponse {
                version: 0,
                result: Some(pb::transitions_response::Result::Error(e)),
            }
            .encode_to_vec(),
            Some(Op::Fit) => pb::FitResponse {
                version: 0,
                result: Some(pb::fit_response::Result::Error(e)),
            }
            .encode_to_vec(),
            Some(Op::Rollout) => pb::RolloutResponse {
                version: 0,
                result: Some(pb::rollout_response::Result::Error(e)),
            }
            .encode_to_vec(),
            Some(Op::Delete) => pb::DeleteResponse {
                version: 0,
                result: Some(pb::delete_response::Result::Error(e)),
            }
            .encode_to_vec(),
            // Every response has version = 1 and the error at field 3: a StatusResponse
            // decodes as any of them (the listing's too).
            Some(Op::Status) | None => pb::StatusResponse {
                version: 0,
                result: Some(pb::status_response::Result::Error(e)),
            }
            .encode_to_vec(),
        }
    }
}

/// REQUEST_TOO_LARGE past `limits.max_request_bytes` (checked on the raw payload, before
/// it is copied or decoded).
pub fn check_request_size(len: usize, limits: &Limits) -> Result<(), ServiceError> {
    if len > limits.max_request_bytes {
        Err(ServiceError::new(
            ErrorCode::RequestTooLarge,
            format!(
                "the request has {len} bytes, over this server's limit of {} (--max-request-bytes); \
                 send fewer rows per request",
                limits.max_request_bytes
            ),
        ))
    } else {
        Ok(())
    }
}

fn reply_too_large(bytes: usize, limit: usize) -> ServiceError {
    ServiceError::new(
        ErrorCode::ReplyTooLarge,
        format!(
            "the reply would have {bytes} bytes, over this server's limit of {limit} (--max-reply-bytes, \
             and Zenoh's transport/link/rx/max_message_size); ask for fewer rows or no prediction"
        ),
    )
}

/// `msg` encoded, or a REPLY_TOO_LARGE error reply if its exact encoded size is past
/// `limit` (checked before encoding, so nothing that large is allocated again).
fn encode_within<M: Message>(op: Option<Op>, msg: &M, limit: usize) -> Vec<u8> {
    let len = msg.encoded_len();
    if len > limit {
        Service::error_reply(op, &reply_too_large(len, limit))
    } else {
        msg.encode_to_vec()
    }
}
