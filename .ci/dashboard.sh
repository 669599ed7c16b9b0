#!/usr/bin/env bash
# The dashboard in headless Chromium (Debian's `chromium` package) against a live
# `shearflow up`: the DOM of a live run (state, p_z(t) and |y_p|(t) drawn from the event
# stream, Cancel and Resume clicked), the runs list with 200 runs rendered in under a second,
# the sweeps list and a sweep page (counts, members, the regime plot, Cancel and Resume),
# the token field, a running run's wait for storage in its list row and on its page
# (.ci/dashboard.py). Screenshots and page dumps go to
# $CI_ARTIFACTS/dashboard/ (default: $CARGO_TARGET_DIR/ci-artifacts/dashboard/).
#
# Usage: .ci/dashboard.sh [path to the shearflow binary]
#   (default: $CARGO_TARGET_DIR/release/shearflow, built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/shearflow/target}"
BIN="${1:-$CARGO_TARGET_DIR/release/shearflow}"
[ -x "$BIN" ] || cargo build --release -p shearflow
if ! command -v chromium > /dev/null; then
    if [ "$(id -u)" = 0 ] && command -v apt-get > /dev/null; then
        DEBIAN_FRONTEND=noninteractive apt-get update -qq
        DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends chromium
    else
        echo "dashboard test: chromium is not installed (apt-get install chromium, as root)" >&2
        exit 1
    fi
fi
ARTIFACTS="${CI_ARTIFACTS:-$CARGO_TARGET_DIR/ci-artifacts}/dashboard"
python3 .ci/dashboard.py "$BIN" "$ARTIFACTS"
