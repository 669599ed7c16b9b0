#!/usr/bin/env python3
"""Side by side with CaNS (issue 14, Report): the Newtonian plane-Couette start-up from rest.

    python3 bench/peers/cans_vs_shearflow.py --cans /work/peers/cans/build/cans \\
        --shearflow target/release/shearflow [--cans-omp /work/peers/cans-omp/build/cans] \\
        [--grids 64,128] [--dts 1e-4,2.5e-4,5e-4] [--repeats 2] [--out FILE]

Builds and fetches nothing (bench/peers/README.md says how CaNS was built) and is not part
of CI. For each grid n (a cubic box of side 1 = the gap H, n³ cells) and each time step dt
it writes both codes' inputs for the same problem, runs them on two cores, and prints one
table: the error of the wall shear stress at t = 0.05 against the exact series
(validation/accuracy.py's `newtonian_wall_stress`) and the wall time to reach it.

The problem (docs/accuracy.md): walls at y = ±½ moving at ±½ (shear rate 1), Re = 0.5, so
the kinematic viscosity is 1/Re = 2 in these units; periodic in x and z; from rest at t = 0;
to t = 0.05. shearflow: the default domain (1 × 1 × 1), `cells = n`, `dt = dt`, two threads,
no checkpoints. CaNS: its wall-normal direction is its third (z), so our y is CaNS's z
(z = y + ½) and our z is CaNS's y; `l = 1, 1, 1`, `ng = n, n, n`, uniform grid,
`visci = 0.5`, `inivel = 'zer'`, u = ∓½ on the walls, `dt_f = dt`, fully implicit diffusion
(`is_impdiff = T`: per Runge-Kutta substep a Crank-Nicolson Helmholtz solve per component,
like our Crank-Nicolson step; explicit diffusion at ν = 2 would need dt ≲ 1.65/12 h²/ν,
1.7e-5 at 64³). No output except one mean-velocity profile at the last step, no checkpoint,
the divergence checked once at the end.

Both errors use the same estimator: the wall gradient one-sided from the first cell centre
to the wall, (u_wall − u_first)/(h/2), averaged over x–z and over both walls. For shearflow
this is `wall_shear_stress` of series.csv (solver/src/diagnostics.rs); for CaNS it is
computed here from its x–y averaged u profile (data/umean_z_fld_NNNNNNN.out).

Runs are interleaved (for each repeat, each grid and step: shearflow, then CaNS in each mode)
and the minimum over repeats is reported, with the 1-minute load average sampled before each
run. `wall` is the process's wall time (start-up, FFT plans, the time loop, the output), the
figure compared; `loop` is what each code clocks itself: shearflow's provenance `wall_seconds`
(model set-up, FFT plans and the time loop), CaNS's per-step times summed (`is_timing = T`:
the time loop alone).
"""

import argparse
import csv
import importlib.util
import json
import os
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile
import time

HERE = pathlib.Path(__file__).resolve().parent
ROOT = HERE.parent.parent
T_END = 0.05
RE = 0.5
WALL_SPEED = 0.5


def exact_wall_stress():
    """validation/accuracy.py's series at t = 0.05, Re = 0.5 (imported, not copied)."""
    spec = importlib.util.spec_from_file_location("accuracy", ROOT / "validation" / "accuracy.py")
    acc = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(acc)
    assert acc.RE_STARTUP == RE and acc.T_NEWTONIAN == T_END
    return acc.newtonian_wall_stress(T_END)


def steps_for(dt):
    steps = round(T_END / dt)
    if abs(steps * dt - T_END) > 1e-12 * T_END:
        raise SystemExit(f"dt = {dt} does not divide t = {T_END}")
    return steps


# ------------------------------------------------------------------------------ shearflow


def shearflow_case(n, dt):
    return f"""# Newtonian plane-Couette start-up from rest (bench/peers)
[flow]
re = {RE}
[fluid]
model = "newtonian"
[initial]
flow = "rest"
[numerics]
cells = {n}
dt = {dt!r}
[run]
t_end = {T_END}
sample_every = {T_END}
"""


def run_shearflow(binary, n, dt, threads, tmp):
    case = tmp / "case.toml"
    case.write_text(shearflow_case(n, dt))
    out = tmp / "out"
    cmd = [binary, "run", str(case), "--out", str(out), "--quiet", "--no-checkpoints",
           "--threads", str(threads)]
    t0 = time.perf_counter()
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    wall = time.perf_counter() - t0
    with open(out / "series.csv") as f:
        last = list(csv.DictReader(f))[-1]
    prov = json.loads((out / "provenance.json").read_text())
    if int(last["step"]) != steps_for(dt) or abs(float(last["t"]) - T_END) > 1e-9:
        raise SystemExit(f"shearflow stopped at step {last['step']}, t = {last['t']}")
    build = prov.get("build", {})
    return {
        "tau": float(last["wall_shear_stress"]),
        "wall": wall,
        "loop": prov.get("wall_seconds"),
        "divergence": float(last["max_divergence"]),
        "version": f"{build.get('git_commit', '?')[:7]}{'-dirty' if build.get('git_dirty') else ''}"
                   f" ({prov.get('host', {}).get('simd', '?')})",
    }


