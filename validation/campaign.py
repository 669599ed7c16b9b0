#!/usr/bin/env python3
"""Validation campaigns through the service (standard library only).

    python3 validation/campaign.py case SET CELLS DE [T_END [KERNEL [SPACING]]]     print the case (TOML)
    python3 validation/campaign.py submit SET CELLS DE... [--t-end T] [--kernel K] [--spacing S] [--dt DT] [--formulation log] [--server URL]
    python3 validation/campaign.py extend NAME T_END [--server URL]
    python3 validation/campaign.py archive [--partial | --live] [--server URL]

Start the service first (`shearflow up --workers N --data DIR`); its workers lease the runs,
checkpoint them, and resume them after a restart of the machine or of the service (start the
same `shearflow up` again: the database and the artifacts are under DIR). `submit` sends one
case per De with the case name as Idempotency-Key plus the commit, so submitting the same list
again never queues a run twice. `archive` downloads every succeeded run whose name is a
validation case (`fig3-64-de2`, ...) into validation/runs/NAME/ and archives its series and
metadata into validation/results/ (validation/archive.py): commit those. With --partial it
also archives the cancelled and failed ones, as far as they got, into validation/results/partial/; with
--live also the queued and running ones, from their newest checkpoint (which carries the
series so far), without stopping them.

The sets: fig3 (mid-plane spheroid, centre fixed, p0 = (0, 0.31, 0.95); the paper's Fig. 3),
fig3-p0 (the same from p0 = (0, 0.95, 0.31)), fig45 (free, from (0.5, 0.2, 0.5); Figs. 4-5; the axis 0.1 pi from z), fig45-p0 (the same
with the axis 0.4 pi from z, p0 = (0, 0.95, 0.31)), susp18 and susp54 (the paper's §3.2: 18 or 54
spheroids placed at random from one seed, t = 600 unless told, statistics over every 50 time
units; archived apart, in validation/results/suspension/).
`extend` continues the newest finished run named NAME to T_END (`POST /v1/runs/{id}/extend`:
a new run of the same name that resumes from its newest checkpoint and takes the same steps);
`archive` then keeps the extension, never the shorter run it supersedes.
validation/run.sh takes its cases from `case` too (runs without the service). A command line
that does not fit the lines above prints this text on stderr and exits with status 2; `-h` or
`--help` prints it on stdout.
"""
import datetime
import json
import os
import pathlib
import subprocess
import sys
import urllib.request

import archive

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent
SETS = {
    "fig3": ([0.0, 0.31, 0.95], [0.5, 0.0, 0.5], "fixed-center", 200),
    "fig3-p0": ([0.0, 0.95, 0.31], [0.5, 0.0, 0.5], "fixed-center", 200),
    "fig45": ([0.0, 0.31, 0.95], [0.5, 0.2, 0.5], "free", 100),
    "fig45-p0": ([0.0, 0.95, 0.31], [0.5, 0.2, 0.5], "free", 100),
}
# The suspensions of §3.2 (Figs. 7-18): that many of the paper's spheroids placed at random
# (`[random_particles]`, seed SUSPENSION_SEED: the same placement at every De), t = 600 unless
# told, with the runner's §3.2 statistics over every 50 time units.
SUSPENSIONS = {"susp18": 18, "susp54": 54}
SUSPENSION_SEED = 1
SUSPENSION_END = 600
WINDOW = 50.0


def windows(t_end):
    """`[output] particle_windows`: [0, 50], [50, 100], ... up to t_end (the last one shorter
    where t_end is not a multiple of 50)."""
    out, t0 = [], 0.0
    while t0 < t_end:
        out.append([t0, min(t0 + WINDOW, t_end)])
        t0 += WINDOW
    return out


def formulation_line(de, formulation):
    """The `[fluid]` line of the formulation: none for the default, nor for a Newtonian De = 0."""
    if formulation not in archive.FORMULATIONS:
        raise Usage(f"unknown formulation {formulation!r}: one of {', '.join(archive.FORMULATIONS)}")
    if formulation == "log" and float(de) == 0:
        raise Usage("De = 0 is Newtonian: it has no conformation tensor to take the log of")
    return '\nformulation = "log"' if formulation == "log" else ""


