//! Durable state in `<data-dir>/hotgpd.sqlite3` (SQLite, WAL, `synchronous=FULL`, so a
//! committed transaction survives a kill -9 or power loss).
//!
//! Schema (version 1, `PRAGMA user_version`):
//! * `models(name PK, state_dim, action_dim, config_json, default_rule, created_unix)`:
//!   `config_json` is the resolved `ModelConfig`, `default_rule` an encoded `pb::Rule`.
//! * `batches(id PK autoincrement, model, rows, states, actions, next_states, rewards)`: one
//!   row per acknowledged transitions batch; the arrays are the request's little-endian
//!   f64 bytes, row-major (`rows × d`, `rows × m`, `rows × d`, `rows`). One blob per array
//!   keeps a commit to a handful of page writes whatever the batch size.
//! * `snapshots(model PK, version, bytes, written_unix)`: the last fitted model
//!   (`HotGpModel::to_bytes`); older snapshots are replaced, they are never served again.
//!
//! Blocking: every method does disk I/O; call them from blocking threads, never from the
//! async runtime.

use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{SystemTime, UNIX_EPOCH};

use rusqlite::{params, Connection, OptionalExtension};

const SCHEMA_VERSION: i64 = 1;
pub const DB_FILE: &str = "hotgpd.sqlite3";

/// What defines a model apart from its data and weights.
#[derive(Clone, Debug, PartialEq)]
pub struct ModelRow {
    pub name: String,
    pub state_dim: usize,
    pub action_dim: usize,
    pub config_json: String,
    /// Encoded `pb::Rule`.
    pub default_rule: Vec<u8>,
}

/// One committed batch, as stored.
#[derive(Clone, Debug, PartialEq)]
pub struct BatchRow {
    pub rows: usize,
    pub states: Vec<u8>,
    pub actions: Vec<u8>,
    pub next_states: Vec<u8>,
    pub rewards: Vec<u8>,
}

/// A model as found on disk at start.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredModel {
    pub row: ModelRow,
    pub batches: Vec<BatchRow>,
    /// `(version, bytes)` of the last snapshot.
    pub snapshot: Option<(u64, Vec<u8>)>,
}

/// The database. One connection behind a mutex: SQLite serializes writers anyway, and the
/// mutex is held only for one statement or transaction.
pub struct Store {
    conn: Mutex<Connection>,
    path: PathBuf,
}

fn now_unix() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn to_i64(v: usize) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

fn to_usize(v: i64) -> rusqlite::Result<usize> {
    usize::try_from(v).map_err(|_| rusqlite::Error::IntegralValueOutOfRange(0, v))
}

impl Store {
    /// Opens (creating if needed) the database in `dir`.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let path = dir.join(DB_FILE);
        let conn = Connection::open(&path)?;
        // WAL: readers never block the writer; FULL: fsync the WAL on every commit, which
        // is what makes an ack mean "durable".
        let mode: String = conn.pragma_update_and_check(None, "journal_mode", "WAL", |r| r.get(0))?;
        anyhow::ensure!(
            mode.eq_ignore_ascii_case("wal"),
            "{}: cannot enable WAL (got {mode})",
            path.display()
        );
        conn.pragma_update(None, "synchronous", "FULL")?;
        conn.pragma_update(None, "foreign_keys", "ON")?;
        conn.busy_timeout(std::time::Duration::from_secs(10))?;
        let version: i64 = conn.pragma_query_value(None, "user_version", |r| r.get(0))?;
        if version > SCHEMA_VERSION {
            anyhow::bail!(
                "{} has schema version {version}, this hotgpd knows {SCHEMA_VERSION}",
                path.display()
            );
        }
        conn.execute_batch(
            "BEGIN;
             CREATE TABLE IF NOT EXISTS models(
                 name TEXT PRIMARY KEY,
                 state_dim INTEGER NOT NULL,
                 action_dim INTEGER NOT NULL,
                 config_json TEXT NOT NULL,
                 default_rule BLOB NOT NULL,
                 created_unix REAL NOT NULL);
             CREATE TABLE IF NOT EXISTS batches(
                 id INTEGER PRIMARY KEY AUTOINCREMENT,
                 model TEXT NOT NULL REFERENCES models(name),
                 rows INTEGER NOT NULL,
                 states BLOB NOT NULL,
                 actions BLOB NOT NULL,
                 next_states BLOB NOT NULL,
                 rewards BLOB NOT NULL);
             CREATE INDEX IF NOT EXISTS batches_by_model ON batches(model, id);
             CREATE TABLE IF NOT EXISTS snapshots(
                 model TEXT PRIMARY KEY REFERENCES models(name),
                 version INTEGER NOT NULL,
                 bytes BLOB NOT NULL,
                 written_unix REAL NOT NULL);
             PRAGMA user_version = 1;
             COMMIT;",
        )?;
        Ok(Self {
            conn: Mutex::new(conn),
            path,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave a half-done transaction behind
        // (rusqlite rolls back on drop), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    pub fn create_model(&self, row: &ModelRow) -> rusqlite::Result<()> {
        let conn = self.conn();
        insert_model(&conn, row)
    }

    /// Commits one batch (and, for a model created by it, the model row) in one
    /// transaction. Returns after the commit is durable.
    pub fn append_batch(&self, model: &str, create: Option<&ModelRow>, batch: &BatchRow) -> rusqlite::Result<()> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        if let Some(row) = create {
            insert_model(&tx, row)?;
        }
        tx.execute(
            "INSERT INTO batches(model, rows, states, actions, next_states, rewards) VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
            params![
                model,
                to_i64(batch.rows),
                batch.states,
                batch.actions,
                batch.next_states,
                batch.rewards
            ],
        )?;
        tx.commit()
    }

