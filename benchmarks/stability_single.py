"""Re-solve chosen stability-map failures one case at a time (no padding, no chunks).

`stability_retry.py` re-solves the map's chunks as they were (4 lanes, padded), twice.
At 2048 shooting segments a 4-lane chunk that needs a second attempt compiles and runs
programs of its own and took over 30 minutes here (session 20, stopped), while the same
cases solved one by one took 1-95 s each (the first compiles). This script solves each
case of the map whose latest outcome (the map's, or that of the `--latest` re-solves,
later ones win, as `stability_tally.py` folds them) is one of `--names`, alone, in
order of the decay number `k (Re - a)/Re`, and writes a table in `stability_retry.py`'s
format, so that `stability_tally.py` can fold it in. Time per case includes any
compilation it triggers (the first case of each segment count compiles).

Usage:
  python benchmarks/stability_single.py [--csv benchmarks/results/stability_map.csv]
      [--names boundary_layer_too_thin] [--contact stick slip] [--latest EARLIER.md ...]
      [--min-k K] [--max-k K] [--peer] [--out benchmarks/results/stability_single.md]

With `--peer`, every case that does not succeed is also given to SciPy `solve_bvp`
(`tests/reference_scipy.py`, tol 1e-10 from 401 nodes, test-only dependency), and the
verdict column says what the peer found: a folded solution (|alpha| >= pi/2
somewhere, the model's limit), an unfolded one (our failure is numerical), or no
converged solution (then only the shape of its last iterate, which proves nothing).
"""

from __future__ import annotations

import argparse
import csv
import os
import sys
import time

import jax
import membrane_jax as mj
import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from stability_retry import name_of, segments_now  # noqa: E402
from stability_tally import case_key, retry_outcomes  # noqa: E402


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", default=os.path.join(ROOT, "benchmarks", "results", "stability_map.csv"))
    parser.add_argument("--names", nargs="+", default=["boundary_layer_too_thin"])
    parser.add_argument("--contact", nargs="+", default=["stick", "slip"], choices=["stick", "slip"])
    parser.add_argument("--latest", nargs="+", default=[], metavar="MD")
    parser.add_argument("--max-k", type=float, default=mj._solve.MAX_DECAY_NUMBER,
                        help="only cases up to this decay number (default: the solver's limit)")
    parser.add_argument("--min-k", type=float, default=0.0, help="only cases above this decay number")
    parser.add_argument("--peer", action="store_true", help="solve_bvp on every case that fails")
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "stability_single.md"))
    args = parser.parse_args(argv)
    if args.peer:
        sys.path.insert(0, ROOT)
        from tests.reference_scipy import reference_solve  # test-only dependency
    t_start = time.perf_counter()
    latest = {}
    for path in args.latest:
        latest.update(retry_outcomes(path))
    with open(args.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    copies = {}
    for r in rows:
        copies[int(r["solved_as"])] = copies.get(int(r["solved_as"]), 0) + 1
    todo = []
    for i, r in enumerate(rows):
        key = case_key(r["contact"], r["gravity"], r["E"], r["depth"], r["h0"], r["a_over_Re"])
        if int(r["solved_as"]) != i or r["contact"] not in args.contact:
            continue
        if latest.get(key, (r["result_name"],))[0] not in args.names:
            continue
        E, h0, d, a, Re, rho, g = (float(r[k]) for k in ("E", "h0", "depth", "a", "Re", "rho", "g"))
        G = rho * g * Re**2 / (E * h0 / 3.0)
        k = float(mj._solve.decay_number(np.array([a / Re]), np.array([d / Re]), np.array([G]))[0])
        if args.min_k < k <= args.max_k:
            todo.append((r["contact"], k, i, segments_now(r)))
    todo.sort()
    print(f"{len(todo)} cases ({', '.join(args.names)}, {args.min_k:.0f} < k <= {args.max_k:.0f})", flush=True)
    lines = [
        f"# Stability map: the {', '.join(args.names)} cases solved again one at a time",
        "",
        f"- from: `{os.path.relpath(args.csv, ROOT)}`; command: `python benchmarks/stability_single.py "
        f"{' '.join(sys.argv[1:] if argv is None else argv)}`",
        f"- versions: membrane_jax {mj.__version__}, jax {jax.__version__}",
        "",
        "Each case solved alone (`solve`, cold start, the segment count `segments_for` picks); "
        "`first call (s)` includes any compilation; `k` in the verdict column is the decay "
        "number `k (Re - a)/Re`.",
        "",
        "| contact | gravity | E (Pa) | depth (m) | h0 (m) | a/Re | segments | copies | map | outcome | evaluations | first-integral error | first call (s) | warm (s) | limit (s) | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for contact, k, i, seg in todo:
        r = rows[i]
        kw = {key: float(r[key]) for key in ("E", "h0", "depth", "a", "Re", "rho", "g")}
        t0 = time.perf_counter()
        sol = mj.solve(contact=contact, throw=False, **kw)
        jax.block_until_ready(sol.force)
        dt = time.perf_counter() - t0
        name = name_of(int(sol.result))
        verdict = f"single, k = {k:.0f}"
        if args.peer and name != "successful":
            t1 = time.perf_counter()
            ref = reference_solve(contact=contact, **kw)
            # `folded` and the numbers are those of solve_bvp's last iterate: a solution
            # only where it converged at some tolerance (`tol_met`).
            shape = "folded" if ref["folded"] else "unfolded"
            if ref["tol_met"] is None:
                found = f"not converged (last iterate {shape})"
            elif ref["folded"]:
                found = f"folded solution (tol {ref['tol_met']:g}), edge angle {ref['alpha0']:.2f} rad"
            else:
                found = f"unfolded solution (tol {ref['tol_met']:g}), F = {ref['force']:.6g} N"
            verdict += f"; solve_bvp: {found}, {time.perf_counter() - t1:.0f} s"
        print(f"{contact:5s} k {k:7.1f} E {kw['E']:.3g} h0 {kw['h0']:.3g} depth {kw['depth']:.3g} "
              f"a/Re {float(r['a_over_Re']):.3g} ({seg} segments): {name}, {int(sol.iterations)} evaluations, "
              f"first integral {float(sol.first_integral_error):.1e}, {dt:.1f} s; {verdict}", flush=True)
        lines.append(
            f"| {contact} | {r['gravity']} | {kw['E']:.3g} | {kw['depth']:.3g} | {kw['h0']:.3g} | "
            f"{float(r['a_over_Re']):.3g} | {seg} | {copies[i]} | {r['result_name']} | {name} | "
            f"{int(sol.iterations)} | {float(sol.first_integral_error):.1e} | {dt:.1f} | | | {verdict} |"
        )
        with open(args.out, "w") as fh:  # rows as they finish: a stopped run keeps them
            fh.write("\n".join(lines) + "\n")
    lines += ["", f"Wall time {time.perf_counter() - t_start:.0f} s."]
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print(f"wrote {os.path.relpath(args.out, ROOT)}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
