//! The store/queue suite, run against real SQLite (a temp dir) always and real Postgres when
//! `DASHPOSE_TEST_POSTGRES_URL` is set (`source scripts/postgres.sh` starts a throwaway cluster);
//! each Postgres test gets its own schema. Every test is one async function over a [`Ctx`],
//! instantiated per backend by `both!`, so the two databases are held to the same behaviour.
//!
//! Time is a shared [`ManualClock`]: leases expire by advancing it, never by sleeping.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rand::{Rng, SeedableRng};
use serde_json::json;

use dashpose::blobs::{BlobKey, Blobs};
use dashpose::domain::{
    ClipId, JobId, JobStatus, NewTask, PairResult, Scope, TaskId, TaskKind, TaskState, UnixMillis,
};
use dashpose::queue::{sweep_orphans, Queue, QueueConfig, SweepReport};
use dashpose::store::{
    CompleteOutcome, Completion, FailOutcome, JobFilter, ManualClock, NewClip, Store, StoreError,
    StoreOptions,
};

/// The lease the tests claim with; the manual clock is moved past it to expire one.
const LEASE: Duration = Duration::from_secs(30);
const START: UnixMillis = UnixMillis(1_800_000_000_000);
/// Reads in this suite are the queue's own, across fleets; fleet scoping has its own test.
const BO: Scope = Scope::BackOffice;

/// One test's database: the URL every "process" connects to and the clock they share.
struct Ctx {
    url: String,
    clock: Arc<ManualClock>,
    store: Store,
    _dir: Option<tempfile::TempDir>,
}

impl Ctx {
    async fn sqlite() -> Ctx {
        let dir = tempfile::tempdir().expect("temp dir");
        let url = format!("sqlite://{}", dir.path().join("dashpose.sqlite").display());
        Ctx::open(url, Some(dir)).await
    }

    async fn postgres() -> Option<Ctx> {
        let url = crate::support::postgres_schema_url("t").await?;
        Some(Ctx::open(url, None).await)
    }

    async fn open(url: String, dir: Option<tempfile::TempDir>) -> Ctx {
        let clock = Arc::new(ManualClock::new(START));
        let store = connect(&url, &clock).await;
        store.migrate().await.expect("migrate");
        Ctx {
            url,
            clock,
            store,
            _dir: dir,
        }
    }

    /// Another "process": its own pool on the same database and clock.
    async fn another_store(&self) -> Store {
        connect(&self.url, &self.clock).await
    }

    fn queue(&self, worker: &str) -> Queue {
        queue_on(&self.store, worker)
    }
}

async fn connect(url: &str, clock: &Arc<ManualClock>) -> Store {
    let options = StoreOptions {
        max_connections: 4,
        clock: clock.clone(),
    };
    Store::connect(url, options).await.expect("connect")
}

fn queue_on(store: &Store, worker: &str) -> Queue {
    Queue::new(
        store.clone(),
        worker,
        QueueConfig {
            lease: LEASE,
            ..QueueConfig::default()
        },
    )
}

/// Instantiates `$test(ctx)` once per backend.
macro_rules! both {
    ($($test:ident),+ $(,)?) => {
        $(mod $test {
            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn sqlite() {
                super::$test(super::Ctx::sqlite().await).await;
            }

            #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
            async fn postgres() {
                if let Some(ctx) = super::Ctx::postgres().await {
                    super::$test(ctx).await;
                }
            }
        })+
    };
}

both!(
    create_clip_job_is_one_transaction_and_idempotent,
    a_job_runs_prepare_pairs_finalize_to_success,
    prepare_without_pairs_goes_straight_to_finalize,
    expired_lease_is_requeued_with_the_attempt_counted_and_the_stale_holder_loses,
    heartbeats_keep_a_lease_alive,
    capped_attempts_fail_the_job_with_the_last_error,
    last_attempt_expiring_fails_the_job,
    non_retryable_failure_fails_the_job_and_its_open_tasks,
    cancel_stops_the_holder_and_the_queue,
    retry_resumes_a_failed_job_without_redoing_stored_pairs,
    release_gives_the_task_back_without_spending_an_attempt,
    a_pair_is_stored_once_even_when_two_tasks_carry_it,
    jobs_list_by_status_and_vehicle_with_a_cursor,
    two_concurrent_workers_process_every_task_exactly_once,
    four_concurrent_workers_process_every_task_exactly_once,
    workers_crashing_mid_task_still_finish_the_job_with_each_pair_once,
    postgres_notify_wakes_a_waiting_worker,
    orphan_sweep_removes_only_unreferenced_old_blobs,
    local_enqueue_wakes_a_waiter_in_the_same_process,
    heartbeat_helper_reports_a_lost_lease,
    fleet_scope_hides_other_fleets_rows_everywhere,
    api_keys_are_stored_by_digest_and_revocable,
    idempotency_key_with_different_content_is_refused,
    finalize_completed_twice_keeps_the_first_result,
);

#[tokio::test]
async fn sqlite_in_memory_and_missing_directories_work() {
    let dir = tempfile::tempdir().unwrap();
    let nested = format!("sqlite://{}/not/yet/there/db.sqlite", dir.path().display());
    for url in ["sqlite::memory:".to_owned(), nested] {
        let store = Store::connect(&url, StoreOptions::default())
            .await
            .expect(&url);
        store.migrate().await.expect("migrate");
        let created = store
            .create_clip_job(&new_clip(None, "car"), json!({}), 3)
            .await
            .unwrap();
        // A second pooled connection would see an empty in-memory database: there is one.
        assert!(
            store.get_job(&BO, created.job.id).await.unwrap().is_some(),
            "{url}"
        );
        store.migrate().await.expect("migrating twice is a no-op");
        store.close().await;
    }
}

