//! Plain data types shared by the pipeline, the store and the API (ids, clips, jobs, tasks, pair
//! results). No IO here and no dependency on sqlx or axum: the store maps its rows into these
//! types, the API maps these into its view types.
//!
//! Time is UTC unix milliseconds ([`UnixMillis`]) everywhere, identical on SQLite and Postgres.

use std::fmt;
use std::str::FromStr;

use serde::{Deserialize, Serialize};
use uuid::Uuid;

/// An id string that is not a UUID, or a UUID that is not a version-7 id of ours.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("`{value}` is not a valid {what} (expected a UUID)")]
pub struct ParseIdError {
    pub what: &'static str,
    pub value: String,
}

macro_rules! id_newtype {
    ($(#[$doc:meta])* $name:ident, $what:literal) => {
        $(#[$doc])*
        /// A UUID v7, so ids sort by creation time (the store pages and orders by them).
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
        #[serde(transparent)]
        pub struct $name(Uuid);

        impl $name {
            /// A fresh time-ordered id.
            pub fn new() -> Self {
                Self(Uuid::now_v7())
            }

            pub fn from_uuid(uuid: Uuid) -> Self {
                Self(uuid)
            }

            pub fn as_uuid(&self) -> Uuid {
                self.0
            }
        }

        impl Default for $name {
            fn default() -> Self {
                Self::new()
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                self.0.hyphenated().fmt(f)
            }
        }

        impl FromStr for $name {
            type Err = ParseIdError;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                Uuid::parse_str(s)
                    .map(Self)
                    .map_err(|_| ParseIdError { what: $what, value: s.to_owned() })
            }
        }
    };
}

id_newtype!(
    /// Identifies an uploaded clip; also names its blob directory.
    ClipId,
    "clip id"
);
id_newtype!(
    /// Identifies one processing run of a clip.
    JobId,
    "job id"
);
id_newtype!(
    /// Identifies one unit of queued work of a job.
    TaskId,
    "task id"
);
id_newtype!(
    /// Identifies an API key (never the secret token itself).
    KeyId,
    "key id"
);

id_newtype!(
    /// Identifies a resumable upload session (also names its bytes under `uploads/`).
    UploadId,
    "upload id"
);
id_newtype!(
    /// Identifies a registered webhook.
    WebhookId,
    "webhook id"
);

/// UTC instant as milliseconds since the unix epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct UnixMillis(pub i64);

impl UnixMillis {
    /// The current time from the system clock (saturating at the epoch for a clock set before it).
    pub fn now() -> Self {
        let since = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default();
        Self(i64::try_from(since.as_millis()).unwrap_or(i64::MAX))
    }

    pub fn plus(self, duration: std::time::Duration) -> Self {
        let ms = i64::try_from(duration.as_millis()).unwrap_or(i64::MAX);
        Self(self.0.saturating_add(ms))
    }
}

/// Error for a status/kind/state string that is none of the known values.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("unknown {what} `{value}` (expected one of: {expected})")]
pub struct ParseEnumError {
    pub what: &'static str,
    pub value: String,
    pub expected: &'static str,
}

macro_rules! string_enum {
    ($(#[$doc:meta])* $name:ident, $what:literal { $($(#[$vdoc:meta])* $variant:ident => $text:literal),+ $(,)? }) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
        #[serde(rename_all = "lowercase")]
        pub enum $name {
            $($(#[$vdoc])* $variant),+
        }

        impl $name {
            pub const ALL: &'static [$name] = &[$($name::$variant),+];
            pub const NAMES: &'static str = concat!($($text, " "),+);

            pub fn as_str(&self) -> &'static str {
                match self {
                    $($name::$variant => $text),+
                }
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(self.as_str())
            }
        }

        impl FromStr for $name {
            type Err = ParseEnumError;

            fn from_str(s: &str) -> Result<Self, Self::Err> {
                match s {
                    $($text => Ok($name::$variant),)+
                    _ => Err(ParseEnumError { what: $what, value: s.to_owned(), expected: Self::NAMES }),
                }
            }
        }
    };
}

string_enum!(
    /// Where a job stands. `succeeded`, `failed` and `canceled` are final until a retry.
    JobStatus, "job status" {
        Queued => "queued",
        Running => "running",
        Succeeded => "succeeded",
        Failed => "failed",
        Canceled => "canceled",
    }
);

impl JobStatus {
    /// A job in a final state has no open tasks.
    pub fn is_final(&self) -> bool {
        matches!(
            self,
            JobStatus::Succeeded | JobStatus::Failed | JobStatus::Canceled
        )
    }
}

string_enum!(
    /// What a task does. A job runs one `prepare`, then any number of `pairs` batches, then
    /// one `finalize`, which the store enqueues itself once every other task of the job is done.
    TaskKind, "task kind" {
        /// Decode the clip, extract features per frame, plan the pair batches.
        Prepare => "prepare",
        /// Estimate one batch of frame pairs.
        Pairs => "pairs",
        /// Chain the trajectory, compute metrics; its completion makes the job succeed.
        Finalize => "finalize",
    }
);

string_enum!(
    /// Where a task stands in the queue.
    TaskState, "task state" {
        /// Waiting to be claimed once `run_after` has passed.
        Queued => "queued",
        /// Held by one worker until `lease_expires_at`.
        Leased => "leased",
        Done => "done",
        /// Out of attempts, failed for good, or its job was failed or canceled.
        Failed => "failed",
    }
);

/// An uploaded clip. Its files live under the blob directory at `blob_path`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Clip {
    pub id: ClipId,
    /// The fleet whose key uploaded the clip; `None` for back-office uploads.
    pub fleet: Option<String>,
    pub vehicle_id: Option<String>,
    pub captured_at: Option<UnixMillis>,
    /// The validated upload metadata (intrinsics, sampling, pair policy), as the API stored it.
    pub metadata: serde_json::Value,
    /// Relative path of the clip's files inside the blob directory (see `crate::blobs`).
    pub blob_path: String,
    /// Known once the prepare task has decoded the clip.
    pub frame_count: Option<u32>,
    pub idempotency_key: Option<String>,
    pub created_at: UnixMillis,
}

/// Pairs finished so far out of the pairs planned by the prepare task (0/0 before it ran).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
pub struct JobProgress {
    pub done: u64,
    pub total: u64,
}

/// One processing run of a clip.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Job {
    pub id: JobId,
    pub clip_id: ClipId,
    /// The clip's fleet, copied onto the job so every scoped read filters one table.
    pub fleet: Option<String>,
    pub status: JobStatus,
    /// Kind of the task that ran last, `None` before any ran.
    pub stage: Option<TaskKind>,
    pub progress: JobProgress,
    /// Why the job failed (the last error of the task that used up its attempts), or why it
    /// was canceled.
    pub error: Option<String>,
    /// Stage timings, as the finalize task recorded them.
    pub timings: Option<serde_json::Value>,
    /// Accuracy metrics against ground truth, when the clip came with it.
    pub metrics: Option<serde_json::Value>,
    /// The chained per-frame trajectory, once finalized.
    pub trajectory: Option<serde_json::Value>,
    pub created_at: UnixMillis,
    pub started_at: Option<UnixMillis>,
    pub finished_at: Option<UnixMillis>,
    /// Changes whenever anything about the job changes (progress, status): what SSE polls.
    pub updated_at: UnixMillis,
}

/// One unit of queued work.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Task {
    pub id: TaskId,
    pub job_id: JobId,
    pub kind: TaskKind,
    pub payload: serde_json::Value,
    pub state: TaskState,
    /// Claims so far, the current one included (a claim counts even when the worker dies).
    pub attempts: u32,
    pub max_attempts: u32,
    pub locked_by: Option<String>,
    pub lease_expires_at: Option<UnixMillis>,
    pub last_error: Option<String>,
    pub run_after: UnixMillis,
    /// What the worker recorded on completion (stage milliseconds).
    pub timings: Option<serde_json::Value>,
    pub created_at: UnixMillis,
    pub finished_at: Option<UnixMillis>,
}

