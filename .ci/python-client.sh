#!/usr/bin/env bash
# The Python client (clients/python) against live `shearflow up` servers that its tests start
# (fresh data dirs, loopback, port 0): installed with pip from the clone into a venv outside
# it, with its test extra (pytest, pandas, blake3) from PyPI. Well under a minute.
#
# The tests marked `sweeps` need the server's /v1/sweeps endpoints (issue 16 §1): they run
# when the committed OpenAPI document has them, and are deselected (said so below) until then.
#
# Usage: .ci/python-client.sh [path to the shearflow binary]
#   (default: $CARGO_TARGET_DIR/release/shearflow, built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/shearflow/target}"
BIN="$(realpath -m "${1:-$CARGO_TARGET_DIR/release/shearflow}")"
[ -x "$BIN" ] || cargo build --release -p shearflow
VENV="${PYCLIENT_VENV:-$HOME/.cache/shearflow/pyclient-venv}"
if [ ! -x "$VENV/bin/python" ] ||
    ! "$VENV/bin/python" -c 'import pytest, pandas, blake3, httpx, hatchling' 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "httpx>=0.24" "pytest>=7" "pandas>=1.3" "blake3>=0.3" \
        "hatchling>=1.27"
fi
# The package itself, from this clone, every time (not editable: what `pip install` gives;
# the build backend from the venv, so that a warm run needs no network).
"$VENV/bin/pip" install --quiet --force-reinstall --no-deps --no-build-isolation ./clients/python

MARK=()
if grep -q '"/v1/sweeps"' server/openapi.json; then
    echo "python client: the server has /v1/sweeps: running the sweeps tests too"
else
    echo "python client: no /v1/sweeps in server/openapi.json: the tests marked sweeps are deselected"
    MARK=(-m "not sweeps")
fi
cd clients/python
"$VENV/bin/python" -m pytest -q -p no:cacheprovider --shearflow-bin="$BIN" "${MARK[@]}" tests
