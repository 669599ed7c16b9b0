#!/usr/bin/env python3
"""Tables and plots of docs/validation.md from the runs of validation/run.sh.

    validation/.venv/bin/python validation/analyze.py     (validation/setup.sh makes the venv)

First archives every completed run of validation/runs/ (ignored by git: hundreds of MB of
checkpoints) into validation/results/ (committed): <run>.csv, the particle's t, x, y, z, p
at every sample (7 significant digits), and <run>.json, the run's metadata. Then works from
the archive only, so that a fresh checkout reproduces every table and plot. Writes
docs/validation/*.png, the per-run summary docs/validation/summary.csv and prints the
markdown tables pasted into docs/validation.md.

Runs of 2026-12-13/14 were made before the archive existed and their series were lost with
that machine: their rows of summary.csv are kept as they were (column `series` = lost) and
the combined figures that show them (fig3a-pz-vs-t.png, fig3-p0-independence.png,
fig4-yp-vs-t.png, fig5-p-vs-t.png) are left as committed; archived runs get one figure per
grid (suffix -<cells>) and enter the De plot and the tables.

The Fig. 3 classifier (`classify`, below; its self-test is validation/test_analyze.py) fits the
decay of the |p_z| swing over the last 200 time units and reports its e-folding time with the
fit's standard uncertainty; it replaced the ratio of the last two thirds' |p_z| ranges (the
`mode`, `amp_pz`, `trend` and `decay` columns of summary.csv, kept for the lost-series rows).
"""
import csv
import json
import math
import pathlib
import re

import numpy as np

from archive import ARCHIVE, RUNS, RUN_NAME, archive, load, run_name, transport

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE.parent / "docs" / "validation"

# ---- the Fig. 3 classifier (numpy only; validation/test_analyze.py tests it on known answers)
#
# Everything is measured over one terminal window, the last TERMINAL_WINDOW time units of the
# run (the whole run when it is exactly that long, start-up included):
# - steady: the ranges of |p_z| and of |p_y| over the window are both below STEADY_RANGE; a run
#   shorter than the window is never called steady;
# - otherwise the swing of |p_z| is fitted: its turning points in the window (hysteresis
#   SWING_MIN, at least MIN_SEPARATION apart), one maximum and one minimum per half-orbit, each
#   valued by a local parabola (not the noisy sample); each maximum minus the minimum after it
#   is one swing s_i at the pair's mid-time t_i, and ln s_i = a - k t_i by least squares; k
#   (the decay rate, 1/e-folding time) and its standard uncertainty come from the fit's
#   covariance (residual variance / (n - 2)). Sustained when
#   |k| <= SIGMAS sigma_k, decaying when k > SIGMAS sigma_k, growing when k < -SIGMAS sigma_k
#   (a negative e-folding time). Fewer than MIN_ORBITS orbits between the window's first and
#   last turning point ((turning points - 1) / 4): too short to classify.
# - the terminal mean orientation: the time-average of |p_x|, |p_y|, |p_z| over the window, or
#   over the last third of a run shorter than the window (`mean_window` says which).
TERMINAL_WINDOW = 200.0
STEADY_RANGE = 0.02
# a reversal of |p_z| smaller than this is not a turning point (lattice wobble, noise)
SWING_MIN = 0.5 * STEADY_RANGE
# consecutive turning points closer than this (time units) are noise (a half-orbit is >= 6 here)
MIN_SEPARATION = 2.0
# a turning point's value: a parabola through the samples within this fraction of the distance
# to its nearer neighbour (see extremum_values)
REFINE_FRACTION = 0.3
MIN_ORBITS = 5
SIGMAS = 2.0
TOO_SHORT = "too short to classify"