#[tokio::test]
async fn bad_database_urls_are_named_and_classified() {
    match Store::connect("mysql://localhost/db", StoreOptions::default()).await {
        Err(e @ StoreError::UnsupportedUrl { .. }) => assert!(!e.is_retryable()),
        other => panic!("expected UnsupportedUrl, got {other:?}"),
    }
    // Nothing listens on port 1: a connection failure, which a caller may retry.
    match Store::connect("postgres://u:pw@127.0.0.1:1/db", StoreOptions::default()).await {
        Err(e @ StoreError::Connect { .. }) => assert!(e.is_retryable(), "{e}"),
        other => panic!("expected Connect, got {other:?}"),
    }
}

fn new_clip(key: Option<&str>, vehicle: &str) -> NewClip {
    let id = ClipId::new();
    NewClip {
        id,
        fleet: None,
        vehicle_id: Some(vehicle.to_owned()),
        captured_at: Some(UnixMillis(1_700_000_000_123)),
        metadata: json!({"intrinsics": {"fx": 700.0, "fy": 700.0, "cx": 620.0, "cy": 188.0}}),
        blob_path: format!("clips/{id}"),
        frame_count: None,
        idempotency_key: key.map(str::to_owned),
        request_sha256: None,
    }
}

async fn create_job(ctx: &Ctx, max_attempts: u32) -> JobId {
    let created = ctx
        .store
        .create_clip_job(
            &new_clip(None, "car-1"),
            json!({"mode": "ransac"}),
            max_attempts,
        )
        .await
        .expect("create clip");
    created.job.id
}

/// `batches` pair tasks of `per_batch` pairs each, pair indices 0.. in order.
fn pair_batches(batches: u32, per_batch: u32) -> Vec<NewTask> {
    (0..batches)
        .map(|b| {
            let pairs: Vec<_> = (0..per_batch)
                .map(|k| b * per_batch + k)
                .map(|p| json!([p, p, p + 5]))
                .collect();
            NewTask {
                kind: TaskKind::Pairs,
                payload: json!({ "pairs": pairs }),
            }
        })
        .collect()
}

/// The pair results a pairs task's payload asks for.
fn results_for(job: JobId, payload: &serde_json::Value) -> Vec<PairResult> {
    let pairs = payload["pairs"].as_array().cloned().unwrap_or_default();
    pairs
        .iter()
        .map(|p| PairResult {
            job_id: job,
            pair_index: p[0].as_u64().unwrap() as u32,
            frame_i: p[1].as_u64().unwrap() as u32,
            frame_j: p[2].as_u64().unwrap() as u32,
            result: json!({"q_wxyz": [1.0, 0.0, 0.0, 0.0], "inliers": 100}),
            matches: None,
        })
        .collect()
}

fn prepared(batches: u32, per_batch: u32) -> Completion {
    Completion {
        follow_ups: pair_batches(batches, per_batch),
        progress_total: Some(u64::from(batches * per_batch)),
        frame_count: Some(batches * per_batch + 5),
        ..Completion::default()
    }
}

/// Claims the next task and asserts it is of `kind`.
async fn claim_kind(queue: &Queue, kind: TaskKind) -> dashpose::store::Claimed {
    let claimed = queue
        .claim()
        .await
        .expect("claim")
        .expect("a claimable task");
    assert_eq!(claimed.task.kind, kind);
    claimed
}

async fn create_clip_job_is_one_transaction_and_idempotent(ctx: Ctx) {
    let store = &ctx.store;
    let first = new_clip(Some("upload-42"), "car-1");
    let a = store
        .create_clip_job(&first, json!({"mode": "ransac"}), 3)
        .await
        .unwrap();
    assert!(a.created);
    assert_eq!(a.clip.id, first.id);
    assert_eq!(a.clip.metadata, first.metadata);
    assert_eq!(a.clip.captured_at, first.captured_at);
    assert_eq!(a.clip.created_at, START);
    assert_eq!(a.job.status, JobStatus::Queued);
    assert_eq!(a.job.clip_id, first.id);
    let tasks = store.list_tasks(&BO, a.job.id).await.unwrap();
    assert_eq!(tasks.len(), 1);
    assert_eq!(
        (tasks[0].kind, tasks[0].state),
        (TaskKind::Prepare, TaskState::Queued)
    );
    assert_eq!(tasks[0].payload, json!({"mode": "ransac"}));
    assert_eq!(tasks[0].max_attempts, 3);

    // A retried upload (new clip id, same key) gets the first clip and job back.
    let retry = new_clip(Some("upload-42"), "car-1");
    let b = store.create_clip_job(&retry, json!({}), 3).await.unwrap();
    assert!(!b.created);
    assert_eq!((b.clip.id, b.job.id), (a.clip.id, a.job.id));
    assert!(store.get_clip(&BO, ClipId::new()).await.unwrap().is_none());
    assert_eq!(
        store.list_tasks(&BO, a.job.id).await.unwrap().len(),
        1,
        "no second prepare task"
    );

    // The key is per fleet; no key means no deduplication.
    let mut other_fleet = new_clip(Some("upload-42"), "car-1");
    other_fleet.fleet = Some("fleet-b".into());
    assert!(
        store
            .create_clip_job(&other_fleet, json!({}), 3)
            .await
            .unwrap()
            .created
    );
    let c = store
        .create_clip_job(&new_clip(None, "car-1"), json!({}), 3)
        .await
        .unwrap();
    let d = store
        .create_clip_job(&new_clip(None, "car-1"), json!({}), 3)
        .await
        .unwrap();
    assert!(c.created && d.created && c.job.id != d.job.id);

    assert_eq!(
        store.get_clip(&BO, a.clip.id).await.unwrap().unwrap(),
        a.clip
    );
    assert_eq!(store.get_job(&BO, a.job.id).await.unwrap().unwrap(), a.job);
    assert_eq!(
        store.jobs_of_clip(&BO, a.clip.id).await.unwrap(),
        vec![a.job.clone()]
    );
    assert!(store.clip_exists(a.clip.id).await.unwrap());
}

