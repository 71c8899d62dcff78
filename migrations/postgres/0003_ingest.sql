-- Fleet ingestion, Postgres flavour. Must stay equivalent to migrations/sqlite/0003_ingest.sql
-- up to column types.

-- Resumable uploads: one row per session. The bytes live in the data directory under
-- uploads/{id}; `received` is the last acknowledged byte (everything before it is fsynced).
-- A chunk writer holds `writer` until `writer_until`, so two chunks never interleave, across
-- API processes too. `state`: open → committed (clip_id set) | failed (checksum) | expired.
CREATE TABLE upload_sessions (
    id           UUID PRIMARY KEY NOT NULL,
    fleet        TEXT,
    part         TEXT NOT NULL CHECK (part IN ('video', 'frames')),
    size         BIGINT NOT NULL,
    sha256       TEXT NOT NULL,
    metadata     JSONB NOT NULL,
    received     BIGINT NOT NULL DEFAULT 0,
    state        TEXT NOT NULL CHECK (state IN ('open', 'committed', 'failed', 'expired')),
    writer       TEXT,
    writer_until BIGINT,
    clip_id      UUID,
    job_id       UUID,
    error        TEXT,
    created_at   BIGINT NOT NULL,
    updated_at   BIGINT NOT NULL,
    expires_at   BIGINT NOT NULL
);
CREATE INDEX upload_sessions_expiry ON upload_sessions (state, expires_at);

-- Camera profiles per device (dashcam unit), per fleet ('' = the back office's own devices).
CREATE TABLE device_cameras (
    fleet      TEXT NOT NULL,
    device_id  TEXT NOT NULL,
    camera     JSONB NOT NULL,
    updated_at BIGINT NOT NULL,
    PRIMARY KEY (fleet, device_id)
);

-- Webhooks: per job (job_id set) or per fleet (job_id NULL). The secret signs deliveries
-- (HMAC-SHA256); it is stored because the server must sign with it.
CREATE TABLE webhooks (
    id         UUID PRIMARY KEY NOT NULL,
    fleet      TEXT,
    job_id     UUID,
    url        TEXT NOT NULL,
    secret     TEXT NOT NULL,
    created_at BIGINT NOT NULL
);
CREATE INDEX webhooks_fleet ON webhooks (fleet, job_id);

-- The delivery log: one row per (webhook, job event); attempts are retried with back-off until
-- delivered or out of attempts.
CREATE TABLE webhook_deliveries (
    id           UUID PRIMARY KEY NOT NULL,
    webhook_id   UUID NOT NULL REFERENCES webhooks (id),
    fleet        TEXT,
    job_id       UUID NOT NULL,
    event        TEXT NOT NULL,
    payload      JSONB NOT NULL,
    state        TEXT NOT NULL CHECK (state IN ('pending', 'delivered', 'failed')),
    attempts     BIGINT NOT NULL DEFAULT 0,
    next_at      BIGINT NOT NULL,
    last_status  BIGINT,
    last_error   TEXT,
    created_at   BIGINT NOT NULL,
    delivered_at BIGINT
);
CREATE UNIQUE INDEX webhook_deliveries_once ON webhook_deliveries (webhook_id, job_id, event);
CREATE INDEX webhook_deliveries_due ON webhook_deliveries (state, next_at);
