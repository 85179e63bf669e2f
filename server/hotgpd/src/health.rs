//! `@hotgpd/<instance>/health`: one queryable per daemon that says who it is, what it
//! owns and which models it serves, as one JSON object ([`Health`]).
//!
//! It is declared after the model queryables, so an answer means the daemon serves. Its
//! key starts with a verbatim chunk (`@hotgpd`), which no `*` or `**` matches: a worker's
//! wildcard query on the model keys never reaches it. Three users:
//! * `hotgpd health` ([`probe`]): container health checks and scripts, through the router or
//!   straight to the daemon, exit status 0 when the daemon answered;
//! * a starting daemon ([`refuse_overlap`]) asks every reachable daemon for its patterns and
//!   refuses to start when one overlaps its own (two daemons answering one key would mean
//!   two replies). Best effort: two daemons starting at the same moment both miss it;
//! * tests, to wait until a daemon serves without knowing a model it owns.

use std::sync::Arc;
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::watch;
use zenoh::Session;

use crate::config::HealthArgs;
use crate::ownership::Ownership;
use crate::service::Service;
use crate::wire::valid_model_name;

/// The first chunk of every health key.
pub const HEALTH_ROOT: &str = "@hotgpd";

/// How long a starting daemon waits for the other daemons' health replies.
pub const OVERLAP_CHECK_TIMEOUT: Duration = Duration::from_secs(3);

/// `@hotgpd/<instance>/health`; `instance` may be `*` to ask every daemon.
pub fn health_key(instance: &str) -> String {
    format!("{HEALTH_ROOT}/{instance}/health")
}

/// An instance name is one key chunk like a model name.
pub fn check_instance(name: &str) -> anyhow::Result<()> {
    anyhow::ensure!(
        valid_model_name(name),
        "--instance {name:?} must match [A-Za-z0-9_.-]{{1,64}}"
    );
    Ok(())
}

/// The health reply.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Health {
    pub instance: String,
    /// The Zenoh session id.
    pub zid: String,
    /// The owned patterns (`<prefix>/<model-pattern>`).
    pub owns: Vec<String>,
    /// The models it serves now (owned and known).
    pub models: Vec<String>,
    pub version: String,
}

impl Health {
    fn now(service: &Service, ownership: &Ownership, instance: &str, zid: &str) -> Self {
        Self {
            instance: instance.to_string(),
            zid: zid.to_string(),
            owns: ownership.keys(),
            models: service
                .model_names()
                .into_iter()
                .filter(|m| ownership.owns_name(m))
                .collect(),
            version: crate::BUILD.to_string(),
        }
    }
}

/// Declares this daemon's health queryable and answers it until `stop` turns true, then
/// undeclares it.
pub async fn serve(
    session: &Session,
    service: Arc<Service>,
    ownership: Ownership,
    instance: String,
    mut stop: watch::Receiver<bool>,
) -> anyhow::Result<tokio::task::JoinHandle<()>> {
    let key = health_key(&instance);
    let queryable = session
        .declare_queryable(key.clone())
        .await
        .map_err(|e| anyhow::anyhow!("declaring queryable {key}: {e}"))?;
    let zid = session.zid().to_string();
    tracing::info!(%key, "health queryable declared");
    Ok(tokio::spawn(async move {
        loop {
            // The select's value holds the watch guard: take the query out before awaiting.
            let next = tokio::select! {
                _ = stop.wait_for(|s| *s) => None,
                next = queryable.handler().recv_async() => next.ok(),
            };
            let Some(query) = next else { break };
            // model_names takes the registry's read lock only: cheap enough inline.
            let health = Health::now(&service, &ownership, &instance, &zid);
            let body = serde_json::to_string(&health).unwrap_or_default();
            if let Err(e) = query.reply(query.key_expr().clone(), body).await {
                tracing::debug!("health reply failed: {e}");
            }
        }
        if let Err(e) = queryable.undeclare().await {
            tracing::warn!("undeclaring the health queryable: {e}");
        }
    }))
}

