"""The `membrane-jax fit` subcommand: fit E (or E*h0) to CSV force-depth curves.

One file gives one report (or one JSON object), as it always has. Several files, or a
directory (its `*.csv` files, sorted by name), are fitted one after the other in one
process, so the compiled programs are shared: one report per file under a
`==> FILE <==` line and a closing summary, or with `--json` one JSON list holding one
record per file. Every file is read and checked before the first fit; a file that
cannot be read, or whose data are bad, is reported (on stderr too) and skipped, and a
fit that fails, or raises, does not stop the others.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import sys
from typing import Any

import numpy as np

from ._cli import PROG, InputError, _check_writable_target
from ._validate import CONTACT_LAWS, DEFAULTS, _parse_cell, empty_header_error, header_hint


def add_fit_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `fit` subcommand (listed in `_cli._EXTRA_COMMANDS`)."""
    p = subparsers.add_parser(
        "fit",
        help="fit Young's modulus to measured force-depth curves (CSV)",
        description=(
            "Fit Young's modulus E to a force-depth curve. FILE.csv has a header with "
            "columns depth (m) and force (N), optionally sigma (N). Force data identify "
            "only E*h0: with --h0 the fit gives E, without it the membrane stiffness E*h0 "
            "(N/m). Several files, or a directory (all its *.csv files, sorted), are "
            "fitted in one process with the same options: one report per file, or with "
            "--json a JSON list of records {file, status, result | error}, status one of "
            "fitted, failed, bad_input, error. Exit code: 0 every curve fitted, 1 some fit "
            "failed, 2 bad input (for several files: some file was bad; the others are "
            "still fitted)."
        ),
        allow_abbrev=False,
    )
    p.add_argument("files", nargs="+", metavar="FILE.csv|DIR",
                   help="CSV with columns depth, force[, sigma]; or a directory of them")
    p.add_argument("--h0", type=float, default=None,
                   help="membrane thickness, m (omit to fit E*h0)")
    p.add_argument("--contact", choices=(*CONTACT_LAWS, "both"), default="stick",
                   help="contact law; 'both' fits stick and slip side by side (default stick)")
    for key, text in (("a", "punch radius, m"), ("Re", "membrane radius, m"),
                      ("rho", "liquid density, kg/m^3 (0: no gravity)"), ("g", "gravity, m/s^2")):
        p.add_argument(f"--{key}", type=float, default=DEFAULTS[key],
                       help=f"{text} (default {DEFAULTS[key]:g})")
    p.add_argument("--prestretch", type=float, default=None, metavar="LAM",
                   help="the membrane's equibiaxial pre-stretch, dimensionless, 1-3 (default 1: "
                   "none); with --fit-prestretch the start value")
    p.add_argument("--fit-prestretch", action="store_true",
                   help="fit the pre-stretch together with E (reports both, their correlation "
                   "and the condition number; refuses data that cannot separate them)")
    p.add_argument("--offset", action="store_true",
                   help="also fit a depth offset (unknown contact point)")
    p.add_argument("--robust", action="store_true", help="Huber loss (outliers)")
    p.add_argument("--E0", type=float, default=None,
                   help="starting modulus, Pa (default: scaling-law cold start)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a report")
    p.add_argument("--plot", metavar="OUT.png|DIR", default=None,
                   help="plot data and fitted curve(s); with several files an existing "
                   "directory, which gets one NAME.png per FILE NAME.csv")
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


STIFFNESS_NOTE = (
    "h0 not given: fitting the membrane stiffness E*h0 (force data identify only "
    "the product; give --h0 to get E)"
)


def _check_curve(
    args: argparse.Namespace, name: str, curve: tuple[Any, Any, Any]
) -> tuple[Any, Any, Any]:
    """Check a curve read from `name` as a whole (`InputError` naming the file if bad)."""
    from . import _fit

    depth, force, sigma = curve

    try:
        _fit.check_data(depth, force, sigma, n_params=1 + bool(args.offset) + bool(args.fit_prestretch),
                        allow_zero_depth=args.offset)
    except ValueError as e:
        raise InputError(f"{name}: {e}") from None
    return depth, force, sigma