/// A task to enqueue (the store assigns the id and the queue state).
#[derive(Debug, Clone, PartialEq)]
pub struct NewTask {
    pub kind: TaskKind,
    pub payload: serde_json::Value,
}

/// The stored result of one frame pair of a job; stored exactly once per `(job_id, pair_index)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PairResult {
    pub job_id: JobId,
    /// Position of the pair in the job's pair list (0-based, as planned by prepare).
    pub pair_index: u32,
    pub frame_i: u32,
    pub frame_j: u32,
    /// The pair's pose, scores and timings, in the shape the pipeline produced.
    pub result: serde_json::Value,
    /// Keypoints, matches and inlier flags, when kept (served by `/jobs/{id}/matches`).
    pub matches: Option<serde_json::Value>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_round_trip_through_text_and_sort_by_creation() {
        let a = JobId::new();
        let b = JobId::new();
        assert!(a < b, "uuid v7 ids are time-ordered");
        assert_eq!(a.to_string().parse::<JobId>(), Ok(a));
        let err = "not-a-uuid".parse::<ClipId>().unwrap_err();
        assert_eq!(err.what, "clip id");
    }

    #[test]
    fn enums_round_trip_through_their_names() {
        for s in JobStatus::ALL {
            assert_eq!(s.as_str().parse::<JobStatus>(), Ok(*s));
            assert_eq!(serde_json::to_value(s).unwrap(), s.as_str());
        }
        for k in TaskKind::ALL {
            assert_eq!(k.as_str().parse::<TaskKind>(), Ok(*k));
        }
        for s in TaskState::ALL {
            assert_eq!(s.as_str().parse::<TaskState>(), Ok(*s));
        }
        assert!("paused".parse::<JobStatus>().is_err());
    }
}

pub mod spec;
pub mod tenancy;

pub use tenancy::{ApiKey, Scope};