def turning_points(t, y, swing_min=SWING_MIN, min_separation=MIN_SEPARATION):
    """Indices of the alternating local maxima and minima of y(t), robust to noise.

    A hysteresis ("zigzag") pass: a running extreme is confirmed as a turning point only once y
    has come back from it by at least swing_min, so wiggles smaller than that never count and
    neither end of the series is a turning point. Then any two consecutive turning points less
    than min_separation apart are removed as a pair, the pair of smallest swing first (which
    keeps the alternation and the larger extremes beside it).
    """
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    ext = []
    if len(y) < 3:
        return ext
    direction = 0  # +1: looking for a maximum, -1: for a minimum, 0: not known yet
    hi = lo = 0
    for i in range(1, len(y)):
        if direction == 0:
            if y[i] > y[hi]:
                hi = i
            if y[i] < y[lo]:
                lo = i
            # the first sample is no turning point: a running extreme counts only if y also
            # came to it by swing_min from the start, else the series merely starts that way
            if y[hi] - y[i] >= swing_min:
                if y[hi] - y[0] >= swing_min:
                    ext.append(hi)
                direction, lo = -1, i
            elif y[i] - y[lo] >= swing_min:
                if y[0] - y[lo] >= swing_min:
                    ext.append(lo)
                direction, hi = +1, i
        elif direction > 0:
            if y[i] > y[hi]:
                hi = i
            elif y[hi] - y[i] >= swing_min:
                ext.append(hi)
                direction, lo = -1, i
        else:
            if y[i] < y[lo]:
                lo = i
            elif y[i] - y[lo] >= swing_min:
                ext.append(lo)
                direction, hi = +1, i
    while len(ext) >= 2:
        gaps = [(abs(y[b] - y[a]), j) for j, (a, b) in enumerate(zip(ext, ext[1:]))
                if t[b] - t[a] < min_separation]
        if not gaps:
            break
        _, j = min(gaps)
        if j == 0:
            del ext[0]           # the first turning point: drop it alone
        elif j + 1 == len(ext) - 1:
            del ext[-1]          # the last one: drop it alone
        else:
            del ext[j:j + 2]
    return ext


