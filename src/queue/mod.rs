//! Task lifecycle on the store: claim with a lease, heartbeat, complete, fail with retry policy,
//! release on shutdown, reap expired leases, cancel and retry jobs. The SQL and its invariants
//! live in `crate::store`; this module owns the policy around them (lease length, heartbeat
//! period, attempt cap, backoff, what counts as retryable) and the heartbeat helper workers run
//! beside each task, and the orphan sweep of the blob directory. Depends on `store`, `blobs` and
//! `domain` only.
//!
//! A worker's loop, in short:
//! ```text
//! loop { queue.reap_if_due(); claimed = queue.claim_or_wait(poll) ─► heartbeat = queue.heartbeat(&lease)
//!        compute ─► queue.complete(&lease, completion) | queue.fail(&lease, error, retryable) }
//! ```
//! A worker killed at any instant loses only its lease: the reaper requeues the task with the
//! attempt counted, and another worker redoes it; its stale completion, if it ever comes, is
//! refused.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::Mutex;

use crate::blobs::{BlobError, BlobKey, Blobs};
use crate::domain::{JobId, UnixMillis};
pub use crate::store::{
    Claimed, CompleteOutcome, Completion, FailOutcome, Lease, ReapOutcome, Store, StoreError,
};

/// How long a claim holds a task without a heartbeat.
pub const DEFAULT_LEASE: Duration = Duration::from_secs(30);
/// Heartbeats per lease period: three means two may be lost before the lease expires.
pub const HEARTBEATS_PER_LEASE: u32 = 3;
/// Attempts of a task before its job fails (a claim counts, even when the worker dies).
pub const DEFAULT_MAX_ATTEMPTS: u32 = 3;
/// Backoff before the second attempt; doubles per attempt up to [`MAX_BACKOFF`].
pub const BASE_BACKOFF: Duration = Duration::from_secs(1);
pub const MAX_BACKOFF: Duration = Duration::from_secs(60);
/// How often a worker runs the reaper (any worker may; the SQL re-checks each lease).
pub const DEFAULT_REAP_EVERY: Duration = Duration::from_secs(5);

/// Queue policy.
#[derive(Debug, Clone)]
pub struct QueueConfig {
    pub lease: Duration,
    pub max_attempts: u32,
    pub base_backoff: Duration,
    pub max_backoff: Duration,
    pub reap_every: Duration,
}

impl Default for QueueConfig {
    fn default() -> Self {
        Self {
            lease: DEFAULT_LEASE,
            max_attempts: DEFAULT_MAX_ATTEMPTS,
            base_backoff: BASE_BACKOFF,
            max_backoff: MAX_BACKOFF,
            reap_every: DEFAULT_REAP_EVERY,
        }
    }
}

impl QueueConfig {
    pub fn heartbeat_every(&self) -> Duration {
        self.lease / HEARTBEATS_PER_LEASE
    }

    /// Delay before attempt `attempt + 1` after attempt `attempt` failed: base · 2^(attempt-1),
    /// capped.
    pub fn backoff(&self, attempt: u32) -> Duration {
        let doublings = attempt.saturating_sub(1).min(16);
        self.base_backoff
            .saturating_mul(1 << doublings)
            .min(self.max_backoff)
    }
}

/// One worker's handle on the queue: the store, its worker name and the policy.
#[derive(Debug, Clone)]
pub struct Queue {
    store: Store,
    worker: String,
    config: QueueConfig,
    last_reap: Arc<Mutex<Option<UnixMillis>>>,
}

/// A unique worker name: host, process id and a random suffix, so a restarted process on the
/// same host never inherits the leases of the one before it.
pub fn worker_name(prefix: &str) -> String {
    let host = std::env::var("HOSTNAME").unwrap_or_else(|_| "host".to_owned());
    let suffix = uuid::Uuid::new_v4().simple().to_string();
    format!("{prefix}@{host}:{}:{}", std::process::id(), &suffix[..8])
}

impl Queue {
    pub fn new(store: Store, worker: impl Into<String>, config: QueueConfig) -> Self {
        Self {
            store,
            worker: worker.into(),
            config,
            last_reap: Arc::new(Mutex::new(None)),
        }
    }

    pub fn store(&self) -> &Store {
        &self.store
    }

    pub fn worker(&self) -> &str {
        &self.worker
    }

    pub fn config(&self) -> &QueueConfig {
        &self.config
    }

    /// Leases the next claimable task, if any.
    pub async fn claim(&self) -> Result<Option<Claimed>, StoreError> {
        self.store.claim(&self.worker, self.config.lease).await
    }

    /// Claims a task, or waits up to `timeout` for a wake-up and tries once more.
    pub async fn claim_or_wait(&self, timeout: Duration) -> Result<Option<Claimed>, StoreError> {
        let notified = self.store.work_notified();
        if let Some(claimed) = self.claim().await? {
            return Ok(Some(claimed));
        }
        let _ = tokio::time::timeout(timeout, notified).await;
        self.claim().await
    }

    /// Extends the lease by one lease period. `false`: the lease is lost, abandon the task.
    pub async fn heartbeat(&self, lease: &Lease) -> Result<bool, StoreError> {
        self.store.heartbeat(lease, self.config.lease).await
    }

    /// Completes the task with everything it produced, atomically; see [`Completion`].
    pub async fn complete(
        &self,
        lease: &Lease,
        completion: &Completion,
    ) -> Result<CompleteOutcome, StoreError> {
        self.store.complete(lease, completion).await
    }

