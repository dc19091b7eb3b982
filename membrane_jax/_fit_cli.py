"""The `membrane-jax fit` subcommand: fit E (or E*h0) to CSV force-depth curves.

A curve file has columns depth and force, optionally sigma and curve; a column name may
carry a unit (`depth_mm`, `force [mN]`), converted to SI units on reading
(`read_curves_csv`). A record that unloads after its maximum depth is fitted on its
loading branch only (`loading_branch`), and the report says so.

One file without a curve column gives one report (or one JSON object), as it always
has. Several files, a directory (its `*.csv` files, sorted by name), or a file whose
`curve` column holds labelled curves are fitted one curve after the other in one
process, so the compiled programs are shared: one report per curve under a
`==> FILE <==` (or `==> FILE:CURVE <==`) line and a closing summary, or with `--json`
one JSON list holding one record per curve. Every file is read and checked before the
first fit; a file that cannot be read, or a curve whose data are bad, is reported (on
stderr too) and skipped, and a fit that fails, or raises, does not stop the others.
"""

from __future__ import annotations

import argparse
import csv
import dataclasses
import json
import math
import os
import re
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
            "columns depth and force, optionally sigma (the force's standard deviation) "
            "and curve; names in any letter case. A depth, force or sigma column may "
            "carry its unit: depth_mm, 'depth [mm]' or 'depth (mm)'. Depth units: m, mm, "
            "um (or \u00b5m); force and sigma units: N, mN, uN (or \u00b5N), kN, gf "
            "(gram-force, 9.80665e-3 N), kgf (9.80665 N). Units are case-sensitive (MN is "
            "not mN), except that the lower-case n, mn, un, kn are read as N, mN, uN, kN. "
            "A column without a unit is in m (depth) or N (force, sigma), whatever the "
            "units of the other columns. A record that goes down and back up is fitted "
            "on its loading branch: the rows up to the first at the maximum depth, when "
            "a smaller depth follows; the report notes the rows left out. A curve column "
            "(any non-empty label in every row) holds several curves, each fitted and "
            "reported on its own as FILE:CURVE, like several files. "
            "Force data identify only E*h0: with --h0 the fit gives E, without it the "
            "membrane stiffness E*h0 (N/m). Several files, or a directory (all its *.csv "
            "files, sorted), are fitted in one process with the same options: one report "
            "per curve, or with --json a JSON list of records {file[, curve], status[, "
            "notes], result | error}, status one of fitted, failed, bad_input, error; "
            "one file without a curve column gives one report, or with --json its "
            "result (with notes where there are any). A result whose fit marks outliers "
            "(--robust) also lists their data rows of the file (outlier_rows). Exit "
            "code: 0 every curve fitted, 1 some fit failed, 2 bad input (for several "
            "curves: some file or curve was bad; the others are still fitted)."
        ),
        allow_abbrev=False,
    )
    p.add_argument("files", nargs="+", metavar="FILE.csv|DIR",
                   help="CSV with columns depth, force[, sigma][, curve], units optional "
                   "(depth_mm, 'force [mN]'); or a directory of them")
    p.add_argument("--h0", type=float, default=None,
                   help="membrane thickness, m (omit to fit E*h0)")
    p.add_argument("--contact", choices=(*CONTACT_LAWS, "both"), default="stick",
                   help="contact law; 'both' fits stick and slip side by side (default stick)")
    p.add_argument("--wrinkling", choices=("taut", "relaxed"), default="taut",
                   help="membrane law of the model: taut, or relaxed (tension-field: wrinkled, "
                   "no hoop tension, where it would be compressive; default taut)")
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
    p.add_argument("--noise", choices=("mixed", "relative", "absolute"), default=None,
                   help="noise model of the force: mixed (default: a floor plus a part "
                   "proportional to the force, both estimated), relative (proportional to the "
                   "model's force) or absolute (constant); a sigma column overrides it")
    p.add_argument("--robust", action="store_true",
                   help="Huber loss (the same as --loss huber): down-weights outliers and lists "
                   "them (outlier_rows)")
    p.add_argument("--loss", choices=("linear", "huber", "tukey"), default=None,
                   help="loss: linear (least squares, default), huber (robust) or tukey "
                   "(Tukey's bisquare, redescending: gross outliers get no weight; its intervals "
                   "covered less often than huber's in benchmarks/fit_coverage.py)")
    p.add_argument("--interval", choices=("wald", "profile", "bootstrap"), default=None,
                   help="95 %% interval of E: wald (default), profile (profile likelihood, "
                   "follows the curved E-offset valley) or bootstrap (see --bootstrap)")
    p.add_argument("--bootstrap", type=int, default=None, metavar="N",
                   help="bootstrap interval from N residual-bootstrap replicates (20-100000; "
                   "implies --interval bootstrap; ~1 s per replicate on a CPU)")
    p.add_argument("--seed", type=int, default=0, help="seed of the bootstrap's draws (default 0)")
    p.add_argument("--E0", type=float, default=None,
                   help="starting modulus, Pa (default: scaling-law cold start)")
    p.add_argument("--json", action="store_true", help="print JSON instead of a report")
    p.add_argument("--plot", metavar="OUT.png|DIR", default=None,
                   help="plot data and fitted curve(s); with several curves an existing "
                   "directory, which gets one NAME.png per FILE NAME.csv (NAME_CURVE.png "
                   "per curve of a file with a curve column)")
    p.set_defaults(handler=run_fit)
    return p


