//! Synchronous compute: features per frame, matching, pair estimation.
