-- The tasks of a dataset of any problem (issue 25): its initial state x0 and, where the
-- problem's goals are sampled, the trajectory's goal (NULL for a fixed target, which the
-- dataset's spec holds). Each is the problem's nx states as little-endian f64, so a value
-- reads back bit for bit. The quadcopter-only `initial_states` (a column per state) is moved
-- here by the coordinator at start-up (`store::move_initial_states`), which SQL cannot do
-- exactly, and then dropped.
CREATE TABLE tasks (
    dataset_id INTEGER NOT NULL REFERENCES datasets (id),
    id         INTEGER NOT NULL,
    x0         BLOB    NOT NULL,
    goal       BLOB,
    PRIMARY KEY (dataset_id, id)
) WITHOUT ROWID;
