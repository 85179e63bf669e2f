//! The request handlers, independent of Zenoh: bytes in, a response message out.
//!
//! Every handler here blocks (SQLite commits, model math); the server calls them from
//! blocking threads. A fit runs on a worker thread per model (see [`Service::fit`]) and
//! answers through a oneshot channel, so no thread waits on it except its own.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;
use std::sync::{Arc, Mutex, MutexGuard, RwLock};
use std::time::Instant;

use arc_swap::ArcSwap;
use hotgp_model::model::{Dims, HotGpModel, ModelConfig, Rollout};
use hotgp_model::normalize::Transitions;
use prost::Message;
use tokio::sync::oneshot;

use crate::array::{self, ArrayView};
use crate::error::ServiceError;
use crate::fitqueue::FitQueue;
use crate::pb::{self, ErrorCode};
use crate::report;
use crate::rules;
use crate::storage::{BatchRow, ModelRow, Store};

/// The operations, one queryable each: `<prefix>/<model>/<op>`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Op {
    Create,
    Transitions,
    Fit,
    Rollout,
    Status,
}

impl Op {
    pub const ALL: [Op; 5] = [Op::Create, Op::Transitions, Op::Fit, Op::Rollout, Op::Status];

    pub fn as_str(self) -> &'static str {
        match self {
            Op::Create => "create",
            Op::Transitions => "transitions",
            Op::Fit => "fit",
            Op::Rollout => "rollout",
            Op::Status => "status",
        }
    }

    fn parse(s: &str) -> Option<Op> {
        Op::ALL.into_iter().find(|op| op.as_str() == s)
    }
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
            format!("key {key:?} is not {prefix}/<model>/<operation>"),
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

/// Decodes a request; garbage is DECODE.
fn decode<M: Message + Default>(payload: &[u8], what: &str) -> Result<M, ServiceError> {
    M::decode(payload).map_err(|e| ServiceError::decode(format!("not a valid {what}: {e}")))
}

/// Parses a `ModelConfig`, rejecting unknown keys at every level: serde's
/// `deny_unknown_fields` is not on every nested config struct, and a misspelt key that
/// silently falls back to its default is the worst kind of config bug.
pub fn parse_config(json: &str) -> Result<ModelConfig, ServiceError> {
    let invalid = |e: String| ServiceError::invalid(format!("config_json: {e}"));
    let given: serde_json::Value = serde_json::from_str(json).map_err(|e| invalid(e.to_string()))?;
    let config: ModelConfig = serde_json::from_value(given.clone()).map_err(|e| invalid(e.to_string()))?;
    let resolved = serde_json::to_value(&config).map_err(|e| invalid(e.to_string()))?;
    match unknown_key(&given, &resolved, "") {
        Some(key) => Err(invalid(format!("unknown key {key:?}"))),
        None => Ok(config),
    }
}

/// The first key path of `given` that `resolved` (the same config with every default
/// filled in) lacks.
fn unknown_key(given: &serde_json::Value, resolved: &serde_json::Value, path: &str) -> Option<String> {
    let (serde_json::Value::Object(g), serde_json::Value::Object(r)) = (given, resolved) else {
        return None;
    };
    g.iter().find_map(|(k, v)| {
        let here = if path.is_empty() {
            k.clone()
        } else {
            format!("{path}.{k}")
        };
        match r.get(k) {
            None => Some(here),
            Some(rv) => unknown_key(v, rv, &here),
        }
    })
}

/// All transitions of a model, row-major, in commit order.
#[derive(Default)]
struct Data {
    rows: usize,
    states: Vec<f64>,
    actions: Vec<f64>,
    next_states: Vec<f64>,
    rewards: Vec<f64>,
}

