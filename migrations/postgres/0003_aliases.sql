-- Policy aliases (`production`, …) and every move, for history and rollback.
CREATE TABLE aliases (
    name        TEXT PRIMARY KEY NOT NULL,
    policy_id   TEXT NOT NULL,
    updated_at  TEXT NOT NULL
);

CREATE TABLE alias_history (
    id          BIGSERIAL PRIMARY KEY,
    name        TEXT NOT NULL,
    policy_id   TEXT NOT NULL,
    previous    TEXT,
    at          TEXT NOT NULL
);
CREATE INDEX alias_history_name ON alias_history (name, id);
