#!/usr/bin/env python3
"""Error against cost for each knob a user can turn (issue 17 §1): docs/accuracy.md.

    python3 validation/accuracy.py run         # the cheap exact-answer runs (minutes), archived
    python3 validation/accuracy.py arithmetic  # Fig. 3 at 64 cells, f64 and f32 (~12 min)
    python3 validation/accuracy.py orbit       # the orbit constant per knob (13 runs, minutes)
    python3 validation/accuracy.py table       # the table (Markdown, stdout) and the plot

`run` runs, with the release binary (SHEARFLOW_BIN, default target/release/shearflow, one
thread: THREADS), the cases whose exact answer is known and which take seconds: the Newtonian
start-up against its series, the Giesekus start-up against the finest grid, the spin of a
sphere at the mid-plane against ½. Each run's error, steps and measured wall time go to
validation/results/accuracy/NAME.json (committed). `orbit` runs the spheroid whose Jeffery
orbit leaves the flow–gradient plane, whose orbit constant C is conserved in Stokes flow,
once per knob (cells, Δt as ν_s Δt/h², nodes h/2 apart, the transfer kernel) and archives C
after one orbit (validation/orbit_constant.py's arithmetic) in the same folder.

`table` adds the archived long runs: the in-plane tumbling period of the paper's spheroid
against Jeffery's (validation/results/tumbling/, per kernel and node spacing) and the first
30 time units of Fig. 3 at De = 1, 2 and 3 against the finest grid (validation/results/fig3-*).
Each row states its cost twice: the wall time the run measured (on a shared machine, so
loaded, and from several sessions), and the *calibrated* cost, cells × steps × the ns per
cell and step that `shearflow bench` measured on a quiet machine for that model
(validation/results/accuracy/calibration-bench.txt), which compares rows fairly. Where three
grids refine by a constant ratio, a Richardson order and the GCI (Roache's, safety factor
1.25) are given.

The plot, docs/accuracy/error-vs-cost.svg, needs matplotlib (validation/requirements.txt).
"""

import csv
import json
import math
import os
import pathlib
import re
import subprocess
import sys
import tempfile

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results"
ACC = RESULTS / "accuracy"
CALIBRATION = ACC / "calibration-bench.txt"
PLOT = ROOT / "docs" / "accuracy" / "error-vs-cost.svg"

JEFFERY_PERIOD = 26.703538  # the paper's spheroid, a/b = 4 (docs/verification.md)
RE_STARTUP = 0.5
T_NEWTONIAN = 0.05
T_GIESEKUS = 1.0


def calibration():
    """ns per cell and step, one thread, by (model, cells), from the stored bench output."""
    out = {}
    for line in CALIBRATION.read_text().splitlines():
        m = re.match(r"(newtonian|giesekus|oldroyd-b)\s+(\d+)\^3\s+1\s+\S+\s+\S+\s+(\S+)", line)
        if m:
            out[(m.group(1), int(m.group(2)))] = float(m.group(3))
    return out


def ns_per_cell(cal, model, cells):
    """The calibration of the nearest measured grid (64³ for up to 96 cells, else 128³)."""
    key = 64 if cells <= 96 else 128
    return cal[(model, key)]


# ---------------------------------------------------------------------------------- runs


def channel(cells, fluid, t_end, sample, dt='"auto"', extra=""):
    lx = 4.0 / cells
    return f"""
[domain]
lx = {lx}
lz = {lx}
[flow]
re = {RE_STARTUP}
[fluid]
{fluid}
[initial]
flow = "rest"
[numerics]
cells = {cells}
dt = {dt}
{extra}
[run]
t_end = {t_end}
sample_every = {sample}
"""


GIESEKUS = 'model = "giesekus"\nde = 1.0\nalpha = 0.2\neta_r = 0.091'


def sphere(cells):
    return f"""
[flow]
re = 0.1
[fluid]
model = "newtonian"
[numerics]
cells = {cells}
[run]
t_end = 2.0
sample_every = 0.1
[[particles]]
a = 0.125
b = 0.125
position = [0.5, 0.0, 0.5]
orientation = [1, 0, 0]
motion = "free"
"""


NEWTONIAN = 'model = "newtonian"'
# The Newtonian start-up is over by t ~ Re/(2π)² = 0.013: at the auto step (the advective
# limit, h/2) it takes 2 steps to t = 0.05 at 16 cells, so the cells knob is measured at a
# fixed small step (1e-4: 500 steps) and the step knob on its own at 64 cells.
NEWTONIAN_DTS = (5e-3, 2.5e-3, 1e-3, 5e-4, 2.5e-4, 1e-4)
CASES = (
    [(f"startup-newtonian-{n}", "newtonian", n,
      channel(n, NEWTONIAN, T_NEWTONIAN, 0.01, dt="1e-4")) for n in (16, 32, 64, 128)]
    + [(f"startup-newtonian-64-dt{dt:g}", "newtonian", 64,
        channel(64, NEWTONIAN, T_NEWTONIAN, 0.01, dt=repr(dt))) for dt in NEWTONIAN_DTS]
    + [(f"startup-giesekus-{n}", "giesekus", n, channel(n, GIESEKUS, T_GIESEKUS, 0.05))
       for n in (16, 32, 64, 128, 256)]
    + [(f"sphere-spin-{n}", "newtonian", n, sphere(n)) for n in (16, 24, 32, 48)]
    # the conformation arithmetic as the knob: the same start-ups in f32
    + [(f"startup-giesekus-{n}-f32", "giesekus", n,
        channel(n, GIESEKUS, T_GIESEKUS, 0.05, extra='conformation_arithmetic = "f32"'))
       for n in (32, 64, 128)]
)
ARITHMETICS = ("f64", "f32")

