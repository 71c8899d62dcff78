//! Encoded `GET /jobs/{id}/poses` bodies of succeeded jobs. A succeeded job never changes again
//! (retry needs a failed or canceled job, cancel a queued or running one, and only leased tasks
//! write results), so its answer can be kept and sent as stored bytes. The scope check is not
//! cached: handlers load the job with the caller's scope first and only then look here.
//! Bounded by total bytes; the oldest entries go first.

use std::collections::{HashMap, VecDeque};
use std::sync::Mutex;

use axum::body::Bytes;

use crate::domain::JobId;

/// Most bytes of bodies kept in one process.
pub const MAX_CACHE_BYTES: usize = 64 << 20;
/// Larger bodies (jobs with tens of thousands of pairs) are not kept.
pub const MAX_CACHED_BODY_BYTES: usize = 8 << 20;

#[derive(Debug, Default)]
struct Entries {
    bodies: HashMap<JobId, Bytes>,
    /// Insertion order, for eviction.
    order: VecDeque<JobId>,
    bytes: usize,
}

/// Job id → encoded body, shared by every request of one process.
#[derive(Debug, Default)]
pub struct BodyCache {
    entries: Mutex<Entries>,
}

impl BodyCache {
    pub fn get(&self, job: JobId) -> Option<Bytes> {
        let entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        entries.bodies.get(&job).cloned()
    }

    /// Keeps `body` for `job` (the caller has checked the job is final for good).
    pub fn insert(&self, job: JobId, body: Bytes) {
        if body.len() > MAX_CACHED_BODY_BYTES {
            return;
        }
        let mut entries = self.entries.lock().unwrap_or_else(|p| p.into_inner());
        if entries.bodies.contains_key(&job) {
            return;
        }
        while entries.bytes + body.len() > MAX_CACHE_BYTES {
            let Some(oldest) = entries.order.pop_front() else {
                break;
            };
            if let Some(evicted) = entries.bodies.remove(&oldest) {
                entries.bytes -= evicted.len();
            }
        }
        entries.bytes += body.len();
        entries.order.push_back(job);
        entries.bodies.insert(job, body);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn oldest_bodies_are_evicted_past_the_byte_bound() {
        let cache = BodyCache::default();
        let body = Bytes::from(vec![0u8; MAX_CACHED_BODY_BYTES]);
        let fit = MAX_CACHE_BYTES / MAX_CACHED_BODY_BYTES;
        let jobs: Vec<JobId> = (0..=fit).map(|_| JobId::new()).collect();
        for &job in &jobs {
            cache.insert(job, body.clone());
        }
        assert!(
            cache.get(jobs[0]).is_none(),
            "the oldest went to stay under the bound"
        );
        assert!(jobs[1..].iter().all(|&j| cache.get(j).is_some()));
        let huge = JobId::new();
        cache.insert(huge, Bytes::from(vec![0u8; MAX_CACHED_BODY_BYTES + 1]));
        assert!(cache.get(huge).is_none(), "an oversized body is not kept");
        assert!(cache.get(jobs[1]).is_some(), "and evicts nothing");
    }
}
