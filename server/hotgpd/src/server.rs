//! The Zenoh side: per owned pattern one queryable per operation (`<pattern>/<op>`) and a
//! catch-all, per prefix the listing (`<prefix>/list`; see [`crate::ownership`]), one
//! task per query, exactly one reply per query, and a designed shutdown.
//!
//! Threads: the async tasks only move bytes. Decoding, validation, SQLite commits and
//! rollouts run on tokio's blocking pool (many rollouts in parallel); fits run on their
//! worker threads ([`crate::fitworker`]). So the Zenoh runtime is never blocked by model
//! math or disk.
//!
//! Idle models: a sweeper task unloads models that no request used for `idle_unload`
//! ([`Service::unload_idle`], on a blocking thread) every `idle_unload / 4` (at most 30 s).
//!
//! Sizes: a request's payload is measured before it is copied or decoded
//! (REQUEST_TOO_LARGE), every reply's encoded size before it is encoded (REPLY_TOO_LARGE;
//! the service caps its reply limit at Zenoh's message size limit, so a reply is never
//! dropped silently by the transport).
//!
//! Shutdown: when `shutdown` resolves, the receive loops stop taking queries, the
//! queryables are undeclared, requests waiting for a fit are answered with an error,
//! in-flight handlers (transitions commits, rollouts) get [`SHUTDOWN_GRACE`] to finish and
//! reply, and the session is closed. The caller then drops the service, closing SQLite.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::watch;
use tokio::task::JoinSet;
use zenoh::query::Query;
use zenoh::Session;

use crate::error::ServiceError;
use crate::health;
use crate::ownership::{Ownership, Queryable};
use crate::service::Service;
use crate::wire::{self, check_request_size, list_key, parse_key, Encoded, Op, Reply};

