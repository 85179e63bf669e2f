//! The Zenoh side: one queryable per operation (`<prefix>/*/<op>`), one task per query,
//! exactly one reply per query, and a designed shutdown.
//!
//! Threads: the async tasks only move bytes. Decoding, validation, SQLite commits and
//! rollouts run on tokio's blocking pool (many rollouts in parallel); fits run on their
//! own per-model threads ([`Service::fit`]). So the Zenoh runtime is never blocked by model
//! math or disk.
//!
//! Shutdown: when `shutdown` resolves, the receive loops stop taking queries, the
//! queryables are undeclared, requests waiting for a fit are answered with an error,
//! in-flight handlers (transitions commits, rollouts) get [`SHUTDOWN_GRACE`] to finish and
//! reply, and the session is closed. The caller then drops the service, closing SQLite.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use prost::Message;
use tokio::sync::watch;
use tokio::task::JoinSet;
use zenoh::query::Query;
use zenoh::Session;

use crate::error::ServiceError;
use crate::health;
use crate::ownership::Ownership;
use crate::pb;
use crate::service::{parse_key, Op, Service};

/// How long in-flight handlers may take to finish after a shutdown signal.
pub const SHUTDOWN_GRACE: Duration = Duration::from_secs(10);

/// Serves every model under `prefix` until `shutdown` resolves ([`run_owned`] with
/// [`Ownership::whole_prefix`] and the Zenoh id as instance name).
pub async fn run(
    session: Session,
    service: Arc<Service>,
    prefix: String,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<()> {
    run_owned(session, service, Ownership::whole_prefix(&prefix), None, shutdown).await
}

/// Serves the models `ownership` names until `shutdown` resolves, then shuts down as
/// described in the module docs. Refuses to start when a reachable daemon owns an
/// overlapping pattern (see [`health::refuse_overlap`]).
pub async fn run_owned(
    session: Session,
    service: Arc<Service>,
    ownership: Ownership,
    instance: Option<String>,
    shutdown: impl Future<Output = ()>,
) -> anyhow::Result<()> {
    let (stop_tx, stop_rx) = watch::channel(false);
    let instance = instance.unwrap_or_else(|| session.zid().to_string());
    health::refuse_overlap(&session, &ownership, &instance).await?;
    // Per owned pattern, one queryable per operation plus a catch-all `<pattern>/*` that
    // answers BAD_KEY. Exactly one of them replies to any key: an operation's queryable
    // only when the key parses, the catch-all only when it does not (see `handle`).
    let mut queryables = Vec::new();
    for (op, prefix, key) in ownership.queryables() {
        let q = session
            .declare_queryable(key.clone())
            .await
            .map_err(|e| anyhow::anyhow!("declaring queryable {key}: {e}"))?;
        tracing::debug!(%key, "queryable declared");
        queryables.push((op, prefix, q));
    }
    tracing::info!(
        owns = ?ownership.keys(),
        %instance,
        "serving <pattern>/{{create,transitions,fit,rollout,status}}"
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

    // All queries from the queryables, in one stream, each with its pattern's prefix.
    let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel::<(Option<Op>, String, Query)>();
    let mut receivers = JoinSet::new();
    for (op, prefix, q) in &queryables {
        let (op, prefix, handler, tx) = (*op, prefix.clone(), q.handler().clone(), tx.clone());
        receivers.spawn(async move {
            while let Ok(query) = handler.recv_async().await {
                if tx.send((op, prefix.clone(), query)).is_err() {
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
                Some((op, prefix, query)) => {
                    handlers.spawn(handle(Arc::clone(&service), prefix, op, query, stop_rx.clone()));
                }
                None => break,
            },
        }
        // Reap finished handlers so the set holds only in-flight ones.
        while handlers.try_join_next().is_some() {}
    }

    tracing::info!(in_flight = handlers.len(), "shutting down");
    receivers.abort_all();
    for (op, _, q) in queryables {
        if let Err(e) = q.undeclare().await {
            tracing::warn!(op = op.map_or("**", Op::as_str), "undeclaring queryable: {e}");
        }
    }
    // Queries taken but not yet started still get their reply.
    while let Ok((op, prefix, query)) = rx.try_recv() {
        handlers.spawn(handle(Arc::clone(&service), prefix, op, query, stop_rx.clone()));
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

/// Answers one query, exactly once over all queryables: `op` is the queryable's operation,
/// `None` for the catch-all. Dropping a query without a reply just ends this queryable's
/// part in it.
async fn handle(service: Arc<Service>, prefix: String, op: Option<Op>, query: Query, mut stop: watch::Receiver<bool>) {
    let key = query.key_expr().as_str().to_string();
    let parsed = parse_key(&prefix, &key);
    let (op, model) = match (op, parsed) {
        (Some(op), Ok((model, _))) => (op, model.to_string()),
        // A bad key is the catch-all's to answer.
        (Some(_), Err(_)) | (None, Ok(_)) => return,
        (None, Err(e)) => {
            tracing::debug!(%key, "{e}");
            send(&query, &key, Op::Status, Service::error_reply(None, &e)).await;
            return;
        }
    };
    let payload = query.payload().map(|p| p.to_bytes().into_owned()).unwrap_or_default();
    let reply = match op {
        // Queueing takes the model registry's lock, which a create may hold across
        // an fsync: do it on a blocking thread, then wait for the fit here.
        Op::Fit => match spawn_fit(&service, &model, payload).await {
            Err(bytes) => bytes,
            Ok(rx) => {
                tokio::select! {
                    r = rx => match r {
                        Ok(resp) => resp.encode_to_vec(),
                        Err(_) => Service::error_reply(Some(op), &ServiceError::internal("the fit worker went away")),
                    },
                    _ = stop.wait_for(|s| *s) => Service::error_reply(
                        Some(op),
                        &ServiceError::internal("hotgpd is shutting down; the fit was abandoned"),
                    ),
                }
            }
        },
        _ => {
            let svc = Arc::clone(&service);
            match tokio::task::spawn_blocking(move || svc.handle_sync(op, &model, &payload)).await {
                Ok(bytes) => bytes,
                Err(e) => Service::error_reply(Some(op), &ServiceError::internal(format!("handler failed: {e}"))),
            }
        }
    };
    send(&query, &key, op, reply).await;
}

async fn send(query: &Query, key: &str, op: Op, reply: Vec<u8>) {
    log_outcome(op, key, &reply);
    if let Err(e) = query.reply(query.key_expr().clone(), reply.clone()).await {
        // A wildcard query key cannot carry a reply sample; an error reply always can.
        tracing::debug!(%key, "reply failed ({e}); sending it as an error reply");
        if let Err(e) = query.reply_err(reply).await {
            tracing::warn!(%key, "error reply failed too: {e}");
        }
    }
}

async fn spawn_fit(
    service: &Arc<Service>,
    model: &str,
    payload: Vec<u8>,
) -> Result<tokio::sync::oneshot::Receiver<pb::FitResponse>, Vec<u8>> {
    let svc = Arc::clone(service);
    let name = model.to_string();
    match tokio::task::spawn_blocking(move || svc.fit(&name, &payload)).await {
        Ok(Ok(rx)) => Ok(rx),
        Ok(Err(resp)) => Err(resp.encode_to_vec()),
        Err(e) => Err(Service::error_reply(
            Some(Op::Fit),
            &ServiceError::internal(format!("handler failed: {e}")),
        )),
    }
}

/// Debug-logs the outcome; every response has the error at field 3.
fn log_outcome(op: Op, key: &str, reply: &[u8]) {
    if !tracing::enabled!(tracing::Level::DEBUG) {
        return;
    }
    match pb::StatusResponse::decode(reply) {
        Ok(pb::StatusResponse {
            result: Some(pb::status_response::Result::Error(e)),
            ..
        }) => tracing::debug!(op = op.as_str(), %key, code = e.code, "error: {}", e.message),
        _ => tracing::debug!(op = op.as_str(), %key, bytes = reply.len(), "ok"),
    }
}
