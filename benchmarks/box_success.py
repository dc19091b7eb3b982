"""Cold-start success over the parameter box of issue 2, with failure reasons.

Box: E in [3e3, 1e8] Pa x depth in [0.1, 15] mm x h0 in [0.2, 3] mm x a/Re in
[0.05, 0.3] (a = 5.5 mm, Re = a / (a/Re)), contact stick and slip, gravity on
(rho = 1000 kg/m^3, g = 9.81 m/s^2) and off. A log-spaced grid; every case is solved
cold (no user guess), one batched `solve` per (contact, gravity, segment group), with
the time of each group printed as it finishes (compilation included).

Usage: python benchmarks/box_success.py [--points N] [--check K] [--out FILE.md]
                                        [--contact stick slip] [--gravity on off]
                                        [--segments 64 128 ...]
  --points: grid points per axis (default 4: 4^4 = 256 cases per contact x gravity)
  --check:  cross-check K random successful cases against SciPy solve_bvp
  --segments: solve only these segment groups (a partial row)
"""

from __future__ import annotations

import argparse
import collections
import itertools
import sys
import time

import membrane_jax as mj
import numpy as np


def grid(points: int):
    E = np.geomspace(3e3, 1e8, points)
    depth = np.geomspace(0.1e-3, 15e-3, points)
    h0 = np.geomspace(0.2e-3, 3e-3, points)
    ratio = np.geomspace(0.05, 0.3, points)
    return np.array(list(itertools.product(E, depth, h0, ratio)))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--points", type=int, default=4)
    parser.add_argument("--check", type=int, default=0)
    parser.add_argument("--out", default=None)
    parser.add_argument("--contact", nargs="+", default=["stick", "slip"], choices=["stick", "slip"])
    parser.add_argument("--gravity", nargs="+", default=["on", "off"], choices=["on", "off"])
    parser.add_argument("--segments", nargs="+", type=int, default=None,
                        help="solve only these segment groups (a partial row; the rest count as not run)")
    args = parser.parse_args(argv)
    cases = grid(args.points)
    a = 5.5e-3
    lines = [
        f"# Cold-start success over the box ({len(cases)} cases per row)",
        "",
        "| contact | gravity | success | folded (model limit) | no convergence | steep, no conv. | other | worst first-integral error | time (s) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    rng = np.random.default_rng(0)
    failures = []
    checks = []
    rhos = [1000.0 if g == "on" else 0.0 for g in args.gravity]
    for contact, rho in itertools.product(args.contact, rhos):
        E, d, h0, ratio = cases.T
        Re = a / ratio
        # Solved by segment group (as `solve` groups the lanes), with progress: each
        # group is one batched `solve` (time includes its compilation).
        seg = mj._solve.segments_for(ratio, d / Re, rho * 9.81 * Re**2 / (E * h0 / 3.0), contact)
        result = np.where(seg == 0, mj.RESULTS.boundary_layer_too_thin, -1)  # -1: not run
        success = np.zeros(len(cases), bool)
        fie = np.full(len(cases), np.nan)
        force = np.full(len(cases), np.nan)
        elapsed = 0.0
        for N in np.unique(seg[seg > 0]):
            if args.segments and N not in args.segments:
                continue
            idx = np.nonzero(seg == N)[0]
            t0 = time.perf_counter()
            sol = mj.solve(E=E[idx], h0=h0[idx], depth=d[idx], contact=contact, a=a, Re=Re[idx], rho=rho,
                           throw=False)
            dt = time.perf_counter() - t0
            elapsed += dt
            result[idx], success[idx] = np.asarray(sol.result), np.asarray(sol.success)
            fie[idx], force[idx] = np.asarray(sol.first_integral_error), np.asarray(sol.force)
            its = np.asarray(sol.iterations)
            print(f"  {contact}, gravity {'on' if rho else 'off'}, {N} segments: {len(idx)} cases, "
                  f"{success[idx].sum()} succeed, {dt:.1f} s, evaluations max {its.max()}", flush=True)
        sol = collections.namedtuple("Row", "result success first_integral_error force")(result, success, fie, force)
        codes = collections.Counter(np.asarray(sol.result).tolist())
        ok = np.asarray(sol.success)
        worst = np.nanmax(np.where(ok, np.asarray(sol.first_integral_error), np.nan)) if ok.any() else np.nan
        other = len(cases) - sum(codes[c] for c in range(4)) - codes[-1]
        lines.append(
            f"| {contact} | {'on' if rho else 'off'} | {ok.mean():.1%} | {codes[mj.RESULTS.edge_folded]} | "
            f"{codes[mj.RESULTS.no_convergence]} | {codes[mj.RESULTS.no_convergence_steep]} | {other} | "
            f"{worst:.1e} | {elapsed:.0f} |" + (f" partial: {codes[-1]} not run" if codes[-1] else "")
        )
        print(lines[-1], flush=True)
        for i in np.nonzero(~ok & (result >= 0))[0]:
            failures.append((contact, rho, *cases[i], mj.RESULTS.message(int(np.asarray(sol.result)[i]))))
            print("  failed:", failures[-1][:6], failures[-1][6][:70], flush=True)
        if args.check:
            from tests.reference_scipy import reference_solve  # test-only dependency

            for i in rng.choice(np.nonzero(ok)[0], size=min(args.check, ok.sum()), replace=False):
                Ei, di, hi, ri = cases[i]
                ref = reference_solve(Ei, hi, di, contact, a, a / ri, rho, 9.81)
                if ref["success"]:
                    checks.append(abs(float(np.asarray(sol.force)[i]) / ref["force"] - 1.0))
    lines += ["", "Failures (contact, rho, E, depth, h0, a/Re, reason):", ""]
    lines += [f"- {c}, {r:g}, {E:.3g}, {d:.3g}, {h:.3g}, {q:.3g}: {m}" for c, r, E, d, h, q, m in failures]
    if checks:
        lines += ["", f"Cross-check vs solve_bvp on {len(checks)} random successes: max relative force error {max(checks):.2e}"]
    text = "\n".join(lines) + "\n"
    print(text)
    if args.out:
        with open(args.out, "w") as fh:
            fh.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
