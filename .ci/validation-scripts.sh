#!/usr/bin/env bash
# The validation scripts' own tests (the Fig. 3 classifier on synthetic series with known
# answers): numpy from PyPI in a venv outside the clone. Seconds.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV="${VALIDATION_VENV:-$HOME/.cache/shearflow/validation-venv}"
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import numpy' 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "$(grep '^numpy' validation/requirements.txt)"
fi
"$VENV/bin/python" validation/test_analyze.py
