#!/usr/bin/env python3
"""Self-test of validation/accuracy.py's exact answer and its Richardson estimate.

    python3 validation/test_accuracy.py        (standard library only)
"""
import math
import pathlib
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import accuracy  # noqa: E402


def velocity(y, t, re=accuracy.RE_STARTUP, terms=4000):
    """The start-up series itself (docs/verification.md, Newtonian start-up)."""
    return y + sum((-1) ** n / (n * math.pi) * math.sin(2 * n * math.pi * y)
                   * math.exp(-((2 * n * math.pi) ** 2) * t / re) for n in range(1, terms))


def test_wall_stress_is_the_derivative_of_the_series_at_the_wall():
    for t in (0.01, 0.05, 0.2):
        d = 1e-5
        numeric = (velocity(0.5, t) - velocity(0.5 - d, t)) / d
        exact = accuracy.newtonian_wall_stress(t)
        assert abs(numeric - exact) < 1e-3 * exact, (t, numeric, exact)
    # steady Couette: du/dy = 1
    assert abs(accuracy.newtonian_wall_stress(5.0) - 1.0) < 1e-12


def test_richardson_recovers_a_known_order_and_refuses_oscillation():
    f = [1.0 + 0.3 * h**2 for h in (0.4, 0.2, 0.1)]
    p, gci = accuracy.richardson(*f, 2.0)
    assert abs(p - 2.0) < 1e-9, p
    # GCI of the fine grid: 1.25 |f_fine - f_mid| / (r^p - 1) / |f_fine|
    assert abs(gci - 1.25 * abs(f[2] - f[1]) / 3.0 / f[2]) < 1e-12
    assert accuracy.richardson(1.0, 1.1, 1.05, 2.0) is None


def test_richardson_with_two_ratios_recovers_the_order_and_the_limit():
    # 64/96/128 cells: the ratios 1.5 and 4/3 differ
    for order in (1.0, 2.0, 3.0):
        f = [0.5 + 7.0 * (1.0 / n) ** order for n in (64, 96, 128)]
        p, limit, gci = accuracy.richardson_ratios(*f, 128 / 96, 96 / 64)
        assert abs(p - order) < 1e-9, (order, p)
        assert abs(limit - 0.5) < 1e-12, limit
        r = (128 / 96) ** p
        assert abs(gci - 1.25 * abs(f[1] - f[2]) / f[2] / (r - 1.0)) < 1e-12
    # equal ratios: the constant-ratio formula
    f = [1.0 + 0.3 * h**2 for h in (0.4, 0.2, 0.1)]
    p, _, gci = accuracy.richardson_ratios(*f, 2.0, 2.0)
    assert abs(p - 2.0) < 1e-9 and abs(gci - accuracy.richardson(*f, 2.0)[1]) < 1e-12
    # oscillatory: no order
    assert accuracy.richardson_ratios(1.0, 1.1, 1.05, 4 / 3, 1.5) is None


def test_formulation_table_reads_the_log_run_at_the_conformation_run_s_times():
    # conformation: p = (0, 0, 1) sampled every 0.25; log: p_z = -(1 - 0.01 t/106), p_x its
    # complement, sampled at other times (a shifted step); 128 cells: p = -(conformation) (the
    # same axis) to t = 70
    conf = [(0.25 * i, 0.0, 0.0, 1.0) for i in range(425)]
    log = [(0.3 * i, 0.01 * 0.3 * i / 106, 0.0, -(1 - 0.01 * 0.3 * i / 106)) for i in range(360)]
    fine = [(t, 0.0, 0.0, -1.0) for t, *_ in conf if t <= 70.0]
    runs = {"fig3-64-de2": ({"dt": 3e-3}, conf), "fig3-64-de2-log": ({"dt": 3.1e-3}, log),
            "fig3-128-de2": ({"dt": 1.5e-3}, fine)}
    saved = accuracy.archived
    accuracy.archived = runs.get
    try:
        lines = []
        accuracy.formulation_table(lambda title, cols: lines.extend([title, cols]), lines)
    finally:
        accuracy.archived = saved
    rows = [line for line in lines if isinstance(line, str) and line.startswith("| ")]
    assert len(rows) == 3, rows
    cells = [r.strip("| ").split(" | ") for r in rows]
    # the common end is the log run's last sample (107.7 > 106: the conformation's 106.0)
    assert cells[1][1] == "t ≤ 106", cells[1]
    # |p_z| differs by 0.01 t/106, largest at the end of each window; |Δp| takes ±p as one axis
    assert cells[0][2] == f"{0.01 * 30 / 106:.3f}" and cells[1][2] == "0.010", cells
    # |Δp| against -q = (-0.01, 0, 0.99) at the end: 0.01·√2, not |p - q| ≈ 2
    assert cells[1][3] == f"{0.01 * math.sqrt(2):.3f}", cells[1]
    assert cells[2][1:4] == ["t ≤ 70", "0.000", "0.000"], cells[2]


if __name__ == "__main__":
    test_wall_stress_is_the_derivative_of_the_series_at_the_wall()
    test_richardson_recovers_a_known_order_and_refuses_oscillation()
    test_richardson_with_two_ratios_recovers_the_order_and_the_limit()
    test_formulation_table_reads_the_log_run_at_the_conformation_run_s_times()
    print("validation/test_accuracy.py: 4 tests passed")