async fn a_job_runs_prepare_pairs_finalize_to_success(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");

    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    assert_eq!(prepare.lease.attempt, 1);
    assert_eq!(prepare.task.locked_by.as_deref(), Some("w1"));
    assert_eq!(prepare.task.lease_expires_at, Some(START.plus(LEASE)));
    let running = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(
        (running.status, running.stage),
        (JobStatus::Running, Some(TaskKind::Prepare))
    );
    assert_eq!(running.started_at, Some(START));

    let outcome = queue
        .complete(&prepare.lease, &prepared(3, 2))
        .await
        .unwrap();
    assert_eq!(
        outcome,
        CompleteOutcome::Completed {
            pairs_inserted: 0,
            finalize_enqueued: false,
            job_succeeded: false
        }
    );
    let job_row = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!((job_row.progress.done, job_row.progress.total), (0, 6));
    let clip = ctx
        .store
        .get_clip(&BO, job_row.clip_id)
        .await
        .unwrap()
        .unwrap();
    assert_eq!(clip.frame_count, Some(11));

    for batch in 0..3 {
        let pairs = claim_kind(&queue, TaskKind::Pairs).await;
        let completion = Completion {
            pair_results: results_for(job, &pairs.task.payload),
            task_timings: Some(json!({"pairs_ms": 12.5})),
            ..Completion::default()
        };
        let CompleteOutcome::Completed {
            pairs_inserted,
            finalize_enqueued,
            ..
        } = queue.complete(&pairs.lease, &completion).await.unwrap()
        else {
            panic!("the holder's completion must count");
        };
        assert_eq!(pairs_inserted, 2);
        assert_eq!(
            finalize_enqueued,
            batch == 2,
            "finalize comes after the last batch only"
        );
    }
    let progress = ctx.store.get_job(&BO, job).await.unwrap().unwrap().progress;
    assert_eq!((progress.done, progress.total), (6, 6));

    let finalize = claim_kind(&queue, TaskKind::Finalize).await;
    let completion = Completion {
        metrics: Some(json!({"auc5": 0.5})),
        trajectory: Some(json!([[0, 0, 0]])),
        job_timings: Some(json!({"total_ms": 99})),
        ..Completion::default()
    };
    let outcome = queue.complete(&finalize.lease, &completion).await.unwrap();
    assert!(matches!(
        outcome,
        CompleteOutcome::Completed {
            job_succeeded: true,
            ..
        }
    ));
    assert!(
        queue.claim().await.unwrap().is_none(),
        "nothing left to claim"
    );

    let done = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(done.status, JobStatus::Succeeded);
    assert_eq!(done.metrics, Some(json!({"auc5": 0.5})));
    assert_eq!(done.trajectory, Some(json!([[0, 0, 0]])));
    assert_eq!(done.timings, Some(json!({"total_ms": 99})));
    assert_eq!(done.finished_at, Some(START));
    let results = ctx.store.pair_results(&BO, job).await.unwrap();
    let indices: Vec<u32> = results.iter().map(|r| r.pair_index).collect();
    assert_eq!(indices, vec![0, 1, 2, 3, 4, 5]);
    assert_eq!(
        ctx.store.pair_result(&BO, job, 4).await.unwrap().unwrap(),
        results[4]
    );
    let tasks = ctx.store.list_tasks(&BO, job).await.unwrap();
    assert!(tasks
        .iter()
        .all(|t| t.state == TaskState::Done && t.attempts == 1));
    assert_eq!(tasks.iter().filter(|t| t.timings.is_some()).count(), 3);
}

async fn prepare_without_pairs_goes_straight_to_finalize(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");
    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    let outcome = queue
        .complete(&prepare.lease, &prepared(0, 0))
        .await
        .unwrap();
    assert!(matches!(
        outcome,
        CompleteOutcome::Completed {
            finalize_enqueued: true,
            ..
        }
    ));
    let finalize = claim_kind(&queue, TaskKind::Finalize).await;
    assert!(queue
        .complete(&finalize.lease, &Completion::default())
        .await
        .unwrap()
        .counted());
    assert_eq!(
        ctx.store.get_job(&BO, job).await.unwrap().unwrap().status,
        JobStatus::Succeeded
    );
}

async fn expired_lease_is_requeued_with_the_attempt_counted_and_the_stale_holder_loses(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let (w1, w2) = (ctx.queue("w1"), ctx.queue("w2"));
    let stale = claim_kind(&w1, TaskKind::Prepare).await;

    ctx.clock.advance(LEASE - Duration::from_secs(1));
    assert_eq!(
        w1.reap().await.unwrap().requeued,
        0,
        "a live lease is never reaped"
    );
    ctx.clock.advance(Duration::from_secs(2));
    let reaped = w2.reap().await.unwrap();
    assert_eq!((reaped.requeued, reaped.failed), (1, 0));
    let task = &ctx.store.list_tasks(&BO, job).await.unwrap()[0];
    assert_eq!(task.state, TaskState::Queued);
    assert!(task
        .last_error
        .as_deref()
        .unwrap()
        .contains("lease of worker w1 expired"));

    assert!(
        !w1.heartbeat(&stale.lease).await.unwrap(),
        "the stale holder learns it lost"
    );
    let fresh = claim_kind(&w2, TaskKind::Prepare).await;
    assert_eq!(fresh.lease.attempt, 2, "the expired attempt counts");

    assert_eq!(
        w1.complete(&stale.lease, &prepared(2, 1)).await.unwrap(),
        CompleteOutcome::LeaseLost
    );
    assert_eq!(
        w1.fail(&stale.lease, "late", true).await.unwrap(),
        FailOutcome::LeaseLost
    );
    assert!(!w1.release(&stale.lease).await.unwrap());
    assert_eq!(
        ctx.store.list_tasks(&BO, job).await.unwrap().len(),
        1,
        "stale completion wrote nothing"
    );

    // Same worker name, earlier attempt: still stale (the attempt is part of the lease).
    let mut same_name_old_attempt = fresh.lease.clone();
    same_name_old_attempt.attempt = 1;
    assert!(!w2.heartbeat(&same_name_old_attempt).await.unwrap());

    assert!(w2
        .complete(&fresh.lease, &prepared(2, 1))
        .await
        .unwrap()
        .counted());
    assert_eq!(ctx.store.list_tasks(&BO, job).await.unwrap().len(), 3);
}

