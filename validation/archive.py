#!/usr/bin/env python3
"""Archives finished validation runs into validation/results/ (committed; standard library only).

    python3 validation/archive.py validation/runs/fig3-64-de3 [...]

validation/runs/ (ignored by git) holds each run's full outputs and checkpoints, hundreds of
MB, and does not outlive the machine. The archive keeps what the tables and plots need:
<run>.csv, the particle's t, x, y, z and axis p at every sample (7 significant digits);
<run>.fluid.csv, the fluid's series at the same samples (t, step, wall shear stress, N1, max
|div u|, min eig B; 7 significant digits); <run>.json, the run's metadata (outcome, steps, dt
and what bound it, threads, CPU, commit, wall time, the checkpoint it was resumed from); and
<run>.provenance.json, the run's whole provenance.json (the resolved case, the plan, the
build, the host). run.sh calls this after every run;
analyze.py calls it for every run it finds and then works from the archive only.
"""
import csv
import json
import pathlib
import re
import struct
import subprocess
import sys

HERE = pathlib.Path(__file__).resolve().parent
RUNS = HERE / "runs"
ARCHIVE = HERE / "results"
ARCHIVE_COLUMNS = ["t", "x", "y", "z", "px", "py", "pz"]
FLUID_COLUMNS = ["t", "step", "wall_shear_stress", "n1", "max_divergence", "min_eig_b"]
# A run of a transfer kernel other than the paper's trilinear one carries it as a suffix
# (`fig3-48-de2-roma3`), and a node spacing other than h as `-s<spacing>` after it
# (`fig3-48-de2-s0.5`), and a fixed time step instead of "auto" as `-dt<dt>` last
# (`fig3-48-de2-dt0.0005`); the runs of the defaults keep the names they always had.
KERNELS = ("trilinear", "roma3", "peskin4")
FORMULATIONS = ("conformation", "log")
# The log-conformation formulation (`fluid.formulation = "log"`) adds `-log` last.
RUN_NAME = re.compile(r"(fig3-p0|fig3|fig45-p0|fig45)-(\d+)-de([0-9.]+)(?:-(roma3|peskin4))?(?:-s([0-9.]+))?(?:-dt([0-9.e-]+?))?(-log)?$")


# The suspensions of the paper's §3.2 (campaign.py's sets susp18 and susp54: that many random
# spheroids from a fixed seed, 64 cells): archived apart, under validation/results/suspension/,
# since their particle series holds every particle and analyze.py's Fig. 3 tables take one.
SUSP_NAME = re.compile(r"(susp18|susp54)-(\d+)-de([0-9.]+)(-log)?$")
SUSPENSION = ARCHIVE / "suspension"
SUSP_COLUMNS = ["t", "id", "x", "y", "z", "px", "py", "pz"]
SUSP_SERIES_COLUMNS = FLUID_COLUMNS + ["mean_abs_yp", "mean_abs_px", "mean_abs_py", "mean_abs_pz"]
# The runner's §3.2 statistics (docs/case-format.md, "Suspension statistics"), kept verbatim.
SUSPENSION_FILES = ("alpha_pdf.csv", "phi_profile.csv", "window_particles.csv")
# The archived particle series keeps every SUSP_EVERY-th sample (and the last): 54 particles
# every 0.25 to t = 600 would be 10 MB; every 1.0 it is a quarter of that.
SUSP_EVERY = 4


def run_name(d):
    """The canonical name of a case (`fig3-32-de2` whether run.sh was given 2 or 2.0)."""
    kernel, spacing, dt = d.get("kernel", "trilinear"), d.get("spacing", 1.0), d.get("fixed_dt")
    return (f"{d['set']}-{d['cells']}-de{d['de']:g}" + ("" if kernel == "trilinear" else f"-{kernel}")
            + ("" if spacing == 1.0 else f"-s{spacing:g}") + ("" if dt is None else f"-dt{dt:g}")
            + ("-log" if d.get("formulation", "conformation") == "log" else ""))


def load(path):
    rows = []
    with open(path) as f:
        r = csv.DictReader(f)
        for row in r:
            rows.append({k: float(v) for k, v in row.items()})
    return rows


