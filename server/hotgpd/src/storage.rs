//! Durable state in `<data-dir>/hotgpd.sqlite3` (SQLite, WAL, `synchronous=FULL`, so a
//! committed transaction survives a kill -9 or power loss).
//!
//! Schema (version 3, `PRAGMA user_version`):
//! * `models(name PK, state_dim, action_dim, config_json, default_rule, created_unix,
//!   uid, evicted, last_used_unix)`: `config_json` is the resolved model config (the
//!   model library's `ModelConfig` plus the server's `max_transitions`), `default_rule`
//!   an encoded `pb::Rule`; `uid` tells a model from a later one of the same name (every
//!   write checks it, so a request that raced a delete cannot write into the successor);
//!   `evicted` counts the rows the FIFO capacity dropped; `last_used_unix` is the last
//!   request that touched the model, written lazily (with commits and at unload).
//! * `batches(id PK autoincrement, model, rows, states, actions, next_states, rewards)`: one
//!   row per acknowledged transitions batch; the arrays are the request's little-endian
//!   f64 bytes, row-major (`rows × d`, `rows × m`, `rows × d`, `rows`). One blob per array
//!   keeps a commit to a handful of page writes whatever the batch size. FIFO eviction
//!   deletes the oldest batches and trims the oldest survivor in the same transaction as
//!   the insert that overflowed the capacity. `crc` is the CRC-32 of the row (see
//!   [`batch_crc`]).
//! * `snapshots(model PK, version, bytes, written_unix, crc)`: the last fitted model
//!   (`HotGpModel::to_bytes`) and the CRC-32 of its version and bytes; older snapshots
//!   are replaced, they are never served again.
//!
//! Version 1 databases (no `uid`, `evicted`, `last_used_unix`) and version 2 ones (no
//! `crc`) are migrated in place at open, in one transaction each; the migration to version
//! 3 computes the CRCs of the rows already there (damage they held before it goes
//! unnoticed; a row it cannot read keeps a NULL `crc` and is not checked).
//!
//! Damage. SQLite notices a damaged page of its tree when a read crosses it, but not
//! changed bytes inside a blob: the CRCs catch those. A model's data is therefore read
//! batch by batch ([`Store::load`]): a batch that is unreadable or fails its CRC is left
//! out and reported in [`StoredData::problems`], and a snapshot that does the same is
//! reported with its version, so the server serves what is intact and says what is not.
//! The index read at start falls back to one query per model when the one over all
//! models fails ([`Store::index`]). Nothing damaged is deleted or rewritten.
//!
//! Blocking: every method does disk I/O; call them from blocking threads, never from the
//! async runtime.

use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, RwLock};
use std::time::{SystemTime, UNIX_EPOCH};

use rusqlite::{params, Connection, OptionalExtension, Transaction};

const SCHEMA_VERSION: i64 = 3;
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
    /// Tells this model from another one of the same name created after a delete.
    pub uid: u64,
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

/// A model as the index lists it at start: its definition and counters, no data.
#[derive(Clone, Debug, PartialEq)]
pub struct IndexEntry {
    pub row: ModelRow,
    pub created_unix: f64,
    pub last_used_unix: f64,
    /// Rows stored now.
    pub rows: u64,
    /// Rows dropped by the FIFO capacity so far.
    pub evicted: u64,
    /// Bytes of the stored transitions and snapshot.
    pub bytes: u64,
    /// Version of the stored snapshot (0: none).
    pub version: u64,
    /// Why the counters could not be read (a damaged page); they are 0 then, and the
    /// model's load says what is left.
    pub damage: Option<String>,
}

/// A model's data as loaded on its first request.
#[derive(Clone, Debug, PartialEq)]
pub struct StoredData {
    /// The intact batches, in commit order.
    pub batches: Vec<BatchRow>,
    /// `(version, bytes)` of the last snapshot, if it is intact.
    pub snapshot: Option<(u64, Vec<u8>)>,
    pub evicted: u64,
    /// Version of a stored snapshot that could not be read or failed its CRC (0: none).
    pub lost_snapshot: u64,
    /// Batches left out (unreadable or failing their CRC) and their rows, where known.
    pub lost_batches: u64,
    pub lost_rows: u64,
    /// What was damaged, one line each.
    pub problems: Vec<String>,
}

/// Oldest rows to drop in the transaction of an append: `rows` rows of a model whose
/// rows are `row_bytes` wide per array (state, action: `d·8`, `m·8`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Eviction {
    pub rows: usize,
    pub state_dim: usize,
    pub action_dim: usize,
}