async fn heartbeats_keep_a_lease_alive(ctx: Ctx) {
    create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");
    let claimed = claim_kind(&queue, TaskKind::Prepare).await;
    for _ in 0..4 {
        ctx.clock.advance(LEASE / 2);
        assert!(queue.heartbeat(&claimed.lease).await.unwrap());
        assert_eq!(queue.reap().await.unwrap().requeued, 0);
    }
    assert!(queue
        .complete(&claimed.lease, &prepared(1, 1))
        .await
        .unwrap()
        .counted());
}

async fn capped_attempts_fail_the_job_with_the_last_error(ctx: Ctx) {
    let job = create_job(&ctx, 2).await;
    let queue = ctx.queue("w1");
    let first = claim_kind(&queue, TaskKind::Prepare).await;
    let backoff = queue.config().backoff(1);
    assert_eq!(
        queue
            .fail(&first.lease, "ffmpeg: connection reset", true)
            .await
            .unwrap(),
        FailOutcome::Requeued {
            run_after: START.plus(backoff)
        }
    );
    assert!(
        queue.claim().await.unwrap().is_none(),
        "not before its backoff"
    );
    ctx.clock.advance(backoff);
    let second = claim_kind(&queue, TaskKind::Prepare).await;
    assert_eq!(second.lease.attempt, 2);
    assert_eq!(
        queue
            .fail(&second.lease, "ffmpeg: disk full", true)
            .await
            .unwrap(),
        FailOutcome::JobFailed
    );

    let failed = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(failed.status, JobStatus::Failed);
    let error = failed.error.unwrap();
    assert!(
        error.contains("ffmpeg: disk full") && error.contains("attempt 2"),
        "{error}"
    );
    let task = &ctx.store.list_tasks(&BO, job).await.unwrap()[0];
    assert_eq!(task.state, TaskState::Failed);
    assert_eq!(task.last_error.as_deref(), Some("ffmpeg: disk full"));
    ctx.clock.advance(Duration::from_secs(3600));
    assert!(queue.claim().await.unwrap().is_none());
}

async fn last_attempt_expiring_fails_the_job(ctx: Ctx) {
    let job = create_job(&ctx, 1).await;
    let queue = ctx.queue("w1");
    claim_kind(&queue, TaskKind::Prepare).await;
    ctx.clock.advance(LEASE * 2);
    let reaped = queue.reap().await.unwrap();
    assert_eq!((reaped.requeued, reaped.failed), (0, 1));
    let failed = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(failed.status, JobStatus::Failed);
    assert!(failed.error.unwrap().contains("expired"));
}

async fn non_retryable_failure_fails_the_job_and_its_open_tasks(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");
    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    queue
        .complete(&prepare.lease, &prepared(3, 1))
        .await
        .unwrap();
    let (bad, other) = (
        claim_kind(&queue, TaskKind::Pairs).await,
        claim_kind(&queue, TaskKind::Pairs).await,
    );
    let outcome = queue.fail(&bad.lease, "pair 0: frame index 99 out of range", false);
    assert_eq!(outcome.await.unwrap(), FailOutcome::JobFailed);

    assert!(
        queue.claim().await.unwrap().is_none(),
        "the job's queued task was failed too"
    );
    assert!(
        !queue.heartbeat(&other.lease).await.unwrap(),
        "and the leased one"
    );
    let done = Completion {
        pair_results: results_for(job, &other.task.payload),
        ..Default::default()
    };
    assert_eq!(
        queue.complete(&other.lease, &done).await.unwrap(),
        CompleteOutcome::LeaseLost
    );
    assert!(ctx.store.pair_results(&BO, job).await.unwrap().is_empty());
    let tasks = ctx.store.list_tasks(&BO, job).await.unwrap();
    let open = tasks
        .iter()
        .filter(|t| matches!(t.state, TaskState::Queued | TaskState::Leased));
    assert_eq!(open.count(), 0);
    let job_row = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert!(job_row.error.unwrap().contains("out of range"));
}

async fn cancel_stops_the_holder_and_the_queue(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");
    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    let canceled = queue.cancel_job(job).await.unwrap();
    assert_eq!(canceled.status, JobStatus::Canceled);
    assert_eq!(canceled.finished_at, Some(START));
    assert!(!queue.heartbeat(&prepare.lease).await.unwrap());
    let outcome = queue
        .complete(&prepare.lease, &prepared(2, 1))
        .await
        .unwrap();
    assert_eq!(outcome, CompleteOutcome::LeaseLost);
    assert!(queue.claim().await.unwrap().is_none());

    match queue.cancel_job(job).await {
        Err(StoreError::InvalidTransition {
            status: JobStatus::Canceled,
            ..
        }) => {}
        other => panic!("canceling twice must be refused, got {other:?}"),
    }
    match queue.cancel_job(JobId::new()).await {
        Err(StoreError::NotFound { what: "job", .. }) => {}
        other => panic!("unknown job must be NotFound, got {other:?}"),
    }
}

