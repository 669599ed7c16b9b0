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
"""
import csv
import json
import math
import pathlib
import re

import matplotlib

from archive import ARCHIVE, RUNS, RUN_NAME, archive, load, run_name

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

HERE = pathlib.Path(__file__).resolve().parent
OUT = HERE.parent / "docs" / "validation"
# p_z amplitude (max - min over the last third) below which an orientation counts as steady
STEADY_AMPLITUDE = 0.02
# a Fig. 3 run shorter than this is plotted but not classified (the paper's runs reach 200+)
MIN_CLASSIFY_T = 150.0


def classify(rows, t_end):
    tail = [r for r in rows if r["t"] >= t_end * 2.0 / 3.0]
    pz = [abs(r["pz"]) for r in tail]
    amp = max(pz) - min(pz)
    middle = [abs(r["pz"]) for r in rows if t_end / 3.0 <= r["t"] < t_end * 2.0 / 3.0]
    # the swing's trend: last third's p_z range over the middle third's (< 1: decaying)
    trend = amp / (max(middle) - min(middle)) if middle and max(middle) > min(middle) else float("nan")
    mean_pz = sum(pz) / len(pz)
    mean_px = sum(abs(r["px"]) for r in tail) / len(tail)
    mean_py = sum(abs(r["py"]) for r in tail) / len(tail)
    if amp < STEADY_AMPLITUDE:
        mode = "steady"
        period = float("nan")
    else:
        mode = "kayaking"
        # period from upward crossings of the mean of |p_z| over the tail
        ups = []
        for a, b in zip(tail, tail[1:]):
            fa, fb = abs(a["pz"]) - mean_pz, abs(b["pz"]) - mean_pz
            if fa < 0 <= fb:
                ups.append(a["t"] + (b["t"] - a["t"]) * (-fa) / (fb - fa))
        # p_z passes its mean twice per half turn of the axis; a full orbit is two rises
        period = (ups[-1] - ups[0]) / (len(ups) - 1) * 2 if len(ups) >= 2 else float("nan")
    # e-folding time of the swing, if it decays: (t_end / 3) / ln(1 / trend)
    decay = (t_end / 3.0) / math.log(1.0 / trend) if 0.0 < trend < 1.0 else float("nan")
    if mode == "kayaking" and trend < 0.8:
        mode = "kayaking, decaying"
    return {
        "mode": mode,
        "trend": trend,
        "decay": decay,
        "amp_pz": amp,
        "mean_pz": mean_pz,
        "mean_px": mean_px,
        "mean_py": mean_py,
        "period": period,
    }


SUMMARY_KEYS = ["set", "cells", "de", "outcome", "t", "steps", "dt", "binding", "threads", "wall",
                "mode", "amp_pz", "trend", "decay", "mean_pz", "mean_px", "mean_py", "period",
                "y_end", "y_max", "px_end", "py_end", "pz_end", "resumed_t", "series"]


def lost_rows(archived):
    """Rows of the committed summary.csv whose series were never archived (kept as they are)."""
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
            if run_name(d) in archived:
                continue
            for k in ("t", "dt", "wall", "amp_pz", "trend", "decay", "mean_pz", "mean_px", "mean_py", "period",
                      "y_end", "y_max", "px_end", "py_end", "pz_end", "resumed_t"):
                d[k] = float(d[k]) if d[k] != "" else float("nan")
            d["steps"], d["threads"] = int(d["steps"]), int(d["threads"])
            rows.append(d)
    return rows


def main():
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
        rows = load(js.with_suffix(".csv"))
        m["rows"] = rows
        m["series"] = "archived"
        r = re.search(r"t = ([0-9.]+)", m.get("resumed", ""))
        m["resumed_t"] = float(r.group(1)) if r else float("nan")
        if m["set"].startswith("fig3"):
            m.update(classify(rows, m["t"]))
            if m["t"] < MIN_CLASSIFY_T:
                m["mode"] = f"too short (t = {m['t']:g})"
                m["period"] = float("nan")
        else:
            last = rows[-1]
            m.update({
                "y_end": last["y"], "px_end": last["px"], "py_end": last["py"], "pz_end": last["pz"],
                "y_max": max(abs(r["y"]) for r in rows),
            })
        data.append(m)
    archived = {run_name(d) for d in data}
    lost = lost_rows(archived)
    everything = sorted(data + lost, key=lambda d: (d["set"], d["cells"], d["de"]))

    # ---- Fig. 3: p_z(t) per De, one figure per grid (archived series only)
    fig3 = [d for d in data if d["set"] == "fig3"]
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
    f3all = [d for d in everything if d["set"] == "fig3"]
    grids = sorted({d["cells"] for d in f3all})
    if f3all:
        fig, ax = plt.subplots(figsize=(6, 4))
        for cells in grids:
            ds = sorted((d for d in f3all if d["cells"] == cells and not d["mode"].startswith("too short")),
                        key=lambda d: d["de"])
            if not ds:
                continue
            ax.plot([d["de"] for d in ds], [d["mean_pz"] for d in ds], "o-", label=f"{cells} cells")
        ax.axvspan(1.8, 2.0, color="0.85", label="paper: 1.8 < De_c < 2.0")
        ax.set_xlabel("De")
        ax.set_ylabel("time-averaged |p_z| (last third)")
        ax.legend()
        fig.tight_layout()
        fig.savefig(OUT / "fig3b-mean-pz-vs-de.png", dpi=110)
        plt.close(fig)

    # ---- p0 independence, one figure per grid
    p0 = [d for d in data if d["set"] == "fig3-p0"]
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
    f45 = [d for d in data if d["set"] == "fig45"]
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
        print("| set | cells | De | mode (last third) | p_z amplitude | amplitude / previous third's (decay time) | mean \\|p_z\\| | mean \\|p_x\\| | mean \\|p_y\\| | period | dt (binding) | steps | wall s (threads) |")
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for d in f3:
            print(f"| {d['set']} | {d['cells']} | {d['de']:g} | {d['mode']} | {d['amp_pz']:.3f} | {d['trend']:.2f} ({fmt_decay(d)}) | {d['mean_pz']:.3f} | "
                  f"{d['mean_px']:.3f} | {d['mean_py']:.3f} | {fmt(d['period'])} | {d['dt']:.3g} ({d['binding']}) | "
                  f"{d['steps']} | {wall_cell(d)} |")
        for cells in grids:
            ds = sorted((d for d in f3all if d["cells"] == cells), key=lambda d: d["de"])
            kay = [d["de"] for d in ds if d["mode"].startswith("kayaking") and d["de"] > 0]
            st = [d["de"] for d in ds if d["mode"] == "steady"]
            lo = max(kay) if kay else None
            hi = min((s for s in st if lo is None or s > lo), default=None)
            print(f"\n{cells} cells: critical De bracket {lo} < De_c < {hi}")
    f45all = [d for d in everything if d["set"] == "fig45"]
    if f45all:
        print("\n| cells | De | y_p at end | max \\|y_p\\| | p at end | dt (binding) | steps | wall s (threads) |")
        print("|---|---|---|---|---|---|---|---|")
        for d in f45all:
            print(f"| {d['cells']} | {d['de']:g} | {d['y_end']:.4f} | {d['y_max']:.4f} | "
                  f"({d['px_end']:.3f}, {d['py_end']:.3f}, {d['pz_end']:.3f}) | {d['dt']:.3g} ({d['binding']}) | "
                  f"{d['steps']} | {wall_cell(d)} |")


def fmt_decay(d):
    if d["mode"] == "steady" or math.isnan(d["decay"]):
        return "–"
    return f"{d['decay']:.0f}"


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
