#!/usr/bin/env bash
# Runs the paper's single-spheroid validation cases (issue 3) with the release binary, without
# the service (validation/campaign.py runs them through it), and records each run's wall time. Long: minutes to hours per case; run by hand, not in CI.
#
#   validation/run.sh fig3 CELLS [DE ...]      mid-plane spheroid, centre fixed (paper Fig. 3)
#   validation/run.sh fig3-p0 CELLS [DE ...]   same, started from p0 = (0, 0.95, 0.31)
#   validation/run.sh fig45 CELLS [DE ...]     free spheroid from (0.5, 0.2, 0.5) (Figs. 4-5)
#
# Outputs go to validation/runs/<set>-<cells>-de<DE>/ (ignored by git: checkpoints, hundreds
# of MB); a finished run's particle series and metadata are archived at once into
# validation/results/ (committed, validation/archive.py), from which validation/analyze.py
# makes the tables and plots of docs/validation.md. THREADS (default: all cores)
# and T_END override the defaults; a finished run (provenance.json with outcome `completed`)
# is skipped, and an unfinished one with checkpoints (a run interrupted or killed) is resumed
# from its newest checkpoint (bit-identical to an uninterrupted run). The wall time of a
# resumed run is that of its last segment; the file `resumed` records from which
# checkpoint (step, t). Queues may run side by side over the same list: a run being computed
# by one (DIR/.lock held) is skipped by the others.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
root="$(dirname "$here")"
set_name="$1"; cells="$2"; shift 2
# the cases themselves come from validation/campaign.py (one generator for both ways of running)
case "$set_name" in
  fig3)    des=("${@:-0 1 1.5 1.8 2.0 2.7 3 4}"); t_end="${T_END:-200}";;
  fig3-p0) des=("${@:-1.5 2.7}");                 t_end="${T_END:-200}";;
  fig45)   des=("${@:-0.1 1 3}");                 t_end="${T_END:-100}";;
  *) echo "unknown set $set_name (fig3 | fig3-p0 | fig45)" >&2; exit 2;;
esac
# shellcheck disable=SC2206
des=(${des[*]})
bin="${SHEARFLOW_BIN:-$root/target/release/shearflow}"
if [[ ! -x "$bin" ]]; then
  (cd "$root" && cargo build --release -p shearflow)
fi
mkdir -p "$here/runs"
for de in "${des[@]}"; do
  name="$set_name-$cells-de$de"
  dir="$here/runs/$name"
  mkdir -p "$dir"
  # one process per run: several queues may share a list (the lock goes with the process)
  exec {lock}> "$dir/.lock"
  if ! flock -n "$lock"; then
    echo "$name: running in another queue"; exec {lock}>&-; continue
  fi
  # done: a provenance.json whose outcome is `completed` (an interrupted run writes one too)
  if [[ -f "$dir/provenance.json" ]] && python3 -c 'import json, sys
sys.exit(json.load(open(sys.argv[1]))["outcome"]["outcome"] != "completed")' "$dir/provenance.json"; then
    echo "$name: done already"; exec {lock}>&-; continue
  fi
  resume=()
  if compgen -G "$dir/checkpoints/*" > /dev/null; then
    resume=(--resume)
  fi
  python3 "$here/campaign.py" case "$set_name" "$cells" "$de" "$t_end" > "$dir/case.toml"
  start=$(date +%s.%N)
  "$bin" run --quiet ${THREADS:+--threads "$THREADS"} "${resume[@]}" --out "$dir" "$dir/case.toml" >> "$dir/log.txt" 2>&1 || true
  end=$(date +%s.%N)
  if [[ ${#resume[@]} -gt 0 ]]; then
    grep -o 'resuming from .*' "$dir/log.txt" | tail -n 1 > "$dir/resumed" || true
  fi
  python3 -c "print(f'{$end - $start:.1f}')" > "$dir/wall_seconds"
  python3 "$here/archive.py" "$dir" || true
  echo "$name: $(tail -1 "$dir/log.txt") ($(cat "$dir/wall_seconds") s)"
  exec {lock}>&-
done
