-- What a running run's worker could not store yet (issue 19: "waiting for storage"): the JSON of
-- the server's `store::StorageWait` (uploads waiting, the last error, since when and when it was
-- reported, in ms of the server's clock), written by each heartbeat that reports a wait and set
-- back to NULL by the first one that does not, and by a new lease. Depends on 0001 only.
ALTER TABLE runs ADD COLUMN storage_json TEXT;
