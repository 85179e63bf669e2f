//! Which models this hotgpd answers for, and the one-writer lock on its data directory.
//!
//! # Ownership
//! A daemon owns a set of *patterns*, each `<prefix>/<model-pattern>`: the prefix is one or
//! more literal key chunks, the model pattern one chunk that is a model name (`cheetah`),
//! `*` (every model under the prefix) or a Zenoh sub-chunk wildcard (`cheetah-$*`). For
//! each pattern the daemon declares the operation queryables `<pattern>/<op>` and one
//! catch-all `<pattern>/*` that answers BAD_KEY for an unknown operation; for each
//! distinct prefix, the listing `<prefix>/list`, which lists only the models of the
//! daemon's patterns under that prefix (several daemons sharing a prefix each answer it
//! with their own models; the client merges the replies). Nothing else:
//!
//! * a key no pattern matches never reaches this daemon, so it never answers for, and never
//!   creates, a model it does not own;
//! * a key that no daemon owns gets no reply at all; the client turns that into
//!   `NoServerError` naming the key (a Zenoh get with no matching queryable ends at once).
//!   No daemon can answer "unowned" honestly: only the set of all daemons knows;
//! * keys under prefixes of different depths never meet (`hotgp/<m>/<op>` has three
//!   chunks, `hotgp/b/<m>/<op>` four), so daemons on nested prefixes do not shadow each
//!   other as the old `<prefix>/**` catch-all did.
//!
//! Two patterns of one daemon must not overlap (that would be two replies from one
//! session), and since models are stored by name alone, two patterns under different
//! prefixes must not match the same name either: [`Ownership::new`] refuses both. Two
//! *daemons* with overlapping patterns would both answer; [`crate::health`] lets a
//! starting daemon see the others' patterns and refuse to start.
//!
//! Without `--own` a daemon owns `<key_prefix>/*`, as before.
//!
//! # One writer per data directory
//! [`DataDirLock`] takes an exclusive `flock` on `<data-dir>/hotgpd.lock` before the
//! database is opened and holds it for the life of the process; the kernel drops it when
//! the process ends, also on `kill -9`. A second hotgpd on the same directory exits at
//! start saying which pid holds it. Taking over a model is therefore: stop the daemon that
//! owns it, then start one on the same data directory whose patterns cover it (SQLite's own
//! locks would let two processes interleave writes, and each daemon keeps its models in
//! memory, so two writers would each serve a stale copy).

use std::fs::File;
use std::io::Write;
use std::os::fd::AsRawFd;
use std::path::{Path, PathBuf};

use anyhow::Context;
use zenoh::key_expr::OwnedKeyExpr;

use crate::wire::{list_key, valid_model_name, Op};

/// The lock file's name inside the data directory.
pub const LOCK_FILE: &str = "hotgpd.lock";

/// Which queryable a query came through.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Queryable {
    /// `<pattern>/<op>`.
    Model(Op),
    /// `<prefix>/list`, one per distinct prefix.
    List,
    /// `<pattern>/*`: BAD_KEY for an unknown operation.
    CatchAll,
}

/// One owned pattern, split into its literal prefix and its model chunk.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pattern {
    /// Literal chunks before the model, e.g. `hotgp` or `lab/hotgp`.
    pub prefix: String,
    /// The model chunk: a name, `*` or a `$*` pattern.
    pub model: String,
}

impl Pattern {
    /// `<prefix>/<model>`.
    pub fn key(&self) -> String {
        format!("{}/{}", self.prefix, self.model)
    }

    /// Parses `text`: a full pattern `<prefix>/<model-pattern>`, or a bare model pattern
    /// (no `/`), which goes under `default_prefix`.
    pub fn parse(text: &str, default_prefix: &str) -> anyhow::Result<Self> {
        let full = if text.contains('/') {
            text.to_string()
        } else {
            format!("{default_prefix}/{text}")
        };
        let bad = |why: &str| anyhow::anyhow!("--own {text:?}: {why}");
        OwnedKeyExpr::try_from(full.clone())
            .map_err(|e| bad(&format!("not a canonical Zenoh key expression ({e})")))?;
        let (prefix, model) = full.rsplit_once('/').ok_or_else(|| bad("no prefix"))?;
        if prefix
            .split('/')
            .any(|c| c.is_empty() || c.contains(['*', '$', '?', '#', '@']))
        {
            return Err(bad(
                "the prefix must be literal chunks (wildcards go in the model chunk only)",
            ));
        }
        let wildcard = model == "*" || model.contains("$*");
        if model == "**" || model.starts_with('@') {
            return Err(bad("the model chunk must be one name, `*` or a `$*` pattern"));
        }
        if !wildcard && !valid_model_name(model) {
            return Err(bad("the model name must match [A-Za-z0-9_.-]{1,64}"));
        }
        if let Some(op) = Op::ALL.into_iter().find(|op| op.as_str() == model) {
            return Err(bad(&format!(
                "{:?} is an operation; the pattern names models (e.g. {prefix}/*)",
                op.as_str()
            )));
        }
        Ok(Self {
            prefix: prefix.to_string(),
            model: model.to_string(),
        })
    }

