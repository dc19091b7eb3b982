"""Does a looser `rtol` keep its accuracy over the stability map?

The work-precision benchmark measures the force error against `rtol` on 8 easy cases.
This script re-solves the stability map's cross-checked cases (the random successes
whose SciPy `solve_bvp` reference, tol 1e-10, is stored in the map's CSV) at looser
tolerances and prints the relative error of the force and `P0` against those stored
references, next to the error the map measured at the default (rtol 1e-10).

With `--solver` (default: `solve`'s own), the cases are solved with another diffrax
solver: the work-precision benchmark's rule picks a setting on its 8 cases, and this
shows whether that setting keeps 1e-8 over the map.

Usage:
  python benchmarks/rtol_map.py [--rtol 1e-8 ...] [--solver dopri5]
         [--csv benchmarks/results/stability_map.csv] [--out benchmarks/results/rtol_map.md]

The cases are solved one batch per (contact law, segment count) as the map solved them;
each batch is compiled once (~1 min here) and then timed warm; further tolerances run on
the same programs (the tolerances are traced, session 33).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import numpy as np

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)

import inspect  # noqa: E402

import membrane_jax as mj  # noqa: E402

sys.path.insert(0, os.path.join(ROOT, "benchmarks"))
import stability_map  # noqa: E402  (the map's grid: RANGES, RE, axis)

DEFAULTS = {k: inspect.signature(mj.solve).parameters[k].default for k in ("solver", "rtol")}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", default=os.path.join(ROOT, "benchmarks", "results", "stability_map.csv"))
    parser.add_argument("--rtol", nargs="+", type=float, default=[1e-8])
    parser.add_argument("--solver", default=DEFAULTS["solver"])
    parser.add_argument("--out", default=None, help="also write the markdown here")
    args = parser.parse_args(argv)

    with open(args.csv, newline="") as f:
        rows = [r for r in csv.DictReader(f) if r["checked"] == "True" and r["ref_success"] == "True"]
    rows = [r for r in rows if r["success"] == "True"]
    num = lambda k: np.array([float(r[k]) for r in rows])
    cases = {k: num(k) for k in ("E", "h0", "depth", "a", "Re", "rho", "g", "ref_force", "ref_pressure")}
    # The CSV prints the inputs to 6 digits, which moves the force by ~1e-6: snap them back
    # to the map's exact grid values (the references were computed at those).
    for k, name in (("E", "E"), ("depth", "depth"), ("h0", "h0"), ("a", "ratio")):
        grid = stability_map.axis(name, 7 if name in ("E", "depth") else 3)
        if k == "a":
            grid = grid * stability_map.RE
        near = grid[np.argmin(np.abs(np.log(cases[k][:, None] / grid[None, :])), axis=1)]
        assert np.all(np.abs(near / cases[k] - 1) < 1e-5), k
        cases[k] = near
    cases["rel_force_err"] = num("rel_force_err")
    contact = np.array([r["contact"] for r in rows])
    segs = np.array([int(r["segments_expected"]) for r in rows])
    print(f"{len(rows)} cross-checked successes of {os.path.relpath(args.csv, ROOT)}", flush=True)

    lines = [
        "# Force and P0 error against stored `solve_bvp` references, at looser rtol",
        "",
        f"`python benchmarks/rtol_map.py {' '.join(sys.argv[1:] if argv is None else argv)}`; "
        f"solver {args.solver}; {len(rows)} cases: the stability map's cross-checked successes "
        f"(`{os.path.relpath(args.csv, ROOT)}`, references: SciPy `solve_bvp` tol 1e-10); "
        "the `rtol 1e-10 (map)` column is the error the map itself measured at the default "
        f"({DEFAULTS['solver']}, rtol {DEFAULTS['rtol']:g}).",
        "",
    ]
    results = {}
    for rtol in args.rtol:
        F = np.full(len(rows), np.nan)
        P = np.full(len(rows), np.nan)
        ok = np.zeros(len(rows), bool)
        warm = 0.0
        for c in np.unique(contact):
            for n in np.unique(segs[contact == c]):
                idx = np.nonzero((contact == c) & (segs == n))[0]
                kw = {k: cases[k][idx] for k in ("E", "h0", "depth", "a", "Re", "rho", "g")}
                call = lambda: mj.solve(
                    contact=c, rtol=rtol, solver=args.solver, throw=False, n_segments=int(n), **kw
                )
                t0 = time.perf_counter()
                call()
                t1 = time.perf_counter()
                sol = call()
                np.asarray(sol.force)
                warm += time.perf_counter() - t1
                F[idx], P[idx] = np.asarray(sol.force), np.asarray(sol.pressure)
                ok[idx] = np.asarray(sol.success)
                print(f"  {args.solver} rtol {rtol:g} {c} {n} segments: {idx.size} cases, compile+first "
                      f"{t1 - t0:.0f} s, success {ok[idx].sum()}/{idx.size}", flush=True)
        eF = np.abs(F / cases["ref_force"] - 1)
        eP = np.abs(P / cases["ref_pressure"] - 1)
        results[rtol] = (ok, eF, eP, warm)

    head = "| contact | E (Pa) | depth (m) | h0 (m) | a/Re | gravity | segments | force err rtol 1e-10 (map) |"
    sep = "|---|---|---|---|---|---|---|---|"
    for rtol in args.rtol:
        head += f" force err rtol {rtol:g} | P0 err rtol {rtol:g} |"
        sep += "---|---|"
    lines += [head, sep]
    for i, r in enumerate(rows):
        line = (f"| {r['contact']} | {float(r['E']):.3g} | {float(r['depth']):.3g} | {float(r['h0']):.3g} | "
                f"{float(r['a_over_Re']):.3g} | {r['gravity']} | {segs[i]} | {cases['rel_force_err'][i]:.1e} |")
        for rtol in args.rtol:
            ok, eF, eP, _ = results[rtol]
            line += f" {eF[i]:.1e} | {eP[i]:.1e} |" if ok[i] else " failed | failed |"
        lines.append(line)
    lines.append("")
    e10 = cases["rel_force_err"]
    lines.append(f"- rtol 1e-10 (the map, default): force error worst {np.nanmax(e10):.1e}, "
                 f"median {np.nanmedian(e10):.1e}")
    for rtol in args.rtol:
        ok, eF, eP, warm = results[rtol]
        lines.append(
            f"- {args.solver} rtol {rtol:g}: {ok.sum()}/{len(rows)} successful; force error worst "
            f"{np.max(eF[ok]):.1e}, median {np.median(eF[ok]):.1e}; P0 worst {np.max(eP[ok]):.1e}; "
            f"{(eF[ok] > 1e-8).sum()} cases above 1e-8 in the force; warm time of all batches {warm:.1f} s"
        )
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
