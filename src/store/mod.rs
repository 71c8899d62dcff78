//! The only place that speaks SQL. [`Store`] is a cheap-to-clone handle over one of two backends,
//! chosen once from the URL scheme (`sqlite://path` or `postgres://…`), with the same behaviour
//! on both (the suite in `tests/it/store.rs` runs against both real databases).
//!
//! Layout: `shared.rs` holds the SQL both backends run, written once and instantiated per backend
//! by a macro so every statement is type-checked against each driver; `sqlite.rs` and
//! `postgres.rs` hold only what differs (connecting, migrations, the claim statement, error
//! classification, LISTEN/NOTIFY). Depends on `domain` only.
//!
//! Tenancy: every read of clips, jobs, tasks and results takes the caller's [`Scope`]; a fleet's
//! scope adds `fleet = $fleet` to the statement itself, so another fleet's rows are never read
//! (they look exactly like rows that do not exist). Workers and tools use [`Scope::BackOffice`].
//!
//! Queue invariants the SQL keeps (the policy around them lives in `crate::queue`):
//! - a claim moves one `queued` task whose `run_after` has passed to `leased`, `attempts + 1`;
//! - a lease is `(task, worker, attempt)`; heartbeat, complete, fail and release count only when
//!   the task is still `leased` by that worker on that attempt, so a stale holder never wins;
//! - every transaction that touches a job's tasks locks the job row first (one lock order, no
//!   deadlocks), which also serialises the "was this the last open task?" check that enqueues
//!   `finalize` exactly once;
//! - a task that runs out of attempts fails its job with its last error and fails every other
//!   open task of that job, so a failed or canceled job has no queued or leased work.
//!
//! Time comes from the [`Clock`] given at connect (the system clock in production, a manual one in
//! tests); hosts sharing one Postgres must keep their clocks within a small fraction of the lease.

mod ingest;
mod postgres;
mod shared;
mod sqlite;

pub use ingest::{
    AttemptOutcome, Delivery, DeliveryState, DeviceCamera, NewUpload, UploadEnd, UploadPart,
    UploadSession, UploadState, Webhook,
};

