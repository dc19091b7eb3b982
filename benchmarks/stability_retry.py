"""Second look at the stability map's `timed_out` cases: what do they return, and how long
do they really take once compiled?

`stability_map.py` stops a chunk (4 lanes) that runs past its time limit and marks every
lane `timed_out`. That limit cannot tell compilation from computing: a chunk whose lanes
need one of `solve`'s second attempts (slip from the stick solution, or a straggler
re-solved apart) compiles that program *inside* the timed call, ~40 s here, longer than
the 30-s limit; and since the stopped subprocess takes its compiled programs with it, the
next such chunk compiles again. This script re-solves those chunks in this process, with
no limit, twice each: the first call compiles (and solves), the second is warm. Per case
it reports the outcome and the warm time per chunk, and says whether the chunk is slow
(warm time past the map's limit for its segment count: a genuine numerical failure,
too slow) or was stopped only for compiling (its outcome is then the case's real one).

Usage:
  python benchmarks/stability_retry.py [--csv benchmarks/results/stability_map.csv]
      [--limit 30] [--budget MIN] [--names timed_out ...] [--gravity on|off]
      [--max-depth M] [--skip EARLIER.md ...] [--latest EARLIER.md ...]
      [--out benchmarks/results/stability_retry.md]
"""

from __future__ import annotations

import argparse
import collections
import csv
import os
import sys
import time

import jax
import membrane_jax as mj
import numpy as np

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
_T0 = time.perf_counter()
KEYS = ("E", "h0", "depth", "a", "Re", "rho", "g")


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - _T0:7.1f} s] {msg}", flush=True)


def segments_now(r: dict) -> int:
    """The segment count the current code picks for map row `r` (the map's CSV holds
    its own run's)."""
    E, h0, d, a, Re, rho, g = (float(r[k]) for k in ("E", "h0", "depth", "a", "Re", "rho", "g"))
    G = rho * g * Re**2 / (E * h0 / 3.0)
    return int(mj._solve.segments_for(np.array([a / Re]), np.array([d / Re]), np.array([G]), r["contact"])[0])


