#!/usr/bin/env python3
"""Self-test of the Fig. 3 classifier of analyze.py on synthetic series with known answers.

    python3 -m pytest validation/test_analyze.py      or      python3 validation/test_analyze.py

Needs numpy only (the plotting packages are imported by analyze.main, not by the classifier).
"""
import math
import pathlib
import sys

import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import analyze  # noqa: E402

DT = 0.25  # the sampling of validation/run.sh


def kayak(t_end, tau, half_period, swing0=0.3, centre=0.9, noise=1e-3, seed=1):
    """|p_z| = centre + swing0/2 e^(-t/tau) cos(2 pi t / half_period) plus Gaussian noise: one
    maximum and one minimum of |p_z| per half-orbit, the swing max - min decaying as e^(-t/tau)
    exactly (the series is self-similar over a half-period); tau = inf: sustained, tau < 0:
    growing. p_y swings with it (so the run is not steady), p_x closes the unit vector."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, t_end + DT / 2, DT)
    env = np.exp(-t / tau) if math.isfinite(tau) else np.ones_like(t)
    phase = 2 * math.pi * t / half_period
    pz = centre + 0.5 * swing0 * env * np.cos(phase) + noise * rng.standard_normal(t.size)
    py = 0.2 * env * np.sin(phase) + noise * rng.standard_normal(t.size)
    px = np.sqrt(np.clip(1.0 - pz ** 2 - py ** 2, 0.0, None))
    return t, px, py, pz


def recovered(tau, seeds=range(1, 21), **kw):
    """classify() over one synthetic kayak and several noise draws: the regime, the e-folding
    times' errors in units of their own sigma and relative to |tau|."""
    regimes, z, rel = set(), [], []
    for seed in seeds:
        c = analyze.classify(*kayak(tau=tau, seed=seed, **kw))
        assert c["orbits"] >= analyze.MIN_ORBITS, c
        regimes.add(c["regime"])
        z.append((c["efold"] - tau) / c["efold_sigma"])
        rel.append((c["efold"] - tau) / abs(tau))
    return regimes, np.array(z), np.array(rel)


def test_decaying_kayak_recovers_its_e_folding_time():
    # 400 time units: the window is the last 200, 200 / (2 * 17) = 5.9 orbits; the swing falls
    # from 0.11 to 0.028 there, against a noise of 0.001 in every sample
    regimes, z, rel = recovered(150.0, t_end=400.0, half_period=17.0, swing0=0.4)
    assert regimes == {"decaying"}
    assert np.all(np.abs(rel) <= 0.05), rel
    # the fit's sigma is the error's: ~95 % of the draws within 2 sigma, and no bias
    assert np.sum(np.abs(z) <= 2.0) >= 17, z
    assert abs(z.mean()) < 1.0, z


def test_decaying_kayak_noisier_and_faster():
    # the swing falls to 0.02 at the end, ten times the noise (0.002)
    regimes, z, rel = recovered(100.0, t_end=300.0, half_period=13.0, swing0=0.4, centre=0.75, noise=2e-3)
    assert regimes == {"decaying"}
    assert np.all(np.abs(rel) <= 0.05), rel
    assert np.sum(np.abs(z) <= 2.0) >= 16, z


def test_growing_kayak_has_a_negative_e_folding_time():
    regimes, z, rel = recovered(-300.0, t_end=200.0, half_period=12.5, swing0=0.2)
    assert regimes == {"growing"}
    assert np.all(np.abs(rel) <= 0.05), rel
    assert np.sum(np.abs(z) <= 2.0) >= 17, z


def test_sustained_kayak():
    for seed in (1, 2, 3):
        c = analyze.classify(*kayak(300.0, math.inf, half_period=17.0, swing0=0.15, seed=seed))
        assert c["regime"] == "sustained", c
        assert abs(c["rate"]) <= analyze.SIGMAS * c["rate_sigma"]
        # the swing is known to within a fraction of a per cent per orbit
        assert c["rate_sigma"] < 1e-3


def test_steady_despite_a_lattice_wobble():
    # |p_z| wobbles by 0.004 with a period of 7 (what the 32-cell runs do) and p_y by 0.002
    t = np.arange(0.0, 300.0 + DT / 2, DT)
    rng = np.random.default_rng(3)
    pz = 0.937 + 0.002 * np.sin(2 * math.pi * t / 7.0) + 1e-4 * rng.standard_normal(t.size)
    py = 0.001 * np.cos(2 * math.pi * t / 7.0)
    px = np.sqrt(1.0 - pz ** 2 - py ** 2)
    c = analyze.classify(t, px, py, pz)
    assert c["regime"] == "steady", c
    assert c["mean_window"] == "last 200"
    assert abs(c["mean_pz"] - 0.937) < 1e-3
    assert abs(c["mean_px"] - math.sqrt(1 - 0.937 ** 2)) < 2e-3
    assert c["range_pz"] < analyze.STEADY_RANGE and c["range_py"] < analyze.STEADY_RANGE
    # the wobble is smaller than SWING_MIN: no turning points
    assert analyze.turning_points(t, np.abs(pz)) == []


