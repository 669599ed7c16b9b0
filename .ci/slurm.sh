#!/usr/bin/env bash
# shearflow workers as a Slurm job array (deploy/slurm/shearflow-workers.sbatch) on a
# single-node Slurm started here from Debian's packages (munge, slurmctld, slurmd on
# localhost; no cgroups, no systemd, no accounting database), against a `shearflow up
# --workers 0` on loopback. Checks:
#   1. 4 array tasks drain 8 queued small runs, each in one attempt, and exit (--idle-exit);
#   2. a task's time limit (--time=1) comes in the middle of a run: its signal
#      (--signal=B:USR1@5, which Slurm may send up to 60 s early) or the worker's deadline (the
#      job's end time less a margin), whichever first, checkpoints and releases it; the next
#      task resumes
#      it and gets SIGUSR1 mid-way (as `--signal=B:USR1@N` sends it), releases it again and
#      ends COMPLETED; a third task finishes it; its series.csv and final checkpoint are
#      byte-identical to `shearflow run` of the case, never interrupted;
#   3. `scancel` of a running array releases its runs at once: none is left leased.
#
# Usage: .ci/slurm.sh [path to the shearflow binary]   (as root: it installs and starts
#   the daemons; default binary: $CARGO_TARGET_DIR/release/shearflow, built if missing)
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/shearflow/target}"
BIN="$(realpath "${1:-$CARGO_TARGET_DIR/release/shearflow}")"
[ -x "$BIN" ] || cargo build --release -p shearflow
SBATCH_SCRIPT="$PWD/deploy/slurm/shearflow-workers.sbatch"
[ "$(id -u)" = 0 ] || { echo "slurm test: needs root (daemons, apt-get)" >&2; exit 1; }
if ! command -v slurmctld > /dev/null || ! command -v slurmd > /dev/null ||
    ! command -v sbatch > /dev/null || ! command -v munged > /dev/null ||
    ! command -v jq > /dev/null; then
    DEBIAN_FRONTEND=noninteractive apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurmctld slurmd slurm-client munge jq > /dev/null
fi
T0=$(date +%s)
S="$(mktemp -d /tmp/shearflow-slurm.XXXXXX)"
chmod 755 "$S"
mkdir -p "$S"/{state,spool,log,out,data,cases} /run/munge
chown slurm:slurm "$S/state"
chown munge:munge /run/munge
export SLURM_CONF="$S/slurm.conf"
# No cgroups here (the container's are the host's): proctrack/linuxproc and task/none.
# config_overrides: the node offers the CPUs written here (4 tasks at once on any machine).
cat > "$SLURM_CONF" << EOF
ClusterName=ci
SlurmctldHost=localhost
SlurmUser=slurm
AuthType=auth/munge
StateSaveLocation=$S/state
SlurmdSpoolDir=$S/spool
SlurmctldPidFile=$S/slurmctld.pid
SlurmdPidFile=$S/slurmd.pid
SlurmctldLogFile=$S/log/slurmctld.log
SlurmdLogFile=$S/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
SelectType=select/cons_tres
SelectTypeParameters=CR_Core
SlurmdParameters=config_overrides
ReturnToService=2
MpiDefault=none
KillWait=30
SchedulerParameters=sched_min_interval=0,batch_sched_delay=0
NodeName=localhost NodeAddr=127.0.0.1 CPUs=4 Sockets=1 CoresPerSocket=4 ThreadsPerCore=1 RealMemory=4000 State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF

