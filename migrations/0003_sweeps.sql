-- Parameter sweeps (issue 16 §1): a sweep is a base case and the parameters it varies; each
-- member is an ordinary run that names its sweep, its index in it and the values it takes.
-- Times are integer milliseconds since the Unix epoch, as in 0001.

CREATE TABLE sweeps (
    id               INTEGER PRIMARY KEY,
    owner            TEXT    NOT NULL,
    name             TEXT,
    -- The request as accepted (SweepRequest JSON): base, grid, zip, seeds, name, window.
    request_json     TEXT    NOT NULL,
    -- The varied pointers in the summary's column order (JSON array of strings).
    parameters       TEXT    NOT NULL,
    -- The window of the summary's time averages (SweepWindow JSON, resolved).
    summary_window   TEXT    NOT NULL,
    member_count     INTEGER NOT NULL CHECK (member_count >= 1),
    created_at       INTEGER NOT NULL,
    idempotency_key  TEXT,
    -- blake3 of request_json, to compare a repeated key's body.
    request_hash     TEXT    NOT NULL,
    CONSTRAINT sweeps_idempotency_unique UNIQUE (owner, idempotency_key)
);

CREATE INDEX sweeps_owner ON sweeps (owner, id);

-- A member run: its sweep, its index (from 0, the order of the expansion) and the values
-- it takes (JSON object, pointer to value). NULL for a run submitted on its own.
ALTER TABLE runs ADD COLUMN sweep_id INTEGER REFERENCES sweeps (id);
ALTER TABLE runs ADD COLUMN sweep_index INTEGER;
ALTER TABLE runs ADD COLUMN sweep_params TEXT;

CREATE UNIQUE INDEX runs_sweep_member ON runs (sweep_id, sweep_index) WHERE sweep_id IS NOT NULL;