use std::sync::atomic::{AtomicI64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::Notify;

use crate::domain::tenancy::{new_token, token_sha256};
use crate::domain::{
    ApiKey, Clip, ClipId, Job, JobId, JobStatus, KeyId, NewTask, PairResult, Scope, Task, TaskId,
    TaskKind, TaskState, UnixMillis,
};

/// Connections per pool unless the caller asks for another number.
pub const DEFAULT_MAX_CONNECTIONS: u32 = 10;
/// How long a statement waits for a SQLite write lock before reporting `busy` (retryable).
pub const SQLITE_BUSY_TIMEOUT: Duration = Duration::from_secs(5);
/// How long a caller waits for a free pooled connection.
pub const ACQUIRE_TIMEOUT: Duration = Duration::from_secs(10);
/// Expired leases the reaper handles per call; the rest wait for the next call.
pub const REAP_BATCH: i64 = 100;
/// `list_jobs` page size unless the caller asks for another.
pub const DEFAULT_PAGE: u32 = 50;
/// Upper bound of `list_jobs` page sizes.
pub const MAX_PAGE: u32 = 500;

/// Errors of the store, with the operation that failed.
#[derive(Debug, thiserror::Error)]
pub enum StoreError {
    #[error("unsupported database URL `{url}`: expected sqlite://PATH or postgres://…")]
    UnsupportedUrl { url: String },
    #[error("cannot connect to the {backend} database: {source}")]
    Connect {
        backend: &'static str,
        source: sqlx::Error,
    },
    #[error("database migration failed: {0}")]
    Migrate(#[from] sqlx::migrate::MigrateError),
    #[error("database error in {op}: {source}")]
    Database {
        op: &'static str,
        retryable: bool,
        source: sqlx::Error,
    },
    #[error("{what} {id} not found")]
    NotFound { what: &'static str, id: String },
    #[error("cannot {action} job {job}: it is {status}")]
    InvalidTransition {
        job: JobId,
        status: JobStatus,
        action: &'static str,
    },
    #[error(
        "Idempotency-Key `{key}` was already used for clip {clip} with different content; \
         use a new key for a different upload"
    )]
    IdempotencyMismatch { key: String, clip: ClipId },
    #[error("stored {what} is corrupt: {detail}")]
    Corrupt { what: &'static str, detail: String },
}

impl StoreError {
    /// Connection loss, pool exhaustion, SQLite busy/locked, Postgres deadlock or serialization
    /// failure: trying the same call again may succeed. Everything else fails the same way again.
    pub fn is_retryable(&self) -> bool {
        match self {
            StoreError::Connect { .. } => true,
            StoreError::Database { retryable, .. } => *retryable,
            _ => false,
        }
    }
}

pub type Result<T, E = StoreError> = std::result::Result<T, E>;

/// Source of "now" for leases and timestamps.
pub trait Clock: Send + Sync + std::fmt::Debug {
    fn now(&self) -> UnixMillis;
}

/// The system clock.
#[derive(Debug, Default, Clone, Copy)]
pub struct SystemClock;

impl Clock for SystemClock {
    fn now(&self) -> UnixMillis {
        UnixMillis::now()
    }
}

/// A clock that moves only when told to: tests expire leases without sleeping.
#[derive(Debug)]
pub struct ManualClock(AtomicI64);

impl ManualClock {
    pub fn new(start: UnixMillis) -> Self {
        Self(AtomicI64::new(start.0))
    }

    pub fn advance(&self, by: Duration) {
        let ms = i64::try_from(by.as_millis()).unwrap_or(i64::MAX);
        self.0.fetch_add(ms, Ordering::SeqCst);
    }
}

impl Clock for ManualClock {
    fn now(&self) -> UnixMillis {
        UnixMillis(self.0.load(Ordering::SeqCst))
    }
}

/// How to open a store.
#[derive(Debug, Clone)]
pub struct StoreOptions {
    pub max_connections: u32,
    pub clock: Arc<dyn Clock>,
}

impl Default for StoreOptions {
    fn default() -> Self {
        Self {
            max_connections: DEFAULT_MAX_CONNECTIONS,
            clock: Arc::new(SystemClock),
        }
    }
}

/// A clip to create, with its first job and that job's prepare task, in one transaction.
#[derive(Debug, Clone)]
pub struct NewClip {
    /// Chosen by the caller because the clip's blobs are stored under it before the transaction.
    pub id: ClipId,
    pub fleet: Option<String>,
    pub vehicle_id: Option<String>,
    pub captured_at: Option<UnixMillis>,
    pub metadata: serde_json::Value,
    pub blob_path: String,
    pub frame_count: Option<u32>,
    pub idempotency_key: Option<String>,
    /// Fingerprint of the upload's parts; a second upload with the same idempotency key and a
    /// different fingerprint is refused with [`StoreError::IdempotencyMismatch`].
    pub request_sha256: Option<String>,
}

/// What `create_clip_job` stored, or found under the same idempotency key.
#[derive(Debug, Clone)]
pub struct CreatedClip {
    pub clip: Clip,
    pub job: Job,
    /// `false` when the idempotency key matched an earlier upload: `clip`/`job` are that upload's,
    /// and the caller deletes the blobs it stored for this one.
    pub created: bool,
}

/// The proof of holding a claimed task: a task id, the worker and the attempt number. Any
/// operation with a lease the task no longer matches does nothing and reports it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Lease {
    pub task_id: TaskId,
    pub job_id: JobId,
    pub kind: TaskKind,
    pub worker: String,
    pub attempt: u32,
}

/// A claimed task and its lease.
#[derive(Debug, Clone)]
pub struct Claimed {
    pub task: Task,
    pub lease: Lease,
}

/// Everything a worker writes when a task succeeds, applied atomically with the completion; if
/// the lease was lost nothing of it is written.
#[derive(Debug, Clone, Default)]
pub struct Completion {
    /// Pair results; a pair already stored (same job and pair index) is kept as first stored.
    pub pair_results: Vec<PairResult>,
    /// Tasks to enqueue (prepare → its pair batches). `finalize` is never listed: the store
    /// enqueues it itself once the job has no other open task.
    pub follow_ups: Vec<NewTask>,
    /// Pairs the job will produce in total (set by prepare).
    pub progress_total: Option<u64>,
    /// Frames of the clip (set by prepare).
    pub frame_count: Option<u32>,
    /// Stored on the task row.
    pub task_timings: Option<serde_json::Value>,
    /// Stored on the job (finalize).
    pub job_timings: Option<serde_json::Value>,
    pub metrics: Option<serde_json::Value>,
    pub trajectory: Option<serde_json::Value>,
}

/// What a completion did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CompleteOutcome {
    /// The lease still held; everything in the completion was written.
    Completed {
        /// Pair results actually inserted (fewer than given when some were already stored).
        pairs_inserted: u64,
        /// This completion left the job without open tasks and enqueued its finalize task.
        finalize_enqueued: bool,
        /// This was the finalize task: the job has succeeded.
        job_succeeded: bool,
    },
    /// The task is no longer leased by this worker on this attempt; nothing was written.
    LeaseLost,
}

