#!/usr/bin/env python3
"""The paper's spheroid tumbling in the flow-gradient plane: its period against cells (issue 3).

    SHEARFLOW_BIN=... THREADS=1 [KERNEL=roma3] [SPACING=0.5] python3 validation/tumbling.py run 40 56 72
    python3 validation/tumbling.py table

The case is that of the ignored test `the_paper_spheroid_tumbling_period_against_cells`
(runner/tests/particles.rs): a = 1/6, b = 1/24 (aspect ratio 4), centre fixed at the
mid-plane, p0 = (1, 0, 0) along the flow, Newtonian, Re = 0.5, `dt = "auto"` (the
particle-coupling limit), t = 16, samples every 0.02. The period is twice the time the
unwrapped phi = atan2(p_y, p_x) takes to turn clockwise by pi, interpolated linearly between
samples, as in the test. Each run goes to validation/runs/tumbling-<cells>/ (ignored) and its
result to validation/results/tumbling/tumbling-<cells>.json (committed); `table` prints them all with
Jeffery's 2 pi (r + 1/r) = 26.704 beside them, one table per transfer kernel. KERNEL sets
`numerics.transfer_kernel` (trilinear, the paper's, unless set); the runs of another kernel are
named tumbling-<kernel>-<cells>. SPACING sets `numerics.lagrangian_spacing` (in units of h, 1
unless set); runs at another spacing carry `-s<spacing>` at the end of their name. Standard
library only.
"""
import json
import math
import os
import pathlib
import re
import subprocess
import sys
import time

from archive import provenance_meta
from orbit_constant import rows_of, turn

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
RUNS = HERE / "runs"
ARCHIVE = HERE / "results" / "tumbling"
JEFFERY = 2.0 * math.pi * (4.0 + 0.25)

CASE = """name = "tumbling-{cells}"
[flow]
re = 0.5
[fluid]
model = "newtonian"
[numerics]
cells = {cells}{kernel_line}
[run]
t_end = 16
sample_every = 0.02
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = [0.5, 0.0, 0.5]
orientation = [1, 0, 0]
motion = "fixed-center"
"""


def half_turn_time(path):
    """When phi has turned clockwise by pi (linear interpolation between samples), or None."""
    after = turn(rows_of(path), math.pi)
    return after[0] if after else None


def run_name(cells, kernel, spacing=1.0):
    name = f"tumbling-{cells}" if kernel == "trilinear" else f"tumbling-{kernel}-{cells}"
    return name if spacing == 1.0 else f"{name}-s{spacing:g}"


def run(cells, kernel, spacing=1.0):
    name = run_name(cells, kernel, spacing)
    out = RUNS / name
    out.mkdir(parents=True, exist_ok=True)
    kernel_line = "" if kernel == "trilinear" else f'\ntransfer_kernel = "{kernel}"'
    if spacing != 1.0:
        kernel_line += f"\nlagrangian_spacing = {spacing:g}"
    (out / "case.toml").write_text(CASE.format(cells=cells, kernel_line=kernel_line).replace(
        'name = "tumbling-{cells}"'.format(cells=cells), f'name = "{name}"'))
    binary = os.environ.get("SHEARFLOW_BIN", str(ROOT / "target/release/shearflow"))
    cmd = [binary, "run", "--quiet"]
    if os.environ.get("THREADS"):
        cmd += ["--threads", os.environ["THREADS"]]
    cmd += ["--out", str(out), str(out / "case.toml")]
    start = time.time()
    with open(out / "log.txt", "w") as log:
        subprocess.run(cmd, stdout=log, stderr=subprocess.STDOUT, check=True)
    (out / "wall_seconds").write_text(f"{time.time() - start:.1f}\n")
    half = half_turn_time(out / "particles.csv")
    result = {
        "cells": cells,
        "kernel": kernel,
        "spacing": spacing,
        "b_in_cells": cells / 24.0,
        "lagrangian_nodes": int(re.search(r"(\d+) Lagrangian nodes", (out / "log.txt").read_text()).group(1)),
        "period": 2.0 * half if half is not None else None,
        "vs_jeffery": 2.0 * half / JEFFERY - 1.0 if half is not None else None,
        **provenance_meta(out),
    }
    ARCHIVE.mkdir(parents=True, exist_ok=True)
    (ARCHIVE / f"{name}.json").write_text(json.dumps(result, indent=1, sort_keys=True) + "\n")
    print(json.dumps(result, sort_keys=True))


def table():
    every = [json.loads(p.read_text()) for p in ARCHIVE.glob("tumbling-*.json")]
    for kernel in ("trilinear", "roma3", "peskin4"):
        for spacing in sorted({r.get("spacing", 1.0) for r in every}, reverse=True):
            rows = sorted(
                (r for r in every if r.get("kernel", "trilinear") == kernel and r.get("spacing", 1.0) == spacing),
                key=lambda r: r["cells"],
            )
            if rows:
                print(f"\n{kernel}, node spacing {spacing:g} h:\n")
                kernel_table(rows)


def kernel_table(rows):
    print("| cells | b in cells | Lagrangian nodes | period | vs Jeffery 26.704 | dt (binding) | steps | wall s (threads) |")
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['cells']} | {r['b_in_cells']:.2f} | {r['lagrangian_nodes']} | {r['period']:.3f} | {100 * r['vs_jeffery']:+.1f} % "
            f"| {r['dt']:.3g} ({r['binding']}) | {r['steps']} | {r['wall']:.0f} ({r['threads']}) |"
        )
    fit(rows)


def fit(rows):
    """Least-squares T(h) = T_inf + c h^k, k = 1 and 2, over the grids with b >= 2 h."""
    pts = [(1.0 / r["cells"], r["period"]) for r in rows if r["b_in_cells"] >= 2.0 and r["period"]]
    if len(pts) < 3:
        return
    for k in (1, 2):
        xs = [h**k for h, _ in pts]
        ys = [t for _, t in pts]
        n = len(pts)
        mx, my = sum(xs) / n, sum(ys) / n
        c = sum((x - mx) * (y - my) for x, y in zip(xs, ys)) / sum((x - mx) ** 2 for x in xs)
        t_inf = my - c * mx
        rms = math.sqrt(sum((y - t_inf - c * x) ** 2 for x, y in zip(xs, ys)) / (n - 2))
        print(
            f"fit T = T_inf + c h^{k} over {n} grids with b >= 2 h: T_inf = {t_inf:.3f} "
            f"({100 * (t_inf / JEFFERY - 1):+.1f} % from Jeffery), residual rms {rms:.3f}"
        )


if __name__ == "__main__":
    if sys.argv[1:2] == ["run"]:
        for c in sys.argv[2:]:
            run(int(c), os.environ.get("KERNEL", "trilinear"), float(os.environ.get("SPACING", "1")))
    elif sys.argv[1:2] == ["table"]:
        table()
    else:
        sys.exit(__doc__)