async fn retry_resumes_a_failed_job_without_redoing_stored_pairs(ctx: Ctx) {
    let job = create_job(&ctx, 1).await;
    let queue = ctx.queue("w1");
    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    queue
        .complete(&prepare.lease, &prepared(2, 2))
        .await
        .unwrap();
    let good = claim_kind(&queue, TaskKind::Pairs).await;
    let completion = Completion {
        pair_results: results_for(job, &good.task.payload),
        ..Default::default()
    };
    queue.complete(&good.lease, &completion).await.unwrap();
    let bad = claim_kind(&queue, TaskKind::Pairs).await;
    queue
        .fail(&bad.lease, "onnx session lost", true)
        .await
        .unwrap();
    assert_eq!(
        ctx.store.get_job(&BO, job).await.unwrap().unwrap().status,
        JobStatus::Failed
    );

    let retried = queue.retry_job(job).await.unwrap();
    assert_eq!(
        (retried.status, retried.error.clone()),
        (JobStatus::Queued, None)
    );
    let again = claim_kind(&queue, TaskKind::Pairs).await;
    assert_eq!(again.task.id, bad.task.id);
    assert_eq!(again.lease.attempt, 1, "a retry starts the attempts afresh");
    let completion = Completion {
        pair_results: results_for(job, &again.task.payload),
        ..Default::default()
    };
    let outcome = queue.complete(&again.lease, &completion).await.unwrap();
    assert!(matches!(
        outcome,
        CompleteOutcome::Completed {
            pairs_inserted: 2,
            finalize_enqueued: true,
            ..
        }
    ));
    let finalize = claim_kind(&queue, TaskKind::Finalize).await;
    queue
        .complete(&finalize.lease, &Completion::default())
        .await
        .unwrap();
    let done = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(done.status, JobStatus::Succeeded);
    assert_eq!((done.progress.done, done.progress.total), (4, 4));
    assert_eq!(ctx.store.pair_results(&BO, job).await.unwrap().len(), 4);

    match queue.retry_job(job).await {
        Err(StoreError::InvalidTransition {
            status: JobStatus::Succeeded,
            action: "retry",
            ..
        }) => {}
        other => panic!("a succeeded job cannot be retried, got {other:?}"),
    }
}

async fn release_gives_the_task_back_without_spending_an_attempt(ctx: Ctx) {
    create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");
    let claimed = claim_kind(&queue, TaskKind::Prepare).await;
    assert!(queue.release(&claimed.lease).await.unwrap());
    assert!(!queue.heartbeat(&claimed.lease).await.unwrap());
    let again = claim_kind(&ctx.queue("w2"), TaskKind::Prepare).await;
    assert_eq!(again.lease.attempt, 1);
}

async fn a_pair_is_stored_once_even_when_two_tasks_carry_it(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let queue = ctx.queue("w1");
    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    let same_pair = NewTask {
        kind: TaskKind::Pairs,
        payload: json!({"pairs": [[0, 0, 5]]}),
    };
    let completion = Completion {
        follow_ups: vec![same_pair.clone(), same_pair],
        progress_total: Some(1),
        ..Completion::default()
    };
    queue.complete(&prepare.lease, &completion).await.unwrap();
    let (a, b) = (
        claim_kind(&queue, TaskKind::Pairs).await,
        claim_kind(&queue, TaskKind::Pairs).await,
    );
    let mut first = results_for(job, &a.task.payload);
    first[0].result = json!({"winner": "a"});
    let mut second = results_for(job, &b.task.payload);
    second[0].result = json!({"winner": "b"});
    let one = Completion {
        pair_results: first,
        ..Default::default()
    };
    let one = queue.complete(&a.lease, &one).await.unwrap();
    assert!(matches!(
        one,
        CompleteOutcome::Completed {
            pairs_inserted: 1,
            ..
        }
    ));
    let two = Completion {
        pair_results: second,
        ..Default::default()
    };
    let two = queue.complete(&b.lease, &two).await.unwrap();
    assert!(matches!(
        two,
        CompleteOutcome::Completed {
            pairs_inserted: 0,
            ..
        }
    ));
    let stored = ctx.store.pair_results(&BO, job).await.unwrap();
    assert_eq!(stored.len(), 1);
    assert_eq!(
        stored[0].result,
        json!({"winner": "a"}),
        "the first stored result stays"
    );
    assert_eq!(
        ctx.store
            .get_job(&BO, job)
            .await
            .unwrap()
            .unwrap()
            .progress
            .done,
        1
    );
}

async fn jobs_list_by_status_and_vehicle_with_a_cursor(ctx: Ctx) {
    let mut ids = Vec::new();
    for k in 0..5 {
        let vehicle = if k % 2 == 0 { "even" } else { "odd" };
        let created = ctx
            .store
            .create_clip_job(&new_clip(None, vehicle), json!({}), 3)
            .await;
        ids.push(created.unwrap().job.id);
    }
    ctx.store.cancel_job(&BO, ids[1]).await.unwrap();

    let page = |before, limit| JobFilter {
        before,
        limit,
        ..JobFilter::default()
    };
    let first = ctx.store.list_jobs(&BO, &page(None, 2)).await.unwrap();
    assert_eq!(
        first.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![ids[4], ids[3]]
    );
    let second = ctx
        .store
        .list_jobs(&BO, &page(Some(ids[3]), 2))
        .await
        .unwrap();
    assert_eq!(
        second.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![ids[2], ids[1]]
    );
    let last = ctx
        .store
        .list_jobs(&BO, &page(Some(ids[1]), 2))
        .await
        .unwrap();
    assert_eq!(last.iter().map(|j| j.id).collect::<Vec<_>>(), vec![ids[0]]);

    let even = JobFilter {
        vehicle_id: Some("even".into()),
        limit: 10,
        ..JobFilter::default()
    };
    let even = ctx.store.list_jobs(&BO, &even).await.unwrap();
    assert_eq!(
        even.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![ids[4], ids[2], ids[0]]
    );
    let canceled = JobFilter {
        status: Some(JobStatus::Canceled),
        limit: 10,
        ..JobFilter::default()
    };
    let canceled = ctx.store.list_jobs(&BO, &canceled).await.unwrap();
    assert_eq!(
        canceled.iter().map(|j| j.id).collect::<Vec<_>>(),
        vec![ids[1]]
    );

    let stats = ctx.store.stats().await.unwrap();
    let jobs: BTreeMap<&str, u64> = stats
        .jobs_by_status
        .iter()
        .map(|(s, n)| (s.as_str(), *n))
        .collect();
    assert_eq!(jobs.get("queued"), Some(&4));
    assert_eq!(jobs.get("canceled"), Some(&1));
    ctx.store.ping().await.unwrap();
}

/// Counted completions per task, across all workers of a run.
type Ledger = Arc<Mutex<HashMap<TaskId, u32>>>;

