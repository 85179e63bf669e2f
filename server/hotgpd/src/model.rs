//! One model as the server holds it: its definition ([`Meta`]), its counters (`Stats`,
//! readable without loading it), and once loaded its data and the version rollouts are
//! served from ([`Model`]).

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::time::Instant;

use arc_swap::ArcSwap;
use hotgp_model::model::{Dims, HotGpModel};
use hotgp_model::normalize::Transitions;
use prost::Message;
use tokio::sync::oneshot;

use crate::array;
use crate::error::ServiceError;
use crate::fitqueue::FitQueue;
use crate::modelconf::ModelSettings;
use crate::pb;
use crate::report;
use crate::storage::{now_unix, BatchRow, ModelRow};

/// All transitions a model keeps (at most its `max_transitions`, oldest first),
/// row-major, in commit order.
#[derive(Default)]
pub(crate) struct Data {
    pub(crate) rows: usize,
    pub(crate) states: Vec<f64>,
    pub(crate) actions: Vec<f64>,
    pub(crate) next_states: Vec<f64>,
    pub(crate) rewards: Vec<f64>,
    /// Rows dropped from the front so far.
    pub(crate) evicted: u64,
}

impl Data {
    pub(crate) fn append(&mut self, b: &Batch) {
        self.rows += b.rows;
        self.states.extend_from_slice(&b.states);
        self.actions.extend_from_slice(&b.actions);
        self.next_states.extend_from_slice(&b.next_states);
        self.rewards.extend_from_slice(&b.rewards);
    }

    /// Drops the oldest `k ≤ rows` rows.
    pub(crate) fn evict_front(&mut self, k: usize, dims: Dims) {
        let k = k.min(self.rows);
        self.states.drain(..k * dims.state);
        self.actions.drain(..k * dims.action);
        self.next_states.drain(..k * dims.state);
        self.rewards.drain(..k);
        self.rows -= k;
        self.evicted += k as u64;
    }

    pub(crate) fn to_transitions(&self, dims: Dims) -> Transitions {
        Transitions {
            states: array::to_mat(self.rows, dims.state, &self.states),
            actions: array::to_mat(self.rows, dims.action, &self.actions),
            next_states: array::to_mat(self.rows, dims.state, &self.next_states),
            rewards: self.rewards.clone(),
        }
    }
}

/// A validated transitions batch.
pub(crate) struct Batch {
    pub(crate) rows: usize,
    pub(crate) dims: Dims,
    pub(crate) states: Vec<f64>,
    pub(crate) actions: Vec<f64>,
    pub(crate) next_states: Vec<f64>,
    pub(crate) rewards: Vec<f64>,
}

impl Batch {
    pub(crate) fn to_row(&self) -> BatchRow {
        BatchRow {
            rows: self.rows,
            states: array::f64s_to_le_bytes(&self.states),
            actions: array::f64s_to_le_bytes(&self.actions),
            next_states: array::f64s_to_le_bytes(&self.next_states),
            rewards: array::f64s_to_le_bytes(&self.rewards),
        }
    }

    pub(crate) fn from_row(b: &BatchRow, dims: Dims) -> Result<Self, String> {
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

/// What a fit request gets: the version served after the fit, and its report or error.
#[derive(Debug)]
pub struct FitOutcome {
    pub version: u64,
    pub result: Result<pb::FitReport, ServiceError>,
}

/// One request waiting for a fit.
pub(crate) struct FitWaiter {
    pub(crate) from_scratch: bool,
    pub(crate) queued_at: Instant,
    pub(crate) reply: oneshot::Sender<FitOutcome>,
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
    pub(crate) fn new(name: &str, dims: Dims, settings: ModelSettings, default_rule: pb::Rule) -> Self {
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

    pub(crate) fn row(&self) -> ModelRow {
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
    pub(crate) fn row_bytes(&self) -> u64 {
        (8 * (2 * self.dims.state + self.dims.action + 1)) as u64
    }
}

/// A uid no other model of this server has had (random; 0 is kept for models from
/// before uids).
pub(crate) fn fresh_uid() -> u64 {
    loop {
        let u: u64 = rand::random();
        if u != 0 {
            return u;
        }
    }
}

/// A model's counters, read by the listing without loading the model or taking its lock.
#[derive(Debug, Default)]
pub(crate) struct Stats {
    pub(crate) rows: AtomicU64,
    pub(crate) evicted: AtomicU64,
    pub(crate) version: AtomicU64,
    pub(crate) snapshot_bytes: AtomicU64,
    /// f64 seconds since the epoch, as bits.
    pub(crate) last_used: AtomicU64,
    pub(crate) loaded: AtomicBool,
    /// Committed to the database (false while its create commits).
    pub(crate) live: AtomicBool,
    /// Deleted: a fit still holding the model must not run.
    pub(crate) deleted: AtomicBool,
    /// What its last load could not restore, one problem after another ("" when nothing
    /// was lost): for the status, and for the listing, which does not load the model.
    pub(crate) recovery: Mutex<String>,
}

impl Stats {
    pub(crate) fn touch(&self) {
        self.last_used.store(now_unix().to_bits(), Ordering::Relaxed);
    }

    pub(crate) fn last_used(&self) -> f64 {
        f64::from_bits(self.last_used.load(Ordering::Relaxed))
    }

    pub(crate) fn recovery(&self) -> String {
        lock(&self.recovery).clone()
    }
}

/// One loaded model: its definition, its data, and the version rollouts are served from.
pub struct Model {
    pub meta: Arc<Meta>,
    pub(crate) stats: Arc<Stats>,
    /// Held across the SQLite commit of a batch so memory and disk keep the same order.
    pub(crate) data: Mutex<Data>,
    /// The immutable version rollouts read; a fit swaps in a new one when done.
    pub(crate) current: ArcSwap<HotGpModel>,
    pub(crate) fits: Mutex<FitQueue<FitWaiter>>,
    /// What its load from SQLite could not restore (empty: everything).
    pub(crate) recovery: Recovery,
}

/// What a model's load found damaged (see `storage`'s module docs) beyond its note, which
/// is in [`Stats::recovery`] (the listing reads it there too).
#[derive(Clone, Debug, Default)]
pub(crate) struct Recovery {
    /// The version of a stored snapshot that could not be restored (0: none). The model
    /// is served unfitted until its next fit, which is version `lost_version + 1`.
    pub(crate) lost_version: u64,
}

impl Recovery {
    /// The load's `note` as a status served from `version` shows it.
    fn status_note(&self, note: String, version: u64) -> String {
        if version < self.lost_version {
            format!(
                "{note}; serving unfitted until the next fit, which will be version {}",
                self.lost_version + 1
            )
        } else {
            note
        }
    }
}

/// Locks a mutex whose holder panicked anyway: every critical section here leaves the
/// protected value consistent at each step (appends after a successful commit).
pub(crate) fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Model {
    pub(crate) fn new(meta: Arc<Meta>, stats: Arc<Stats>, model: HotGpModel, data: Data) -> Self {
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

    pub fn status(&self) -> pb::ModelStatus {
        // Both under the fits lock, which a fit holds to swap its version in and stop
        // `fitting` (see `crate::fitworker`): never the new version with its fit running.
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
            recovery: self.recovery.status_note(self.stats.recovery(), current.version()),
            acknowledged_version: current.version().max(self.recovery.lost_version),
        }
    }
}