CURVE_COLUMNS: tuple[str, ...] = ("depth", "force", "sigma")
"""The numeric columns of a curve file (with `curve`, the label column)."""

GRAVITY = 9.80665
"""Standard gravity, m/s^2: one gram-force is `GRAVITY * 1e-3` N."""

# Unit -> (multiplier, divisor): the SI value is `value * multiplier / divisor`, so that
# a decimal prefix is one correctly rounded division (8 mm reads as exactly 0.008 m).
DEPTH_UNITS: dict[str, tuple[float, float]] = {
    "m": (1.0, 1.0), "mm": (1.0, 1e3), "um": (1.0, 1e6), "\u00b5m": (1.0, 1e6),
    "\u03bcm": (1.0, 1e6),
}
"""Units of a depth column (metres, millimetres, micrometres; µ as U+00B5 or U+03BC)."""

FORCE_UNITS: dict[str, tuple[float, float]] = {
    "N": (1.0, 1.0), "mN": (1.0, 1e3), "uN": (1.0, 1e6), "\u00b5N": (1.0, 1e6),
    "\u03bcN": (1.0, 1e6), "kN": (1e3, 1.0), "gf": (GRAVITY, 1e3), "kgf": (GRAVITY, 1.0),
}
"""Units of a force or sigma column; also their all-lower-case spellings (`n`, `mn`,
`un`, `kn`), since column names are case-insensitive. Other cases are refused (`MN`
would be meganewtons)."""
FORCE_UNITS.update({u.lower(): f for u, f in list(FORCE_UNITS.items())})

_UNITS = {"depth": DEPTH_UNITS, "force": FORCE_UNITS, "sigma": FORCE_UNITS}
_SI = {"depth": "m", "force": "N", "sigma": "N"}
_ACCEPTED = {
    "depth": "m, mm, um (or \u00b5m)",
    "force": "N, mN, uN (or \u00b5N), kN, gf, kgf (also lower case n, mn, un, kn)",
}
_ACCEPTED["sigma"] = _ACCEPTED["force"]
# A column name and an optional unit: `depth`, `depth_mm`, `depth [mm]`, `depth (mm)`.
_HEADER = re.compile(
    r"(?P<name>[A-Za-z]+)\s*(?:_\s*(?P<u1>[^\s\[\]()]*)|\[\s*(?P<u2>[^\[\]]*?)\s*\]"
    r"|\(\s*(?P<u3>[^()]*?)\s*\))?"
)


