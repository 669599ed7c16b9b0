-- Checkpoints as artifacts, the content-addressed blob store, per-attempt provenance, resume.
-- (issue 5). Times are integer milliseconds since the Unix epoch, as in 0001.

-- An artifact is an output of the contract (series.csv, provenance.json, ...) or a solver
-- checkpoint (ckpt-{step:012}.sfck, with its step and simulated time). New rows are stored
-- as `blobs/<first two hex digits>/<blake3 hex>` (content-addressed); rows of 0001 keep the
-- path they were stored under.
ALTER TABLE artifacts ADD COLUMN kind TEXT NOT NULL DEFAULT 'output'
    CONSTRAINT artifacts_kind_known CHECK (kind IN ('output', 'checkpoint'));
ALTER TABLE artifacts ADD COLUMN step INTEGER;
ALTER TABLE artifacts ADD COLUMN t REAL;
CREATE INDEX artifacts_checkpoints ON artifacts (run_id, kind, step);
CREATE INDEX artifacts_blob ON artifacts (stored_as);

-- What the platform knows about each attempt beyond 0001's worker, host and times:
-- the worker's build and machine (WorkerInfo JSON, sent with the lease request), the
-- checkpoint it resumed from (CheckpointRef JSON, reported by the worker after it verified
-- it), and the solver's provenance.json of this attempt (its text, kept here because a later
-- attempt's provenance.json replaces the artifact of that name).
ALTER TABLE attempts ADD COLUMN worker_info TEXT;
ALTER TABLE attempts ADD COLUMN resumed_from TEXT;
ALTER TABLE attempts ADD COLUMN solver_provenance TEXT;

-- New event kinds: `checkpoint` (a checkpoint was stored), `checkpoint_skipped` (a worker
-- found a checkpoint invalid and used an older one), `restored` (an attempt resumed from a
-- checkpoint). SQLite cannot change a CHECK constraint, so the table is rebuilt; nothing
-- references it.
CREATE TABLE run_events_v2 (
    run_id      INTEGER NOT NULL REFERENCES runs (id),
    seq         INTEGER NOT NULL,
    kind        TEXT    NOT NULL CONSTRAINT run_events_kind_known
                CHECK (kind IN ('state', 'progress', 'cancel_requested', 'artifact', 'end',
                                'checkpoint', 'checkpoint_skipped', 'restored')),
    data        TEXT    NOT NULL,
    created_at  INTEGER NOT NULL,
    PRIMARY KEY (run_id, seq)
) WITHOUT ROWID;
INSERT INTO run_events_v2 (run_id, seq, kind, data, created_at)
    SELECT run_id, seq, kind, data, created_at FROM run_events;
DROP TABLE run_events;
ALTER TABLE run_events_v2 RENAME TO run_events;
