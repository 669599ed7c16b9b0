#!/usr/bin/env bash
# Property-based API test: schemathesis (from PyPI, in a venv outside the clone) against the
# /openapi.json of a running `shearflow up` (fresh data dir, loopback, no tokens, one local
# worker with one solver thread). Before schemathesis starts, two tiny runs are submitted and
# finished by that worker (.ci/schemathesis_seed.py), and their ids and artifact names are
# added to the document as examples of the run routes' path parameters, so that real
# artifacts (text/csv, application/json, application/octet-stream), provenance and bundles
# are among the answers checked. Fails on any 5xx and on any response that does not match
# the document.
#
# Usage: .ci/schemathesis.sh [path to the shearflow binary]
#   (default: $CARGO_TARGET_DIR/release/shearflow, built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/shearflow/target}"
BIN="${1:-$CARGO_TARGET_DIR/release/shearflow}"
[ -x "$BIN" ] || cargo build --release -p shearflow
VENV="${SCHEMATHESIS_VENV:-$HOME/.cache/shearflow/schemathesis-venv}"
if [ ! -x "$VENV/bin/schemathesis" ]; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "schemathesis>=4,<5"
fi

DATA="$(mktemp -d)"
LOG="$DATA/up.log"
"$BIN" up --workers 1 --threads 1 --data "$DATA/data" --bind 127.0.0.1:0 > "$LOG" 2>&1 &
UP=$!
trap 'kill "$UP" 2>/dev/null || true; wait "$UP" 2>/dev/null || true; rm -rf "$DATA"' EXIT
for _ in $(seq 300); do
    grep -q '^shearflow: ready' "$LOG" && break
    kill -0 "$UP" 2>/dev/null || { cat "$LOG"; exit 1; }
    sleep 0.1
done
URL="$(sed -n 's/^shearflow: serving \(http:[^ ]*\).*/\1/p' "$LOG")"
python3 .ci/schemathesis_seed.py "$URL" "$DATA/openapi.json" || { cat "$LOG"; exit 1; }
echo "schemathesis against $URL"
# positive_data_acceptance is left out: the document gives the case its real schema (fields,
# enums, the bounds that hold whatever the other fields are), but a case's rules across
# fields (what each model needs, sample_every <= t_end, whole cells along x and z, particles
# inside the walls, the stability limit of dt) are not expressible in JSON Schema, so a case
# the schema accepts may still get 422 with every problem; what is checked is that nothing
# answers 5xx, that what the schema refuses the server refuses, and that every answer
# (status, content type, headers, body) matches the document.
# The SSE route streams until a run ends and the lease route long-polls: both are excluded
# from generated traffic (their behaviour is covered by tests/tests/service.rs).
"$VENV/bin/schemathesis" run "$DATA/openapi.json" --url "$URL" \
    --checks all \
    --exclude-checks positive_data_acceptance \
    --exclude-path '/v1/runs/{id}/events' \
    --exclude-path '/v1/worker/lease' \
    --max-examples "${SCHEMATHESIS_EXAMPLES:-50}" \
    --request-timeout 10 \
    --suppress-health-check all