def suspension_case(set_name, cells, de, t_end=None, formulation="conformation"):
    """The case of a suspension run, as TOML: SUSPENSIONS[set_name] random spheroids of the
    paper's size in its Couette flow (Newtonian at De = 0, else Giesekus α = 0.2, η_r = 0.091)."""
    de, t_end = float(de), float(t_end or SUSPENSION_END)
    fluid = 'model = "newtonian"' if de == 0 else f'model = "giesekus"\nde = {de:g}\nalpha = 0.2\neta_r = 0.091'
    fluid += formulation_line(de, formulation)
    suffix = "-log" if formulation == "log" else ""
    return f"""name = "{set_name}-{int(cells)}-de{de:g}{suffix}"
[flow]
re = 0.5
[fluid]
{fluid}
[numerics]
cells = {int(cells)}
dt = "auto"
[run]
t_end = {t_end:g}
sample_every = 0.25
[output]
particle_windows = {json.dumps(windows(t_end))}
[random_particles]
count = {SUSPENSIONS[set_name]}
a = 0.16666666666666666
b = 0.041666666666666664
seed = {SUSPENSION_SEED}
"""


def case(set_name, cells, de, t_end=None, kernel="trilinear", spacing=1.0, dt=None, formulation="conformation"):
    """The case of a validation run, as TOML: the paper's spheroid (a = 1/6, b = 1/24) in
    Couette flow at Re = 0.5, Newtonian at De = 0, else Giesekus with α = 0.2, η_r = 0.091;
    `kernel` is `numerics.transfer_kernel` (the paper's trilinear one unless told), `spacing`
    `numerics.lagrangian_spacing` (h unless told), `dt` a fixed time step (`"auto"` unless told).
    A suspension set (SUSPENSIONS) takes none of those three. `formulation` is
    `fluid.formulation` ("conformation" unless told; "log" adds `-log` to the name)."""
    if set_name in SUSPENSIONS:
        if kernel != "trilinear" or float(spacing) != 1.0 or dt is not None:
            raise Usage(f"{set_name} takes no --kernel, --spacing or --dt")
        return suspension_case(set_name, cells, de, t_end, formulation)
    p0, pos, motion, default_end = SETS[set_name]
    de = float(de)
    if kernel not in archive.KERNELS:
        sys.exit(f"unknown kernel {kernel!r}: one of {', '.join(archive.KERNELS)}")
    spacing = float(spacing)
    dt = None if dt is None else float(dt)
    name = archive.run_name({"set": set_name, "cells": int(cells), "de": de, "kernel": kernel, "spacing": spacing,
                             "fixed_dt": dt, "formulation": formulation})
    if de == 0:
        fluid = 'model = "newtonian"'
    else:
        fluid = f'model = "giesekus"\nde = {de:g}\nalpha = 0.2\neta_r = 0.091'
    fluid += formulation_line(de, formulation)
    kernel_line = "" if kernel == "trilinear" else f'\ntransfer_kernel = "{kernel}"'
    if spacing != 1.0:
        kernel_line += f"\nlagrangian_spacing = {spacing:g}"
    return f"""name = "{name}"
[flow]
re = 0.5
[fluid]
{fluid}
[numerics]
cells = {int(cells)}
dt = {'"auto"' if dt is None else f"{dt:g}"}{kernel_line}
[run]
t_end = {t_end or default_end:g}
sample_every = 0.25
[[particles]]
a = 0.16666666666666666
b = 0.041666666666666664
position = {json.dumps(pos)}
orientation = {json.dumps(p0)}
motion = "{motion}"
"""


class Usage(Exception):
    """A command line that does not fit the usage: `main` prints why and the usage, exits 2."""


def number(what, value, kind=float):
    """`kind(value)`, or `Usage` naming `what`."""
    try:
        return kind(value)
    except ValueError:
        raise Usage(f"{what} must be {'an integer' if kind is int else 'a number'}, not {value!r}") from None


