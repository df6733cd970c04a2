-- Submissions are checked against the lease that carries them and against the physics.

-- The worker that the job's latest lease (jobs.lease_id) went to. Unlike worker_id it
-- survives expiry and release, so a late result of that lease can be told apart from a
-- foreign or made-up one.
ALTER TABLE jobs ADD COLUMN leased_to INTEGER REFERENCES workers (id);
UPDATE jobs SET leased_to = worker_id WHERE worker_id IS NOT NULL;

-- Converged results this worker sent that failed validation against their job.
ALTER TABLE workers ADD COLUMN bad_results INTEGER NOT NULL DEFAULT 0;

-- A random id the worker process draws once at start: registering again with the same host
-- and instance (after a coordinator restart or an outage) gets the same worker id back, so
-- the worker is neither counted twice nor a stranger to its own leases.
ALTER TABLE workers ADD COLUMN instance TEXT;
CREATE INDEX workers_by_instance ON workers (host, instance) WHERE instance IS NOT NULL;
