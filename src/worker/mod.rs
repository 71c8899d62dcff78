//! Workers: the bridge between the async queue and synchronous compute. A pool runs N slots; each
//! slot is one async claim loop on tokio paired with one named compute thread that owns its
//! pipeline. A slot claims a task (lease), heartbeats it while the thread computes, then commits
//! the task's [`Completion`] (only the lease holder's counts) or reports the error, retryable or
//! not, so the queue decides between a retry and failing the job.
//!
//! ```text
//! slot: claim ─► gather input (store) ─► compute thread: prepare | pairs | finalize (catch_unwind)
//!         ▲           heartbeat every lease/3 ───────────────┘           │
//!         └──────────── complete(lease, completion) | fail(lease, error, retryable) ◄┘
//! ```
//!
//! Shutdown (SIGTERM/SIGINT in the commands, a token in tests): slots stop claiming at once; a
//! task in flight gets `shutdown_grace` to finish and commit, then is asked to stop between
//! frames/pairs and its lease is released without spending an attempt. A worker killed outright
//! loses only its leases, which the reaper (any worker runs it) hands to another worker.

pub mod compute;
pub mod tasks;

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{mpsc, Arc};
use std::time::Duration;

use tokio_util::sync::CancellationToken;
use tracing::Instrument;

pub use compute::{pipeline_factory, Compute, ComputeFactory};
use compute::{ComputeRequest, TaskInput};

use crate::blobs::{BlobError, Blobs};
use crate::domain::spec::{PairBatch, PlanError};
use crate::domain::{Scope, TaskKind};
use crate::pipeline::decode::{DecodeError, DecodeLimits};
use crate::pipeline::PipelineError;
use crate::queue::{worker_name, Claimed, CompleteOutcome, FailOutcome, Queue, QueueConfig};
use crate::store::{Store, StoreError};

/// Longest wait for work between claims when no wake-up comes (SQLite across processes has only
/// this; Postgres NOTIFY and local enqueues wake a slot at once).
pub const DEFAULT_POLL: Duration = Duration::from_millis(500);
/// After the grace period, how long a stopped task may take to notice before its lease is
/// released anyway (a frame's extraction is the longest step between checks).
pub const STOP_WAIT: Duration = Duration::from_secs(10);
/// Pause after a store error in the claim loop, so a database outage is not a busy loop.
pub const ERROR_BACKOFF: Duration = Duration::from_secs(1);

