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
"$VENV/bin/python" validation/test_accuracy.py

# campaign.py's command line: `--help` prints the usage (status 0); too few arguments print it
# on stderr with status 2, never a traceback. Nothing is submitted: no server is needed.
usage_check() {
    local want="$1" out status
    shift
    set +e
    out="$("$VENV/bin/python" validation/campaign.py "$@" 2>&1)"
    status=$?
    set -e
    if [ "$status" != "$want" ] || ! grep -q 'campaign.py submit SET CELLS DE' <<<"$out" \
        || grep -q Traceback <<<"$out"; then
        echo "validation/campaign.py $*: status $status (expected $want) or no usage:" >&2
        echo "$out" >&2
        exit 1
    fi
}
usage_check 0 submit --help
usage_check 2 submit
usage_check 2 submit fig3 64
usage_check 2 submit fig3 64 2 --t-end
usage_check 2 case fig3
usage_check 2 submit susp18 64 3 --kernel roma3
echo "validation/campaign.py: usage checks passed"

# bench/peers (the CaNS side by side): its estimator, inputs and equal-error logic, without
# CaNS or shearflow; the comparison itself is never run here.
"$VENV/bin/python" bench/peers/test_cans_vs_shearflow.py