# The orbit out of the flow–gradient plane (docs/verification.md): a = 0.125, b = 0.05
# (r = 2.5), centre fixed, p0 = (0, 0.31, 0.95), Newtonian at Re = 0.5, in the half box
# 0.5 × 1 × 0.5 (the full box gives the same drift at 32 cells, 0.3434 against 0.3433); the
# orbit constant C after one turn of φ against its start, the knobs one at a time.
R_ORBIT = 2.5
NU_ORBIT = 1.0 / 0.5  # ν_s = η_r / Re


def orbit_case(cells, dt='"auto"', extra=""):
    return f"""
[domain]
lx = 0.5
lz = 0.5
[flow]
re = 0.5
[fluid]
model = "newtonian"
[numerics]
cells = {cells}
dt = {dt}{extra}
[run]
t_end = 21.0
sample_every = 0.02
[[particles]]
a = 0.125
b = 0.05
position = [0.25, 0.0, 0.25]
orientation = [0.0, 0.31, 0.95]
motion = "fixed-center"
"""


# ν_s Δt/h² at 32 cells (the auto step sits at 4.55; 16.384 is the paper's 128-cell ratio)
ORBIT_RATIOS = (2.5, 5.0, 10.0, 16.384, 20.0)
ORBIT_CASES = (
    [(f"orbit-{n}", n, "grid", orbit_case(n)) for n in (32, 48, 56, 64)]
    + [(f"orbit-32-ratio{q:g}", 32, "dt", orbit_case(32, dt=repr(q / (NU_ORBIT * 32 ** 2))))
       for q in ORBIT_RATIOS]
    + [(f"orbit-{n}-s0.5", n, "spacing", orbit_case(n, extra="\nlagrangian_spacing = 0.5"))
       for n in (32, 48)]
    + [(f"orbit-32-{k}", 32, "kernel", orbit_case(32, extra=f'\ntransfer_kernel = "{k}"'))
       for k in ("roma3", "peskin4")]
)


def fig3_case(cells, de, t_end, arithmetic):
    """The Fig. 3 case (the paper's spheroid, centre fixed, p0 = (0, 0.31, 0.95)) at dt = auto."""
    return f"""
name = "fig3-{cells}-de{de}-t{t_end}-{arithmetic}"
[flow]
re = 0.5
[fluid]
model = "giesekus"
de = {de}
alpha = 0.2
eta_r = 0.091
[numerics]
cells = {cells}
conformation_arithmetic = "{arithmetic}"
[run]
t_end = {t_end}
sample_every = 0.25
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = [0.5, 0.0, 0.5]
orientation = [0.0, 0.31, 0.95]
motion = "fixed-center"
"""


def rows(path):
    with open(path) as f:
        return list(csv.DictReader(f))


def run_in(binary, toml, tmp):
    """Runs the case `toml` with `binary` (THREADS threads, default 1) in the folder `tmp`;
    returns the output directory."""
    case = pathlib.Path(tmp) / "case.toml"
    case.write_text(toml)
    out = pathlib.Path(tmp) / "out"
    env = dict(os.environ, RAYON_NUM_THREADS=os.environ.get("THREADS", "1"))
    subprocess.run([binary, "run", str(case), "--out", str(out), "--quiet"],
                   check=True, env=env, stdout=subprocess.DEVNULL)
    return out


def run_case(binary, name, model, cells, toml):
    with tempfile.TemporaryDirectory() as tmp:
        out = run_in(binary, toml, tmp)
        prov = json.loads((out / "provenance.json").read_text())
        series = rows(out / "series.csv")
        particles = rows(out / "particles.csv") if (out / "particles.csv").exists() else None
    last = series[-1]
    rec = {
        "name": name,
        "model": model,
        "cells": cells,
        "steps": int(last["step"]),
        "t": float(last["t"]),
        "wall": prov.get("wall_seconds"),
        "commit": prov.get("build", {}).get("git_commit"),
        "dirty": prov.get("build", {}).get("git_dirty"),
        "cpu": prov.get("host", {}).get("cpu_model"),
        "simd": prov.get("host", {}).get("simd"),
        "threads": prov.get("threads"),
        "load": os.getloadavg()[0],
        "total_cells": cells * cells * cells if name.startswith("sphere") else 16 * cells,
    }
    if name.startswith("startup"):
        rec["wall_shear_stress"] = float(last["wall_shear_stress"])
        rec["n1"] = float(last["n1"])
    else:
        rec["omega_z"] = float(particles[-1]["wz"])
    return rec


def arithmetic():
    """Fig. 3 at De = 3 on 64 cells to t = 30 in each arithmetic, one after the other on the
    same thread (pin it: `taskset -c 1`), archived with the p_z series."""
    binary = os.environ.get("SHEARFLOW_BIN", str(ROOT / "target" / "release" / "shearflow"))
    ACC.mkdir(parents=True, exist_ok=True)
    for a in ARITHMETICS:
        name = f"fig3-64-de3-t30-{a}"
        with tempfile.TemporaryDirectory() as tmp:
            out = run_in(binary, fig3_case(64, 3, 30, a), tmp)
            rec = fig3_record(name, out)
        (ACC / f"{name}.json").write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
        print(name, rec["steps"], rec["wall"])


