#!/usr/bin/env bash
# The fault campaign's short version (issue 19 §2; docs/reliability.md has the long runs):
# 5 worker SIGKILLs in the middle of runs (each run byte-identical to an uninterrupted one),
# 5 server SIGKILLs under 50 concurrent submitters (nothing acknowledged lost or duplicated),
# and, where the user may mount a tmpfs (root), a full data directory (507, nothing lost, the
# run finishes once space is freed; then the data directory and the artifact volume each full
# for a whole run and freed: the run succeeds byte-identical with no resume; ~30 s), and where Debian's libfaketime is installed (as root, installed when missing), 2 takeovers
# between workers whose clocks are off by +30 s and -30 s (late writes refused, byte-identical;
# ~20 s); and short versions of the long kinds: as root with iproute2, 2 network cuts of a
# worker in its own namespace (taken over, late writes refused, byte-identical; ~50 s), 50 SSE
# subscribers held for 15 s (every event, in order, to the end), 500 queued runs (p50/p99 of
# list, get and claim; every run listed, every claim a distinct run) and a 90-second soak
# (every run succeeds; its memory slope is printed, not judged: 90 s is inside the warm-up of
# the 30-minute soak, docs/reliability.md). Standard-library Python only; about 5 minutes.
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
if ! command -v ip > /dev/null && [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends iproute2
fi
# a namespace this machine lets root make (a container may not)
probe="sf-probe-$$"
if [ "$(id -u)" = 0 ] && command -v ip > /dev/null && ip netns add "$probe" 2> /dev/null; then
    ip netns del "$probe"
    python3 bench/faults/faults.py "$bin" net-cut 2
else
    echo "net-cut: needs root, iproute2 and a machine that allows network namespaces; not run"
fi
python3 bench/faults/faults.py "$bin" sse-hold 50 15
python3 bench/faults/faults.py "$bin" queue-10k 500
python3 bench/faults/faults.py "$bin" soak 1.5
