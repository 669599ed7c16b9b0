#!/usr/bin/env python3
"""A lab script: the start-up of Giesekus Couette flow at several Deborah numbers, through
the service.

It reads examples/giesekus-couette-de1.toml, submits one run per De (with an
Idempotency-Key per case, so that running the script again reuses the runs instead of
queueing new ones), follows their progress over server-sent events, downloads each run's
series.csv into --out, and prints the steady wall shear stress and first normal stress
difference N1 at t_end (units of eta_0 U_c / H) beside the steady Giesekus values computed
here from the closed-form solution, as a check.

    shearflow up --workers 1 --data shearflow-data          # in another shell
    pip install ./clients/python pandas
    python examples/lab_script.py --de 0.5 1 2

With --sweep the same scan is one sweep (POST /v1/sweeps: needs a server with the sweep
endpoints of issue 16 §1) and the table is its summary.csv.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from pathlib import Path

try:
    import tomllib
except ImportError:  # Python < 3.11
    import tomli as tomllib

import shearflow

HERE = Path(__file__).resolve().parent


def steady_giesekus(de: float, alpha: float, eta_r: float):
    """Steady simple shear of the Giesekus fluid at unit shear rate, in the case's units
    (Bird, Armstrong & Hassager 1987, eqs. 4.3-7 to 4.3-9, plus the solvent): returns the
    total shear stress and N1. The same closed form as docs/verification.md §7.5."""
    eta_p = 1.0 - eta_r
    if de == 0.0:
        return 1.0, 0.0
    a = 8.0 * alpha * (1.0 - alpha) * de * de
    lam = math.sqrt((math.sqrt(1.0 + 2.0 * a) - 1.0) / a)
    f = (1.0 - lam) / (1.0 + (1.0 - 2.0 * alpha) * lam)
    shear = eta_r + eta_p * (1.0 - f) ** 2 / (1.0 + (1.0 - 2.0 * alpha) * f)
    n1 = 2.0 * eta_p * f * (1.0 - alpha * f) / (de * alpha * (1.0 - f))
    return shear, n1


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--server", default=os.environ.get("SHEARFLOW_SERVER", "http://127.0.0.1:8640"))
    parser.add_argument("--de", type=float, nargs="+", default=[0.5, 1.0, 2.0])
    parser.add_argument("--out", type=Path, default=Path("out/lab"))
    parser.add_argument("--sweep", action="store_true", help="submit the scan as one sweep")
    args = parser.parse_args()

    with open(HERE / "giesekus-couette-de1.toml", "rb") as f:
        base = tomllib.load(f)

    # SHEARFLOW_TOKEN is used when set (a server with tokens).
    with shearflow.Client(args.server) as client:
        try:
            if args.sweep:
                return run_sweep(client, base, args)
            return run_each(client, base, args)
        except shearflow.ApiError as e:
            # Every problem, with its JSON pointer into the case.
            print(e, file=sys.stderr)
            return 2


def run_each(client: shearflow.Client, base: dict, args) -> int:
    runs = {}
    for de in args.de:
        case = {**base, "name": f"lab-de{de:g}", "fluid": {**base["fluid"], "de": de}}
        runs[de] = client.submit(case, idempotency_key=f"lab-script/giesekus-de{de:g}")
        print(f"De = {de:g}: run {runs[de].id} ({runs[de].info['state']})")

    t_end = base["run"]["t_end"]
    print(f"{'De':>5} {'run':>5} {'state':>10} {'wall stress':>12} {'steady':>8} {'N1':>8} {'steady':>8}")
    for de, run in runs.items():
        for sample in run.progress():  # live, reconnecting with Last-Event-ID if need be
            if sys.stderr.isatty():
                print(f"  run {run.id}: t = {sample['t']:6.2f} / {t_end:g}", end="\r",
                      file=sys.stderr, flush=True)
        if sys.stderr.isatty():
            print(" " * 40, end="\r", file=sys.stderr, flush=True)
        run.wait()
        path = run.download("series.csv", args.out / f"de-{de:g}")
        series = run.series(pandas=False)  # a DataFrame with run.series() and pandas
        shear, n1 = steady_giesekus(de, base["fluid"]["alpha"], base["fluid"]["eta_r"])
        print(
            f"{de:5g} {run.id:5d} {run.state:>10} {series['wall_shear_stress'][-1]:12.4f} "
            f"{shear:8.4f} {series['n1'][-1]:8.4f} {n1:8.4f}   {path}"
        )
    return 0


def run_sweep(client: shearflow.Client, base: dict, args) -> int:
    sweep = client.sweep(base, grid={"/fluid/de": args.de}, name="lab-script",
                         idempotency_key="lab-script/giesekus-sweep-" + ",".join(f"{d:g}" for d in args.de))
    print(f"sweep {sweep.id}: {sweep.counts()}")
    sweep.wait()
    print(sweep.summary())
    return 0


if __name__ == "__main__":
    sys.exit(main())