SERVER_PID=""
MUNGE_STARTED=""
cleanup() {
    set +e
    scancel --user=root 2> /dev/null
    scontrol shutdown > /dev/null 2>&1
    for f in "$S/slurmctld.pid" "$S/slurmd.pid"; do
        [ -f "$f" ] || continue
        pid=$(cat "$f")
        for _ in $(seq 50); do kill -0 "$pid" 2> /dev/null || break; sleep 0.1; done
        kill -9 "$pid" 2> /dev/null
    done
    [ -n "$SERVER_PID" ] && kill "$SERVER_PID" 2> /dev/null && wait "$SERVER_PID" 2> /dev/null
    if [ -n "$MUNGE_STARTED" ] && [ -f /run/munge/munged.pid ]; then
        kill "$(cat /run/munge/munged.pid)" 2> /dev/null
    fi
    if [ -n "${KEEP_SLURM_DIR:-}" ]; then echo "slurm test: files in $S" >&2; else rm -rf "$S"; fi
}
trap cleanup EXIT
fail() {
    echo "slurm test FAILED: $*" >&2
    tail -n 30 "$S"/out/*.out "$S/log/slurmctld.log" >&2 2> /dev/null || true
    exit 1
}

if ! { [ -f /run/munge/munged.pid ] && kill -0 "$(cat /run/munge/munged.pid)" 2> /dev/null; }; then
    runuser -u munge -- /usr/sbin/munged
    MUNGE_STARTED=1
fi
/usr/sbin/slurmctld -f "$SLURM_CONF"
/usr/sbin/slurmd -f "$SLURM_CONF" -N localhost
for _ in $(seq 200); do
    sinfo -h -o %t 2> /dev/null | grep -qx idle && break
    sleep 0.1
done
sinfo -h -o %t | grep -qx idle || fail "the node never became idle"
echo "slurm: up in $(($(date +%s) - T0)) s"

PORT=$(/usr/bin/python3 -c 'import socket; s = socket.socket(); s.bind(("127.0.0.1", 0)); print(s.getsockname()[1])')
URL="http://127.0.0.1:$PORT"
"$BIN" up --workers 0 --data "$S/data" --bind "127.0.0.1:$PORT" --lease-ttl 5 \
    > "$S/log/server.out" 2> "$S/log/server.log" &
SERVER_PID=$!
for _ in $(seq 100); do curl -sf "$URL/healthz" > /dev/null && break; sleep 0.1; done
curl -sf "$URL/healthz" > /dev/null || fail "the server did not start"

export SHEARFLOW_SERVER="$URL" SHEARFLOW_BIN="$BIN"
case_json() { # name cells t_end checkpoint_every
    printf '{"name":"%s","domain":{"lx":0.5,"ly":1.0,"lz":0.5},"flow":{"re":0.5},"fluid":{"model":"giesekus","de":1.0,"alpha":0.2,"eta_r":0.091},"numerics":{"cells":%s},"run":{"t_end":%s,"sample_every":0.05,"checkpoint_every":%s}}' "$@"
}
submit() { # case JSON -> run id
    curl -sf -H 'content-type: application/json' --data "$1" "$URL/v1/runs" | jq -r .id
}
# A field of a run's view, by a jq filter.
run_field() { # id filter
    curl -sf "$URL/v1/runs/$1" | jq -r "$2"
}
wait_until() { # seconds description command...
    local limit=$1 what=$2
    shift 2
    local end=$(($(date +%s) + limit))
    until "$@"; do
        [ "$(date +%s)" -lt "$end" ] || fail "$what: not within $limit s"
        sleep 0.2
    done
}
job_gone() { ! squeue -h -j "$1" 2> /dev/null | grep -q .; }
workers() { # sbatch options... -> job id
    sbatch --parsable --cpus-per-task=1 --mem=400M -o "$S/out/%x-%A_%a.out" "$@" "$SBATCH_SCRIPT"
}
state_is() { [ "$(run_field "$1" .state)" = "$2" ]; }

# 1. Four array tasks drain eight small runs.
T1=$(date +%s)
small=()
for i in $(seq 8); do small+=("$(submit "$(case_json "small-$i" 8 1.0 0.5)")"); done
array=$(SHEARFLOW_IDLE_EXIT=3 workers --job-name=drain --array=0-3)
all_succeeded() {
    for id in "${small[@]}"; do state_is "$id" succeeded || return 1; done
}
wait_until 90 "8 runs succeeded" all_succeeded
wait_until 30 "the array's tasks exited" job_gone "$array"
for id in "${small[@]}"; do
    [ "$(run_field "$id" '.attempts | length')" = 1 ] || fail "run $id took more than one attempt"
done
hosts=$(for id in "${small[@]}"; do run_field "$id" '.attempts[0].worker'; done | sort -u | wc -l)
echo "1. 4 array tasks drained 8 runs ($hosts workers ran them) in $(($(date +%s) - T1)) s"

# 2. A time limit in the middle of a run, then SIGUSR1, then the end elsewhere.
T2=$(date +%s)
# The run must outlast the task's deadline (at least 3 s into the job) by a good margin on
# any machine: an idle one runs the 8-cell case to t = 30 in about a second, a loaded one in
# 30 s or more. So the reference is timed first at t_end = 30 and, when it took under 10 s,
# run again with t_end scaled to about 12 s of this machine's time (at most twice).
t_end=30
for try in 1 2 3; do
    LONG=$(case_json long 8 "$t_end.0" 1.0)
    echo "$LONG" > "$S/cases/long.json"
    rm -rf "$S/reference"
    started=$(date +%s%N)
    RAYON_NUM_THREADS=1 "$BIN" run "$S/cases/long.json" --out "$S/reference" > /dev/null 2>&1 ||
        fail "shearflow run of the reference (t_end = $t_end)"
    took_ms=$((($(date +%s%N) - started) / 1000000))
    { [ "$took_ms" -ge 10000 ] || [ "$try" = 3 ]; } && break
    t_end=$((t_end * 12000 / (took_ms > 100 ? took_ms : 100) + 1))
    [ "$t_end" -le 1000 ] || t_end=1000
done
# The task's deadline halfway through the run (at least 3 s, at most 45 s into the job).
half=$((took_ms / 2000))
[ "$half" -ge 3 ] || half=3
[ "$half" -le 45 ] || half=45
id=$(submit "$LONG")
limited=$(SHEARFLOW_IDLE_EXIT=30 SHEARFLOW_DEADLINE_MARGIN=$((60 - half)) \
    workers --job-name=time-limit --array=0 --time=1 --signal=B:USR1@5)
wait_until 120 "the time-limited task exited" job_gone "$limited"
state_is "$id" queued || fail "run $id is $(run_field "$id" .state) after the time limit"
[ "$(run_field "$id" '.attempts[0].exit')" = released ] || fail "attempt 1 not released"
first_stop=$(run_field "$id" '.progress.step')
[ "$first_stop" -gt 0 ] || fail "the run was released before its first step"
second=$(SHEARFLOW_IDLE_EXIT=30 workers --job-name=signalled --array=0)
advanced() {
    [ "$(run_field "$id" 'if .state == "running" and (.attempts | length) == 2 then .progress.step // 0 else 0 end')" -gt $((first_stop + 20)) ]
}
wait_until 120 "the second task resumed the run" advanced
scancel --signal=USR1 --batch "${second}_0"
wait_until 60 "the signalled task exited" job_gone "$second"
[ "$(run_field "$id" '.attempts[1].exit')" = released ] || fail "attempt 2 not released"
scontrol show job "${second}_0" 2> /dev/null | grep -q 'JobState=COMPLETED' ||
    fail "the signalled task did not end COMPLETED (exit 0)"
third=$(SHEARFLOW_IDLE_EXIT=2 workers --job-name=finish --array=0)
wait_until 300 "the run succeeded" state_is "$id" succeeded
wait_until 30 "the last task exited" job_gone "$third"
/usr/bin/python3 - "$URL" "$id" "$S/reference" << 'EOF' || fail "not byte-identical to the uninterrupted run"
import json, pathlib, sys, urllib.request
url, rid, ref = sys.argv[1], sys.argv[2], pathlib.Path(sys.argv[3])
get = lambda path: urllib.request.urlopen(url + path).read()
run = json.loads(get(f"/v1/runs/{rid}"))
arts = json.loads(get(f"/v1/runs/{rid}/artifacts"))["artifacts"]
series = next(a for a in arts if a["name"] == "series.csv")
ckpt = max((a for a in arts if a["kind"] == "checkpoint"), key=lambda a: a["step"])
ref_ckpt = sorted((ref / "checkpoints").glob("ckpt-*.sfck"))[-1]
stops = [a.get("resumed_from", {}).get("step") for a in run["attempts"]]
assert len(run["attempts"]) == 3 and stops[0] is None and stops[1] < stops[2], stops
assert get(series["href"]) == (ref / "series.csv").read_bytes(), "series.csv differs"
assert ckpt["name"] == ref_ckpt.name, (ckpt["name"], ref_ckpt.name)
assert get(ckpt["href"]) == ref_ckpt.read_bytes(), "the final checkpoint differs"
print(f"2. released at steps {stops[1]} (time limit) and {stops[2]} (SIGUSR1), finished by a "
      f"third task; series.csv and {ref_ckpt.name} byte-identical to the run never stopped")
EOF
echo "   (reference run to t = $t_end: ${took_ms} ms, whole check $(($(date +%s) - T2)) s)"

# 3. scancel of a running array leaves no run leased. The runs are as long as check 2's
# reference (t_end scaled to >= 10 s of this machine's time): at t_end = 30 a quiet machine
# finished them in 0.4 s, before they could be seen running.
T3=$(date +%s)
cancelled=("$(submit "$(case_json cancel-1 8 "$t_end.0" 1.0)")" "$(submit "$(case_json cancel-2 8 "$t_end.0" 1.0)")")
array=$(SHEARFLOW_IDLE_EXIT=30 workers --job-name=cancelled --array=0-1)
both_running() {
    for id in "${cancelled[@]}"; do
        [ "$(run_field "$id" 'if .state == "running" then .progress.step // 0 else 0 end')" -gt 0 ] || return 1
    done
}
wait_until 60 "both runs running" both_running
scancel "$array"
wait_until 40 "the cancelled array's tasks exited" job_gone "$array"
for id in "${cancelled[@]}"; do
    state_is "$id" queued || fail "run $id is $(run_field "$id" .state) after scancel"
    [ "$(run_field "$id" '.attempts[0].exit')" = released ] ||
        fail "run $id: attempt not released (exit $(run_field "$id" '.attempts[0].exit'))"
done
echo "3. scancel of a running array: both runs released at once, none leased ($(($(date +%s) - T3)) s)"
echo "slurm test passed in $(($(date +%s) - T0)) s"
