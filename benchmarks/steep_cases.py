"""The box's three `no_convergence_steep` cases (stick, gravity, E = 3 kPa, depth 15 mm):
the fold, or a numerical failure?

For each: a warm-started depth sweep from 10 to 15 mm (`solve(..., sequential=True)`),
printing the outcome and edge angle per depth, and SciPy `solve_bvp` (test-only
dependency) at 15 mm: whether its solution folds (|alpha| >= pi/2 somewhere, outside
the model) and its edge angle. Usage: python benchmarks/steep_cases.py (a few minutes).
"""

from __future__ import annotations

import os
import sys
import time

import membrane_jax as mj
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

A = 5.5e-3  # punch radius (m)
# (E (Pa), h0 (m), a/Re) of the three cases, depth 15 mm, rho 1000 kg/m^3, g 9.81 m/s^2
CASES = [(3e3, 0.0002, 0.05), (3e3, 0.0002, 0.09085602964160698), (3e3, 0.0004932424148660941, 0.05)]


def main() -> int:
    from tests.reference_scipy import reference_solve  # test-only dependency

    for E, h0, ratio in CASES:
        Re = A / ratio
        depths = np.linspace(10e-3, 15e-3, 11)
        sol = mj.solve(E, h0, depths, "stick", a=A, Re=Re, throw=False, sequential=True)
        print("case", E, h0, ratio, flush=True)
        for d, r, alpha in zip(depths, np.asarray(sol.result), np.asarray(sol.edge_angle)):
            print(f"  depth {d * 1e3:.1f} mm {mj.RESULTS.message(int(r))[:40]!r} edge angle {alpha:.4f}", flush=True)
        t0 = time.time()
        ref = reference_solve(E, h0, 15e-3, "stick", A, Re, 1000.0, 9.81)
        print(f"  solve_bvp at 15 mm: success {ref['success']} folded {ref['folded']} tol_met {ref['tol_met']} "
              f"alpha0 {ref.get('alpha0')} {time.time() - t0:.0f} s", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