impl Data {
    fn append(&mut self, b: &Batch) {
        self.rows += b.rows;
        self.states.extend_from_slice(&b.states);
        self.actions.extend_from_slice(&b.actions);
        self.next_states.extend_from_slice(&b.next_states);
        self.rewards.extend_from_slice(&b.rewards);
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

/// One named model: its fixed definition, its data, and the version rollouts are served from.
pub struct Model {
    pub name: String,
    pub dims: Dims,
    pub config: ModelConfig,
    /// The resolved config as JSON (every default filled in).
    pub config_json: String,
    pub default_rule: pb::Rule,
    /// Held across the SQLite commit of a batch so memory and disk keep the same order.
    data: Mutex<Data>,
    /// The immutable version rollouts read; a fit swaps in a new one when done.
    current: ArcSwap<HotGpModel>,
    fits: Mutex<FitQueue<FitWaiter>>,
}

/// Locks a mutex whose holder panicked anyway: every critical section here leaves the
/// protected value consistent at each step (appends after a successful commit).
fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

impl Model {
    fn new(name: &str, dims: Dims, config: ModelConfig, default_rule: pb::Rule) -> Result<Self, ServiceError> {
        let model = HotGpModel::new(dims, config.clone())?;
        Ok(Self::with_model(name, config, default_rule, model))
    }

    fn with_model(name: &str, config: ModelConfig, default_rule: pb::Rule, model: HotGpModel) -> Self {
        Self {
            name: name.to_string(),
            dims: model.dims(),
            // serde_json cannot fail on ModelConfig (no maps with non-string keys).
            config_json: serde_json::to_string(&config).unwrap_or_default(),
            config,
            default_rule,
            data: Mutex::new(Data::default()),
            current: ArcSwap::from_pointee(model),
            fits: Mutex::new(FitQueue::default()),
        }
    }

    fn row(&self) -> ModelRow {
        ModelRow {
            name: self.name.clone(),
            state_dim: self.dims.state,
            action_dim: self.dims.action,
            config_json: self.config_json.clone(),
            default_rule: self.default_rule.encode_to_vec(),
        }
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
        let (d, m) = (self.dims.state, self.dims.action);
        let mut s = Vec::with_capacity(rows.len() * d);
        let mut a = Vec::with_capacity(rows.len() * m);
        for &i in rows {
            s.extend_from_slice(&data.states[i * d..(i + 1) * d]);
            a.extend_from_slice(&data.actions[i * m..(i + 1) * m]);
        }
        (s, a)
    }

    fn status(&self) -> pb::ModelStatus {
        let current = self.current();
        pb::ModelStatus {
            model: self.name.clone(),
            state_dim: self.dims.state as u32,
            action_dim: self.dims.action as u32,
            num_transitions: self.num_transitions() as u64,
            version: current.version(),
            fitting: self.fitting(),
            last_fit: current.last_report().map(report::to_pb),
            config_json: self.config_json.clone(),
            default_rule: Some(self.default_rule),
        }
    }
}

/// The models and their storage.
pub struct Service {
    store: Store,
    models: RwLock<HashMap<String, Arc<Model>>>,
    max_batch: usize,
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

impl Service {
    /// Opens the data directory and restores every model: definition, transitions and the
    /// last snapshot.
    pub fn open(data_dir: &Path, max_batch: usize) -> anyhow::Result<Self> {
        let store = Store::open(data_dir)?;
        let mut models = HashMap::new();
        for stored in store.load_all()? {
            let row = &stored.row;
            let config: ModelConfig = serde_json::from_str(&row.config_json)
                .map_err(|e| anyhow::anyhow!("model {:?}: stored config does not parse: {e}", row.name))?;
            let default_rule = pb::Rule::decode(&row.default_rule[..])
                .map_err(|e| anyhow::anyhow!("model {:?}: stored default rule does not decode: {e}", row.name))?;
            let dims = Dims {
                state: row.state_dim,
                action: row.action_dim,
            };
            let restored = match &stored.snapshot {
                None => None,
                Some((version, bytes)) => match HotGpModel::from_bytes(bytes) {
                    Ok(m) if m.dims() == dims => Some(m),
                    Ok(_) => {
                        tracing::error!(model = %row.name, version, "snapshot dims disagree with the model; serving unfitted");
                        None
                    }
                    // Keep serving the data (a refit recovers) rather than refusing to start.
                    Err(e) => {
                        tracing::error!(model = %row.name, version, "snapshot does not decode ({e}); serving unfitted");
                        None
                    }
                },
            };
            let model = match restored {
                Some(m) => Model::with_model(&row.name, config, default_rule, m),
                None => Model::new(&row.name, dims, config, default_rule)
                    .map_err(|e| anyhow::anyhow!("model {:?}: {e}", row.name))?,
            };
            {
                let mut data = lock(&model.data);
                for b in &stored.batches {
                    let batch = Batch::from_row(b, dims).map_err(|e| anyhow::anyhow!("model {:?}: {e}", row.name))?;
                    data.append(&batch);
                }
            }
            tracing::info!(
                model = %row.name,
                state_dim = dims.state,
                action_dim = dims.action,
                transitions = model.num_transitions(),
                version = model.version(),
                "restored"
            );
            models.insert(row.name.clone(), Arc::new(model));
        }
        Ok(Self {
            store,
            models: RwLock::new(models),
            max_batch,
        })
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    pub fn model(&self, name: &str) -> Option<Arc<Model>> {
        self.models.read().unwrap_or_else(|p| p.into_inner()).get(name).cloned()
    }

    pub fn model_names(&self) -> Vec<String> {
        let mut names: Vec<String> = self
            .models
            .read()
            .unwrap_or_else(|p| p.into_inner())
            .keys()
            .cloned()
            .collect();
        names.sort();
        names
    }

    fn lookup(&self, name: &str) -> Result<Arc<Model>, ServiceError> {
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
        self.model(name).ok_or_else(|| ServiceError::unknown_model(name))
    }

    fn check_rows(&self, rows: usize) -> Result<(), ServiceError> {
        if rows == 0 {
            return Err(ServiceError::new(ErrorCode::EmptyBatch, "the batch has no rows"));
        }
        if rows > self.max_batch {
            return Err(ServiceError::new(
                ErrorCode::BatchTooLarge,
                format!(
                    "{rows} rows exceed this server's limit of {} (--max-batch)",
                    self.max_batch
                ),
            ));
        }
        Ok(())
    }

    /// The current version of `name`, 0 if unknown.
    fn version_of(&self, name: &str) -> u64 {
        self.model(name).map_or(0, |m| m.version())
    }

    // ---- create ----------------------------------------------------------------------

    pub fn create(&self, name: &str, payload: &[u8]) -> pb::CreateResponse {
        let result = guarded("create", || self.try_create(name, payload));
        let (result, version) = match result {
            Ok(r) => (pb::create_response::Result::Ok(r), 0),
            Err(e) => (pb::create_response::Result::Error(e.to_pb()), self.version_of(name)),
        };
        let version = match &result {
            pb::create_response::Result::Ok(r) => r.status.as_ref().map_or(0, |s| s.version),
            _ => version,
        };
        pb::CreateResponse {
            version,
            result: Some(result),
        }
    }

    fn try_create(&self, name: &str, payload: &[u8]) -> Result<pb::CreateResult, ServiceError> {
        let req: pb::CreateRequest = decode(payload, "CreateRequest")?;
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
        if req.state_dim == 0 {
            return Err(ServiceError::invalid("state_dim must be at least 1"));
        }
        let config: ModelConfig = if req.config_json.trim().is_empty() {
            ModelConfig::default()
        } else {
            parse_config(&req.config_json)?
        };
        let default_rule = rules::resolve(req.default_rule.as_ref(), &rules::default_rule());
        rules::to_model(&default_rule)?;
        let dims = Dims {
            state: req.state_dim as usize,
            action: req.action_dim as usize,
        };
        let mut models = self.models.write().unwrap_or_else(|p| p.into_inner());
        if let Some(existing) = models.get(name) {
            let mut diffs = Vec::new();
            if existing.dims != dims {
                diffs.push(format!(
                    "dims {}x{} vs {}x{}",
                    existing.dims.state, existing.dims.action, dims.state, dims.action
                ));
            }
            if existing.config != config {
                diffs.push("config".to_string());
            }
            if existing.default_rule != default_rule {
                diffs.push("default_rule".to_string());
            }
            if !diffs.is_empty() {
                return Err(ServiceError::new(
                    ErrorCode::AlreadyExists,
                    format!("model {name:?} exists with a different {}", diffs.join(", ")),
                ));
            }
            return Ok(pb::CreateResult {
                created: false,
                status: Some(existing.status()),
            });
        }
        let model = Model::new(name, dims, config, default_rule)?;
        self.store.create_model(&model.row())?;
        tracing::info!(
            model = name,
            state_dim = dims.state,
            action_dim = dims.action,
            "created"
        );
        let status = model.status();
        models.insert(name.to_string(), Arc::new(model));
        Ok(pb::CreateResult {
            created: true,
            status: Some(status),
        })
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
        let req: pb::TransitionsRequest = decode(payload, "TransitionsRequest")?;
        if !valid_model_name(name) {
            return Err(ServiceError::new(ErrorCode::BadKey, format!("bad model name {name:?}")));
        }
        let batch = self.validate_batch(&req)?;
        let row = batch.to_row();
        if let Some(model) = self.model(name) {
            return self.append(&model, &batch, &row, false);
        }
        // Unknown model: create it with defaults under the registry's write lock, so two
        // first batches racing for one name create it once.
        let mut models = self.models.write().unwrap_or_else(|p| p.into_inner());
        if let Some(model) = models.get(name).cloned() {
            drop(models);
            return self.append(&model, &batch, &row, false);
        }
        let model = Arc::new(Model::new(
            name,
            batch.dims,
            ModelConfig::default(),
            rules::default_rule(),
        )?);
        let result = self.commit(&model, Some(&model.row()), &batch, &row, true)?;
        tracing::info!(
            model = name,
            state_dim = batch.dims.state,
            action_dim = batch.dims.action,
            "created by its first transitions batch"
        );
        models.insert(name.to_string(), model);
        Ok(result)
    }

    fn append(
        &self,
        model: &Model,
        batch: &Batch,
        row: &BatchRow,
        created: bool,
    ) -> Result<pb::TransitionsResult, ServiceError> {
        if batch.dims != model.dims {
            return Err(ServiceError::dimension(format!(
                "batch is {}x{} (state x action), model {:?} is {}x{}",
                batch.dims.state, batch.dims.action, model.name, model.dims.state, model.dims.action
            )));
        }
        self.commit(model, None, batch, row, created)
    }

    /// Commit, then (only then) make the batch visible to fits.
    fn commit(
        &self,
        model: &Model,
        create: Option<&ModelRow>,
        batch: &Batch,
        row: &BatchRow,
        created: bool,
    ) -> Result<pb::TransitionsResult, ServiceError> {
        let mut data = lock(&model.data);
        self.store.append_batch(&model.name, create, row)?;
        data.append(batch);
        Ok(pb::TransitionsResult {
            accepted: batch.rows as u64,
            num_transitions: data.rows as u64,
            created,
        })
    }

    // ---- fit -------------------------------------------------------------------------

    /// Queues a fit. The returned receiver gets the response when the fit that answers
    /// this request is done; an immediate error comes back as `Err`.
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
        let req: pb::FitRequest = decode(payload, "FitRequest").map_err(fail)?;
        let model = self.lookup(name).map_err(fail)?;
        let (tx, rx) = oneshot::channel();
        let start = lock(&model.fits).push(FitWaiter {
            from_scratch: req.from_scratch,
            queued_at: Instant::now(),
            reply: tx,
        });
        if start {
            let service = Arc::clone(self);
            let worker = Arc::clone(&model);
            let spawned = std::thread::Builder::new()
                .name(format!("fit-{name}"))
                .spawn(move || service.fit_worker(&worker));
            if let Err(e) = spawned {
                // Nobody will serve the queue: answer everyone waiting and reset it.
                let mut q = lock(&model.fits);
                let err = ServiceError::internal(format!("cannot start a fit thread: {e}"));
                while let Some(batch) = q.next_batch() {
                    for w in batch {
                        let _ = w.reply.send(response(err.clone()));
                    }
                }
            }
        }
        Ok(rx)
    }

    /// Runs fits for `model` until no request waits.
    fn fit_worker(&self, model: &Model) {
        let Some(mut waiters) = lock(&model.fits).next_batch() else {
            return;
        };
        loop {
            let started = Instant::now();
            let from_scratch = waiters.iter().any(|w| w.from_scratch);
            let outcome = guarded("fit", || self.fit_once(model, from_scratch));
            let version = model.version();
            // Take the next batch (or clear `fitting`) before replying, so a client that
            // asks for status right after its reply never sees this finished fit running.
            let next = lock(&model.fits).next_batch();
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

    /// One fit on all data committed so far: fit a copy, persist it, then swap it in.
    fn fit_once(&self, model: &Model, from_scratch: bool) -> Result<pb::FitReport, ServiceError> {
        let data = lock(&model.data).to_transitions(model.dims);
        let current = model.current();
        let mut next = if from_scratch {
            current.fresh()?
        } else {
            (*current).clone()
        };
        drop(current);
        let report = next.fit(&data)?;
        let bytes = next.to_bytes()?;
        // Persist before serving, so a served version is always a recoverable one.
        self.store.put_snapshot(&model.name, next.version(), &bytes)?;
        model.current.store(Arc::new(next));
        tracing::info!(
            model = %model.name,
            version = report.version,
            transitions = report.num_transitions,
            seconds = report.seconds,
            "fitted"
        );
        Ok(report::to_pb(&report))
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

    fn try_rollout(&self, name: &str, payload: &[u8], version: &mut u64) -> Result<pb::RolloutResult, ServiceError> {
        let req: pb::RolloutRequest = decode(payload, "RolloutRequest")?;
        let model = self.lookup(name)?;
        // Pin the version first: the reply names the version that computed it.
        let current = model.current();
        *version = current.version();
        let s = array::matrix(req.states.as_ref(), "states")?;
        let a = array::matrix(req.actions.as_ref(), "actions")?;
        let (d, m) = (model.dims.state, model.dims.action);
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
        let states = s.to_f64s();
        array::check_finite(&states, "states")?;
        let actions = a.to_f64s();
        array::check_finite(&actions, "actions")?;
        let rule = rules::to_model(&rules::resolve(req.rule.as_ref(), &model.default_rule))?;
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
        let t = model.dims.output();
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

    // ---- status ----------------------------------------------------------------------

    pub fn status(&self, name: &str, payload: &[u8]) -> pb::StatusResponse {
        let result = decode::<pb::StatusRequest>(payload, "StatusRequest").and_then(|_| self.lookup(name));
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

    /// Any synchronous operation, encoded. `Op::Fit` is not one (see [`Service::fit`]).
    pub fn handle_sync(&self, op: Op, name: &str, payload: &[u8]) -> Vec<u8> {
        match op {
            Op::Create => self.create(name, payload).encode_to_vec(),
            Op::Transitions => self.transitions(name, payload).encode_to_vec(),
            Op::Rollout => self.rollout(name, payload).encode_to_vec(),
            Op::Status => self.status(name, payload).encode_to_vec(),
            Op::Fit => pb::FitResponse {
                version: self.version_of(name),
                result: Some(pb::fit_response::Result::Error(
                    ServiceError::internal("fit is not synchronous").to_pb(),
                )),
            }
            .encode_to_vec(),
        }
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
            // Every response has version = 1 and the error at field 3: a StatusResponse
            // decodes as any of them.
            Some(Op::Status) | None => pb::StatusResponse {
                version: 0,
                result: Some(pb::status_response::Result::Error(e)),
            }
            .encode_to_vec(),
        }
    }
}