/// Every daemon that answers `@hotgpd/*/health` within `timeout`, but this session.
pub async fn others(session: &Session, timeout: Duration) -> Vec<Health> {
    let replies = match session.get(health_key("*")).timeout(timeout).await {
        Ok(r) => r,
        Err(e) => {
            tracing::warn!("asking the other daemons for their health: {e}");
            return Vec::new();
        }
    };
    let me = session.zid().to_string();
    let mut out = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            match serde_json::from_slice::<Health>(&sample.payload().to_bytes()) {
                Ok(h) if h.zid != me => out.push(h),
                Ok(_) => {}
                Err(e) => tracing::warn!("an undecodable health reply on {}: {e}", sample.key_expr()),
            }
        }
    }
    out
}

/// Fails when a reachable daemon owns a pattern that overlaps one of ours, or already uses
/// our instance name.
pub async fn refuse_overlap(session: &Session, ownership: &Ownership, instance: &str) -> anyhow::Result<()> {
    for other in others(session, OVERLAP_CHECK_TIMEOUT).await {
        if other.instance == instance {
            anyhow::bail!(
                "another hotgpd (zid {}) already serves as instance {instance:?}",
                other.zid
            );
        }
        if let Some((ours, theirs)) = ownership.overlap_with(&other.owns) {
            anyhow::bail!(
                "--own {ours:?} overlaps {theirs:?}, owned by hotgpd instance {:?} (zid {}): both \
                 would answer the same keys; stop it or choose disjoint patterns",
                other.instance,
                other.zid
            );
        }
    }
    Ok(())
}

/// `hotgpd health`: asks one daemon (or any, without `--instance`) for its health and
/// prints each reply as one JSON line; an error when none answered in time.
pub fn probe(args: &HealthArgs) -> anyhow::Result<()> {
    if let Some(i) = &args.instance {
        check_instance(i)?;
    }
    anyhow::ensure!(
        args.timeout.is_finite() && args.timeout > 0.0,
        "--timeout must be positive"
    );
    let (config, via) = match &args.zenoh_config {
        Some(p) => (
            zenoh::Config::from_file(p).map_err(|e| anyhow::anyhow!("zenoh config {}: {e}", p.display()))?,
            p.display().to_string(),
        ),
        None => (client_config(&args.connect)?, args.connect.clone()),
    };
    let key = health_key(args.instance.as_deref().unwrap_or("*"));
    let timeout = Duration::from_secs_f64(args.timeout);
    // Zenoh needs a multi-threaded runtime; one worker is plenty for one query.
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .worker_threads(1)
        .enable_all()
        .build()?;
    runtime.block_on(async {
        let session = zenoh::open(config)
            .await
            .map_err(|e| anyhow::anyhow!("cannot connect via {via}: {e}"))?;
        let replies = session
            .get(&key)
            .timeout(timeout)
            .await
            .map_err(|e| anyhow::anyhow!("query {key}: {e}"))?;
        let mut answered = 0;
        while let Ok(reply) = replies.recv_async().await {
            match reply.result() {
                Ok(sample) => {
                    println!("{}", String::from_utf8_lossy(&sample.payload().to_bytes()));
                    answered += 1;
                }
                Err(e) => eprintln!(
                    "hotgpd: error reply to {key}: {}",
                    String::from_utf8_lossy(&e.payload().to_bytes())
                ),
            }
        }
        let _ = session.close().await;
        anyhow::ensure!(answered > 0, "no hotgpd answered {key} via {via} within {:?}", timeout);
        Ok(())
    })
}

/// A client-mode session connected to `endpoint` only, scouting off.
fn client_config(endpoint: &str) -> anyhow::Result<zenoh::Config> {
    let mut c = zenoh::Config::default();
    let set = |c: &mut zenoh::Config, k: &str, v: String| {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow::anyhow!("zenoh config {k} = {v}: {e}"))
    };
    set(&mut c, "mode", "\"client\"".into())?;
    set(&mut c, "connect/endpoints", serde_json::to_string(&[endpoint])?)?;
    set(&mut c, "listen/endpoints", "[]".into())?;
    set(&mut c, "scouting/multicast/enabled", "false".into())?;
    set(&mut c, "scouting/gossip/enabled", "false".into())?;
    Ok(c)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_instances() {
        assert_eq!(health_key("a"), "@hotgpd/a/health");
        assert!(check_instance("hotgpd-a").is_ok());
        for bad in ["", "a/b", "*", "@x", "a b"] {
            assert!(check_instance(bad).is_err(), "{bad}");
        }
    }
}