impl CompleteOutcome {
    pub fn counted(&self) -> bool {
        matches!(self, CompleteOutcome::Completed { .. })
    }
}

/// What a failure report did.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FailOutcome {
    /// Back in the queue, claimable from `run_after`.
    Requeued { run_after: UnixMillis },
    /// Out of attempts (or not retryable): the task and its job failed with this error.
    JobFailed,
    /// The task is no longer leased by this worker on this attempt; nothing was written.
    LeaseLost,
}

/// What one reaper pass did with expired leases.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ReapOutcome {
    pub requeued: u64,
    /// Tasks whose expired attempt was their last; each failed its job.
    pub failed: u64,
}

/// Filter and cursor of `list_jobs`, newest first.
#[derive(Debug, Clone)]
pub struct JobFilter {
    pub status: Option<JobStatus>,
    pub vehicle_id: Option<String>,
    /// Return only jobs older than this one (the last id of the previous page).
    pub before: Option<JobId>,
    /// Page size, clamped to `1..=MAX_PAGE`.
    pub limit: u32,
}

impl Default for JobFilter {
    fn default() -> Self {
        Self {
            status: None,
            vehicle_id: None,
            before: None,
            limit: DEFAULT_PAGE,
        }
    }
}

/// Counts for `/metrics` and `/readyz`.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct QueueStats {
    pub jobs_by_status: Vec<(JobStatus, u64)>,
    pub tasks_by_state: Vec<(TaskState, u64)>,
}

enum Backend {
    Sqlite(sqlite::SqliteBackend),
    Postgres(postgres::PostgresBackend),
}

/// Handle to the database. Clones share the pool, the clock and the wake-up signal.
#[derive(Clone)]
pub struct Store {
    backend: Arc<Backend>,
    clock: Arc<dyn Clock>,
    /// Woken after every local enqueue and, on Postgres, on every NOTIFY from any process.
    wake: Arc<Notify>,
}

impl std::fmt::Debug for Store {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Store")
            .field("backend", &self.backend_name())
            .finish()
    }
}

/// Runs the same method on whichever backend this store has.
macro_rules! dispatch {
    ($self:ident . $method:ident ( $($arg:expr),* $(,)? )) => {
        match &*$self.backend {
            Backend::Sqlite(b) => b.$method($($arg),*).await,
            Backend::Postgres(b) => b.$method($($arg),*).await,
        }
    };
}