/// A worker "process": its own store handle; runs tasks until the job is final. With
/// `crash_rate > 0` it abandons that share of its claims (a kill -9: no completion, no release)
/// and returns the abandoned leases so the test can try them again later as zombies.
async fn run_worker(
    store: Store,
    name: String,
    job: JobId,
    ledger: Ledger,
    crash_rate: f64,
    seed: u64,
) -> Vec<dashpose::store::Lease> {
    let queue = queue_on(&store, &name);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut abandoned = Vec::new();
    loop {
        let Some(claimed) = queue.claim().await.expect("claim") else {
            if store
                .get_job(&BO, job)
                .await
                .unwrap()
                .unwrap()
                .status
                .is_final()
            {
                return abandoned;
            }
            tokio::time::sleep(Duration::from_millis(2)).await;
            continue;
        };
        if rng.gen_bool(crash_rate) {
            abandoned.push(claimed.lease);
            continue;
        }
        let completion = match claimed.task.kind {
            TaskKind::Prepare => prepared(24, 2),
            TaskKind::Pairs => Completion {
                pair_results: results_for(job, &claimed.task.payload),
                ..Completion::default()
            },
            TaskKind::Finalize => Completion::default(),
        };
        if queue
            .complete(&claimed.lease, &completion)
            .await
            .expect("complete")
            .counted()
        {
            *ledger.lock().unwrap().entry(claimed.task.id).or_default() += 1;
        }
    }
}

/// Runs one job with `workers` concurrent worker processes and checks that every task was
/// completed exactly once and every pair stored exactly once.
async fn concurrent_workers(ctx: Ctx, workers: usize, crash_rate: f64) {
    let job = create_job(&ctx, 10).await;
    let ledger: Ledger = Arc::default();
    let mut handles = Vec::new();
    for w in 0..workers {
        let store = ctx.another_store().await;
        let run = run_worker(
            store,
            format!("w{w}"),
            job,
            ledger.clone(),
            crash_rate,
            w as u64,
        );
        handles.push(tokio::spawn(run));
    }
    // With crashes, expired leases need time to pass and a reaper to run. Without, time
    // stands still, so no lease can expire and a second claim of a task would be a bug.
    let reaper = (crash_rate > 0.0).then(|| {
        let (store, clock) = (ctx.store.clone(), ctx.clock.clone());
        tokio::spawn(async move {
            let queue = queue_on(&store, "reaper");
            loop {
                tokio::time::sleep(Duration::from_millis(5)).await;
                clock.advance(Duration::from_secs(5));
                queue.reap().await.expect("reap");
            }
        })
    });
    let run = async {
        let mut zombies = Vec::new();
        for handle in handles {
            zombies.extend(handle.await.expect("worker"));
        }
        zombies
    };
    let zombies = tokio::time::timeout(Duration::from_secs(120), run)
        .await
        .expect("job finishes");
    if let Some(reaper) = reaper {
        reaper.abort();
    }

    let done = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(done.status, JobStatus::Succeeded, "{:?}", done.error);
    assert_eq!((done.progress.done, done.progress.total), (48, 48));
    let results = ctx.store.pair_results(&BO, job).await.unwrap();
    let indices: HashSet<u32> = results.iter().map(|r| r.pair_index).collect();
    assert_eq!(
        (results.len(), indices.len()),
        (48, 48),
        "each pair exactly once"
    );
    let tasks = ctx.store.list_tasks(&BO, job).await.unwrap();
    assert_eq!(tasks.len(), 1 + 24 + 1);
    let ledger = ledger.lock().unwrap().clone();
    for task in &tasks {
        assert_eq!(task.state, TaskState::Done);
        assert_eq!(
            ledger.get(&task.id),
            Some(&1),
            "task {} completed exactly once",
            task.id
        );
        if crash_rate == 0.0 {
            assert_eq!(task.attempts, 1, "without crashes no task is claimed twice");
        }
    }
    // Killed workers that come back late must not count.
    let queue = ctx.queue("zombie");
    for lease in &zombies {
        let late = Completion {
            pair_results: vec![],
            ..Completion::default()
        };
        assert_eq!(
            queue.complete(lease, &late).await.unwrap(),
            CompleteOutcome::LeaseLost
        );
    }
    if crash_rate > 0.0 {
        assert!(
            !zombies.is_empty(),
            "the seeded crash rate must have crashed someone"
        );
        assert!(tasks.iter().any(|t| t.attempts > 1));
    }
}

async fn two_concurrent_workers_process_every_task_exactly_once(ctx: Ctx) {
    concurrent_workers(ctx, 2, 0.0).await;
}

async fn four_concurrent_workers_process_every_task_exactly_once(ctx: Ctx) {
    concurrent_workers(ctx, 4, 0.0).await;
}

async fn workers_crashing_mid_task_still_finish_the_job_with_each_pair_once(ctx: Ctx) {
    concurrent_workers(ctx, 4, 0.2).await;
}

/// Claims with `claim_or_wait` (20 s timeout) while `enqueue` creates a job 100 ms later, and
/// asserts the waiter got it long before the timeout, i.e. it was woken.
async fn assert_waiter_is_woken(queue: Queue, ctx: &Ctx, by: &str) {
    let started = std::time::Instant::now();
    let wait = tokio::spawn(async move {
        // Wake-ups are hints (another schema's test may notify too): claim until one lands.
        while started.elapsed() < Duration::from_secs(20) {
            if let Some(claimed) = queue.claim_or_wait(Duration::from_secs(20)).await.unwrap() {
                return Some((claimed, started.elapsed()));
            }
        }
        None
    });
    tokio::time::sleep(Duration::from_millis(100)).await;
    create_job(ctx, 3).await;
    let (_, waited) = wait.await.unwrap().expect("the waiter claims the new task");
    assert!(
        waited < Duration::from_secs(10),
        "woken by {by}, not by the timeout: {waited:?}"
    );
}

async fn postgres_notify_wakes_a_waiting_worker(ctx: Ctx) {
    if ctx.store.backend_name() != "postgres" {
        return; // SQLite has no cross-process wake-ups; its workers poll.
    }
    let waiter = ctx.another_store().await;
    let queue = queue_on(&waiter, "waiter");
    // Warm the listener up so the enqueue below is not sent before it LISTENs.
    waiter.wait_for_work(Duration::from_millis(200)).await;
    assert_waiter_is_woken(queue, &ctx, "NOTIFY from another process").await;
}

