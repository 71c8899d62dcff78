//! Deterministic crash points for the crash suite (`tests/it/crash.rs`). With
//! `DASHPOSE_CRASH_AT=NAME:N` in its environment, a process aborts (`std::process::abort`: no
//! unwinding, no destructors, no flushing — what `kill -9` leaves behind) the N-th time it passes
//! the point called NAME. Without the variable, a point costs one read of a `OnceLock`.
//!
//! Points (NAME): `{kind}:claimed` (a task was leased, nothing done yet), `prepare:frame` (a
//! frame's features were stored), `pairs:pair` (a pair was estimated), `{kind}:computed` (the
//! task's result is ready, not committed), `{kind}:committed` (the completion committed),
//! `blob:temp_written` (a blob's temp file is written, not yet renamed), `upload:persisted` (an
//! upload's files are in place, the clip row not yet committed); `{kind}` is `prepare`, `pairs`
//! or `finalize`. Depends on nothing.

use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

/// The environment variable naming the crash point.
pub const CRASH_ENV: &str = "DASHPOSE_CRASH_AT";

/// `(name, n)` parsed from [`CRASH_ENV`], once per process.
fn armed() -> Option<&'static (String, u64)> {
    static ARMED: OnceLock<Option<(String, u64)>> = OnceLock::new();
    ARMED
        .get_or_init(|| {
            let spec = std::env::var(CRASH_ENV).ok()?;
            let (name, n) = spec.rsplit_once(':')?;
            Some((name.to_string(), n.parse().ok()?))
        })
        .as_ref()
}

/// Passes the point `name`; aborts the process when it is the armed point's N-th pass.
pub fn point(name: &str) {
    static HITS: AtomicU64 = AtomicU64::new(0);
    if let Some((armed, at)) = armed() {
        if armed == name && HITS.fetch_add(1, Ordering::SeqCst) + 1 == *at {
            eprintln!("crash point {name}:{at}: aborting");
            std::process::abort();
        }
    }
}

/// [`point`] for a point named after a task kind: `{kind}:{what}`.
pub fn task_point(kind: impl std::fmt::Display, what: &str) {
    if armed().is_some() {
        point(&format!("{kind}:{what}"));
    }
}
