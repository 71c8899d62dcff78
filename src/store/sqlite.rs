//! SQLite backend: one file, WAL journal, a busy timeout, and write transactions that take the
//! write lock up front (`BEGIN IMMEDIATE`) so a read-then-write transaction never fails with
//! `SQLITE_BUSY` halfway. SQLite serialises writers, so the claim needs no `SKIP LOCKED`:
//! one `UPDATE … WHERE id = (SELECT …) RETURNING …` is atomic. No cross-process wake-ups: workers
//! in other processes find new tasks by polling (`Store::wait_for_work`'s timeout).

use std::str::FromStr;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::SqlitePool;

use super::ingest::ingest_sql;
use super::shared::{shared_sql, task_columns};
use super::{StoreError, ACQUIRE_TIMEOUT, SQLITE_BUSY_TIMEOUT};

pub(super) struct SqliteBackend {
    pub(super) pool: SqlitePool,
}

/// SQLite result codes worth another try (primary code of the extended code).
const SQLITE_BUSY: i64 = 5;
const SQLITE_LOCKED: i64 = 6;

impl SqliteBackend {
    pub(super) async fn connect(url: &str, max_connections: u32) -> Result<Self, StoreError> {
        let connect = |source| StoreError::Connect {
            backend: "sqlite",
            source,
        };
        let options = SqliteConnectOptions::from_str(url)
            .map_err(connect)?
            .create_if_missing(true)
            .journal_mode(SqliteJournalMode::Wal)
            // FULL: a commit (the 202 of an upload) survives power loss, not only a crash.
            .synchronous(SqliteSynchronous::Full)
            .busy_timeout(SQLITE_BUSY_TIMEOUT)
            .foreign_keys(true);
        let file = options.get_filename();
        let in_memory = file.as_os_str().is_empty() || file.as_os_str() == ":memory:";
        if let Some(dir) = file
            .parent()
            .filter(|d| !in_memory && !d.as_os_str().is_empty())
        {
            std::fs::create_dir_all(dir).map_err(|e| connect(sqlx::Error::Io(e)))?;
        }
        // An in-memory database lives and dies with its one connection: keep exactly one.
        let pool = if in_memory {
            SqlitePoolOptions::new()
                .max_connections(1)
                .min_connections(1)
                .idle_timeout(None)
                .max_lifetime(None)
        } else {
            SqlitePoolOptions::new().max_connections(max_connections.max(1))
        };
        let pool = pool
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(options)
            .await
            .map_err(connect)?;
        Ok(Self { pool })
    }

    pub(super) async fn migrate(&self) -> Result<(), StoreError> {
        sqlx::migrate!("./migrations/sqlite")
            .run(&self.pool)
            .await?;
        Ok(())
    }

    const CLAIM_SQL: &'static str = concat!(
        "UPDATE tasks SET state = 'leased', attempts = attempts + 1, locked_by = $1, ",
        "lease_expires_at = $2 WHERE id = (SELECT id FROM tasks WHERE state = 'queued' ",
        "AND run_after <= $3 ORDER BY job_id, id LIMIT 1) RETURNING ",
        task_columns!()
    );

    async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Sqlite>, sqlx::Error> {
        self.pool.begin_with("BEGIN IMMEDIATE").await
    }

    async fn notify_enqueued(
        &self,
        _tx: &mut sqlx::Transaction<'static, sqlx::Sqlite>,
    ) -> Result<(), sqlx::Error> {
        Ok(())
    }

    /// Busy and locked (the primary code of an extended result code).
    fn retryable_code(code: &str) -> bool {
        code.parse::<i64>()
            .is_ok_and(|code| matches!(code & 0xff, SQLITE_BUSY | SQLITE_LOCKED))
    }
}

shared_sql!(SqliteBackend, sqlx::Sqlite);
ingest_sql!(SqliteBackend);
