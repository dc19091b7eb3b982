"""Speed against SciPy `solve_bvp` at matched tolerance, on a batch of stick cases.

What it measures: `--cases` stick cases on water (E log-uniform 1e4-1e7 Pa, depth
uniform 2-10 mm, h0 1 mm, a 5.5 mm, Re 50 mm; fixed seed), solved by

- `membrane_jax.solve` batched (all cases in one call) and one case alone, at
  `rtol` 1e-6 and at the default 1e-10: compile time (first call) apart, run time the
  best of `--repeats` after `block_until_ready`;
- `jax.grad` of the force in `E` for one case, against a solve of that case;
- SciPy `solve_bvp` set up as a user would (the paper's parabolic guess, 401 nodes,
  `tol` equal to our `rtol`, stick), on the first `--scipy-cases` cases;

and the largest relative force error of each against `solve_bvp` at tol 1e-10
(where it converged). Printed next to every time: the error.

How long: ~3-6 min on the 2-core CPU machine (compilation and `solve_bvp` at 1e-10).

Where it writes: the table to stdout and to `benchmarks/results/bench_solve.txt`
(`--out FILE` elsewhere, `--out -` for stdout only).

Usage: python benchmarks/bench_solve.py [--cases 200] [--scipy-cases 20] [--repeats 5]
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
A, RE, H0, RHO, G = 5.5e-3, 0.05, 1e-3, 1000.0, 9.81


def best_of(fn, repeats):
    times, out = [], None
    for _ in range(repeats):
        t = time.perf_counter()
        out = jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return min(times), out


def timed_first(fn):
    t = time.perf_counter()
    out = jax.block_until_ready(fn())
    return time.perf_counter() - t, out


def scipy_user_solve(E, depth, tol):
    """`solve_bvp` as a user would set it up: stick, the parabola of the paper's eq. 9
    through z(a) = -d, z(Re) = 0 with zero volume change, 401 nodes, tol as given.
    Nondimensional (lengths / Re, tensions / C); returns the force in N or NaN."""
    from scipy.integrate import solve_bvp

    C = E * H0 / 3.0
    a, d, Gn = A / RE, depth / RE, RHO * G * RE**2 / C

    def tensions(ls, lp):
        inv = 1.0 / (ls * lp) ** 3
        return ls / lp - inv, lp / ls - inv, 1.0 / lp + 3.0 * inv / ls, -ls / lp**2 + 3.0 * inv / lp

    def f(R, y, p):
        ls, lp, al, z, _ = y
        Ts, Tp, dTs_s, dTs_p = tensions(ls, lp)
        r = R * lp
        dlp = (ls * np.cos(al) - lp) / R
        dal = -ls * (p[0] - Gn * z + Tp * np.sin(al) / r) / Ts
        dls = (ls * np.cos(al) * (Tp - Ts) / r - dTs_p * dlp) / dTs_s
        return np.vstack([dls, dlp, dal, ls * np.sin(al), 2 * np.pi * r * z * ls * np.cos(al)])

    def bc(y0, y1, p):
        return np.array([y0[1] - 1.0, y0[3] + d, y0[4], y1[3], y1[1] - 1.0, y1[4] - np.pi * a**2 * d])

    # Parabola z = c1 R^2 + c2 R + c3 with z(a) = -d, z(1) = 0, zero volume change.
    M = np.array([[a**2, a, 1.0], [1.0, 1.0, 1.0], [(1 - a**4) / 4, (1 - a**3) / 3, (1 - a**2) / 2]])
    c = np.linalg.solve(M, [-d, 0.0, a**2 * d / 2])
    R = np.linspace(a, 1.0, 401)
    z = c[0] * R**2 + c[1] * R + c[2]
    dz = 2 * c[0] * R + c[1]
    al = np.arctan(dz)
    ls = np.sqrt(1 + dz**2) * (1 + 1e-3)  # "slightly above 1"
    V = np.concatenate([[0.0], np.cumsum(np.diff(R) * 0.5 * (2 * np.pi * R * z)[1:] + np.diff(R) * 0.5 * (2 * np.pi * R * z)[:-1])])
    y = np.vstack([ls, np.ones_like(R), al, z, V])
    sol = solve_bvp(f, bc, R, y, p=[1e-3], tol=tol, max_nodes=100000)
    if sol.status != 0:
        return np.nan
    ls0, lp0, al0 = sol.y[0, 0], sol.y[1, 0], sol.y[2, 0]
    Ts0 = tensions(ls0, lp0)[0]
    F = 2 * np.pi * a * Ts0 * np.sin(al0) + np.pi * a**2 * (sol.p[0] + Gn * d)
    return F * C * RE


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cases", type=int, default=200)
    parser.add_argument("--scipy-cases", type=int, default=20)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "bench_solve.txt"))
    args = parser.parse_args(argv)

    rng = np.random.default_rng(0)
    E = 10 ** rng.uniform(4, 7, args.cases)
    d = rng.uniform(2e-3, 10e-3, args.cases)
    k = min(args.scipy_cases, args.cases)
    lines = [
        f"# python benchmarks/bench_solve.py --cases {args.cases} --scipy-cases {args.scipy_cases}",
        f"# {datetime.datetime.now().isoformat(timespec='seconds')}, {platform.machine()} "
        f"{platform.processor() or ''} ({os.cpu_count()} cores), load {os.getloadavg()[0]:.1f}, "
        f"JAX {jax.__version__} on {jax.default_backend()}",
        "",
    ]

    def scipy_run(tol):
        """Forces and per-case times of `solve_bvp` on the first k cases."""
        F, times = [], []
        for i in range(k):
            t = time.perf_counter()
            F.append(scipy_user_solve(E[i], d[i], tol))
            times.append(time.perf_counter() - t)
        return np.array(F), np.array(times)

    ref, ref_times = scipy_run(1e-10)
    ok = np.isfinite(ref)

    def err(F):
        F = np.asarray(F)[:k]
        return float(np.max(np.abs(F[ok] / ref[ok] - 1.0))) if ok.any() else float("nan")

    rows = [("method", "setting", "compile s", "one case ms", "per case batched ms", "max force err")]
    for rtol in (1e-6, 1e-10):
        comp_b, _ = timed_first(lambda r=rtol: mj.solve(E=E, h0=H0, depth=d, rtol=r, throw=False).force)
        tb, Fb = best_of(lambda r=rtol: mj.solve(E=E, h0=H0, depth=d, rtol=r, throw=False).force, args.repeats)
        comp_1, _ = timed_first(lambda r=rtol: mj.solve(E=E[0], h0=H0, depth=d[0], rtol=r).force)
        t1, _ = best_of(lambda r=rtol: mj.solve(E=E[0], h0=H0, depth=d[0], rtol=r).force, args.repeats)
        rows.append(("membrane_jax.solve", f"rtol {rtol:g}", f"{comp_b + comp_1:.1f}", f"{1e3 * t1:.2f}",
                     f"{1e3 * tb / args.cases:.3f}", f"{err(Fb):.1e}"))
    grad = jax.grad(lambda e: mj.solve(E=e, h0=H0, depth=d[0]).force)
    comp_g, _ = timed_first(lambda: grad(E[0]))
    tg, _ = best_of(lambda: grad(E[0]), args.repeats)
    rows.append(("jax.grad of the force in E", "default", f"{comp_g:.1f}", f"{1e3 * tg:.2f}", "-", "-"))
    for tol in (1e-6, 1e-10):
        F_s, times = (ref, ref_times) if tol == 1e-10 else scipy_run(tol)
        conv = np.isfinite(F_s)
        rows.append(("SciPy solve_bvp", f"tol {tol:g}, 401 nodes", "-",
                     f"{1e3 * np.median(times):.1f} (median; mean {1e3 * times.mean():.0f}, "
                     f"{int(conv.sum())}/{k} converged)", "-",
                     "reference" if tol == 1e-10 else f"{err(F_s):.1e}"))
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    for r in rows:
        lines.append("| " + " | ".join(c.ljust(w) for c, w in zip(r, widths)) + " |")
    lines.append("")
    lines.append(f"solve_bvp converged on {int(ok.sum())} of {k} cases at tol 1e-10 (errors over those).")
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out != "-":
        os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
        with open(args.out, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