def checked(set_name, cells, des):
    """Refuses (`Usage`) an unknown set, a CELLS that is not an integer, a DE that is not a number."""
    if set_name not in SETS and set_name not in SUSPENSIONS:
        raise Usage(f"unknown set {set_name!r}: one of {', '.join([*SETS, *SUSPENSIONS])}")
    number("CELLS", cells, int)
    for de in des:
        number("DE", de)


def option(args, flag, default):
    if flag in args:
        i = args.index(flag)
        if i + 1 >= len(args):
            raise Usage(f"{flag} needs a value")
        value = args[i + 1]
        del args[i : i + 2]
        return value
    return default


def binary():
    return os.environ.get("SHEARFLOW_BIN", str(ROOT / "target" / "release" / "shearflow"))


def commit():
    return subprocess.run(
        ["git", "-C", str(ROOT), "rev-parse", "--short", "HEAD"], capture_output=True, text=True
    ).stdout.strip()


def submit(args, server):
    t_end = option(args, "--t-end", None)
    kernel = option(args, "--kernel", "trilinear")
    spacing = number("--spacing", option(args, "--spacing", "1"))
    dt = option(args, "--dt", None)
    formulation = option(args, "--formulation", "conformation")
    for what, value in [("--t-end", t_end), ("--dt", dt)]:
        if value is not None:
            number(what, value)
    if len(args) < 3:
        raise Usage("submit needs SET, CELLS and at least one DE")
    set_name, cells, des = args[0], args[1], args[2:]
    checked(set_name, cells, des)
    cases = HERE / "runs" / "cases"
    cases.mkdir(parents=True, exist_ok=True)
    for de in des:
        text = case(set_name, cells, de, t_end and float(t_end), kernel, spacing, dt, formulation)
        name = text.split('"')[1]
        path = cases / f"{name}.toml"
        path.write_text(text)
        default_end = SUSPENSION_END if set_name in SUSPENSIONS else SETS[set_name][3]
        key = f"{name}-t{t_end or default_end}-{commit()}"
        out = subprocess.run(
            [binary(), "submit", "--server", server, "--idempotency-key", key, str(path)],
            capture_output=True,
            text=True,
        )
        print(f"{name}: {out.stdout.strip() or out.stderr.strip()}")


def extend(args, server):
    """`shearflow extend` of the newest run named NAME that no other run extends."""
    if len(args) != 2:
        raise Usage("extend needs NAME and T_END")
    name, t_end = args[0], number("T_END", args[1])
    listed = runs(server)
    superseded = {r["extends"] for r in listed if r.get("extends") is not None}
    mine = [r for r in listed if r.get("name") == name and r["id"] not in superseded]
    if not mine:
        raise Usage(f"no run named {name!r} on {server}")
    run = mine[0]
    out = subprocess.run(
        [binary(), "extend", str(run["id"]), "--t-end", f"{t_end:g}", "--server", server,
         "--idempotency-key", f"{name}-extend-{run['id']}-t{t_end:g}"],
        capture_output=True,
        text=True,
    )
    print(f"{name}: run {run['id']} ({run['state']}, t_end {run.get('t_end')}): "
          f"{out.stdout.strip() or out.stderr.strip()}")


def get(server, path):
    with urllib.request.urlopen(server + path) as r:
        return r.read()


def runs(server):
    out, cursor = [], None
    while True:
        page = json.loads(get(server, "/v1/runs?limit=100" + (f"&cursor={cursor}" if cursor else "")))
        out += page["runs"]
        cursor = page.get("next_cursor")
        if not cursor:
            return out


def extended_case(text, resolved):
    """The TOML case `text` (as `case` writes it) with `t_end` and `dt` of the resolved case of
    an extension (`POST /v1/runs/{id}/extend`: the same case with a later t_end and the step
    written out; Python's repr of a float reads back to the same bits)."""
    lines = []
    for line in text.splitlines():
        key = line.split("=")[0].strip()
        if key == "t_end":
            line = f"t_end = {float(resolved['t_end'])!r}"
        elif key == "dt":
            line = f"dt = {float(resolved['dt'])!r}"
        lines.append(line)
    return "\n".join(lines) + "\n"


