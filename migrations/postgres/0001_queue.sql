-- dashpose schema, Postgres flavour. Must stay equivalent to migrations/sqlite/0001_queue.sql:
-- same tables, columns, constraints and indexes; only the column types differ
-- (ids: UUID; JSON: JSONB; times: BIGINT unix milliseconds, UTC).

CREATE TABLE clips (
    id              UUID PRIMARY KEY NOT NULL,
    fleet           TEXT,
    vehicle_id      TEXT,
    captured_at     BIGINT,
    metadata        JSONB NOT NULL,
    blob_path       TEXT NOT NULL,
    frame_count     BIGINT,
    idempotency_key TEXT,
    created_at      BIGINT NOT NULL
);
-- A retried upload with the same key finds the first clip. NULL fleets compare equal here.
CREATE UNIQUE INDEX clips_idempotency ON clips (COALESCE(fleet, ''), idempotency_key)
    WHERE idempotency_key IS NOT NULL;
CREATE INDEX clips_vehicle ON clips (vehicle_id);

CREATE TABLE jobs (
    id             UUID PRIMARY KEY NOT NULL,
    clip_id        UUID NOT NULL REFERENCES clips (id),
    status         TEXT NOT NULL CHECK (status IN ('queued', 'running', 'succeeded', 'failed', 'canceled')),
    stage          TEXT CHECK (stage IN ('prepare', 'pairs', 'finalize')),
    progress_done  BIGINT NOT NULL DEFAULT 0,
    progress_total BIGINT NOT NULL DEFAULT 0,
    error          TEXT,
    timings        JSONB,
    metrics        JSONB,
    trajectory     JSONB,
    created_at     BIGINT NOT NULL,
    started_at     BIGINT,
    finished_at    BIGINT,
    updated_at     BIGINT NOT NULL
);
CREATE INDEX jobs_clip ON jobs (clip_id);
CREATE INDEX jobs_status ON jobs (status, id);

CREATE TABLE tasks (
    id               UUID PRIMARY KEY NOT NULL,
    job_id           UUID NOT NULL REFERENCES jobs (id),
    kind             TEXT NOT NULL CHECK (kind IN ('prepare', 'pairs', 'finalize')),
    payload          JSONB NOT NULL,
    state            TEXT NOT NULL CHECK (state IN ('queued', 'leased', 'done', 'failed')),
    attempts         BIGINT NOT NULL DEFAULT 0,
    max_attempts     BIGINT NOT NULL CHECK (max_attempts >= 1),
    locked_by        TEXT,
    lease_expires_at BIGINT,
    last_error       TEXT,
    run_after        BIGINT NOT NULL,
    timings          JSONB,
    created_at       BIGINT NOT NULL,
    finished_at      BIGINT
);
CREATE INDEX tasks_job ON tasks (job_id, kind, state);
-- What claim scans: oldest job first, then task order.
CREATE INDEX tasks_claimable ON tasks (job_id, id) WHERE state = 'queued';
-- What the reaper scans.
CREATE INDEX tasks_leased ON tasks (lease_expires_at) WHERE state = 'leased';
-- A job has at most one finalize task, however many last pair batches race to enqueue it.
CREATE UNIQUE INDEX tasks_one_finalize ON tasks (job_id) WHERE kind = 'finalize';

CREATE TABLE pair_results (
    job_id     UUID NOT NULL REFERENCES jobs (id),
    pair_index BIGINT NOT NULL,
    frame_i    BIGINT NOT NULL,
    frame_j    BIGINT NOT NULL,
    task_id    UUID NOT NULL REFERENCES tasks (id),
    result     JSONB NOT NULL,
    matches    JSONB,
    created_at BIGINT NOT NULL,
    -- A pair is stored exactly once, even when two workers race on it.
    PRIMARY KEY (job_id, pair_index)
);