    /// The model chunks of `self` and `other` can match one model name.
    fn models_intersect(&self, other: &Pattern) -> bool {
        // Compare the chunks under one common literal prefix.
        let a = OwnedKeyExpr::try_from(format!("m/{}", self.model));
        let b = OwnedKeyExpr::try_from(format!("m/{}", other.model));
        match (a, b) {
            (Ok(a), Ok(b)) => a.intersects(&b),
            _ => true,
        }
    }
}

/// The patterns a daemon owns; see the module docs.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Ownership {
    patterns: Vec<Pattern>,
}

impl Ownership {
    /// From `--own` values (empty: everything under `key_prefix`).
    pub fn new(own: &[String], key_prefix: &str) -> anyhow::Result<Self> {
        let patterns = if own.is_empty() {
            vec![Pattern::parse("*", key_prefix)?]
        } else {
            own.iter()
                .map(|p| Pattern::parse(p, key_prefix))
                .collect::<anyhow::Result<Vec<_>>>()?
        };
        for (i, a) in patterns.iter().enumerate() {
            for b in &patterns[i + 1..] {
                if a.models_intersect(b) {
                    let why = if a.prefix == b.prefix {
                        "overlap: one query would be answered twice"
                    } else {
                        "can match the same model name, and models are stored by name alone"
                    };
                    anyhow::bail!("--own {:?} and {:?} {why}", a.key(), b.key());
                }
            }
        }
        Ok(Self { patterns })
    }

    /// Everything under one prefix (what `server::run` serves when given only a prefix).
    pub fn whole_prefix(prefix: &str) -> Self {
        Self {
            patterns: vec![Pattern {
                prefix: prefix.to_string(),
                model: "*".to_string(),
            }],
        }
    }

    pub fn patterns(&self) -> &[Pattern] {
        &self.patterns
    }

    /// The patterns as key expressions, for logs and the health reply.
    pub fn keys(&self) -> Vec<String> {
        self.patterns.iter().map(Pattern::key).collect()
    }

    /// Every queryable to declare: `(which, prefix, key)`.
    pub fn queryables(&self) -> Vec<(Queryable, String, String)> {
        let mut out = Vec::new();
        let mut prefixes: Vec<&str> = Vec::new();
        for p in &self.patterns {
            let base = p.key();
            for op in Op::ALL {
                out.push((
                    Queryable::Model(op),
                    p.prefix.clone(),
                    format!("{base}/{}", op.as_str()),
                ));
            }
            out.push((Queryable::CatchAll, p.prefix.clone(), format!("{base}/*")));
            if !prefixes.contains(&p.prefix.as_str()) {
                prefixes.push(&p.prefix);
            }
        }
        for prefix in prefixes {
            out.push((Queryable::List, prefix.to_string(), list_key(prefix)));
        }
        out
    }

    /// Whether model `name` is owned by a pattern under `prefix` (what that prefix's
    /// listing shows).
    pub fn owns_under(&self, prefix: &str, name: &str) -> bool {
        let Ok(key) = OwnedKeyExpr::try_from(format!("m/{name}")) else {
            return false;
        };
        self.patterns
            .iter()
            .filter(|p| p.prefix == prefix)
            .any(|p| OwnedKeyExpr::try_from(format!("m/{}", p.model)).is_ok_and(|pat| pat.includes(&key)))
    }

    /// Whether model `name` is owned under some prefix.
    pub fn owns_name(&self, name: &str) -> bool {
        let Ok(key) = OwnedKeyExpr::try_from(format!("m/{name}")) else {
            return false;
        };
        self.patterns
            .iter()
            .any(|p| OwnedKeyExpr::try_from(format!("m/{}", p.model)).is_ok_and(|pat| pat.includes(&key)))
    }

    /// The first pattern of `self` that can match a model key of `other`, as a pair of
    /// keys, or None when no model could be answered by both.
    pub fn overlap_with(&self, other: &[String]) -> Option<(String, String)> {
        for theirs in other {
            let Ok(theirs_p) = Pattern::parse(theirs, "_") else {
                continue;
            };
            for ours in &self.patterns {
                if ours.prefix == theirs_p.prefix && ours.models_intersect(&theirs_p) {
                    return Some((ours.key(), theirs.clone()));
                }
            }
        }
        None
    }
}

/// An exclusive lock on a data directory, held until dropped (see the module docs).
#[derive(Debug)]
pub struct DataDirLock {
    _file: File,
    path: PathBuf,
}