/// Why a task failed. [`TaskError::is_retryable`] decides whether the queue tries it again.
#[derive(Debug, thiserror::Error)]
pub enum TaskError {
    #[error("decoding the clip failed: {0}")]
    Decode(#[from] DecodeError),
    #[error("frame {frame}: {source}")]
    Frame { frame: usize, source: PipelineError },
    #[error("frame {frame} is {}x{}, but frame 0 is {}x{}; a clip's frames must share one size", size.0, size.1, first.0, first.1)]
    FrameSize {
        frame: usize,
        size: (u32, u32),
        first: (u32, u32),
    },
    #[error("the pipeline is unavailable: {0}")]
    PipelineUnavailable(String),
    #[error("{0}")]
    Plan(#[from] PlanError),
    #[error("ground truth: {0}")]
    GroundTruth(String),
    /// The sampling policy cannot run on this clip (distance sampling without GPS).
    #[error("{0}")]
    Sampling(String),
    #[error("blob store: {0}")]
    Blob(#[from] BlobError),
    #[error("file system: {0}")]
    Io(String),
    #[error("store: {0}")]
    Store(#[from] StoreError),
    #[error("bad task data: {0}")]
    BadPayload(String),
    #[error("the compute thread panicked: {0}")]
    Panic(String),
    #[error("the compute thread is gone")]
    ComputeGone,
    /// The lease was lost or the worker is shutting down: neither complete nor fail.
    #[error("interrupted")]
    Interrupted,
}

impl TaskError {
    pub fn is_retryable(&self) -> bool {
        match self {
            TaskError::Decode(e) => e.is_retryable(),
            TaskError::Frame { source, .. } => source.is_retryable(),
            TaskError::Blob(e) => e.is_retryable(),
            TaskError::Store(e) => e.is_retryable(),
            TaskError::Io(_) | TaskError::ComputeGone | TaskError::Interrupted => true,
            TaskError::FrameSize { .. }
            | TaskError::PipelineUnavailable(_)
            | TaskError::Plan(_)
            | TaskError::GroundTruth(_)
            | TaskError::Sampling(_)
            | TaskError::BadPayload(_)
            | TaskError::Panic(_) => false,
        }
    }
}

/// How a pool runs.
#[derive(Clone)]
pub struct WorkerConfig {
    /// Slots (compute threads).
    pub threads: usize,
    pub queue: QueueConfig,
    pub decode: DecodeLimits,
    pub poll: Duration,
    pub shutdown_grace: Duration,
    /// Prefix of worker names in leases (`dashpose-serve`, `dashpose-worker`).
    pub name: String,
}

impl Default for WorkerConfig {
    fn default() -> Self {
        Self {
            threads: 1,
            queue: QueueConfig::default(),
            decode: DecodeLimits::default(),
            poll: DEFAULT_POLL,
            shutdown_grace: Duration::from_secs(30),
            name: "dashpose".into(),
        }
    }
}

/// A running pool of slots.
pub struct WorkerPool {
    shutdown: CancellationToken,
    slots: Vec<tokio::task::JoinHandle<()>>,
}

impl WorkerPool {
    /// Starts `config.threads` slots on the current tokio runtime.
    pub fn spawn(
        store: Store,
        blobs: Blobs,
        config: WorkerConfig,
        factory: ComputeFactory,
    ) -> std::io::Result<WorkerPool> {
        let shutdown = CancellationToken::new();
        let mut slots = Vec::with_capacity(config.threads);
        for i in 0..config.threads {
            let name = worker_name(&format!("{}-{i}", config.name));
            let thread = spawn_compute(&config, i, &factory, &blobs)?;
            let slot = Slot {
                queue: Queue::new(store.clone(), name, config.queue.clone()),
                compute: thread,
                config: config.clone(),
                shutdown: shutdown.clone(),
            };
            slots.push(tokio::spawn(slot.run()));
        }
        Ok(WorkerPool { shutdown, slots })
    }

    /// Stops claiming and winds down (see the module docs); returns when every slot has ended.
    pub async fn shutdown(self) {
        self.shutdown.cancel();
        self.join().await;
    }

    /// The token that stops the pool (cancel it from a signal handler).
    pub fn shutdown_token(&self) -> CancellationToken {
        self.shutdown.clone()
    }

    /// Waits for every slot to end (after the token was cancelled).
    pub async fn join(self) {
        for slot in self.slots {
            let _ = slot.await;
        }
    }
}

fn spawn_compute(
    config: &WorkerConfig,
    i: usize,
    factory: &ComputeFactory,
    blobs: &Blobs,
) -> std::io::Result<mpsc::Sender<ComputeRequest>> {
    compute::spawn_compute_thread(
        format!("{}-compute-{i}", config.name),
        Arc::clone(factory),
        blobs.clone(),
        config.decode.clone(),
    )
}

struct Slot {
    queue: Queue,
    compute: mpsc::Sender<ComputeRequest>,
    config: WorkerConfig,
    shutdown: CancellationToken,
}

impl Slot {
    async fn run(self) {
        while !self.shutdown.is_cancelled() {
            if let Err(error) = self.queue.reap_if_due().await {
                tracing::warn!(%error, "reaper failed");
            }
            let store = self.queue.store().clone();
            let notified = store.work_notified();
            match self.queue.claim().await {
                Ok(Some(claimed)) => self.run_task(claimed).await,
                Ok(None) => {
                    tokio::select! {
                        _ = tokio::time::timeout(self.config.poll, notified) => {}
                        _ = self.shutdown.cancelled() => {}
                    }
                }
                Err(error) => {
                    tracing::warn!(%error, "claim failed");
                    tokio::select! {
                        _ = tokio::time::sleep(ERROR_BACKOFF) => {}
                        _ = self.shutdown.cancelled() => {}
                    }
                }
            }
        }
        tracing::debug!(worker = self.queue.worker(), "slot stopped");
    }

    /// Reads from the store what the task's kind needs (workers serve every fleet).
    async fn gather(&self, claimed: &Claimed) -> Result<TaskInput, TaskError> {
        let store = self.queue.store();
        let job_id = claimed.lease.job_id;
        let job = store
            .get_job(&Scope::BackOffice, job_id)
            .await?
            .ok_or_else(|| TaskError::BadPayload(format!("job {job_id} is gone")))?;
        let clip = store
            .get_clip(&Scope::BackOffice, job.clip_id)
            .await?
            .ok_or_else(|| TaskError::BadPayload(format!("clip {} is gone", job.clip_id)))?;
        Ok(match claimed.task.kind {
            TaskKind::Prepare => TaskInput::Prepare {
                job: job_id,
                clip: Box::new(clip),
            },
            TaskKind::Pairs => {
                let batch: PairBatch = serde_json::from_value(claimed.task.payload.clone())
                    .map_err(|e| TaskError::BadPayload(format!("pairs payload: {e}")))?;
                TaskInput::Pairs { job: job_id, batch }
            }
            TaskKind::Finalize => TaskInput::Finalize(Box::new(tasks::FinalizeInput {
                clip,
                results: store.pair_poses(&Scope::BackOffice, job_id).await?,
                tasks: store.list_tasks(&Scope::BackOffice, job_id).await?,
            })),
        })
    }

    async fn run_task(&self, claimed: Claimed) {
        let lease = &claimed.lease;
        let span = tracing::info_span!("task", task = %lease.task_id, job = %lease.job_id, kind = %lease.kind, attempt = lease.attempt);
        self.run_task_in_span(&claimed).instrument(span).await
    }

    async fn run_task_in_span(&self, claimed: &Claimed) {
        let lease = claimed.lease.clone();
        crate::failpoint::task_point(lease.kind, "claimed");
        let heartbeat = self.queue.start_heartbeat(&lease);
        let shutdown_flag = Arc::new(AtomicBool::new(false));
        let result = match self.gather(claimed).await {
            Err(e) => Err(e),
            Ok(input) => {
                self.compute(input, heartbeat.lost_flag(), Arc::clone(&shutdown_flag))
                    .await
            }
        };
        drop(heartbeat);
        if result.is_ok() {
            crate::failpoint::task_point(lease.kind, "computed");
        }
        let outcome = match result {
            Ok(completion) => match self.queue.complete(&lease, &completion).await {
                Ok(CompleteOutcome::LeaseLost) => Ok("lease lost; completion discarded"),
                Ok(CompleteOutcome::Completed {
                    job_succeeded: true,
                    ..
                }) => Ok("job succeeded"),
                Ok(CompleteOutcome::Completed { .. }) => Ok("completed"),
                Err(e) => Err(e),
            },
            Err(TaskError::Interrupted) => match self.queue.release(&lease).await {
                Ok(true) => Ok("released"),
                Ok(false) => Ok("lease already lost"),
                Err(e) => Err(e),
            },
            Err(error) => {
                let retryable = error.is_retryable();
                tracing::warn!(%error, retryable, "task failed");
                match self.queue.fail(&lease, &error.to_string(), retryable).await {
                    Ok(FailOutcome::Requeued { .. }) => Ok("requeued"),
                    Ok(FailOutcome::JobFailed) => Ok("job failed"),
                    Ok(FailOutcome::LeaseLost) => Ok("lease lost"),
                    Err(e) => Err(e),
                }
            }
        };
        if matches!(outcome, Ok("completed" | "job succeeded")) {
            crate::failpoint::task_point(lease.kind, "committed");
        }
        match outcome {
            Ok(what) => tracing::info!(outcome = what, "task done"),
            // The lease will expire and the reaper requeues the task.
            Err(error) => tracing::warn!(%error, "cannot record the task outcome"),
        }
    }

    /// Hands the input to the compute thread and waits, honouring shutdown.
    async fn compute(
        &self,
        input: TaskInput,
        lease_lost: Arc<AtomicBool>,
        shutdown_flag: Arc<AtomicBool>,
    ) -> Result<crate::store::Completion, TaskError> {
        let (reply, mut answer) = tokio::sync::oneshot::channel();
        let request = ComputeRequest {
            input,
            lease_lost,
            shutdown: Arc::clone(&shutdown_flag),
            reply,
        };
        self.compute
            .send(request)
            .map_err(|_| TaskError::ComputeGone)?;
        tokio::select! {
            r = &mut answer => return r.unwrap_or(Err(TaskError::ComputeGone)),
            _ = self.shutdown.cancelled() => {}
        }
        if let Ok(r) = tokio::time::timeout(self.config.shutdown_grace, &mut answer).await {
            return r.unwrap_or(Err(TaskError::ComputeGone));
        }
        shutdown_flag.store(true, Ordering::SeqCst);
        match tokio::time::timeout(STOP_WAIT, &mut answer).await {
            Ok(r) => r.unwrap_or(Err(TaskError::ComputeGone)),
            Err(_) => Err(TaskError::Interrupted),
        }
    }
}
