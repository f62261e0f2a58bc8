//! The SQLite [`Store`]: one file, WAL mode, `synchronous = NORMAL` (a commit survives a
//! process crash; a power loss may lose the last commits but never corrupts the file). Rows
//! keep the fields the journal is queried by (`state`, `attempt`, `worker_id`, the unique
//! idempotency key) as columns and the whole record as JSON.

use std::path::Path;

use rusqlite::{Connection, OptionalExtension, params};

use super::{Mutation, Snapshot, Store, StoreError};
use crate::model::{EventRecord, JobRecord, TaskRecord, WorkerRecord};

const SCHEMA: &str = "
CREATE TABLE IF NOT EXISTS jobs (
    id TEXT PRIMARY KEY,
    seq INTEGER NOT NULL,
    idempotency_key TEXT,
    state TEXT NOT NULL,
    record TEXT NOT NULL
);
CREATE UNIQUE INDEX IF NOT EXISTS jobs_idempotency_key ON jobs(idempotency_key)
    WHERE idempotency_key IS NOT NULL;
CREATE TABLE IF NOT EXISTS tasks (
    id TEXT PRIMARY KEY,
    job_id TEXT NOT NULL,
    seq INTEGER NOT NULL,
    state TEXT NOT NULL,
    attempt INTEGER NOT NULL,
    worker_id TEXT NOT NULL,
    record TEXT NOT NULL
);
CREATE INDEX IF NOT EXISTS tasks_job ON tasks(job_id);
CREATE TABLE IF NOT EXISTS workers (
    id TEXT PRIMARY KEY,
    record TEXT NOT NULL
);
CREATE TABLE IF NOT EXISTS events (
    job_id TEXT NOT NULL,
    sequence INTEGER NOT NULL,
    record TEXT NOT NULL,
    PRIMARY KEY (job_id, sequence)
);
";

pub struct SqliteStore {
    conn: Connection,
    /// Held for the store's life: one coordinator per state file.
    _lock: StateLock,
}

impl SqliteStore {
    pub fn open(path: &Path) -> Result<Self, StoreError> {
        let lock = StateLock::acquire(path)?;
        if std::fs::metadata(path).is_ok_and(|m| m.len() == 0) {
            tracing::warn!(
                state = %path.display(),
                "the state file is empty (0 bytes): starting a new journal in it"
            );
        }
        let named = |e: rusqlite::Error| StoreError::Backend(format!("{}: {e}", path.display()));
        let conn = Connection::open(path).map_err(named)?;
        (|| {
            conn.pragma_update(None, "journal_mode", "WAL")?;
            conn.pragma_update(None, "synchronous", "NORMAL")?;
            // Bound the WAL: checkpoint every ~1000 pages (Flamenco's multi-GB WAL lesson).
            conn.pragma_update(None, "wal_autocheckpoint", 1000)?;
            conn.pragma_update(None, "journal_size_limit", 64 * 1024 * 1024)?;
            conn.busy_timeout(std::time::Duration::from_secs(5))?;
            conn.execute_batch(SCHEMA)
        })()
        .map_err(named)?;
        Ok(SqliteStore { conn, _lock: lock })
    }
}

/// An exclusive lock on a state file, as PostgreSQL's `postmaster.pid` guards a data
/// directory: `<state>.lock` is locked (`flock`, released by the kernel when the holder dies,
/// so a crash leaves no stale lock) and names its holder, so a second coordinator on the same
/// state refuses to start and says who has it. SQLite's own locking would not do: in WAL mode
/// two processes may both write, each with its own in-memory view of the journal.
struct StateLock {
    _file: std::fs::File,
}

impl StateLock {
    fn acquire(state: &Path) -> Result<StateLock, StoreError> {
        use std::io::{Read, Seek, Write};
        let mut name = state.as_os_str().to_owned();
        name.push(".lock");
        let path = std::path::PathBuf::from(name);
        let io = |e: std::io::Error| StoreError::Backend(format!("{}: {e}", path.display()));
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                let holder = holder.trim();
                return Err(StoreError::Backend(format!(
                    "state file {} is in use by another coordinator ({}; lock file {}): stop \
                     it, or give this one another --state",
                    state.display(),
                    if holder.is_empty() {
                        "holder unknown"
                    } else {
                        holder
                    },
                    path.display()
                )));
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        let host = std::fs::read_to_string("/proc/sys/kernel/hostname")
            .map(|h| h.trim().to_string())
            .unwrap_or_else(|_| "unknown host".into());
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.as_secs())
            .unwrap_or(0);
        file.set_len(0).map_err(io)?;
        file.rewind().map_err(io)?;
        writeln!(
            file,
            "pid {} on {host}, since unix time {since}",
            std::process::id()
        )
        .map_err(io)?;
        file.sync_all().map_err(io)?;
        Ok(StateLock { _file: file })
    }
}

