-- Datasets: one row per distinct content (content_hash), the full JSON record alongside the
-- columns that queries use.
CREATE TABLE datasets (
    id            TEXT PRIMARY KEY NOT NULL,
    name          TEXT NOT NULL,
    sha256        TEXT NOT NULL,
    content_hash  TEXT NOT NULL UNIQUE,
    size_bytes    INTEGER NOT NULL,
    transitions   INTEGER NOT NULL,
    episodes      INTEGER NOT NULL,
    record        TEXT NOT NULL,
    created_at    TEXT NOT NULL
);

-- API tokens: only the sha256 of the secret is stored.
CREATE TABLE tokens (
    id            TEXT PRIMARY KEY NOT NULL,
    name          TEXT NOT NULL,
    scopes        TEXT NOT NULL,
    secret_hash   TEXT NOT NULL UNIQUE,
    created_at    TEXT NOT NULL,
    revoked_at    TEXT
);