def test_steady_looks_only_at_the_last_200():
    # a kayak that stops at t = 150 and is still for the 200 time units after it
    t = np.arange(0.0, 350.0 + DT / 2, DT)
    pz = np.where(t < 150.0, 0.85 + 0.1 * np.cos(2 * math.pi * t / 15.0), 0.95)
    py = np.where(t < 150.0, 0.2 * np.sin(2 * math.pi * t / 15.0), 0.0)
    px = np.sqrt(1.0 - pz ** 2 - py ** 2)
    c = analyze.classify(t, px, py, pz)
    assert c["regime"] == "steady", c
    assert abs(c["mean_pz"] - 0.95) < 1e-12


def test_steady_needs_p_y_too():
    # |p_z| constant but p_y still swinging: not steady
    t = np.arange(0.0, 300.0 + DT / 2, DT)
    pz = np.full_like(t, 0.9)
    py = 0.05 * np.sin(2 * math.pi * t / 17.0)
    px = np.sqrt(1.0 - pz ** 2 - py ** 2)
    assert analyze.classify(t, px, py, pz)["regime"] != "steady"


def test_a_short_run_is_never_steady_and_averages_its_last_third():
    t = np.arange(0.0, 150.0 + DT / 2, DT)
    pz = np.where(t < 100.0, 0.5, 0.99)
    px = np.sqrt(1.0 - pz ** 2)
    c = analyze.classify(t, px, np.zeros_like(t), pz)
    assert c["regime"] == analyze.TOO_SHORT, c
    assert c["mean_window"] == "last third"
    assert abs(c["mean_pz"] - 0.99) < 1e-12


def test_too_few_orbits_is_too_short_to_classify():
    # a clearly decaying kayak, but a half-orbit of 30 gives 200 / 60 = 3.3 orbits
    c = analyze.classify(*kayak(200.0, 100.0, half_period=30.0, swing0=0.4))
    assert c["regime"] == analyze.TOO_SHORT, c
    assert c["orbits"] < analyze.MIN_ORBITS
    assert math.isnan(c["efold"])


def test_turning_points_one_max_and_one_min_per_half_orbit_despite_noise():
    half = 17.0
    t, _, _, pz = kayak(200.0, math.inf, half_period=half, swing0=0.15, noise=3e-3, seed=5)
    y = np.abs(pz)
    ext = analyze.turning_points(t, y)
    # cos starts at its maximum (t = 0 is no turning point): minima at 8.5, 25.5, ...,
    # maxima at 17, 34, ...: 23 turning points in (0, 200)
    expected = [k * half / 2 for k in range(1, int(200.0 / (half / 2)) + 1) if k * half / 2 < 200.0 - 1.0]
    assert len(ext) == len(expected), (len(ext), len(expected))
    for i, te in zip(ext, expected):
        assert abs(t[i] - te) < 1.5, (t[i], te)
    # they alternate
    d = np.sign(np.diff(y[ext]))
    assert np.all(d[1:] == -d[:-1])


def test_turning_points_drop_a_spike_closer_than_the_minimum_separation():
    t = np.arange(0.0, 100.0 + DT / 2, DT)
    y = 0.9 + 0.05 * np.cos(2 * math.pi * t / 20.0)
    clean = analyze.turning_points(t, y)
    spiky = y.copy()
    spiky[(t >= 44.0) & (t < 45.0)] -= 0.03  # a 1-time-unit dip of 0.03 > SWING_MIN on a flank
    assert analyze.turning_points(t, spiky) == clean