    /// Reports a failed attempt. Retryable errors go back to the queue after the backoff while
    /// attempts remain; anything else fails the job with `error`.
    pub async fn fail(
        &self,
        lease: &Lease,
        error: &str,
        retryable: bool,
    ) -> Result<FailOutcome, StoreError> {
        let retry_at = retryable.then(|| self.store.now().plus(self.config.backoff(lease.attempt)));
        self.store.fail(lease, error, retry_at).await
    }

    /// Gives the task back without spending the attempt (shutdown before the work finished).
    pub async fn release(&self, lease: &Lease) -> Result<bool, StoreError> {
        self.store.release(lease).await
    }

    /// Runs the reaper now.
    pub async fn reap(&self) -> Result<ReapOutcome, StoreError> {
        self.store.reap_expired().await
    }

    /// Runs the reaper when `reap_every` has passed since this handle last ran it.
    pub async fn reap_if_due(&self) -> Result<ReapOutcome, StoreError> {
        let mut last = self.last_reap.lock().await;
        let now = self.store.now();
        if last.is_some_and(|t| now < t.plus(self.config.reap_every)) {
            return Ok(ReapOutcome::default());
        }
        *last = Some(now);
        drop(last);
        self.reap().await
    }

    /// Cancels a job of any fleet (the queue serves every fleet; the API scopes its own calls).
    pub async fn cancel_job(&self, job: JobId) -> Result<crate::domain::Job, StoreError> {
        self.store
            .cancel_job(&crate::domain::Scope::BackOffice, job)
            .await
    }

    /// Retries a job of any fleet.
    pub async fn retry_job(&self, job: JobId) -> Result<crate::domain::Job, StoreError> {
        self.store
            .retry_job(&crate::domain::Scope::BackOffice, job)
            .await
    }

    /// Starts heartbeating `lease` every `heartbeat_every` on the async runtime until the
    /// returned guard is dropped. The guard reports a lost lease (the task was reaped, canceled
    /// or its job failed); the worker then stops and does not complete.
    pub fn start_heartbeat(&self, lease: &Lease) -> Heartbeat {
        let lost = Arc::new(AtomicBool::new(false));
        let queue = self.clone();
        let lease = lease.clone();
        let flag = Arc::clone(&lost);
        let task = tokio::spawn(async move {
            let mut tick = tokio::time::interval(queue.config.heartbeat_every());
            tick.set_missed_tick_behavior(tokio::time::MissedTickBehavior::Delay);
            tick.tick().await; // the claim itself just set the lease
            loop {
                tick.tick().await;
                match queue.heartbeat(&lease).await {
                    Ok(true) => {}
                    Ok(false) => {
                        flag.store(true, Ordering::SeqCst);
                        return;
                    }
                    // A failed heartbeat is not a lost lease: the next one may get through
                    // before the lease runs out.
                    Err(error) => tracing::warn!(%error, task = %lease.task_id, "heartbeat failed"),
                }
            }
        });
        Heartbeat { lost, task }
    }
}

/// A running heartbeat; stops when dropped.
#[derive(Debug)]
pub struct Heartbeat {
    lost: Arc<AtomicBool>,
    task: tokio::task::JoinHandle<()>,
}

impl Heartbeat {
    /// The lease was lost: stop working on the task.
    pub fn lost(&self) -> bool {
        self.lost.load(Ordering::SeqCst)
    }

    /// Shared flag for compute threads to poll between pairs.
    pub fn lost_flag(&self) -> Arc<AtomicBool> {
        Arc::clone(&self.lost)
    }
}

impl Drop for Heartbeat {
    fn drop(&mut self) {
        self.task.abort();
    }
}

/// Failure of the orphan sweep.
#[derive(Debug, thiserror::Error)]
pub enum SweepError {
    #[error(transparent)]
    Store(#[from] StoreError),
    #[error(transparent)]
    Blob(#[from] BlobError),
}

/// What [`sweep_orphans`] deleted.
#[derive(Debug, Default, Clone, Copy, PartialEq, Eq)]
pub struct SweepReport {
    pub temp_files: u64,
    pub clip_dirs: u64,
}

/// Deletes temp files and clip directories older than `min_age` that no clip row references:
/// uploads whose writer crashed between the rename and the commit.
pub async fn sweep_orphans(
    store: &Store,
    blobs: &Blobs,
    min_age: Duration,
) -> Result<SweepReport, SweepError> {
    let found = {
        let blobs = blobs.clone();
        tokio::task::spawn_blocking(move || blobs.orphan_candidates(min_age))
            .await
            .map_err(|e| BlobError::Io {
                action: "list",
                path: PathBuf::new(),
                source: std::io::Error::other(e),
            })??
    };
    let mut report = SweepReport::default();
    for path in &found.temp_files {
        blobs.remove_temp_file(path)?;
        report.temp_files += 1;
    }
    for clip in found.clip_dirs {
        if !store.clip_exists(clip).await? {
            blobs.remove(&BlobKey::clip_dir(clip)).await?;
            report.clip_dirs += 1;
        }
    }
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backoff_doubles_from_the_base_and_is_capped() {
        let config = QueueConfig::default();
        assert_eq!(config.backoff(1), BASE_BACKOFF);
        assert_eq!(config.backoff(2), BASE_BACKOFF * 2);
        assert_eq!(config.backoff(3), BASE_BACKOFF * 4);
        assert_eq!(config.backoff(40), MAX_BACKOFF);
        assert!(config.heartbeat_every() < config.lease);
    }
}
