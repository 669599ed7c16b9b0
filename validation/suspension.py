#!/usr/bin/env python3
"""The §3.2 suspensions against the paper (Figs. 7-11, 18), from the archive only.

    python3 validation/suspension.py            # tables (markdown) on stdout
    python3 validation/suspension.py --plots    # and docs/validation/susp-*.png (matplotlib)

Reads validation/results/suspension/ (and its partial/ for runs a session could not finish;
archive.archive_suspension writes both): per run the series with the particle means
(<run>.series.csv), every particle every 1.0 (<run>.particles.csv) and, for a finished run,
the runner's window statistics (<run>.alpha_pdf.csv, <run>.phi_profile.csv). What it states
is what the paper's §3.2 says can be compared:
- the mean |p_x|, |p_y|, |p_z| over the last 50 time units reached (Figs. 8-9: at De = 0 |p_x|
  rises, then fluctuates around 0.8);
- the mean |y_p| at t = 0 and every 50 time units after (Fig. 7: flat at De = 0, slow at 0.1,
  fast at De >= 1, slower for 54 particles than for 18);
- the distribution of the angle alpha between axis and flow over the last 50 time units, in
  nine 10-degree bins (Figs. 10-11: at De = 0 a peak in 10-20 degrees, at De = 1 and 3 large in
  0-20 degrees): from the runner's alpha_pdf.csv where the run wrote it for that window, else
  computed here from the archived particles (every 1.0, so fewer samples: marked "archive");
- phi(y) of the last window the runner wrote (Fig. 18: at De = 4 with 54 particles, peaks
  near each wall for t > 1000), as the ratio of the mean phi in the outer tenth of the gap on
  each side to the mean over the gap.
Standard library only, except --plots.
"""
import csv
import json
import math
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
SUSPENSION = HERE / "results" / "suspension"
WINDOW = 50.0
BINS = 9


def rows(path):
    with open(path) as f:
        return [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)]


def runs(folder=SUSPENSION):
    """Every archived suspension run, the finished ones first: (name, metadata, partial)."""
    found = {}
    for sub, partial in ((folder, False), (folder / "partial", True)):
        if not sub.is_dir():
            continue
        for js in sorted(sub.glob("*.json")):
            if js.name.endswith(".provenance.json") or js.stem in found:
                continue
            found[js.stem] = (js.parent, json.loads(js.read_text()), partial)
    return found


def alpha_deg(px, py, pz):
    """The angle between the axis (a director: p and -p are one) and the flow, in [0, 90]."""
    return math.degrees(math.atan2(math.hypot(py, pz), abs(px)))