def test_the_fit_uncertainty_is_the_least_squares_one():
    # ln s = a - k t with known residuals: compare with numpy's own polyfit covariance
    t = np.arange(0.0, 60.0, 0.25)
    rng = np.random.default_rng(11)
    y = 0.9 + 0.05 * np.exp(-t / 50.0) * np.cos(2 * math.pi * t / 4.0) * (1 + 0.02 * rng.standard_normal(t.size))
    ext = analyze.turning_points(t, y, swing_min=1e-3, min_separation=0.5)
    k, sk, n = analyze.fit_swing(t, y, ext)
    vals = analyze.extremum_values(t, y, ext)
    ts = [0.5 * (a[0] + b[0]) for a, b in zip(vals, vals[1:]) if a[1] > b[1]]
    ss = [a[1] - b[1] for a, b in zip(vals, vals[1:]) if a[1] > b[1]]
    coef, cov = np.polyfit(ts, np.log(ss), 1, cov="unscaled")
    resid = np.log(ss) - np.polyval(coef, ts)
    assert n == len(ss)
    assert abs(k + coef[0]) < 1e-12
    assert abs(sk - math.sqrt(cov[0, 0] * np.sum(resid ** 2) / (n - 2))) < 1e-12


def test_archive_keeps_the_fluid_series_and_the_provenance():
    """archive.write: the particle series, the fluid series (step as an integer, the rest to 7
    significant digits) and the whole provenance next to the metadata."""
    import csv
    import json
    import tempfile

    import archive

    with tempfile.TemporaryDirectory() as tmp:
        run, folder = pathlib.Path(tmp) / "fig3-96-de3", pathlib.Path(tmp) / "out"
        run.mkdir()
        folder.mkdir()
        (run / "particles.csv").write_text(
            "t,id,x,y,z,px,py,pz,ux,uy,uz,wx,wy,wz\n0,0,0.5,0,0.5,0,0.31,0.95,0,0,0,0,0,0\n"
            "0.25,0,0.5,0,0.5,0.0728648412,0.3088,0.9483,0,0,0,0,0,0\n")
        (run / "series.csv").write_text(
            "t,step,wall_shear_stress,n1,max_divergence,min_eig_b,mean_abs_yp\n"
            "0,0,1.0,0,0,1,0\n0.25,125,0.9123456789,0.123456789,3.2e-14,0.98765432101,0\n")
        prov = {"plan": {"model": {"dt": 0.002}}, "build": {"git_commit": "abc"}}
        (run / "provenance.json").write_text(json.dumps(prov))
        archive.write(folder, "fig3-96-de3", run, {"set": "fig3"})
        with open(folder / "fig3-96-de3.fluid.csv") as f:
            rows = list(csv.reader(f))
        assert rows[0] == archive.FLUID_COLUMNS, rows[0]
        assert rows[2] == ["0.25", "125", "0.9123457", "0.1234568", "3.2e-14", "0.9876543"], rows[2]
        assert json.loads((folder / "fig3-96-de3.provenance.json").read_text()) == prov
        with open(folder / "fig3-96-de3.csv") as f:
            assert list(csv.reader(f))[2][4] == "0.07286484"
        # the metadata files are all analyze.py reads: the provenance is not taken for a run
        assert not analyze.RUN_NAME.match("fig3-96-de3.provenance")


