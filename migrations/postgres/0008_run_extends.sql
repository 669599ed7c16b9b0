-- Extensions (POST /v1/runs/{id}/extend): see ../0008_run_extends.sql. BIGINT for SQLite's
-- INTEGER, as in 0006_schema.sql.
ALTER TABLE runs ADD COLUMN extends BIGINT REFERENCES runs (id);
ALTER TABLE runs ADD COLUMN extends_case_hash TEXT;
