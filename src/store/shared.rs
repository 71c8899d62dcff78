//! The SQL both backends run. It is written once, in [`shared_sql!`], and instantiated in
//! `sqlite.rs` and `postgres.rs` for their concrete driver types, so each statement is bound and
//! decoded against both drivers by the compiler. Placeholders are `$N` (both drivers accept
//! them); columns use only types both databases map the same way (uuid, i64, text, JSON).
//!
//! Each backend supplies: `pool`, `begin_write()` (a transaction that already holds the write
//! lock on SQLite, a plain one on Postgres), `CLAIM_SQL`, `notify_enqueued(&self, tx)` and
//! `retryable_code(code)` (which of its error codes are worth another try).

use sqlx::types::Json;
use uuid::Uuid;

use super::{Result, StoreError};
use crate::domain::{
    ApiKey, Clip, ClipId, Job, JobId, JobProgress, KeyId, PairResult, Scope, Task, TaskId,
    TaskKind, TaskState, UnixMillis,
};

macro_rules! clip_columns {
    () => {
        "id, fleet, vehicle_id, captured_at, metadata, blob_path, frame_count, idempotency_key, \
         created_at"
    };
}
macro_rules! job_columns {
    () => {
        "id, clip_id, fleet, status, stage, progress_done, progress_total, error, timings, metrics, \
         trajectory, created_at, started_at, finished_at, updated_at"
    };
}
macro_rules! task_columns {
    () => {
        "id, job_id, kind, payload, state, attempts, max_attempts, locked_by, lease_expires_at, \
         last_error, run_after, timings, created_at, finished_at"
    };
}
macro_rules! pair_columns {
    () => {
        "job_id, pair_index, frame_i, frame_j, result, matches"
    };
}
pub(super) use {clip_columns, job_columns, pair_columns, task_columns};

type JsonValue = Json<serde_json::Value>;

#[derive(Debug, sqlx::FromRow)]
pub(super) struct ClipRow {
    pub(super) id: Uuid,
    pub(super) fleet: Option<String>,
    pub(super) vehicle_id: Option<String>,
    pub(super) captured_at: Option<i64>,
    pub(super) metadata: JsonValue,
    pub(super) blob_path: String,
    pub(super) frame_count: Option<i64>,
    pub(super) idempotency_key: Option<String>,
    pub(super) created_at: i64,
}

#[derive(Debug, sqlx::FromRow)]
pub(super) struct JobRow {
    pub(super) id: Uuid,
    pub(super) clip_id: Uuid,
    pub(super) fleet: Option<String>,
    pub(super) status: String,
    pub(super) stage: Option<String>,
    pub(super) progress_done: i64,
    pub(super) progress_total: i64,
    pub(super) error: Option<String>,
    pub(super) timings: Option<JsonValue>,
    pub(super) metrics: Option<JsonValue>,
    pub(super) trajectory: Option<JsonValue>,
    pub(super) created_at: i64,
    pub(super) started_at: Option<i64>,
    pub(super) finished_at: Option<i64>,
    pub(super) updated_at: i64,
}

#[derive(Debug, sqlx::FromRow)]
pub(super) struct TaskRow {
    pub(super) id: Uuid,
    pub(super) job_id: Uuid,
    pub(super) kind: String,
    pub(super) payload: JsonValue,
    pub(super) state: String,
    pub(super) attempts: i64,
    pub(super) max_attempts: i64,
    pub(super) locked_by: Option<String>,
    pub(super) lease_expires_at: Option<i64>,
    pub(super) last_error: Option<String>,
    pub(super) run_after: i64,
    pub(super) timings: Option<JsonValue>,
    pub(super) created_at: i64,
    pub(super) finished_at: Option<i64>,
}

#[derive(Debug, sqlx::FromRow)]
pub(super) struct PairRow {
    pub(super) job_id: Uuid,
    pub(super) pair_index: i64,
    pub(super) frame_i: i64,
    pub(super) frame_j: i64,
    pub(super) result: JsonValue,
    pub(super) matches: Option<JsonValue>,
}

#[derive(Debug, sqlx::FromRow)]
pub(super) struct KeyRow {
    pub(super) id: Uuid,
    pub(super) role: String,
    pub(super) fleet: Option<String>,
    pub(super) label: Option<String>,
    pub(super) created_at: i64,
    pub(super) revoked_at: Option<i64>,
}

macro_rules! key_columns {
    () => {
        "id, role, fleet, label, created_at, revoked_at"
    };
}
pub(super) use key_columns;

pub(super) fn key_from_row(row: KeyRow) -> Result<ApiKey> {
    let scope = match (row.role.as_str(), row.fleet) {
        ("fleet", Some(fleet)) => Scope::Fleet(fleet),
        ("back_office", None) => Scope::BackOffice,
        (role, fleet) => {
            return Err(corrupt(
                "api key",
                format!("role `{role}` with fleet {fleet:?}"),
            ))
        }
    };
    Ok(ApiKey {
        id: KeyId::from_uuid(row.id),
        scope,
        label: row.label,
        created_at: UnixMillis(row.created_at),
        revoked_at: row.revoked_at.map(UnixMillis),
    })
}

/// A pair result without its match lists (the bulk of a row), for poses and finalize.
#[derive(Debug, sqlx::FromRow)]
pub(super) struct PoseRow {
    pub(super) job_id: Uuid,
    pub(super) pair_index: i64,
    pub(super) frame_i: i64,
    pub(super) frame_j: i64,
    pub(super) result: JsonValue,
}

pub(super) fn pose_from_row(row: PoseRow) -> Result<PairResult> {
    pair_from_row(PairRow {
        job_id: row.job_id,
        pair_index: row.pair_index,
        frame_i: row.frame_i,
        frame_j: row.frame_j,
        result: row.result,
        matches: None,
    })
}

