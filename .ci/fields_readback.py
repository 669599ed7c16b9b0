"""Reads a run's field snapshots back with VTK's own readers and checks them against the
solver's other outputs of the same run (profiles.csv, series.csv, particles.csv) and against
the exact initial state. Usage: fields_readback.py OUT_DIR (a run of .ci/fields.sh's case)."""

import csv
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from vtkmodules.util.numpy_support import vtk_to_numpy
from vtkmodules.vtkIOXML import vtkXMLImageDataReader, vtkXMLPolyDataReader

out = Path(sys.argv[1])
fields = out / "fields"
failures = []


def check(ok, what):
    if not ok:
        failures.append(what)


def rows(name):
    with open(out / name) as f:
        return list(csv.DictReader(f))


profiles, series, particles = rows("profiles.csv"), rows("series.csv"), rows("particles.csv")
case_a, case_b = 0.25, 0.125  # the semi-axes of .ci/fields.sh's particle

collection = ET.parse(fields / "fields.pvd").getroot().find("Collection")
entries = [(float(d.get("timestep")), d.get("part"), d.get("file")) for d in collection]
times = sorted({t for t, _, _ in entries})
check(len(times) == 3, f"3 snapshot times in the .pvd, got {times}")

for t in times:
    files = {part: name for tt, part, name in entries if tt == t}
    img = vtkXMLImageDataReader()
    img.SetFileName(str(fields / files["0"]))
    img.Update()
    data = img.GetOutput()
    nx, ny, nz = (d - 1 for d in data.GetDimensions())
    h = data.GetSpacing()[0]
    check((nx, ny, nz) == (16, 16, 16), f"t={t}: 16^3 cells, got {(nx, ny, nz)}")
    check(data.GetSpacing() == (h, h, h) and abs(h - 1 / 16) < 1e-15, f"t={t}: spacing {data.GetSpacing()}")
    check(data.GetOrigin() == (0.0, -0.5, 0.0), f"t={t}: origin {data.GetOrigin()}")
    time = vtk_to_numpy(data.GetFieldData().GetArray("TIME"))[0]
    check(abs(time - t) <= 1e-12, f"t={t}: TIME field data {time}")
    cells = data.GetCellData()
    get = lambda name: vtk_to_numpy(cells.GetArray(name))  # noqa: E731
    # VTK cell order: x fastest, then y, then z -> shape (nz, ny, nx)
    vel = get("velocity").reshape(nz, ny, nx, 3)
    b = {c: get("B_" + c).reshape(nz, ny, nx) for c in ["xx", "yy", "zz", "xy", "xz", "yz"]}
    block = [r for r in profiles if abs(float(r["t"]) - t) <= 1e-12]
    check(len(block) == ny, f"t={t}: {ny} profile rows, got {len(block)}")
    y_centres = -0.5 + (np.arange(ny) + 0.5) * h
    for j, r in enumerate(block):
        check(abs(float(r["y"]) - y_centres[j]) < 1e-15, f"t={t}: profile y[{j}]")
        check(abs(vel[:, j, :, 0].mean() - float(r["u"])) < 1e-12, f"t={t}: mean u of plane {j}")
        for c in b:
            check(abs(b[c][:, j, :].mean() - float(r["b_" + c])) < 1e-12, f"t={t}: mean B_{c} of plane {j}")
    sample = [r for r in series if abs(float(r["t"]) - t) <= 1e-12]
    check(len(sample) == 1, f"t={t}: one series row")
    lmin = get("min_eig_B")
    check(abs(lmin.min() - float(sample[0]["min_eig_b"])) < 1e-12, f"t={t}: min eig B {lmin.min()} vs series")
    if t == 0:
        # the exact initial state: Couette flow u = y, B = I
        exact = np.broadcast_to(y_centres[None, :, None], (nz, ny, nx))
        check(np.abs(vel[..., 0] - exact).max() < 1e-15, "t=0: u = y at the cell centres")
        check(np.abs(vel[..., 1:]).max() == 0.0, "t=0: v = w = 0")
        check(all(np.abs(b[c] - (1.0 if c in ("xx", "yy", "zz") else 0.0)).max() == 0.0 for c in b), "t=0: B = I")
    inside = get("particle")
    volume = inside.sum() * h**3
    exact_volume = 4 / 3 * math.pi * case_a * case_b**2
    check(abs(volume / exact_volume - 1) < 0.15, f"t={t}: particle indicator volume {volume} vs {exact_volume}")

    poly = vtkXMLPolyDataReader()
    poly.SetFileName(str(fields / files["1"]))
    poly.Update()
    pd = poly.GetOutput()
    check(pd.GetNumberOfPoints() == 1 and pd.GetNumberOfVerts() == 1, f"t={t}: one particle vertex")
    row = [r for r in particles if abs(float(r["t"]) - t) <= 1e-12][0]
    pdata = pd.GetPointData()
    expect = {
        "centre": [float(row[k]) for k in ("x", "y", "z")],
        "axis": [float(row[k]) for k in ("px", "py", "pz")],
        "velocity": [float(row[k]) for k in ("ux", "uy", "uz")],
        "angular_velocity": [float(row[k]) for k in ("wx", "wy", "wz")],
        "semi_axes": [case_a, case_b, case_b],
    }
    for name, values in expect.items():
        got = vtk_to_numpy(pd.GetPoints().GetData())[0] if name == "centre" else vtk_to_numpy(pdata.GetArray(name))[0]
        check(np.allclose(got, values, rtol=0, atol=1e-15), f"t={t}: particle {name} {got} vs {values}")

if failures:
    print("field snapshots: FAILED")
    for f in failures:
        print("  -", f)
    sys.exit(1)
print(f"field snapshots: {len(times)} snapshots read back with VTK {__import__('vtkmodules').__version__}, every check passed")
