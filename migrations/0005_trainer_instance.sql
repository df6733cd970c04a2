-- Members of both fleets register through one code path (coordinator::lease): trainers get
-- the optional instance workers have, so a trainer that registers again with the same host
-- and instance keeps its id. Trainers that send none are registered afresh, as before.
ALTER TABLE trainers ADD COLUMN instance TEXT;
