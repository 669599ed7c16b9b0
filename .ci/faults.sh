#!/usr/bin/env bash
# The fault campaign's short version (issue 19 §2; docs/reliability.md has the long runs):
# 5 worker SIGKILLs in the middle of runs (each run byte-identical to an uninterrupted one),
# 5 server SIGKILLs under 50 concurrent submitters (nothing acknowledged lost or duplicated),
# and, where the user may mount a tmpfs (root), a full data directory (507, nothing lost, the
# run finishes once space is freed). Standard-library Python only; about a minute.
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:?usage: .ci/faults.sh PATH/TO/shearflow}"
python3 bench/faults/faults.py "$bin" worker-kill 5
python3 bench/faults/faults.py "$bin" server-kill 5
python3 bench/faults/faults.py "$bin" disk-full
