//! Fits: queued per model, run on worker threads that hold one of the global fit slots.
//!
//! One fit per model runs at a time; requests arriving meanwhile are answered together by
//! the next one ([`crate::fitqueue::FitQueue`]). Over all models at most `max_concurrent_fits` run and at
//! most `max_queued_fits` models wait for a slot; past that a request is BUSY. A worker
//! runs the fits of its model until no request waits, then those of the next model
//! waiting for a slot, until none does. Each request is answered through its own oneshot
//! channel, so no thread waits on a fit except the fit's own.

use std::sync::atomic::Ordering;
use std::sync::Arc;
use std::time::Instant;

use hotgp_model::model::HotGpModel;
use tokio::sync::oneshot;

use crate::error::{guarded, ServiceError};
use crate::gate::{Admission, FitSlots};
use crate::model::{lock, FitOutcome, FitWaiter, Model};
use crate::pb::{self, ErrorCode};
use crate::report;
use crate::storage::Store;

/// The fit slots and the store the fits persist their snapshots to.
pub struct Fitter {
    store: Arc<Store>,
    slots: FitSlots<Arc<Model>>,
}

impl Fitter {
    pub fn new(store: Arc<Store>, max_concurrent: usize, max_queued: usize) -> Self {
        Self {
            store,
            slots: FitSlots::new(max_concurrent, max_queued),
        }
    }

    /// `(running, waiting)` fits.
    pub fn load(&self) -> (usize, usize) {
        self.slots.load()
    }

    /// Queues a fit of `model`; the receiver gets the outcome when the fit that answers
    /// this request is done (a BUSY error at once when no slot and no queue place is
    /// free).
    pub fn submit(self: &Arc<Self>, model: Arc<Model>, from_scratch: bool) -> oneshot::Receiver<FitOutcome> {
        let (tx, rx) = oneshot::channel();
        let start = lock(&model.fits).push(FitWaiter {
            from_scratch,
            queued_at: Instant::now(),
            reply: tx,
        });
        if start {
            match self.slots.admit(Arc::clone(&model)) {
                Admission::Run => self.spawn_worker(model),
                Admission::Queued => {}
                Admission::Busy => {
                    let (running, waiting) = self.slots.load();
                    let err = ServiceError::new(
                        ErrorCode::Busy,
                        format!(
                            "{running} fits running and {waiting} models waiting to fit (the most this \
                             server allows, --max-concurrent-fits / --max-queued-fits); retry later"
                        ),
                    );
                    answer_all(&model, &err);
                }
            }
        }
        rx
    }

    fn spawn_worker(self: &Arc<Self>, model: Arc<Model>) {
        let fitter = Arc::clone(self);
        let name = model.meta.name.clone();
        let worker = Arc::clone(&model);
        let spawned = std::thread::Builder::new()
            .name(format!("fit-{name}"))
            .spawn(move || fitter.work(worker));
        if let Err(e) = spawned {
            // Nobody will serve the queue: answer everyone waiting, give the slot back.
            let err = ServiceError::internal(format!("cannot start a fit thread: {e}"));
            answer_all(&model, &err);
            while let Some(next) = self.slots.next() {
                answer_all(&next, &err);
            }
        }
    }

    /// Holds a fit slot: runs the fits of `model` until no request waits, then those of
    /// the next model waiting for a slot, until none does.
    fn work(&self, mut model: Arc<Model>) {
        loop {
            self.fit_model(&model);
            match self.slots.next() {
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
                let result = outcome.clone().map(|mut r| {
                    r.seconds_queued = started.saturating_duration_since(w.queued_at).as_secs_f64();
                    r
                });
                // The requester may have gone (shutdown); nothing to do then.
                let _ = w.reply.send(FitOutcome { version, result });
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
}

/// Answers every request waiting on `model`'s fits with `err` and marks it idle.
fn answer_all(model: &Model, err: &ServiceError) {
    let version = model.version();
    let mut q = lock(&model.fits);
    while let Some(batch) = q.next_batch() {
        for w in batch {
            let _ = w.reply.send(FitOutcome {
                version,
                result: Err(err.clone()),
            });
        }
    }
}