/// An expired lease found by the reaper.
#[derive(Debug, sqlx::FromRow)]
pub(super) struct ExpiredRow {
    pub id: Uuid,
    pub job_id: Uuid,
    pub locked_by: Option<String>,
    pub attempts: i64,
}

fn corrupt(what: &'static str, detail: impl std::fmt::Display) -> StoreError {
    StoreError::Corrupt {
        what,
        detail: detail.to_string(),
    }
}

/// A stored enum value that is none of the known ones.
pub(super) fn corrupt_value(what: &'static str, value: &str) -> StoreError {
    corrupt(what, format!("unknown value `{value}`"))
}

fn u32_from(what: &'static str, value: i64) -> Result<u32> {
    u32::try_from(value).map_err(|_| corrupt(what, format!("{value} is out of range")))
}

fn u64_from(what: &'static str, value: i64) -> Result<u64> {
    u64::try_from(value).map_err(|_| corrupt(what, format!("{value} is negative")))
}

/// Counts and indices are `u32`/`u64` in the domain and BIGINT in the database; values past
/// `i64::MAX` cannot occur for counts of pairs or frames, so they saturate.
pub(super) fn i64_from(value: u64) -> i64 {
    i64::try_from(value).unwrap_or(i64::MAX)
}

pub(super) fn parse<T: std::str::FromStr>(what: &'static str, text: &str) -> Result<T>
where
    T::Err: std::fmt::Display,
{
    text.parse().map_err(|e| corrupt(what, e))
}

pub(super) fn clip_from_row(row: ClipRow) -> Result<Clip> {
    Ok(Clip {
        id: ClipId::from_uuid(row.id),
        fleet: row.fleet,
        vehicle_id: row.vehicle_id,
        captured_at: row.captured_at.map(UnixMillis),
        metadata: row.metadata.0,
        blob_path: row.blob_path,
        frame_count: row
            .frame_count
            .map(|n| u32_from("clip frame count", n))
            .transpose()?,
        idempotency_key: row.idempotency_key,
        created_at: UnixMillis(row.created_at),
    })
}

pub(super) fn job_from_row(row: JobRow) -> Result<Job> {
    Ok(Job {
        id: JobId::from_uuid(row.id),
        clip_id: ClipId::from_uuid(row.clip_id),
        fleet: row.fleet,
        status: parse("job status", &row.status)?,
        stage: row
            .stage
            .as_deref()
            .map(|s| parse::<TaskKind>("job stage", s))
            .transpose()?,
        progress: JobProgress {
            done: u64_from("job progress", row.progress_done)?,
            total: u64_from("job progress", row.progress_total)?,
        },
        error: row.error,
        timings: row.timings.map(|j| j.0),
        metrics: row.metrics.map(|j| j.0),
        trajectory: row.trajectory.map(|j| j.0),
        created_at: UnixMillis(row.created_at),
        started_at: row.started_at.map(UnixMillis),
        finished_at: row.finished_at.map(UnixMillis),
        updated_at: UnixMillis(row.updated_at),
    })
}

pub(super) fn task_from_row(row: TaskRow) -> Result<Task> {
    Ok(Task {
        id: TaskId::from_uuid(row.id),
        job_id: JobId::from_uuid(row.job_id),
        kind: parse("task kind", &row.kind)?,
        payload: row.payload.0,
        state: parse::<TaskState>("task state", &row.state)?,
        attempts: u32_from("task attempts", row.attempts)?,
        max_attempts: u32_from("task max attempts", row.max_attempts)?,
        locked_by: row.locked_by,
        lease_expires_at: row.lease_expires_at.map(UnixMillis),
        last_error: row.last_error,
        run_after: UnixMillis(row.run_after),
        timings: row.timings.map(|j| j.0),
        created_at: UnixMillis(row.created_at),
        finished_at: row.finished_at.map(UnixMillis),
    })
}

pub(super) fn pair_from_row(row: PairRow) -> Result<PairResult> {
    Ok(PairResult {
        job_id: JobId::from_uuid(row.job_id),
        pair_index: u32_from("pair index", row.pair_index)?,
        frame_i: u32_from("pair frame", row.frame_i)?,
        frame_j: u32_from("pair frame", row.frame_j)?,
        result: row.result.0,
        matches: row.matches.map(|j| j.0),
    })
}

/// Marks a held task done ($1 task, $2 worker, $3 attempt, $4 now).
pub(super) const DONE_IF_HELD: &str = "UPDATE tasks SET state = 'done', locked_by = NULL, \
     lease_expires_at = NULL, finished_at = $4 WHERE id = $1 AND locked_by = $2 AND attempts = $3 \
     AND state = 'leased' RETURNING max_attempts";

/// Gives a held task back without spending the attempt (same binds as [`DONE_IF_HELD`]).
pub(super) const REQUEUE_IF_HELD: &str = "UPDATE tasks SET state = 'queued', \
     attempts = attempts - 1, locked_by = NULL, lease_expires_at = NULL, run_after = $4 \
     WHERE id = $1 AND locked_by = $2 AND attempts = $3 AND state = 'leased' RETURNING max_attempts";

/// Whether a driver error is worth another try: lost connections, an exhausted pool, and the
/// database error codes the backend names in `code_is_retryable`.
pub(super) fn is_retryable(error: &sqlx::Error, code_is_retryable: fn(&str) -> bool) -> bool {
    match error {
        sqlx::Error::Database(e) => e.code().is_some_and(|code| code_is_retryable(&code)),
        sqlx::Error::Io(_) | sqlx::Error::PoolTimedOut | sqlx::Error::WorkerCrashed => true,
        _ => false,
    }
}

/// The job error recorded when a task fails for good.
pub(super) fn job_error(kind: TaskKind, attempt: u32, error: &str) -> String {
    format!("{kind} task failed on attempt {attempt}: {error}")
}

/// Implements the backend-independent operations on `$backend` (a struct with a `pool` of
/// `$db`). See the module doc for what the backend must supply.
macro_rules! shared_sql {
    ($backend:ident, $db:ty) => {
        mod shared_impl {
        use super::$backend;
        use $crate::domain::{
            ApiKey, Clip, ClipId, Job, JobId, JobStatus, KeyId, NewTask, PairResult, Scope, Task,
            TaskId, TaskKind, TaskState, UnixMillis,
        };
        use $crate::store::shared::{
            clip_columns, clip_from_row, i64_from, job_columns, job_error, job_from_row,
            key_columns, key_from_row, pair_columns, pair_from_row, parse, pose_from_row,
            task_columns, task_from_row, ClipRow, ExpiredRow, JobRow, KeyRow, PairRow, PoseRow,
            TaskRow, DONE_IF_HELD, REQUEUE_IF_HELD,
        };
        use $crate::store::{
            Claimed, CompleteOutcome, Completion, CreatedClip, FailOutcome, JobFilter, Lease,
            NewClip, QueueStats, ReapOutcome, Result, StoreError, MAX_PAGE, REAP_BATCH,
        };
        use sqlx::types::Json;

        type Tx = sqlx::Transaction<'static, $db>;

        impl $backend {
            /// Wraps a driver error with the operation that failed and its retryability.
            fn db(op: &'static str) -> impl FnOnce(sqlx::Error) -> StoreError {
                move |source| StoreError::Database {
                    op,
                    retryable: $crate::store::shared::is_retryable(&source, Self::retryable_code),
                    source,
                }
            }

            pub(in $crate::store) async fn ping(&self) -> Result<()> {
                sqlx::query("SELECT 1").execute(&self.pool).await.map_err(Self::db("ping"))?;
                Ok(())
            }

            pub(in $crate::store) async fn create_clip_job(
                &self,
                clip: &NewClip,
                (job_id, task_id): (JobId, TaskId),
                prepare_payload: &serde_json::Value,
                max_attempts: u32,
                now: UnixMillis,
            ) -> Result<CreatedClip> {
                const OP: &str = "create_clip_job";
                let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                let inserted: Option<ClipRow> = sqlx::query_as(concat!(
                    "INSERT INTO clips (",
                    clip_columns!(),
                    ", request_sha256) VALUES ($1, $2, $3, $4, $5, $6, $7, $8, $9, $10) \
                     ON CONFLICT DO NOTHING RETURNING ",
                    clip_columns!()
                ))
                .bind(clip.id.as_uuid())
                .bind(&clip.fleet)
                .bind(&clip.vehicle_id)
                .bind(clip.captured_at.map(|t| t.0))
                .bind(Json(&clip.metadata))
                .bind(&clip.blob_path)
                .bind(clip.frame_count.map(i64::from))
                .bind(&clip.idempotency_key)
                .bind(now.0)
                .bind(&clip.request_sha256)
                .fetch_optional(&mut *tx)
                .await
                .map_err(Self::db(OP))?;

                let Some(clip_row) = inserted else {
                    // Only the idempotency index can conflict: clip ids are fresh uuid v7s.
                    let existing: ClipRow = sqlx::query_as(concat!(
                        "SELECT ",
                        clip_columns!(),
                        " FROM clips WHERE COALESCE(fleet, '') = COALESCE($1, '') \
                         AND idempotency_key = $2"
                    ))
                    .bind(&clip.fleet)
                    .bind(&clip.idempotency_key)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(Self::db(OP))?;
                    let first_sha: Option<String> =
                        sqlx::query_scalar("SELECT request_sha256 FROM clips WHERE id = $1")
                            .bind(existing.id)
                            .fetch_one(&mut *tx)
                            .await
                            .map_err(Self::db(OP))?;
                    // Same key, different parts: a client bug, never a retry. Rows from before
                    // the fingerprint existed (NULL) are taken as the same request.
                    if let (Some(first), Some(this)) = (&first_sha, &clip.request_sha256) {
                        if first != this {
                            tx.rollback().await.map_err(Self::db(OP))?;
                            return Err(StoreError::IdempotencyMismatch {
                                key: clip.idempotency_key.clone().unwrap_or_default(),
                                clip: ClipId::from_uuid(existing.id),
                            });
                        }
                    }
                    let job: JobRow = sqlx::query_as(concat!(
                        "SELECT ",
                        job_columns!(),
                        " FROM jobs WHERE clip_id = $1 ORDER BY id LIMIT 1"
                    ))
                    .bind(existing.id)
                    .fetch_one(&mut *tx)
                    .await
                    .map_err(Self::db(OP))?;
                    tx.commit().await.map_err(Self::db(OP))?;
                    return Ok(CreatedClip {
                        clip: clip_from_row(existing)?,
                        job: job_from_row(job)?,
                        created: false,
                    });
                };

                let job: JobRow = sqlx::query_as(concat!(
                    "INSERT INTO jobs (id, clip_id, fleet, status, progress_done, progress_total, \
                     created_at, updated_at) VALUES ($1, $2, $4, 'queued', 0, 0, $3, $3) RETURNING ",
                    job_columns!()
                ))
                .bind(job_id.as_uuid())
                .bind(clip.id.as_uuid())
                .bind(now.0)
                .bind(&clip.fleet)
                .fetch_one(&mut *tx)
                .await
                .map_err(Self::db(OP))?;
                let prepare = NewTask { kind: TaskKind::Prepare, payload: prepare_payload.clone() };
                Self::insert_task(&mut tx, task_id, job_id, &prepare, max_attempts, now).await?;
                self.notify_enqueued(&mut tx).await.map_err(Self::db(OP))?;
                tx.commit().await.map_err(Self::db(OP))?;
                Ok(CreatedClip { clip: clip_from_row(clip_row)?, job: job_from_row(job)?, created: true })
            }

            /// Inserts a queued task; `false` when it already exists (a second finalize).
            async fn insert_task(
                tx: &mut Tx,
                id: TaskId,
                job: JobId,
                task: &NewTask,
                max_attempts: u32,
                now: UnixMillis,
            ) -> Result<bool> {
                let rows = sqlx::query(
                    "INSERT INTO tasks (id, job_id, kind, payload, state, attempts, max_attempts, \
                     run_after, created_at) VALUES ($1, $2, $3, $4, 'queued', 0, $5, $6, $6) \
                     ON CONFLICT DO NOTHING",
                )
                .bind(id.as_uuid())
                .bind(job.as_uuid())
                .bind(task.kind.as_str())
                .bind(Json(&task.payload))
                .bind(i64::from(max_attempts.max(1)))
                .bind(now.0)
                .execute(&mut **tx)
                .await
                .map_err(Self::db("insert_task"))?
                .rows_affected();
                Ok(rows == 1)
            }

            /// Takes the job row's lock: the first statement of every transaction that changes
            /// a job's tasks. `None` when the job does not exist.
            async fn lock_job(tx: &mut Tx, job: JobId, now: UnixMillis) -> Result<Option<JobStatus>> {
                let status: Option<String> =
                    sqlx::query_scalar("UPDATE jobs SET updated_at = $2 WHERE id = $1 RETURNING status")
                        .bind(job.as_uuid())
                        .bind(now.0)
                        .fetch_optional(&mut **tx)
                        .await
                        .map_err(Self::db("lock_job"))?;
                status.map(|s| parse("job status", &s)).transpose()
            }

            /// Enqueues the job's finalize task when the job has no open task left. Returns
            /// whether it did. The job row is locked by the caller, so two last completions
            /// cannot both see the other's task as still open.
            async fn enqueue_finalize_if_idle(
                tx: &mut Tx,
                job: JobId,
                now: UnixMillis,
            ) -> Result<bool> {
                const OP: &str = "enqueue_finalize";
                let (open, max_attempts): (i64, Option<i64>) = sqlx::query_as(
                    "SELECT COUNT(CASE WHEN state IN ('queued', 'leased') THEN 1 END), \
                     MAX(max_attempts) FROM tasks WHERE job_id = $1",
                )
                .bind(job.as_uuid())
                .fetch_one(&mut **tx)
                .await
                .map_err(Self::db(OP))?;
                if open > 0 {
                    return Ok(false);
                }
                let max_attempts = u32::try_from(max_attempts.unwrap_or(1)).unwrap_or(1);
                let finalize = NewTask { kind: TaskKind::Finalize, payload: serde_json::json!({}) };
                Self::insert_task(tx, TaskId::new(), job, &finalize, max_attempts, now).await
            }

            /// Fails the job and every open task of it.
            async fn fail_job_in(tx: &mut Tx, job: JobId, error: &str, now: UnixMillis) -> Result<()> {
                const OP: &str = "fail_job";
                sqlx::query(
                    "UPDATE jobs SET status = 'failed', error = $2, finished_at = $3, updated_at = $3 \
                     WHERE id = $1 AND status IN ('queued', 'running')",
                )
                .bind(job.as_uuid())
                .bind(error)
                .bind(now.0)
                .execute(&mut **tx)
                .await
                .map_err(Self::db(OP))?;
                Self::close_open_tasks(tx, job, &format!("job failed: {error}"), now).await
            }

            /// Marks every queued or leased task of the job failed with `reason`; their holders'
            /// leases stop counting.
            async fn close_open_tasks(tx: &mut Tx, job: JobId, reason: &str, now: UnixMillis) -> Result<()> {
                sqlx::query(
                    "UPDATE tasks SET state = 'failed', last_error = $2, locked_by = NULL, \
                     lease_expires_at = NULL, finished_at = $3 \
                     WHERE job_id = $1 AND state IN ('queued', 'leased')",
                )
                .bind(job.as_uuid())
                .bind(reason)
                .bind(now.0)
                .execute(&mut **tx)
                .await
                .map_err(Self::db("close_open_tasks"))?;
                Ok(())
            }

            pub(in $crate::store) async fn get_clip(&self, scope: &Scope, id: ClipId) -> Result<Option<Clip>> {
                let row: Option<ClipRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    clip_columns!(),
                    " FROM clips WHERE id = $1 AND ($2 IS NULL OR fleet = $2)"
                ))
                        .bind(id.as_uuid())
                        .bind(scope.fleet())
                        .fetch_optional(&self.pool)
                        .await
                        .map_err(Self::db("get_clip"))?;
                row.map(clip_from_row).transpose()
            }

            pub(in $crate::store) async fn clip_exists(&self, id: ClipId) -> Result<bool> {
                let n: i64 = sqlx::query_scalar("SELECT COUNT(*) FROM clips WHERE id = $1")
                    .bind(id.as_uuid())
                    .fetch_one(&self.pool)
                    .await
                    .map_err(Self::db("clip_exists"))?;
                Ok(n > 0)
            }

            pub(in $crate::store) async fn get_job(&self, scope: &Scope, id: JobId) -> Result<Option<Job>> {
                let row: Option<JobRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    job_columns!(),
                    " FROM jobs WHERE id = $1 AND ($2 IS NULL OR fleet = $2)"
                ))
                        .bind(id.as_uuid())
                        .bind(scope.fleet())
                        .fetch_optional(&self.pool)
                        .await
                        .map_err(Self::db("get_job"))?;
                row.map(job_from_row).transpose()
            }

            pub(in $crate::store) async fn jobs_of_clip(&self, scope: &Scope, clip: ClipId) -> Result<Vec<Job>> {
                let rows: Vec<JobRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    job_columns!(),
                    " FROM jobs WHERE clip_id = $1 AND ($2 IS NULL OR fleet = $2) ORDER BY id"
                ))
                .bind(clip.as_uuid())
                .bind(scope.fleet())
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db("jobs_of_clip"))?;
                rows.into_iter().map(job_from_row).collect()
            }

            pub(in $crate::store) async fn list_jobs(&self, scope: &Scope, filter: &JobFilter) -> Result<Vec<Job>> {
                let rows: Vec<JobRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    job_columns!(),
                    " FROM jobs WHERE ($1 IS NULL OR status = $1) \
                     AND ($2 IS NULL OR clip_id IN (SELECT id FROM clips WHERE vehicle_id = $2)) \
                     AND ($3 IS NULL OR id < $3) AND ($5 IS NULL OR fleet = $5) \
                     ORDER BY id DESC LIMIT $4"
                ))
                .bind(filter.status.map(|s| s.as_str()))
                .bind(&filter.vehicle_id)
                .bind(filter.before.map(|id| id.as_uuid()))
                .bind(i64::from(filter.limit.clamp(1, MAX_PAGE)))
                .bind(scope.fleet())
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db("list_jobs"))?;
                rows.into_iter().map(job_from_row).collect()
            }

            pub(in $crate::store) async fn list_tasks(&self, scope: &Scope, job: JobId) -> Result<Vec<Task>> {
                let rows: Vec<TaskRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    task_columns!(),
                    " FROM tasks WHERE job_id = $1 AND ($2 IS NULL OR EXISTS (SELECT 1 FROM jobs WHERE jobs.id = $1 AND jobs.fleet = $2)) ORDER BY id"
                ))
                .bind(job.as_uuid())
                .bind(scope.fleet())
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db("list_tasks"))?;
                rows.into_iter().map(task_from_row).collect()
            }

            pub(in $crate::store) async fn pair_results(&self, scope: &Scope, job: JobId) -> Result<Vec<PairResult>> {
                let rows: Vec<PairRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    pair_columns!(),
                    " FROM pair_results WHERE job_id = $1 AND ($2 IS NULL OR EXISTS (SELECT 1 FROM jobs WHERE jobs.id = $1 AND jobs.fleet = $2)) ORDER BY pair_index"
                ))
                .bind(job.as_uuid())
                .bind(scope.fleet())
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db("pair_results"))?;
                rows.into_iter().map(pair_from_row).collect()
            }

            pub(in $crate::store) async fn pair_poses(&self, scope: &Scope, job: JobId) -> Result<Vec<PairResult>> {
                let rows: Vec<PoseRow> = sqlx::query_as(
                    "SELECT job_id, pair_index, frame_i, frame_j, result FROM pair_results \
                     WHERE job_id = $1 AND ($2 IS NULL OR EXISTS (SELECT 1 FROM jobs \
                     WHERE jobs.id = $1 AND jobs.fleet = $2)) ORDER BY pair_index",
                )
                .bind(job.as_uuid())
                .bind(scope.fleet())
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db("pair_poses"))?;
                rows.into_iter().map(pose_from_row).collect()
            }

            pub(in $crate::store) async fn pair_result(&self, scope: &Scope, job: JobId, index: u32) -> Result<Option<PairResult>> {
                let row: Option<PairRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    pair_columns!(),
                    " FROM pair_results WHERE job_id = $1 AND ($2 IS NULL OR EXISTS (SELECT 1 FROM jobs WHERE jobs.id = $1 AND jobs.fleet = $2)) AND pair_index = $3"
                ))
                .bind(job.as_uuid())
                .bind(scope.fleet())
                .bind(i64::from(index))
                .fetch_optional(&self.pool)
                .await
                .map_err(Self::db("pair_result"))?;
                row.map(pair_from_row).transpose()
            }

            pub(in $crate::store) async fn stats(&self) -> Result<QueueStats> {
                const OP: &str = "stats";
                let jobs: Vec<(String, i64)> =
                    sqlx::query_as("SELECT status, COUNT(*) FROM jobs GROUP BY status ORDER BY status")
                        .fetch_all(&self.pool)
                        .await
                        .map_err(Self::db(OP))?;
                let tasks: Vec<(String, i64)> =
                    sqlx::query_as("SELECT state, COUNT(*) FROM tasks GROUP BY state ORDER BY state")
                        .fetch_all(&self.pool)
                        .await
                        .map_err(Self::db(OP))?;
                Ok(QueueStats {
                    jobs_by_status: jobs
                        .into_iter()
                        .map(|(s, n)| Ok((parse("job status", &s)?, n.max(0) as u64)))
                        .collect::<Result<_>>()?,
                    tasks_by_state: tasks
                        .into_iter()
                        .map(|(s, n)| Ok((parse("task state", &s)?, n.max(0) as u64)))
                        .collect::<Result<_>>()?,
                })
            }

            pub(in $crate::store) async fn claim(
                &self,
                worker: &str,
                lease_until: UnixMillis,
                now: UnixMillis,
            ) -> Result<Option<Claimed>> {
                const OP: &str = "claim";
                // One autocommit statement: atomic on both backends, and it never waits on a
                // job-row lock while holding a task-row lock (the job is updated afterwards).
                let row: Option<TaskRow> = sqlx::query_as(Self::CLAIM_SQL)
                    .bind(worker)
                    .bind(lease_until.0)
                    .bind(now.0)
                    .fetch_optional(&self.pool)
                    .await
                    .map_err(Self::db(OP))?;
                let Some(row) = row else { return Ok(None) };
                let task = task_from_row(row)?;
                // Not in the claim's transaction on purpose (lock order, above). A crash between
                // the two leaves the job `queued` with a leased task until the next claim.
                sqlx::query(
                    "UPDATE jobs SET status = 'running', stage = $2, \
                     started_at = COALESCE(started_at, $3), updated_at = $3 \
                     WHERE id = $1 AND status IN ('queued', 'running')",
                )
                .bind(task.job_id.as_uuid())
                .bind(task.kind.as_str())
                .bind(now.0)
                .execute(&self.pool)
                .await
                .map_err(Self::db(OP))?;
                let lease = Lease {
                    task_id: task.id,
                    job_id: task.job_id,
                    kind: task.kind,
                    worker: worker.to_owned(),
                    attempt: task.attempts,
                };
                Ok(Some(Claimed { task, lease }))
            }

            pub(in $crate::store) async fn heartbeat(&self, lease: &Lease, until: UnixMillis) -> Result<bool> {
                let rows = sqlx::query(
                    "UPDATE tasks SET lease_expires_at = $4 \
                     WHERE id = $1 AND locked_by = $2 AND attempts = $3 AND state = 'leased'",
                )
                .bind(lease.task_id.as_uuid())
                .bind(&lease.worker)
                .bind(i64::from(lease.attempt))
                .bind(until.0)
                .execute(&self.pool)
                .await
                .map_err(Self::db("heartbeat"))?
                .rows_affected();
                Ok(rows == 1)
            }

            /// Runs `sql` (one of `DONE_IF_HELD`, `REQUEUE_IF_HELD`) on the leased task if the
            /// lease still holds; `Some(max_attempts)` when it did.
            async fn finish_leased(
                tx: &mut Tx,
                lease: &Lease,
                sql: &'static str,
                now: UnixMillis,
            ) -> Result<Option<i64>> {
                sqlx::query_scalar(sql)
                    .bind(lease.task_id.as_uuid())
                    .bind(&lease.worker)
                    .bind(i64::from(lease.attempt))
                    .bind(now.0)
                    .fetch_optional(&mut **tx)
                    .await
                    .map_err(Self::db("finish_leased"))
            }

            pub(in $crate::store) async fn complete(
                &self,
                lease: &Lease,
                c: &Completion,
                now: UnixMillis,
            ) -> Result<CompleteOutcome> {
                const OP: &str = "complete";
                let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                Self::lock_job(&mut tx, lease.job_id, now).await?;
                let Some(max_attempts) = Self::finish_leased(&mut tx, lease, DONE_IF_HELD, now).await? else {
                    tx.rollback().await.map_err(Self::db(OP))?;
                    return Ok(CompleteOutcome::LeaseLost);
                };
                let max_attempts = u32::try_from(max_attempts).unwrap_or(1);
                if let Some(timings) = &c.task_timings {
                    sqlx::query("UPDATE tasks SET timings = $2 WHERE id = $1")
                        .bind(lease.task_id.as_uuid())
                        .bind(Json(timings))
                        .execute(&mut *tx)
                        .await
                        .map_err(Self::db(OP))?;
                }

                let mut pairs_inserted = 0u64;
                for pair in &c.pair_results {
                    pairs_inserted += sqlx::query(concat!(
                        "INSERT INTO pair_results (",
                        pair_columns!(),
                        ", task_id, created_at) VALUES ($1, $2, $3, $4, $5, $6, $7, $8) \
                         ON CONFLICT DO NOTHING"
                    ))
                    .bind(lease.job_id.as_uuid())
                    .bind(i64::from(pair.pair_index))
                    .bind(i64::from(pair.frame_i))
                    .bind(i64::from(pair.frame_j))
                    .bind(Json(&pair.result))
                    .bind(pair.matches.as_ref().map(Json))
                    .bind(lease.task_id.as_uuid())
                    .bind(now.0)
                    .execute(&mut *tx)
                    .await
                    .map_err(Self::db(OP))?
                    .rows_affected();
                }

                let mut enqueued = false;
                for task in &c.follow_ups {
                    enqueued |=
                        Self::insert_task(&mut tx, TaskId::new(), lease.job_id, task, max_attempts, now)
                            .await?;
                }
                if let Some(frames) = c.frame_count {
                    sqlx::query(
                        "UPDATE clips SET frame_count = $2 \
                         WHERE id = (SELECT clip_id FROM jobs WHERE id = $1)",
                    )
                    .bind(lease.job_id.as_uuid())
                    .bind(i64::from(frames))
                    .execute(&mut *tx)
                    .await
                    .map_err(Self::db(OP))?;
                }
                let job_succeeded = lease.kind == TaskKind::Finalize;
                sqlx::query(
                    "UPDATE jobs SET progress_done = progress_done + $2, \
                     progress_total = COALESCE($3, progress_total), \
                     timings = COALESCE($4, timings), metrics = COALESCE($5, metrics), \
                     trajectory = COALESCE($6, trajectory), updated_at = $7, \
                     status = CASE WHEN $8 THEN 'succeeded' ELSE status END, \
                     finished_at = CASE WHEN $8 THEN $7 ELSE finished_at END \
                     WHERE id = $1",
                )
                .bind(lease.job_id.as_uuid())
                .bind(i64_from(pairs_inserted))
                .bind(c.progress_total.map(i64_from))
                .bind(c.job_timings.as_ref().map(Json))
                .bind(c.metrics.as_ref().map(Json))
                .bind(c.trajectory.as_ref().map(Json))
                .bind(now.0)
                .bind(job_succeeded)
                .execute(&mut *tx)
                .await
                .map_err(Self::db(OP))?;

                let finalize_enqueued = !job_succeeded
                    && Self::enqueue_finalize_if_idle(&mut tx, lease.job_id, now).await?;
                if enqueued || finalize_enqueued {
                    self.notify_enqueued(&mut tx).await.map_err(Self::db(OP))?;
                }
                tx.commit().await.map_err(Self::db(OP))?;
                Ok(CompleteOutcome::Completed { pairs_inserted, finalize_enqueued, job_succeeded })
            }

            pub(in $crate::store) async fn fail(
                &self,
                lease: &Lease,
                error: &str,
                retry_at: Option<UnixMillis>,
                now: UnixMillis,
            ) -> Result<FailOutcome> {
                const OP: &str = "fail";
                let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                Self::lock_job(&mut tx, lease.job_id, now).await?;
                let row: Option<(String, i64)> = sqlx::query_as(
                    "UPDATE tasks SET \
                     state = CASE WHEN $4 AND attempts < max_attempts THEN 'queued' ELSE 'failed' END, \
                     run_after = CASE WHEN $4 AND attempts < max_attempts THEN $5 ELSE run_after END, \
                     finished_at = CASE WHEN $4 AND attempts < max_attempts THEN NULL ELSE $6 END, \
                     locked_by = NULL, lease_expires_at = NULL, last_error = $7 \
                     WHERE id = $1 AND locked_by = $2 AND attempts = $3 AND state = 'leased' \
                     RETURNING state, run_after",
                )
                .bind(lease.task_id.as_uuid())
                .bind(&lease.worker)
                .bind(i64::from(lease.attempt))
                .bind(retry_at.is_some())
                .bind(retry_at.unwrap_or(now).0)
                .bind(now.0)
                .bind(error)
                .fetch_optional(&mut *tx)
                .await
                .map_err(Self::db(OP))?;
                let outcome = match row {
                    None => {
                        tx.rollback().await.map_err(Self::db(OP))?;
                        return Ok(FailOutcome::LeaseLost);
                    }
                    Some((state, run_after)) => match parse::<TaskState>("task state", &state)? {
                        TaskState::Queued => {
                            self.notify_enqueued(&mut tx).await.map_err(Self::db(OP))?;
                            FailOutcome::Requeued { run_after: UnixMillis(run_after) }
                        }
                        _ => {
                            let message = job_error(lease.kind, lease.attempt, error);
                            Self::fail_job_in(&mut tx, lease.job_id, &message, now).await?;
                            FailOutcome::JobFailed
                        }
                    },
                };
                tx.commit().await.map_err(Self::db(OP))?;
                Ok(outcome)
            }

            pub(in $crate::store) async fn release(&self, lease: &Lease, now: UnixMillis) -> Result<bool> {
                const OP: &str = "release";
                let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                let released = Self::finish_leased(&mut tx, lease, REQUEUE_IF_HELD, now).await?.is_some();
                if released {
                    self.notify_enqueued(&mut tx).await.map_err(Self::db(OP))?;
                }
                tx.commit().await.map_err(Self::db(OP))?;
                Ok(released)
            }

            pub(in $crate::store) async fn reap_expired(&self, now: UnixMillis) -> Result<ReapOutcome> {
                const OP: &str = "reap_expired";
                let expired: Vec<ExpiredRow> = sqlx::query_as(
                    "SELECT id, job_id, locked_by, attempts FROM tasks \
                     WHERE state = 'leased' AND lease_expires_at < $1 \
                     ORDER BY lease_expires_at LIMIT $2",
                )
                .bind(now.0)
                .bind(REAP_BATCH)
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db(OP))?;
                let mut outcome = ReapOutcome::default();
                for task in expired {
                    let job = JobId::from_uuid(task.job_id);
                    let worker = task.locked_by.as_deref().unwrap_or("?");
                    let error = format!(
                        "lease of worker {worker} expired during attempt {} (no heartbeat)",
                        task.attempts
                    );
                    let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                    Self::lock_job(&mut tx, job, now).await?;
                    // Re-checks holder, attempt and expiry: a heartbeat that won the race keeps it.
                    let state: Option<String> = sqlx::query_scalar(
                        "UPDATE tasks SET \
                         state = CASE WHEN attempts < max_attempts THEN 'queued' ELSE 'failed' END, \
                         finished_at = CASE WHEN attempts < max_attempts THEN NULL ELSE $5 END, \
                         run_after = $5, locked_by = NULL, lease_expires_at = NULL, last_error = $4 \
                         WHERE id = $1 AND locked_by = $2 AND attempts = $3 AND state = 'leased' \
                         AND lease_expires_at < $5 RETURNING state",
                    )
                    .bind(task.id)
                    .bind(&task.locked_by)
                    .bind(task.attempts)
                    .bind(&error)
                    .bind(now.0)
                    .fetch_optional(&mut *tx)
                    .await
                    .map_err(Self::db(OP))?;
                    match state.as_deref().map(|s| parse::<TaskState>("task state", s)).transpose()? {
                        Some(TaskState::Queued) => {
                            self.notify_enqueued(&mut tx).await.map_err(Self::db(OP))?;
                            outcome.requeued += 1;
                        }
                        Some(_) => {
                            let kind: String =
                                sqlx::query_scalar("SELECT kind FROM tasks WHERE id = $1")
                                    .bind(task.id)
                                    .fetch_one(&mut *tx)
                                    .await
                                    .map_err(Self::db(OP))?;
                            let attempt = u32::try_from(task.attempts).unwrap_or(u32::MAX);
                            let message = job_error(parse("task kind", &kind)?, attempt, &error);
                            Self::fail_job_in(&mut tx, job, &message, now).await?;
                            outcome.failed += 1;
                        }
                        None => {}
                    }
                    tx.commit().await.map_err(Self::db(OP))?;
                }
                Ok(outcome)
            }

            /// Sets a job's status when it is in one of `from`; otherwise reports why not.
            async fn transition_job(
                tx: &mut Tx,
                scope: &Scope,
                id: JobId,
                action: &'static str,
                sql: &'static str,
                now: UnixMillis,
            ) -> Result<Job> {
                let row: Option<JobRow> = sqlx::query_as(sql)
                    .bind(id.as_uuid())
                    .bind(now.0)
                    .bind(scope.fleet())
                    .fetch_optional(&mut **tx)
                    .await
                    .map_err(Self::db(action))?;
                if let Some(row) = row {
                    return job_from_row(row);
                }
                // Another fleet's job is "not found", exactly like a job that does not exist.
                let status: Option<String> = sqlx::query_scalar(
                    "SELECT status FROM jobs WHERE id = $1 AND ($2 IS NULL OR fleet = $2)",
                )
                    .bind(id.as_uuid())
                    .bind(scope.fleet())
                    .fetch_optional(&mut **tx)
                    .await
                    .map_err(Self::db(action))?;
                match status {
                    None => Err(StoreError::NotFound { what: "job", id: id.to_string() }),
                    Some(s) => Err(StoreError::InvalidTransition {
                        job: id,
                        status: parse("job status", &s)?,
                        action,
                    }),
                }
            }

            pub(in $crate::store) async fn cancel_job(&self, scope: &Scope, id: JobId, now: UnixMillis) -> Result<Job> {
                const OP: &str = "cancel";
                let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                let job = Self::transition_job(
                    &mut tx,
                    scope,
                    id,
                    OP,
                    concat!(
                        "UPDATE jobs SET status = 'canceled', error = 'canceled', finished_at = $2, ",
                        "updated_at = $2 WHERE id = $1 AND status IN ('queued', 'running') ",
                        "AND ($3 IS NULL OR fleet = $3) RETURNING ",
                        job_columns!()
                    ),
                    now,
                )
                .await?;
                Self::close_open_tasks(&mut tx, id, "job canceled", now).await?;
                tx.commit().await.map_err(Self::db(OP))?;
                Ok(job)
            }

            pub(in $crate::store) async fn retry_job(&self, scope: &Scope, id: JobId, now: UnixMillis) -> Result<Job> {
                const OP: &str = "retry";
                let mut tx = self.begin_write().await.map_err(Self::db(OP))?;
                let job = Self::transition_job(
                    &mut tx,
                    scope,
                    id,
                    OP,
                    concat!(
                        "UPDATE jobs SET status = 'queued', error = NULL, finished_at = NULL, ",
                        "updated_at = $2 WHERE id = $1 AND status IN ('failed', 'canceled') ",
                        "AND ($3 IS NULL OR fleet = $3) RETURNING ",
                        job_columns!()
                    ),
                    now,
                )
                .await?;
                sqlx::query(
                    "UPDATE tasks SET state = 'queued', attempts = 0, run_after = $2, \
                     finished_at = NULL WHERE job_id = $1 AND state = 'failed'",
                )
                .bind(id.as_uuid())
                .bind(now.0)
                .execute(&mut *tx)
                .await
                .map_err(Self::db(OP))?;
                Self::enqueue_finalize_if_idle(&mut tx, id, now).await?;
                self.notify_enqueued(&mut tx).await.map_err(Self::db(OP))?;
                tx.commit().await.map_err(Self::db(OP))?;
                Ok(job)
            }

            pub(in $crate::store) async fn insert_api_key(
                &self,
                id: KeyId,
                token_sha256: &str,
                scope: &Scope,
                label: Option<&str>,
                now: UnixMillis,
            ) -> Result<ApiKey> {
                let row: KeyRow = sqlx::query_as(concat!(
                    "INSERT INTO api_keys (id, token_sha256, role, fleet, label, created_at) \
                     VALUES ($1, $2, $3, $4, $5, $6) RETURNING ",
                    key_columns!()
                ))
                .bind(id.as_uuid())
                .bind(token_sha256)
                .bind(scope.role())
                .bind(scope.fleet())
                .bind(label)
                .bind(now.0)
                .fetch_one(&self.pool)
                .await
                .map_err(Self::db("insert_api_key"))?;
                key_from_row(row)
            }

            pub(in $crate::store) async fn api_key_by_digest(&self, token_sha256: &str) -> Result<Option<ApiKey>> {
                let row: Option<KeyRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    key_columns!(),
                    " FROM api_keys WHERE token_sha256 = $1"
                ))
                .bind(token_sha256)
                .fetch_optional(&self.pool)
                .await
                .map_err(Self::db("api_key_by_digest"))?;
                row.map(key_from_row).transpose()
            }

            pub(in $crate::store) async fn list_api_keys(&self) -> Result<Vec<ApiKey>> {
                let rows: Vec<KeyRow> = sqlx::query_as(concat!(
                    "SELECT ",
                    key_columns!(),
                    " FROM api_keys ORDER BY id"
                ))
                .fetch_all(&self.pool)
                .await
                .map_err(Self::db("list_api_keys"))?;
                rows.into_iter().map(key_from_row).collect()
            }

            pub(in $crate::store) async fn revoke_api_key(&self, id: KeyId, now: UnixMillis) -> Result<ApiKey> {
                let row: Option<KeyRow> = sqlx::query_as(concat!(
                    "UPDATE api_keys SET revoked_at = COALESCE(revoked_at, $2) WHERE id = $1 RETURNING ",
                    key_columns!()
                ))
                .bind(id.as_uuid())
                .bind(now.0)
                .fetch_optional(&self.pool)
                .await
                .map_err(Self::db("revoke_api_key"))?;
                match row {
                    Some(row) => key_from_row(row),
                    None => Err(StoreError::NotFound { what: "api key", id: id.to_string() }),
                }
            }
        }
        }
    };
}
pub(super) use shared_sql;
