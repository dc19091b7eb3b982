"""Forward-solver benchmark: compile time, latency, batch throughput, gradient cost,
and SciPy `solve_bvp` (the independent reference in tests/) on the same cases.

What it measures: the paper's case solved alone (first call with compilation, then warm),
batches of random paper-like cases (gravity on, E 0.1-10 MPa, depth 1-12 mm, h0 1 mm),
`jax.grad` of the force in `E` against a solve, and `solve_bvp` (tol 1e-10) on the
first `--scipy-cases` of them. Every timing is the best of several repeats after
`block_until_ready`; compile time (first call) is reported separately; the relative
force error against `solve_bvp` is printed next to each time.

How long: ~3 min on the 2-core CPU machine with the defaults (mostly compilation), ~5 min
with `--batches 100 1000 10000`.

Where it writes: the table to stdout and to `benchmarks/results/bench_solve.txt`
(`--out FILE` elsewhere, `--out -` for stdout only).

Usage: python benchmarks/bench_solve.py [--repeats 5] [--scipy-cases 10] [--batches 100 1000]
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

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)


def best_of(fn, repeats):
    times = []
    out = None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        jax.block_until_ready(out.force if hasattr(out, "force") else out)
        times.append(time.perf_counter() - t0)
    return min(times), out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--scipy-cases", type=int, default=10)
    parser.add_argument("--batches", type=int, nargs="*", default=[100, 1000])
    parser.add_argument("--contact", default="stick")
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "bench_solve.txt"),
                        help="also write the report here ('-': stdout only)")
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    from tests.reference_scipy import reference_solve  # test-only dependency (scipy)

    lines = [
        f"# python benchmarks/bench_solve.py {' '.join(argv)}".rstrip()
        + f", {datetime.datetime.now().isoformat(timespec='minutes')}",
        f"machine: {platform.machine()} {platform.processor() or ''}, {os.cpu_count()} cores, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}, python {platform.python_version()}",
    ]
    print("\n".join(lines), flush=True)
    contact = args.contact
    # Paper-like cases, gravity on: E 0.1-10 MPa, depth 1-12 mm, h0 1 mm (16 segments).
    rng = np.random.default_rng(1)

    def cases(n):
        return dict(E=10 ** rng.uniform(5, 7, n), h0=np.full(n, 1e-3), depth=rng.uniform(1e-3, 12e-3, n))

    rows = []
    t0 = time.perf_counter()
    sol = mj.solve(E=1e6, h0=1e-3, depth=6e-3, contact=contact)
    compile_s = time.perf_counter() - t0
    single_s, sol = best_of(lambda: mj.solve(E=1e6, h0=1e-3, depth=6e-3, contact=contact), args.repeats)
    ref = reference_solve(1e6, 1e-3, 6e-3, contact, tol=1e-10)
    err = abs(float(sol.force) / ref["force"] - 1)
    rows.append(("single solve (compile, first call)", compile_s, None, None))
    rows.append(("single solve (warm)", single_s, 1.0 / single_s, err))

    for n in args.batches:
        c = cases(n)
        t0 = time.perf_counter()
        mj.solve(contact=contact, throw=False, **c)
        first = time.perf_counter() - t0
        t, out = best_of(lambda c=c: mj.solve(contact=contact, throw=False, **c), max(2, args.repeats // 2))
        ok = np.asarray(out.success).mean()
        rows.append((f"batch of {n} (compile, first call)", first, None, None))
        rows.append((f"batch of {n} (warm), success {ok:.0%}", t, n / t, None))

    f = lambda E: mj.solve(E=E, h0=1e-3, depth=6e-3, contact=contact, throw=False, n_segments=16).force
    grad = jax.jit(jax.grad(f))
    t0 = time.perf_counter()
    jax.block_until_ready(grad(1e6))
    grad_compile = time.perf_counter() - t0
    base_s, _ = best_of(lambda: mj.solve(E=1e6, h0=1e-3, depth=6e-3, contact=contact, n_segments=16), args.repeats)
    gtimes = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(grad(1e6))
        gtimes.append(time.perf_counter() - t0)
    rows.append(("grad dF/dE (compile)", grad_compile, None, None))
    rows.append((f"grad dF/dE (warm) = {min(gtimes) / base_s:.2f} x solve", min(gtimes), 1 / min(gtimes), None))

    # SciPy solve_bvp on the first cases of a batch, and our batch on the same cases.
    c = cases(args.scipy_cases)
    t0 = time.perf_counter()
    refs = [reference_solve(E, h, d, contact, tol=1e-10) for E, h, d in zip(c["E"], c["h0"], c["depth"])]
    scipy_s = (time.perf_counter() - t0) / len(refs)
    ours_t, ours = best_of(lambda: mj.solve(contact=contact, throw=False, **c), max(2, args.repeats // 2))
    F_ref = np.array([r["force"] for r in refs])
    good = np.array([r["success"] for r in refs]) & np.asarray(ours.success)
    errs = np.abs(np.asarray(ours.force)[good] / F_ref[good] - 1)
    rows.append((f"scipy solve_bvp tol 1e-10, per case ({len(refs)} cases)", scipy_s, 1 / scipy_s, None))
    rows.append((f"membrane_jax same {len(refs)} cases batched, per case", ours_t / len(refs), len(refs) / ours_t, errs.max()))

    table = ["", "| what | time (s) | cases/s | rel. force error vs solve_bvp |", "|---|---|---|---|"]
    for name, t, rate, e in rows:
        table.append(f"| {name} | {t:.4g} | {'' if rate is None else f'{rate:.3g}'} | "
                     f"{'' if e is None else f'{e:.1e}'} |")
    per_case_batch = [t / n for (name, t, _, _), n in zip(rows[3:3 + 2 * len(args.batches):2], args.batches)]
    if per_case_batch:
        table.append(f"\nspeed-up per case, largest batch vs solve_bvp: {scipy_s / per_case_batch[-1]:.0f}x;"
                     f" single warm solve vs solve_bvp: {scipy_s / single_s:.0f}x")
    print("\n".join(table))
    if args.out != "-":
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            fh.write("\n".join(lines + table) + "\n")
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