impl Store for SqliteStore {
    fn load(&mut self) -> Result<Snapshot, StoreError> {
        let mut snapshot = Snapshot::default();
        let mut stmt = self.conn.prepare("SELECT record FROM jobs ORDER BY seq")?;
        for row in stmt.query_map([], |r| r.get::<_, String>(0))? {
            snapshot
                .jobs
                .push(serde_json::from_str::<JobRecord>(&row?)?);
        }
        let mut stmt = self.conn.prepare("SELECT record FROM tasks ORDER BY seq")?;
        for row in stmt.query_map([], |r| r.get::<_, String>(0))? {
            snapshot
                .tasks
                .push(serde_json::from_str::<TaskRecord>(&row?)?);
        }
        let mut stmt = self
            .conn
            .prepare("SELECT record FROM workers ORDER BY id")?;
        for row in stmt.query_map([], |r| r.get::<_, String>(0))? {
            snapshot
                .workers
                .push(serde_json::from_str::<WorkerRecord>(&row?)?);
        }
        let mut stmt = self
            .conn
            .prepare("SELECT record FROM events ORDER BY job_id, sequence")?;
        for row in stmt.query_map([], |r| r.get::<_, String>(0))? {
            snapshot
                .events
                .push(serde_json::from_str::<EventRecord>(&row?)?);
        }
        Ok(snapshot)
    }

    fn commit(&mut self, batch: &[Mutation]) -> Result<(), StoreError> {
        let tx = self.conn.transaction()?;
        {
            let mut put_job = tx.prepare_cached(
                "INSERT INTO jobs (id, seq, idempotency_key, state, record) VALUES (?1, ?2, ?3, ?4, ?5)
                 ON CONFLICT(id) DO UPDATE SET state = excluded.state, record = excluded.record",
            )?;
            let mut put_task = tx.prepare_cached(
                "INSERT INTO tasks (id, job_id, seq, state, attempt, worker_id, record)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)
                 ON CONFLICT(id) DO UPDATE SET state = excluded.state, attempt = excluded.attempt,
                    worker_id = excluded.worker_id, record = excluded.record",
            )?;
            let mut put_worker = tx.prepare_cached(
                "INSERT INTO workers (id, record) VALUES (?1, ?2)
                 ON CONFLICT(id) DO UPDATE SET record = excluded.record",
            )?;
            let mut put_event = tx.prepare_cached(
                "INSERT OR REPLACE INTO events (job_id, sequence, record) VALUES (?1, ?2, ?3)",
            )?;
            for m in batch {
                match m {
                    Mutation::PutJob(job) => {
                        let key = job.idempotency_key.as_deref();
                        let result = put_job.execute(params![
                            job.id.as_str(),
                            job.seq as i64,
                            key,
                            job.state.as_str(),
                            serde_json::to_string(job)?
                        ]);
                        if let Err(rusqlite::Error::SqliteFailure(e, _)) = &result
                            && e.code == rusqlite::ErrorCode::ConstraintViolation
                        {
                            let owner: Option<String> = tx
                                .query_row(
                                    "SELECT id FROM jobs WHERE idempotency_key = ?1",
                                    params![key],
                                    |r| r.get(0),
                                )
                                .optional()?;
                            return Err(StoreError::DuplicateIdempotencyKey {
                                key: key.unwrap_or_default().to_string(),
                                job_id: owner.unwrap_or_default(),
                            });
                        }
                        result?;
                    }
                    Mutation::PutTask(task) => {
                        put_task.execute(params![
                            task.id.as_str(),
                            task.job_id.as_str(),
                            task.seq as i64,
                            task.state.as_str(),
                            task.attempt,
                            task.worker_id.as_ref().map_or("", |w| w.as_str()),
                            serde_json::to_string(task)?
                        ])?;
                    }
                    Mutation::PutWorker(w) => {
                        put_worker.execute(params![w.id.as_str(), serde_json::to_string(w)?])?;
                    }
                    Mutation::AppendEvent(e) => {
                        put_event.execute(params![
                            e.job_id.as_str(),
                            e.sequence as i64,
                            serde_json::to_string(e)?
                        ])?;
                    }
                }
            }
        }
        // Dropping `tx` on the error paths above rolls the whole batch back.
        tx.commit()?;
        Ok(())
    }
}