def name_of(code: int) -> str:
    for k, v in vars(mj.RESULTS).items():
        if isinstance(v, int) and not isinstance(v, bool) and not k.startswith("_") and v == code:
            return k
    return f"code_{code}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--csv", default=os.path.join(ROOT, "benchmarks", "results", "stability_map.csv"))
    parser.add_argument("--limit", type=float, default=30.0, help="the map's --chunk-timeout (s)")
    parser.add_argument("--batch", type=int, default=4, help="the map's --batch")
    parser.add_argument("--budget", type=float, default=0.0, help="minutes (0: no limit); rest not run")
    parser.add_argument("--names", nargs="+", default=["timed_out"], help="outcomes to re-solve")
    parser.add_argument("--gravity", choices=("on", "off"), help="only cases with / without gravity")
    parser.add_argument("--max-depth", type=float, help="only cases at most this deep (m)")
    parser.add_argument("--skip", nargs="+", default=[], metavar="MD",
                        help="earlier outputs of this script: cases they ran are not re-solved")
    parser.add_argument("--latest", nargs="+", default=[], metavar="MD",
                        help="match --names against the latest outcome of these earlier outputs "
                             "(oldest first, later ones win, as stability_tally.py folds them) "
                             "instead of the map's")
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results", "stability_retry.md"))
    args = parser.parse_args(argv)
    done = set()
    for path in args.skip:
        with open(path) as f:
            for line in f:
                cells = [c.strip() for c in line.split("|")[1:-1]]
                if len(cells) == 16 and cells[9] not in ("outcome", "not run (budget)") and cells[0] != "---":
                    done.add(tuple(cells[:6]))
    with open(args.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    # representatives only (a copy has the outcome of the case it was solved as)
    def key(r):
        return (r["contact"], r["gravity"], f"{float(r['E']):.3g}", f"{float(r['depth']):.3g}",
                f"{float(r['h0']):.3g}", f"{float(r['a_over_Re']):.3g}")

    latest = {}
    if args.latest:
        sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
        from stability_tally import retry_outcomes

        for path in args.latest:
            latest.update(retry_outcomes(path))

    def outcome(r):
        # a copy shares the outcome of the case it was solved as
        rep = rows[int(r["solved_as"])]
        return latest.get(key(rep), (rep["result_name"],))[0] if latest else r["result_name"]

    def wanted(r):
        return (
            outcome(r) in args.names
            and key(r) not in done
            and (args.gravity is None or r["gravity"] == args.gravity)
            and (args.max_depth is None or float(r["depth"]) <= args.max_depth)
        )

    timed = [i for i, r in enumerate(rows) if wanted(r) and int(r["solved_as"]) == i]
    copies = collections.Counter(int(r["solved_as"]) for r in rows if wanted(r))
    log(f"{len(timed)} distinct cases ({', '.join(args.names)}) ({sum(copies.values())} cases with their copies) in {args.csv}")
    groups = collections.defaultdict(list)
    for i in timed:
        groups[(rows[i]["contact"], segments_now(rows[i]), rows[i]["depth"])].append(i)
    results = {}
    t_start = time.perf_counter()
    for (contact, N, _), idx in sorted(groups.items(), key=lambda kv: (kv[0][1], kv[0][0])):
        for s in range(0, len(idx), args.batch):
            part = idx[s : s + args.batch]
            if args.budget > 0 and time.perf_counter() - t_start > 60.0 * args.budget:
                for i in part:
                    results[i] = None
                continue
            lanes = part + [part[-1]] * (args.batch - len(part))  # the map's padding
            kw = {k: np.array([float(rows[i][k]) for i in lanes]) for k in KEYS}
            times = []
            for _ in range(2):
                t0 = time.perf_counter()
                sol = mj.solve(contact=contact, throw=False, **kw)
                jax.block_until_ready(sol.force)
                times.append(time.perf_counter() - t0)
            limit = args.limit * max(1.0, N / 128.0)
            for j, i in enumerate(part):
                results[i] = dict(
                    code=int(sol.result[j]), iterations=int(sol.iterations[j]),
                    fi=float(sol.first_integral_error[j]), force=float(sol.force[j]),
                    first=times[0], warm=times[1], limit=limit,
                )  # fmt: skip
            log(
                f"{contact:5s} N={N:4d} depth {float(rows[part[0]]['depth']):.3g} m: {len(part)} cases, "
                f"first call {times[0]:.1f} s, warm {times[1]:.1f} s (limit {limit:.0f} s): "
                + ", ".join(name_of(results[i]["code"]) for i in part)
            )
    lines = [
        f"# Stability map: the {', '.join(args.names)} cases solved again without a time limit",
        "",
        f"- from: `{os.path.relpath(args.csv, ROOT)}`; command: `python benchmarks/stability_retry.py "
        f"{' '.join(sys.argv[1:] if argv is None else argv)}`",
        f"- versions: membrane_jax {mj.__version__}, jax {jax.__version__}; wall time "
        f"{time.perf_counter() - _T0:.0f} s",
        "",
        "Each chunk (the map's lanes, padded the same way) solved twice in one process: first "
        "call (compiles what it needs, and solves), then warm. `slow` = the warm call is past "
        "the map's limit for its segment count (a numerical failure: too slow); otherwise the "
        "map stopped the chunk only while it compiled, and the outcome below is the case's own. "
        "`segments`: the count the current code picks (the map ran with its own).",
        "",
        "| contact | gravity | E (Pa) | depth (m) | h0 (m) | a/Re | segments | copies | map | outcome | evaluations | first-integral error | first call (s) | warm (s) | limit (s) | verdict |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    tally = collections.Counter()
    for i in timed:
        r, res = rows[i], results.get(i)
        head = (
            f"| {r['contact']} | {r['gravity']} | {float(r['E']):.3g} | {float(r['depth']):.3g} | "
            f"{float(r['h0']):.3g} | {float(r['a_over_Re']):.3g} | {segments_now(r)} | "
            f"{copies[i]} | {r['result_name']} |"
        )
        if res is None:
            lines.append(head + " not run (budget) | | | | | | |")
            tally["not run"] += copies[i]
            continue
        verdict = "slow" if res["warm"] > res["limit"] else "compile only"
        tally[(name_of(res["code"]), verdict)] += copies[i]
        lines.append(
            head + f" {name_of(res['code'])} | {res['iterations']} | {res['fi']:.1e} | "
            f"{res['first']:.1f} | {res['warm']:.1f} | {res['limit']:.0f} | {verdict} |"
        )
    lines += ["", "Tally (cases, copies included):", ""]
    lines += [f"- {k if isinstance(k, str) else f'{k[0]}, {k[1]}'}: {v}" for k, v in sorted(tally.items(), key=str)]
    with open(args.out, "w") as f:
        f.write("\n".join(lines) + "\n")
    log(f"wrote {args.out}")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
