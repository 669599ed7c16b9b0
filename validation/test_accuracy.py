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


if __name__ == "__main__":
    test_wall_stress_is_the_derivative_of_the_series_at_the_wall()
    test_richardson_recovers_a_known_order_and_refuses_oscillation()
    print("validation/test_accuracy.py: 2 tests passed")
