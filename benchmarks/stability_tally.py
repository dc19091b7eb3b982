"""The stability map's success rate with later re-solves folded in.

`stability_map.py` solves the whole grid (over 75 min on this machine);
`stability_retry.py` re-solves chosen failures of its CSV with newer code. This script
combines them without solving anything: each case of the map takes the outcome of
the latest retry output (given in order, later ones win) that ran its representative
(`solved_as`: copies share the outcome of the case they were solved as), else the
map's own. It prints (and with --out writes) a markdown tally by outcome and by
contact law and gravity, and the remaining failures, each with what SciPy `solve_bvp`
found there where the re-solve that decided it asked (`stability_single.py --peer`),
and the evidence that it is the model's limit where there is some: the peer converges
to a folded solution (|alpha| >= pi/2 somewhere), or the case lies deeper than a fold
(`edge_folded`) of the same column (contact law, gravity, E, h0, a/Re; the script
checks that no column of the map has a success deeper than its shallowest fold).
Those failures are counted apart, by that evidence, not by a solution of ours.

The result is *derived*: cases not re-solved keep the outcome the map measured with the
code of its own run.

Usage:
  python benchmarks/stability_tally.py [--csv benchmarks/results/stability_map.csv]
      RETRY.md [RETRY.md ...] [--out benchmarks/results/stability_tally.md]
      [--png benchmarks/results/stability_tally.png]
"""

from __future__ import annotations

import argparse
import collections
import csv
import os
import sys

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
MODEL_LIMIT = ("edge_folded",)


def case_key(contact, gravity, E, depth, h0, a_over_Re):
    return (contact, gravity, f"{float(E):.3g}", f"{float(depth):.3g}", f"{float(h0):.3g}", f"{float(a_over_Re):.3g}")


def retry_outcomes(path: str) -> dict:
    """`{case key: (outcome, verdict)}` of the cases a `stability_retry.py` output ran."""
    out = {}
    with open(path) as f:
        for line in f:
            cells = [c.strip() for c in line.split("|")[1:-1]]
            if len(cells) != 16 or cells[0] in ("contact", "---") or cells[9] == "not run (budget)":
                continue
            out[case_key(*cells[:6])] = (cells[9], cells[15])
    return out