def test_a_suspension_archive_keeps_every_particle_subsampled_and_the_window_statistics():
    """archive.archive_suspension: all particles at every SUSP_EVERY-th sample and the last,
    the series with the particle means, the runner's window files verbatim, apart from the
    single-particle archive (whose RUN_NAME a suspension's name does not match)."""
    import csv
    import json
    import tempfile

    import archive

    with tempfile.TemporaryDirectory() as tmp:
        run = pathlib.Path(tmp) / "susp18-64-de3"
        run.mkdir()
        times = [0.25 * k for k in range(10)]  # samples 0..9: kept 0, 4, 8 and the last, 9
        lines = ["t,id,x,y,z,px,py,pz,ux,uy,uz,wx,wy,wz"]
        for t in times:
            for i in range(2):
                lines.append(f"{t},{i},0.5,{0.1 * i},0.5,0,0.6,0.8,0,0,0,0,0,0")
        (run / "particles.csv").write_text("\n".join(lines) + "\n")
        cols = archive.SUSP_SERIES_COLUMNS
        (run / "series.csv").write_text(",".join(cols) + "\n" + "\n".join(
            ",".join("7" if c == "step" else str(t) for c in cols) for t in times) + "\n")
        (run / "alpha_pdf.csv").write_text("window,t_start,t_end,samples,alpha_lo,alpha_hi,count,fraction\n")
        prov = {"outcome": {"outcome": "completed"}, "t": 2.25, "steps": 9, "wall_seconds": 1.0,
                "threads": 1, "host": {"cpu_model": "AMD EPYC"}, "build": {"git_commit": ""},
                "plan": {"model": {"dt": 0.25}, "dt_choice": {}, "case": {"dt": "auto"}}}
        (run / "provenance.json").write_text(json.dumps(prov))
        saved = archive.SUSPENSION
        archive.SUSPENSION = pathlib.Path(tmp) / "suspension"
        try:
            archive.archive_suspension(run)
            out = archive.SUSPENSION
            with open(out / "susp18-64-de3.particles.csv") as f:
                rows = list(csv.DictReader(f))
            assert [(r["t"], r["id"]) for r in rows] == [
                (t, i) for t in ("0", "1", "2", "2.25") for i in ("0", "1")], rows
            assert rows[-1]["y"] == "0.1", rows[-1]
            with open(out / "susp18-64-de3.series.csv") as f:
                series = list(csv.reader(f))
            assert series[0] == cols and len(series) == 11 and series[1][1] == "7", series[:2]
            assert (out / "susp18-64-de3.alpha_pdf.csv").read_bytes() == (run / "alpha_pdf.csv").read_bytes()
            assert not (out / "susp18-64-de3.phi_profile.csv").exists()
            m = json.loads((out / "susp18-64-de3.json").read_text())
            assert (m["set"], m["cells"], m["de"], m["outcome"]) == ("susp18", 64, 3.0, "completed"), m
            # a shorter partial never replaces a longer one
            prov["t"], prov["outcome"]["outcome"] = 1.0, "cancelled"
            (run / "provenance.json").write_text(json.dumps(prov))
            assert archive.archive_suspension(run, partial=True)
            assert archive.archive_suspension(run, partial=True)
            assert json.loads((out / "partial" / "susp18-64-de3.json").read_text())["t"] == 1.0
            # ... and says so: campaign.py then prints "NOT archived"
            prov["t"] = 0.5
            (run / "provenance.json").write_text(json.dumps(prov))
            assert not archive.archive_suspension(run, partial=True)
            assert json.loads((out / "partial" / "susp18-64-de3.json").read_text())["t"] == 1.0
        finally:
            archive.SUSPENSION = saved
        assert not analyze.RUN_NAME.match("susp18-64-de3") and archive.SUSP_NAME.match("susp54-64-de0")


def test_a_suspension_case_has_its_count_seed_and_windows():
    """campaign.case of a suspension set: TOML with the count, the fixed seed, no explicit
    particle, and 50-unit windows that tile [0, t_end]; the single-particle options refused."""
    import tomllib

    import campaign

    c = tomllib.loads(campaign.case("susp54", 64, 0, 120.0))
    assert c["name"] == "susp54-64-de0" and c["fluid"] == {"model": "newtonian"}, c
    assert c["random_particles"]["count"] == 54 and c["random_particles"]["seed"] == campaign.SUSPENSION_SEED
    assert "particles" not in c and c["run"]["t_end"] == 120
    assert c["output"]["particle_windows"] == [[0, 50], [50, 100], [100, 120]], c["output"]
    assert tomllib.loads(campaign.case("susp18", 64, 3))["run"]["t_end"] == campaign.SUSPENSION_END
    try:
        campaign.case("susp18", 64, 3, None, "roma3")
    except campaign.Usage:
        pass
    else:
        raise AssertionError("a suspension took a kernel")


def test_the_suspension_tables_take_the_last_50_time_units():
    """suspension.summary: the particle means and the alpha-PDF over the last 50 time units
    (from the archived particles when the runner wrote no window ending there), mean |y_p|
    every 50; alpha is folded into [0, 90] (p and -p are one axis)."""
    import tempfile

    import suspension

    assert abs(suspension.alpha_deg(-1.0, 0.0, 0.0)) < 1e-12
    assert abs(suspension.alpha_deg(0.0, 0.0, -1.0) - 90.0) < 1e-12
    assert abs(suspension.alpha_deg(-math.cos(math.radians(15)), math.sin(math.radians(15)), 0.0) - 15.0) < 1e-9
    with tempfile.TemporaryDirectory() as tmp:
        folder = pathlib.Path(tmp)
        cols = ["t", "step", "mean_abs_yp", "mean_abs_px", "mean_abs_py", "mean_abs_pz"]
        with open(folder / "susp18-64-de0.series.csv", "w") as f:
            f.write(",".join(cols) + "\n")
            for k in range(121):  # t = 0 .. 120 every 1: px 0.5 before t = 70, 0.8 from it
                t = float(k)
                f.write(f"{t},{k},{0.2 + 0.001 * t},{0.8 if t >= 70 else 0.5},0.1,0.3\n")
        with open(folder / "susp18-64-de0.particles.csv", "w") as f:
            f.write("t,id,x,y,z,px,py,pz\n")
            for k in range(121):  # particle 0 at 15 degrees, particle 1 at 85 until t = 69
                c, s15 = math.cos(math.radians(15)), math.sin(math.radians(15))
                f.write(f"{k},0,0,0,0,{c},{s15},0\n")
                a = math.radians(85 if k < 70 else 5)
                f.write(f"{k},1,0,0,0,{math.cos(a)},0,{math.sin(a)}\n")
        s = suspension.summary(folder, "susp18-64-de0", {"de": 0.0})
        assert s["t"] == 120 and s["window"] == (70, 120), s
        assert abs(s["means"]["mean_abs_px"] - 0.8) < 1e-12, s["means"]
        assert [t for t, _ in s["yp"]] == [0, 50, 100] and abs(s["yp"][2][1] - 0.3) < 1e-12, s["yp"]
        assert s["pdf_from"] == "archive" and s["pdf"] == [0.5, 0.5, 0, 0, 0, 0, 0, 0, 0], s["pdf"]
        assert "phi" not in s


