-- Extensions (POST /v1/runs/{id}/extend): a run whose case is another run's moved to a later
-- t_end. `extends` is that run, `extends_case_hash` its case hash: the extension inherits its
-- checkpoints (artifact records of its own that name the same blobs), written under that
-- hash, and the lease grant carries the hash so that the worker accepts them. Both NULL for a
-- run submitted as a case. Depends on 0001 only.
ALTER TABLE runs ADD COLUMN extends INTEGER REFERENCES runs (id);
ALTER TABLE runs ADD COLUMN extends_case_hash TEXT;
