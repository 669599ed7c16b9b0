#!/usr/bin/env bash
# Field snapshots for ParaView: runs a small Giesekus case with a spheroid and [output], then
# reads every .vti/.vtp back with VTK's own XML readers (PyPI's `vtk`, in a venv outside the
# clone) and checks them against profiles.csv, series.csv, particles.csv and the exact initial
# state (.ci/fields_readback.py).
#
# Usage: .ci/fields.sh [path to the shearflow binary]
set -euo pipefail
cd "$(dirname "$0")/.."
export CARGO_TARGET_DIR="${CARGO_TARGET_DIR:-$HOME/.cache/shearflow/target}"
BIN="${1:-$CARGO_TARGET_DIR/release/shearflow}"
[ -x "$BIN" ] || cargo build --release -p shearflow
VENV="${FIELDS_VENV:-$HOME/.cache/shearflow/vtk-venv}"
if ! "$VENV/bin/python" -c "import vtkmodules, numpy" 2>/dev/null; then
    python3 -m venv "$VENV"
    "$VENV/bin/pip" install --quiet "vtk>=9.3,<10" numpy
fi
DIR="$(mktemp -d)"
trap 'rm -rf "$DIR"' EXIT
cat > "$DIR/case.toml" <<'CASE'
name = "fields-readback"
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = 1
alpha = 0.2
eta_r = 0.091
[numerics]
cells = 16
[run]
t_end = 0.2
sample_every = 0.05
[output]
fields_every = 0.1
profiles_every = 0.1
[[particles]]
a = 0.25
b = 0.125
position = [0.5, 0.0, 0.5]
orientation = [1.0, 1.0, 0.0]
motion = "free"
CASE
"$BIN" run "$DIR/case.toml" --out "$DIR/out" > "$DIR/run.log" 2>&1 || { cat "$DIR/run.log"; exit 1; }
"$VENV/bin/python" .ci/fields_readback.py "$DIR/out"
