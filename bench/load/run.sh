#!/usr/bin/env bash
# Load benchmark of the service (issue 4, "Load"): for each repeat, a fresh `shearflow up`
# (fresh data directory, 127.0.0.1, port 0, no tokens, N local workers), then load.py:
# 1000 submissions from 50 concurrent clients while 200 SSE subscribers follow runs, each
# checked against a full replay. Builds nothing: it takes a built binary.
#
# Usage: bench/load/run.sh BIN [--workers N] [--worker-nice K] [--repeats R] [--out DIR]
#                            [--client EXE] [-- load options]
#   --client EXE: the load client (default: load.py); it takes load.py's options and writes
#   the same JSON, e.g. the Rust one: cargo build --release -p shearflow --example load
#   e.g. bench/load/run.sh target/release/shearflow --repeats 3
#        bench/load/run.sh target/release/shearflow -- --submissions 200 --subscribers 40
#
# aiohttp comes from PyPI into a venv under $HOME/.cache/shearflow (LOAD_VENV to override).
# Each repeat writes DIR/run-K.json (load.py's result) and DIR/up-K.log (the server's output);
# the last line printed is the summary across repeats. Exit status 0 when every repeat met
# the target (zero errors, p99 submit < 50 ms, every subscriber got every event).
set -euo pipefail
HERE="$(cd "$(dirname "$0")" && pwd)"

[ $# -ge 1 ] || { sed -n '2,18p' "$0"; exit 2; }
BIN="$(realpath "$1")"; shift
[ -x "$BIN" ] || { echo "run.sh: $BIN is not an executable" >&2; exit 2; }
WORKERS=2
NICE=()  # --worker-nice K for `up` (its default when not given)
REPEATS=1
OUT=""
CLIENT=""
while [ $# -gt 0 ]; do
    case "$1" in
        --workers) WORKERS="$2"; shift 2 ;;
        --worker-nice) NICE=(--worker-nice "$2"); shift 2 ;;
        --repeats) REPEATS="$2"; shift 2 ;;
        --out) OUT="$2"; shift 2 ;;
        --client) CLIENT="$(realpath "$2")"; shift 2 ;;
        --) shift; break ;;
        *) echo "run.sh: unknown option $1" >&2; exit 2 ;;
    esac
done
LOAD_ARGS=("$@")
# The load stops by itself at its deadline; this is the backstop.
DEADLINE=600
for ((i = 0; i < ${#LOAD_ARGS[@]}; i++)); do
    [ "${LOAD_ARGS[$i]}" = "--deadline" ] && DEADLINE="${LOAD_ARGS[$((i + 1))]}"
done

VENV="${LOAD_VENV:-$HOME/.cache/shearflow/load-venv}"
if [ ! -x "$VENV/bin/python" ] || ! "$VENV/bin/python" -c 'import aiohttp' 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "aiohttp>=3.9,<4"
fi

OUT="${OUT:-$(mktemp -d -t shearflow-load-XXXXXX)}"
mkdir -p "$OUT"
WORK="$(mktemp -d -t shearflow-load-data-XXXXXX)"
UP=""
stop_up() {
    [ -n "$UP" ] || return 0
    kill -TERM "$UP" 2>/dev/null || true
    # `up` gives its workers up to 30 s to release their runs; then it is killed.
    for _ in $(seq 400); do kill -0 "$UP" 2>/dev/null || break; sleep 0.1; done
    kill -KILL "$UP" 2>/dev/null || true
    wait "$UP" 2>/dev/null || true
    UP=""
}
trap 'stop_up; rm -rf "$WORK"' EXIT

echo "run.sh: $BIN, $WORKERS workers ${NICE[*]}, client ${CLIENT:-load.py}, $REPEATS repeat(s), results in $OUT" >&2
status=0
for k in $(seq "$REPEATS"); do
    DATA="$WORK/data-$k"
    LOG="$OUT/up-$k.log"
    : > "$LOG"  # exists before the background job opens it (the readiness loop greps it)
    RUST_LOG="${RUST_LOG:-warn}" "$BIN" up --workers "$WORKERS" "${NICE[@]}" --data "$DATA" \
        --bind 127.0.0.1:0 > "$LOG" 2>&1 &
    UP=$!
    for _ in $(seq 300); do
        grep -q '^shearflow: ready' "$LOG" && break
        kill -0 "$UP" 2>/dev/null || { cat "$LOG" >&2; exit 1; }
        sleep 0.1
    done
    grep -q '^shearflow: ready' "$LOG" || { echo "run.sh: server not ready" >&2; cat "$LOG" >&2; exit 1; }
    URL="$(sed -n 's/^shearflow: serving \(http:[^ ]*\).*/\1/p' "$LOG")"
    echo "run.sh: repeat $k against $URL" >&2
    rc=0
    if [ -n "$CLIENT" ]; then LOAD=("$CLIENT"); else LOAD=("$VENV/bin/python" "$HERE/load.py"); fi
    timeout -k 10 "$((${DEADLINE%.*} + 120))" "${LOAD[@]}" \
        --url "$URL" --json "$OUT/run-$k.json" "${LOAD_ARGS[@]}" > /dev/null || rc=$?
    stop_up
    [ -f "$OUT/run-$k.json" ] || { echo "run.sh: repeat $k produced no result (rc=$rc)" >&2; status=1; continue; }
    [ "$rc" -eq 0 ] || status=1
    echo "run.sh: server log lines at WARN/ERROR: $(grep -cE ' (WARN|ERROR) ' "$LOG" || true)" >&2
    "$VENV/bin/python" - "$OUT/run-$k.json" "$k" <<'EOF' >&2
import json, sys
r = json.load(open(sys.argv[1]))
s = r["submit"] or {}
print(f"repeat {sys.argv[2]}: submit p50 {s.get('p50_ms')} ms, p99 {s.get('p99_ms')} ms, "
      f"max {s.get('max_ms')} ms ({s.get('n')} ok, {r['submit_rate_per_s']}/s; server mean "
      f"{r['server_mean_submit_ms']} ms); errors {r['errors']['total']}; SSE complete "
      f"{r['sse_complete']}/{r['subscribers']}; drained after {r['queue_drained_after_s']} s; "
      f"target met: {r['target']['met']}")
EOF
done

"$VENV/bin/python" - "$OUT" "$REPEATS" <<'EOF'
import json, os, statistics, sys
out, n = sys.argv[1], int(sys.argv[2])
rs = [json.load(open(os.path.join(out, f"run-{k}.json")))
      for k in range(1, n + 1) if os.path.exists(os.path.join(out, f"run-{k}.json"))]
if not rs:
    sys.exit("no results")
p99 = [r["submit"]["p99_ms"] for r in rs if r["submit"]]
p50 = [r["submit"]["p50_ms"] for r in rs if r["submit"]]
print(json.dumps({
    "repeats": len(rs),
    "submit_p99_ms": {"min": min(p99), "median": statistics.median(p99), "max": max(p99), "all": p99},
    "submit_p50_ms": {"min": min(p50), "median": statistics.median(p50), "all": p50},
    "errors": [r["errors"]["total"] for r in rs],
    "sse_complete": [f"{r['sse_complete']}/{r['subscribers']}" for r in rs],
    "target_met": [r["target"]["met"] for r in rs],
}))
EOF
exit $status