def _contacts(args: argparse.Namespace) -> tuple[str, ...]:
    return ("stick", "slip") if args.contact == "both" else (args.contact,)


def _fit_curve(args: argparse.Namespace, curve: tuple[Any, Any, Any]) -> dict[str, Any]:
    """Fit one checked curve with every requested contact law: contact -> `FitResult`."""
    from . import _fit

    depth, force, sigma = curve
    kw = dict(a=args.a, Re=args.Re, rho=args.rho, g=args.g, sigma=sigma, depth_offset=args.offset,
              loss="huber" if args.robust else "linear", fit_prestretch=bool(args.fit_prestretch),
              prestretch=(None if args.fit_prestretch else 1.0) if args.prestretch is None else args.prestretch)
    results = {}
    try:
        for c in _contacts(args):
            if args.h0 is None:
                S0 = None if args.E0 is None else args.E0 * 1e-3
                results[c] = _fit.fit_stiffness(depth, force, contact=c, S0=S0, **kw)
            else:
                results[c] = _fit.fit(depth, force, args.h0, contact=c, E0=args.E0, **kw)
    except ValueError as e:
        raise InputError(str(e)) from None
    return results


def _payload(results: dict[str, Any]) -> Any:
    """The JSON value of one file's fits: one record, or contact -> record."""
    if len(results) == 1:
        return next(iter(results.values())).to_dict()
    return {c: r.to_dict() for c, r in results.items()}


def _report(results: dict[str, Any]) -> str:
    from . import _fit

    lines = [r.summary() for r in results.values()]
    if len(results) > 1:
        lines.append(_fit.format_contacts(results))
    return "\n".join(lines)


def _plot(results: dict[str, Any], target: str, title: str) -> None:
    from . import _fit

    try:
        _fit.plot_fit(results, target, title=title)
    except ImportError as e:
        raise InputError(str(e)) from None
    except OSError as e:
        raise InputError(f"--plot {target}: cannot write ({e})") from None


def curve_files(paths: list[str]) -> list[str]:
    """The curve files named on the command line: files as given, directories expanded.

    **Arguments:**

    - `paths`: files and directories, in command-line order.

    **Returns:**

    The files, in order; a directory contributes its `*.csv` files (any case of the
    suffix, regular files only), sorted by name.

    **Raises:**

    `InputError` for a directory without `*.csv` files or one that cannot be listed.
    """
    files = []
    for path in paths:
        if not os.path.isdir(path):
            files.append(path)
            continue
        try:
            names = sorted(
                n for n in os.listdir(path)
                if n.lower().endswith(".csv") and os.path.isfile(os.path.join(path, n))
            )
        except OSError as e:
            raise InputError(f"{path}: cannot list the directory ({e.strerror or e})") from None
        if not names:
            raise InputError(f"{path}: no *.csv files in this directory")
        files.extend(os.path.join(path, n) for n in names)
    return files


def _plot_targets(directory: str | None, files: list[str]) -> dict[str, str]:
    """One `<directory>/<name>.png` per curve file, checked before any fit."""
    if directory is None:
        return {}
    if not os.path.isdir(directory):
        raise InputError(
            f"--plot {directory}: with several curves --plot names an existing directory "
            "(one NAME.png per NAME.csv)"
        )
    if not os.access(directory, os.W_OK):
        raise InputError(f"--plot {directory}: directory is not writable")
    targets: dict[str, str] = {}
    for name in files:
        stem = os.path.splitext(os.path.basename(name))[0]
        target = os.path.join(directory, stem + ".png")
        clash = [f for f, t in targets.items() if t == target]
        if clash:
            raise InputError(
                f"--plot {directory}: {clash[0]} and {name} would both be plotted to {target}"
            )
        targets[name] = target
    return targets


