CREATE TABLE datasets (
    id            TEXT PRIMARY KEY NOT NULL,
    name          TEXT NOT NULL,
    sha256        TEXT NOT NULL,
    content_hash  TEXT NOT NULL UNIQUE,
    size_bytes    BIGINT NOT NULL,
    transitions   BIGINT NOT NULL,
    episodes      BIGINT NOT NULL,
    record        TEXT NOT NULL,
    created_at    TEXT NOT NULL
);

CREATE TABLE tokens (
    id            TEXT PRIMARY KEY NOT NULL,
    name          TEXT NOT NULL,
    scopes        TEXT NOT NULL,
    secret_hash   TEXT NOT NULL UNIQUE,
    created_at    TEXT NOT NULL,
    revoked_at    TEXT
);