def fig3_record(name, out):
    """The archive record of a Fig. 3 run's output directory: provenance and p(t)."""
    prov = json.loads((out / "provenance.json").read_text())
    parts = rows(out / "particles.csv")
    series = rows(out / "series.csv")
    return {
        "name": name,
        "steps": int(series[-1]["step"]),
        "t": float(series[-1]["t"]),
        "wall": prov.get("wall_seconds"),
        "commit": prov.get("build", {}).get("git_commit"),
        "dirty": prov.get("build", {}).get("git_dirty"),
        "cpu": prov.get("host", {}).get("cpu_model"),
        "threads": prov.get("threads"),
        "load": os.getloadavg()[0],
        "p": [[float(r["t"]), float(r["px"]), float(r["py"]), float(r["pz"])] for r in parts],
    }


def orbit():
    """The orbit-constant knob table's runs (ORBIT_CASES), archived with C, the period and
    the drift (the arithmetic of validation/orbit_constant.py)."""
    import orbit_constant

    binary = os.environ.get("SHEARFLOW_BIN", str(ROOT / "target" / "release" / "shearflow"))
    ACC.mkdir(parents=True, exist_ok=True)
    for name, cells, knob, toml in ORBIT_CASES:
        with tempfile.TemporaryDirectory() as tmp:
            out = run_in(binary, toml, tmp)
            prov = json.loads((out / "provenance.json").read_text())
            series = rows(out / "series.csv")
            parts = orbit_constant.rows_of(out / "particles.csv")
        c0 = orbit_constant.c_of(parts[0][5:8], R_ORBIT)
        after = orbit_constant.turn(parts, 2 * math.pi)
        rec = {
            "name": name, "cells": cells, "knob": knob,
            "dt": prov["plan"]["model"]["dt"],
            "steps": int(series[-1]["step"]),
            "wall": prov.get("wall_seconds"),
            "commit": prov.get("build", {}).get("git_commit"),
            "dirty": prov.get("build", {}).get("git_dirty"),
            "cpu": prov.get("host", {}).get("cpu_model"),
            "threads": prov.get("threads"),
            "load": os.getloadavg()[0],
            "total_cells": (cells // 2) * cells * (cells // 2),
            "c0": c0,
            "period": after[0] if after else None,
            "c1": orbit_constant.c_of(after[1], R_ORBIT) if after else None,
        }
        (ACC / f"{name}.json").write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
        print(name, rec["dt"], rec["period"], rec["c1"], rec["wall"])


def run():
    binary = os.environ.get("SHEARFLOW_BIN", str(ROOT / "target" / "release" / "shearflow"))
    ACC.mkdir(parents=True, exist_ok=True)
    for name, model, cells, toml in CASES:
        rec = run_case(binary, name, model, cells, toml)
        (ACC / f"{name}.json").write_text(json.dumps(rec, indent=1, sort_keys=True) + "\n")
        print(name, rec.get("wall_shear_stress", rec.get("omega_z")), rec["steps"], rec["wall"])


# --------------------------------------------------------------------------------- table


def newtonian_wall_stress(t, re=RE_STARTUP, terms=4000):
    """Exact wall shear stress of the Couette start-up from rest (walls at ±½ moving at ±½):
    u = y + Σ (−1)ⁿ/(nπ) sin(2nπy) e^{−(2nπ)² t/Re}, so ∂u/∂y at y = ½ is
    1 + 2 Σ e^{−(2nπ)² t/Re}."""
    return 1.0 + 2.0 * sum(math.exp(-((2 * n * math.pi) ** 2) * t / re) for n in range(1, terms))


def richardson(f_coarse, f_mid, f_fine, r):
    """Observed order and the fine grid's GCI (safety 1.25), or None where not monotone: three
    grids refined by one constant ratio r (richardson_ratios with both ratios r)."""
    est = richardson_ratios(f_coarse, f_mid, f_fine, r, r)
    return None if est is None else (est[0], est[2])

def load_acc(name):
    return json.loads((ACC / f"{name}.json").read_text())


def calibrated_seconds(cal, model, cells, total_cells, steps):
    return total_cells * steps * ns_per_cell(cal, model, cells) * 1e-9


def fig3_grids(de):
    """The default-numerics Fig. 3 runs at one De for the grid comparison, coarsest first:
    (name, metadata, [(t, p_z)]), each from validation/results/ or, where no finished run
    exists, from its partial archive (validation/results/partial/)."""
    out = []
    for name in (f"fig3-32-de{de}", f"fig3-48-de{de}", f"fig3-48-de{de}-dt0.002",
                 f"fig3-64-de{de}", f"fig3-96-de{de}", f"fig3-96-de{de}-dt0.002",
                 f"fig3-128-de{de}"):
        got = archived(name)
        if got is not None:
            meta, series = got
            out.append((name, meta, [(t, pz, px) for t, px, _, pz in series]))
    return out


def interpolate(ts, ys, t):
    """ys(t) by linear interpolation between the samples (ts increasing; clamped at the ends):
    the grids sample at different steps, so a reference is read between its samples."""
    import bisect
    i = bisect.bisect_left(ts, t)
    if i <= 0:
        return ys[0]
    if i >= len(ts):
        return ys[-1]
    w = (t - ts[i - 1]) / (ts[i] - ts[i - 1])
    return ys[i - 1] + w * (ys[i] - ys[i - 1])


def richardson_ratios(f_coarse, f_mid, f_fine, r21, r32, iterations=200):
    """Observed order, extrapolated value and the fine grid's GCI (safety 1.25) from three
    grids refined by the ratios r32 (coarse to mid) and r21 (mid to fine), which may differ:
    Celik et al. (2008, J. Fluids Eng. 130, 078001), the fixed-point iteration
    p = |ln|e32/e21| + q(p)| / ln r21 with q(p) = ln((r21^p - s)/(r32^p - s)), s = sign(e32/e21).
    None where the three values are not monotone (s < 0: oscillatory convergence, no order) or
    the iteration does not settle."""
    e21, e32 = f_mid - f_fine, f_coarse - f_mid
    if e21 == 0 or e32 == 0 or e21 * e32 < 0:
        return None
    ratio = abs(e32 / e21)
    p = math.log(ratio) / math.log(r21)
    for _ in range(iterations):
        q = math.log((r21**p - 1.0) / (r32**p - 1.0))
        new = abs(math.log(ratio) + q) / math.log(r21)
        if abs(new - p) < 1e-12:
            p = new
            break
        p = new
    else:
        return None
    extrapolated = (r21**p * f_fine - f_mid) / (r21**p - 1.0)
    gci = 1.25 * abs(e21 / f_fine) / (r21**p - 1.0)
    return p, extrapolated, gci


def whole_run(name, meta):
    """Whether the archived wall time is the whole run's: a finished run never resumed from a
    checkpoint (the provenance's `resumed_from`, where the archive kept it, or the CLI runs'
    `resumed`)."""
    if meta.get("outcome") != "completed" or meta.get("resumed"):
        return False
    for folder in (RESULTS, RESULTS / "partial"):
        prov = folder / f"{name}.provenance.json"
        if prov.exists():
            return json.loads(prov.read_text()).get("resumed_from") is None
    return True


def crosses_axis(t, pz, px, t0, t1):
    """Whether the axis, oriented by p_z > 0, passes through the vorticity direction between
    t0 and t1: its signed p_x changes sign (the return of a kayak, not a turn about a tilt)."""
    sx = [x if z >= 0 else -x for ti, z, x in zip(t, pz, px) if t0 <= ti <= t1]
    return any(a * b < 0 for a, b in zip(sx, sx[1:]))


def first_swing_table(de, grids, head, lines):
    """The start-up swing of Fig. 3 per grid (analyze.first_swing: the first minimum of |p_z|
    and the return toward the vorticity axis after it), and Richardson on the three finest
    grids that have the value."""
    import analyze  # numpy: validation/requirements.txt

    swings = []
    for name, meta, series in grids:
        if "dt0.002" in name and meta["cells"] < 96:
            continue  # the step knob; the grid rows are the auto-step runs (and 96 at 0.002)
        t, pz, px = ([r[k] for r in series] for k in range(3))
        fs = analyze.first_swing(t, pz)
        # the crossing is at the maximum of |p_z|: look on to the next minimum
        until = fs["second_min"][0] if fs["second_min"] else t[-1]
        if fs["first_max"] and not crosses_axis(t, pz, px, fs["first_min"][0], until):
            # |p_z| turned short of the vorticity axis: a turn about a tilt, not a return
            fs["turned"], fs["first_max"] = fs["first_max"], None
        swings.append((meta["cells"], fs))
    head(f"Fig. 3, De = {de}: the start-up swing per grid (first minimum of |p_z|, and the "
         "maximum after it: the return toward the vorticity axis)",
         ["cells", "t of the first minimum", "\\|p_z\\| there", "t of the return",
          "\\|p_z\\| there"])
    fmt = lambda v, k: f"{v[k]:.2f}" if k == 0 else f"{v[k]:.4f}"  # noqa: E731
    for n, fs in swings:
        lo, hi = fs["first_min"], fs["first_max"]
        back = (f"{fmt(hi, 0)} | {fmt(hi, 1)}" if hi else
                f"none: turned at t = {fmt(fs['turned'], 0)} | {fmt(fs['turned'], 1)}"
                if fs.get("turned") else "– | –")
        lines.append(f"| {n} | {fmt(lo, 0) if lo else '–'} | {fmt(lo, 1) if lo else '–'} | {back} |")
    if len(swings) < 3:
        return
    (n3, s3), (n2, s2), (n1, s1) = swings[-3:]
    notes = []
    for what, key, k in (("t of the first minimum", "first_min", 0),
                         ("|p_z| at the first minimum", "first_min", 1),
                         ("t of the return", "first_max", 0)):
        if not (s1[key] and s2[key] and s3[key]):
            if key == "first_max" and any(s.get("turned") for s in (s1, s2, s3)):
                notes.append(f"{what}: none on {n1 if s1.get('turned') else n2} cells, whose axis "
                             "turns short of the vorticity axis (no order: the regime changes)")
            continue
        est = richardson_ratios(s3[key][k], s2[key][k], s1[key][k], n1 / n2, n2 / n3)
        if est is None:
            notes.append(f"{what}: not monotone on {n3}/{n2}/{n1} cells (no order)")
        else:
            p, ext, gci = est
            notes.append(f"{what}: observed order {p:.2f}, extrapolated {ext:.{2 if k == 0 else 4}f}, "
                         f"GCI of {n1} cells {100 * gci:.1f} %")
    lines.append("")
    lines.append(f"Richardson on {n3}/{n2}/{n1} cells (ratios {n2 / n3:.3g} and {n1 / n2:.3g}, "
                 "Celik et al. 2008): " + "; ".join(notes) + ". An observed order far from the "
                 "schemes' own (2 in space, 1 in time with the auto step ∝ h) says that the three "
                 "grids are not yet in the asymptotic range, and its GCI is then no error bar.")


def table():
    cal = calibration()
    points = []  # (series label, calibrated s, error) for the plot
    lines = []

    def head(title, cols):
        lines.extend(["", f"**{title}**", "", "| " + " | ".join(cols) + " |",
                      "|" + "---|" * len(cols)])

    # 1. Newtonian start-up against the series
    exact = newtonian_wall_stress(T_NEWTONIAN)
    head(f"Newtonian start-up, wall shear stress at t = {T_NEWTONIAN} (exact {exact:.6f}), "
         "Re = 0.5, Δt = 10⁻⁴",
         ["cells", "steps", "error", "wall (measured)", "calibrated"])
    vals = []
    for n in (16, 32, 64, 128):
        r = load_acc(f"startup-newtonian-{n}")
        err = abs(r["wall_shear_stress"] - exact) / exact
        c = calibrated_seconds(cal, "newtonian", n, r["total_cells"], r["steps"])
        vals.append(r["wall_shear_stress"])
        points.append(("Newtonian start-up (vs exact)", c, err))
        lines.append(f"| {n} | {r['steps']} | {err:.2e} | {r['wall']:.2f} s | {c:.3f} s |")
    rich = richardson(*vals[1:], 2.0)
    if rich:
        lines.append(f"\nRichardson on 32/64/128: observed order {rich[0]:.2f}, GCI {rich[1]:.1e}.")
    head(f"The same at 64 cells, the step as the knob", ["Δt", "steps", "error",
                                                        "wall (measured)", "calibrated"])
    for dt in NEWTONIAN_DTS:
        r = load_acc(f"startup-newtonian-64-dt{dt:g}")
        err = abs(r["wall_shear_stress"] - exact) / exact
        c = calibrated_seconds(cal, "newtonian", 64, r["total_cells"], r["steps"])
        points.append(("Newtonian start-up, Δt at 64 cells", c, err))
        lines.append(f"| {dt:g} | {r['steps']} | {err:.2e} | {r['wall']:.2f} s | {c:.3f} s |")

    # 2. Giesekus start-up against the finest grid
    fine = load_acc("startup-giesekus-256")
    head(f"Giesekus start-up (De = 1, α = 0.2, η_r = 0.091, Re = 0.5), wall shear stress and "
         f"N1 at t = {T_GIESEKUS} against 256 cells",
         ["cells", "steps", "error (wall stress)", "error (N1)", "wall (measured)", "calibrated"])
    vals_s, vals_n = [], []
    for n in (16, 32, 64, 128):
        r = load_acc(f"startup-giesekus-{n}")
        es = abs(r["wall_shear_stress"] - fine["wall_shear_stress"]) / abs(fine["wall_shear_stress"])
        en = abs(r["n1"] - fine["n1"]) / abs(fine["n1"])
        c = calibrated_seconds(cal, "giesekus", n, r["total_cells"], r["steps"])
        vals_s.append(r["wall_shear_stress"])
        vals_n.append(r["n1"])
        points.append(("Giesekus start-up (vs 256 cells)", c, max(es, en)))
        lines.append(f"| {n} | {r['steps']} | {es:.2e} | {en:.2e} | {r['wall']:.2f} s | {c:.3f} s |")
    for label, v in (("wall stress", vals_s + [fine["wall_shear_stress"]]),
                     ("N1", vals_n + [fine["n1"]])):
        rich = richardson(*v[2:], 2.0)
        if rich:
            lines.append(f"\nRichardson on 64/128/256 ({label}): observed order {rich[0]:.2f}, "
                         f"GCI {rich[1]:.1e}.")

    # 3. Sphere spin
    finest = load_acc("sphere-spin-48")["omega_z"]
    head("Sphere (a = 0.125) at the mid-plane, Newtonian, Re = 0.1: spin ω_z at t = 2 against "
         "the unbounded −½ and against 48 cells",
         ["cells", "a / h", "steps", "vs −½", "vs 48 cells", "wall (measured)", "calibrated"])
    for n in (16, 24, 32, 48):
        r = load_acc(f"sphere-spin-{n}")
        err = abs(r["omega_z"] / -0.5 - 1.0)
        err_fine = abs(r["omega_z"] / finest - 1.0)
        c = calibrated_seconds(cal, "newtonian", n, r["total_cells"], r["steps"])
        if n != 48:
            points.append(("sphere spin (vs 48 cells)", c, err_fine))
        lines.append(f"| {n} | {0.125 * n:.1f} | {r['steps']} | {err:.2e} | "
                     f"{err_fine:.2e} | {r['wall']:.1f} s | {c:.2f} s |")
    lines.append(f"\nThe spin converges to {finest:.4f}, not −½: the walls (gap 8 a) slow it by "
                 f"{abs(finest / -0.5 - 1) * 100:.1f} %, so beyond 24 cells the error against ½ "
                 "measures the confinement, not the grid.")

    # 4. Tumbling period per kernel and node spacing
    head("In-plane tumbling of the paper's spheroid (a/b = 4), Newtonian: period against "
         f"Jeffery's {JEFFERY_PERIOD}", ["knob", "cells", "b / h", "steps", "error",
                                          "wall (measured, loaded)", "calibrated"])
    tdir = RESULTS / "tumbling"
    for variant, label in (("", "trilinear, nodes h apart (default)"),
                           ("-s0.5", "trilinear, nodes h/2 apart"),
                           ("-roma3", "roma3"), ("-peskin4", "peskin4")):
        recs = []
        for p in sorted(tdir.glob("tumbling*.json")):
            d = json.loads(p.read_text())
            stem = p.stem
            kernel = "-" + d.get("kernel", "trilinear") if d.get("kernel", "trilinear") != "trilinear" else ""
            spacing = "-s0.5" if d.get("spacing", 1.0) == 0.5 else ""
            if (kernel + spacing) == variant and stem.startswith("tumbling"):
                recs.append(d)
        for d in sorted(recs, key=lambda d: d["cells"]):
            n = d["cells"]
            c = calibrated_seconds(cal, "newtonian", n, n**3, d["steps"])
            err = abs(d["vs_jeffery"])
            points.append((f"tumbling period, {label}", c, err))
            lines.append(f"| {label} | {n} | {d['b_in_cells']:.2f} | {d['steps']} | "
                         f"{d['vs_jeffery'] * 100:+.1f} % | {d['wall']:.0f} s | {c:.0f} s |")
    lines.append("\nNot monotone in h (the node lattice, docs/verification.md): no Richardson "
                 "estimate is meaningful.")

    # 5. Fig. 3, first 30 time units, against the finest grid that reaches t = 30
    for de in ("1", "2", "3"):
        grids = fig3_grids(de)
        ref_name, ref_rows = next(((n, r) for n, _, r in reversed(grids) if r[-1][0] >= 30.0),
                                  (None, None))
        if ref_name is None:
            continue
        ref_meta = next(m for n, m, _ in grids if n == ref_name)
        ref_t = [r[0] for r in ref_rows]
        ref_z = [abs(r[1]) for r in ref_rows]
        head(f"Fig. 3, De = {de}: |p_z(t)| over 0 ≤ t ≤ 30 against {ref_meta['cells']} cells "
             f"(Δt = {ref_meta['dt']:.3g})",
             ["cells", "Δt", "steps to t = 30", "max error", "mean error",
              "wall (measured, loaded)", "calibrated"])
        for name, meta, series in grids:
            if name == ref_name:
                continue
            errs = [abs(abs(z) - interpolate(ref_t, ref_z, t)) for t, z, _ in series if t <= 30.0]
            if not errs:
                continue
            n = meta["cells"]
            steps30 = round(30.0 / meta["dt"])
            c = calibrated_seconds(cal, "giesekus", n, n**3, steps30)
            # a whole run's wall time, scaled to its first 30 time units; a partial or resumed
            # archive holds only its last attempt's, so none is quoted for it
            wall30 = f"{meta['wall'] * steps30 / meta['steps']:.0f} s" if whole_run(name, meta) else "–"
            points.append((f"Fig. 3 p_z(t ≤ 30), De = {de} (vs {ref_meta['cells']} cells)", c,
                           max(errs)))
            lines.append(f"| {n} | {meta['dt']:.2e} | {steps30} | {max(errs):.3f} | "
                         f"{sum(errs) / len(errs):.3f} | {wall30} | {c:.0f} s |")
        first_swing_table(de, grids, head, lines)
    # 6. The conformation arithmetic
    head("Conformation arithmetic: `f32` against `f64` (the same grid and step), Giesekus "
         f"start-up at t = {T_GIESEKUS}", ["cells", "Δ wall stress (f32 − f64)", "Δ N1",
                                           "discretisation error (vs 256, wall stress / N1)"])
    for n in (32, 64, 128):
        a, b = load_acc(f"startup-giesekus-{n}"), load_acc(f"startup-giesekus-{n}-f32")
        ds = abs(b["wall_shear_stress"] - a["wall_shear_stress"]) / abs(a["wall_shear_stress"])
        dn = abs(b["n1"] - a["n1"]) / abs(a["n1"])
        es = abs(a["wall_shear_stress"] - fine["wall_shear_stress"]) / abs(fine["wall_shear_stress"])
        en = abs(a["n1"] - fine["n1"]) / abs(fine["n1"])
        lines.append(f"| {n} | {ds:.1e} | {dn:.1e} | {es:.2e} / {en:.2e} |")
    pair = [ACC / f"fig3-64-de3-t30-{a}.json" for a in ARITHMETICS]
    if all(p.exists() for p in pair):
        f64, f32 = (json.loads(p.read_text()) for p in pair)
        assert [r[0] for r in f64["p"]] == [r[0] for r in f32["p"]]
        dz = [abs(abs(x[3]) - abs(y[3])) for x, y in zip(f64["p"], f32["p"])]
        dp = [math.dist(x[1:], y[1:]) for x, y in zip(f64["p"], f32["p"])]
        head("Conformation arithmetic: Fig. 3, De = 3, 64 cells, dt = \"auto\", 0 ≤ t ≤ 30: "
             "`f32` against `f64`", ["arithmetic", "steps", "wall (measured, one thread)",
                                     "max Δ\\|p_z\\|", "max \\|Δp\\|", "\\|p_z\\| at t = 30"])
        for name, rec in (("f64", f64), ("f32", f32)):
            lines.append(f"| {name} | {rec['steps']} | {rec['wall']:.0f} s | "
                         + (f"{max(dz):.1e} | {max(dp):.1e}" if name == "f32" else "– | –")
                         + f" | {abs(rec['p'][-1][3]):.4f} |")
    # 7. The orbit constant out of the flow–gradient plane
    if (ACC / "orbit-32.json").exists():
        head("Orbit constant C after one orbit out of the flow–gradient plane (a = 0.125, "
             "b = 0.05, p0 = (0, 0.31, 0.95), centre fixed, Newtonian, Re = 0.5, box 0.5 × 1 × "
             "0.5; Jeffery: C conserved)",
             ["knob", "cells", "b / h", "ν_s Δt/h²", "Δt", "period", "C: start → one orbit",
              "drift", "wall (measured)", "calibrated"])
        for name, cells, knob, _ in ORBIT_CASES:
            if not (ACC / f"{name}.json").exists():
                continue
            r = load_acc(name)
            h = 1.0 / cells
            ratio = NU_ORBIT * r["dt"] / h ** 2
            label = {"grid": "cells (auto Δt)", "dt": "Δt", "spacing": "nodes h/2 apart",
                     "kernel": name.rsplit("-", 1)[1]}[knob]
            c = calibrated_seconds(cal, "newtonian", cells, r["total_cells"], r["steps"])
            if r["c1"] is None:
                lines.append(f"| {label} | {cells} | {0.05 / h:.2f} | {ratio:.3g} | {r['dt']:.3g} | "
                             f"– | {r['c0']:.4f} → (no full orbit) | – | {r['wall']:.0f} s | {c:.1f} s |")
                continue
            drift = r["c1"] / r["c0"] - 1.0
            points.append(("orbit constant drift per orbit (vs Jeffery: 0)", c, abs(drift)))
            lines.append(f"| {label} | {cells} | {0.05 / h:.2f} | {ratio:.3g} | {r['dt']:.3g} | "
                         f"{r['period']:.2f} | {r['c0']:.4f} → {r['c1']:.4f} | {100 * drift:+.1f} % | "
                         f"{r['wall']:.0f} s | {c:.1f} s |")
    migration_table(cal, head, lines, points)
    formulation_table(head, lines)
    print("\n".join(lines))
    plot(points)


FORMULATION_WINDOW = (50.0, 106.0)  # the window of the mean |p_z|: the conformation run's end


def archived(name):
    """(metadata, [(t, px, py, pz)]) of an archived Fig. 3 run, finished or partial; None if
    neither exists."""
    for folder in (RESULTS, RESULTS / "partial"):
        path = folder / f"{name}.csv"
        if path.exists():
            meta = json.loads(path.with_suffix(".json").read_text())
            return meta, [(float(r["t"]), float(r["px"]), float(r["py"]), float(r["pz"]))
                          for r in rows(path)]
    return None


def formulation_table(head, lines):
    """Fig. 3 at De = 2, 64 cells, in the log form against the conformation form (issue 17
    §4), beside the grid's own error at the same De (64 against 128 cells): the log run read
    at the conformation run's sample times (the two auto steps differ by the sampling rule)."""
    conf, log, fine = (archived(n) for n in ("fig3-64-de2", "fig3-64-de2-log", "fig3-128-de2"))
    if conf is None or log is None:
        return
    t_end = min(conf[1][-1][0], log[1][-1][0])
    lt = [r[0] for r in log[1]]

    def at(series, ts, t, c):
        return interpolate(ts, [r[c] for r in series], t)

    def diff(ref, ref_t, t0, t1):
        """max |Δ|p_z|| and max |Δp| (p and −p the same axis) of the conformation run against
        ref over t0..t1."""
        dz, dp = [], []
        for t, *p in conf[1]:
            if t0 <= t <= t1:
                q = [at(ref, ref_t, t, c) for c in (1, 2, 3)]
                dz.append(abs(abs(p[2]) - abs(q[2])))
                dp.append(min(math.dist(p, q), math.dist(p, [-c for c in q])))  # ±p: one axis
        return max(dz), max(dp)

    def mean_pz(series, t0, t1):
        zs = [abs(r[3]) for r in series if t0 <= r[0] <= t1]
        return sum(zs) / len(zs)

    w0, w1 = FORMULATION_WINDOW[0], min(FORMULATION_WINDOW[1], t_end)
    head(f"Formulation: Fig. 3, De = 2, 64 cells, dt = \"auto\", 0 ≤ t ≤ {t_end:.0f}: the log "
         "form against the conformation form, and the grid's error beside it",
         ["pair", "over", "max Δ\\|p_z\\|", "max \\|Δp\\|",
          f"mean \\|p_z\\|, t = {w0:g}–{w1:.0f}", "Δt"])
    for t1 in (30.0, t_end):
        dz, dp = diff(log[1], lt, 0.0, t1)
        lines.append(f"| log − conformation | t ≤ {t1:.0f} | {dz:.3f} | {dp:.3f} | "
                     f"{mean_pz(log[1], w0, w1):.3f} (log), {mean_pz(conf[1], w0, w1):.3f} "
                     f"(conformation) | {log[0]['dt']:.4g}, {conf[0]['dt']:.4g} |")
    if fine is not None:
        f_end = min(fine[1][-1][0], t_end)
        dz, dp = diff(fine[1], [r[0] for r in fine[1]], 0.0, f_end)
        lines.append(f"| 128 cells − 64 cells (conformation) | t ≤ {f_end:.0f} | {dz:.3f} | "
                     f"{dp:.3f} | – | {fine[0]['dt']:.4g}, {conf[0]['dt']:.4g} |")


MIGRATION_T = 100.0  # y_p(t) - y_p(0) at this time: the rate of Fig. 4's first phase
MIGRATION_GRIDS = (32, 48, 64)


def migration_table(cal, head, lines, points):
    """Fig. 4's migration toward the nearer wall, the free spheroid from y = 0.2
    (validation/results/fig45-CELLS-deDE, the auto step): y_p(100) − 0.2 per grid against the
    finest grid, and the Richardson estimate (Celik's, the grids' two ratios) where three
    grids exist."""
    head(f"Migration toward the wall (Fig. 4), the free spheroid from y = 0.2: "
         f"y_p({MIGRATION_T:g}) − 0.2 (auto Δt)",
         ["De", "cells", "b / h", "Δt", "y_p − 0.2", f"vs {MIGRATION_GRIDS[-1]} cells",
          f"wall (measured, to t = {MIGRATION_T:g})", "calibrated"])
    notes = []
    for de in ("1", "3"):
        got = []
        for n in MIGRATION_GRIDS:
            path = RESULTS / f"fig45-{n}-de{de}.csv"
            if not path.exists():
                continue
            meta = json.loads(path.with_suffix(".json").read_text())
            series = [(float(r["t"]), float(r["y"])) for r in rows(path)]
            if series[-1][0] < MIGRATION_T:
                continue
            y = interpolate([t for t, _ in series], [v for _, v in series], MIGRATION_T)
            got.append((n, meta, y - series[0][1]))
        if not got:
            continue
        n_ref, _, ref = got[-1]
        for n, meta, d in got:
            steps = round(MIGRATION_T / meta["dt"])
            c = calibrated_seconds(cal, "giesekus", n, n**3, steps)
            wall = (f"{meta['wall'] * steps / meta['steps']:.0f} s"
                    if whole_run(f"fig45-{n}-de{de}", meta) else "–")
            vs = "–" if n == n_ref else f"{100 * (d / ref - 1):+.0f} %"
            if n != n_ref and n_ref == MIGRATION_GRIDS[-1]:
                points.append((f"migration y_p(100), De = {de} (vs {n_ref} cells)", c,
                               abs(d - ref)))
            lines.append(f"| {de} | {n} | {n / 24:.2f} | {meta['dt']:.3g} | {d:.4f} | {vs} | "
                         f"{wall} | {c:.0f} s |")
        if len(got) < 3:
            continue
        (n3, _, f3), (n2, _, f2), (n1, _, f1) = got
        est = richardson_ratios(f3, f2, f1, n1 / n2, n2 / n3)
        if est is None:
            notes.append(f"De = {de}: not monotone on {n3}/{n2}/{n1} cells (no order)")
            continue
        p, ext, gci = est
        asymptotic = p >= 0.5 and ext * f1 > 0
        notes.append(f"De = {de}: observed order {p:.2f}, extrapolated {ext:.4f}, GCI of {n1} "
                     f"cells {100 * gci:.0f} %"
                     + ("" if asymptotic else " (not in the asymptotic range: no error bar)"))
    if notes:
        lines.append("")
        lines.append("Richardson on " + "/".join(str(n) for n in MIGRATION_GRIDS) + " cells "
                     "(ratios 1.5 and 1.33, Celik et al. 2008): " + "; ".join(notes) + ". The "
                     "schemes are first order in time with the auto step ∝ h and second in "
                     "space; an observed order far below 1, or an extrapolation of the other "
                     "sign, says the grids are not yet in the asymptotic range.")


def plot(points):
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("\n(no matplotlib: plot skipped)", file=sys.stderr)
        return
    PLOT.parent.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(8, 5.5))
    labels = []
    for p in points:
        if p[0] not in labels:
            labels.append(p[0])
    markers = "osD^v<>ph*"
    for i, label in enumerate(labels):
        xs = [p[1] for p in points if p[0] == label]
        ys = [max(p[2], 1e-8) for p in points if p[0] == label]
        ax.loglog(xs, ys, marker=markers[i % len(markers)], label=label)
    ax.set_xlabel("calibrated cost (core-seconds on the quiet 2-vCPU EPYC, one thread)")
    ax.set_ylabel("relative error (|p_z| error for Fig. 3)")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7)
    ax.set_title("shearflow: error against cost, by knob (validation/accuracy.py)")
    fig.tight_layout()
    fig.savefig(PLOT, metadata={"Date": None})
    if os.environ.get("PNG"):
        fig.savefig(os.environ["PNG"], dpi=90)
    print(f"\nwrote {PLOT.relative_to(ROOT)}", file=sys.stderr)


if __name__ == "__main__":
    if len(sys.argv) != 2 or sys.argv[1] not in ("run", "arithmetic", "orbit", "table"):
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    {"run": run, "arithmetic": arithmetic, "orbit": orbit, "table": table}[sys.argv[1]]()
