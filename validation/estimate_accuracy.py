#!/usr/bin/env python3
"""Accuracy of `shearflow estimate`: actual / estimated wall time on twelve short cases.

The cases span the three fluid models, 16 to 96 cells and 0 or 1 particle (issue 17 §3), and
two use the log-conformation formulation (`fluid.formulation = "log"`).
The script calibrates this machine once (`shearflow bench --calibrate`, into OUT), then runs
each case with `shearflow run` and reads its `provenance.json`, which records the estimate
(for that calibration) beside the actual wall time. It prints a Markdown table with the load
(`uptime`) before and after.

    python3 validation/estimate_accuracy.py [--bin target/release/shearflow] [--out DIR]
        [--threads 1] [--calibration FILE] [--only NAME,NAME] [--repeats 3]

Each case is short: a few hundred steps on the small grids, a few on 96 cells. The target
(docs/performance.md) is 0.75 <= actual / estimate <= 1.33 for every case. Each case runs
`--repeats` times: the calibration is the minimum of timed blocks, so the run's minimum wall
time is the figure it predicts, and the table gives the median beside it (on a shared machine
one run's wall time varies by more than the band: 0.52-0.85 s for the same 0.6 s case).
"""

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

# (name, model, cells, particle, steps): particle "paper" is the paper's spheroid
# (a = 1/6, b = 1/24, b = 1 h at 24 cells), "big" a = 1/4, b = 1/8 (2 h at 16 cells).
CASES = [
    ("newtonian-16", "newtonian", 16, None, 400),
    ("oldroyd-b-16", "oldroyd-b", 16, None, 400),
    ("giesekus-16-particle", "giesekus", 16, "big", 300),
    ("newtonian-32-particle", "newtonian", 32, "paper", 300),
    ("giesekus-32", "giesekus", 32, None, 300),
    ("oldroyd-b-48-particle", "oldroyd-b", 48, "paper", 100),
    ("giesekus-64", "giesekus", 64, None, 40),
    ("newtonian-64-particle", "newtonian", 64, "paper", 40),
    ("giesekus-96-particle", "giesekus", 96, "paper", 6),
    ("newtonian-96", "newtonian", 96, None, 6),
    # the log-conformation formulation (its own calibration points, `log_points`)
    ("giesekus-log-32", "giesekus-log", 32, None, 100),
    ("oldroyd-b-log-48-particle", "oldroyd-b-log", 48, "paper", 30),
]

PARTICLES = {
    "paper": (1.0 / 6.0, 1.0 / 24.0),
    "big": (0.25, 0.125),
}


def case_toml(name, model, cells, particle, t_end):
    fluid = {
        "newtonian": 'model = "newtonian"',
        "oldroyd-b": 'model = "oldroyd-b"\nde = 1.0\neta_r = 0.091',
        "giesekus": 'model = "giesekus"\nde = 1.0\nalpha = 0.2\neta_r = 0.091',
        "oldroyd-b-log": 'model = "oldroyd-b"\nde = 1.0\neta_r = 0.091\nformulation = "log"',
        "giesekus-log": 'model = "giesekus"\nde = 1.0\nalpha = 0.2\neta_r = 0.091\nformulation = "log"',
    }[model]
    text = f"""name = "{name}"
[flow]
re = 0.5
[fluid]
{fluid}
[numerics]
cells = {cells}
dt = "auto"
[run]
t_end = {t_end!r}
sample_every = {t_end / 10!r}
checkpoint_every = {t_end / 2!r}
"""
    if particle:
        a, b = PARTICLES[particle]
        text += f"""[[particles]]
a = {a!r}
b = {b!r}
position = [0.5, 0.0, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "free"
"""
    return text


def uptime():
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/release/shearflow")
    ap.add_argument("--out", default=None)
    ap.add_argument("--threads", default="1")
    ap.add_argument("--calibration", default=None, help="use this calibration, do not measure")
    ap.add_argument("--only", default=None, help="comma-separated case names (default: all)")
    ap.add_argument("--repeats", type=int, default=3, help="runs per case (min and median)")
    args = ap.parse_args()
    only = set(args.only.split(",")) if args.only else None
    unknown = (only or set()) - {c[0] for c in CASES}
    if unknown:
        sys.exit(f"unknown cases: {sorted(unknown)}")
    out = Path(args.out or tempfile.mkdtemp(prefix="estimate-accuracy-"))
    out.mkdir(parents=True, exist_ok=True)
    exe = [args.bin, "--threads", args.threads]
    calibration = Path(args.calibration) if args.calibration else out / "calibration.json"
    env = dict(os.environ, SHEARFLOW_CALIBRATION=str(calibration))
    print(f"<!-- before: {uptime()} -->")
    if not args.calibration:
        subprocess.run(exe + ["bench", "--calibrate", "--calibration", str(calibration)],
                       check=True, env=env, stdout=sys.stderr)
    rows = []
    for name, model, cells, particle, steps in CASES:
        if only is not None and name not in only:
            continue
        path = out / f"{name}.toml"
        # the step of this grid: estimate a unit t_end, then scale to the wanted steps
        path.write_text(case_toml(name, model, cells, particle, 1.0))
        probe = json.loads(subprocess.run(exe + ["estimate", str(path), "--json"], check=True,
                                          env=env, capture_output=True, text=True).stdout)
        t_end = steps / probe["steps"]
        path.write_text(case_toml(name, model, cells, particle, t_end))
        run_dir = out / name
        walls = []
        for _ in range(max(1, args.repeats)):
            subprocess.run(exe + ["run", str(path), "--out", str(run_dir), "--quiet", "--force"],
                           check=True, env=env, stderr=subprocess.DEVNULL)
            prov = json.loads((run_dir / "provenance.json").read_text())
            walls.append(prov["wall_seconds"])
        est = prov["estimate"]
        estimated = est["wall_seconds"]
        if estimated is None:
            sys.exit(f"{name}: the run had no calibration (is {calibration} usable?)")
        actual, median = min(walls), statistics.median(walls)
        rows.append((name, model, cells, particle or "-",
                     sum(prov["plan"]["solver"].get("particle_nodes", [])), prov["steps"],
                     est["samples"], est["checkpoints"], estimated, actual, actual / estimated,
                     est["error_class"], median / estimated))
    print(f"<!-- after: {uptime()} -->")
    n = max(1, args.repeats)
    print("| case | model | cells | particle | nodes | steps | samples | checkpoints "
          f"| estimate s | actual s (min of {n}) | actual / estimate | median / estimate "
          "| error class |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r[0]} | {r[1]} | {r[2]} | {r[3]} | {r[4]} | {r[5]} | {r[6]} | {r[7]} "
              f"| {r[8]:.3f} | {r[9]:.3f} | {r[10]:.2f} | {r[12]:.2f} | {r[11]} |")
    ratios = [r[10] for r in rows]
    medians = [r[12] for r in rows]
    inside = sum(0.75 <= x <= 1.33 for x in ratios)
    print(f"\n{inside} of {len(ratios)} within 0.75-1.33 (min of {n}); range "
          f"{min(ratios):.2f}-{max(ratios):.2f}; medians {min(medians):.2f}-{max(medians):.2f}")
    return 0 if inside == len(ratios) else 1


if __name__ == "__main__":
    sys.exit(main())
