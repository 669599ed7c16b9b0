"""Every path and JSON field name the client relies on, in one place.

The run endpoints are those of `server/openapi.json`. The sweep endpoints follow issue 16 §1
(`POST /v1/sweeps` → 202 + `Location: /v1/sweeps/{id}`; `GET /v1/sweeps/{id}` with counts by
state and the members with their parameters; `GET /v1/sweeps`; cancel, resume and
retry-failed on the whole sweep; `GET /v1/sweeps/{id}/summary.csv`): should the server name a
field differently, this module is the one to change.
"""

from __future__ import annotations

# Runs (server/src/routes/).
RUNS = "/v1/runs"
RUN = "/v1/runs/{id}"
RUN_EVENTS = "/v1/runs/{id}/events"
RUN_CANCEL = "/v1/runs/{id}/cancel"
RUN_RESUME = "/v1/runs/{id}/resume"
RUN_EXTEND = "/v1/runs/{id}/extend"
RUN_ARTIFACTS = "/v1/runs/{id}/artifacts"
RUN_ARTIFACT = "/v1/runs/{id}/artifacts/{name}"
RUN_PROVENANCE = "/v1/runs/{id}/provenance"
HEALTH = "/healthz"

IDEMPOTENCY_KEY = "Idempotency-Key"
LAST_EVENT_ID = "Last-Event-ID"

# States of a run (RunState); the three after which nothing happens unless it is resumed.
TERMINAL_STATES = frozenset({"succeeded", "failed", "cancelled"})
ACTIVE_STATES = frozenset({"queued", "running"})

# Sweeps (issue 16 §1).
SWEEPS = "/v1/sweeps"
SWEEP = "/v1/sweeps/{id}"
SWEEP_CANCEL = "/v1/sweeps/{id}/cancel"
SWEEP_RESUME = "/v1/sweeps/{id}/resume"
SWEEP_RETRY_FAILED = "/v1/sweeps/{id}/retry-failed"
SWEEP_SUMMARY = "/v1/sweeps/{id}/summary.csv"


class SweepFields:
    """Field names of the sweep documents."""

    # The request body of POST /v1/sweeps.
    BASE = "base"
    GRID = "grid"
    ZIP = "zip"
    SEEDS = "seeds"
    NAME = "name"
    # GET /v1/sweeps/{id}.
    ID = "id"
    COUNTS = "counts"  # {state: number of members}
    MEMBERS = "members"  # [{MEMBER_RUN: id, MEMBER_PARAMETERS: {...}, MEMBER_STATE: ...}]
    MEMBER_RUN = "run_id"
    MEMBER_PARAMETERS = "params"
    MEMBER_STATE = "state"
    # GET /v1/sweeps/{id}/summary.csv: the state column; a parameter's column is named by
    # its pointer (`/fluid/de`).
    SUMMARY_STATE = "state"
    # GET /v1/sweeps.
    LIST = "sweeps"
    NEXT_CURSOR = "next_cursor"