def run_fit(args: argparse.Namespace) -> int:
    """Run `membrane-jax fit`; returns the exit code (InputError -> 2 via `main`)."""
    if len(args.files) == 1 and not os.path.isdir(args.files[0]):
        return _run_one(args, args.files[0])
    return _run_many(args, curve_files(args.files))


def _run_one(args: argparse.Namespace, name: str) -> int:
    curve = read_curve_csv(name, allow_zero_depth=args.offset)
    if args.plot is not None:
        _check_writable_target("--plot", args.plot)
    curve = _check_curve(args, name, curve)
    results = _fit_curve(args, curve)
    if args.json:
        sys.stdout.write(json.dumps(_payload(results), indent=2, allow_nan=False) + "\n")
    else:
        if args.h0 is None:
            print(STIFFNESS_NOTE)
        print(_report(results))
    if args.plot is not None:
        _plot(results, args.plot, os.path.basename(name))
    return 0 if all(r.success for r in results.values()) else 1


def _run_many(args: argparse.Namespace, files: list[str]) -> int:
    """Fit several curve files in this process; one record per file, in order."""
    plots = _plot_targets(args.plot, files)
    records: list[dict[str, Any]] = []
    curves: dict[int, tuple[Any, Any, Any]] = {}
    for i, name in enumerate(files):
        try:
            curve = read_curve_csv(name, allow_zero_depth=args.offset)
            curves[i] = _check_curve(args, name, curve)
            records.append({"file": name, "status": None})
        except InputError as e:
            records.append({"file": name, "status": "bad_input", "error": str(e)})
            print(f"{PROG} fit: error: {e}", file=sys.stderr)
    if not args.json and args.h0 is None:
        print(STIFFNESS_NOTE)
    for i, record in enumerate(records):
        name = record["file"]
        if i in curves:
            _fit_record(args, record, curves[i], plots.get(name))
        if not args.json:
            print(f"==> {name} <==")
            if "report" in record:
                print(record["report"])
            if "error" in record:
                label = "bad input" if record["status"] == "bad_input" else "error"
                print(f"{label}: {record['error']}")
            print()
    statuses = [r["status"] for r in records]
    if args.json:
        clean = [{k: v for k, v in r.items() if k != "report"} for r in records]
        sys.stdout.write(json.dumps(clean, indent=2, allow_nan=False) + "\n")
    else:
        print(_summary(records))
    if "bad_input" in statuses:
        return 2
    return 0 if all(s == "fitted" for s in statuses) else 1


def _fit_record(
    args: argparse.Namespace, record: dict[str, Any], curve: tuple[Any, Any, Any],
    plot: str | None,
) -> None:
    """Fit one curve of several into its record; errors are recorded, not raised."""
    name = record["file"]
    try:
        results = _fit_curve(args, curve)
    except InputError as e:
        record.update(status="bad_input", error=f"{name}: {e}")
    except Exception as e:  # one curve's crash must not lose the others' fits
        record.update(status="error", error=f"{name}: {type(e).__name__}: {e}")
    else:
        ok = all(r.success for r in results.values())
        record.update(status="fitted" if ok else "failed", result=_payload(results),
                      report=_report(results))
        if plot is not None:
            try:
                _plot(results, plot, os.path.basename(name))
            except InputError as e:
                record.update(status="bad_input", error=str(e))
    if "error" in record:
        print(f"{PROG} fit: error: {record['error']}", file=sys.stderr)


def _summary(records: list[dict[str, Any]]) -> str:
    n_fitted = sum(r["status"] == "fitted" for r in records)
    text = f"{n_fitted} of {len(records)} curves fitted"
    for status, label in (("failed", "fit failed"), ("error", "error"),
                          ("bad_input", "bad input")):
        names = [r["file"] for r in records if r["status"] == status]
        if names:
            text += f"; {label}: {', '.join(names)}"
    return text