    /// Replaces the model's snapshot.
    pub fn put_snapshot(&self, model: &str, version: u64, bytes: &[u8]) -> rusqlite::Result<()> {
        let conn = self.conn();
        conn.execute(
            "INSERT INTO snapshots(model, version, bytes, written_unix) VALUES (?1, ?2, ?3, ?4)
             ON CONFLICT(model) DO UPDATE SET version = excluded.version, bytes = excluded.bytes,
                 written_unix = excluded.written_unix",
            params![model, i64::try_from(version).unwrap_or(i64::MAX), bytes, now_unix()],
        )?;
        Ok(())
    }

    /// Every model with its batches (in commit order) and last snapshot.
    pub fn load_all(&self) -> rusqlite::Result<Vec<StoredModel>> {
        let conn = self.conn();
        let rows: Vec<ModelRow> = {
            let mut stmt = conn
                .prepare("SELECT name, state_dim, action_dim, config_json, default_rule FROM models ORDER BY name")?;
            let it = stmt.query_map([], |r| {
                Ok(ModelRow {
                    name: r.get(0)?,
                    state_dim: to_usize(r.get(1)?)?,
                    action_dim: to_usize(r.get(2)?)?,
                    config_json: r.get(3)?,
                    default_rule: r.get(4)?,
                })
            })?;
            it.collect::<rusqlite::Result<_>>()?
        };
        let mut out = Vec::with_capacity(rows.len());
        for row in rows {
            let batches = {
                let mut stmt = conn.prepare(
                    "SELECT rows, states, actions, next_states, rewards FROM batches WHERE model = ?1 ORDER BY id",
                )?;
                let it = stmt.query_map([&row.name], |r| {
                    Ok(BatchRow {
                        rows: to_usize(r.get(0)?)?,
                        states: r.get(1)?,
                        actions: r.get(2)?,
                        next_states: r.get(3)?,
                        rewards: r.get(4)?,
                    })
                })?;
                it.collect::<rusqlite::Result<Vec<_>>>()?
            };
            let snapshot = conn
                .query_row(
                    "SELECT version, bytes FROM snapshots WHERE model = ?1",
                    [&row.name],
                    |r| Ok((r.get::<_, i64>(0)?, r.get::<_, Vec<u8>>(1)?)),
                )
                .optional()?
                .map(|(v, b)| (u64::try_from(v).unwrap_or(0), b));
            out.push(StoredModel { row, batches, snapshot });
        }
        Ok(out)
    }
}

fn insert_model(conn: &Connection, row: &ModelRow) -> rusqlite::Result<()> {
    conn.execute(
        "INSERT INTO models(name, state_dim, action_dim, config_json, default_rule, created_unix)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6)",
        params![
            row.name,
            to_i64(row.state_dim),
            to_i64(row.action_dim),
            row.config_json,
            row.default_rule,
            now_unix()
        ],
    )?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(name: &str) -> ModelRow {
        ModelRow {
            name: name.into(),
            state_dim: 2,
            action_dim: 1,
            config_json: "{}".into(),
            default_rule: vec![1, 2, 3],
        }
    }

    fn batch(rows: usize, fill: u8) -> BatchRow {
        BatchRow {
            rows,
            states: vec![fill; rows * 16],
            actions: vec![fill; rows * 8],
            next_states: vec![fill.wrapping_add(1); rows * 16],
            rewards: vec![fill.wrapping_add(2); rows * 8],
        }
    }

    #[test]
    fn round_trip_through_reopen() {
        let dir = tempfile::tempdir().unwrap();
        {
            let s = Store::open(dir.path()).unwrap();
            s.append_batch("a", Some(&row("a")), &batch(3, 7)).unwrap();
            s.append_batch("a", None, &batch(5, 9)).unwrap();
            s.create_model(&row("b")).unwrap();
            s.put_snapshot("a", 1, b"first").unwrap();
            s.put_snapshot("a", 2, b"second").unwrap();
        }
        let s = Store::open(dir.path()).unwrap();
        let all = s.load_all().unwrap();
        assert_eq!(all.len(), 2);
        assert_eq!(all[0].row, row("a"));
        assert_eq!(all[0].batches, vec![batch(3, 7), batch(5, 9)]);
        assert_eq!(all[0].snapshot, Some((2, b"second".to_vec())));
        assert_eq!(all[1].row, row("b"));
        assert!(all[1].batches.is_empty());
        assert_eq!(all[1].snapshot, None);
    }

    #[test]
    fn failed_commit_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        s.create_model(&row("a")).unwrap();
        // Creating "a" again inside the batch transaction fails on the primary key: the
        // batch must not be stored either.
        assert!(s.append_batch("a", Some(&row("a")), &batch(2, 1)).is_err());
        // A batch for a model that does not exist violates the foreign key.
        assert!(s.append_batch("zz", None, &batch(2, 1)).is_err());
        assert!(s.load_all().unwrap()[0].batches.is_empty());
    }

    #[test]
    fn crash_without_close_keeps_commits() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        s.append_batch("a", Some(&row("a")), &batch(4, 3)).unwrap();
        s.put_snapshot("a", 1, b"snap").unwrap();
        // Leak the connection: no close, no WAL checkpoint, as after a kill -9.
        std::mem::forget(s);
        let s2 = Store::open(dir.path()).unwrap();
        let all = s2.load_all().unwrap();
        assert_eq!(all[0].batches, vec![batch(4, 3)]);
        assert_eq!(all[0].snapshot, Some((1, b"snap".to_vec())));
    }
}