def test_the_log_formulation_names_its_runs():
    """campaign.case with formulation "log": the fluid line, `-log` last in the name, which
    RUN_NAME/SUSP_NAME and run_name agree on; De = 0 (Newtonian) refused."""
    import tomllib

    import archive
    import campaign

    c = tomllib.loads(campaign.case("fig3", 96, 2, 300.0, "trilinear", 1.0, 0.002, "log"))
    assert c["name"] == "fig3-96-de2-dt0.002-log" and c["fluid"]["formulation"] == "log", c
    m = archive.RUN_NAME.match(c["name"])
    assert m.group(6) == "0.002" and m.group(7) == "-log", m.groups()
    assert archive.RUN_NAME.match("fig3-96-de2-dt0.002").group(7) is None
    assert archive.run_name({"set": "fig3", "cells": 96, "de": 2.0, "fixed_dt": 0.002, "formulation": "log"}) == c["name"]
    assert "formulation" not in tomllib.loads(campaign.case("fig3", 64, 2))["fluid"]
    s = tomllib.loads(campaign.case("susp18", 64, 3, None, formulation="log"))
    assert s["name"] == "susp18-64-de3-log" and archive.SUSP_NAME.match(s["name"]).group(4) == "-log"
    for bad in [("fig3", 64, 0), ("susp18", 64, 0)]:
        try:
            campaign.case(*bad, formulation="log")
        except campaign.Usage:
            continue
        raise AssertionError(f"{bad}: log at De = 0 accepted")


def test_a_run_with_no_ended_attempt_gets_a_synthesized_provenance():
    """campaign.live_provenance: the plan of the local case file (a fake binary's `validate
    --json`), the last attempt's worker build, the attempts' lease time so far; skipped
    (None) when the case file plans another case or is missing. archive.provenance_meta reads
    what it writes."""
    import json
    import os
    import stat
    import tempfile

    import archive
    import campaign

    record = {"case_hash": "blake3:abc", "attempts": [
        {"started_at": "2026-12-24T16:00:00Z", "ended_at": "2026-12-24T16:10:00Z",
         "worker_info": {"git_commit": "old", "git_dirty": True, "cpu_model": "X", "threads": 1}},
        {"started_at": "2026-12-24T16:20:00.5Z", "ended_at": "2026-12-24T16:30:00.5Z",
         "worker_info": {"git_commit": "047dbd9", "git_dirty": False, "cpu_model": "AMD EPYC", "threads": 2}}]}
    plan = {"case_hash": "blake3:abc", "model": {"dt": 0.0015}, "dt_choice": {"binding": "elastic-wave"},
            "case": {"dt": "auto"}}
    saved = (campaign.HERE, campaign.get, os.environ.get("SHEARFLOW_BIN"))
    with tempfile.TemporaryDirectory() as tmp:
        try:
            campaign.HERE = pathlib.Path(tmp)
            campaign.get = lambda server, path: json.dumps(record).encode()
            fake = pathlib.Path(tmp) / "shearflow"
            fake.write_text(f"#!/bin/sh\ncat <<'EOF'\n{json.dumps(plan)}\nEOF\n")
            fake.chmod(fake.stat().st_mode | stat.S_IEXEC)
            os.environ["SHEARFLOW_BIN"] = str(fake)
            run = {"id": 15, "name": "fig3-128-de3"}
            assert campaign.live_provenance("http://x", run) is None  # no case file
            (pathlib.Path(tmp) / "runs" / "cases").mkdir(parents=True)
            (pathlib.Path(tmp) / "runs" / "cases" / "fig3-128-de3.toml").write_text("name = 'x'\n")
            prov = json.loads(campaign.live_provenance("http://x", run))
            assert prov["synthesized"] and prov["threads"] == 2 and prov["wall_seconds"] == 1200.0, prov
            assert prov["build"] == {"git_commit": "047dbd9", "git_dirty": False}, prov
            d = pathlib.Path(tmp) / "fig3-128-de3"
            d.mkdir()
            (d / "provenance.json").write_text(json.dumps(prov))
            (d / "live").write_text(json.dumps({"t": 10.0, "step": 6302, "checkpoint": "c"}))
            m = archive.provenance_meta(d)
            assert (m["outcome"], m["dt"], m["binding"], m["commit"], m["fixed_dt"]) == (
                "running", 0.0015, "elastic-wave", "047dbd9", None), m
            plan["case_hash"] = "blake3:other"
            fake.write_text(f"#!/bin/sh\ncat <<'EOF'\n{json.dumps(plan)}\nEOF\n")
            assert campaign.live_provenance("http://x", run) is None  # plans another case
        finally:
            campaign.HERE, campaign.get = saved[0], saved[1]
            if saved[2] is None:
                os.environ.pop("SHEARFLOW_BIN", None)
            else:
                os.environ["SHEARFLOW_BIN"] = saved[2]


