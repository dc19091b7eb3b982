"""Accuracy of the fit: recovery of E from noise-free synthetic curves, and the coverage
of the 95 % interval over many noisy curves.

What it measures: the relative error of the fitted E on noise-free curves (stick and slip,
E 1e4-1e7 Pa, gravity off and on, and from starts 10x off), and over many noisy curves the
share whose 95 % interval covers the true E, with the mean and spread of the z-scores.
The data are those of `tests/test_fit.py`: 24 depths 0.5-6 mm, h0 = 1 mm, the paper's
geometry; noisy curves carry 2 % relative Gaussian noise (seeds 0, 1, ...) and are
fitted with sigma proportional to the force.

How long, roughly, on the 2-core CPU machine: `--quick` 5-15 min, the full run 30-60 min
(every gravity configuration compiles its own programs, minutes each).

Where it writes: one line per case as it goes, to stdout and to
`benchmarks/results/fit_accuracy.txt` (`--out FILE` elsewhere, `--out -` for stdout only).

    python benchmarks/fit_accuracy.py [--seeds-gravity 60] [--seeds-free 400] [--quick]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import sys
import time

import membrane_jax as mj
import numpy as np
from _report import Report
from membrane_jax._fit import fit
from membrane_jax._process import release_if_crowded

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
H0 = 1e-3
DEPTH = np.linspace(0.5e-3, 6e-3, 24)


def forward(E, contact="stick", rho=0.0, n_segments=None):
    kw = {} if n_segments is None else {"n_segments": n_segments}
    return np.asarray(mj.solve(E, H0, DEPTH, contact, rho=rho, **kw).force)


_REPORT = Report()


def say(line: str) -> None:
    """Print a line and rewrite the report file with every line so far."""
    _REPORT.say(line)


def coverage(curve, seeds, E, **kw):
    hits, z, t = 0, [], time.perf_counter()
    for seed in seeds:
        rng = np.random.default_rng(seed)
        F = curve * (1 + 0.02 * rng.standard_normal(curve.size))
        r = fit(DEPTH, F, H0, sigma=curve, **kw)
        if not r.success:
            say(f"  seed {seed}: fit failed: {r.message}")
            continue
        hits += r.E_ci95[0] <= E <= r.E_ci95[1]
        z.append((r.E - E) / r.E_stderr)
    z = np.asarray(z)
    if len(z) < len(seeds):
        say(f"  {len(seeds) - len(z)} of {len(seeds)} fits failed (left out of the coverage)")
    return hits, len(z), float(np.std(z)), float(np.mean(z)), time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds-gravity", type=int, default=60)
    p.add_argument("--seeds-free", type=int, default=400)
    p.add_argument("--quick", action="store_true", help="gravity: stick at 1 MPa only")
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "fit_accuracy.txt"),
                   help="also write the report here ('-': stdout only)")
    args = p.parse_args()
    _REPORT.path = args.out
    say(f"# python benchmarks/fit_accuracy.py {' '.join(sys.argv[1:])}".rstrip()
        + f", {datetime.datetime.now().isoformat(timespec='minutes')}")
    say(f"machine: {platform.machine()}, {os.cpu_count()} cores, membrane_jax {mj.__version__}, "
        f"python {platform.python_version()}")
    moduli = (1e4, 1e5, 1e6, 1e7)

    say("## Noise-free recovery, gravity off (closed form)")
    for contact in ("stick", "slip"):
        base = forward(1e6, contact)
        for E in moduli:
            r = fit(DEPTH, base * (E / 1e6), H0, contact, rho=0.0)
            say(f"{contact:5s} E={E:8.0e}  ok={r.success}  |E_fit/E - 1| = {abs(r.E / E - 1):.1e}")

    say(f"\n## 95 % interval coverage, gravity off, {args.seeds_free} seeds (stick, 1 MPa)")
    hits, n, sd, mean, dt = coverage(forward(1e6), range(args.seeds_free), 1e6, rho=0.0)
    say(f"covered {hits}/{n} = {hits / n:.3f}; z = (E_fit - E)/stderr: mean {mean:+.3f}, std {sd:.3f}  ({dt:.1f} s)")

    say("\n## Gravity on (rho = 1000): noise-free recovery, and starts off by 10x")
    cases = [("stick", 1e6)] if args.quick else [(c, E) for c in ("stick", "slip") for E in moduli]
    for contact, E in cases:
        # This loop compiles many programs: without this the process can die with
        # `LLVM ERROR: Unable to allocate section memory` (see `membrane_jax._process`).
        release_if_crowded()
        F = forward(E, contact, rho=1000.0, n_segments=None)
        for E0 in (None, 10.0 * E, 0.1 * E) if E == 1e6 and contact == "stick" else (None,):
            t = time.perf_counter()
            r = fit(DEPTH, F, H0, contact, rho=1000.0, E0=E0)
            start = "cold" if E0 is None else f"E0={E0:.0e}"
            say(f"{contact:5s} E={E:8.0e} {start:9s} ok={r.success}  |E_fit/E - 1| = {abs(r.E / E - 1):.1e}"
                f"  iterations={r.iterations}  ({time.perf_counter() - t:.1f} s)")

    say(f"\n## 95 % interval coverage, gravity on, {args.seeds_gravity} seeds (stick, 1 MPa)")
    hits, n, sd, mean, dt = coverage(forward(1e6, rho=1000.0, n_segments=None), range(args.seeds_gravity), 1e6,
                                     rho=1000.0)
    say(f"covered {hits}/{n} = {hits / n:.3f}; z: mean {mean:+.3f}, std {sd:.3f}  ({dt:.1f} s)")


if __name__ == "__main__":
    main()
