-- Sweeps of MLP training over finished datasets, the trainers that run them, and their
-- results. Model files live under the data directory, never in the database.

CREATE TABLE sweeps (
    id          INTEGER PRIMARY KEY,
    name        TEXT    NOT NULL,
    -- The validated spec as JSON, with every default filled in.
    spec        TEXT    NOT NULL,
    state       TEXT    NOT NULL CHECK (state IN ('running', 'completed', 'cancelled')),
    created_at  INTEGER NOT NULL,
    finished_at INTEGER
);

CREATE TABLE trainers (
    id            INTEGER PRIMARY KEY,
    host          TEXT    NOT NULL,
    backend       TEXT    NOT NULL,
    threads       INTEGER NOT NULL,
    state         TEXT    NOT NULL CHECK (state IN ('alive', 'lost', 'left')),
    registered_at INTEGER NOT NULL,
    last_poll_at  INTEGER NOT NULL
);

-- One per dataset and grid cell of a sweep: its place in the grid and what training and
-- evaluation produced. `idx` numbers the cells of a sweep from 0.
CREATE TABLE cells (
    sweep_id             INTEGER NOT NULL REFERENCES sweeps (id),
    idx                  INTEGER NOT NULL,
    dataset_id           INTEGER NOT NULL REFERENCES datasets (id),
    units                INTEGER NOT NULL,
    layers               INTEGER NOT NULL,
    activation           TEXT    NOT NULL,
    epochs               INTEGER NOT NULL DEFAULT 0,
    best_epoch           INTEGER,
    best_validation_loss REAL,
    -- training.json of the export (history aside): range test, stop reason, test metrics.
    report               TEXT,
    mae_normalised       REAL,
    trained_at           INTEGER,
    -- The evaluation (issue 5) as JSON; replaced, not duplicated, when re-run.
    evaluation           TEXT,
    evaluated_at         INTEGER,
    PRIMARY KEY (sweep_id, idx)
) WITHOUT ROWID;
CREATE INDEX cells_by_dataset ON cells (dataset_id);

-- Per-epoch metrics as they stream in, so running cells can be watched.
CREATE TABLE cell_epochs (
    sweep_id        INTEGER NOT NULL,
    cell            INTEGER NOT NULL,
    epoch           INTEGER NOT NULL,
    train_loss      REAL    NOT NULL,
    validation_loss REAL    NOT NULL,
    learning_rate   REAL    NOT NULL,
    seconds         REAL    NOT NULL,
    improved        INTEGER NOT NULL,
    PRIMARY KEY (sweep_id, cell, epoch)
) WITHOUT ROWID;

-- The trainers' queue: a `train` job per cell, and an `evaluate` job queued when it is done.
CREATE TABLE training_jobs (
    id               INTEGER PRIMARY KEY,
    sweep_id         INTEGER NOT NULL REFERENCES sweeps (id),
    cell             INTEGER NOT NULL,
    kind             TEXT    NOT NULL CHECK (kind IN ('train', 'evaluate')),
    state            TEXT    NOT NULL CHECK (state IN ('queued', 'leased', 'done', 'failed', 'cancelled')),
    attempts         INTEGER NOT NULL DEFAULT 0,
    lease_id         INTEGER NOT NULL DEFAULT 0,
    trainer_id       INTEGER REFERENCES trainers (id),
    lease_expires_at INTEGER,
    started_at       INTEGER,
    finished_at      INTEGER,
    last_error       TEXT,
    UNIQUE (sweep_id, cell, kind)
);
CREATE INDEX training_jobs_by_state ON training_jobs (state, id);
CREATE INDEX training_jobs_leased_by_trainer ON training_jobs (trainer_id) WHERE state = 'leased';
