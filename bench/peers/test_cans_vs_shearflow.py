#!/usr/bin/env python3
"""The side-by-side script's own checks, without CaNS or shearflow (stdlib only, seconds):

    python3 bench/peers/test_cans_vs_shearflow.py
"""

import importlib.util
import math
import pathlib
import tempfile
import unittest

HERE = pathlib.Path(__file__).resolve().parent
spec = importlib.util.spec_from_file_location("peers", HERE / "cans_vs_shearflow.py")
peers = importlib.util.module_from_spec(spec)
spec.loader.exec_module(peers)


def write_profile(path, n, u_of_z):
    """A CaNS umean_z file: z at the cell centres of [0, 1], then the mean u."""
    h = 1.0 / n
    path.write_text("".join(f"{(k + 0.5) * h:.15e} {u_of_z((k + 0.5) * h):.15e}\n"
                            for k in range(n)))


def exact_u(y, t, re=0.5, terms=4000):
    """validation/accuracy.py's series for u (its derivative is newtonian_wall_stress)."""
    return y + sum((-1) ** n / (n * math.pi) * math.sin(2 * n * math.pi * y)
                   * math.exp(-((2 * n * math.pi) ** 2) * t / re) for n in range(1, terms))


class Estimator(unittest.TestCase):
    def test_linear_profile_is_exact(self):
        # steady Couette in CaNS's frame: u = z − ½ from −½ at z = 0 to ½ at z = 1
        with tempfile.TemporaryDirectory() as tmp:
            p = pathlib.Path(tmp) / "u.out"
            write_profile(p, 64, lambda z: z - 0.5)
            self.assertAlmostEqual(peers.cans_wall_stress(p, 64), 1.0, places=12)

    def test_exact_profile_converges_at_second_order(self):
        # the one-sided estimate of the exact start-up profile approaches the exact wall
        # stress as h² (u'' vanishes at the walls), so its error falls 4× per refinement
        exact = peers.exact_wall_stress()
        errs = []
        with tempfile.TemporaryDirectory() as tmp:
            for n in (32, 64):
                p = pathlib.Path(tmp) / f"u{n}.out"
                write_profile(p, n, lambda z: exact_u(z - 0.5, peers.T_END, terms=400))
                errs.append(abs(peers.cans_wall_stress(p, n) - exact))
        self.assertGreater(errs[0] / errs[1], 3.5)
        self.assertLess(errs[0] / errs[1], 4.5)

    def test_wrong_length_is_refused(self):
        with tempfile.TemporaryDirectory() as tmp:
            p = pathlib.Path(tmp) / "u.out"
            write_profile(p, 32, lambda z: z - 0.5)
            with self.assertRaises(SystemExit):
                peers.cans_wall_stress(p, 64)


class Inputs(unittest.TestCase):
    def test_cans_input_is_our_problem(self):
        nml = peers.cans_input(128, 5e-4, (1, 2))
        self.assertIn("ng(1:3) = 128, 128, 128", nml)
        self.assertIn("nstep = 100,", nml)
        self.assertIn("visci = 0.5", nml)
        self.assertIn("inivel = 'zer'", nml)
        self.assertIn("bcvel(0:1,1:3,1) =  0.,0.,   0.,0.,   -0.5,0.5", nml)
        self.assertIn("is_impdiff = T", nml)
        self.assertIn("dims(1:2) = 1, 2", nml)

    def test_shearflow_case(self):
        case = peers.shearflow_case(64, 2.5e-4)
        self.assertIn("cells = 64", case)
        self.assertIn("dt = 0.00025", case)
        self.assertIn('flow = "rest"', case)

    def test_dts(self):
        self.assertEqual(peers.parse_dts("64:1e-3,128:5e-4,1e-4", [64, 128]),
                         [(64, 1e-4), (64, 1e-3), (128, 1e-4), (128, 5e-4)])
        with self.assertRaises(SystemExit):
            peers.parse_dts("3e-4", [64])  # does not divide t = 0.05


class EqualError(unittest.TestCase):
    def test_cheapest_run_within_the_common_error_on_any_grid(self):
        def rec(code, n, dt, error, wall):
            return {"code": code, "n": n, "dt": dt, "steps": peers.steps_for(dt), "tau": 1.0,
                    "error": error, "wall": wall, "loop": wall, "load": 1.0, "version": "x"}

        records = [
            rec("shearflow", 64, 1e-3, 5e-4, 1.0), rec("shearflow", 64, 1e-4, 1.2e-4, 10.0),
            rec("shearflow", 128, 5e-4, 1.1e-4, 8.0),
            rec("cans-mpi", 64, 2.5e-3, 0.8e-4, 4.0), rec("cans-mpi", 64, 1e-3, 1e-4, 20.0),
        ]
        table = peers.render(records, 1.0, "a", "b", {"cores": 2})
        # both reach 1.2e-4 × 1.05 on 64³; ours is cheapest on 128³ (8 s), CaNS's at 4 s
        self.assertIn("shearflow 8.00 s (128³, dt 0.0005), cans-mpi 4.00 s (64³, dt 0.0025): "
                      "shearflow's speed-up per unit of simulated time 0.50×", table)
        self.assertIn("64³, dt 0.001, same steps: cans-mpi / shearflow wall 20.0×", table)


if __name__ == "__main__":
    unittest.main()
