"""The `membrane-jax fit` subcommand: fit E (or E*h0) to a CSV force-depth curve."""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from typing import Any

import numpy as np

from ._cli import InputError, _check_writable_target
from ._validate import CONTACT_LAWS, DEFAULTS, _parse_cell, empty_header_error, header_hint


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
    p.add_argument("--h0", type=float, default=None,
                   help="membrane thickness, m (omit to fit E*h0)")
    p.add_argument("--contact", choices=(*CONTACT_LAWS, "both"), default="stick",
                   help="contact law; 'both' fits stick and slip side by side (default stick)")
    for key, text in (("a", "punch radius, m"), ("Re", "membrane radius, m"),
                      ("rho", "liquid density, kg/m^3 (0: no gravity)"), ("g", "gravity, m/s^2")):
        p.add_argument(f"--{key}", type=float, default=DEFAULTS[key],
                       help=f"{text} (default {DEFAULTS[key]:g})")
    p.add_argument("--offset", action="store_true",
                   help="also fit a depth offset (unknown contact point)")
    p.add_argument("--robust", action="store_true", help="Huber loss (outliers)")
    p.add_argument("--E0", type=float, default=None,
                   help="starting modulus, Pa (default: scaling-law cold start)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a report")
    p.add_argument("--plot", metavar="OUT.png", default=None, help="plot data and fitted curve(s)")
    p.set_defaults(handler=run_fit)
    return p


CURVE_COLUMNS: tuple[str, ...] = ("depth", "force", "sigma")


def read_curve_csv(
    path: str | os.PathLike[str], *, allow_zero_depth: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a force-depth curve: columns `depth` (m), `force` (N), optionally `sigma` (N).

    Column names are case-insensitive and may come in any order; lines with every cell
    empty are skipped. Every cell is checked on its own: finite numbers only, depth
    `> 0` (`>= 0` with `allow_zero_depth`, for a fit with a depth offset), sigma `> 0`.
    Checks over the whole curve (enough points, force not constant, ...) are
    `_fit.check_data`'s.

    **Arguments:**

    - `path`: the CSV file.
    - `allow_zero_depth`: accept depth 0 (a depth-offset fit).

    **Returns:**

    `(depth, force, sigma)`: float64 arrays of equal length >= 1, in file order;
    `sigma` is None without a sigma column.

    **Raises:**

    `InputError` naming the file and, for a bad cell, the data row (1-based), the line
    of the file and the column: a missing or unreadable file, not UTF-8 text, malformed
    CSV, an empty file or one with no data rows, empty, unknown, duplicate or missing
    column names, a row with the wrong number of cells, an empty, non-numeric,
    non-finite or out-of-range cell. No other exception escapes.
    """
    name = os.fspath(path)
    try:
        handle = open(name, newline="", encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"{name}: cannot read ({e.strerror or e})") from None
    with handle:
        try:
            return _read_curve(name, handle, allow_zero_depth)
        except UnicodeDecodeError as e:
            raise InputError(f"{name}: not a UTF-8 text file ({e.reason})") from None
        except csv.Error as e:
            raise InputError(f"{name}: malformed CSV ({e})") from None
        except OSError as e:
            raise InputError(f"{name}: cannot read ({e.strerror or e})") from None


def _read_curve(
    name: str, handle: Any, allow_zero_depth: bool
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    reader = csv.reader(handle)
    raw_header: list[str] | None = None
    for raw in reader:
        if any(c.strip() for c in raw):
            raw_header = raw
            break
    if raw_header is None:
        raise InputError(f"{name}: empty file; expected a header with depth,force[,sigma]")
    header = [c.strip().lower() for c in raw_header]
    line = f"{name} line {reader.line_num}"
    message = empty_header_error(line, header)
    if message is not None:
        raise InputError(message)
    unknown = [c for c in header if c not in CURVE_COLUMNS]
    if unknown:
        raise InputError(
            f"{line}: unknown column(s) {', '.join(repr(c) for c in unknown)}; expected "
            f"depth, force[, sigma]{header_hint(header)}"
        )
    duplicates = sorted({c for c in header if header.count(c) > 1})
    if duplicates:
        raise InputError(f"{line}: duplicate column(s) {', '.join(repr(c) for c in duplicates)}")
    for need in ("depth", "force"):
        if need not in header:
            raise InputError(f"{line}: no '{need}' column in the header {raw_header!r}")

    cols: dict[str, list[float]] = {c: [] for c in header}
    row = 0
    for raw in reader:
        if not any(c.strip() for c in raw):
            continue
        row += 1
        where = f"{name} row {row} (line {reader.line_num})"
        if len(raw) != len(header):
            raise InputError(
                f"{where}: expected {len(header)} cells (columns {', '.join(header)}), "
                f"got {len(raw)}"
            )
        for column, cell in zip(header, raw, strict=True):
            try:
                value = _parse_cell(cell)
            except ValueError as e:
                raise InputError(f"{where}, column {column!r}: {e}") from None
            problem = None
            if column == "depth" and (value < 0 or (value == 0 and not allow_zero_depth)):
                rule = ">= 0" if allow_zero_depth else "> 0"
                problem = f"depth must be {rule} m (the punch pushes down)"
                if value == 0:
                    problem += "; depth 0 is allowed only with --offset"
            elif column == "sigma" and not value > 0:
                problem = "sigma must be > 0 N (the force's standard deviation)"
            if problem is not None:
                raise InputError(f"{where}, column {column!r}: {problem}; got {cell.strip()!r}")
            cols[column].append(value)
    if row == 0:
        raise InputError(f"{name}: no data rows after the header")
    sigma = np.asarray(cols["sigma"], dtype=np.float64) if "sigma" in cols else None
    return (
        np.asarray(cols["depth"], dtype=np.float64),
        np.asarray(cols["force"], dtype=np.float64),
        sigma,
    )


def run_fit(args: argparse.Namespace) -> int:
    """Run `membrane-jax fit`; returns the exit code (InputError -> 2 via `main`)."""
    depth, force, sigma = read_curve_csv(args.file, allow_zero_depth=args.offset)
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