def test_the_first_swing_finds_the_start_up_minimum_and_the_return():
    """analyze.first_swing on a damped swing that starts by falling: |p_z| = 0.95 (1 - A
    e^{-t/tau} sin^2(pi t / T)) has its minima near t = T/2, 3T/2 and its maximum (0.95) at
    t = T; with noise
    the refined values stay within 0.01; a run that ends before the return gives None there."""
    import analyze

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 200.0, 0.25)
    period, amp, tau = 60.0, 0.5, 150.0
    pz = 0.95 * (1.0 - amp * np.exp(-t / tau) * np.sin(np.pi * t / period) ** 2)  # from 0.95
    sw = analyze.first_swing(t, pz + rng.normal(0, 0.002, t.size))
    (t1, v1), (t2, v2), (t3, v3) = sw["first_min"], sw["first_max"], sw["second_min"]
    assert abs(t1 - 30.0) < 3 and abs(t2 - 60.0) < 3 and abs(t3 - 90.0) < 3, sw
    expect = 0.95 * (1 - amp * np.exp(-30.0 / tau))
    assert abs(v1 - expect) < 0.01 and abs(v2 - 0.95) < 0.01, (sw, expect)
    short = analyze.first_swing(t[t < 50], pz[t < 50])
    assert short["first_min"] is not None and short["first_max"] is None and short["second_min"] is None, short
    # a fast fall into a lopsided bottom and a slow return (like the 96-cell De 3 run): the
    # vertex stays at the lowest samples, where a parabola over the tens of time units to the
    # next turning point puts it well off them
    slow = 0.95 - 0.45 * (1.0 - np.exp(-t / 3.0)) * np.exp(-t / 25.0) * np.cos(np.pi * t / 110.0)
    (t1, v1) = analyze.first_swing(t, slow)["first_min"]
    lowest = float(slow[t < 100].min())
    assert lowest - 1e-4 <= v1 <= lowest + 1e-3, (v1, lowest)
    naive = analyze.extremum_values(t, slow, analyze.turning_points(t, slow))[0][1]
    assert abs(naive - lowest) > 5e-3, (naive, lowest)  # the failure this guards against


def checkpoint_bytes(case_hash, step, t, series, particles, state=b"STATE"):
    """A checkpoint file as runner/src/checkpoint.rs lays it out (the trailer is 32 zero bytes:
    checkpoint_outputs does not check it)."""
    import struct
    payload = struct.pack("<QQ", 3, len(series)) + series + bytes([1 if particles is not None else 0])
    if particles is not None:
        payload += struct.pack("<Q", len(particles)) + particles
    payload += state
    h = case_hash.encode()
    header = struct.pack("<I", len(h)) + h + struct.pack("<QdQ", step, t, len(payload))
    return b"SHFLCKPT" + struct.pack("<II", 1, len(header)) + header + payload + bytes(32)


