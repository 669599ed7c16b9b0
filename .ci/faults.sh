#!/usr/bin/env bash
# The fault campaign's short version (issue 19 §2; docs/reliability.md has the long runs):
# 5 worker SIGKILLs in the middle of runs (each run byte-identical to an uninterrupted one),
# 5 server SIGKILLs under 50 concurrent submitters (nothing acknowledged lost or duplicated),
# and, where the user may mount a tmpfs (root), a full data directory (507, nothing lost, the
# run finishes once space is freed; then the data directory and the artifact volume each full
# for a whole run and freed: the run succeeds byte-identical with no resume; ~30 s), and where Debian's libfaketime is installed (as root, installed when missing), 2 takeovers
# between workers whose clocks are off by +30 s and -30 s (late writes refused, byte-identical;
# ~20 s). The long kinds (net-cut, sse-hold, queue-10k, soak) are not run here.
# Standard-library Python only; about a minute and a half.
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${1:?usage: .ci/faults.sh PATH/TO/shearflow}"
python3 bench/faults/faults.py "$bin" worker-kill 5
python3 bench/faults/faults.py "$bin" server-kill 5
python3 bench/faults/faults.py "$bin" disk-full
faketime=/usr/lib/x86_64-linux-gnu/faketime/libfaketime.so.1
if [ ! -e "$faketime" ] && [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends faketime
fi
if [ -e "$faketime" ]; then
    python3 bench/faults/faults.py "$bin" clock-skew 2
else
    echo "clock-skew: libfaketime not installed (apt-get install faketime); not run"
fi