# ----------------------------------------------------------------------------------- CaNS


def cans_input(n, dt, dims):
    steps = steps_for(dt)
    return f"""&dns
ng(1:3) = {n}, {n}, {n}
l(1:3) = 1., 1., 1.
gtype = 1, gr = 0.
cfl = 0.95, dtmax = 1.e5, dt_f = {dt!r}
visci = {RE}
inivel = 'zer'
is_wallturb = F
nstep = {steps}, time_max = {T_END}, tw_max = 1.
stop_type(1:3) = T, F, F
restart = F, is_overwrite_save = T, nsaves_max = 0
icheck = {steps}, iout0d = 0, iout1d = {steps}, iout2d = 0, iout3d = 0, isave = 0
cbcvel(0:1,1:3,1) = 'P','P',  'P','P',  'D','D'
cbcvel(0:1,1:3,2) = 'P','P',  'P','P',  'D','D'
cbcvel(0:1,1:3,3) = 'P','P',  'P','P',  'D','D'
cbcpre(0:1,1:3)   = 'P','P',  'P','P',  'N','N'
bcvel(0:1,1:3,1) =  0.,0.,   0.,0.,   {-WALL_SPEED},{WALL_SPEED}
bcvel(0:1,1:3,2) =  0.,0.,   0.,0.,   0.,0.
bcvel(0:1,1:3,3) =  0.,0.,   0.,0.,   0.,0.
bcpre(0:1,1:3)   =  0.,0.,   0.,0.,   0.,0.
bforce(1:3) = 0., 0., 0.
is_forced(1:3) = F, F, F
velf(1:3) = 0., 0., 0.
dims(1:2) = {dims[0]}, {dims[1]}, ipencil_axis = 1
/

&numerics
is_impdiff = T, is_impdiff_1d = F
is_poisson_dtdma = F
/

&other_options
is_debug = F, is_timing = T
/

&io
io_backend = 'mpiio'
/
"""


def cans_wall_stress(profile, n):
    """The one-sided wall gradient of the x–y averaged u profile, as diagnostics.rs does."""
    rows = [line.split() for line in profile.read_text().splitlines() if line.strip()]
    u = [float(r[1]) for r in rows]
    if len(u) != n:
        raise SystemExit(f"{profile}: {len(u)} points, expected {n}")
    h = 1.0 / n
    bottom = (u[0] + WALL_SPEED) * 2.0 / h
    top = (WALL_SPEED - u[-1]) * 2.0 / h
    return (bottom + top) / 2.0


def run_cans(binary, n, dt, mode, tmp):
    """mode: ('mpi', ranks) or ('omp', threads), the latter a binary built with OPENMP=1."""
    kind, count = mode
    dims = (1, count) if kind == "mpi" else (1, 1)
    (tmp / "input.nml").write_text(cans_input(n, dt, dims))
    (tmp / "data").mkdir()
    env = dict(os.environ, OMP_NUM_THREADS=str(count if kind == "omp" else 1),
               OMPI_ALLOW_RUN_AS_ROOT="1", OMPI_ALLOW_RUN_AS_ROOT_CONFIRM="1")
    ranks = count if kind == "mpi" else 1
    cmd = ["mpirun", "-np", str(ranks)]
    if kind == "omp":
        cmd += ["--bind-to", "none"]
    cmd += [binary]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=tmp, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0 or "*** Fim ***" not in proc.stdout:
        sys.stderr.write(proc.stdout[-3000:] + proc.stderr[-3000:])
        raise SystemExit(f"CaNS failed (exit {proc.returncode}) in {tmp}")
    # per step: "Average, minimum & maximum elapsed time:" then the three numbers
    lines = proc.stdout.splitlines()
    loop = sum(float(lines[i + 1].split()[0]) for i, line in enumerate(lines)
               if "Average, minimum & maximum elapsed time" in line)
    div = re.findall(r"Maximum =\s*(\S+)", proc.stdout)
    steps = steps_for(dt)
    return {
        "tau": cans_wall_stress(tmp / "data" / f"umean_z_fld_{steps:07d}.out", n),
        "wall": wall,
        "loop": loop,
        "divergence": float(div[-1]) if div else None,
        "version": f"CaNS {source_commit(binary)}",
    }


