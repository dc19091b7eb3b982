"""One tonometer-like curve from the independent reference solver, fitted under each
noise model: what a user with a device curve gets.

What it measures: a curve made with SciPy `solve_bvp` (`tests/reference_scipy.py`, not
the package's solver): slip contact, E = 200 kPa, h0 = 1.1 mm, the paper's geometry, on
water; 25 depths from 0.5 to 10 mm as the device reads them, the contact point 0.35 mm
below the first reading (an unknown depth offset); 2 % multiplicative noise; two
outliers (points 7 and 18 scaled by 1.3 and 0.75). It is fitted with
`--offset --robust` under the absolute, relative and mixed noise models, and the plain
(non-robust) mixed fit with the outliers removed; each with the Wald and the profile
interval. Per fit: E and its error, the intervals and whether they hold the truth, the
offset, the outliers found, and the warm and cold (first in this process) wall times.

How long, on the 2-core CPU machine: ~1 min for the reference curve, ~2 min of
compilation, then a few seconds per fit.

Where it writes: stdout and `benchmarks/results/fit_device_curve.txt` (`--out FILE`
elsewhere, `--out -` for stdout only).

    python benchmarks/fit_device_curve.py [--seed 1]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

import jax
import membrane_jax as mj
import numpy as np

from _report import Report

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, os.path.join(ROOT, "tests"))
from reference_scipy import reference_solve  # noqa: E402

E_TRUE, H0, OFFSET = 2e5, 1.1e-3, 0.35e-3
DEPTH = np.linspace(0.5e-3, 10e-3, 25)
OUTLIERS = {7: 1.3, 18: 0.75}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "fit_device_curve.txt"))
    args = p.parse_args()
    rep = Report(args.out)
    say = rep.say
    say(f"# fit_device_curve ({datetime.date.today()}, {platform.machine()}, {os.cpu_count()} cores, "
        f"JAX {jax.__version__})")
    t0 = time.perf_counter()
    F0 = np.array([reference_solve(E_TRUE, H0, d + OFFSET, "slip", tol=1e-8)["force"] for d in DEPTH])
    say(f"reference curve (solve_bvp, slip, E = {E_TRUE:g} Pa, h0 = {H0:g} m, offset {OFFSET * 1e3:g} mm, "
        f"{DEPTH.size} depths {DEPTH[0] * 1e3:g}-{DEPTH[-1] * 1e3:g} mm): {time.perf_counter() - t0:.0f} s")
    rng = np.random.default_rng(args.seed)
    F = F0 * (1 + 0.02 * rng.standard_normal(F0.size))
    for i, f in OUTLIERS.items():
        F[i] *= f
    say(f"2 % multiplicative noise (seed {args.seed}), outliers at points {sorted(OUTLIERS)}")
    say("")
    say("| fit | E err | stderr | Wald 95 % (holds truth) | profile 95 % (holds truth) | offset [mm] | "
        "outliers | warm s | first s |")
    say("|---|---|---|---|---|---|---|---|---|")
    keep = np.setdiff1d(np.arange(F.size), list(OUTLIERS))
    cases = [(f"{n} noise, robust", DEPTH, F, dict(noise=n, loss="huber")) for n in ("absolute", "relative", "mixed")]
    cases.append(("mixed noise, outliers removed", DEPTH[keep], F[keep], dict(noise="mixed")))
    for name, d, f, kw in cases:
        times = []
        for _ in range(2):
            t = time.perf_counter()
            r = mj.fit(d, f, H0, contact="slip", depth_offset=True, interval="profile", **kw)
            times.append(time.perf_counter() - t)
        t = time.perf_counter()
        mj.fit(d, f, H0, contact="slip", depth_offset=True, **kw)  # the Wald interval alone
        warm_wald = time.perf_counter() - t
        if not r.success:
            say(f"| {name} | failed: {r.message} | | | | | | | |")
            continue

        def ci(k, r=r):
            lo, hi = r.intervals[k]
            return f"{lo / E_TRUE - 1:+.2%} .. {hi / E_TRUE - 1:+.2%} ({'yes' if lo <= E_TRUE <= hi else 'NO'})"

        say(f"| {name} | {r.E / E_TRUE - 1:+.2%} | {r.E_stderr / r.E:.2%} | {ci('wald')} | {ci('profile')} | "
            f"{r.depth_offset * 1e3:.4f} +- {r.depth_offset_stderr * 1e3:.4f} | {list(r.outliers)} | "
            f"{warm_wald:.2f} (profile {times[1]:.2f}) | {times[0]:.1f} |")
    say("")
    say("E err and the intervals relative to the true E; 'warm s' is the Wald-interval fit's time after the "
        "first (with the profile interval in brackets), 'first s' the first fit of that kind in this process "
        "(compilation, or loading from the persistent cache, included).")


if __name__ == "__main__":
    main()
