"""The stability map's failures next to the fold, solved again with the current solver,
with the loading path that decides them shown step by step.

For every case of a map CSV whose outcome is one of `--names` (default: the two
`no_convergence` codes), this script calls `membrane_jax.solve` on the case alone (the
cold start, every second attempt and, last, the loading path, `_solve._loading_paths`)
and reports the outcome, the residual evaluations and the time (the first call of a
segment count compiles). It then replays the loading path of that case
(`_solve._loading_path_traces`, at the segment count `_loading_paths` would use) and
lists its solves: the depth, converged or not, folded or not (largest `|alpha| >=
pi/2`), and evaluations. A fold verdict from the path says: on the way in, at the same
membrane, punch and liquid, the membrane had already folded over the punch at that
depth.

The inputs are the CSV's as written: maps before session 37 kept 6 digits, and next to
the fold that can change the outcome (session 36 called a case folded from its 6-digit
h0 that ends `no_convergence_steep` at the grid's exact value). To re-solve a map's cases
at the grid's exact values, use `benchmarks/map_recheck.py`.

With `--peer`, a case that `solve` now solves is also solved by SciPy `solve_bvp`
(`tests/reference_scipy.py`, tol 1e-10, test-only dependency), and the table gives the
relative difference of the force and of P0.

Usage:
  python benchmarks/fold_paths.py [--csv benchmarks/results/session32/stability_map.csv]
      [--names no_convergence no_convergence_steep] [--peer]
      [--out benchmarks/results/fold_paths.md]
"""

from __future__ import annotations

import argparse
import csv
import os
import platform
import subprocess
import sys
import time

import jax
import membrane_jax as mj
import numpy as np
from membrane_jax import _solve

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)  # tests/reference_scipy.py, for --peer
_T0 = time.perf_counter()


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - _T0:7.1f} s] {msg}", flush=True)


def name_of(code: int) -> str:
    names = [k for k, v in vars(mj.RESULTS).items() if isinstance(v, int) and not k.startswith("_") and v == code]
    return names[0] if names else f"code_{code}"


def nondimensional(r: dict):
    E, h0, d, a, Re, rho, g = (float(r[k]) for k in ("E", "h0", "depth", "a", "Re", "rho", "g"))
    G = rho * g * Re**2 / (E * h0 / 3.0)
    return a / Re, d / Re, G


def path_segments(r: dict) -> int:
    """The segment count `_loading_paths` uses for this case (no `n_segments` given)."""
    a, delta, G = (np.array([v]) for v in nondimensional(r))
    own = _solve.segments_for(a, delta, G, r["contact"])
    return int(_solve.loading_path_segments(a, delta, G, r["contact"], own)[0])


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", default=os.path.join(ROOT, "benchmarks/results/session32/stability_map.csv"))
    parser.add_argument("--names", nargs="+", default=["no_convergence", "no_convergence_steep"])
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks/results/fold_paths.md"))
    parser.add_argument("--peer", action="store_true", help="cross-check successes with solve_bvp")
    args = parser.parse_args(argv)

    with open(args.csv) as f:
        rows = [r for r in csv.DictReader(f) if r["result_name"] in args.names]
    rows.sort(key=path_segments)
    log(f"{len(rows)} cases from {os.path.relpath(args.csv, ROOT)} ({', '.join(args.names)})")
    summary, details = [], []
    for i, r in enumerate(rows):
        E, h0, d, a, Re, rho, g = (float(r[k]) for k in ("E", "h0", "depth", "a", "Re", "rho", "g"))
        t = time.perf_counter()
        sol = mj.solve(E, h0, d, r["contact"], a, Re, rho, g, throw=False)
        seconds = time.perf_counter() - t
        outcome = name_of(int(sol.result))
        N = path_segments(r)
        cfg = _solve.make_config(r["contact"], N)
        a_nd, delta, G = (np.array([v]) for v in nondimensional(r))
        tr = jax.device_get(_solve._loading_path_traces(cfg, a_nd, delta, G))
        steps = []
        for k in range(_solve._PATH_MAX_SOLVES):
            if tr["trace_evals"][0, k] == 0 and tr["trace_depth"][0, k] == 0:
                break
            mark = "F" if tr["trace_folded"][0, k] else ("S" if tr["trace_conv"][0, k] else "-")
            steps.append(f"{tr['trace_depth'][0, k] * Re * 1e3:.3g} {mark} {int(tr['trace_evals'][0, k])}")
        fold_at = [tr["trace_depth"][0, k] * Re for k in range(len(steps)) if tr["trace_folded"][0, k]]
        case = (f"{r['contact']} | {E:g} | {h0:.4g} | {d:.4g} | {a / Re:.3g}")
        peer = ""
        if args.peer:
            peer = " - | - |"
            if outcome == "successful":
                from tests.reference_scipy import reference_solve  # test-only dependency

                t_ref = time.perf_counter()
                ref = reference_solve(E, h0, d, r["contact"], a, Re, rho, g, tol=1e-10)
                if ref["success"]:
                    dF = abs(float(sol.force) / ref["force"] - 1.0)
                    dP = abs(float(sol.pressure) / ref["pressure"] - 1.0)
                    peer = f" {dF:.1e} | {dP:.1e} |"
                else:
                    peer = " peer failed | - |"
                log(f"  solve_bvp ({time.perf_counter() - t_ref:.1f} s):{peer}")
        summary.append(
            f"| {case} | `{r['result_name']}` | `{outcome}` | {int(sol.iterations)} | {seconds:.1f} | {N} | "
            + (f"{fold_at[0] * 1e3:.3g} mm" if fold_at else "-")
            + f" | {'yes' if tr['reached'][0] else 'no'} |" + peer
        )
        details.append(f"- {case} ({N} segments): " + "; ".join(steps))
        log(f"{i + 1}/{len(rows)} {case}: {r['result_name']} -> {outcome}, {int(sol.iterations)} evaluations, "
            f"{seconds:.1f} s; path folds at {fold_at[0] * 1e3 if fold_at else float('nan'):.3g} mm")

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True,
                                text=True).stdout.strip()
    except OSError:
        commit = "?"
    lines = [
        "# The map's failures next to the fold, along their loading paths",
        "",
        f"`python benchmarks/fold_paths.py {' '.join(sys.argv[1:] if argv is None else argv)}` "
        f"(commit {commit}; "
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, jax "
        f"{jax.__version__}; {time.perf_counter() - _T0:.0f} s). Each case solved alone by `solve` "
        "(time: the first call of a segment count includes compiling); then its loading path replayed.",
        "",
        "| contact | E (Pa) | h0 (m) | depth (m) | a/Re | map | now | evaluations | time (s) | path segments "
        "| path folds at | path reached the target |"
        + (" force vs solve_bvp | P0 vs solve_bvp |" if args.peer else ""),
        "|---|---|---|---|---|---|---|---|---|---|---|---|" + ("---|---|" if args.peer else ""),
        *summary,
        "",
        "Path solves (depth in mm, S converged, F converged and folded, - not converged; evaluations):",
        "",
        *details,
        "",
    ]
    with open(args.out, "w") as f:
        f.write("\n".join(lines))
    log(f"wrote {os.path.relpath(args.out, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