# The first commit whose solver transports the conformation with eq. 15's u·∇C; the runs of
# earlier commits used the conservative ∇·(u C) (docs/verification.md, "Conformation transport").
NONCONSERVATIVE_SINCE = "6fae8a9"
# Where an archived run goes when a run of the same case with the other transport replaces it.
SUPERSEDED = ARCHIVE / "conservative"


def transport(commit):
    """`u·∇C` or `∇·(uC)`: the conformation transport of the solver at `commit`."""
    if not commit:
        return "unknown"
    root = HERE.parent
    known = subprocess.run(["git", "-C", str(root), "cat-file", "-e", commit + "^{commit}"],
                           capture_output=True).returncode == 0
    if not known:
        return "unknown"
    newer = subprocess.run(["git", "-C", str(root), "merge-base", "--is-ancestor",
                            NONCONSERVATIVE_SINCE, commit], capture_output=True).returncode == 0
    return "u·∇C" if newer else "∇·(uC)"


# Where runs stopped before their end go, with `partial=True` (a session that ends before its
# campaign does): kept apart so that the tables never take them for finished runs.
PARTIAL = ARCHIVE / "partial"


def archive(run, partial=False):
    """Copies a completed run's particle series and metadata into validation/results/ (a run
    of the same case with the other transport moves to validation/results/conservative/);
    with `partial`, an unfinished one's series so far into validation/results/partial/.
    Returns whether it wrote the archive (False: skipped, or a longer partial kept)."""
    if not (run / "provenance.json").exists():
        print(f"skipped {run.name}: no provenance.json (refused or still running)")
        return False
    m = meta(run)
    if partial:
        PARTIAL.mkdir(parents=True, exist_ok=True)
        kept = PARTIAL / f"{run_name(m)}.json"
        if kept.exists() and json.loads(kept.read_text())["t"] > m["t"]:
            # an earlier run of the same case got further: keep it
            print(f"kept {kept.name}: it reaches t = {json.loads(kept.read_text())['t']:g}, "
                  f"this run only t = {m['t']:g}")
            return False
        write(PARTIAL, run_name(m), run, m)
        return True
    if m["outcome"] != "completed":
        print(f"skipped {run.name}: {m['outcome']} at t = {m['t']:g} (run.sh resumes it)")
        return False
    ARCHIVE.mkdir(exist_ok=True)
    name = run_name(m)
    before = ARCHIVE / f"{name}.json"
    if before.exists():
        old = json.loads(before.read_text())
        if old.get("transport", transport(old.get("commit", ""))) != m["transport"]:
            SUPERSEDED.mkdir(exist_ok=True)
            for ext in (".csv", ".json", ".fluid.csv", ".provenance.json"):
                if (ARCHIVE / f"{name}{ext}").exists():
                    (ARCHIVE / f"{name}{ext}").rename(SUPERSEDED / f"{name}{ext}")
    write(ARCHIVE, name, run, m)
    return True


