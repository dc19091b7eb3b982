"""Re-solve a stability map's non-successes with the current solver, at the grid's exact
values, through the map's own harness (`stability_map.solve_all`: the same chunks,
limits, workers and last pass), and tabulate each case's outcome before and after.

The map's CSV gives which cases to re-solve (its rows are the grid's cases in order; the
inputs are rebuilt from the grid, not read from the CSV, whose older files keep 6
digits). Use after a change to the solver's fallbacks, which act only on lanes that
failed, instead of the whole 90-minute map.

Usage:
  python benchmarks/map_recheck.py --csv benchmarks/results/session37/stability_map.csv
      [--names edge_folded no_convergence_steep ...] [--workers 2]
      [--out benchmarks/results/session37/map_recheck.md]
"""

from __future__ import annotations

import argparse
import collections
import csv
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import stability_map as sm  # noqa: E402

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", required=True, help="a stability map's CSV (the full grid)")
    parser.add_argument("--names", nargs="+", default=None, help="outcomes to re-solve (default: all but successful)")
    defaults = sm.build_parser()  # the map's own defaults, not copies of them
    parser.add_argument("--points", type=int, default=defaults.get_default("points"),
                        help="the map's --points")
    parser.add_argument("--minor-points", type=int, default=defaults.get_default("minor_points"),
                        help="the map's --minor-points")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", default=None, help="markdown report (default: next to the CSV)")
    args = parser.parse_args(argv)
    t0 = time.perf_counter()
    machine = sm.machine_lines()  # as the run starts
    with open(args.csv) as f:
        rows = list(csv.DictReader(f))
    contacts = list(dict.fromkeys(r["contact"] for r in rows))
    g = sm.build_grid(args.points, args.minor_points, contacts)
    if len(rows) != len(g["E"]):
        parser.error(f"--csv has {len(rows)} rows; the grid of --points {args.points} --minor-points "
                     f"{args.minor_points} has {len(g['E'])}")
    for i, r in enumerate(rows):  # the rows are the grid's cases, in order
        same = r["contact"] == g["contact"][i] and all(
            np.isclose(float(r[k]), g[k][i], rtol=1e-5) for k in ("E", "depth", "h0", "a"))
        if not same:
            parser.error(f"--csv row {i + 2} is not the grid's case {i} ({sm.case_str(g, i)})")
    pick = np.array([(r["result_name"] in args.names) if args.names else r["result_name"] != "successful"
                     for r in rows])
    idx = np.nonzero(pick)[0]
    sub = {k: v[idx] for k, v in g.items()}
    before = [rows[i]["result_name"] for i in idx]
    # the map's own settings (its command line's defaults), no budget, no extra copies solved
    harness = sm.build_parser().parse_args(["--workers", str(args.workers), "--budget", "0",
                                            "--dedupe-verify", "0"])
    sm.log(f"{len(idx)} cases of {len(rows)} from {os.path.relpath(args.csv, ROOT)}")
    out, stats = sm.solve_all(sub, harness)
    after = [sm.name_of(c) for c in out["result"]]
    pairs = collections.Counter(zip(before, after, strict=True))
    changed = [j for j in range(len(idx)) if before[j] != after[j]]
    out_path = args.out or os.path.join(os.path.dirname(args.csv), "map_recheck.md")
    lines = [
        "# A stability map's non-successes, re-solved with the current solver", "",
        *machine,
        f"- command: `python benchmarks/map_recheck.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        f"- wall time: {time.perf_counter() - t0:.0f} s; {len(idx)} cases ({stats['distinct']} distinct "
        f"solves), {stats['timed_out']} timed out, last pass: {len(stats['last_pass'])} lanes", "",
        "| in the map | now | cases |", "|---|---|---|",
        *(f"| `{b}` | `{a}` | {n} |" for (b, a), n in sorted(pairs.items())), "",
        "Changed:" if changed else "No outcome changed.", "",
        *(f"- {sm.case_str(sub, j)}: `{before[j]}` -> `{after[j]}` ({int(out['iterations'][j])} evaluations)"
          for j in changed), "",
    ]
    with open(out_path, "w") as fh:
        fh.write("\n".join(lines))
    print("\n".join(lines))
    sm.log(f"wrote {os.path.relpath(out_path, ROOT)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