@dataclasses.dataclass(frozen=True)
class Curve:
    """One force-depth curve of a CSV file, in SI units.

    **Attributes:**

    - `depth`: float64 array, m.
    - `force`: float64 array, N (same length).
    - `sigma`: float64 array, N, or None without a sigma column.
    - `rows`: int64 array, the 1-based data row of the file each point came from (the
      numbering of the reader's error messages: blank lines do not count, the rows of
      every curve of the file do).
    - `label`: the `curve` cell of its rows; None for a file without a curve column.
    - `depth_unit`: the depth column's unit (`m`, `mm` or `um`), for messages.
    - `notes`: what was done to the data on the way (e.g. the unloading rows left out).
    """

    depth: np.ndarray
    force: np.ndarray
    sigma: np.ndarray | None
    rows: np.ndarray
    label: str | None = None
    depth_unit: str = "m"
    notes: tuple[str, ...] = ()


@dataclasses.dataclass(frozen=True)
class _Column:
    header: str  # as written, stripped
    quantity: str  # depth, force, sigma or curve
    unit: str | None  # as written; None without one
    scale: tuple[float, float] = (1.0, 1.0)

    @property
    def name(self) -> str:
        """The column's name in messages: the quantity, or the header with its unit."""
        return self.quantity if self.unit is None else self.header


def read_curves_csv(
    path: str | os.PathLike[str], *, allow_zero_depth: bool = False
) -> list[Curve]:
    """Read the force-depth curves of a CSV file, converted to SI units.

    The header names the columns `depth` and `force`, optionally `sigma` (the force's
    standard deviation) and `curve`, in any order and any letter case. A depth, force
    or sigma column may carry its unit: `depth_mm`, `depth [mm]` or `depth (mm)` (spaces
    around the unit optional). Depth units: `m`, `mm`, `um` (or `µm`); force and sigma
    units: `N`, `mN`, `uN` (or `µN`), `kN`, `gf` (gram-force, 9.80665e-3 N), `kgf`
    (9.80665 N). Unit names are case-sensitive (`MN` is not `mN`), except that the
    all-lower-case `n`, `mn`, `un`, `kn` are read as `N`, `mN`, `uN`, `kN`. A column
    without a unit is in m (depth) or N (force, sigma), whatever the other columns'
    units.

    Without a `curve` column the file holds one curve. With one, each row belongs to
    the curve named by its `curve` cell (any text, compared after stripping spaces);
    the curves come in the order of their labels' first appearance, each with its rows
    in file order.

    Lines with every cell empty are skipped. Every cell is checked on its own: finite
    numbers only, also after the conversion to SI units; depth `> 0` (`>= 0` with
    `allow_zero_depth`, for a fit with a depth offset), sigma `> 0`, a curve label not
    empty. Checks over a whole curve (enough points, force not constant, ...) are
    `_fit.check_data`'s; the choice of the rows to fit is `loading_branch`'s.

    **Arguments:**

    - `path`: the CSV file.
    - `allow_zero_depth`: accept depth 0 (a depth-offset fit).

    **Returns:**

    A list of `Curve`, at least one, each with at least one point: every data row of
    the file is in exactly one of them.

    **Raises:**

    `InputError` naming the file and, for a bad cell, the data row (1-based), the line
    of the file and the column: a missing or unreadable file, not UTF-8 text, malformed
    CSV, an empty file or one with no data rows, empty, unknown, duplicate (also two
    columns for one quantity, such as `depth` and `depth_mm`) or missing column names,
    an unknown unit (the message lists the accepted ones), a unit on the curve column,
    a row with the wrong number of cells, an empty, non-numeric, non-finite or
    out-of-range cell, an empty curve label. No other exception escapes.
    """
    name = os.fspath(path)
    try:
        handle = open(name, newline="", encoding="utf-8-sig")
    except OSError as e:
        raise InputError(f"{name}: cannot read ({e.strerror or e})") from None
    with handle:
        try:
            return _read_curves(name, handle, allow_zero_depth)
        except UnicodeDecodeError as e:
            raise InputError(f"{name}: not a UTF-8 text file ({e.reason})") from None
        except csv.Error as e:
            raise InputError(f"{name}: malformed CSV ({e})") from None
        except OSError as e:
            raise InputError(f"{name}: cannot read ({e.strerror or e})") from None


