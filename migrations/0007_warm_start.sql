-- Warm-started datasets (issue 28): the SHA-256 of the two files of the model named by the
-- spec's `warm_start_model` (model.json, model.safetensors), recorded when the dataset is
-- created and sent on every leased job, so that a worker checks what it downloads and
-- caches. NULL for a dataset solved from the straight line.
ALTER TABLE datasets ADD COLUMN warm_start_card_sha256 TEXT;
ALTER TABLE datasets ADD COLUMN warm_start_weights_sha256 TEXT;
