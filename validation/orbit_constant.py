#!/usr/bin/env python3
"""Jeffery orbit constant drift over one orbit, from a run's particles.csv.

Usage: orbit_constant.py ASPECT_RATIO particles.csv [more.csv ...]

C = tan(theta) sqrt(cos^2 phi + r^2 sin^2 phi) / r with phi = atan2(p_y, p_x) and
tan(theta) = |p_xy| / |p_z|, compared after phi has turned once clockwise (2 pi), so the
comparison does not depend on the aspect ratio used in C. Same arithmetic as the CI test
`the_orbit_constant_drifts_less_than_5_percent_over_a_period_at_48_cells`
(runner/tests/particles.rs).
"""
import csv
import math
import sys


def rows_of(path):
    with open(path) as f:
        r = csv.reader(f)
        next(r)
        return [[float(x) for x in row] for row in r if row[1] == "0"]


def c_of(p, r):
    st = math.hypot(p[0], p[1])
    phi = math.atan2(p[1], p[0])
    return abs(st / p[2]) * math.sqrt(math.cos(phi) ** 2 + r * r * math.sin(phi) ** 2) / r


def turn(rows, angle):
    phi_prev = math.atan2(rows[0][6], rows[0][5])
    turned = 0.0
    for a, b in zip(rows, rows[1:]):
        phi = math.atan2(b[6], b[5])
        d = phi - phi_prev
        if d > math.pi:
            d -= 2 * math.pi
        if d < -math.pi:
            d += 2 * math.pi
        before = turned
        turned += d
        phi_prev = phi
        if turned <= -angle:
            s = (-angle - before) / (turned - before)
            p = [a[k] + s * (b[k] - a[k]) for k in (5, 6, 7)]
            return a[0] + s * (b[0] - a[0]), p
    return None


def main():
    r = float(sys.argv[1])
    for path in sys.argv[2:]:
        rows = rows_of(path)
        c0 = c_of(rows[0][5:8], r)
        after = turn(rows, 2 * math.pi)
        if after is None:
            print(f"{path}: no full orbit by t = {rows[-1][0]:.3f} (C = {c0:.4f} at t = 0)")
            continue
        t, p = after
        c1 = c_of(p, r)
        print(f"{path}: period {t:.3f}, C {c0:.4f} -> {c1:.4f}, drift {abs(c1 / c0 - 1):.4f}")


if __name__ == "__main__":
    main()