def test_a_checkpoint_gives_the_series_so_far():
    """archive.checkpoint_outputs reads the outputs a checkpoint embeds, and refuses what is not
    one (campaign.py archive --live archives a running run from them)."""
    import archive

    series, particles = b"t,step\n0,0\n0.25,125\n", b"t,id,x\n0,0,0.5\n"
    data = checkpoint_bytes("blake3:abc", 125, 0.25, series, particles)
    out = archive.checkpoint_outputs(data)
    assert out == {"case_hash": "blake3:abc", "step": 125, "t": 0.25, "samples": 3,
                   "series": series, "particles": particles}, out
    assert archive.checkpoint_outputs(checkpoint_bytes("h", 1, 0.5, series, None))["particles"] is None
    for bad in [data[:-1], b"NOTACKPT" + data[8:], data[:40]]:
        try:
            archive.checkpoint_outputs(bad)
        except ValueError:
            continue
        raise AssertionError(f"accepted {bad[:12]!r}... ({len(bad)} bytes)")


def test_a_live_archive_takes_t_and_step_from_its_checkpoint():
    """A run archived live (DIR/live written by campaign.py) is a running one at the
    checkpoint's t and step, whatever its last ended attempt's provenance says; one archived
    from its checkpoint after a cancel is a cancelled one there."""
    import json
    import tempfile

    import archive

    with tempfile.TemporaryDirectory() as tmp:
        run = pathlib.Path(tmp) / "fig3-96-de2-dt0.002"
        run.mkdir()
        prov = {"outcome": {"outcome": "cancelled"}, "t": 2.0, "steps": 1000, "wall_seconds": 60.0,
                "threads": 1, "host": {"cpu_model": "AMD EPYC"}, "build": {"git_commit": ""},
                "plan": {"model": {"dt": 0.002}, "dt_choice": {}, "case": {"dt": 0.002}}}
        (run / "provenance.json").write_text(json.dumps(prov))
        assert archive.provenance_meta(run)["t"] == 2.0
        (run / "live").write_text(json.dumps({"t": 25.5, "step": 12750, "checkpoint": "ckpt-000000012750.sfck"}))
        m = archive.provenance_meta(run)
        assert (m["outcome"], m["t"], m["steps"]) == ("running", 25.5, 12750), m
        # a cancelled run whose attempts were all released is archived from its checkpoint
        # too, and keeps its state
        (run / "live").write_text(json.dumps({"t": 30.0, "step": 15000, "checkpoint": "ckpt-000000015000.sfck",
                                              "outcome": "cancelled"}))
        m = archive.provenance_meta(run)
        assert (m["outcome"], m["t"], m["steps"]) == ("cancelled", 30.0, 15000), m


def test_an_extension_supersedes_its_run_in_archive_and_extend():
    """campaign.py: `archive` skips a run that a later one extends (the extension's series
    holds the same rows and goes on) and never fetches it; `extend` continues the newest run of
    the name that no other run extends, with an idempotency key naming that run and t_end."""
    import io
    import contextlib
    import types

    import campaign

    listed = [{"id": 4, "name": "fig3-128-de2.7", "state": "succeeded", "extends": 2, "t_end": 420.0},
              {"id": 3, "name": "fig3-96-de2.7-dt0.002", "state": "cancelled"},
              {"id": 2, "name": "fig3-128-de2.7", "state": "succeeded", "t_end": 300.0}]
    fetched, called = [], []
    saved = campaign.runs, campaign.get, campaign.subprocess
    try:
        campaign.runs = lambda server: listed
        campaign.get = lambda server, path: fetched.append(path) or b'{"artifacts": []}'
        campaign.subprocess = types.SimpleNamespace(
            run=lambda argv, **kw: called.append(argv) or types.SimpleNamespace(stdout="5\n", stderr=""))
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            campaign.archive_all("http://x", partial=False)
            campaign.extend(["fig3-128-de2.7", "500"], "http://x")
    finally:
        campaign.runs, campaign.get, campaign.subprocess = saved
    assert fetched == ["/v1/runs/4/artifacts"], fetched
    assert "run 2 is extended by a later run: skipped" in out.getvalue(), out.getvalue()
    (argv,) = called
    assert argv[1:4] == ["extend", "4", "--t-end"] and argv[4] == "500", argv
    assert argv[argv.index("--idempotency-key") + 1] == "fig3-128-de2.7-extend-4-t500", argv


