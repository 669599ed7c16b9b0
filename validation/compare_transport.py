#!/usr/bin/env python3
"""Compares the two conformation transports on the same Fig. 3 cases (numpy only).

    python3 validation/compare_transport.py [CASE ...]     e.g. fig3-64-de1.8

For each case archived with both transports (validation/results/CASE.* with u·∇C and
validation/results/conservative/CASE.* with ∇·(uC); a run still going may be passed as a
path to a particles.csv instead), prints a Markdown table over the window both runs cover:
mean |p_z| and |p_y|, the |p_z| envelope (its smallest minimum and largest maximum after the
start-up, t > 15), the swing's last value, the classifier's verdict and e-folding time over
that window, and the largest |Δ|p_z|| between the runs by thirds of the window.
"""
import pathlib
import sys

from analyze import classify
from archive import ARCHIVE, load

SUPERSEDED = ARCHIVE / "conservative"
STARTUP = 15.0


def series(path):
    rows = load(path)
    return {round(r["t"], 6): (abs(r["px"]), abs(r["py"]), abs(r["pz"])) for r in rows}


def window_stats(s, t_end):
    ts = sorted(t for t in s if t <= t_end)
    late = [t for t in ts if t > STARTUP]
    pz = [s[t][2] for t in late]
    c = classify(ts, [s[t][0] for t in ts], [s[t][1] for t in ts], [s[t][2] for t in ts])
    return {
        "mean_pz": sum(s[t][2] for t in late) / len(late),
        "mean_py": sum(s[t][1] for t in late) / len(late),
        "env": (min(pz), max(pz)),
        "regime": c["regime"],
        "efold": c.get("efold", float("nan")),
        "efold_sigma": c.get("efold_sigma", float("nan")),
    }


def main(cases):
    print("| case | window | transport | mean \\|p_z\\| (t > 15) | mean \\|p_y\\| | \\|p_z\\| envelope (t > 15) "
          "| regime over the window | τ ± σ | max \\|Δ\\|p_z\\|\\| by thirds |")
    print("|---|---|---|---|---|---|---|---|---|")
    for case in cases:
        new_path = pathlib.Path(case) if case.endswith(".csv") else ARCHIVE / f"{case}.csv"
        name = new_path.parent.name if case.endswith(".csv") else case
        old_path = SUPERSEDED / f"{name}.csv"
        if not old_path.exists():
            old_path = ARCHIVE / f"{name}.csv"
        new, old = series(new_path), series(old_path)
        t_end = min(max(new), max(old))
        common = sorted(t for t in new if t in old and t <= t_end)
        thirds = []
        for a, b in [(0, 1 / 3), (1 / 3, 2 / 3), (2 / 3, 1)]:
            ts = [t for t in common if a * t_end <= t <= b * t_end]
            thirds.append(max(abs(new[t][2] - old[t][2]) for t in ts))
        for label, s in [("u·∇C", new), ("∇·(uC)", old)]:
            w = window_stats(s, t_end)
            diff = ", ".join(f"{d:.3f}" for d in thirds) if label == "u·∇C" else ""
            print(f"| {name} | 0–{t_end:g} | {label} | {w['mean_pz']:.3f} | {w['mean_py']:.3f} | "
                  f"{w['env'][0]:.3f}–{w['env'][1]:.3f} | {w['regime']} | "
                  f"{w['efold']:.0f} ± {w['efold_sigma']:.0f} | {diff} |")


if __name__ == "__main__":
    main(sys.argv[1:])
