-- Job state and small per-trajectory summaries. Trajectory grids never live
-- here: they are appended to per-shard staging files and sealed into Parquet.

CREATE TABLE datasets (
    id            INTEGER PRIMARY KEY,
    -- The validated spec as JSON, with every default filled in.
    spec          TEXT    NOT NULL,
    trajectories  INTEGER NOT NULL,
    shards        INTEGER NOT NULL,
    state         TEXT    NOT NULL CHECK (state IN ('running', 'completed', 'cancelled')),
    -- Trajectories recorded so far, by outcome; kept here so progress needs no scan.
    converged     INTEGER NOT NULL DEFAULT 0,
    failed        INTEGER NOT NULL DEFAULT 0,
    created_at    INTEGER NOT NULL,
    first_done_at INTEGER,
    finished_at   INTEGER
);

CREATE TABLE initial_states (
    dataset_id INTEGER NOT NULL REFERENCES datasets (id),
    id         INTEGER NOT NULL,
    x          REAL    NOT NULL,
    vx         REAL    NOT NULL,
    z          REAL    NOT NULL,
    vz         REAL    NOT NULL,
    theta      REAL    NOT NULL,
    PRIMARY KEY (dataset_id, id)
) WITHOUT ROWID;

CREATE TABLE shards (
    dataset_id         INTEGER NOT NULL REFERENCES datasets (id),
    idx                INTEGER NOT NULL,
    first_trajectory   INTEGER NOT NULL,
    trajectories       INTEGER NOT NULL,
    -- Trajectories not yet done or failed; the shard seals when it reaches 0.
    remaining          INTEGER NOT NULL,
    sealed_at          INTEGER,
    points_rows        INTEGER,
    points_bytes       INTEGER,
    trajectories_bytes INTEGER,
    PRIMARY KEY (dataset_id, idx)
) WITHOUT ROWID;

CREATE TABLE workers (
    id                INTEGER PRIMARY KEY,
    host              TEXT    NOT NULL,
    threads           INTEGER NOT NULL,
    state             TEXT    NOT NULL CHECK (state IN ('alive', 'lost', 'left')),
    registered_at     INTEGER NOT NULL,
    last_poll_at      INTEGER NOT NULL,
    trajectories_done INTEGER NOT NULL DEFAULT 0
);

CREATE TABLE jobs (
    id               INTEGER PRIMARY KEY,
    dataset_id       INTEGER NOT NULL REFERENCES datasets (id),
    shard            INTEGER NOT NULL,
    first_trajectory INTEGER NOT NULL,
    trajectories     INTEGER NOT NULL,
    state            TEXT    NOT NULL CHECK (state IN ('queued', 'leased', 'done', 'failed', 'cancelled')),
    -- Failed attempts (failure reports, leases that expired under a live worker).
    attempts         INTEGER NOT NULL DEFAULT 0,
    -- Number of times leased; the current lease's id.
    lease_id         INTEGER NOT NULL DEFAULT 0,
    worker_id        INTEGER REFERENCES workers (id),
    lease_expires_at INTEGER,
    last_error       TEXT
);
CREATE INDEX jobs_by_state ON jobs (state, id);
CREATE INDEX jobs_leased_by_worker ON jobs (worker_id) WHERE state = 'leased';
CREATE INDEX jobs_by_dataset ON jobs (dataset_id, state);

CREATE TABLE results (
    dataset_id     INTEGER NOT NULL REFERENCES datasets (id),
    trajectory_id  INTEGER NOT NULL,
    -- converged, iteration_limit, ..., or job_failed when the job ran out of attempts.
    status         TEXT    NOT NULL,
    cost           REAL,
    final_time     REAL,
    iterations     INTEGER NOT NULL,
    attempts       INTEGER NOT NULL,
    solve_ms       REAL,
    worker_id      INTEGER,
    done_at        INTEGER NOT NULL,
    -- Where the grid lies in the shard's staging file (converged only).
    staging_offset INTEGER,
    PRIMARY KEY (dataset_id, trajectory_id)
) WITHOUT ROWID;
CREATE INDEX results_by_time ON results (dataset_id, done_at);
CREATE INDEX results_by_worker ON results (worker_id, done_at);

CREATE TABLE counters (
    name  TEXT PRIMARY KEY,
    value INTEGER NOT NULL
) WITHOUT ROWID;
INSERT INTO counters (name, value) VALUES ('lease_expiries', 0);
