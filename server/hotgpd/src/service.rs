//! The request handlers, independent of Zenoh: a typed [`Request`] in, a [`Reply`] or a
//! [`ServiceError`] out, one handler per operation; [`Service::handle`] is the whole
//! bytes-in, bytes-out path (decode once, answer, encode once within the reply limit).
//!
//! Every handler blocks (SQLite commits, model math); the server calls them from blocking
//! threads. Fits run on the [`Fitter`]'s worker threads and answer through a oneshot
//! channel ([`Service::fit`]). The models live in the [`Registry`].

use std::path::Path;
use std::sync::atomic::Ordering;
use std::sync::Arc;

use hotgp_model::model::{Dims, HotGpModel, Rollout, RolloutRule};
use tokio::sync::oneshot;

use crate::array::{self, ArrayView};
use crate::config::Limits;
use crate::error::{guarded, ServiceError};
use crate::fitworker::Fitter;
use crate::gate::Gate;
use crate::model::{lock, Batch, FitOutcome, Meta, Model};
use crate::modelconf::{needs_full_cov, ModelSettings};
use crate::pb::{self, ErrorCode};
use crate::registry::Registry;
use crate::rules;
use crate::storage::{BatchRow, Eviction, ModelRow, Store};
use crate::wire::{self, check_model_name, reply_too_large, Encoded, Op, Reply, Request};

/// The models, their storage, and the limits every request is checked against.
pub struct Service {
    store: Arc<Store>,
    limits: Limits,
    registry: Registry,
    fitter: Arc<Fitter>,
    rollouts: Gate,
}