def alpha_pdf(particles, t0, t1):
    """The fraction of particle-samples per 10-degree bin of alpha over t0 <= t <= t1."""
    counts = [0] * BINS
    for r in particles:
        if t0 <= r["t"] <= t1:
            counts[min(int(alpha_deg(r["px"], r["py"], r["pz"]) // 10), BINS - 1)] += 1
    n = sum(counts)
    return [c / n for c in counts] if n else None


def window_means(series, t0, t1):
    """The means of the series' particle columns over t0 <= t <= t1."""
    w = [r for r in series if t0 <= r["t"] <= t1]
    return {k: sum(r[k] for r in w) / len(w) for k in ("mean_abs_px", "mean_abs_py", "mean_abs_pz")} if w else None


def yp_at(series, t):
    """mean |y_p| at the sample nearest t."""
    return min(series, key=lambda r: abs(r["t"] - t))["mean_abs_yp"]


def last_window(path):
    """The last window's rows of a runner window file: (t_start, t_end, rows)."""
    if not path.exists():
        return None
    all_rows = rows(path)
    if not all_rows:
        return None
    last = max(r["window"] for r in all_rows)
    w = [r for r in all_rows if r["window"] == last]
    return w[0]["t_start"], w[0]["t_end"], w


def summary(folder, name, meta):
    """What the tables say of one run."""
    series = rows(folder / f"{name}.series.csv")
    particles = rows(folder / f"{name}.particles.csv")
    t = series[-1]["t"]
    t0 = max(0.0, t - WINDOW)
    out = {"name": name, "de": meta["de"], "t": t, "window": (t0, t),
           "means": window_means(series, t0, t),
           "yp": [(s, yp_at(series, s)) for s in [k * WINDOW for k in range(int(t // WINDOW) + 1)]]}
    runner_pdf = last_window(folder / f"{name}.alpha_pdf.csv")
    if runner_pdf and abs(runner_pdf[0] - t0) < 1e-6 and abs(runner_pdf[1] - t) < 1e-6:
        out["pdf"], out["pdf_from"] = [r["fraction"] for r in runner_pdf[2]], "runner"
    else:
        out["pdf"], out["pdf_from"] = alpha_pdf(particles, t0, t), "archive"
    phi = last_window(folder / f"{name}.phi_profile.csv")
    if phi:
        values = [r["phi"] for r in phi[2]]
        tenth = max(1, len(values) // 10)
        mean = sum(values) / len(values)
        out["phi"] = (phi[0], phi[1], sum(values[:tenth]) / tenth / mean if mean else float("nan"),
                      sum(values[-tenth:]) / tenth / mean if mean else float("nan"))
    return out


def tables(found):
    lines = ["| run | reached t | mean (\\|p_x\\|, \\|p_y\\|, \\|p_z\\|), last 50 | mean \\|y_p\\| at t = 0, 50, 100, ... | alpha-PDF, last 50 (fraction per 10°, 0-90°) | phi near the walls / mean (last window) |",
             "|---|---|---|---|---|---|"]
    for name, (folder, meta, partial) in found.items():
        s = summary(folder, name, meta)
        m = s["means"]
        means = f"({m['mean_abs_px']:.3f}, {m['mean_abs_py']:.3f}, {m['mean_abs_pz']:.3f})" if m else "–"
        yp = ", ".join(f"{v:.3f}" for _, v in s["yp"])
        pdf = " ".join(f"{f:.2f}" for f in s["pdf"]) + f" ({s['pdf_from']})" if s["pdf"] else "–"
        phi = f"{s['phi'][2]:.2f} / {s['phi'][3]:.2f} (t = {s['phi'][0]:g}-{s['phi'][1]:g})" if "phi" in s else "–"
        lines.append(f"| {name}{' (partial)' if partial else ''} | {s['t']:.1f} | {means} | {yp} | {pdf} | {phi} |")
    return "\n".join(lines)


def plots(found, out=HERE.parent / "docs" / "validation"):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    out.mkdir(parents=True, exist_ok=True)
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for name, (folder, meta, partial) in found.items():
        series = rows(folder / f"{name}.series.csv")
        t = [r["t"] for r in series]
        axes[0].plot(t, [r["mean_abs_yp"] for r in series], label=name)
        axes[1].plot(t, [r["mean_abs_px"] for r in series], label=f"{name} |p_x|")
    axes[0].set(xlabel="t", ylabel="mean |y_p|", title="Fig. 7: migration")
    axes[1].set(xlabel="t", ylabel="mean |p_x|", title="Figs. 8-9: alignment with the flow")
    for a in axes:
        a.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "susp-means.png", dpi=110)
    fig, ax = plt.subplots(figsize=(6, 4))
    for name, (folder, meta, partial) in found.items():
        s = summary(folder, name, meta)
        if s["pdf"]:
            ax.plot([5 + 10 * k for k in range(BINS)], s["pdf"], "o-", label=f"{name} (t {s['window'][0]:g}-{s['window'][1]:g})")
    ax.set(xlabel="alpha (degrees)", ylabel="fraction per 10°", title="Figs. 10-11: alpha-PDF, last 50 time units")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "susp-alpha-pdf.png", dpi=110)


def main(argv):
    found = runs()
    if not found:
        print(f"no suspension runs archived in {SUSPENSION}")
        return 0
    print(tables(found))
    if "--plots" in argv:
        plots(found)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
