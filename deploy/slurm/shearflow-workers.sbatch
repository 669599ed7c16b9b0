#!/bin/bash
# shearflow workers as a Slurm job array: each array task is one `shearflow worker` that
# leases runs from the server (SHEARFLOW_SERVER, a worker token in SHEARFLOW_TOKEN) one after
# the other and exits when the queue has stayed empty for SHEARFLOW_IDLE_EXIT seconds.
#
#   sbatch --export=ALL,SHEARFLOW_SERVER=https://shearflow.lab:8640 deploy/slurm/shearflow-workers.sbatch
#
# Before the time limit it checkpoints its run and releases it (a release, not a failure):
# the run is queued again and the next worker, in this array or any other, resumes it bit for
# bit. Two ways lead there, whichever comes first:
#   * `--signal=B:USR1@120`: Slurm sends SIGUSR1 to the batch shell about 120 s before the
#     limit (up to 60 s earlier: Slurm's event resolution); the shell is the worker (`exec`).
#   * `--deadline`: the job's end time (squeue %e) less SHEARFLOW_DEADLINE_MARGIN seconds.
# scancel (SIGTERM) does the same at once. With `--requeue` a requeued task (node failure,
# preemption) simply starts a fresh worker: every run's state lives on the server, which
# fences each write with the lease token, so a worker that lost its node can write nothing.
#
#SBATCH --job-name=shearflow-workers
#SBATCH --array=0-3
#SBATCH --cpus-per-task=4
#SBATCH --mem=16G
#SBATCH --time=08:00:00
#SBATCH --signal=B:USR1@120
#SBATCH --requeue
#SBATCH --output=shearflow-worker-%A_%a.out
#
# For a GPU partition (later: the solver has no GPU path yet), replace the resource lines:
##SBATCH --partition=gpu
##SBATCH --gres=gpu:1
##SBATCH --cpus-per-task=8
##SBATCH --mem=64G

set -euo pipefail
: "${SHEARFLOW_SERVER:?set SHEARFLOW_SERVER to the server URL}"
BIN="${SHEARFLOW_BIN:-shearflow}"
IDLE_EXIT="${SHEARFLOW_IDLE_EXIT:-300}"
MARGIN="${SHEARFLOW_DEADLINE_MARGIN:-120}"

# One solver thread per allocated CPU.
export RAYON_NUM_THREADS="${SLURM_CPUS_PER_TASK:-1}"
# The memory of the allocation (MB), announced so that the server leases only runs that fit.
mem_mb="${SLURM_MEM_PER_NODE:-}"
if [ -z "$mem_mb" ] && [ -n "${SLURM_MEM_PER_CPU:-}" ]; then
    mem_mb=$((SLURM_MEM_PER_CPU * ${SLURM_CPUS_PER_TASK:-1}))
fi
args=(worker --idle-exit "$IDLE_EXIT")
if [ -n "$mem_mb" ] && [ "$mem_mb" -gt 0 ]; then
    args+=(--memory-gib "$(awk -v m="$mem_mb" 'BEGIN { printf "%.3f", m / 1024 }')")
fi
# The deadline: the job's end time less the margin (none for a job without a time limit).
end="$(squeue -h -j "${SLURM_JOB_ID:?not in a Slurm job}" -o %e 2>/dev/null || true)"
if end_s="$(date -d "$end" +%s 2>/dev/null)"; then
    left=$((end_s - MARGIN - $(date +%s)))
    [ "$left" -gt 0 ] || { echo "less than ${MARGIN} s left in the job: not starting" >&2; exit 0; }
    args+=(--deadline "$left")
fi
# Runs write their outputs under node-local scratch until they are uploaded.
args+=(--work-dir "${TMPDIR:-/tmp}/shearflow-${SLURM_JOB_ID}")
echo "task ${SLURM_ARRAY_TASK_ID:-0} of job ${SLURM_ARRAY_JOB_ID:-$SLURM_JOB_ID} on $(hostname): $BIN ${args[*]}" >&2
exec "$BIN" "${args[@]}"