/// How long in-flight handlers may take to finish after a shutdown signal.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Serves every model under `prefix` until `shutdown` resolves ([`run_owned`] with
/// [`Ownership::whole_prefix`] and the Zenoh id as instance name).
pub async fn run(
    session: Session,
    service: Arc<Service>,
    prefix: String,
    idle_unload: Duration,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<()> {
    run_owned(
        session,
        service,
        Ownership::whole_prefix(&prefix),
        None,
        idle_unload,
        shutdown,
    )
    .await
}

/// Serves the models `ownership` names until `shutdown` resolves, then shuts down as
/// described in the module docs; unloads models idle for `idle_unload`. Refuses to start
/// when a reachable daemon owns an overlapping pattern (see [`health::refuse_overlap`]).
pub async fn run_owned(
    session: Session,
    service: Arc<Service>,
    ownership: Ownership,
    instance: Option<String>,
    idle_unload: Duration,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<()> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let instance = instance.unwrap_or_else(|| session.zid().to_string());
    health::refuse_overlap(&session, &ownership, &instance).await?;
    // Per owned pattern, one queryable per operation plus a catch-all `<pattern>/*` that
    // answers BAD_KEY; per prefix, the listing `<prefix>/list`. Exactly one of them
    // replies to any key: an operation's queryable only when the key parses, the
    // catch-all only when it does not (see `handle`); the listing's key has one chunk
    // less than any model key, so nothing else matches it.
    let mut queryables = Vec::new();
    for (which, prefix, key) in ownership.queryables() {
        let q = session
            .declare_queryable(key.clone())
            .await
            .map_err(|e| anyhow::anyhow!("declaring queryable {key}: {e}"))?;
        tracing::debug!(%key, "queryable declared");
        queryables.push((which, prefix, q));
    }
    tracing::info!(
        owns = ?ownership.keys(),
        %instance,
        "serving <pattern>/{{create,transitions,fit,rollout,status,delete}} and <prefix>/list"
    );
    let health = health::serve(
        &session,
        Arc::clone(&service),
        ownership.clone(),
        instance,
        stop_rx.clone(),
    )
    .await?;
    for name in service.model_names().into_iter().filter(|m| !ownership.owns_name(m)) {
        tracing::warn!(model = %name, "in the data dir but not owned (--own): not served");
    }
    let ownership = Arc::new(ownership);

    let sweeper = tokio::spawn(sweep_idle(Arc::clone(&service), idle_unload));

    // All queries from the queryables, in one stream, each with its pattern's prefix.
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(Queryable, String, Query)>();
    let mut receivers = JoinSet::new();
    for (which, prefix, q) in &queryables {
        let (which, prefix, handler, tx) = (*which, prefix.clone(), q.handler().clone(), tx.clone());
        receivers.spawn(async move {
            while let Ok(query) = handler.recv_async().await {
                if tx.send((which, prefix.clone(), query)).is_err() {
                    break;
                }
            }
        });
    }
    drop(tx);

    let mut handlers = JoinSet::new();
    tokio::pin!(shutdown);
    loop {
        tokio::select! {
            _ = &mut shutdown => break,
            next = rx.recv() => match next {
                Some((which, prefix, query)) => {
                    handlers.spawn(handle(Arc::clone(&service), Arc::clone(&ownership), prefix, which, query, stop_rx.clone()));
                }
                None => break,
            },
        }
        // Reap finished handlers so the set holds only in-flight ones.
        while handlers.try_join_next().is_some() {}
    }

    tracing::info!(in_flight = handlers.len(), "shutting down");
    receivers.abort_all();
    sweeper.abort();
    for (which, _, q) in queryables {
        if let Err(e) = q.undeclare().await {
            tracing::warn!(queryable = ?which, "undeclaring queryable: {e}");
        }
    }
    // Queries taken but not yet started still get their reply.
    while let Ok((which, prefix, query)) = rx.try_recv() {
        handlers.spawn(handle(
            Arc::clone(&service),
            Arc::clone(&ownership),
            prefix,
            which,
            query,
            stop_rx.clone(),
        ));
    }
    let _ = stop_tx.send(true);
    if let Err(e) = health.await {
        tracing::warn!("the health task failed: {e}");
    }
    let drained = tokio::time::timeout(SHUTDOWN_GRACE, async { while handlers.join_next().await.is_some() {} }).await;
    if drained.is_err() {
        tracing::warn!(
            left = handlers.len(),
            "in-flight requests did not finish in {SHUTDOWN_GRACE:?}"
        );
        handlers.abort_all();
    }
    session
        .close()
        .await
        .map_err(|e| anyhow::anyhow!("closing the zenoh session: {e}"))?;
    tracing::info!("zenoh session closed");
    Ok(())
}

/// Unloads idle models every `idle / 4` (at most every 30 s, at least every second).
async fn sweep_idle(service: Arc<Service>, idle: Duration) {
    let every = (idle / 4).clamp(Duration::from_secs(1), Duration::from_secs(30));
    let mut tick = tokio::time::interval(every);
    tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
    loop {
        tick.tick().await;
        let svc = Arc::clone(&service);
        let secs = idle.as_secs_f64();
        match tokio::task::spawn_blocking(move || svc.unload_idle(secs)).await {
            Ok(0) => {}
            Ok(n) => tracing::info!(models = n, "unloaded idle models"),
            Err(e) => tracing::error!("idle sweep failed: {e}"),
        }
    }
}

/// Answers one query, exactly once over all queryables. Dropping a query without a reply
/// just ends this queryable's part in it.
async fn handle(
    service: Arc<Service>,
    ownership: Arc<Ownership>,
    prefix: String,
    which: Queryable,
    query: Query,
    mut stop: watch::Receiver<bool>,
) {
    let key = query.key_expr().as_str().to_string();
    let parsed = parse_key(&prefix, &key);
    let (op, model) = match (which, parsed) {
        (Queryable::Model(op), Ok((model, _))) => (Some(op), model.to_string()),
        (Queryable::List, _) if key == list_key(&prefix) => (None, String::new()),
        // `<prefix>/<chunk>/list` is the listing of the deeper prefix `<prefix>/<chunk>`:
        // the daemon serving that prefix answers it, never this catch-all with BAD_KEY.
        (Queryable::CatchAll, Err(e)) if !key.ends_with("/list") => {
            tracing::debug!(%key, "{e}");
            send(&query, &key, "**", wire::error_reply(None, &e)).await;
            return;
        }
        // Someone else's to answer.
        _ => return,
    };
    let label = op.map_or("list", Op::as_str);
    // Measured before the payload is copied or decoded.
    let size = query.payload().map_or(0, |p| p.len());
    if let Err(e) = check_request_size(size, service.limits()) {
        send(&query, &key, label, wire::error_reply(op, &e)).await;
        return;
    }
    let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let failed = |op: Option<Op>, e: tokio::task::JoinError| {
        wire::error_reply(op, &ServiceError::internal(format!("handler failed: {e}")))
    };
    let reply = match op {
        None => {
            let svc = Arc::clone(&service);
            tokio::task::spawn_blocking(move || svc.handle_list(&payload, &|name| ownership.owns_under(&prefix, name)))
                .await
                .unwrap_or_else(|e| failed(None, e))
        }
        // Decoding and queueing take the registry's locks: on a blocking thread; then the
        // fit is awaited here, holding no thread.
        Some(Op::Fit) => {
            let (svc, name) = (Arc::clone(&service), model.clone());
            match tokio::task::spawn_blocking(move || svc.fit_request(&name, &payload)).await {
                Err(e) => failed(op, e),
                Ok(Err(e)) => service.encode(op, service.version_of(&model), Err(e)),
                Ok(Ok(rx)) => tokio::select! {
                    r = rx => match r {
                        Ok(outcome) => service.encode(op, outcome.version, outcome.result.map(Reply::Fit)),
                        Err(_) => wire::error_reply(op, &ServiceError::internal("the fit worker went away")),
                    },
                    _ = stop.wait_for(|s| *s) => wire::error_reply(
                        op,
                        &ServiceError::internal("hotgpd is shutting down; the fit was abandoned"),
                    ),
                },
            }
        }
        Some(op) => {
            let svc = Arc::clone(&service);
            tokio::task::spawn_blocking(move || svc.handle(op, &model, &payload))
                .await
                .unwrap_or_else(|e| failed(Some(op), e))
        }
    };
    send(&query, &key, label, reply).await;
}

/// Sends the reply (logging its outcome once, at debug level).
async fn send(query: &Query, key: &str, label: &str, reply: Encoded) {
    match &reply.error {
        Some(e) => tracing::debug!(op = label, %key, code = e.code, "error: {}", e.message),
        None => tracing::debug!(op = label, %key, bytes = reply.bytes.len(), "ok"),
    }
    let bytes = reply.bytes;
    if let Err(e) = query.reply(query.key_expr().clone(), bytes.clone()).await {
        // A wildcard query key cannot carry a reply sample; an error reply always can.
        tracing::debug!(%key, "reply failed ({e}); sending it as an error reply");
        if let Err(e) = query.reply_err(bytes).await {
            tracing::warn!(%key, "error reply failed too: {e}");
        }
    }
}