def read_curve_csv(
    path: str | os.PathLike[str], *, allow_zero_depth: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Read a file's one force-depth curve, in SI units: `read_curves_csv` for one curve.

    The columns, units and checks are `read_curves_csv`'s; every data row is returned
    (no loading-branch selection).

    **Arguments:**

    - `path`: the CSV file.
    - `allow_zero_depth`: accept depth 0 (a depth-offset fit).

    **Returns:**

    `(depth, force, sigma)`: float64 arrays of equal length >= 1, in file order, in m,
    N, N; `sigma` is None without a sigma column.

    **Raises:**

    `InputError` as `read_curves_csv`, and for a file whose curve column names several
    curves.
    """
    curves = read_curves_csv(path, allow_zero_depth=allow_zero_depth)
    if len(curves) > 1:
        labels = ", ".join(repr(c.label) for c in curves)
        raise InputError(
            f"{os.fspath(path)}: {len(curves)} curves in the 'curve' column ({labels}); "
            "read_curves_csv reads them all"
        )
    (curve,) = curves
    return curve.depth, curve.force, curve.sigma


def _parse_header(line: str, raw_header: list[str]) -> list[_Column]:
    """The columns of a curve file's header (`InputError` naming `line` if bad)."""
    header = [c.strip() for c in raw_header]
    message = empty_header_error(line, [c.lower() for c in header])
    if message is not None:
        raise InputError(message)
    matches = [_HEADER.fullmatch(c) for c in header]
    known = (*CURVE_COLUMNS, "curve")
    unknown = [c.lower() for c, m in zip(header, matches, strict=True)
               if m is None or m["name"].lower() not in known]
    if unknown:
        raise InputError(
            f"{line}: unknown column(s) {', '.join(repr(c) for c in unknown)}; expected "
            f"depth, force[, sigma][, curve], a unit optional as in depth_mm, "
            f"'depth [mm]' or 'depth (mm)'{header_hint([c.lower() for c in header])}"
        )
    columns = []
    for text, m in zip(header, matches, strict=True):
        quantity = m["name"].lower()
        unit = next((u for u in (m["u1"], m["u2"], m["u3"]) if u is not None), None)
        if unit is None:
            columns.append(_Column(text, quantity, None))
        elif quantity == "curve":
            raise InputError(f"{line}: column {text!r}: the curve column takes no unit")
        elif unit not in _UNITS[quantity]:
            raise InputError(
                f"{line}: column {text!r}: unknown {quantity} unit {unit!r}; "
                f"{quantity} units are {_ACCEPTED[quantity]}"
            )
        else:
            columns.append(_Column(text, quantity, unit, _UNITS[quantity][unit]))
    quantities = [c.quantity for c in columns]
    duplicates = sorted({q for q in quantities if quantities.count(q) > 1})
    if duplicates:
        listed = ", ".join(
            f"{q!r} (as {', '.join(repr(c.header) for c in columns if c.quantity == q)})"
            for q in duplicates
        )
        raise InputError(f"{line}: duplicate column(s) {listed}: one column per quantity")
    for need in ("depth", "force"):
        if need not in quantities:
            raise InputError(f"{line}: no '{need}' column in the header {raw_header!r}")
    return columns


def _read_curves(name: str, handle: Any, allow_zero_depth: bool) -> list[Curve]:
    reader = csv.reader(handle)
    raw_header: list[str] | None = None
    for raw in reader:
        if any(c.strip() for c in raw):
            raw_header = raw
            break
    if raw_header is None:
        raise InputError(f"{name}: empty file; expected a header with depth,force[,sigma]")
    columns = _parse_header(f"{name} line {reader.line_num}", raw_header)
    names = [c.name for c in columns]

    values: dict[str, list[float]] = {c.quantity: [] for c in columns if c.quantity != "curve"}
    labels: list[str] = []
    row = 0
    for raw in reader:
        if not any(c.strip() for c in raw):
            continue
        row += 1
        where = f"{name} row {row} (line {reader.line_num})"
        if len(raw) != len(columns):
            raise InputError(
                f"{where}: expected {len(columns)} cells (columns {', '.join(names)}), "
                f"got {len(raw)}"
            )
        for column, cell in zip(columns, raw, strict=True):
            at = f"{where}, column {column.name!r}"
            if column.quantity == "curve":
                if not cell.strip():
                    raise InputError(f"{at}: empty cell; every row names its curve")
                labels.append(cell.strip())
                continue
            values[column.quantity].append(_read_value(at, column, cell, allow_zero_depth))
    if row == 0:
        raise InputError(f"{name}: no data rows after the header")

    arrays = {q: np.asarray(v, dtype=np.float64) for q, v in values.items()}
    rows = np.arange(1, row + 1, dtype=np.int64)
    depth_unit = next(c.unit for c in columns if c.quantity == "depth") or "m"
    depth_unit = {"\u00b5m": "um", "\u03bcm": "um"}.get(depth_unit, depth_unit)
    if not labels:
        return [Curve(arrays["depth"], arrays["force"], arrays.get("sigma"), rows,
                      None, depth_unit)]
    label_of = np.asarray(labels, dtype=object)
    curves = []
    for label in dict.fromkeys(labels):
        take = label_of == label
        sigma = arrays["sigma"][take] if "sigma" in arrays else None
        curves.append(Curve(arrays["depth"][take], arrays["force"][take], sigma, rows[take],
                            label, depth_unit))
    return curves


def _read_value(at: str, column: _Column, cell: str, allow_zero_depth: bool) -> float:
    """One numeric cell of `column`, in SI units (`InputError` naming `at` if bad)."""
    try:
        value = _parse_cell(cell)
    except ValueError as e:
        raise InputError(f"{at}: {e}") from None
    multiplier, divisor = column.scale
    if column.unit is not None:
        value = value * multiplier / divisor
        if not math.isfinite(value):
            raise InputError(
                f"{at}: {cell.strip()!r} {column.unit} is not a finite number in "
                f"{_SI[column.quantity]}"
            )
    unit = column.unit or _SI[column.quantity]
    problem = None
    if column.quantity == "depth" and (value < 0 or (value == 0 and not allow_zero_depth)):
        rule = ">= 0" if allow_zero_depth else "> 0"
        problem = f"depth must be {rule} {unit} (the punch pushes down)"
        if value == 0:
            problem += "; depth 0 is allowed only with --offset"
    elif column.quantity == "sigma" and not value > 0:
        problem = f"sigma must be > 0 {unit} (the force's standard deviation)"
    if problem is not None:
        raise InputError(f"{at}: {problem}; got {cell.strip()!r}")
    return value


def loading_branch(curve: Curve) -> Curve:
    """The loading branch of a curve that goes down and back up.

    If some point after the first point of maximum depth has a smaller depth (the
    record unloads), the curve ends at that first maximum: the points after it (a hold
    at the maximum and the unloading) are left out, and a note says so. A curve whose
    depth never falls below its maximum after reaching it is returned as it is (its
    order within the loading is the fit's business).

    **Arguments:**

    - `curve`: a curve as read.

    **Returns:**

    The curve, or its first points up to and including the first at the maximum
    depth, with a note added.
    """
    d = curve.depth
    if d.size < 2:
        return curve
    top = int(np.argmax(d))
    after = d[top + 1:]
    if not (after < d[top]).any():
        return curve
    n, used = d.size, top + 1
    left, hold = n - used, int(np.count_nonzero(after == d[top]))
    _, divisor = DEPTH_UNITS[curve.depth_unit]
    at = f"the maximum depth {d[top] * divisor:.6g} {curve.depth_unit}"
    rows = "row" if left == 1 else "rows"
    if hold:
        what = f"{left} {rows} after {at} ignored ({hold} at the maximum, {left - hold} unloading)"
    else:
        what = f"{left} unloading {rows} after {at} ignored"
    note = (f"loading branch: {used} of {n} rows used (file rows {curve.rows[0]}-"
            f"{curve.rows[top]}); {what}")
    sigma = None if curve.sigma is None else curve.sigma[:used]
    return dataclasses.replace(curve, depth=d[:used], force=curve.force[:used], sigma=sigma,
                               rows=curve.rows[:used], notes=(*curve.notes, note))


STIFFNESS_NOTE = (
    "h0 not given: fitting the membrane stiffness E*h0 (force data identify only "
    "the product; give --h0 to get E)"
)


def _check_curve(args: argparse.Namespace, where: str, curve: Curve) -> Curve:
    """Check a curve as a whole (`InputError` naming `where`, FILE or FILE:CURVE, if bad).

    A message about a point (0-based, as `_fit.check_data` counts) also names its data
    row of the file.
    """
    from . import _fit

    try:
        _fit.check_data(curve.depth, curve.force, curve.sigma,
                        n_params=1 + bool(args.offset) + bool(args.fit_prestretch),
                        allow_zero_depth=args.offset)
    except ValueError as e:
        message = str(e)
        point = re.search(r"\bpoint (\d+)\b", message)
        if point is not None and int(point[1]) < curve.rows.size:
            message += f" (point {point[1]} is data row {curve.rows[int(point[1])]} of the file)"
        raise InputError(f"{where}: {message}") from None
    return curve


def _contacts(args: argparse.Namespace) -> tuple[str, ...]:
    return ("stick", "slip") if args.contact == "both" else (args.contact,)


def _fit_curve(args: argparse.Namespace, curve: Curve) -> dict[str, Any]:
    """Fit one checked curve with every requested contact law: contact -> `FitResult`."""
    from . import _fit

    depth, force, sigma = curve.depth, curve.force, curve.sigma
    kw = dict(a=args.a, Re=args.Re, rho=args.rho, g=args.g, sigma=sigma, depth_offset=args.offset,
              loss=args.loss or ("huber" if args.robust else "linear"), fit_prestretch=bool(args.fit_prestretch),
              noise=args.noise, seed=args.seed, wrinkling=args.wrinkling,
              interval=args.interval or ("bootstrap" if args.bootstrap is not None else "wald"),
              bootstrap=200 if args.bootstrap is None else args.bootstrap,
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


def _records(results: dict[str, Any], curve: Curve) -> dict[str, dict[str, Any]]:
    """contact -> the fit's `to_dict()`, with `outlier_rows` where it names outliers.

    `outliers` (0-based indices into the fitted arrays, where the result has them)
    become `outlier_rows`, the points' data rows of the file.
    """
    records = {}
    for contact, result in results.items():
        record = result.to_dict()
        outliers = record.get("outliers")
        if outliers:
            record["outlier_rows"] = [int(curve.rows[int(i)]) for i in outliers]
        records[contact] = record
    return records


def _payload(records: dict[str, dict[str, Any]]) -> Any:
    """The JSON value of one curve's fits: one record, or contact -> record."""
    if len(records) == 1:
        return next(iter(records.values()))
    return records


def _report(results: dict[str, Any], records: dict[str, dict[str, Any]]) -> str:
    """The text report of one curve's fits: each summary (and its outliers' rows)."""
    from . import _fit

    lines = []
    for contact, result in results.items():
        lines.append(result.summary())
        rows = records[contact].get("outlier_rows")
        if rows:
            which = "" if len(results) == 1 else f", {contact}"
            lines.append(f"outliers (file rows{which}): {', '.join(map(str, rows))}")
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


def _check_plot_directory(directory: str) -> None:
    """`--plot` for several curves: an existing, writable directory."""
    if not os.path.isdir(directory):
        raise InputError(
            f"--plot {directory}: with several curves --plot names an existing directory "
            "(one NAME.png per NAME.csv, NAME_CURVE.png per curve of a file with a curve "
            "column)"
        )
    if not os.access(directory, os.W_OK):
        raise InputError(f"--plot {directory}: directory is not writable")


def _plot_targets(
    target: str | None, records: list[dict[str, Any]], fitted: set[int], one_file: bool
) -> dict[int, str]:
    """Record index -> plot file, for the records in `fitted`; checked before any fit.

    With a directory, `<directory>/NAME.png` for file NAME.csv, `NAME_CURVE.png` for
    its curve CURVE (characters other than letters, digits, `.`, `-` and `_` of the
    label become `_`). A file `target` serves only one file's one curve.
    """
    if target is None:
        return {}
    if one_file and not os.path.isdir(target):
        if len(records) > 1:
            raise InputError(
                f"--plot {target}: {records[0]['file']} holds {len(records)} curves; with "
                "several curves --plot names an existing directory (one NAME_CURVE.png "
                "per curve)"
            )
        _check_writable_target("--plot", target)
        return {i: target for i in fitted}
    _check_plot_directory(target)
    targets: dict[int, str] = {}
    for i in sorted(fitted):
        record = records[i]
        stem = os.path.splitext(os.path.basename(record["file"]))[0]
        if "curve" in record:
            stem += "_" + re.sub(r"[^\w.-]", "_", record["curve"])
        path = os.path.join(target, stem + ".png")
        clash = [j for j, t in targets.items() if t == path]
        if clash:
            raise InputError(
                f"--plot {target}: {_label(records[clash[0]])} and {_label(record)} would "
                f"both be plotted to {path}"
            )
        targets[i] = path
    return targets


def run_fit(args: argparse.Namespace) -> int:
    """Run `membrane-jax fit`; returns the exit code (InputError -> 2 via `main`).

    One file without a curve column gives one report (or one JSON record); several
    files, a directory, or a file with a curve column give one report (or record) per
    curve and a closing summary (or a JSON list).
    """
    if args.robust and args.loss not in (None, "huber"):
        raise InputError(f"--robust is the Huber loss, but --loss is {args.loss}: give one of them")
    if args.bootstrap is not None:
        if args.interval not in (None, "bootstrap"):
            raise InputError(f"--bootstrap {args.bootstrap} asks for the bootstrap interval, but --interval "
                             f"is {args.interval}: give one of them")
        if not 20 <= args.bootstrap <= 100_000:
            raise InputError(f"--bootstrap must be 20 to 100000 replicates; got {args.bootstrap}")
    if len(args.files) == 1 and not os.path.isdir(args.files[0]):
        name = args.files[0]
        curves = read_curves_csv(name, allow_zero_depth=args.offset)
        if curves[0].label is None:
            return _run_one(args, name, curves[0])
        return _run_many(args, [name], read={name: curves})
    return _run_many(args, curve_files(args.files))


def _run_one(args: argparse.Namespace, name: str, curve: Curve) -> int:
    """Fit a file's one (unlabelled) curve: its report, or its JSON record."""
    curve = loading_branch(curve)
    if args.plot is not None:
        _check_writable_target("--plot", args.plot)
    try:
        curve = _check_curve(args, name, curve)
    except InputError as e:
        if not curve.notes:
            raise
        raise InputError(f"{e} ({'; '.join(curve.notes)})") from None
    results = _fit_curve(args, curve)
    records = _records(results, curve)
    if args.json:
        if curve.notes:
            for record in records.values():
                record["notes"] = list(curve.notes)
        sys.stdout.write(json.dumps(_payload(records), indent=2, allow_nan=False) + "\n")
    else:
        if args.h0 is None:
            print(STIFFNESS_NOTE)
        for note in curve.notes:
            print(note)
        print(_report(results, records))
    if args.plot is not None:
        _plot(results, args.plot, os.path.basename(name))
    return 0 if all(r.success for r in results.values()) else 1


def _label(record: dict[str, Any]) -> str:
    """A record's name in reports: FILE, or FILE:CURVE for a labelled curve."""
    return record["file"] if "curve" not in record else f"{record['file']}:{record['curve']}"


def _run_many(
    args: argparse.Namespace, files: list[str], read: dict[str, list[Curve]] | None = None
) -> int:
    """Fit the curves of several files in this process; one record per curve, in order.

    `read` holds the curves of files already read (a single file with a curve column).
    """
    if args.plot is not None and read is None:
        _check_plot_directory(args.plot)
    records: list[dict[str, Any]] = []
    curves: dict[int, Curve] = {}
    for name in files:
        try:
            found = read[name] if read is not None else read_curves_csv(
                name, allow_zero_depth=args.offset)
        except InputError as e:
            records.append({"file": name, "status": "bad_input", "error": str(e)})
            print(f"{PROG} fit: error: {e}", file=sys.stderr)
            continue
        for curve in found:
            curve = loading_branch(curve)
            record: dict[str, Any] = {"file": name}
            if curve.label is not None:
                record["curve"] = curve.label
            record["status"] = None
            if curve.notes:
                record["notes"] = list(curve.notes)
            try:
                curves[len(records)] = _check_curve(args, _label(record), curve)
            except InputError as e:
                record.update(status="bad_input", error=str(e))
                print(f"{PROG} fit: error: {e}", file=sys.stderr)
            records.append(record)
    plots = _plot_targets(args.plot, records, set(curves), one_file=read is not None)
    if not args.json and args.h0 is None:
        print(STIFFNESS_NOTE)
    for i, record in enumerate(records):
        if i in curves:
            _fit_record(args, record, curves[i], plots.get(i))
        if not args.json:
            print(f"==> {_label(record)} <==")
            for note in record.get("notes", ()):
                print(note)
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
    args: argparse.Namespace, record: dict[str, Any], curve: Curve, plot: str | None,
) -> None:
    """Fit one curve of several into its record; errors are recorded, not raised."""
    where = _label(record)
    try:
        results = _fit_curve(args, curve)
        records = _records(results, curve)
    except InputError as e:
        record.update(status="bad_input", error=f"{where}: {e}")
    except Exception as e:  # one curve's crash must not lose the others' fits
        record.update(status="error", error=f"{where}: {type(e).__name__}: {e}")
    else:
        ok = all(r.success for r in results.values())
        record.update(status="fitted" if ok else "failed", result=_payload(records),
                      report=_report(results, records))
        if plot is not None:
            try:
                _plot(results, plot, os.path.basename(record["file"])
                      + (f":{record['curve']}" if "curve" in record else ""))
            except InputError as e:
                record.update(status="bad_input", error=str(e))
    if "error" in record:
        print(f"{PROG} fit: error: {record['error']}", file=sys.stderr)


def _summary(records: list[dict[str, Any]]) -> str:
    n_fitted = sum(r["status"] == "fitted" for r in records)
    text = f"{n_fitted} of {len(records)} curves fitted"
    for status, label in (("failed", "fit failed"), ("error", "error"),
                          ("bad_input", "bad input")):
        names = [_label(r) for r in records if r["status"] == status]
        if names:
            text += f"; {label}: {', '.join(names)}"
    return text