def extremum_values(t, y, ext, fraction=REFINE_FRACTION, half_width=None):
    """Time and value of each turning point from a least-squares parabola through the samples
    within `fraction` of the distance to its nearer neighbouring turning point: the largest
    sample of a noisy maximum is biased upward by the noise (the smallest of a minimum
    downward), which would add a constant to every swing and slow the fitted decay as the swing
    shrinks; the parabola's vertex is not biased so. Falls back to the sample itself where fewer
    than five samples are that close or the parabola does not bend the right way. A fixed
    `half_width` (time units) replaces the fraction where given (`first_swing`)."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    out = []
    for j, i in enumerate(ext):
        gaps = [abs(t[i] - t[ext[j + d]]) for d in (-1, 1) if 0 <= j + d < len(ext)]
        h = half_width if half_width is not None else (fraction * min(gaps) if gaps else 0.0)
        near = np.abs(t - t[i]) <= h
        te, ye = float(t[i]), float(y[i])
        if np.count_nonzero(near) >= 5:
            x = t[near] - t[i]
            c2, c1, c0 = np.polyfit(x, y[near], 2)
            is_max = (j + 1 < len(ext) and y[i] > y[ext[j + 1]]) or (j > 0 and y[i] > y[ext[j - 1]])
            if (c2 < 0) == is_max and c2 != 0.0:
                xv = min(max(-c1 / (2.0 * c2), -h), h)
                te, ye = float(t[i] + xv), float(c0 + c1 * xv + c2 * xv * xv)
        out.append((te, ye))
    return out


def fit_swing(t, y, ext):
    """Least-squares fit of ln(swing) against time over the turning points `ext` of y(t).

    Returns (k, sigma_k, n): the decay rate (1/e-folding time; negative when the swing grows),
    its standard uncertainty and the number of swings fitted; (nan, nan, n) below 3 swings.
    """
    vals = extremum_values(t, y, ext)
    ts, ss = [], []
    for (ta, ya), (tb, yb) in zip(vals, vals[1:]):
        if ya > yb:  # a maximum and the minimum after it: one swing per half-orbit
            ts.append(0.5 * (ta + tb))
            ss.append(ya - yb)
    n = len(ss)
    if n < 3:
        return float("nan"), float("nan"), n
    x = np.asarray(ts) - np.mean(ts)
    ln_s = np.log(ss)
    sxx = float(np.sum(x * x))
    slope = float(np.sum(x * (ln_s - ln_s.mean())) / sxx)
    resid = ln_s - ln_s.mean() - slope * x
    var_slope = float(np.sum(resid * resid)) / (n - 2) / sxx
    return -slope, math.sqrt(var_slope), n


def time_mean(t, y):
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if len(t) < 2 or t[-1] <= t[0]:
        return float(y.mean())
    return float(np.sum(0.5 * (y[1:] + y[:-1]) * np.diff(t)) / (t[-1] - t[0]))


def classify(t, px, py, pz, window=TERMINAL_WINDOW):
    """The Fig. 3 regime of one run from its axis series (see the comment above)."""
    t = np.asarray(t, float)
    ax, ay, az = (np.abs(np.asarray(v, float)) for v in (px, py, pz))
    t_end = t[-1]
    full = t_end - t[0] >= window - 1e-9
    in_window = t >= t_end - window - 1e-9
    mean_sel = in_window if full else t >= t_end - (t_end - t[0]) / 3.0 - 1e-9
    out = {
        "mean_window": f"last {window:g}" if full else "last third",
        "mean_pz": time_mean(t[mean_sel], az[mean_sel]),
        "mean_px": time_mean(t[mean_sel], ax[mean_sel]),
        "mean_py": time_mean(t[mean_sel], ay[mean_sel]),
        "range_pz": float(np.ptp(az[in_window])),
        "range_py": float(np.ptp(ay[in_window])),
        "orbits": float("nan"),
        "swings": 0,
        "rate": float("nan"),
        "rate_sigma": float("nan"),
        "efold": float("nan"),
        "efold_sigma": float("nan"),
        "period": last_third_period(t, az),
    }
    if full and out["range_pz"] < STEADY_RANGE and out["range_py"] < STEADY_RANGE:
        out["regime"] = "steady"
        return out
    tw, yw = t[in_window], az[in_window]
    ext = turning_points(tw, yw)
    out["orbits"] = max(len(ext) - 1, 0) / 4.0
    k, sk, n = fit_swing(tw, yw, ext)
    out["swings"] = n
    if out["orbits"] < MIN_ORBITS or not math.isfinite(sk):
        out["regime"] = TOO_SHORT
        return out
    out["rate"], out["rate_sigma"] = k, sk
    if k != 0.0:
        out["efold"], out["efold_sigma"] = 1.0 / k, sk / (k * k)
    if abs(k) <= SIGMAS * sk:
        out["regime"] = "sustained"
    elif k > 0:
        out["regime"] = "decaying"
    else:
        out["regime"] = "growing"
    return out


# the half-width (time units) of the parabola that values a turning point of the start-up swing
SWING_FIT = 1.0


def first_swing(t, pz, half_width=SWING_FIT):
    """The start-up swing of a Fig. 3 run, where the grids differ most: from p0 = (0, 0.31,
    0.95) |p_z| first falls (the axis swings toward the flow), then comes back toward the
    vorticity axis, then falls again. Returns (t, |p_z|) of the first minimum, of the maximum
    after it and of the second minimum (None where the run ends before it), each the vertex of
    a least-squares parabola through the samples within `half_width` of the turning point (the
    sample itself where fewer than five are that close or the parabola bends the wrong way).
    (`extremum_values` with a fixed `half_width`: its default window scales with the distance
    to the neighbouring turning points, and the start-up's first minimum has one neighbour,
    tens of time units away; a parabola over such a stretch misplaces its vertex)."""
    t = np.asarray(t, float)
    y = np.abs(np.asarray(pz, float))
    ext = turning_points(t, y)
    values = extremum_values(t, y, ext, half_width=half_width)
    # the series starts by falling: the first turning point is a minimum
    while ext and values and len(values) >= 2 and values[0][1] > values[1][1]:
        ext, values = ext[1:], values[1:]
    out = [values[k] if k < len(values) else None for k in range(3)]
    return {"first_min": out[0], "first_max": out[1], "second_min": out[2]}


def return_time_fit(points):
    """The start-up swing's return time against the grid: a least-squares line through
    1/t = a/N + b for `points` = [(cells N, return time t)], three or more grids. Returns a, b,
    the residuals in 1/t, the predicted t for a grid (None where the line says the axis never
    comes back there) and N at which t diverges (None where b >= 0: a return on every grid,
    t -> 1/b as N -> infinity)."""
    if len(points) < 3:
        raise ValueError("the fit needs three grids or more")
    n = np.array([p[0] for p in points], float)
    t = np.array([p[1] for p in points], float)
    (a, b), *_ = np.linalg.lstsq(np.vstack([1.0 / n, np.ones_like(n)]).T, 1.0 / t, rcond=None)

    def predict(cells):
        y = a / cells + b
        return 1.0 / y if y > 0 else None
    return {"a": float(a), "b": float(b), "residuals": (1.0 / t - (a / n + b)).tolist(),
            "predict": predict, "diverges_at": float(-a / b) if b < 0 else None}


# a reversal of signed p_x smaller than this is not a turning point of the swing (the spin's
# wobble of a log-rolling axis is ~1e-3), and consecutive turning points closer than this
# (time units) are noise: a half-swing of the Fig. 3 runs lasts 20-90
CENTRE_SWING_MIN = 0.02
CENTRE_SEPARATION = 10.0


def swing_centre(t, px, pz, half_width=SWING_FIT):
    """About what does the axis swing in the flow-vorticity plane? The turning points of the
    signed p_x (the axis oriented by p_z > 0: p and -p are one axis, and the mirror z -> -z of
    the Couette flow maps a tilt +p_x onto -p_x), each valued by a parabola within
    `half_width`, and for every three consecutive extrema A1, A2, A3 the centre c and the ratio
    r of a swing that shrinks geometrically about c: (A2 - c) = r (A1 - c) and
    (A3 - c) = r (A2 - c), i.e. c = (A1 A3 - A2^2) / (A1 + A3 - 2 A2). r is negative for a swing
    through c; c = 0 is a swing about the vorticity axis (a kayak orbit enclosing both mirror
    tilts), c != 0 one about a tilt toward the flow. Returns {"extrema": [(t, p_x)], "centres":
    [(t of A3, c, r)]}."""
    t = np.asarray(t, float)
    sx = np.asarray(px, float) * np.where(np.asarray(pz, float) < 0, -1.0, 1.0)
    ext = turning_points(t, sx, swing_min=CENTRE_SWING_MIN, min_separation=CENTRE_SEPARATION)
    values = extremum_values(t, sx, ext, half_width=half_width)
    centres = []
    for (_, a1), (_, a2), (t3, a3) in zip(values, values[1:], values[2:]):
        den = a1 + a3 - 2.0 * a2
        if den != 0.0:
            c = (a1 * a3 - a2 * a2) / den
            centres.append((t3, c, (a2 - c) / (a1 - c)))
    return {"extrema": values, "centres": centres}


def grid_runs(data):
    """The default-numerics Fig. 3 runs for the grid comparison: the archived ones, and the
    partial archives (validation/results/partial/, runs stopped or still going) of the names
    that have no complete run."""
    runs = {run_name(d): d for d in data if d["set"] == "fig3" and default_numerics(d)}
    partial = ARCHIVE / "partial"
    for js in sorted(partial.glob("*.json")) if partial.exists() else []:
        if not RUN_NAME.match(js.stem) or js.stem in runs or not js.with_suffix(".csv").exists():
            continue
        m = json.loads(js.read_text())
        m.setdefault("kernel", "trilinear")
        m.setdefault("spacing", 1.0)
        if m["set"] != "fig3" or not default_numerics(m):
            continue
        m["rows"] = load(js.with_suffix(".csv"))
        runs[js.stem] = m
    return sorted(runs.values(), key=lambda d: (d["de"], d["cells"]))


def last_third_period(t, az):
    """The orbit period over the last third, as before the classifier changed: from the upward
    crossings of the mean of |p_z| (two per orbit); nan where |p_z| swings by less than
    STEADY_RANGE there."""
    tail = t >= t[-1] * 2.0 / 3.0
    tt, yy = t[tail], az[tail]
    if len(yy) < 2 or np.ptp(yy) < STEADY_RANGE:
        return float("nan")
    f = yy - yy.mean()
    ups = [tt[i] + (tt[i + 1] - tt[i]) * (-f[i]) / (f[i + 1] - f[i])
           for i in range(len(f) - 1) if f[i] < 0 <= f[i + 1]]
    return (ups[-1] - ups[0]) / (len(ups) - 1) * 2 if len(ups) >= 2 else float("nan")


SUMMARY_KEYS = ["set", "cells", "de", "kernel", "spacing", "transport", "outcome", "t", "steps", "dt", "binding", "threads", "wall",
                "regime", "orbits", "swings", "rate", "rate_sigma", "efold", "efold_sigma",
                "range_pz", "range_py", "mean_window", "mean_pz", "mean_px", "mean_py", "period",
                # the ratio-of-thirds classifier's (until 2026-12), kept for the lost-series rows
                "mode", "amp_pz", "trend", "decay",
                "y_end", "y_max", "px_end", "py_end", "pz_end", "resumed_t", "series"]
FLOAT_KEYS = ("spacing", "t", "dt", "wall", "orbits", "rate", "rate_sigma", "efold", "efold_sigma", "range_pz", "range_py",
              "mean_pz", "mean_px", "mean_py", "period", "amp_pz", "trend", "decay",
              "y_end", "y_max", "px_end", "py_end", "pz_end", "resumed_t")


def lost_rows(archived):
    """Rows of the committed summary.csv whose series were never archived (kept as they are:
    the old classifier's mode and its last-third means, not reclassified)."""
    path = OUT / "summary.csv"
    if not path.exists():
        return []
    rows = []
    with open(path) as f:
        for row in csv.DictReader(f):
            if row.get("series", "lost") == "archived":
                continue
            d = {k: row.get(k, "") for k in SUMMARY_KEYS}
            d["cells"], d["de"], d["series"] = int(d["cells"]), float(d["de"]), "lost"
            d["kernel"] = d.get("kernel") or "trilinear"
            d["spacing"] = float(d.get("spacing") or 1.0)
            if run_name(d) in archived:
                continue
            for k in FLOAT_KEYS:
                d[k] = float(d[k]) if d[k] != "" else float("nan")
            d["steps"], d["threads"] = int(d["steps"]), int(d["threads"])
            d["swings"] = int(d["swings"]) if d["swings"] != "" else ""
            if d["set"].startswith("fig3") and not d["mean_window"]:
                d["mean_window"] = "last third"  # what the old classifier averaged over
            # every lost series predates the u·∇C transport (6fae8a9)
            d["transport"] = d["transport"] or "∇·(uC)"
            rows.append(d)
    return rows


def main():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    OUT.mkdir(parents=True, exist_ok=True)
    if RUNS.exists():
        for run in sorted(p for p in RUNS.iterdir() if (p / "provenance.json").exists()):
            if RUN_NAME.match(run.name):
                archive(run)
    data = []
    # the runs of run.sh only (validation/results/tumbling/ is tumbling.py's)
    for js in sorted(ARCHIVE.glob("*.json")) if ARCHIVE.exists() else []:
        if not RUN_NAME.match(js.stem):
            continue
        m = json.loads(js.read_text())
        m.setdefault("transport", transport(m.get("commit", "")))
        m.setdefault("kernel", "trilinear")
        m.setdefault("spacing", 1.0)
        rows = load(js.with_suffix(".csv"))
        m["rows"] = rows
        m["series"] = "archived"
        r = re.search(r"t = ([0-9.]+)", m.get("resumed", ""))
        m["resumed_t"] = float(r.group(1)) if r else float("nan")
        if m["set"].startswith("fig3"):
            m.update(classify(*([r[k] for r in rows] for k in ("t", "px", "py", "pz"))))
        else:
            last = rows[-1]
            m.update({
                "y_end": last["y"], "px_end": last["px"], "py_end": last["py"], "pz_end": last["pz"],
                "y_max": max(abs(r["y"]) for r in rows),
            })
        data.append(m)
    archived = {run_name(d) for d in data}
    lost = lost_rows(archived)
    everything = sorted(data + lost, key=lambda d: (d["set"], d["cells"], d["de"], d["kernel"], d["spacing"]))

    # ---- Fig. 3: p_z(t) per De, one figure per grid (archived series only)
    fig3 = [d for d in data if d["set"] == "fig3" and default_numerics(d)]
    for cells in sorted({d["cells"] for d in fig3}):
        fig, ax = plt.subplots(figsize=(8, 3.4))
        for d in sorted((d for d in fig3 if d["cells"] == cells), key=lambda d: d["de"]):
            ax.plot([r["t"] for r in d["rows"]], [abs(r["pz"]) for r in d["rows"]],
                    lw=0.8, label=f"De = {d['de']:g}")
        ax.set_xlabel("t (1/shear rate)")
        ax.set_ylabel("|p_z|")
        ax.set_title(f"mid-plane spheroid, centre fixed, p0 = (0, 0.31, 0.95), {cells} cells")
        ax.legend(fontsize=7, ncol=4)
        fig.tight_layout()
        fig.savefig(OUT / f"fig3a-pz-vs-t-{cells}.png", dpi=110)
        plt.close(fig)

    # ---- time-averaged |p_z| against De: from the summary, so every run of every grid
    f3all = [d for d in everything if d["set"] == "fig3" and default_numerics(d)]
    grids = sorted({d["cells"] for d in f3all})
    if f3all:
        fig, ax = plt.subplots(figsize=(6, 4))
        for cells in grids:
            ds = sorted((d for d in f3all if d["cells"] == cells), key=lambda d: d["de"])
            line, = ax.plot([d["de"] for d in ds], [d["mean_pz"] for d in ds], "-", label=f"{cells} cells")
            for third in (False, True):
                pts = [d for d in ds if (d["mean_window"] == "last third") == third]
                ax.plot([d["de"] for d in pts], [d["mean_pz"] for d in pts], "o", color=line.get_color(),
                        mfc="white" if third else line.get_color())
        ax.plot([], [], "o", color="0.3", mfc="white", label="open: last third (lost series, old table)")
        ax.axvspan(1.8, 2.0, color="0.85", label="paper: 1.8 < De_c < 2.0")
        ax.set_xlabel("De")
        ax.set_ylabel(f"time-averaged |p_z| (last {TERMINAL_WINDOW:g} time units)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(OUT / "fig3b-mean-pz-vs-de.png", dpi=110)
        plt.close(fig)

    # ---- p0 independence, one figure per grid
    p0 = [d for d in data if d["set"] == "fig3-p0" and default_numerics(d)]
    for cells in sorted({d["cells"] for d in p0}):
        fig, ax = plt.subplots(figsize=(8, 3.5))
        for d in sorted((d for d in p0 if d["cells"] == cells), key=lambda d: d["de"]):
            twin = next((e for e in fig3 if e["cells"] == d["cells"] and e["de"] == d["de"]), None)
            line, = ax.plot([r["t"] for r in d["rows"]], [abs(r["pz"]) for r in d["rows"]],
                            lw=0.8, label=f"De = {d['de']:g}, p0 = (0, 0.95, 0.31)")
            if twin:
                ax.plot([r["t"] for r in twin["rows"]], [abs(r["pz"]) for r in twin["rows"]],
                        lw=0.8, ls="--", color=line.get_color(), label=f"De = {d['de']:g}, p0 = (0, 0.31, 0.95)")
        ax.set_xlabel("t")
        ax.set_ylabel("|p_z|")
        ax.set_title(f"terminal state against the initial orientation ({cells} cells)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / f"fig3-p0-independence-{cells}.png", dpi=110)
        plt.close(fig)

    # ---- Figs. 4-5, one pair per grid
    f45 = [d for d in data if d["set"] == "fig45" and default_numerics(d)]
    for cells in sorted({d["cells"] for d in f45}):
        ds = sorted((d for d in f45 if d["cells"] == cells), key=lambda d: d["de"])
        fig, ax = plt.subplots(figsize=(7, 3.5))
        for d in ds:
            ax.plot([r["t"] for r in d["rows"]], [r["y"] for r in d["rows"]], lw=1, label=f"De = {d['de']:g}")
        ax.axhline(0.5, color="k", lw=0.6)
        ax.set_xlabel("t")
        ax.set_ylabel("y_p")
        ax.set_title(f"free spheroid from (0.5, 0.2, 0.5), p0 = (0, 0.31, 0.95), {cells} cells (paper Fig. 4)")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / f"fig4-yp-vs-t-{cells}.png", dpi=110)
        plt.close(fig)

        fig, axes = plt.subplots(len(ds), 1, figsize=(7, 2.6 * len(ds)), squeeze=False)
        for ax, d in zip(axes[:, 0], ds):
            for k in ("px", "py", "pz"):
                ax.plot([r["t"] for r in d["rows"]], [r[k] for r in d["rows"]], lw=0.9, label=k)
            ax.set_title(f"De = {d['de']:g}, {d['cells']} cells (paper Fig. 5)")
            ax.set_xlabel("t")
            ax.legend(fontsize=7, ncol=3)
        fig.tight_layout()
        fig.savefig(OUT / f"fig5-p-vs-t-{cells}.png", dpi=110)
        plt.close(fig)

    # ---- the same case with other transfer kernels and node spacings (issue 13 §3)
    variants = [d for d in data if d["set"] == "fig3" and not default_numerics(d)]
    for cells, de in sorted({(d["cells"], d["de"]) for d in variants}):
        fig, ax = plt.subplots(figsize=(8, 3.4))
        for d in sorted((d for d in data if d["set"] == "fig3" and (d["cells"], d["de"]) == (cells, de)),
                        key=lambda d: (d["kernel"], d["spacing"])):
            ax.plot([r["t"] for r in d["rows"]], [abs(r["pz"]) for r in d["rows"]], lw=0.8,
                    label=f"{d['kernel']}, node spacing {d['spacing']:g} h")
        ax.set_xlabel("t (1/shear rate)")
        ax.set_ylabel("|p_z|")
        ax.set_title(f"Fig. 3 case at De = {de:g}, {cells} cells: transfer kernel and node spacing")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / f"fig3-numerics-{cells}-de{de:g}.png", dpi=110)
        plt.close(fig)

    # ---- the start-up swing against the grid (issue 13 §5): every De run on two grids or more
    swings = grid_runs(data)
    for de in sorted({d["de"] for d in swings}):
        ds = [d for d in swings if d["de"] == de]
        if len({d["cells"] for d in ds}) < 2:
            continue
        fig, ax = plt.subplots(figsize=(8, 3.4))
        for d in ds:
            rows = [r for r in d["rows"] if r["t"] <= 150.0]
            ax.plot([r["t"] for r in rows], [abs(r["pz"]) for r in rows], lw=0.9,
                    label=f"{d['cells']} cells (to t = {d['rows'][-1]['t']:g})")
        ax.set_xlabel("t (1/shear rate)")
        ax.set_ylabel("|p_z|")
        ax.set_title(f"Fig. 3 case at De = {de:g}: the start-up swing on each grid")
        ax.legend(fontsize=7)
        fig.tight_layout()
        fig.savefig(OUT / f"fig3-grids-de{de:g}.png", dpi=110)
        plt.close(fig)

    # ---- tables (every run: archived and lost-series rows)
    with open(OUT / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SUMMARY_KEYS)
        for d in everything:
            w.writerow([fmt(d.get(k, "")) for k in SUMMARY_KEYS])
    cpu = {d["cpu"] for d in data}
    print(f"machines of the archived runs: {', '.join(sorted(cpu))}\n")
    f3 = [d for d in everything if d["set"].startswith("fig3")]
    if f3:
        print(f"| set | cells | De | kernel, node spacing | transport | regime (last {TERMINAL_WINDOW:g}) | orbits in window (swings) | swing decay rate k ± σ "
              "(10⁻³ per time unit) | e-folding time τ ± σ | \\|p_z\\| range | \\|p_y\\| range | mean \\|p_z\\| | mean \\|p_x\\| | "
              "mean \\|p_y\\| | period | dt (binding) | steps | wall s (threads) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for d in f3:
            third = " (last third)" if d["mean_window"] == "last third" else ""
            print(f"| {d['set']} | {d['cells']} | {d['de']:g} | {d['kernel']}, {d['spacing']:g} h | {d['transport']} | {regime_cell(d)} | {orbits_cell(d)} | {rate_cell(d)} | "
                  f"{efold_cell(d)} | {range_cell(d, 'pz')} | {range_cell(d, 'py')} | {d['mean_pz']:.3f}{third} | "
                  f"{d['mean_px']:.3f}{third} | {d['mean_py']:.3f}{third} | {fmt(d['period'])} | "
                  f"{d['dt']:.3g} ({d['binding']}) | {d['steps']} | {wall_cell(d)} |")
        for cells in grids:
            print(f"\n{cells} cells: {bracket(sorted((d for d in f3all if d['cells'] == cells), key=lambda d: d['de']))}")
    if swings:
        print("\n| De | cells | archived to t | dt | first min of \\|p_z\\| (t) | max after it (t) | second min (t) |")
        print("|---|---|---|---|---|---|---|")

        def cell(x):
            return f"{x[1]:.3f} ({x[0]:.1f})" if x else "–"
        for d in swings:
            sw = first_swing([r["t"] for r in d["rows"]], [r["pz"] for r in d["rows"]])
            print(f"| {d['de']:g} | {d['cells']} | {d['rows'][-1]['t']:g} | {d['dt']:.3g} | {cell(sw['first_min'])} | "
                  f"{cell(sw['first_max'])} | {cell(sw['second_min'])} |")
        # the return time against 1/N per De, from one run per grid (the auto-dt run where a
        # grid has several), fitted on the grids that have come back and tested on the others
        for de in sorted({d["de"] for d in swings}):
            back = {}
            for d in sorted((d for d in swings if d["de"] == de), key=lambda d: -d["dt"]):
                sw = first_swing([r["t"] for r in d["rows"]], [r["pz"] for r in d["rows"]])
                if sw["first_max"] and d["cells"] >= 48:  # 32 cells: lattice-locked (b = 1.3 h)
                    back.setdefault(d["cells"], sw["first_max"][0])
            if len(back) >= 3:
                fit = return_time_fit(sorted(back.items()))
                others = sorted({d["cells"] for d in swings if d["de"] == de} - set(back) - {32})
                ends = {d["cells"]: d["rows"][-1]["t"] for d in swings if d["de"] == de}
                where = "; ".join(f"{c} cells: t = {fmt(fit['predict'](c))} (not back by t = {ends[c]:g}, the end of its archive)"
                                  for c in others)
                div = f"diverges at N = {fit['diverges_at']:.0f}" if fit["diverges_at"] else f"t -> {1 / fit['b']:.0f} as N -> inf"
                print(f"\nDe {de:g}: back at the vorticity axis, 1/t = a/N + b over {sorted(back)} cells: a = {fit['a']:.3f}, "
                      f"b = {fit['b']:.5f} (residuals {max(abs(r) for r in fit['residuals']):.1e}); {div}"
                      + (f"; predicted {where}" if where else ""))
        # the centre of the swing in the flow-vorticity plane per run (swing_centre)
        print("\n| De | cells | archived to t | extrema of p_x (t) | centre c, ratio r of the last three |")
        print("|---|---|---|---|---|")
        for d in swings:
            sc = swing_centre([r["t"] for r in d["rows"]], [r["px"] for r in d["rows"]], [r["pz"] for r in d["rows"]])
            ex = ", ".join(f"{v:+.3f} ({tt:.1f})" for tt, v in sc["extrema"])
            last = f"{sc['centres'][-1][1]:+.3f}, {sc['centres'][-1][2]:+.3f}" if sc["centres"] else "–"
            print(f"| {d['de']:g} | {d['cells']} | {d['rows'][-1]['t']:g} | {ex} | {last} |")
    f45all = [d for d in everything if d["set"] == "fig45"]
    if f45all:
        print("\n| cells | De | y_p at end | max \\|y_p\\| | p at end | dt (binding) | steps | wall s (threads) |")
        print("|---|---|---|---|---|---|---|---|")
        for d in f45all:
            print(f"| {d['cells']} | {d['de']:g} | {d['y_end']:.4f} | {d['y_max']:.4f} | "
                  f"({d['px_end']:.3f}, {d['py_end']:.3f}, {d['pz_end']:.3f}) | {d['dt']:.3g} ({d['binding']}) | "
                  f"{d['steps']} | {wall_cell(d)} |")


def default_numerics(d):
    """Whether a run used the paper's numerics: the trilinear kernel and nodes h apart."""
    return d.get("kernel", "trilinear") == "trilinear" and float(d.get("spacing", 1.0)) == 1.0


def regime_cell(d):
    if d["regime"]:
        return d["regime"]
    # a lost series cannot be refitted: the old classifier's verdict, as it was
    return f"series lost; old rule: {d['mode']} (ratio {d['trend']:.2f})"


def orbits_cell(d):
    if math.isnan(d["orbits"]):
        return "–"
    return f"{d['orbits']:.2f} ({d['swings']})"


def rate_cell(d):
    if math.isnan(d["rate"]):
        return "–"
    return f"{1e3 * d['rate']:.3f} ± {1e3 * d['rate_sigma']:.3f}"


def efold_cell(d):
    """tau ± sigma where the rate is nonzero beyond SIGMAS sigma (negative: growing); for a
    sustained swing the bound |tau| > 1 / (|k| + SIGMAS sigma) that the fit allows."""
    if math.isnan(d["rate"]):
        return "–"
    if d["regime"] == "sustained":
        return f"\\|τ\\| > {1.0 / (abs(d['rate']) + SIGMAS * d['rate_sigma']):.0f}"
    return f"{d['efold']:.0f} ± {d['efold_sigma']:.0f}"


def range_cell(d, k):
    if not math.isnan(d[f"range_{k}"]):
        return f"{d[f'range_{k}']:.3f}"
    if k == "pz" and not math.isnan(d["amp_pz"]):
        return f"{d['amp_pz']:.3f} (last third)"
    return "–"


def bracket(ds):
    """The critical De of one grid: between the largest De > 0 that keeps kayaking (sustained
    or growing) and the next larger De that is steady or decaying, when no run between them is
    unclassified."""
    by = {}
    for d in ds:
        by.setdefault(d["regime"] or "series lost (not reclassified)", []).append(d["de"])
    listing = "; ".join(f"{r} at De = {', '.join(f'{x:g}' for x in v)}" for r, v in by.items())
    kay = [d["de"] for d in ds if d["regime"] in ("sustained", "growing") and d["de"] > 0]
    lo = max(kay) if kay else 0.0
    above = [d for d in ds if d["de"] > lo]
    hi = next((d for d in above if d["regime"] in ("steady", "decaying")), None)
    unknown = [d["de"] for d in above if hi is None or d["de"] < hi["de"]]
    if hi is None or unknown or not kay:
        why = "no De > 0 classified sustained or growing" if not kay else (
            "no larger De settles" if hi is None else
            f"unclassified between: De = {', '.join(f'{x:g}' for x in unknown)}")
        return f"{listing}. Critical De: no bracket ({why})"
    return f"{listing}. Critical De bracket {lo:g} < De_c < {hi['de']:g}"


def wall_cell(d):
    # a resumed run's wall time is that of its last segment
    resumed = "" if math.isnan(d["resumed_t"]) else f", the segment after t = {d['resumed_t']:.1f}"
    return f"{d['wall']:.0f} ({d['threads']}{resumed})"


def fmt(x):
    if isinstance(x, float):
        return "" if math.isnan(x) else f"{x:.6g}"
    return x


if __name__ == "__main__":
    main()
