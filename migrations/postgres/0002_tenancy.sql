-- Tenancy and idempotent uploads, Postgres flavour. Must stay equivalent to
-- migrations/sqlite/0002_tenancy.sql up to column types.

-- API keys: only the SHA-256 of the token is stored (see src/domain/tenancy.rs for why SHA-256).
-- A key is bound to exactly one fleet, or to the back-office role (no fleet).
CREATE TABLE api_keys (
    id           UUID PRIMARY KEY NOT NULL,
    token_sha256 TEXT NOT NULL UNIQUE,
    role         TEXT NOT NULL CHECK (role IN ('fleet', 'back_office')),
    fleet        TEXT,
    label        TEXT,
    created_at   BIGINT NOT NULL,
    revoked_at   BIGINT,
    CHECK ((role = 'fleet' AND fleet IS NOT NULL) OR (role = 'back_office' AND fleet IS NULL))
);

-- Every job carries its clip's fleet, so scoped reads of jobs and results filter one table.
ALTER TABLE jobs ADD COLUMN fleet TEXT;
UPDATE jobs SET fleet = (SELECT clips.fleet FROM clips WHERE clips.id = jobs.clip_id);
CREATE INDEX jobs_fleet ON jobs (fleet, id);
CREATE INDEX clips_fleet ON clips (fleet, id);

-- Fingerprint of an upload's parts: a retry with the same Idempotency-Key must carry the same.
ALTER TABLE clips ADD COLUMN request_sha256 TEXT;