impl Store {
    /// Opens the database named by `url` (`sqlite://path`, `sqlite::memory:`, `postgres://…`).
    /// SQLite files are created when missing. Does not migrate: call [`Store::migrate`].
    pub async fn connect(url: &str, options: StoreOptions) -> Result<Store> {
        let backend = if url.starts_with("sqlite:") {
            Backend::Sqlite(sqlite::SqliteBackend::connect(url, options.max_connections).await?)
        } else if url.starts_with("postgres://") || url.starts_with("postgresql://") {
            Backend::Postgres(
                postgres::PostgresBackend::connect(url, options.max_connections).await?,
            )
        } else {
            return Err(StoreError::UnsupportedUrl {
                url: redact_url(url),
            });
        };
        Ok(Store {
            backend: Arc::new(backend),
            clock: options.clock,
            wake: Arc::new(Notify::new()),
        })
    }

    /// `"sqlite"` or `"postgres"`.
    pub fn backend_name(&self) -> &'static str {
        match &*self.backend {
            Backend::Sqlite(_) => "sqlite",
            Backend::Postgres(_) => "postgres",
        }
    }

    pub fn now(&self) -> UnixMillis {
        self.clock.now()
    }

    /// Applies the embedded migrations of this backend (idempotent).
    pub async fn migrate(&self) -> Result<()> {
        dispatch!(self.migrate())
    }

    /// Closes the pool after the connections in use are returned (graceful shutdown; SQLite
    /// checkpoints its WAL on the last close).
    pub async fn close(&self) {
        match &*self.backend {
            Backend::Sqlite(b) => b.pool.close().await,
            Backend::Postgres(b) => b.pool.close().await,
        }
    }

    /// One round trip to the database (`/readyz`).
    pub async fn ping(&self) -> Result<()> {
        dispatch!(self.ping())
    }

    /// Creates the clip, its job (`queued`) and the job's prepare task in one transaction. With an
    /// idempotency key already used by the same fleet, creates nothing and returns the first
    /// clip and its first job with `created: false`.
    pub async fn create_clip_job(
        &self,
        clip: &NewClip,
        prepare_payload: serde_json::Value,
        max_attempts: u32,
    ) -> Result<CreatedClip> {
        let now = self.now();
        let ids = (JobId::new(), TaskId::new());
        let created =
            dispatch!(self.create_clip_job(clip, ids, &prepare_payload, max_attempts, now))?;
        self.wake.notify_waiters();
        Ok(created)
    }

    pub async fn get_clip(&self, scope: &Scope, id: ClipId) -> Result<Option<Clip>> {
        dispatch!(self.get_clip(scope, id))
    }

    pub async fn get_job(&self, scope: &Scope, id: JobId) -> Result<Option<Job>> {
        dispatch!(self.get_job(scope, id))
    }

    /// Jobs of a clip, oldest first.
    pub async fn jobs_of_clip(&self, scope: &Scope, clip: ClipId) -> Result<Vec<Job>> {
        dispatch!(self.jobs_of_clip(scope, clip))
    }

    /// A page of jobs, newest first; pass the last id as `before` for the next page.
    pub async fn list_jobs(&self, scope: &Scope, filter: &JobFilter) -> Result<Vec<Job>> {
        dispatch!(self.list_jobs(scope, filter))
    }

    /// Tasks of a job in creation order.
    pub async fn list_tasks(&self, scope: &Scope, job: JobId) -> Result<Vec<Task>> {
        dispatch!(self.list_tasks(scope, job))
    }

    /// Pair results of a job by pair index.
    pub async fn pair_results(&self, scope: &Scope, job: JobId) -> Result<Vec<PairResult>> {
        dispatch!(self.pair_results(scope, job))
    }

    /// Pair results of a job by pair index without their match lists (`matches` is `None`):
    /// what `/poses` and finalize read; the match lists are most of a row's bytes.
    pub async fn pair_poses(&self, scope: &Scope, job: JobId) -> Result<Vec<PairResult>> {
        dispatch!(self.pair_poses(scope, job))
    }

    pub async fn pair_result(
        &self,
        scope: &Scope,
        job: JobId,
        pair_index: u32,
    ) -> Result<Option<PairResult>> {
        dispatch!(self.pair_result(scope, job, pair_index))
    }

    pub async fn stats(&self) -> Result<QueueStats> {
        dispatch!(self.stats())
    }

    /// Whether a clip row exists (the orphan sweep of the blob directory asks).
    pub async fn clip_exists(&self, id: ClipId) -> Result<bool> {
        dispatch!(self.clip_exists(id))
    }

    /// Leases the next claimable task (oldest job first) to `worker` for `lease`, and marks its
    /// job `running`. `None` when nothing is claimable now.
    pub async fn claim(&self, worker: &str, lease: Duration) -> Result<Option<Claimed>> {
        let now = self.now();
        dispatch!(self.claim(worker, now.plus(lease), now))
    }

    /// Extends the lease to now + `lease`. `false`: the lease was lost, stop working on the task.
    pub async fn heartbeat(&self, lease: &Lease, extend: Duration) -> Result<bool> {
        let now = self.now();
        dispatch!(self.heartbeat(lease, now.plus(extend)))
    }

    /// Marks the task done and writes `completion`, all in one transaction, if the lease holds.
    pub async fn complete(
        &self,
        lease: &Lease,
        completion: &Completion,
    ) -> Result<CompleteOutcome> {
        let now = self.now();
        let outcome = dispatch!(self.complete(lease, completion, now))?;
        self.wake.notify_waiters();
        Ok(outcome)
    }

    /// Records a failed attempt with its error. With `retry_at` (the error was retryable) and
    /// attempts left, the task goes back to the queue; otherwise it and its job fail.
    pub async fn fail(
        &self,
        lease: &Lease,
        error: &str,
        retry_at: Option<UnixMillis>,
    ) -> Result<FailOutcome> {
        let now = self.now();
        let outcome = dispatch!(self.fail(lease, error, retry_at, now))?;
        self.wake.notify_waiters();
        Ok(outcome)
    }

    /// Gives a leased task back without spending an attempt (graceful shutdown).
    pub async fn release(&self, lease: &Lease) -> Result<bool> {
        let now = self.now();
        let released = dispatch!(self.release(lease, now))?;
        self.wake.notify_waiters();
        Ok(released)
    }

    /// Returns tasks whose lease expired to the queue, or fails them (and their jobs) when that
    /// was their last attempt.
    pub async fn reap_expired(&self) -> Result<ReapOutcome> {
        let now = self.now();
        let outcome = dispatch!(self.reap_expired(now))?;
        if outcome.requeued > 0 {
            self.wake.notify_waiters();
        }
        Ok(outcome)
    }

    /// Cancels a queued or running job: its open tasks fail with "job canceled", so their holders'
    /// heartbeats and completions stop counting.
    pub async fn cancel_job(&self, scope: &Scope, id: JobId) -> Result<Job> {
        let now = self.now();
        dispatch!(self.cancel_job(scope, id, now))
    }

    /// Requeues a failed or canceled job: its failed tasks get fresh attempts; finished pairs are
    /// kept, so the job resumes where it stopped.
    pub async fn retry_job(&self, scope: &Scope, id: JobId) -> Result<Job> {
        let now = self.now();
        let job = dispatch!(self.retry_job(scope, id, now))?;
        self.wake.notify_waiters();
        Ok(job)
    }

    /// Creates an API key for `scope` and returns it with its secret token, which is stored only
    /// as its SHA-256 and cannot be shown again.
    pub async fn create_api_key(
        &self,
        scope: &Scope,
        label: Option<&str>,
    ) -> Result<(ApiKey, String)> {
        let token = new_token();
        let key = dispatch!(self.insert_api_key(
            KeyId::new(),
            &token_sha256(&token),
            scope,
            label,
            self.now()
        ))?;
        Ok((key, token))
    }

    /// The key whose token is `token` (revoked keys included: the caller checks), or `None`.
    pub async fn api_key_for_token(&self, token: &str) -> Result<Option<ApiKey>> {
        dispatch!(self.api_key_by_digest(&token_sha256(token)))
    }

    /// Every key, oldest first (digests are never returned).
    pub async fn list_api_keys(&self) -> Result<Vec<ApiKey>> {
        dispatch!(self.list_api_keys())
    }

    /// Revokes a key (idempotent: the first revocation time is kept). `NotFound` for an unknown id.
    pub async fn revoke_api_key(&self, id: KeyId) -> Result<ApiKey> {
        let now = self.now();
        dispatch!(self.revoke_api_key(id, now))
    }

    /// Waits until work may have been enqueued (a local enqueue or, on Postgres, a NOTIFY from any
    /// process) or `timeout` passes. Wake-ups are hints: always claim again, and keep `timeout`
    /// short enough to act as the polling fallback (SQLite across processes has only that).
    pub async fn wait_for_work(&self, timeout: Duration) {
        let notified = self.wake.notified();
        if let Backend::Postgres(pg) = &*self.backend {
            pg.ensure_listener(&self.wake);
        }
        let _ = tokio::time::timeout(timeout, notified).await;
    }

    /// A wake-up registered now, to await after a claim that found nothing (no wake-up between
    /// the claim and the wait is lost).
    pub fn work_notified(&self) -> tokio::sync::futures::Notified<'_> {
        if let Backend::Postgres(pg) = &*self.backend {
            pg.ensure_listener(&self.wake);
        }
        self.wake.notified()
    }
}

