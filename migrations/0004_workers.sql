-- The worker registry and capacity-aware leasing (issue 18 §1, issue 19 §1). Times are
-- integer milliseconds since the Unix epoch, as in 0001.
--
-- Versions need not be contiguous (0003 is another change's): sqlx applies every version it
-- has not applied yet, in order, and only refuses an applied version it no longer knows or
-- whose checksum changed. A database migrated to 4 without 3 applies 3 later, after 4, so
-- this file depends on nothing newer than 0002 and changes nothing another migration may.

-- One row per worker process (its `worker_id`), written by each lease request. Rows not seen
-- for a day are pruned when a worker registers (`Store::register_worker`).
CREATE TABLE workers (
    id             TEXT    PRIMARY KEY,
    host           TEXT    NOT NULL,
    -- The capacity announced with its latest lease request (NULL: it announced none).
    cores          INTEGER,
    memory_bytes   INTEGER,
    -- Reserved for the worker's calibration figure (defined by the accuracy work; NULL until
    -- a worker sends one). Recorded and listed, not used for leasing.
    calibration    REAL,
    -- WorkerInfo JSON of its latest lease request.
    worker_info    TEXT,
    first_seen     INTEGER NOT NULL,
    -- Its latest lease request or heartbeat.
    last_seen      INTEGER NOT NULL,
    -- When the long poll of its latest lease request ends: a worker waiting for work is live.
    polling_until  INTEGER
) WITHOUT ROWID;
CREATE INDEX workers_last_seen ON workers (last_seen);

-- The memory a run needs, in bytes, planned at submit (it depends on the case only, not on
-- a machine). NULL for runs submitted before this migration: they are leased to any worker,
-- which refuses one it cannot hold.
ALTER TABLE runs ADD COLUMN memory_bytes INTEGER;

-- Why a worker gave its lease back (exit `refused`): what it could not hold. A worker is not
-- leased a run it refused again.
ALTER TABLE attempts ADD COLUMN exit_reason TEXT;
