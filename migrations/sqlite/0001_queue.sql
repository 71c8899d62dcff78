-- dashpose schema, SQLite flavour. Must stay equivalent to migrations/postgres/0001_queue.sql:
-- same tables, columns, constraints and indexes; only the column types differ
-- (ids: 16-byte BLOB uuids; JSON: TEXT; times: INTEGER unix milliseconds, UTC).

CREATE TABLE clips (
    id              BLOB PRIMARY KEY NOT NULL,
    fleet           TEXT,
    vehicle_id      TEXT,
    captured_at     INTEGER,
    metadata        TEXT NOT NULL,
    blob_path       TEXT NOT NULL,
    frame_count     INTEGER,
    idempotency_key TEXT,
    created_at      INTEGER NOT NULL
);
-- A retried upload with the same key finds the first clip. NULL fleets compare equal here.
CREATE UNIQUE INDEX clips_idempotency ON clips (COALESCE(fleet, ''), idempotency_key)
    WHERE idempotency_key IS NOT NULL;
CREATE INDEX clips_vehicle ON clips (vehicle_id);

CREATE TABLE jobs (
    id             BLOB PRIMARY KEY NOT NULL,
    clip_id        BLOB NOT NULL REFERENCES clips (id),
    status         TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    stage          TEXT CHECK (stage IN ('prepare', 'pairs', 'finalize')),
    progress_done  INTEGER NOT NULL DEFAULT 0,
    progress_total INTEGER NOT NULL DEFAULT 0,
    error          TEXT,
    timings        TEXT,
    metrics        TEXT,
    trajectory     TEXT,
    created_at     INTEGER NOT NULL,
    started_at     INTEGER,
    finished_at    INTEGER,
    updated_at     INTEGER NOT NULL
);
CREATE INDEX jobs_clip ON jobs (clip_id);
CREATE INDEX jobs_status ON jobs (status, id);

CREATE TABLE tasks (
    id               BLOB PRIMARY KEY NOT NULL,
    job_id           BLOB NOT NULL REFERENCES jobs (id),
    kind             TEXT NOT NULL CHECK (kind IN ('prepare', 'pairs', 'finalize')),
    payload          TEXT NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'leased', 'done', 'failed')),
    attempts         INTEGER NOT NULL DEFAULT 0,
    max_attempts     INTEGER NOT NULL CHECK (max_attempts >= 1),
    locked_by        TEXT,
    lease_expires_at INTEGER,
    last_error       TEXT,
    run_after        INTEGER NOT NULL,
    timings          TEXT,
    created_at       INTEGER NOT NULL,
    finished_at      INTEGER
);
CREATE INDEX tasks_job ON tasks (job_id, kind, state);
-- What claim scans: oldest job first, then task order.
CREATE INDEX tasks_claimable ON tasks (job_id, id) WHERE state = 'queued';
-- What the reaper scans.
CREATE INDEX tasks_leased ON tasks (lease_expires_at) WHERE state = 'leased';
-- A job has at most one finalize task, however many last pair batches race to enqueue it.
CREATE UNIQUE INDEX tasks_one_finalize ON tasks (job_id) WHERE kind = 'finalize';

CREATE TABLE pair_results (
    job_id     BLOB NOT NULL REFERENCES jobs (id),
    pair_index INTEGER NOT NULL,
    frame_i    INTEGER NOT NULL,
    frame_j    INTEGER NOT NULL,
    task_id    BLOB NOT NULL REFERENCES tasks (id),
    result     TEXT NOT NULL,
    matches    TEXT,
    created_at INTEGER NOT NULL,
    -- A pair is stored exactly once, even when two workers race on it.
    PRIMARY KEY (job_id, pair_index)
);
