-- The REST API for programs: priorities that the solver and training queues honour, and
-- the Idempotency-Key records of POST /api/v1/datasets and /api/v1/sweeps.

-- Higher first; within a priority, oldest first. Changeable while the work runs.
ALTER TABLE datasets ADD COLUMN priority INTEGER NOT NULL DEFAULT 0;
ALTER TABLE sweeps ADD COLUMN priority INTEGER NOT NULL DEFAULT 0;
CREATE INDEX datasets_by_priority ON datasets (state, priority DESC, id);

-- One row per (route, key): the request it was first used with (its validated, canonical
-- JSON) and what that created. Kept forever: rows are tiny and a retry may come late.
CREATE TABLE idempotency_keys (
    scope       TEXT    NOT NULL CHECK (scope IN ('datasets', 'sweeps')),
    key         TEXT    NOT NULL,
    request     TEXT    NOT NULL,
    resource_id INTEGER NOT NULL,
    created_at  INTEGER NOT NULL,
    PRIMARY KEY (scope, key)
) WITHOUT ROWID;
