"""Benchmark the fit: a 20-point curve (compile separate) and a batch of curves.

What it measures: the time of the first fit of a 20-point noisy curve (stick, E = 1 MPa,
h0 = 1 mm, 2 % noise; compilation included), the median and minimum of warm single fits
(fresh noise each), and the time of `fit_batch` over `--batch` curves, vectorized (vmap
over chunks of curves) and one by one, on the same curves, with their largest
disagreement in E.

How long, on the 2-core CPU machine: with gravity (the default `--rho 1000`) ~35 s for
the first fit (compilation) and ~0.3 s for each later one, so ~1 min with `--batch 20`
and ~2 min with the batch of 100 (measured with `--batch 20`); with `--rho 0` (closed
form) well under a minute.

Where it writes: stdout and `benchmarks/results/bench_fit.txt` (`--out FILE` elsewhere,
`--out -` for stdout only).

    python benchmarks/bench_fit.py [--rho 1000] [--batch 100] [--contact stick]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import sys
import time

import membrane_jax as mj
import numpy as np
from membrane_jax._fit import fit, fit_batch

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--rho", type=float, default=1000.0)
    p.add_argument("--E", type=float, default=1e6)
    p.add_argument("--contact", default="stick")
    p.add_argument("--points", type=int, default=20)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--batch", type=int, default=100)
    p.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "bench_fit.txt"),
                   help="also write the report here ('-': stdout only)")
    args = p.parse_args()
    report = []

    def say(line: str) -> None:
        print(line, flush=True)
        report.append(line)
        if args.out != "-":
            os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
            with open(args.out, "w") as fh:
                fh.write("\n".join(report) + "\n")

    say(f"# python benchmarks/bench_fit.py {' '.join(sys.argv[1:])}".rstrip()
        + f", {datetime.datetime.now().isoformat(timespec='minutes')}")
    say(f"machine: {platform.machine()}, {os.cpu_count()} cores, membrane_jax {mj.__version__}, "
        f"python {platform.python_version()}")
    depth = np.linspace(0.5e-3, 6e-3, args.points)
    F = np.asarray(mj.solve(args.E, 1e-3, depth, args.contact, rho=args.rho).force)
    rng = np.random.default_rng(0)

    def noisy():
        return F * (1 + 0.02 * rng.standard_normal(F.size))

    t = time.perf_counter()
    r = fit(depth, noisy(), 1e-3, args.contact, rho=args.rho, sigma=F)
    say(f"first fit (compile + run): {time.perf_counter() - t:.2f} s  E={r.E:.6g} ok={r.success}")
    times = []
    for _ in range(args.repeats):
        t = time.perf_counter()
        r = fit(depth, noisy(), 1e-3, args.contact, rho=args.rho, sigma=F)
        times.append(time.perf_counter() - t)
    say(f"warm single fit, {args.points} points: median {statistics.median(times):.3f} s "
          f"(min {min(times):.3f}) iterations={r.iterations}")
    if args.batch:
        forces = [noisy() for _ in range(args.batch)]
        depths = [depth] * args.batch
        kw = dict(rho=args.rho)
        t = time.perf_counter()
        fit_batch(depths[:2], forces[:2], 1e-3, args.contact, vectorize=True, **kw)
        say(f"vectorized batch, first call (compile + run, 2 curves): {time.perf_counter() - t:.2f} s")
        rows = []
        for vectorize in (True, False):
            t = time.perf_counter()
            b = fit_batch(depths, forces, 1e-3, args.contact, vectorize=vectorize, **kw)
            dt = time.perf_counter() - t
            rows.append(b)
            name = "vectorized (vmap over chunks of 8 curves)" if vectorize else "one by one"
            say(f"batch of {args.batch} curves, {name}: {dt:.2f} s ({dt / args.batch:.3f} s/curve), "
                  f"{int(b.success.sum())} succeeded")
        ok = rows[0].success & rows[1].success
        say(f"max |E_vectorized / E_one_by_one - 1| = {np.max(np.abs(rows[0].E[ok] / rows[1].E[ok] - 1)):.1e}")


if __name__ == "__main__":
    main()