/// Where a test may pause a write, just before its commit (see [`Store::set_test_hook`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HookPoint<'a> {
    CreateModel(&'a str),
    Batch(&'a str),
    Snapshot(&'a str),
    Delete(&'a str),
}

/// A test hook, called inside a write transaction just before it commits.
pub type TestHook = Arc<dyn Fn(HookPoint<'_>) + Send + Sync>;

/// Why a write was refused.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    /// SQLite failed (disk full, I/O error, corruption).
    #[error(transparent)]
    Sqlite(#[from] rusqlite::Error),
    /// The model is gone, or was deleted and created again (different uid).
    #[error("model {0:?} no longer exists")]
    Gone(String),
}

/// The database. One connection for writes behind a mutex (SQLite serializes writers
/// anyway; the mutex is held only for one statement or transaction) and one for reads
/// (the index, loading a model), which WAL lets run while a write commits.
pub struct Store {
    conn: Mutex<Connection>,
    reader: Mutex<Connection>,
    path: PathBuf,
    hook: RwLock<Option<TestHook>>,
}

pub fn now_unix() -> f64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map(|d| d.as_secs_f64())
        .unwrap_or(0.0)
}

fn to_i64(v: usize) -> i64 {
    i64::try_from(v).unwrap_or(i64::MAX)
}

/// uids are stored as SQLite's signed 64-bit integers, bit for bit.
fn uid_to_sql(uid: u64) -> i64 {
    i64::from_ne_bytes(uid.to_ne_bytes())
}

fn uid_from_sql(v: i64) -> u64 {
    u64::from_ne_bytes(v.to_ne_bytes())
}

fn to_usize(v: i64) -> rusqlite::Result<usize> {
    usize::try_from(v).map_err(|_| rusqlite::Error::IntegralValueOutOfRange(0, v))
}

fn to_u64(v: i64) -> u64 {
    u64::try_from(v).unwrap_or(0)
}

impl Store {
    /// Opens (creating or migrating if needed) the database in `dir`.
    pub fn open(dir: &Path) -> anyhow::Result<Self> {
        std::fs::create_dir_all(dir)?;
        let path = dir.join(DB_FILE);
        let mut conn = Connection::open(&path)?;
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
             COMMIT;",
        )?;
        if version < 2 {
            // Version 1 (or a new file): the lifecycle columns.
            conn.execute_batch(
                "BEGIN;
                 ALTER TABLE models ADD COLUMN uid INTEGER NOT NULL DEFAULT 0;
                 ALTER TABLE models ADD COLUMN evicted INTEGER NOT NULL DEFAULT 0;
                 ALTER TABLE models ADD COLUMN last_used_unix REAL NOT NULL DEFAULT 0;
                 UPDATE models SET last_used_unix = created_unix;
                 PRAGMA user_version = 2;
                 COMMIT;",
            )?;
        }
        if version < 3 {
            // Version 2: the CRCs, computed for the rows already there in the same
            // transaction, so that they are checked from now on too.
            let tx = conn.transaction()?;
            tx.execute_batch(
                "ALTER TABLE batches ADD COLUMN crc INTEGER;
                 ALTER TABLE snapshots ADD COLUMN crc INTEGER;",
            )?;
            let (batches, snapshots, unreadable) = backfill_crcs(&tx)?;
            tx.pragma_update(None, "user_version", SCHEMA_VERSION)?;
            tx.commit()?;
            if batches + snapshots + unreadable > 0 {
                tracing::info!(
                    batches,
                    snapshots,
                    unreadable,
                    "schema 3: CRCs computed for the rows written before it"
                );
            }
        }
        let reader = Connection::open_with_flags(
            &path,
            rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )?;
        reader.busy_timeout(std::time::Duration::from_secs(10))?;
        Ok(Self {
            conn: Mutex::new(conn),
            reader: Mutex::new(reader),
            path,
            hook: RwLock::new(None),
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Installs a hook every write calls just before its commit (tests pause writes with
    /// it to show what other requests can do meanwhile). Not for production use.
    #[doc(hidden)]
    pub fn set_test_hook(&self, hook: Option<TestHook>) {
        *self.hook.write().unwrap_or_else(|p| p.into_inner()) = hook;
    }

    fn run_hook(&self, at: HookPoint<'_>) {
        let hook = self.hook.read().unwrap_or_else(|p| p.into_inner()).clone();
        if let Some(h) = hook {
            h(at);
        }
    }

    fn conn(&self) -> std::sync::MutexGuard<'_, Connection> {
        // A panic while holding the lock cannot leave a half-done transaction behind
        // (rusqlite rolls back on drop), so a poisoned lock is still usable.
        self.conn.lock().unwrap_or_else(|p| p.into_inner())
    }

    fn reader(&self) -> std::sync::MutexGuard<'_, Connection> {
        self.reader.lock().unwrap_or_else(|p| p.into_inner())
    }

    /// Commits a new model row.
    pub fn create_model(&self, row: &ModelRow) -> Result<(), StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        insert_model(&tx, row)?;
        self.run_hook(HookPoint::CreateModel(&row.name));
        tx.commit()?;
        Ok(())
    }

    /// Commits one batch (and, for a model created by it, the model row), the eviction of
    /// the oldest rows it pushes over the capacity, and the model's last-used time, in one
    /// transaction. Returns after the commit is durable.
    pub fn append_batch(
        &self,
        model: &str,
        uid: u64,
        create: Option<&ModelRow>,
        batch: &BatchRow,
        evict: Option<Eviction>,
    ) -> Result<(), StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        if let Some(row) = create {
            insert_model(&tx, row)?;
        }
        check_uid(&tx, model, uid)?;
        tx.execute(
            "INSERT INTO batches(model, rows, states, actions, next_states, rewards, crc)
             VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
            params![
                model,
                to_i64(batch.rows),
                batch.states,
                batch.actions,
                batch.next_states,
                batch.rewards,
                batch_crc(batch),
            ],
        )?;
        if let Some(e) = evict {
            evict_oldest(&tx, model, e)?;
        }
        tx.execute(
            "UPDATE models SET last_used_unix = ?2 WHERE name = ?1",
            params![model, now_unix()],
        )?;
        self.run_hook(HookPoint::Batch(model));
        tx.commit()?;
        Ok(())
    }

    /// Replaces the model's snapshot.
    pub fn put_snapshot(&self, model: &str, uid: u64, version: u64, bytes: &[u8]) -> Result<(), StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        check_uid(&tx, model, uid)?;
        tx.execute(
            "INSERT INTO snapshots(model, version, bytes, written_unix, crc) VALUES (?1, ?2, ?3, ?4, ?5)
             ON CONFLICT(model) DO UPDATE SET version = excluded.version, bytes = excluded.bytes,
                 written_unix = excluded.written_unix, crc = excluded.crc",
            params![
                model,
                i64::try_from(version).unwrap_or(i64::MAX),
                bytes,
                now_unix(),
                snapshot_crc(version, bytes)
            ],
        )?;
        tx.execute(
            "UPDATE models SET last_used_unix = ?2 WHERE name = ?1",
            params![model, now_unix()],
        )?;
        self.run_hook(HookPoint::Snapshot(model));
        tx.commit()?;
        Ok(())
    }

    /// Deletes the model, its batches and its snapshot in one transaction; returns the
    /// number of transition rows removed.
    pub fn delete_model(&self, model: &str, uid: u64) -> Result<u64, StoreError> {
        let mut conn = self.conn();
        let tx = conn.transaction()?;
        check_uid(&tx, model, uid)?;
        let rows: i64 = tx.query_row(
            "SELECT COALESCE(SUM(rows), 0) FROM batches WHERE model = ?1",
            [model],
            |r| r.get(0),
        )?;
        tx.execute("DELETE FROM batches WHERE model = ?1", [model])?;
        tx.execute("DELETE FROM snapshots WHERE model = ?1", [model])?;
        tx.execute("DELETE FROM models WHERE name = ?1", [model])?;
        self.run_hook(HookPoint::Delete(model));
        tx.commit()?;
        Ok(to_u64(rows))
    }

    /// Records when the model was last used (lazily: at unload).
    pub fn touch(&self, model: &str, uid: u64, last_used_unix: f64) -> Result<(), StoreError> {
        let conn = self.conn();
        conn.execute(
            "UPDATE models SET last_used_unix = MAX(last_used_unix, ?3) WHERE name = ?1 AND uid = ?2",
            params![model, uid_to_sql(uid), last_used_unix],
        )?;
        Ok(())
    }

    /// Every model's definition and counters, without reading any data blob (SQLite keeps
    /// a blob's length in the record header).
    ///
    /// If the query over all models fails (a damaged page of `batches` or `snapshots`),
    /// each model is asked on its own and those whose counters cannot be read get
    /// [`IndexEntry::damage`]; only an unreadable `models` table is an error.
    pub fn index(&self) -> rusqlite::Result<Vec<IndexEntry>> {
        let conn = self.reader();
        match Self::index_all(&conn) {
            Ok(entries) => Ok(entries),
            Err(e) => {
                tracing::error!(
                    database = %self.path.display(),
                    "reading the index failed ({e}); reading each model on its own. quick_check: {}",
                    quick_check(&conn)
                );
                Self::index_each(&conn)
            }
        }
    }

    fn index_all(conn: &Connection) -> rusqlite::Result<Vec<IndexEntry>> {
        let mut stmt = conn.prepare(
            "SELECT m.name, m.state_dim, m.action_dim, m.config_json, m.default_rule, m.uid,
                    m.created_unix, m.last_used_unix, m.evicted,
                    COALESCE(b.rows, 0), COALESCE(b.bytes, 0),
                    COALESCE(s.version, 0), COALESCE(LENGTH(s.bytes), 0)
             FROM models m
             LEFT JOIN (SELECT model, SUM(rows) AS rows,
                               SUM(LENGTH(states) + LENGTH(actions) + LENGTH(next_states)
                                   + LENGTH(rewards)) AS bytes
                        FROM batches GROUP BY model) b ON b.model = m.name
             LEFT JOIN snapshots s ON s.model = m.name
             ORDER BY m.name",
        )?;
        let it = stmt.query_map([], |r| {
            Ok(IndexEntry {
                row: model_row(r)?,
                created_unix: r.get(6)?,
                last_used_unix: r.get(7)?,
                evicted: to_u64(r.get(8)?),
                rows: to_u64(r.get(9)?),
                bytes: to_u64(r.get::<_, i64>(10)?) + to_u64(r.get::<_, i64>(12)?),
                version: to_u64(r.get(11)?),
                damage: None,
            })
        })?;
        it.collect()
    }

    /// The index model by model: the definitions, then each model's counters (through the
    /// `batches_by_model` index and the snapshot's primary key, so a damaged page costs
    /// only the models whose rows are on it).
    fn index_each(conn: &Connection) -> rusqlite::Result<Vec<IndexEntry>> {
        let mut stmt = conn.prepare(
            "SELECT name, state_dim, action_dim, config_json, default_rule, uid,
                    created_unix, last_used_unix, evicted
             FROM models ORDER BY name",
        )?;
        let entries = stmt
            .query_map([], |r| {
                Ok(IndexEntry {
                    row: model_row(r)?,
                    created_unix: r.get(6)?,
                    last_used_unix: r.get(7)?,
                    evicted: to_u64(r.get(8)?),
                    rows: 0,
                    bytes: 0,
                    version: 0,
                    damage: None,
                })
            })?
            .collect::<rusqlite::Result<Vec<_>>>()?;
        let counters = |name: &str| -> rusqlite::Result<(u64, u64, u64)> {
            let (rows, bytes): (i64, i64) = conn.query_row(
                "SELECT COALESCE(SUM(rows), 0),
                        COALESCE(SUM(LENGTH(states) + LENGTH(actions) + LENGTH(next_states)
                                     + LENGTH(rewards)), 0)
                 FROM batches WHERE model = ?1",
                [name],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )?;
            let snap: Option<(i64, i64)> = conn
                .query_row(
                    "SELECT version, LENGTH(bytes) FROM snapshots WHERE model = ?1",
                    [name],
                    |r| Ok((r.get(0)?, r.get(1)?)),
                )
                .optional()?;
            let (version, snap_bytes) = snap.unwrap_or((0, 0));
            Ok((to_u64(rows), to_u64(bytes) + to_u64(snap_bytes), to_u64(version)))
        };
        Ok(entries
            .into_iter()
            .map(|mut e| {
                match counters(&e.row.name) {
                    Ok((rows, bytes, version)) => (e.rows, e.bytes, e.version) = (rows, bytes, version),
                    Err(err) => e.damage = Some(err.to_string()),
                }
                e
            })
            .collect())
    }

    /// The model's intact batches (in commit order) and last snapshot, and what was left
    /// out as damaged (see the module docs). An error only when not even the list of its
    /// batches can be read.
    pub fn load(&self, model: &str, uid: u64) -> Result<StoredData, StoreError> {
        let conn = self.reader();
        // One read transaction: the batches, counters and snapshot of one commit.
        conn.execute_batch("BEGIN")?;
        let out = Self::load_in(&conn, model, uid);
        let _ = conn.execute_batch("COMMIT");
        out
    }

    fn load_in(conn: &Connection, model: &str, uid: u64) -> Result<StoredData, StoreError> {
        let evicted: Option<i64> = conn
            .query_row(
                "SELECT evicted FROM models WHERE name = ?1 AND uid = ?2",
                params![model, uid_to_sql(uid)],
                |r| r.get(0),
            )
            .optional()?;
        let evicted = evicted.ok_or_else(|| StoreError::Gone(model.to_string()))?;
        let mut out = StoredData {
            batches: Vec::new(),
            snapshot: None,
            evicted: to_u64(evicted),
            lost_snapshot: 0,
            lost_batches: 0,
            lost_rows: 0,
            problems: Vec::new(),
        };
        // The ids alone come from the index (model, id), without touching the table.
        let ids = conn
            .prepare("SELECT id FROM batches INDEXED BY batches_by_model WHERE model = ?1 ORDER BY id")?
            .query_map([model], |r| r.get::<_, i64>(0))?
            .collect::<rusqlite::Result<Vec<_>>>()?;
        let mut stmt = conn.prepare(&format!("SELECT {BATCH_COLUMNS}, crc FROM batches WHERE id = ?1"))?;
        for id in ids {
            let read = stmt.query_row([id], |r| Ok((batch_from_row(r)?, r.get::<_, Option<i64>>(5)?)));
            match read {
                Ok((batch, crc)) if crc.is_none_or(|c| c == batch_crc(&batch)) => out.batches.push(batch),
                Ok((batch, _)) => {
                    out.lost_batches += 1;
                    out.lost_rows += batch.rows as u64;
                    out.problems
                        .push(format!("batch {id} ({} rows) fails its CRC", batch.rows));
                }
                Err(e) => {
                    out.lost_batches += 1;
                    out.problems.push(format!("batch {id} is unreadable: {e}"));
                }
            }
        }
        let version: Option<i64> = match conn
            .query_row("SELECT version FROM snapshots WHERE model = ?1", [model], |r| r.get(0))
            .optional()
        {
            Ok(v) => v,
            Err(e) => {
                out.problems.push(format!("the snapshot's row is unreadable: {e}"));
                None
            }
        };
        if let Some(version) = version {
            let version = to_u64(version);
            let read = conn.query_row("SELECT bytes, crc FROM snapshots WHERE model = ?1", [model], |r| {
                Ok((r.get::<_, Vec<u8>>(0)?, r.get::<_, Option<i64>>(1)?))
            });
            match read {
                Ok((bytes, crc)) if crc.is_none_or(|c| c == snapshot_crc(version, &bytes)) => {
                    out.snapshot = Some((version, bytes));
                }
                Ok(_) => {
                    out.lost_snapshot = version;
                    out.problems
                        .push(format!("the snapshot of version {version} fails its CRC"));
                }
                Err(e) => {
                    out.lost_snapshot = version;
                    out.problems
                        .push(format!("the snapshot of version {version} is unreadable: {e}"));
                }
            }
        }
        Ok(out)
    }
}

/// The first findings of `PRAGMA quick_check` (for the log), or why it could not run.
fn quick_check(conn: &Connection) -> String {
    let run = || -> rusqlite::Result<Vec<String>> {
        let mut stmt = conn.prepare("PRAGMA quick_check(5)")?;
        let rows = stmt.query_map([], |r| r.get::<_, String>(0))?;
        rows.collect()
    };
    match run() {
        Ok(lines) => lines.join("; "),
        Err(e) => format!("could not run ({e})"),
    }
}

fn model_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<ModelRow> {
    Ok(ModelRow {
        name: r.get(0)?,
        state_dim: to_usize(r.get(1)?)?,
        action_dim: to_usize(r.get(2)?)?,
        config_json: r.get(3)?,
        default_rule: r.get(4)?,
        uid: uid_from_sql(r.get(5)?),
    })
}

/// CRC-32 (IEEE) of a batch: its row count (u64 LE), then its four arrays' bytes.
pub fn batch_crc(b: &BatchRow) -> i64 {
    let mut h = crc32fast::Hasher::new();
    h.update(&(b.rows as u64).to_le_bytes());
    for part in [&b.states, &b.actions, &b.next_states, &b.rewards] {
        h.update(part);
    }
    i64::from(h.finalize())
}

/// Computes the CRC of every batch and snapshot row whose `crc` is NULL (the rows of a
/// database written before schema 3). A row that cannot be read keeps its NULL and is
/// counted, so a damaged page does not stop the migration. Returns (batches, snapshots,
/// unreadable).
fn backfill_crcs(tx: &Transaction<'_>) -> rusqlite::Result<(u64, u64, u64)> {
    let (batches, bad_batches) = fill_null_crcs(tx, "batches", "id", BATCH_COLUMNS, |r| {
        Ok(batch_crc(&batch_from_row(r)?))
    })?;
    let (snapshots, bad_snapshots) = fill_null_crcs(tx, "snapshots", "model", "version, bytes", |r| {
        Ok(snapshot_crc(to_u64(r.get(0)?), &r.get::<_, Vec<u8>>(1)?))
    })?;
    Ok((batches, snapshots, bad_batches + bad_snapshots))
}

/// Sets `crc` to `crc_of` of `columns` for each row of `table` whose `crc` is NULL, one
/// row (by `key`) at a time. Returns (filled, unreadable).
fn fill_null_crcs(
    tx: &Transaction<'_>,
    table: &str,
    key: &str,
    columns: &str,
    crc_of: impl Fn(&rusqlite::Row<'_>) -> rusqlite::Result<i64>,
) -> rusqlite::Result<(u64, u64)> {
    let keys = tx
        .prepare(&format!("SELECT {key} FROM {table} WHERE crc IS NULL"))?
        .query_map([], |r| r.get::<_, rusqlite::types::Value>(0))?
        .collect::<rusqlite::Result<Vec<_>>>()?;
    let mut read = tx.prepare(&format!("SELECT {columns} FROM {table} WHERE {key} = ?1"))?;
    let mut write = tx.prepare(&format!("UPDATE {table} SET crc = ?1 WHERE {key} = ?2"))?;
    let (mut filled, mut unreadable) = (0, 0);
    for k in keys {
        match read.query_row([&k], &crc_of) {
            Ok(crc) => {
                write.execute(params![crc, k])?;
                filled += 1;
            }
            Err(e) => {
                tracing::warn!(table, key = ?k, error = %e, "unreadable while computing its CRC; left unchecked");
                unreadable += 1;
            }
        }
    }
    Ok((filled, unreadable))
}

/// The columns [`batch_from_row`] reads, in its order.
const BATCH_COLUMNS: &str = "rows, states, actions, next_states, rewards";

fn batch_from_row(r: &rusqlite::Row<'_>) -> rusqlite::Result<BatchRow> {
    Ok(BatchRow {
        rows: to_usize(r.get(0)?)?,
        states: r.get(1)?,
        actions: r.get(2)?,
        next_states: r.get(3)?,
        rewards: r.get(4)?,
    })
}

/// CRC-32 (IEEE) of a snapshot: its version (u64 LE), then its bytes.
pub fn snapshot_crc(version: u64, bytes: &[u8]) -> i64 {
    let mut h = crc32fast::Hasher::new();
    h.update(&version.to_le_bytes());
    h.update(bytes);
    i64::from(h.finalize())
}

fn insert_model(conn: &Connection, row: &ModelRow) -> rusqlite::Result<()> {
    let now = now_unix();
    conn.execute(
        "INSERT INTO models(name, state_dim, action_dim, config_json, default_rule, created_unix, uid,
                            evicted, last_used_unix)
         VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, 0, ?6)",
        params![
            row.name,
            to_i64(row.state_dim),
            to_i64(row.action_dim),
            row.config_json,
            row.default_rule,
            now,
            uid_to_sql(row.uid),
        ],
    )?;
    Ok(())
}

