"""Benchmark the fit: a 20-point curve (compile separate) and a batch of curves.

    python benchmarks/bench_fit.py [--rho 1000] [--batch 100] [--contact stick]

Prints compile+first-fit time, the median of warm single fits (fresh noise each), and
the batch time of `fit_batch`, vectorized (vmap over chunks of curves) and one by one,
on the same curves, with their largest disagreement in E.
"""

from __future__ import annotations

import argparse
import statistics
import time

import membrane_jax as mj
import numpy as np
from membrane_jax._fit import fit, fit_batch


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rho", type=float, default=1000.0)
    p.add_argument("--E", type=float, default=1e6)
    p.add_argument("--contact", default="stick")
    p.add_argument("--points", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--batch", type=int, default=100)
    args = p.parse_args()
    depth = np.linspace(0.5e-3, 6e-3, args.points)
    F = np.asarray(mj.solve(args.E, 1e-3, depth, args.contact, rho=args.rho).force)
    rng = np.random.default_rng(0)

    def noisy():
        return F * (1 + 0.02 * rng.standard_normal(F.size))

    t = time.perf_counter()
    r = fit(depth, noisy(), 1e-3, args.contact, rho=args.rho, sigma=F)
    print(f"first fit (compile + run): {time.perf_counter() - t:.2f} s  E={r.E:.6g} ok={r.success}")
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        r = fit(depth, noisy(), 1e-3, args.contact, rho=args.rho, sigma=F)
        times.append(time.perf_counter() - t)
    print(f"warm single fit, {args.points} points: median {statistics.median(times):.3f} s "
          f"(min {min(times):.3f}) iterations={r.iterations}")
    if args.batch:
        forces = [noisy() for _ in range(args.batch)]
        depths = [depth] * args.batch
        kw = dict(rho=args.rho)
        t = time.perf_counter()
        fit_batch(depths[:2], forces[:2], 1e-3, args.contact, vectorize=True, **kw)
        print(f"vectorized batch, first call (compile + run, 2 curves): {time.perf_counter() - t:.2f} s")
        rows = []
        for vectorize in (True, False):
            t = time.perf_counter()
            b = fit_batch(depths, forces, 1e-3, args.contact, vectorize=vectorize, **kw)
            dt = time.perf_counter() - t
            rows.append(b)
            name = "vectorized (vmap over chunks of 8 curves)" if vectorize else "one by one"
            print(f"batch of {args.batch} curves, {name}: {dt:.2f} s ({dt / args.batch:.3f} s/curve), "
                  f"{int(b.success.sum())} succeeded")
        ok = rows[0].success & rows[1].success
        print(f"max |E_vectorized / E_one_by_one - 1| = {np.max(np.abs(rows[0].E[ok] / rows[1].E[ok] - 1)):.1e}")

if __name__ == "__main__":
    main()
