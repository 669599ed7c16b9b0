#!/usr/bin/env python3
"""The Lagrangian node set's moment-equivalent spheroid against cells (issue 13 §3).

    python3 validation/node_moments.py [--spacing S] [CELLS ...]

The solver places the nodes of a spheroid on the cell-centred lattice of spacing h inside it
(`Spheroid::nodes`, solver/src/particles/ellipsoid.rs: offsets (i + 1/2) h, every node with
(x/a)² + (y/b)² + (z/b)² <= 1, equal weights). This script builds the same set for the paper's
spheroid (a = 1/6, b = 1/24) and gives the spheroid with the same second moments, each node
standing for a cube of side h: a_eff = sqrt(5 (<x²> + h²/12)), b_eff likewise from <y²>,
their ratio r_eff and Jeffery's period 2 pi (r_eff + 1/r_eff) for it, beside the tumbling
periods measured by validation/tumbling.py (validation/results/tumbling/). --spacing gives the
node spacing in units of h (the case's `numerics.lagrangian_spacing`, 1 by default).
Standard library only.
"""
import json
import math
import pathlib
import sys

A, B = 1.0 / 6.0, 1.0 / 24.0
JEFFERY = 2.0 * math.pi * (4.0 + 0.25)
RESULTS = pathlib.Path(__file__).resolve().parent / "results" / "tumbling"


def equivalent(cells, spacing=1.0):
    h = spacing / cells
    na, nb = math.ceil(A / h) + 1, math.ceil(B / h) + 1
    c = lambda i: (i + 0.5) * h
    pts = [
        (c(i), c(j), c(k))
        for i in range(-na, na)
        for j in range(-nb, nb)
        for k in range(-nb, nb)
        if (c(i) / A) ** 2 + (c(j) / B) ** 2 + (c(k) / B) ** 2 <= 1.0
    ]
    n = len(pts)
    sx = sum(p[0] ** 2 for p in pts) / n + h * h / 12.0
    sy = sum(p[1] ** 2 for p in pts) / n + h * h / 12.0
    a_eff, b_eff = math.sqrt(5.0 * sx), math.sqrt(5.0 * sy)
    r = a_eff / b_eff
    return n, a_eff / A, b_eff / B, r, 2.0 * math.pi * (r + 1.0 / r)


def measured(cells, kernel, spacing):
    name = f"tumbling-{cells}" if kernel == "trilinear" else f"tumbling-{kernel}-{cells}"
    name = name if spacing == 1.0 else f"{name}-s{spacing:g}"
    path = RESULTS / f"{name}.json"
    if not path.exists():
        return "–"
    return f"{100.0 * json.loads(path.read_text())['vs_jeffery']:+.1f} %"


def main(argv):
    argv = list(argv)
    spacing = 1.0
    if "--spacing" in argv:
        i = argv.index("--spacing")
        spacing = float(argv[i + 1])
        del argv[i : i + 2]
    grids = [int(c) for c in argv] or [32, 40, 48, 56, 64, 72, 80, 96, 128]
    print("| cells | nodes | a_eff/a | b_eff/b | r_eff | Jeffery(r_eff) vs Jeffery(4) | measured: trilinear | roma3 | peskin4 |")
    print("|---|---|---|---|---|---|---|---|---|")
    for cells in grids:
        n, ra, rb, r, t = equivalent(cells, spacing)
        print(f"| {cells} | {n} | {ra:.3f} | {rb:.3f} | {r:.3f} | {100.0 * (t / JEFFERY - 1.0):+.1f} % | "
              f"{measured(cells, 'trilinear', spacing)} | {measured(cells, 'roma3', spacing)} | "
              f"{measured(cells, 'peskin4', spacing)} |")


if __name__ == "__main__":
    main(sys.argv[1:])