def test_an_extension_of_an_auto_run_is_archived_under_the_auto_name():
    """An extension's case writes out the step its "auto" run took: campaign.extended_case
    puts t_end and that dt into the case file (so that `validate` plans the extension's
    hash), and archive.meta names the run as the auto one, not "-dt...", with the step kept;
    a fixed step that no extension explains is still refused."""
    import json
    import tempfile

    import archive
    import campaign

    text = campaign.case("fig3", 128, 2.7, 300.0)
    out = campaign.extended_case(text, {"t_end": 420.0, "dt": 0.00156560675089631})
    lines = out.splitlines()
    assert "t_end = 420.0" in lines and "dt = 0.00156560675089631" in lines, out
    assert len(lines) == len(text.splitlines())
    with tempfile.TemporaryDirectory() as tmp:
        run = pathlib.Path(tmp) / "fig3-128-de2.7"
        run.mkdir()
        prov = {"outcome": {"outcome": "running"}, "t": 300.0, "steps": 191640, "wall_seconds": 60.0,
                "threads": 2, "host": {"cpu_model": "AMD EPYC"}, "build": {"git_commit": ""},
                "plan": {"model": {"dt": 0.00156560675089631}, "dt_choice": {},
                         "case": {"dt": 0.00156560675089631}, "continues": "blake3:parent"}}
        (run / "provenance.json").write_text(json.dumps(prov))
        m = archive.meta(run)
        assert m["fixed_dt"] is None and m["dt"] == 0.00156560675089631, m
        assert m["continues"] == "blake3:parent"
        del prov["plan"]["continues"]
        (run / "provenance.json").write_text(json.dumps(prov))
        try:
            archive.meta(run)
        except SystemExit as e:
            assert "the name says dt auto" in str(e)
        else:
            raise AssertionError("a fixed step under an auto name must be refused")


def test_the_return_time_fit_recovers_a_line_in_one_over_n():
    """analyze.return_time_fit on return times made from 1/t = a/N + b: with b < 0 it gives a
    and b back, predicts the time on a fourth grid, and puts the divergence at N = -a/b; with
    b > 0 it has no divergence and predicts every grid; two grids are refused."""
    import analyze

    a, b = 2.65, -0.0094
    pts = [(n, 1.0 / (a / n + b)) for n in (48, 64, 96)]
    fit = analyze.return_time_fit(pts)
    assert abs(fit["a"] - a) < 1e-9 and abs(fit["b"] - b) < 1e-12, fit
    assert max(abs(r) for r in fit["residuals"]) < 1e-12
    assert abs(fit["predict"](128) - 1.0 / (a / 128 + b)) < 1e-6
    assert abs(fit["diverges_at"] - a / -b) < 1e-6
    assert fit["predict"](400) is None  # past the divergence the line says: never back
    up = analyze.return_time_fit([(n, 1.0 / (2.0 / n + 0.01)) for n in (48, 64, 96)])
    assert up["diverges_at"] is None and up["predict"](1000) is not None
    try:
        analyze.return_time_fit(pts[:2])
    except ValueError:
        pass
    else:
        raise AssertionError("two grids must be refused")


def test_swing_centre_finds_the_centre_and_ratio_of_a_shrinking_swing():
    """analyze.swing_centre on p_x = c + A e^(-t/tau) cos(w t) with noise and the spin's wobble:
    about c = 0.37 (a tilt toward the flow) it gives c and r = -exp(-pi/(w tau)) back within
    0.01; about c = 0 (a kayak through the vorticity axis) c within 0.01; the sign of p_x is
    taken with p_z > 0 (the same axis given as -p counts the same); a flat series has no
    extrema."""
    import analyze

    rng = np.random.default_rng(3)
    t = np.arange(0.0, 400.0, 0.25)
    tau, w = 110.0, math.pi / 60.0
    for c in (0.37, 0.0):
        px = c + 0.5 * np.exp(-t / tau) * np.cos(w * t) + 1e-3 * np.sin(2.1 * t) + 2e-4 * rng.standard_normal(t.size)
        pz = np.sqrt(np.clip(1.0 - px * px, 0.0, 1.0))
        flip = (np.arange(t.size) % 7) == 0  # some samples give the axis as -p
        sc = analyze.swing_centre(t, np.where(flip, -px, px), np.where(flip, -pz, pz))
        assert len(sc["extrema"]) >= 5, sc["extrema"]
        for _, cc, r in sc["centres"]:
            assert abs(cc - c) < 0.01, (c, sc["centres"])
            assert abs(r + math.exp(-math.pi / (w * tau))) < 0.01, (r, sc["centres"])
    flat = analyze.swing_centre(t, np.full(t.size, 0.2), np.full(t.size, 0.98))
    assert flat == {"extrema": [], "centres": []}, flat


if __name__ == "__main__":
    tests = [(name, f) for name, f in sorted(globals().items()) if name.startswith("test_") and callable(f)]
    failed = 0
    for name, f in tests:
        try:
            f()
            print(f"ok      {name}")
        except Exception as e:  # noqa: BLE001
            failed += 1
            print(f"FAILED  {name}: {e!r}")
    print(f"{len(tests) - failed} passed, {failed} failed")
    sys.exit(1 if failed else 0)