def archive_suspension(run, partial=False):
    """Archives a suspension run (its folder is named like `susp18-64-de3`) into
    validation/results/suspension/ (with `partial`, an unfinished one into its partial/,
    unless a run of the same case there got further): `<name>.series.csv`, the run's series
    (fluid and particle means) at every sample; `<name>.particles.csv`, every particle at
    every SUSP_EVERY-th sample and at the last; the runner's window statistics verbatim
    (`<name>.alpha_pdf.csv`, ...; a run archived live from its checkpoint has none yet); the
    metadata and the provenance. Returns whether it wrote the archive (False: skipped, or a
    longer partial kept)."""
    if not (run / "provenance.json").exists():
        print(f"skipped {run.name}: no provenance.json (refused or still running)")
        return False
    m = SUSP_NAME.match(run.name)
    meta_ = {"set": m.group(1), "cells": int(m.group(2)), "de": float(m.group(3)), **provenance_meta(run)}
    if meta_["formulation"] != ("log" if m.group(4) else "conformation"):
        raise SystemExit(f"{run}: the name and the run's formulation ({meta_['formulation']}) differ")
    if not partial and meta_["outcome"] != "completed":
        print(f"skipped {run.name}: {meta_['outcome']} at t = {meta_['t']:g}")
        return False
    folder = SUSPENSION / "partial" if partial else SUSPENSION
    kept = folder / f"{run.name}.json"
    if partial and kept.exists() and json.loads(kept.read_text())["t"] > meta_["t"]:
        print(f"kept {kept.name}: it reaches t = {json.loads(kept.read_text())['t']:g}, "
              f"this run only t = {meta_['t']:g}")
        return False
    folder.mkdir(parents=True, exist_ok=True)
    rows = load(run / "particles.csv")
    times = sorted({r["t"] for r in rows})
    keep = set(times[::SUSP_EVERY]) | set(times[-1:])
    with open(folder / f"{run.name}.particles.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SUSP_COLUMNS)
        for r in rows:
            if r["t"] in keep:
                w.writerow([f"{int(r[k])}" if k == "id" else f"{r[k]:.7g}" for k in SUSP_COLUMNS])
    with open(folder / f"{run.name}.series.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(SUSP_SERIES_COLUMNS)
        for r in load(run / "series.csv"):
            w.writerow([f"{int(r[k])}" if k == "step" else f"{r[k]:.7g}" for k in SUSP_SERIES_COLUMNS])
    for stat in SUSPENSION_FILES:
        target = folder / f"{run.name}.{stat}"
        if (run / stat).exists():
            target.write_bytes((run / stat).read_bytes())
        else:
            target.unlink(missing_ok=True)
    (folder / f"{run.name}.json").write_text(json.dumps(meta_, indent=1, sort_keys=True) + "\n")
    prov = json.loads((run / "provenance.json").read_text())
    (folder / f"{run.name}.provenance.json").write_text(json.dumps(prov, indent=1, sort_keys=True) + "\n")
    return True


def write(folder, name, run, m):
    """The archive's files of a run: the particle series, the fluid series, the metadata and
    the provenance."""
    with open(folder / f"{name}.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(ARCHIVE_COLUMNS)
        for row in load(run / "particles.csv"):
            w.writerow([f"{row[k]:.7g}" for k in ARCHIVE_COLUMNS])
    if (run / "series.csv").exists():
        with open(folder / f"{name}.fluid.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(FLUID_COLUMNS)
            for row in load(run / "series.csv"):
                w.writerow([f"{int(row[k])}" if k == "step" else f"{row[k]:.7g}"
                            for k in FLUID_COLUMNS])
    (folder / f"{name}.json").write_text(json.dumps(m, indent=1, sort_keys=True) + "\n")
    prov = json.loads((run / "provenance.json").read_text())
    (folder / f"{name}.provenance.json").write_text(json.dumps(prov, indent=1, sort_keys=True) + "\n")


def meta(run):
    m = RUN_NAME.match(run.name)
    prov = provenance_meta(run)
    if prov["kernel"] != (m.group(4) or "trilinear"):
        raise SystemExit(f"{run}: the name says {m.group(4) or 'trilinear'}, the run used {prov['kernel']}")
    # an extension of an "auto" run fixes the step that run took: still the name's "auto"
    auto_extended = prov["continues"] is not None and not m.group(6)
    if not auto_extended and prov["fixed_dt"] != (float(m.group(6)) if m.group(6) else None):
        raise SystemExit(f"{run}: the name says dt {m.group(6) or 'auto'}, the run used {prov['fixed_dt'] or 'auto'}")
    if auto_extended:
        prov = {**prov, "fixed_dt": None}
    if prov["spacing"] != float(m.group(5) or 1.0):
        raise SystemExit(f"{run}: the name says node spacing {m.group(5) or 1}, the run used {prov['spacing']:g}")
    if prov["formulation"] != ("log" if m.group(7) else "conformation"):
        raise SystemExit(f"{run}: the name says the {'log' if m.group(7) else 'conformation'} form, the run used {prov['formulation']}")
    return {
        "set": m.group(1),
        "cells": int(m.group(2)),
        "de": float(m.group(3)),
        **prov,
        # a run resumed from a checkpoint: its wall time is that of the last segment only
        "resumed": (run / "resumed").read_text().strip() if (run / "resumed").exists() else "",
    }


# A checkpoint file (runner/src/checkpoint.rs): magic, u32 format version, u32 header length H,
# the header (u32 length + case hash, u64 step, f64 t, u64 payload length P), the payload (u64
# samples, u64 length + series.csv, u8 flags, [u64 length + particles.csv], [u64 length +
# profiles.csv], the solver state), then a 32-byte BLAKE3 of everything before it.
CHECKPOINT_MAGIC = b"SHFLCKPT"
CHECKPOINT_FORMAT = 1


def checkpoint_outputs(data):
    """The outputs a checkpoint file (its bytes) carries: a dict of case_hash, step, t,
    samples, series (the bytes of series.csv up to the checkpoint) and particles (those of
    particles.csv, None without particles). A run's newest checkpoint is thus its series so
    far, without stopping it. ValueError on anything that is not such a file (the BLAKE3
    trailer is not checked: the standard library has no BLAKE3, and the server checked it on
    upload)."""
    def fail(why):
        raise ValueError(f"not a shearflow checkpoint: {why}")
    if len(data) < 16 or data[:8] != CHECKPOINT_MAGIC:
        fail("no magic")
    version, hlen = struct.unpack_from("<II", data, 8)
    if version != CHECKPOINT_FORMAT:
        fail(f"format version {version}, this script reads {CHECKPOINT_FORMAT}")
    header = data[16:16 + hlen]
    if len(header) != hlen or hlen < 4:
        fail("truncated header")
    (n,) = struct.unpack_from("<I", header, 0)
    if 4 + n + 24 != hlen:
        fail(f"header of {hlen} bytes for a case hash of {n}")
    case_hash = header[4:4 + n].decode()
    step, t, plen = struct.unpack_from("<QdQ", header, 4 + n)
    if len(data) != 16 + hlen + plen + 32:
        fail(f"{len(data)} bytes, the header says {16 + hlen + plen + 32}")
    payload = data[16 + hlen:16 + hlen + plen]
    at = 0

    def take(k):
        nonlocal at
        if at + k > len(payload):
            fail("payload ends inside the embedded outputs")
        at += k
        return payload[at - k:at]

    (samples,) = struct.unpack("<Q", take(8))
    (slen,) = struct.unpack("<Q", take(8))
    series = take(slen)
    flags = take(1)[0]
    if flags > 3:
        fail(f"output flags {flags}")
    particles = None
    if flags & 1:
        (plen2,) = struct.unpack("<Q", take(8))
        particles = take(plen2)
    return {"case_hash": case_hash, "step": step, "t": t, "samples": samples, "series": series,
            "particles": particles}


def provenance_meta(run):
    """What every archived run records from its provenance.json: outcome, steps, dt and what
    bound it, threads, CPU, commit, and the wall time (DIR/wall_seconds, the caller's clock,
    where the caller wrote one)."""
    prov = json.loads((run / "provenance.json").read_text())
    wall = float((run / "wall_seconds").read_text()) if (run / "wall_seconds").exists() else prov["wall_seconds"]
    # a run still going, archived from its newest checkpoint (campaign.py archive --live):
    # DIR/live holds where that checkpoint stands (and, for a cancelled or failed run archived
    # so, its state); the provenance is the last ended attempt's
    live = json.loads((run / "live").read_text()) if (run / "live").exists() else None
    return {
        "outcome": live.get("outcome", "running") if live else prov["outcome"]["outcome"],
        "t": live["t"] if live else prov["t"],
        "steps": live["step"] if live else prov["steps"],
        "dt": prov["plan"]["model"]["dt"],
        "binding": prov["plan"]["dt_choice"].get("binding", "fixed"),
        "threads": prov["threads"],
        "cpu": prov["host"]["cpu_model"],
        "commit": prov.get("build", {}).get("git_commit", ""),
        "dirty": prov.get("build", {}).get("git_dirty", False),
        "wall": wall,
        "transport": transport(prov.get("build", {}).get("git_commit", "")),
        # the runs before the option (ebd64e0) all used the trilinear kernel
        "kernel": prov["plan"]["case"].get("transfer_kernel", "trilinear"),
        "spacing": prov["plan"]["case"].get("lagrangian_spacing", 1.0),
        # the runs before the option (the log form, 2026-12-24) all used the conformation form
        "formulation": prov["plan"]["case"].get("formulation", "conformation"),
        # a number when the case fixed the step, None for "auto"
        "fixed_dt": prov["plan"]["case"]["dt"] if isinstance(prov["plan"]["case"].get("dt"), (int, float)) else None,
        # an extension (`POST /v1/runs/{id}/extend`): the case hash of the run it continues,
        # whose step its case writes out
        "continues": prov["plan"].get("continues"),
    }


if __name__ == "__main__":
    for arg in sys.argv[1:]:
        path = pathlib.Path(arg)
        (archive_suspension if SUSP_NAME.match(path.name) else archive)(path)