impl Service {
    /// Opens the data directory and reads the index of its models (definitions and
    /// counters; no data, no snapshot: a model is loaded by its first request).
    pub fn open(data_dir: &Path, limits: Limits) -> anyhow::Result<Self> {
        let store = Arc::new(Store::open(data_dir)?);
        Ok(Self {
            registry: Registry::open(Arc::clone(&store), limits.max_models)?,
            fitter: Arc::new(Fitter::new(
                Arc::clone(&store),
                limits.max_concurrent_fits,
                limits.max_queued_fits,
            )),
            rollouts: Gate::new("rollouts", limits.max_concurrent_rollouts, limits.max_queued_rollouts),
            store,
            limits,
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
        self.fitter.load()
    }

    /// The model named `name` if it exists (loaded if needed).
    pub fn model(&self, name: &str) -> Option<Arc<Model>> {
        self.registry.acquire(name).ok().flatten()
    }

    /// The names of the stored models, sorted (not a create still committing).
    pub fn model_names(&self) -> Vec<String> {
        self.registry.names()
    }

    /// Unloads the models idle for `idle_secs` (see [`Registry::unload_idle`]).
    pub fn unload_idle(&self, idle_secs: f64) -> usize {
        self.registry.unload_idle(idle_secs)
    }

    /// Records every model's last-used time (at shutdown).
    pub fn persist_all_last_used(&self) {
        self.registry.persist_all_last_used()
    }

    /// The current version of `name`, 0 if unknown (never loads the model).
    pub fn version_of(&self, name: &str) -> u64 {
        self.registry.version_of(name)
    }

    /// The model named `name`, or UNKNOWN_MODEL.
    fn lookup(&self, name: &str) -> Result<Arc<Model>, ServiceError> {
        check_model_name(name)?;
        self.registry
            .acquire(name)?
            .ok_or_else(|| ServiceError::unknown_model(name))
    }

    // ---- the bytes-in, bytes-out path ------------------------------------------------

    /// `op`'s request in `payload` for model `name`, answered and encoded: what the server
    /// sends back. Blocks until the answer is there, a fit's included (the server waits
    /// for fits without a thread: [`Service::fit`]).
    pub fn handle(&self, op: Op, name: &str, payload: &[u8]) -> Encoded {
        let (version, result) = match Request::decode(Some(op), payload, &self.limits) {
            Ok(req) => self.answer(name, req),
            Err(e) => (self.error_version(op, name), Err(e)),
        };
        self.encode(Some(op), version, result)
    }

    /// The listing of the models `keep` accepts, encoded.
    pub fn handle_list(&self, payload: &[u8], keep: &dyn Fn(&str) -> bool) -> Encoded {
        let result = Request::decode(None, payload, &self.limits).map(|_| Reply::List(self.list(keep)));
        self.encode(None, 0, result)
    }

    /// A request answered, with the version its response carries: after a
    /// create, the created model's; after a push, the model's; a rollout's, the version
    /// that computed it; before a delete, the deleted one's; a status's, its own.
    /// A fit blocks this thread until it is done.
    pub fn answer(&self, name: &str, req: Request) -> (u64, Result<Reply, ServiceError>) {
        match req {
            Request::Create(r) => {
                let result = guarded("create", || self.create(name, &r));
                let version = match &result {
                    Ok(c) => c.status.as_ref().map_or(0, |s| s.version),
                    Err(_) => self.version_of(name),
                };
                (version, result.map(Reply::Create))
            }
            Request::Transitions(r) => {
                let result = guarded("transitions", || self.transitions(name, &r));
                (self.version_of(name), result.map(Reply::Transitions))
            }
            Request::Rollout(r) => match guarded("rollout", || self.rollout(name, &r)) {
                Ok((reply, version)) => (version, Ok(Reply::Rollout(reply))),
                Err(e) => (self.version_of(name), Err(e)),
            },
            Request::Status => match self.lookup(name) {
                Ok(model) => {
                    let status = model.status();
                    (status.version, Ok(Reply::Status(status)))
                }
                Err(e) => (0, Err(e)),
            },
            Request::Delete => {
                let version = self.version_of(name);
                (version, guarded("delete", || self.delete(name)).map(Reply::Delete))
            }
            Request::List => (0, Ok(Reply::List(self.list(&|_| true)))),
            // Waits on this thread for the fit (the server awaits it instead: Service::fit).
            Request::Fit(r) => match self.fit(name, &r).map(|rx| rx.blocking_recv()) {
                Ok(Ok(outcome)) => (outcome.version, outcome.result.map(Reply::Fit)),
                Ok(Err(_)) => (
                    self.version_of(name),
                    Err(ServiceError::internal("the fit worker went away")),
                ),
                Err(e) => (self.version_of(name), Err(e)),
            },
        }
    }

    /// The version an error response to `op` carries when its request did not decode.
    pub fn error_version(&self, op: Op, name: &str) -> u64 {
        match op {
            Op::Status => 0,
            _ => self.version_of(name),
        }
    }

    /// A response encoded within this server's reply limit (see [`wire::encode`]).
    pub fn encode(&self, op: Option<Op>, version: u64, result: Result<Reply, ServiceError>) -> Encoded {
        wire::encode(op, version, result, self.limits.max_reply_bytes)
    }

    // ---- create ----------------------------------------------------------------------

    fn create(&self, name: &str, req: &pb::CreateRequest) -> Result<pb::CreateResult, ServiceError> {
        check_model_name(name)?;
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
            if let Some(m) = self.registry.meta(name) {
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
                match self.registry.acquire(name)? {
                    Some(model) if Arc::ptr_eq(&model.meta, &m) => {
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
            let created = self.registry.create_with(meta, hot, |model| {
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

    fn transitions(&self, name: &str, req: &pb::TransitionsRequest) -> Result<pb::TransitionsResult, ServiceError> {
        check_model_name(name)?;
        let batch = self.validate_batch(req)?;
        let row = batch.to_row();
        loop {
            if let Some(model) = self.registry.acquire(name)? {
                return self.append(&model, &batch, &row);
            }
            // Unknown model: create it with defaults and this batch in one transaction;
            // two first batches racing for one name create it once (the loser appends).
            let settings = ModelSettings::default();
            self.limits.check_model(batch.dims, &settings)?;
            let hot = HotGpModel::new(batch.dims, settings.model.clone())?;
            let meta = Meta::new(name, batch.dims, settings, rules::default_rule());
            let created = self.registry.create_with(meta, hot, |model| {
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

    /// Queues a fit of `name`; the receiver gets the outcome when the fit that answers
    /// this request is done ([`Fitter::submit`]: one fit per model at a time, requests
    /// arriving meanwhile answered by the next, BUSY past the global slots and queue).
    pub fn fit(&self, name: &str, req: &pb::FitRequest) -> Result<oneshot::Receiver<FitOutcome>, ServiceError> {
        let model = self.lookup(name)?;
        Ok(self.fitter.submit(model, req.from_scratch))
    }

    /// Decodes a fit request and queues it ([`Service::fit`]).
    pub fn fit_request(&self, name: &str, payload: &[u8]) -> Result<oneshot::Receiver<FitOutcome>, ServiceError> {
        match Request::decode(Some(Op::Fit), payload, &self.limits)? {
            Request::Fit(req) => self.fit(name, &req),
            _ => Err(ServiceError::internal("a fit request decoded as another")),
        }
    }

    // ---- rollout ---------------------------------------------------------------------

    /// The cost knobs of a rule against the limits.
    fn check_rule(&self, rule: &RolloutRule) -> Result<(), ServiceError> {
        match rule {
            RolloutRule::HucrlSearch { num_samples, .. } => self.limits.check_rule_cost(*num_samples),
            RolloutRule::Draw(_) => Ok(()),
        }
    }

    /// The rollout and the version that computed it.
    fn rollout(&self, name: &str, req: &pb::RolloutRequest) -> Result<(pb::RolloutResult, u64), ServiceError> {
        // A slot first: at most max_concurrent_rollouts compute, max_queued_rollouts wait.
        let _permit = self.rollouts.enter()?;
        let model = self.lookup(name)?;
        // Pin the version first: the reply names the version that computed it.
        let current = model.current();
        let version = current.version();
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
        let result = pb::RolloutResult {
            next_states: Some(array::encode_mat(&next_states)),
            rewards: Some(array::encode(&rewards, &[n])),
            mean,
            cov,
        };
        Ok((result, version))
    }

    // ---- delete, list -----------------------------------------------------------------

    /// Deletes the model durably ([`Registry::delete`]).
    fn delete(&self, name: &str) -> Result<pb::DeleteResult, ServiceError> {
        check_model_name(name)?;
        let removed = self.registry.delete(name)?;
        tracing::info!(model = name, transitions = removed, "deleted");
        Ok(pb::DeleteResult {
            num_transitions: removed,
        })
    }

    /// The stored models whose names `keep` accepts (a daemon lists only the models it
    /// owns under the listing's prefix), sorted by name, from the index only.
    fn list(&self, keep: &dyn Fn(&str) -> bool) -> pb::ModelList {
        pb::ModelList {
            models: self.registry.infos(keep),
        }
    }

    // ---- checks ----------------------------------------------------------------------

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
}