async fn orphan_sweep_removes_only_unreferenced_old_blobs(ctx: Ctx) {
    let dir = tempfile::tempdir().unwrap();
    let blobs = Blobs::open(dir.path()).unwrap();
    let clip = new_clip(None, "car-1");
    let mut upload = blobs.create_temp().await.unwrap();
    upload.write(b"video bytes").await.unwrap();
    let stored = upload
        .persist(&BlobKey::clip_file(clip.id, "video"))
        .await
        .unwrap();
    ctx.store
        .create_clip_job(&clip, json!({}), 3)
        .await
        .unwrap();
    stored.keep();

    // A writer that crashed after the rename, before its transaction: a directory, no row.
    let orphan = ClipId::new();
    blobs
        .put_sync(&BlobKey::clip_file(orphan, "video"), b"lost")
        .unwrap();
    // And one that crashed mid-upload.
    let mut half = blobs.create_temp().await.unwrap();
    half.write(b"half").await.unwrap();
    let half_path = half.path().to_owned();
    std::mem::forget(half); // a killed process runs no destructor

    let young = sweep_orphans(&ctx.store, &blobs, Duration::from_secs(3600))
        .await
        .unwrap();
    assert_eq!(
        young,
        SweepReport::default(),
        "fresh files may be uploads in flight"
    );
    let swept = sweep_orphans(&ctx.store, &blobs, Duration::ZERO)
        .await
        .unwrap();
    assert_eq!(
        swept,
        SweepReport {
            temp_files: 1,
            clip_dirs: 1
        }
    );
    assert!(!half_path.exists());
    assert!(!blobs.exists(&BlobKey::clip_dir(orphan)));
    assert_eq!(
        blobs
            .read_sync(&BlobKey::clip_file(clip.id, "video"))
            .unwrap(),
        b"video bytes"
    );
}

async fn local_enqueue_wakes_a_waiter_in_the_same_process(ctx: Ctx) {
    // The same store handle: clones share the in-process wake-up.
    assert_waiter_is_woken(ctx.queue("waiter"), &ctx, "the local enqueue").await;
}

async fn heartbeat_helper_reports_a_lost_lease(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    // A short real-time heartbeat period; the manual clock never lets the lease expire.
    let config = QueueConfig {
        lease: Duration::from_millis(150),
        ..QueueConfig::default()
    };
    let queue = Queue::new(ctx.store.clone(), "w1", config);
    let claimed = claim_kind(&queue, TaskKind::Prepare).await;
    let heartbeat = queue.start_heartbeat(&claimed.lease);
    tokio::time::sleep(Duration::from_millis(200)).await;
    assert!(!heartbeat.lost(), "heartbeats of a held lease succeed");
    queue.cancel_job(job).await.unwrap();
    let deadline = std::time::Instant::now() + Duration::from_secs(10);
    while !heartbeat.lost() && std::time::Instant::now() < deadline {
        tokio::time::sleep(Duration::from_millis(20)).await;
    }
    assert!(
        heartbeat.lost(),
        "the next heartbeat after the cancel reports the loss"
    );
}

// ---------------------------------------------------------------------------------------------
// Tenancy, keys, idempotency fingerprints, finalize races

/// A clip of `fleet` with one finished pair, so every kind of read has a row to hide.
async fn fleet_job_with_a_pair(ctx: &Ctx, fleet: &str) -> (ClipId, JobId) {
    let mut clip = new_clip(None, "car-1");
    clip.fleet = Some(fleet.to_owned());
    let created = ctx
        .store
        .create_clip_job(&clip, json!({}), 3)
        .await
        .unwrap();
    let queue = ctx.queue(&format!("w-{fleet}"));
    let prepare = claim_kind(&queue, TaskKind::Prepare).await;
    queue
        .complete(&prepare.lease, &prepared(1, 1))
        .await
        .unwrap();
    let pairs = claim_kind(&queue, TaskKind::Pairs).await;
    let completion = Completion {
        pair_results: results_for(created.job.id, &pairs.task.payload),
        ..Completion::default()
    };
    queue.complete(&pairs.lease, &completion).await.unwrap();
    // Finish the job, so the next fleet's worker claims its own prepare (oldest job first).
    let finalize = claim_kind(&queue, TaskKind::Finalize).await;
    queue
        .complete(&finalize.lease, &Completion::default())
        .await
        .unwrap();
    (created.clip.id, created.job.id)
}

