//! SQLite backend: one file, WAL journal, a busy timeout, and write transactions that take the
//! write lock up front (`BEGIN IMMEDIATE`) so a read-then-write transaction never fails with
//! `SQLITE_BUSY` halfway. SQLite serialises writers, so the claim needs no `SKIP LOCKED`:
//! one `UPDATE … WHERE id = (SELECT …) RETURNING …` is atomic. No cross-process wake-ups: workers
//! in other processes find new tasks by polling (`Store::wait_for_work`'s timeout).

use std::str::FromStr;

use sqlx::sqlite::{SqliteConnectOptions, SqliteJournalMode, SqlitePoolOptions, SqliteSynchronous};
use sqlx::SqlitePool;

use super::shared::{shared_sql, task_columns};
use super::{StoreError, ACQUIRE_TIMEOUT, SQLITE_BUSY_TIMEOUT};

pub(super) struct SqliteBackend {
    pool: SqlitePool,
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
            // WAL + NORMAL survives process crashes without losing committed transactions;
            // only an OS crash or power loss may drop the last ones.
            .synchronous(SqliteSynchronous::Normal)
            .busy_timeout(SQLITE_BUSY_TIMEOUT)
            .foreign_keys(true);
        let pool = SqlitePoolOptions::new()
            .max_connections(max_connections.max(1))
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
        _tx: &mut sqlx::Transaction<'static, sqlx::Sqlite>,
    ) -> Result<(), sqlx::Error> {
        Ok(())
    }

    fn db(op: &'static str) -> impl FnOnce(sqlx::Error) -> StoreError {
        move |source| StoreError::Database {
            op,
            retryable: is_retryable(&source),
            source,
        }
    }
}

fn is_retryable(error: &sqlx::Error) -> bool {
    match error {
        sqlx::Error::Database(e) => e
            .code()
            .and_then(|code| code.parse::<i64>().ok())
            .is_some_and(|code| matches!(code & 0xff, SQLITE_BUSY | SQLITE_LOCKED)),
        sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::WorkerCrashed => true,
        _ => false,
    }
}

shared_sql!(SqliteBackend, sqlx::Sqlite);