def live_provenance(server, run):
    """The provenance of a run none of whose attempts has ended with outputs (each was released
    by a stop, which uploads checkpoints only): built from the server's record of the run
    (`GET /v1/runs/{id}/provenance`: the case hash, each attempt's worker and its build) and the
    plan that this machine's binary makes of the case file `submit` wrote
    (validation/runs/cases/NAME.toml), which must hash to the run's case. The wall time is the
    sum of the attempts' lease times so far (queue waits excluded). Marked
    `"synthesized": true`. An extension's case is that file with the run's `t_end` and step
    written in (`extended_case`). None, with a line on stdout, where that case file is missing
    or plans another case."""
    name, record = run["name"], json.loads(get(server, f"/v1/runs/{run['id']}/provenance"))
    path = HERE / "runs" / "cases" / f"{name}.toml"
    if not path.exists():
        print(f"{name}: run {run['id']}: no ended attempt and no case file {path}: skipped")
        return None
    if run.get("extends") is not None:
        extended = HERE / "runs" / "cases" / f"{name}.extended-{run['id']}.toml"
        extended.write_text(extended_case(path.read_text(), record["case"]))
        path = extended
    out = subprocess.run([binary(), "validate", "--json", str(path)], capture_output=True, text=True)
    plan = json.loads(out.stdout or "{}")
    if plan.get("case_hash") != record["case_hash"]:
        print(f"{name}: run {run['id']}: {path} plans {plan.get('case_hash')}, the run is {record['case_hash']}: skipped")
        return None
    if run.get("extends") is not None:
        # as the worker's plan of an extension says (`RunPlan::continues`)
        plan["continues"] = json.loads(get(server, f"/v1/runs/{run['extends']}"))["case_hash"]
    attempts = record["attempts"]
    info = attempts[-1]["worker_info"]
    now = datetime.datetime.now(datetime.timezone.utc)

    def at(stamp):
        return datetime.datetime.fromisoformat(stamp.replace("Z", "+00:00")) if stamp else now
    wall = sum((at(a["ended_at"]) - at(a["started_at"])).total_seconds() for a in attempts)
    return json.dumps({
        "synthesized": True,
        "plan": plan,
        "build": {"git_commit": info["git_commit"], "git_dirty": info["git_dirty"]},
        "host": {"cpu_model": info["cpu_model"]},
        "threads": info["threads"],
        "wall_seconds": wall,
        "outcome": {"outcome": "running"},
        "attempts": attempts,
    }, indent=1).encode()