async fn fleet_scope_hides_other_fleets_rows_everywhere(ctx: Ctx) {
    let (clip_a, job_a) = fleet_job_with_a_pair(&ctx, "fleet-a").await;
    let (_, job_b) = fleet_job_with_a_pair(&ctx, "fleet-b").await;
    let (a, b) = (
        Scope::Fleet("fleet-a".into()),
        Scope::Fleet("fleet-b".into()),
    );
    let store = &ctx.store;
    assert_eq!(
        store
            .get_job(&a, job_a)
            .await
            .unwrap()
            .unwrap()
            .fleet
            .as_deref(),
        Some("fleet-a"),
        "jobs carry their clip's fleet"
    );
    assert!(store.get_job(&b, job_a).await.unwrap().is_none());
    assert!(store.get_clip(&b, clip_a).await.unwrap().is_none());
    assert!(store.get_clip(&a, clip_a).await.unwrap().is_some());
    assert!(store.jobs_of_clip(&b, clip_a).await.unwrap().is_empty());
    assert!(store.list_tasks(&b, job_a).await.unwrap().is_empty());
    assert!(!store.list_tasks(&a, job_a).await.unwrap().is_empty());
    assert!(store.pair_results(&b, job_a).await.unwrap().is_empty());
    assert_eq!(store.pair_results(&a, job_a).await.unwrap().len(), 1);
    assert!(store.pair_result(&b, job_a, 0).await.unwrap().is_none());
    assert!(store.pair_poses(&b, job_a).await.unwrap().is_empty());
    let poses = store.pair_poses(&a, job_a).await.unwrap();
    let mut full = store.pair_results(&a, job_a).await.unwrap();
    full.iter_mut().for_each(|p| p.matches = None);
    assert_eq!(
        poses, full,
        "pair_poses is pair_results without the match lists"
    );
    assert!(store.pair_result(&a, job_a, 0).await.unwrap().is_some());
    let listed = |jobs: Vec<dashpose::domain::Job>| jobs.iter().map(|j| j.id).collect::<Vec<_>>();
    let filter = JobFilter::default();
    assert_eq!(
        listed(store.list_jobs(&a, &filter).await.unwrap()),
        vec![job_a]
    );
    assert_eq!(
        listed(store.list_jobs(&b, &filter).await.unwrap()),
        vec![job_b]
    );
    assert_eq!(store.list_jobs(&BO, &filter).await.unwrap().len(), 2);
    // Control: another fleet's job is "not found", exactly like an unknown id; its own fleet
    // gets the real answer (a succeeded job can be neither canceled nor retried).
    for result in [
        store.cancel_job(&b, job_a).await,
        store.retry_job(&b, job_a).await,
    ] {
        assert!(
            matches!(result, Err(StoreError::NotFound { .. })),
            "{result:?}"
        );
    }
    for result in [
        store.cancel_job(&a, job_a).await,
        store.retry_job(&a, job_a).await,
    ] {
        assert!(
            matches!(result, Err(StoreError::InvalidTransition { .. })),
            "{result:?}"
        );
    }
    assert_eq!(
        store.get_job(&BO, job_a).await.unwrap().unwrap().status,
        JobStatus::Succeeded
    );
}

async fn api_keys_are_stored_by_digest_and_revocable(ctx: Ctx) {
    let store = &ctx.store;
    let fleet = Scope::Fleet("fleet-a".into());
    let (key, token) = store.create_api_key(&fleet, Some("depot 4")).await.unwrap();
    let (office, office_token) = store.create_api_key(&BO, None).await.unwrap();
    assert_ne!(token, office_token);
    assert_eq!(store.api_key_for_token(&token).await.unwrap().unwrap(), key);
    assert_eq!(
        store
            .api_key_for_token(&office_token)
            .await
            .unwrap()
            .unwrap()
            .scope,
        BO
    );
    assert!(store.api_key_for_token("dpk_nope").await.unwrap().is_none());
    assert_eq!(
        store.list_api_keys().await.unwrap(),
        vec![key.clone(), office]
    );
    let revoked = store.revoke_api_key(key.id).await.unwrap();
    assert!(!revoked.is_active());
    assert_eq!(
        store
            .api_key_for_token(&token)
            .await
            .unwrap()
            .unwrap()
            .revoked_at,
        revoked.revoked_at
    );
    assert!(matches!(
        store.revoke_api_key(dashpose::domain::KeyId::new()).await,
        Err(StoreError::NotFound { .. })
    ));
}

async fn idempotency_key_with_different_content_is_refused(ctx: Ctx) {
    let store = &ctx.store;
    let mut first = new_clip(Some("k-1"), "car-1");
    first.request_sha256 = Some("aa".into());
    let a = store.create_clip_job(&first, json!({}), 3).await.unwrap();
    let mut same = new_clip(Some("k-1"), "car-1");
    same.request_sha256 = Some("aa".into());
    let b = store.create_clip_job(&same, json!({}), 3).await.unwrap();
    assert!(!b.created && b.job.id == a.job.id);
    let mut different = new_clip(Some("k-1"), "car-1");
    different.request_sha256 = Some("bb".into());
    match store.create_clip_job(&different, json!({}), 3).await {
        Err(StoreError::IdempotencyMismatch { key, clip }) => {
            assert_eq!((key.as_str(), clip), ("k-1", a.clip.id));
        }
        other => panic!("expected IdempotencyMismatch, got {other:?}"),
    }
    assert_eq!(
        store
            .list_jobs(&BO, &JobFilter::default())
            .await
            .unwrap()
            .len(),
        1
    );
}

/// A finalize whose lease expired and a second holder that finished it: the late first holder's
/// completion changes nothing, and completing again (same holder) changes nothing either.
async fn finalize_completed_twice_keeps_the_first_result(ctx: Ctx) {
    let job = create_job(&ctx, 3).await;
    let (w1, w2) = (ctx.queue("w1"), ctx.queue("w2"));
    let prepare = claim_kind(&w1, TaskKind::Prepare).await;
    w1.complete(&prepare.lease, &prepared(0, 0)).await.unwrap();
    let slow = claim_kind(&w1, TaskKind::Finalize).await;
    ctx.clock.advance(LEASE + Duration::from_secs(1));
    assert_eq!(w2.reap().await.unwrap().requeued, 1);
    let fast = claim_kind(&w2, TaskKind::Finalize).await;
    let result = |n: u32| Completion {
        trajectory: Some(json!([n])),
        metrics: Some(json!({"auc5": n})),
        ..Completion::default()
    };
    let first = w2.complete(&fast.lease, &result(1)).await.unwrap();
    assert!(matches!(
        first,
        CompleteOutcome::Completed {
            job_succeeded: true,
            ..
        }
    ));
    let finished = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(
        w1.complete(&slow.lease, &result(2)).await.unwrap(),
        CompleteOutcome::LeaseLost
    );
    assert_eq!(
        w2.complete(&fast.lease, &result(3)).await.unwrap(),
        CompleteOutcome::LeaseLost,
        "a done task cannot be completed again"
    );
    let after = ctx.store.get_job(&BO, job).await.unwrap().unwrap();
    assert_eq!(after, finished);
    assert_eq!(after.trajectory, Some(json!([1])));
    let finalizes = ctx.store.list_tasks(&BO, job).await.unwrap();
    assert_eq!(
        finalizes
            .iter()
            .filter(|t| t.kind == TaskKind::Finalize)
            .count(),
        1
    );
}