def plot_tally(rows, outcome, path):
    """Draw the derived outcomes with `stability_map.plot_map` (imports JAX through
    membrane_jax for the result codes; solves nothing)."""
    import numpy as np

    sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
    import stability_map

    codes = {name: code for code, name in stability_map.NAMES.items()}
    g = dict(
        contact=np.array([r["contact"] for r in rows]),
        gravity=np.array([r["gravity"] == "on" for r in rows]),
        E=np.array([float(r["E"]) for r in rows]),
        depth=np.array([float(r["depth"]) for r in rows]),
    )
    result = np.array([codes.get(o, stability_map.EXCEPTION) for o in outcome])
    stability_map.plot_map(g, dict(result=result), path)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("retries", nargs="*", help="stability_retry.py outputs, oldest first")
    parser.add_argument("--csv", default=os.path.join(ROOT, "benchmarks", "results", "stability_map.csv"))
    parser.add_argument("--out")
    parser.add_argument("--png", help="also draw the derived map (stability_map.py's figure)")
    args = parser.parse_args(argv)
    with open(args.csv, newline="") as f:
        rows = list(csv.DictReader(f))
    latest, source = {}, {}
    for path in args.retries:
        for k, v in retry_outcomes(path).items():
            latest[k] = v
            source[k] = os.path.basename(path)

    def key(r):
        return case_key(r["contact"], r["gravity"], r["E"], r["depth"], r["h0"], r["a_over_Re"])

    outcome, origin, verdicts, slow = [], [], [], 0
    for r in rows:
        rep = rows[int(r["solved_as"])]
        k = key(rep)
        if k in latest:
            name, verdict = latest[k]
            outcome.append(name)
            origin.append(source[k])
            verdicts.append(verdict)
            slow += name == "successful" and verdict == "slow"
        else:
            outcome.append(r["result_name"])
            origin.append("map")
            verdicts.append("")
    n = len(rows)
    by_name = collections.Counter(outcome)
    ok = by_name["successful"]
    folded = sum(by_name[m] for m in MODEL_LIMIT)

    def peer(verdict):
        return verdict.split("solve_bvp: ", 1)[1] if "solve_bvp: " in verdict else ""

    def column(r):
        return (r["contact"], r["gravity"], f"{float(r['E']):.3g}", f"{float(r['h0']):.3g}",
                f"{float(r['a_over_Re']):.3g}")

    fold_depth = {}  # column -> shallowest folded depth
    for r, o in zip(rows, outcome, strict=True):
        if o in MODEL_LIMIT:
            c = column(r)
            fold_depth[c] = min(fold_depth.get(c, float("inf")), float(r["depth"]))
    past_fold = sorted({column(r) for r, o in zip(rows, outcome, strict=True)
                        if o == "successful" and float(r["depth"]) > fold_depth.get(column(r), float("inf"))})

    def evidence(r, o, v):
        """Why a numerical failure is the model's limit after all, or ''."""
        if o == "successful" or o in MODEL_LIMIT:
            return ""
        if peer(v).startswith("folded solution"):
            return "solve_bvp folds"
        if not past_fold and float(r["depth"]) > fold_depth.get(column(r), float("inf")):
            return f"deeper than the fold at {fold_depth[column(r)]:.3g} m"
        return ""

    reasons = [evidence(r, o, v) for r, o, v in zip(rows, outcome, verdicts, strict=True)]
    by_peer = sum(e == "solve_bvp folds" for e in reasons)
    by_column = sum(e.startswith("deeper") for e in reasons)
    limit = by_peer + by_column
    lines = [
        "# Stability map with later re-solves folded in (derived)",
        "",
        f"- map: `{os.path.relpath(args.csv, ROOT)}`; re-solves, oldest first: "
        + (", ".join(f"`{os.path.relpath(p, ROOT)}`" for p in args.retries) or "none"),
        f"- command: `python benchmarks/stability_tally.py {' '.join(sys.argv[1:] if argv is None else argv)}`",
        f"- outcomes from a re-solve: {sum(o != 'map' for o in origin)} of {n} cases; the rest are the map's own",
        "",
        f"**{ok} of {n} successful ({100.0 * ok / n:.1f} %)**, {folded} folded (the model's limit), "
        f"{n - ok - folded} numerical failures; within the model: {ok} of {n - folded} "
        f"({100.0 * ok / max(n - folded, 1):.1f} %). {slow} successes came from chunks whose warm time was past "
        "the map's limit (`slow`).",
        "",
        f"Of the {n - ok - folded} numerical failures, {by_peer} are cases where `solve_bvp` converges to a "
        f"folded solution and {by_column} more lie deeper than a fold of the same column (contact, gravity, E, h0, "
        f"a/Re; {len(fold_depth)} columns have a fold, "
        + ("none has a success deeper than it" if not past_fold else
           f"but {len(past_fold)} have a success deeper than it, so depth is not used as evidence")
        + f"): the model's limit by that evidence. Counting them as such, within the model: {ok} of "
        f"{n - folded - limit} ({100.0 * ok / max(n - folded - limit, 1):.1f} %).",
        "",
        "| outcome | cases | from the map | from re-solves |",
        "|---|---|---|---|",
    ]
    for name, count in sorted(by_name.items(), key=lambda kv: -kv[1]):
        from_map = sum(1 for o, s in zip(outcome, origin, strict=True) if o == name and s == "map")
        lines.append(f"| `{name}` | {count} | {from_map} | {count - from_map} |")
    lines += ["", "| contact | gravity | cases | successful | folded | numerical |", "|---|---|---|---|---|---|"]
    groups = collections.defaultdict(list)
    for r, o in zip(rows, outcome, strict=True):
        groups[(r["contact"], r["gravity"])].append(o)
    for (c, g), os_ in sorted(groups.items()):
        s = os_.count("successful")
        fo = sum(os_.count(m) for m in MODEL_LIMIT)
        lines.append(f"| {c} | {g} | {len(os_)} | {s} | {fo} | {len(os_) - s - fo} |")
    lines += ["", "Remaining numerical failures (distinct problems; copies counted):", "",
              "| contact | gravity | E (Pa) | depth (m) | h0 (m) | a/Re | outcome | from | copies | solve_bvp | "
              "model's limit? |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    fails = collections.Counter()
    info = {}
    for r, o, s, v, e in zip(rows, outcome, origin, verdicts, reasons, strict=True):
        if o == "successful" or o in MODEL_LIMIT:
            continue
        rep = rows[int(r["solved_as"])]
        fails[key(rep)] += 1
        info[key(rep)] = (o, s, peer(v) or "-", e or "-")
    for k in sorted(fails, key=lambda k: (info[k][0], k)):
        o, s, p, e = info[k]
        lines.append("| " + " | ".join(k) + f" | `{o}` | {s} | {fails[k]} | {p} | {e} |")
    if args.png:
        plot_tally(rows, outcome, args.png)
        lines += ["", f"Figure: `{os.path.relpath(args.png, ROOT)}` (the derived outcomes, drawn as "
                  "`stability_map.py` draws the map)."]
    text = "\n".join(lines) + "\n"
    if args.out:
        with open(args.out, "w") as f:
            f.write(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