def archive_all(server, partial, live=False):
    """Archives every succeeded validation run; with `partial`, also every cancelled or failed
    one (its series so far, or up to its divergence, into validation/results/partial/, the
    outcome in its metadata: cancel the runs that a session cannot
    finish, archive them, and resume them later with `POST /v1/runs/{id}/resume`); with
    `live`, also every queued or running one, from the series its newest checkpoint carries
    (as a cancelled or failed one whose attempts were all released, which uploaded no series)
    (the run goes on; the metadata are those of its last ended attempt's provenance.json,
    with the checkpoint's t and step, or `live_provenance` where no attempt has ended yet)."""
    listed_runs = runs(server)
    # a run that another extends (`POST /v1/runs/{id}/extend`) is superseded by it: the
    # extension's series holds the same rows and goes on
    superseded = {r["extends"] for r in listed_runs if r.get("extends") is not None}
    for run in listed_runs:
        name = run.get("name") or ""
        if run["id"] in superseded:
            print(f"{name}: run {run['id']} is extended by a later run: skipped")
            continue
        done = run["state"] == "succeeded"
        going = live and run["state"] in ("queued", "running")
        suspension = bool(archive.SUSP_NAME.match(name))
        store = archive.archive_suspension if suspension else archive.archive
        if not (archive.RUN_NAME.match(name) or suspension) or not (
                done or going or ((partial or live) and run["state"] in ("cancelled", "failed"))):
            continue
        listed = json.loads(get(server, f"/v1/runs/{run['id']}/artifacts"))["artifacts"]
        names = {a["name"] for a in listed}
        d = HERE / "runs" / name
        # a run cancelled (or failed) after stops that released it has checkpoints but no
        # uploaded series: archive it from its newest checkpoint, as a live one
        stopped = run["state"] in ("cancelled", "failed") and "series.csv" not in names
        if going or stopped:
            checkpoints = [a for a in listed if a.get("kind") == "checkpoint"]
            if not checkpoints:
                print(f"{name}: run {run['id']} has no checkpoint yet: skipped")
                continue
            if "provenance.json" in names:
                provenance = get(server, f"/v1/runs/{run['id']}/artifacts/provenance.json")
            else:
                # no attempt has ended with outputs yet (the first ones were released by stops)
                provenance = live_provenance(server, run)
                if provenance is None:
                    continue
            newest = max(checkpoints, key=lambda a: a["step"])
            out = archive.checkpoint_outputs(get(server, newest["href"]))
            if out["particles"] is None:
                print(f"{name}: run {run['id']}: its checkpoint carries no particle series: skipped")
                continue
            d.mkdir(parents=True, exist_ok=True)
            (d / "series.csv").write_bytes(out["series"])
            (d / "particles.csv").write_bytes(out["particles"])
            (d / "provenance.json").write_bytes(provenance)
            (d / "live").write_text(json.dumps({"t": out["t"], "step": out["step"], "checkpoint": newest["name"],
                                                "outcome": "running" if going else run["state"]}))
            for stat in archive.SUSPENSION_FILES:
                (d / stat).unlink(missing_ok=True)  # a checkpoint carries no window statistics
            how = "live" if going else f"({run['state']})"
            if store(d, partial=True):
                print(f"{name}: run {run['id']} archived {how} from {newest['name']} (t = {out['t']:g})")
            else:
                print(f"{name}: run {run['id']} NOT archived ({how}, t = {out['t']:g}): see above")
            continue
        if not {"series.csv", "provenance.json"} <= names:
            # cancelled before its first upload (no checkpoint, no series): nothing to keep
            print(f"{name}: run {run['id']} has no series yet: skipped")
            continue
        d.mkdir(parents=True, exist_ok=True)
        (d / "live").unlink(missing_ok=True)
        for artifact in ["particles.csv", "series.csv", "provenance.json", *archive.SUSPENSION_FILES]:
            if artifact in names:
                (d / artifact).write_bytes(get(server, f"/v1/runs/{run['id']}/artifacts/{artifact}"))
        if store(d, partial=not done):
            print(f"{name}: run {run['id']} archived{'' if done else ' (partial)'}")
        else:
            print(f"{name}: run {run['id']} NOT archived: see above")


def main(argv):
    """Runs the command line `argv`; returns the exit status."""
    args = list(argv)
    if "-h" in args or "--help" in args:
        sys.stdout.write(__doc__)
        return 0
    try:
        server = option(args, "--server", os.environ.get("SHEARFLOW_SERVER", "http://127.0.0.1:8640"))
        if not args:
            raise Usage("no command")
        verb, rest = args[0], args[1:]
        if verb == "case":
            if not 3 <= len(rest) <= 6:
                raise Usage("case needs SET CELLS DE [T_END [KERNEL [SPACING]]]")
            checked(rest[0], rest[1], rest[2:3])
            for what, value in zip(["T_END", "KERNEL", "SPACING"], rest[3:]):
                if what != "KERNEL":
                    number(what, value)
            sys.stdout.write(case(*rest[:3], float(rest[3]) if len(rest) > 3 else None, *rest[4:6]))
        elif verb == "submit":
            submit(rest, server)
        elif verb == "extend":
            extend(rest, server)
        elif verb == "archive":
            archive_all(server, "--partial" in rest, "--live" in rest)
        else:
            raise Usage(f"unknown command {verb!r}")
    except Usage as e:
        sys.stderr.write(f"campaign.py: {e}\n{__doc__}")
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
