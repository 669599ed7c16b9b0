-- The service's one source of truth: runs, their attempts and event log, artifacts, tokens.
-- Times are integer milliseconds since the Unix epoch (server clock).
-- Never edit a migration that has been applied somewhere: add a new one (sqlx checks sums).

CREATE TABLE tokens (
    id          INTEGER PRIMARY KEY,
    -- Who the token speaks for: runs submitted with it are owned by this name.
    principal   TEXT    NOT NULL,
    role        TEXT    NOT NULL CONSTRAINT tokens_role_known CHECK (role IN ('user', 'worker', 'admin')),
    -- blake3 of the secret (the secret itself is shown once, at creation, and never stored).
    token_hash  TEXT    NOT NULL CONSTRAINT tokens_hash_unique UNIQUE,
    created_at  INTEGER NOT NULL,
    revoked_at  INTEGER
);

CREATE TABLE runs (
    id                INTEGER PRIMARY KEY,
    owner             TEXT    NOT NULL,
    name              TEXT,
    state             TEXT    NOT NULL CONSTRAINT runs_state_known
                      CHECK (state IN ('queued', 'running', 'succeeded', 'failed', 'cancelled')),
    -- RunOutcome JSON once terminal.
    outcome           TEXT,
    cancel_requested  INTEGER NOT NULL DEFAULT 0 CHECK (cancel_requested IN (0, 1)),
    -- The resolved case (canonical JSON), what workers run and what is hashed.
    case_json         TEXT    NOT NULL,
    case_hash         TEXT    NOT NULL,
    attempt           INTEGER NOT NULL DEFAULT 0,
    lost_leases       INTEGER NOT NULL DEFAULT 0,
    -- The live lease, only while running.
    lease_token       TEXT,
    lease_worker      TEXT,
    lease_expires_at  INTEGER,
    -- Latest progress sample (ProgressSample JSON).
    progress          TEXT,
    created_at        INTEGER NOT NULL,
    started_at        INTEGER,
    ended_at          INTEGER,
    idempotency_key   TEXT,
    -- blake3 of the submitted case's canonical JSON, to compare a repeated key's body.
    request_hash      TEXT    NOT NULL,
    CONSTRAINT runs_lease_only_while_running CHECK ((state = 'running') = (lease_token IS NOT NULL)),
    CONSTRAINT runs_idempotency_unique UNIQUE (owner, idempotency_key)
);

CREATE INDEX runs_queue ON runs (state, created_at, id);
CREATE INDEX runs_owner ON runs (owner, id);
CREATE INDEX runs_lease_expiry ON runs (lease_expires_at) WHERE state = 'running';

CREATE TABLE attempts (
    run_id      INTEGER NOT NULL REFERENCES runs (id),
    attempt     INTEGER NOT NULL,
    worker      TEXT    NOT NULL,
    host        TEXT    NOT NULL,
    started_at  INTEGER NOT NULL,
    ended_at    INTEGER,
    -- completed | failed | cancelled | released | lease_expired
    exit        TEXT,
    PRIMARY KEY (run_id, attempt)
) WITHOUT ROWID;

-- The per-run event log: state transitions, progress samples, artifacts, the end.
-- seq is the SSE event id, dense from 1 within a run.
CREATE TABLE run_events (
    run_id      INTEGER NOT NULL REFERENCES runs (id),
    seq         INTEGER NOT NULL,
    kind        TEXT    NOT NULL CONSTRAINT run_events_kind_known
                CHECK (kind IN ('state', 'progress', 'cancel_requested', 'artifact', 'end')),
    data        TEXT    NOT NULL,
    created_at  INTEGER NOT NULL,
    PRIMARY KEY (run_id, seq)
) WITHOUT ROWID;

CREATE TABLE artifacts (
    run_id      INTEGER NOT NULL REFERENCES runs (id),
    name        TEXT    NOT NULL,
    attempt     INTEGER NOT NULL,
    bytes       INTEGER NOT NULL,
    blake3      TEXT    NOT NULL,
    -- Path relative to the artifact folder, chosen by the server (never by a client).
    stored_as   TEXT    NOT NULL,
    created_at  INTEGER NOT NULL,
    PRIMARY KEY (run_id, name)
) WITHOUT ROWID;