/// The URL without its password, for error messages and logs.
pub fn redact_url(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme_end), Some(at)) if at > scheme_end => {
            let userinfo = &url[scheme_end + 3..at];
            match userinfo.find(':') {
                Some(colon) => format!(
                    "{}{}:***{}",
                    &url[..scheme_end + 3],
                    &userinfo[..colon],
                    &url[at..]
                ),
                None => url.to_owned(),
            }
        }
        _ => url.to_owned(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The two schemas must stay the same up to column types; this fails when one migration
    /// changes without the other.
    #[test]
    fn sqlite_and_postgres_migrations_match_up_to_types() {
        fn normalized(sql: &str) -> Vec<String> {
            sql.lines()
                .filter(|line| !line.trim_start().starts_with("--"))
                .map(|line| {
                    line.replace("UUID", "BLOB")
                        .replace("BIGINT", "INTEGER")
                        .replace("JSONB", "TEXT")
                })
                .collect()
        }
        let root = env!("CARGO_MANIFEST_DIR");
        let names = |dir: &str| {
            let mut names: Vec<String> = std::fs::read_dir(format!("{root}/migrations/{dir}"))
                .map(|d| {
                    d.filter_map(|e| e.ok().map(|e| e.file_name().to_string_lossy().into()))
                        .collect()
                })
                .unwrap_or_default();
            names.sort();
            names
        };
        let (sqlite, postgres) = (names("sqlite"), names("postgres"));
        assert_eq!(sqlite, postgres, "each migration exists for both backends");
        assert!(sqlite.len() >= 2, "{sqlite:?}");
        for name in &sqlite {
            let read = |dir: &str| {
                std::fs::read_to_string(format!("{root}/migrations/{dir}/{name}"))
                    .unwrap_or_else(|e| panic!("{dir}/{name}: {e}"))
            };
            assert_eq!(
                normalized(&read("sqlite")),
                normalized(&read("postgres")),
                "{name} differs beyond column types"
            );
        }
    }

    #[test]
    fn redact_url_hides_only_the_password() {
        assert_eq!(
            redact_url("postgres://u:secret@h:5432/db"),
            "postgres://u:***@h:5432/db"
        );
        assert_eq!(redact_url("postgres://u@h/db"), "postgres://u@h/db");
        assert_eq!(
            redact_url("sqlite://data/db.sqlite"),
            "sqlite://data/db.sqlite"
        );
    }
}
