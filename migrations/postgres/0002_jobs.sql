-- Training/evaluation jobs: the queue lives here. Times used in lease arithmetic are unix
-- milliseconds (INTEGER); display times are RFC 3339 text.
CREATE TABLE jobs (
    id                TEXT PRIMARY KEY NOT NULL,
    algorithm         TEXT NOT NULL,
    dataset_id        TEXT,
    config            TEXT NOT NULL,
    seed              BIGINT NOT NULL,
    priority          BIGINT NOT NULL,
    max_attempts      BIGINT NOT NULL,
    attempts          BIGINT NOT NULL DEFAULT 0,
    idempotency_key   TEXT UNIQUE,
    state             TEXT NOT NULL,
    cancel_requested  BIGINT NOT NULL DEFAULT 0,
    lease_owner       TEXT,
    lease_expires_ms  BIGINT,
    not_before_ms     BIGINT NOT NULL DEFAULT 0,
    progress          TEXT,
    error             TEXT,
    result            TEXT,
    policy_id         TEXT,
    created_at        TEXT NOT NULL,
    started_at        TEXT,
    finished_at       TEXT,
    updated_ms        BIGINT NOT NULL
);
CREATE INDEX jobs_claim ON jobs (state, priority, id);
CREATE INDEX jobs_dataset ON jobs (dataset_id, state);

-- State changes and (downsampled) progress, for SSE and history.
CREATE TABLE job_events (
    id        BIGSERIAL PRIMARY KEY,
    job_id    TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    at        TEXT NOT NULL,
    kind      TEXT NOT NULL,
    data      TEXT NOT NULL
);
CREATE INDEX job_events_job ON job_events (job_id, id);

-- Scalar time series reported by trainers (downsampled).
CREATE TABLE job_metrics (
    job_id    TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    phase     TEXT NOT NULL,
    step      BIGINT NOT NULL,
    name      TEXT NOT NULL,
    value     DOUBLE PRECISION NOT NULL,
    at_ms     BIGINT NOT NULL
);
CREATE INDEX job_metrics_job ON job_metrics (job_id, name, step);

CREATE TABLE checkpoints (
    id          TEXT PRIMARY KEY NOT NULL,
    job_id      TEXT NOT NULL REFERENCES jobs(id) ON DELETE CASCADE,
    phase       TEXT NOT NULL,
    step        BIGINT NOT NULL,
    path        TEXT NOT NULL,
    sha256      TEXT NOT NULL,
    size_bytes  BIGINT NOT NULL,
    is_final    BIGINT NOT NULL DEFAULT 0,
    created_at  TEXT NOT NULL
);
CREATE INDEX checkpoints_job ON checkpoints (job_id, step);

-- Policy artifacts produced by finished jobs (or imported).
CREATE TABLE policies (
    id          TEXT PRIMARY KEY NOT NULL,
    job_id      TEXT,
    algorithm   TEXT NOT NULL,
    dataset_id  TEXT,
    manifest    TEXT NOT NULL,
    created_at  TEXT NOT NULL
);