impl DataDirLock {
    /// Creates `dir` if needed and locks it, or fails saying who holds it.
    pub fn acquire(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir).with_context(|| format!("creating the data dir {}", dir.display()))?;
        let path = dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .with_context(|| format!("opening {}", path.display()))?;
        // SAFETY: flock on a file descriptor we own for the duration of the call.
        let rc = unsafe { libc::flock(file.as_raw_fd(), libc::LOCK_EX | libc::LOCK_NB) };
        if rc != 0 {
            let err = std::io::Error::last_os_error();
            if err.raw_os_error() == Some(libc::EWOULDBLOCK) {
                let holder = std::fs::read_to_string(&path).unwrap_or_default();
                let holder = holder.trim();
                anyhow::bail!(
                    "the data dir {} is in use by another hotgpd ({}); one writer at a time: stop \
                     it first, or give this one its own --data-dir",
                    dir.display(),
                    if holder.is_empty() { "pid unknown" } else { holder }
                );
            }
            return Err(err).with_context(|| format!("locking {}", path.display()));
        }
        file.set_len(0)?;
        writeln!(file, "pid {}", std::process::id())?;
        file.flush()?;
        Ok(Self { _file: file, path })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn own(list: &[&str]) -> anyhow::Result<Ownership> {
        Ownership::new(&list.iter().map(|s| s.to_string()).collect::<Vec<_>>(), "hotgp")
    }

    #[test]
    fn default_owns_the_whole_prefix() {
        let o = own(&[]).unwrap();
        assert_eq!(o.keys(), vec!["hotgp/*"]);
        assert_eq!(o, Ownership::whole_prefix("hotgp"));
        let q = o.queryables();
        assert_eq!(q.len(), Op::ALL.len() + 2);
        assert!(q
            .iter()
            .any(|(w, _, k)| *w == Queryable::Model(Op::Rollout) && k == "hotgp/*/rollout"));
        assert!(q
            .iter()
            .any(|(w, _, k)| *w == Queryable::Model(Op::Delete) && k == "hotgp/*/delete"));
        assert!(q
            .iter()
            .any(|(w, p, k)| *w == Queryable::CatchAll && p == "hotgp" && k == "hotgp/*/*"));
        assert!(q
            .iter()
            .any(|(w, p, k)| *w == Queryable::List && p == "hotgp" && k == "hotgp/list"));
    }

    #[test]
    fn one_listing_per_prefix_listing_only_its_patterns() {
        let o = own(&["cheetah", "reacher-$*", "lab/x/p-$*"]).unwrap();
        let lists: Vec<(String, String)> = o
            .queryables()
            .into_iter()
            .filter(|(w, _, _)| *w == Queryable::List)
            .map(|(_, p, k)| (p, k))
            .collect();
        assert_eq!(
            lists,
            vec![
                ("hotgp".to_string(), "hotgp/list".to_string()),
                ("lab/x".to_string(), "lab/x/list".to_string())
            ]
        );
        assert!(o.owns_under("hotgp", "cheetah"));
        assert!(o.owns_under("hotgp", "reacher-2"));
        assert!(!o.owns_under("hotgp", "p-1"), "owned, but under lab/x");
        assert!(o.owns_under("lab/x", "p-1"));
        assert!(!o.owns_under("hotgp", "pusher"));
        assert!(!o.owns_under("nowhere", "cheetah"));
    }

    #[test]
    fn names_patterns_and_prefixes() {
        let o = own(&["cheetah", "reacher-$*", "lab/x/p-$*"]).unwrap();
        assert_eq!(o.keys(), vec!["hotgp/cheetah", "hotgp/reacher-$*", "lab/x/p-$*"]);
        assert!(o.owns_name("cheetah"));
        assert!(o.owns_name("reacher-7"));
        assert!(o.owns_name("p-1"));
        assert!(!o.owns_name("pusher"));
        assert!(own(&["lab/x/*"]).unwrap().owns_name("anything"));
    }

    #[test]
    fn rejects_bad_and_overlapping_patterns() {
        for bad in [
            "hotgp/**",
            "hot*/a",
            "hotgp/a/b$*/c",
            "a b",
            "hotgp/rollout",
            "@x",
            "hotgp/",
            "/a",
        ] {
            assert!(own(&[bad]).is_err(), "{bad} should be rejected");
        }
        assert!(own(&["a-$*", "a-1"]).is_err(), "same prefix, overlapping models");
        assert!(own(&["*", "a"]).is_err());
        assert!(own(&["hotgp/a", "lab/a"]).is_err(), "one name under two prefixes");
        assert!(own(&["a-$*", "b-$*"]).is_ok());
    }

    #[test]
    fn overlap_between_daemons() {
        let a = own(&["a-$*"]).unwrap();
        assert_eq!(
            a.overlap_with(&["hotgp/*".to_string()]),
            Some(("hotgp/a-$*".into(), "hotgp/*".into()))
        );
        assert_eq!(a.overlap_with(&["hotgp/b-$*".to_string()]), None);
        assert_eq!(
            a.overlap_with(&["hotgp/b/*".to_string()]),
            None,
            "a deeper prefix never meets"
        );
    }

    #[test]
    fn second_lock_on_one_dir_is_refused_until_the_first_drops() {
        let dir = tempfile::tempdir().unwrap();
        let first = DataDirLock::acquire(dir.path()).unwrap();
        let err = DataDirLock::acquire(dir.path()).unwrap_err().to_string();
        assert!(err.contains("in use by another hotgpd"), "{err}");
        assert!(err.contains(&format!("pid {}", std::process::id())), "{err}");
        drop(first);
        let again = DataDirLock::acquire(dir.path()).unwrap();
        assert!(again.path().ends_with(LOCK_FILE));
    }
}
