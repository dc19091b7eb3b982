"""The `membrane-jax fit` subcommand: fit E (or E*h0) to a CSV force-depth curve."""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import sys
from typing import Any

import numpy as np

from ._cli import InputError, _check_writable_target, write_text_atomic
from ._validate import CONTACT_LAWS, DEFAULTS


def add_fit_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `fit` subcommand (listed in `_cli._EXTRA_COMMANDS`)."""
    p = subparsers.add_parser(
        "fit",
        help="fit Young's modulus to a measured force-depth curve (CSV)",
        description=(
            "Fit Young's modulus E to a force-depth curve. FILE.csv has a header with "
            "columns depth (m) and force (N), optionally sigma (N). Force data identify "
            "only E*h0: with --h0 the fit gives E, without it the membrane stiffness E*h0 "
            "(N/m). Exit code: 0 fitted, 1 the fit failed, 2 bad input."
        ),
        allow_abbrev=False,
    )
    p.add_argument("file", metavar="FILE.csv", help="CSV with columns depth, force[, sigma]")
    p.add_argument("--h0", type=float, default=None, help="membrane thickness, m (omit to fit E*h0)")
    p.add_argument("--contact", choices=(*CONTACT_LAWS, "both"), default="stick",
                   help="contact law; 'both' fits stick and slip side by side (default stick)")
    for key, text in (("a", "punch radius, m"), ("Re", "membrane radius, m"),
                      ("rho", "liquid density, kg/m^3 (0: no gravity)"), ("g", "gravity, m/s^2")):
        p.add_argument(f"--{key}", type=float, default=DEFAULTS[key], help=f"{text} (default {DEFAULTS[key]:g})")
    p.add_argument("--offset", action="store_true", help="also fit a depth offset (unknown contact point)")
    p.add_argument("--robust", action="store_true", help="Huber loss (outliers)")
    p.add_argument("--E0", type=float, default=None, help="starting modulus, Pa (default: scaling-law cold start)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a report")
    p.add_argument("--plot", metavar="OUT.png", default=None, help="plot data and fitted curve(s)")
    p.set_defaults(handler=run_fit)
    return p


def read_curve_csv(path: str) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read depth, force (and sigma) columns; `InputError` naming row and column."""
    try:
        with open(path, newline="", encoding="utf-8-sig") as f:
            rows = list(csv.reader(f))
    except OSError as e:
        raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise InputError(f"{path}: empty file; expected a header with depth,force[,sigma]")
    header = [c.strip().lower() for c in rows[0]]
    for need in ("depth", "force"):
        if need not in header:
            raise InputError(f"{path}: no '{need}' column in the header {rows[0]!r}")
    unknown = [c for c in header if c not in ("depth", "force", "sigma")]
    if unknown:
        raise InputError(f"{path}: unknown column(s) {unknown}; expected depth, force, sigma")
    cols: dict[str, list[float]] = {c: [] for c in header}
    for i, row in enumerate(rows[1:], start=2):
        if len(row) != len(header):
            raise InputError(f"{path}: row {i} has {len(row)} cells, the header {len(header)}")
        for name, cell in zip(header, row):
            try:
                value = float(cell)
            except ValueError:
                raise InputError(f"{path}: row {i}, column {name}: not a number: {cell!r}") from None
            if not math.isfinite(value):
                raise InputError(f"{path}: row {i}, column {name}: non-finite value {cell!r}")
            cols[name].append(value)
    if not cols["depth"]:
        raise InputError(f"{path}: no data rows")
    sigma = np.asarray(cols["sigma"]) if "sigma" in cols else None
    return np.asarray(cols["depth"]), np.asarray(cols["force"]), sigma


def run_fit(args: argparse.Namespace) -> int:
    """Run `membrane-jax fit`; returns the exit code (InputError -> 2 via `main`)."""
    depth, force, sigma = read_curve_csv(args.file)
    if args.plot is not None:
        _check_writable_target("--plot", args.plot)
    from . import _fit

    p = 2 if args.offset else 1
    try:
        _fit.check_data(depth, force, sigma, n_params=p, allow_zero_depth=args.offset)
    except ValueError as e:
        raise InputError(f"{args.file}: {e}") from None
    contacts = ("stick", "slip") if args.contact == "both" else (args.contact,)
    kw = dict(a=args.a, Re=args.Re, rho=args.rho, g=args.g, sigma=sigma, depth_offset=args.offset,
              loss="huber" if args.robust else "linear")
    results = {}
    try:
        for c in contacts:
            if args.h0 is None:
                S0 = None if args.E0 is None else args.E0 * 1e-3
                results[c] = _fit.fit_stiffness(depth, force, contact=c, S0=S0, **kw)
            else:
                results[c] = _fit.fit(depth, force, args.h0, contact=c, E0=args.E0, **kw)
    except ValueError as e:
        raise InputError(str(e)) from None
    if args.json:
        payload: Any = (results[contacts[0]].to_dict() if len(contacts) == 1
                        else {c: r.to_dict() for c, r in results.items()})
        sys.stdout.write(json.dumps(payload, indent=2, allow_nan=False) + "\n")
    else:
        if args.h0 is None:
            print("h0 not given: fitting the membrane stiffness E*h0 (force data identify only "
                  "the product; give --h0 to get E)")
        for r in results.values():
            print(r.summary())
        if len(results) > 1:
            print(_fit.format_contacts(results))
    if args.plot is not None:
        try:
            _fit.plot_fit(results, args.plot, title=os.path.basename(args.file))
        except ImportError as e:
            raise InputError(str(e)) from None
        except OSError as e:
            raise InputError(f"--plot {args.plot}: cannot write ({e})") from None
    return 0 if all(r.success for r in results.values()) else 1