# ---------------------------------------------------------------------------------- main


def parse_dts(spec, grids):
    """'1e-4,5e-4' (every grid) or '64:1e-4,128:5e-4' (per grid), as (grid, dt) pairs."""
    pairs = set()
    for item in spec.split(","):
        if ":" in item:
            g, dt = item.split(":")
            pairs.add((int(g), float(dt)))
        else:
            pairs.update((g, float(item)) for g in grids)
    for _, dt in pairs:
        steps_for(dt)
    return sorted(p for p in pairs if p[0] in grids)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cans", help="a CaNS executable (MPI build); required unless --table")
    ap.add_argument("--cans-omp", help="a CaNS executable built with OPENMP=1 (1 rank, 2 threads)")
    ap.add_argument("--shearflow", help="a shearflow binary; required unless --table")
    ap.add_argument("--grids", default="64,128")
    ap.add_argument("--dts", default="1e-4,2.5e-4,5e-4",
                    help="time steps, each run for each grid (e.g. 64:1e-4,64:5e-4,128:1e-4 to "
                         "give a grid its own)")
    ap.add_argument("--cans-dts", help="CaNS's own time steps, in --dts's syntax (default: --dts)")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--cores", type=int, default=2)
    ap.add_argument("--codes", default="shearflow,cans-mpi,cans-omp",
                    help="which of shearflow, cans-mpi, cans-omp to run")
    ap.add_argument("--out", help="also write the table to FILE and the raw records (JSON lines, "
                                  "one a run) to FILE.jsonl")
    ap.add_argument("--table", metavar="JSONL", nargs="+",
                    help="run nothing: print one table of the records stored in these files")
    if "--table" in sys.argv:
        args = ap.parse_args()
        records = [json.loads(line) for f in args.table for line in open(f) if line.strip()]
        metas = [r["meta"] for r in records if "meta" in r]
        records = [r for r in records if "meta" not in r]
        meta = dict(metas[0]) if metas else {}
        ends = sorted(r["at"] for r in records)
        print(render(records, exact_wall_stress(), f"the runs ended between {ends[0]}",
                     f"{ends[-1]} UTC (stored records)", meta))
        return
    args = ap.parse_args()
    if not (args.cans and args.shearflow):
        ap.error("--cans and --shearflow are required (or --table JSONL)")

    grids = [int(g) for g in args.grids.split(",")]
    codes = args.codes.split(",")
    if "cans-omp" in codes and not args.cans_omp:
        codes.remove("cans-omp")
    ours = parse_dts(args.dts, grids)
    theirs = parse_dts(args.cans_dts or args.dts, grids)
    # (grid, dt, code), coarse grids and large steps first, the codes interleaved
    runs = sorted({(n, dt, c) for c in codes for n, dt in (ours if c == "shearflow" else theirs)},
                  key=lambda r: (r[0], -r[1], codes.index(r[2])))
    for b in [args.cans, args.shearflow] + ([args.cans_omp] if args.cans_omp else []):
        if not (pathlib.Path(b).is_file() and os.access(b, os.X_OK)):
            raise SystemExit(f"not an executable: {b}")
    if shutil.which("mpirun") is None:
        raise SystemExit("mpirun not found (openmpi-bin)")

    exact = exact_wall_stress()
    records = []
    raw = open(args.out + ".jsonl", "w") if args.out else None
    started = time.strftime("started %Y-%m-%d %H:%M:%S UTC", time.gmtime())
    meta = {"started": started, "cores": args.cores, "repeats": args.repeats,
            "host": os.uname().nodename, "cpus": os.cpu_count(), "cpu": cpu_model(),
            "cans_source": source_commit(args.cans), "mpirun": first_line(["mpirun", "--version"]),
            "argv": sys.argv[1:]}
    if raw:
        raw.write(json.dumps({"meta": meta}, sort_keys=True) + "\n")
    for rep in range(args.repeats):
        for n, dt, code in runs:
            load = os.getloadavg()[0]
            with tempfile.TemporaryDirectory(prefix="peers-") as tmp:
                tmp = pathlib.Path(tmp)
                if code == "shearflow":
                    r = run_shearflow(args.shearflow, n, dt, args.cores, tmp)
                elif code == "cans-mpi":
                    r = run_cans(args.cans, n, dt, ("mpi", args.cores), tmp)
                else:
                    r = run_cans(args.cans_omp, n, dt, ("omp", args.cores), tmp)
            r.update(code=code, n=n, dt=dt, steps=steps_for(dt), repeat=rep, load=load,
                     error=abs(r["tau"] - exact) / exact,
                     at=time.strftime("%H:%M:%S", time.gmtime()))
            records.append(r)
            line = json.dumps(r, sort_keys=True)
            print(line, file=sys.stderr, flush=True)
            if raw:
                raw.write(line + "\n")
                raw.flush()
    finished = time.strftime("finished %H:%M:%S UTC", time.gmtime())
    table = render(records, exact, started, finished, meta)
    print(table)
    if args.out:
        pathlib.Path(args.out).write_text(table + "\n")


