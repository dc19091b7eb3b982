"""Accuracy of the fit: recovery of E from noise-free synthetic curves, and the coverage
of the 95 % interval over many noisy curves (the figures issue 3 asks for).

    python benchmarks/fit_accuracy.py [--seeds-gravity 60] [--seeds-free 400] [--quick]

The data are those of `tests/test_fit.py`: 24 depths 0.5-6 mm, h0 = 1 mm, the paper's
geometry; noisy curves carry 2 % relative Gaussian noise (seeds 0, 1, ...) and are
fitted with sigma proportional to the force. Prints one line per case as it goes
(first fits of a configuration include compilation, minutes on a 2-core CPU).
"""

from __future__ import annotations

import argparse
import time

import membrane_jax as mj
import numpy as np
from membrane_jax._fit import fit
from membrane_jax._process import release_if_crowded

H0 = 1e-3
DEPTH = np.linspace(0.5e-3, 6e-3, 24)


def forward(E, contact="stick", rho=0.0, n_segments=16):
    kw = {} if n_segments is None else {"n_segments": n_segments}
    return np.asarray(mj.solve(E, H0, DEPTH, contact, rho=rho, **kw).force)


def coverage(curve, seeds, E, **kw):
    hits, z, t = 0, [], time.perf_counter()
    for seed in seeds:
        rng = np.random.default_rng(seed)
        F = curve * (1 + 0.02 * rng.standard_normal(curve.size))
        r = fit(DEPTH, F, H0, sigma=curve, **kw)
        if not r.success:
            print(f"  seed {seed}: fit failed: {r.message}", flush=True)
            continue
        hits += r.E_ci95[0] <= E <= r.E_ci95[1]
        z.append((r.E - E) / r.E_stderr)
    z = np.asarray(z)
    if len(z) < len(seeds):
        print(f"  {len(seeds) - len(z)} of {len(seeds)} fits failed (left out of the coverage)", flush=True)
    return hits, len(z), float(np.std(z)), float(np.mean(z)), time.perf_counter() - t


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--seeds-gravity", type=int, default=60)
    p.add_argument("--seeds-free", type=int, default=400)
    p.add_argument("--quick", action="store_true", help="gravity: stick at 1 MPa only")
    args = p.parse_args()
    moduli = (1e4, 1e5, 1e6, 1e7)

    print("## Noise-free recovery, gravity off (closed form)", flush=True)
    for contact in ("stick", "slip"):
        base = forward(1e6, contact)
        for E in moduli:
            r = fit(DEPTH, base * (E / 1e6), H0, contact, rho=0.0)
            print(f"{contact:5s} E={E:8.0e}  ok={r.success}  |E_fit/E - 1| = {abs(r.E / E - 1):.1e}", flush=True)

    print(f"\n## 95 % interval coverage, gravity off, {args.seeds_free} seeds (stick, 1 MPa)", flush=True)
    hits, n, sd, mean, dt = coverage(forward(1e6), range(args.seeds_free), 1e6, rho=0.0)
    print(f"covered {hits}/{n} = {hits / n:.3f}; z = (E_fit - E)/stderr: mean {mean:+.3f}, std {sd:.3f}  ({dt:.1f} s)",
          flush=True)

    print("\n## Gravity on (rho = 1000): noise-free recovery, and starts off by 10x", flush=True)
    cases = [("stick", 1e6)] if args.quick else [(c, E) for c in ("stick", "slip") for E in moduli]
    for contact, E in cases:
        # This loop compiles many programs; without this the process once died with
        # `LLVM ERROR: Unable to allocate section memory` (see `membrane_jax._process`).
        release_if_crowded()
        F = forward(E, contact, rho=1000.0, n_segments=None)
        for E0 in (None, 10.0 * E, 0.1 * E) if E == 1e6 and contact == "stick" else (None,):
            t = time.perf_counter()
            r = fit(DEPTH, F, H0, contact, rho=1000.0, E0=E0)
            start = "cold" if E0 is None else f"E0={E0:.0e}"
            print(f"{contact:5s} E={E:8.0e} {start:9s} ok={r.success}  |E_fit/E - 1| = {abs(r.E / E - 1):.1e}"
                  f"  iterations={r.iterations}  ({time.perf_counter() - t:.1f} s)", flush=True)

    print(f"\n## 95 % interval coverage, gravity on, {args.seeds_gravity} seeds (stick, 1 MPa)", flush=True)
    hits, n, sd, mean, dt = coverage(forward(1e6, rho=1000.0, n_segments=None), range(args.seeds_gravity), 1e6,
                                     rho=1000.0)
    print(f"covered {hits}/{n} = {hits / n:.3f}; z: mean {mean:+.3f}, std {sd:.3f}  ({dt:.1f} s)", flush=True)


if __name__ == "__main__":
    main()
