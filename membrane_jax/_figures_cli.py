"""`membrane-jax figures`: the paper's figures in one command (see `_plot`)."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np


def add_figures_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `figures` subcommand (registered through `_cli._EXTRA_COMMANDS`).

    **Arguments:**

    - `subparsers`: the action returned by `ArgumentParser.add_subparsers`.

    **Returns:** the `figures` subparser.
    """
    from ._plot import FIGURE_FILES

    p = subparsers.add_parser(
        "figures",
        help="write the paper's figures (PNG) and the measured claims (JSON)",
        description=(
            "Reproduce the paper's Figs. 3-9 on its parameters (a = 5.5 mm, h0 = 1 mm, "
            "Re = 50 mm, E = 1 MPa, depths 2, 6, 10 mm, stick vs slip), plus a gravity "
            "on/off figure, a force-depth curve and force-depth curves of pre-stretched "
            "membranes (pre-stretch 1-1.1) and a map of where wrinkling changes the "
            "force (relaxed against taut membrane, E 1 kPa-10 MPa x depth 0.1-15 mm). Writes "
            + ", ".join(FIGURE_FILES.values())
            + " and measured_claims.json into --out. Every case is solved in one batch "
            "per contact law (two compilations); takes a few minutes."
        ),
        allow_abbrev=False,
    )
    p.add_argument("--out", metavar="DIR", required=True,
                   help="output directory (created if missing)")  # fmt: skip
    p.add_argument("--n-E", type=int, default=19, metavar="N",
                   help="number of moduli, log-spaced over 0.01-10 MPa (default 19)")  # fmt: skip
    p.add_argument("--only", nargs="+", choices=list(FIGURE_FILES), default=None,
                   metavar="NAME",
                   help="draw only these figures: " + ", ".join(FIGURE_FILES))  # fmt: skip
    p.set_defaults(handler=run_figures)
    return p


def run_figures(args: argparse.Namespace) -> int:
    """Run `membrane-jax figures`.

    **Returns:** 0 when every case solved, 1 when some failed (figures still drawn,
    the failed points left out).

    **Raises:** `InputError` on a bad `--out` or `--n-E`.
    """
    from ._cli import InputError, write_text_atomic

    out = args.out
    if os.path.exists(out) and not os.path.isdir(out):
        raise InputError(f"--out {out}: exists and is not a directory")
    if args.n_E < 2:
        raise InputError(f"--n-E: need at least 2 moduli, got {args.n_E}")
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise InputError(f"--out {out}: cannot create ({e})") from None
    if not os.access(out, os.W_OK):
        raise InputError(f"--out {out}: directory is not writable")

    from . import _plot

    t0 = time.perf_counter()
    print("membrane-jax figures: solving (one batch per contact law; each compiles once)...",
          file=sys.stderr)  # fmt: skip
    if args.only == ["wrinkling"]:  # the map alone needs none of the paper's cases
        data = _plot.PaperData(np.zeros(0), np.zeros(0), np.zeros(0), dict(_plot.PAPER), {}, {})
    else:
        data = _plot.paper_data(E_values=np.logspace(4, 7, args.n_E))
    for c, s in data.solve_seconds.items():
        print(f"  {c}: {s:.1f} s (compile + solve)", file=sys.stderr)
    if args.only is None or "wrinkling" in args.only:
        print("  wrinkling map: taut and relaxed solves of a 9 x 7 grid...", file=sys.stderr)
        data.wrinkling = _plot.wrinkling_data()
        print(f"  wrinkling map: {data.wrinkling['seconds']:.1f} s (compile + solve)", file=sys.stderr)
    t_solve = time.perf_counter() - t0
    paths = _plot.make_figures(data, out, args.only)
    metrics = _plot.paper_metrics(data) if data.contacts else {"all_success": True}
    if data.wrinkling is not None:
        w = data.wrinkling
        d = w["diff"][np.isfinite(w["diff"])]
        metrics["wrinkling"] = {
            "contact": w["contact"], "cases": int(w["diff"].size), "both_solved": int(d.size),
            "taut_compressive": int(np.sum(w["compressive"])),
            **{f"diff_above_{p}": int(np.sum(d > float(p) / 100)) for p in ("0.1", "1", "10")},
            "max_diff": float(np.max(d)) if d.size else None,
        }
    metrics["timing_s"] = {"solve": t_solve, "total": time.perf_counter() - t0,
                           **{f"solve_{c}": s for c, s in data.solve_seconds.items()}}  # fmt: skip
    summary = os.path.join(out, "measured_claims.json")
    write_text_atomic(summary, json.dumps(metrics, indent=2, allow_nan=False) + "\n")
    for path in [*paths, summary]:
        print(path)
    print(f"membrane-jax figures: done in {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return 0 if metrics["all_success"] and _all_profiles_ok(data) else 1


def _all_profiles_ok(data: Any) -> bool:
    return all(
        r["success"]
        for cd in data.contacts.values()
        for rows in (cd.profiles, cd.profiles_nog)
        for r in rows
    ) and all(
        bool(np.all(cv["success"]))
        for cd in data.contacts.values()
        for cv in (cd.depth_curve, cd.depth_curve_nog)
    )
