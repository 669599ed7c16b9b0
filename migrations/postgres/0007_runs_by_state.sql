-- A page of the runs in one state, newest first (GET /v1/runs?state=…, the dashboard, the
-- soak's poll of the queue): walked in this index instead of scanning every run and sorting.
CREATE INDEX runs_state ON runs (state, id);
