//! Task lifecycle on the store: enqueue, claim with a lease, heartbeat, complete, retry, reap.
