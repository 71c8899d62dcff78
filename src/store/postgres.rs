//! Postgres backend, the scale-out engine: many worker processes on many machines claim with
//! `FOR UPDATE SKIP LOCKED` (claimers never wait on each other's rows) and are woken by
//! `LISTEN/NOTIFY` on the schema's channel ([`CHANNEL_PREFIX`]), sent in the transaction that enqueues (delivered on commit).

use std::sync::{Arc, OnceLock};
use std::time::Duration;

use sqlx::postgres::{PgConnectOptions, PgListener, PgPoolOptions};
use sqlx::PgPool;
use tokio::sync::Notify;

use super::ingest::ingest_sql;
use super::shared::{shared_sql, task_columns};
use super::{StoreError, ACQUIRE_TIMEOUT};

/// Prefix of the NOTIFY channel for "tasks were enqueued"; the schema name follows, because
/// channels are per database and deployments (or test runs) may share one in separate schemas.
pub const CHANNEL_PREFIX: &str = "dashpose_tasks_";
/// Pause before the listener tries again after losing its connection.
const LISTENER_RETRY: Duration = Duration::from_secs(1);

pub(super) struct PostgresBackend {
    pub(super) pool: PgPool,
    channel: String,
    /// The background task forwarding notifications to the store's wake-up, started on first use.
    listener: OnceLock<tokio::task::JoinHandle<()>>,
}

impl Drop for PostgresBackend {
    fn drop(&mut self) {
        if let Some(task) = self.listener.get() {
            task.abort();
        }
    }
}

impl PostgresBackend {
    pub(super) async fn connect(url: &str, max_connections: u32) -> Result<Self, StoreError> {
        let connect = |source| StoreError::Connect {
            backend: "postgres",
            source,
        };
        let options: PgConnectOptions = url.parse().map_err(connect)?;
        let pool = PgPoolOptions::new()
            .max_connections(max_connections.max(1))
            .acquire_timeout(ACQUIRE_TIMEOUT)
            .connect_with(options)
            .await
            .map_err(connect)?;
        let schema: String = sqlx::query_scalar("SELECT current_schema()")
            .fetch_one(&pool)
            .await
            .map_err(connect)?;
        let channel = format!("{CHANNEL_PREFIX}{schema}");
        Ok(Self {
            pool,
            channel,
            listener: OnceLock::new(),
        })
    }

    pub(super) async fn migrate(&self) -> Result<(), StoreError> {
        sqlx::migrate!("./migrations/postgres")
            .run(&self.pool)
            .await?;
        Ok(())
    }

    /// Starts (once) the task that LISTENs and wakes `wake` on every notification. Lost
    /// connections are retried; notifications missed meanwhile are covered by the waiters'
    /// timeouts.
    pub(super) fn ensure_listener(&self, wake: &Arc<Notify>) {
        self.listener.get_or_init(|| {
            let pool = self.pool.clone();
            let wake = Arc::clone(wake);
            let channel = self.channel.clone();
            tokio::spawn(async move {
                loop {
                    let listener = async {
                        let mut listener = PgListener::connect_with(&pool).await?;
                        listener.listen(&channel).await?;
                        loop {
                            listener.recv().await?;
                            wake.notify_waiters();
                        }
                    };
                    let result: Result<(), sqlx::Error> = listener.await;
                    if let Err(error) = result {
                        tracing::warn!(%error, "task notification listener lost; retrying");
                    }
                    // Whatever was announced while reconnecting: let waiters look.
                    wake.notify_waiters();
                    tokio::time::sleep(LISTENER_RETRY).await;
                }
            })
        });
    }

    const CLAIM_SQL: &'static str = concat!(
        "UPDATE tasks SET state = 'leased', attempts = attempts + 1, locked_by = $1, ",
        "lease_expires_at = $2 WHERE id = (SELECT id FROM tasks WHERE state = 'queued' ",
        "AND run_after <= $3 ORDER BY job_id, id LIMIT 1 FOR UPDATE SKIP LOCKED) RETURNING ",
        task_columns!()
    );

    async fn begin_write(&self) -> Result<sqlx::Transaction<'static, sqlx::Postgres>, sqlx::Error> {
        self.pool.begin().await
    }

    async fn notify_enqueued(
        &self,
        tx: &mut sqlx::Transaction<'static, sqlx::Postgres>,
    ) -> Result<(), sqlx::Error> {
        sqlx::query("SELECT pg_notify($1, '')")
            .bind(&self.channel)
            .execute(&mut **tx)
            .await?;
        Ok(())
    }

    /// SQLSTATEs worth another try: serialization failure, deadlock, connection exceptions,
    /// admin/crash shutdown, too many connections, lock not available.
    fn retryable_code(code: &str) -> bool {
        matches!(
            code,
            "40001" | "40P01" | "57P01" | "57P02" | "57P03" | "53300" | "55P03"
        ) || code.starts_with("08")
    }
}

shared_sql!(PostgresBackend, sqlx::Postgres);
ingest_sql!(PostgresBackend);