/// `Gone` unless `model` exists with this `uid`.
fn check_uid(tx: &Transaction<'_>, model: &str, uid: u64) -> Result<(), StoreError> {
    let found: Option<i64> = tx
        .query_row("SELECT uid FROM models WHERE name = ?1", [model], |r| r.get(0))
        .optional()?;
    match found {
        Some(u) if uid_from_sql(u) == uid => Ok(()),
        _ => Err(StoreError::Gone(model.to_string())),
    }
}

/// Drops the oldest `e.rows` rows of `model`: whole batches first, then the front of the
/// oldest survivor (its blobs cut with `substr`, which counts bytes on a BLOB).
fn evict_oldest(tx: &Transaction<'_>, model: &str, e: Eviction) -> Result<(), StoreError> {
    let mut left = e.rows;
    while left > 0 {
        let oldest: Option<(i64, i64)> = tx
            .query_row(
                "SELECT id, rows FROM batches WHERE model = ?1 ORDER BY id LIMIT 1",
                [model],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .optional()?;
        let Some((id, rows)) = oldest else { break };
        let rows = to_usize(rows)?;
        if rows <= left {
            tx.execute("DELETE FROM batches WHERE id = ?1", [id])?;
            left -= rows;
        } else {
            // Cut the front `left` rows off the oldest survivor and write its new CRC.
            let mut b = tx.query_row(
                &format!("SELECT {BATCH_COLUMNS} FROM batches WHERE id = ?1"),
                [id],
                batch_from_row,
            )?;
            let cut = |v: &mut Vec<u8>, width: usize| {
                v.drain(..(left * width).min(v.len()));
            };
            cut(&mut b.states, e.state_dim * 8);
            cut(&mut b.actions, e.action_dim * 8);
            cut(&mut b.next_states, e.state_dim * 8);
            cut(&mut b.rewards, 8);
            b.rows -= left;
            tx.execute(
                "UPDATE batches SET rows = ?2, states = ?3, actions = ?4, next_states = ?5,
                     rewards = ?6, crc = ?7
                 WHERE id = ?1",
                params![
                    id,
                    to_i64(b.rows),
                    b.states,
                    b.actions,
                    b.next_states,
                    b.rewards,
                    batch_crc(&b)
                ],
            )?;
            left = 0;
        }
    }
    let dropped = to_i64(e.rows - left);
    tx.execute(
        "UPDATE models SET evicted = evicted + ?2 WHERE name = ?1",
        params![model, dropped],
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
            uid: 7,
        }
    }

    /// `rows` rows of a 2 × 1 model whose every f64 of row `i` is `first + i`.
    fn batch(rows: usize, first: u8) -> BatchRow {
        let vals = |k: usize| -> Vec<u8> {
            (0..rows)
                .flat_map(|i| std::iter::repeat_n(f64::from(first + i as u8), k))
                .flat_map(f64::to_le_bytes)
                .collect()
        };
        BatchRow {
            rows,
            states: vals(2),
            actions: vals(1),
            next_states: vals(2),
            rewards: vals(1),
        }
    }

    #[test]
    fn round_trip_through_reopen() {
        let dir = tempfile::tempdir().unwrap();
        {
            let s = Store::open(dir.path()).unwrap();
            s.append_batch("a", 7, Some(&row("a")), &batch(3, 7), None).unwrap();
            s.append_batch("a", 7, None, &batch(5, 9), None).unwrap();
            s.create_model(&row("b")).unwrap();
            s.put_snapshot("a", 7, 1, b"first").unwrap();
            s.put_snapshot("a", 7, 2, b"second").unwrap();
        }
        let s = Store::open(dir.path()).unwrap();
        let index = s.index().unwrap();
        assert_eq!(index.len(), 2);
        assert_eq!(index[0].row, row("a"));
        assert_eq!((index[0].rows, index[0].version, index[0].evicted), (8, 2, 0));
        assert_eq!(index[0].bytes, 8 * 6 * 8 + 6);
        assert_eq!(index[1].row, row("b"));
        assert_eq!((index[1].rows, index[1].version, index[1].bytes), (0, 0, 0));
        let a = s.load("a", 7).unwrap();
        assert_eq!(a.batches, vec![batch(3, 7), batch(5, 9)]);
        assert_eq!(a.snapshot, Some((2, b"second".to_vec())));
        let b = s.load("b", 7).unwrap();
        assert!(b.batches.is_empty());
        assert_eq!(b.snapshot, None);
        assert!(matches!(s.load("a", 8), Err(StoreError::Gone(_))), "wrong uid");
    }

    #[test]
    fn failed_commit_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        s.create_model(&row("a")).unwrap();
        // Creating "a" again inside the batch transaction fails on the primary key: the
        // batch must not be stored either.
        assert!(s.append_batch("a", 7, Some(&row("a")), &batch(2, 1), None).is_err());
        // A batch for a model that does not exist, or under another uid, is refused.
        assert!(matches!(
            s.append_batch("zz", 7, None, &batch(2, 1), None),
            Err(StoreError::Gone(_))
        ));
        assert!(matches!(
            s.append_batch("a", 8, None, &batch(2, 1), None),
            Err(StoreError::Gone(_))
        ));
        assert!(matches!(s.put_snapshot("a", 8, 1, b"x"), Err(StoreError::Gone(_))));
        assert!(s.load("a", 7).unwrap().batches.is_empty());
    }

    #[test]
    fn crash_without_close_keeps_commits() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        s.append_batch("a", 7, Some(&row("a")), &batch(4, 3), None).unwrap();
        s.put_snapshot("a", 7, 1, b"snap").unwrap();
        // Leak the connection: no close, no WAL checkpoint, as after a kill -9.
        std::mem::forget(s);
        let s2 = Store::open(dir.path()).unwrap();
        let a = s2.load("a", 7).unwrap();
        assert_eq!(a.batches, vec![batch(4, 3)]);
        assert_eq!(a.snapshot, Some((1, b"snap".to_vec())));
    }

    #[test]
    fn eviction_drops_whole_batches_then_trims_the_oldest() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        let e = |rows| {
            Some(Eviction {
                rows,
                state_dim: 2,
                action_dim: 1,
            })
        };
        s.append_batch("a", 7, Some(&row("a")), &batch(3, 0), None).unwrap();
        s.append_batch("a", 7, None, &batch(3, 10), None).unwrap();
        // Capacity 5 after a third batch of 3: drop 4 rows = the first batch and one row of
        // the second.
        s.append_batch("a", 7, None, &batch(3, 20), e(4)).unwrap();
        let a = s.load("a", 7).unwrap();
        assert_eq!(a.evicted, 4);
        let mut second = batch(3, 10);
        let cut = batch(2, 11);
        second.rows = 2;
        second.states = cut.states;
        second.actions = cut.actions;
        second.next_states = cut.next_states;
        second.rewards = cut.rewards;
        assert_eq!(a.batches, vec![second, batch(3, 20)]);
        drop(s);
        let s = Store::open(dir.path()).unwrap();
        let index = s.index().unwrap();
        assert_eq!((index[0].rows, index[0].evicted), (5, 4), "durable across reopen");
    }

    #[test]
    fn delete_removes_everything_durably() {
        let dir = tempfile::tempdir().unwrap();
        {
            let s = Store::open(dir.path()).unwrap();
            s.append_batch("a", 7, Some(&row("a")), &batch(3, 0), None).unwrap();
            s.put_snapshot("a", 7, 1, b"snap").unwrap();
            s.create_model(&row("b")).unwrap();
            assert!(matches!(s.delete_model("a", 9), Err(StoreError::Gone(_))));
            assert_eq!(s.delete_model("a", 7).unwrap(), 3);
            assert!(matches!(s.delete_model("a", 7), Err(StoreError::Gone(_))));
        }
        let s = Store::open(dir.path()).unwrap();
        let names: Vec<String> = s.index().unwrap().into_iter().map(|e| e.row.name).collect();
        assert_eq!(names, vec!["b".to_string()]);
        let conn = s.conn();
        let left: i64 = conn
            .query_row(
                "SELECT (SELECT COUNT(*) FROM batches) + (SELECT COUNT(*) FROM snapshots)",
                [],
                |r| r.get(0),
            )
            .unwrap();
        assert_eq!(left, 0);
    }

    #[test]
    fn a_changed_blob_fails_its_crc_and_is_left_out() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        s.append_batch("a", 7, Some(&row("a")), &batch(3, 0), None).unwrap();
        s.append_batch("a", 7, None, &batch(2, 10), None).unwrap();
        s.put_snapshot("a", 7, 4, b"snap").unwrap();
        {
            // What a damaged page does to a blob: its bytes change, SQLite cannot tell.
            let conn = s.conn();
            conn.execute(
                "UPDATE batches SET rewards = zeroblob(24) WHERE id = (SELECT MIN(id) FROM batches)",
                [],
            )
            .unwrap();
            conn.execute("UPDATE snapshots SET bytes = x'00'", []).unwrap();
        }
        let a = s.load("a", 7).unwrap();
        assert_eq!(a.batches, vec![batch(2, 10)]);
        assert_eq!((a.lost_batches, a.lost_rows, a.lost_snapshot), (1, 3, 4));
        assert_eq!(a.snapshot, None);
        assert_eq!(a.problems.len(), 2, "{:?}", a.problems);
        // The counters still count what is stored (damage shows at load).
        assert_eq!(s.index().unwrap()[0].rows, 5);
    }

    #[test]
    fn a_trimmed_batch_keeps_a_valid_crc() {
        let dir = tempfile::tempdir().unwrap();
        let s = Store::open(dir.path()).unwrap();
        let e = Some(Eviction {
            rows: 2,
            state_dim: 2,
            action_dim: 1,
        });
        s.append_batch("a", 7, Some(&row("a")), &batch(3, 0), None).unwrap();
        s.append_batch("a", 7, None, &batch(3, 10), e).unwrap();
        let a = s.load("a", 7).unwrap();
        assert_eq!(a.batches, vec![batch(1, 2), batch(3, 10)]);
        assert_eq!((a.lost_batches, a.evicted), (0, 2), "{:?}", a.problems);
    }

    #[test]
    fn a_version_1_database_is_migrated() {
        let dir = tempfile::tempdir().unwrap();
        {
            let conn = Connection::open(dir.path().join(DB_FILE)).unwrap();
            conn.execute_batch(
                "CREATE TABLE models(name TEXT PRIMARY KEY, state_dim INTEGER NOT NULL,
                     action_dim INTEGER NOT NULL, config_json TEXT NOT NULL,
                     default_rule BLOB NOT NULL, created_unix REAL NOT NULL);
                 INSERT INTO models VALUES ('old', 2, 1, '{}', x'', 12.5);
                 PRAGMA user_version = 1;",
            )
            .unwrap();
        }
        let s = Store::open(dir.path()).unwrap();
        let index = s.index().unwrap();
        assert_eq!(index.len(), 1);
        assert_eq!((index[0].row.uid, index[0].last_used_unix), (0, 12.5));
        s.append_batch("old", 0, None, &batch(2, 0), None).unwrap();
        assert_eq!(s.load("old", 0).unwrap().batches.len(), 1);
    }

    #[test]
    fn a_version_2_database_gets_crcs_for_its_rows_and_they_catch_later_damage() {
        let dir = tempfile::tempdir().unwrap();
        let b = batch(3, 7);
        {
            let conn = Connection::open(dir.path().join(DB_FILE)).unwrap();
            conn.execute_batch(
                "CREATE TABLE models(name TEXT PRIMARY KEY, state_dim INTEGER NOT NULL,
                     action_dim INTEGER NOT NULL, config_json TEXT NOT NULL,
                     default_rule BLOB NOT NULL, created_unix REAL NOT NULL,
                     uid INTEGER NOT NULL DEFAULT 0, evicted INTEGER NOT NULL DEFAULT 0,
                     last_used_unix REAL NOT NULL DEFAULT 0);
                 CREATE TABLE batches(id INTEGER PRIMARY KEY AUTOINCREMENT,
                     model TEXT NOT NULL REFERENCES models(name), rows INTEGER NOT NULL,
                     states BLOB NOT NULL, actions BLOB NOT NULL, next_states BLOB NOT NULL,
                     rewards BLOB NOT NULL);
                 CREATE INDEX batches_by_model ON batches(model, id);
                 CREATE TABLE snapshots(model TEXT PRIMARY KEY REFERENCES models(name),
                     version INTEGER NOT NULL, bytes BLOB NOT NULL, written_unix REAL NOT NULL);
                 INSERT INTO models VALUES ('old', 2, 1, '{}', x'', 1.0, 5, 0, 1.0);
                 INSERT INTO snapshots VALUES ('old', 4, x'0102030405', 1.0);
                 PRAGMA user_version = 2;",
            )
            .unwrap();
            for _ in 0..2 {
                conn.execute(
                    "INSERT INTO batches(model, rows, states, actions, next_states, rewards)
                     VALUES ('old', 3, ?1, ?2, ?3, ?4)",
                    params![b.states, b.actions, b.next_states, b.rewards],
                )
                .unwrap();
            }
        }
        let s = Store::open(dir.path()).unwrap();
        {
            let conn = s.conn();
            let version: i64 = conn.pragma_query_value(None, "user_version", |r| r.get(0)).unwrap();
            assert_eq!(version, SCHEMA_VERSION);
            let crcs: Vec<Option<i64>> = conn
                .prepare("SELECT crc FROM batches ORDER BY id")
                .unwrap()
                .query_map([], |r| r.get(0))
                .unwrap()
                .collect::<rusqlite::Result<_>>()
                .unwrap();
            assert_eq!(crcs, vec![Some(batch_crc(&b)); 2]);
            let snap: Option<i64> = conn.query_row("SELECT crc FROM snapshots", [], |r| r.get(0)).unwrap();
            assert_eq!(snap, Some(snapshot_crc(4, &[1, 2, 3, 4, 5])));
        }
        let intact = s.load("old", 5).unwrap();
        assert_eq!(
            (intact.batches, intact.snapshot),
            (vec![b.clone(); 2], Some((4, vec![1, 2, 3, 4, 5])))
        );
        // One changed byte in an old row is now caught, as in a row written after the migration.
        {
            let conn = s.conn();
            let mut states = b.states.clone();
            states[0] ^= 1;
            conn.execute("UPDATE batches SET states = ?1 WHERE id = 2", [states])
                .unwrap();
            conn.execute("UPDATE snapshots SET bytes = x'0102030406'", []).unwrap();
        }
        let damaged = s.load("old", 5).unwrap();
        assert_eq!(
            (
                damaged.batches.len(),
                damaged.lost_batches,
                damaged.lost_rows,
                damaged.lost_snapshot
            ),
            (1, 1, 3, 4),
            "{:?}",
            damaged.problems
        );
        drop(s);
        // A second open migrates nothing and keeps the CRCs.
        let s = Store::open(dir.path()).unwrap();
        assert_eq!(s.load("old", 5).unwrap().lost_batches, 1);
    }
}