def first_line(cmd):
    try:
        out = subprocess.run(cmd, capture_output=True, text=True, check=False).stdout
    except OSError:
        return "?"
    return out.splitlines()[0].strip() if out else "?"


def cpu_model():
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "?"


def source_commit(binary):
    """The git commit of the CaNS checkout the binary was built in (BUILD/cans), if any."""
    top = pathlib.Path(binary).resolve().parent.parent
    return first_line(["git", "-C", str(top), "describe", "--always", "--dirty", "--tags"])


def render(records, exact, started, finished, meta):
    best = {}
    for r in records:
        key = (r["n"], r["code"], r["dt"])
        best.setdefault(key, []).append(r)
    counts = sorted({len(rs) for rs in best.values()})
    repeats = str(counts[0]) if len(counts) == 1 else f"{counts[0]}–{counts[-1]} (per row: the loads)"
    lines = [f"Newtonian plane-Couette start-up, Re = {RE}, t = {T_END}: wall shear stress against "
             f"the exact {exact:.7f}; {meta.get('cores', '?')} cores; {repeats} "
             f"interleaved repeats, minimum reported; {started} and {finished}; host "
             f"{meta.get('host')}, {meta.get('cpus')} logical CPUs ({meta.get('cpu', '?')}); "
             f"CaNS source {meta.get('cans_source', '?')}; {meta.get('mpirun', '?')}",
             "",
             "| grid | code | dt | steps | τ_w | error | wall (min) | loop (min) | "
             "ms/step (loop) | s per unit t (wall) | load (1 min) |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    versions = {}
    for (n, code, dt), rs in sorted(best.items(), key=lambda kv: (kv[0][0], kv[0][1], -kv[0][2])):
        w = min(r["wall"] for r in rs)
        lp = min(r["loop"] for r in rs)
        loads = "/".join(f"{r['load']:.1f}" for r in rs)
        r = rs[0]
        if len({x["tau"] for x in rs}) != 1:
            loads += " (τ differs between repeats!)"
        versions[code] = r["version"]
        lines.append(f"| {n}³ | {code} | {dt:g} | {r['steps']} | {r['tau']:.7f} | "
                     f"{r['error']:.2e} | {w:.2f} s | {lp:.2f} s | {1e3 * lp / r['steps']:.2f} | "
                     f"{w / T_END:.1f} | {loads} |")
    lines.append("")
    lines.extend(f"{code}: {v}" for code, v in sorted(versions.items()))
    # per step, at the same grid and step: the cost of a step alone
    walls = {k: min(x["wall"] for x in rs) for k, rs in best.items()}
    loops = {k: min(x["loop"] for x in rs) for k, rs in best.items()}
    errors = {k: rs[0]["error"] for k, rs in best.items()}
    others = sorted({k[1] for k in best} - {"shearflow"})
    lines.append("")
    for (n, code, dt) in sorted(k for k in best if k[1] in others):
        mine = (n, "shearflow", dt)
        if mine in best:
            lines.append(f"{n}³, dt {dt:g}, same steps: {code} / shearflow wall "
                         f"{walls[(n, code, dt)] / walls[mine]:.1f}×, loop "
                         f"{loops[(n, code, dt)] / loops[mine]:.1f}×")
    # equal error: for each grid, the error both codes reach on it (the larger of their two
    # smallest errors there, + 5 %); then each code's cheapest run, on any grid, within it
    lines.append("")
    for n in sorted({k[0] for k in best}):
        floors = {}
        for (g, code, dt), e in errors.items():
            if g == n:
                floors[code] = min(e, floors.get(code, e))
        if "shearflow" not in floors or len(floors) < 2:
            continue
        target = max(floors.values()) * 1.05

        def cheapest(code):
            return min((walls[k], k[0], k[2]) for k, e in errors.items()
                       if k[1] == code and e <= target)

        ours = cheapest("shearflow")
        for code in [c for c in others if c in floors]:
            theirs = cheapest(code)
            lines.append(f"error ≤ {target:.2e} (both reach it on {n}³): shearflow "
                         f"{ours[0]:.2f} s ({ours[1]}³, dt {ours[2]:g}), {code} {theirs[0]:.2f} s "
                         f"({theirs[1]}³, dt {theirs[2]:g}): shearflow's speed-up per unit of "
                         f"simulated time {theirs[0] / ours[0]:.2f}×")
    return "\n".join(lines)


if __name__ == "__main__":
    main()
