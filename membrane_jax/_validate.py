"""Input checks on concrete values, done before anything is traced.

Pure NumPy and the standard library (no JAX), so the CLI can reject bad input at once
and the API can raise a readable `ValueError` before `jit` or `vmap` ever sees a value.
"""

from __future__ import annotations

import csv
import math
import os
import re
import warnings
from collections.abc import Mapping
from typing import Any

import numpy as np

CONTACT_LAWS: tuple[str, ...] = ("stick", "slip", "rounded")

NUMERIC_PARAMETERS: tuple[str, ...] = ("E", "h0", "depth", "a", "Re", "rho", "g", "prestretch")
CSV_COLUMNS: tuple[str, ...] = ("E", "h0", "depth", "contact", "a", "Re", "rho", "g", "prestretch")

# The paper's case (Fąs et al. 2018): E = 1 MPa, h0 = 1 mm, depth 6 mm, a = 5.5 mm,
# Re = 50 mm, water under standard gravity.
DEFAULTS: dict[str, Any] = {
    "E": 1e6,
    "h0": 1e-3,
    "depth": 6e-3,
    "contact": "stick",
    "a": 5.5e-3,
    "Re": 0.05,
    "rho": 1000.0,
    "g": 9.81,
    "prestretch": 1.0,
}

UNITS: dict[str, str] = {
    "E": "Pa",
    "h0": "m",
    "depth": "m",
    "a": "m",
    "Re": "m",
    "rho": "kg/m^3",
    "g": "m/s^2",
    "prestretch": "-",
}

# The largest pre-stretch accepted (an equibiaxial stretch of 3 is far beyond skin's).
MAX_PRESTRETCH = 3.0

# (description of the allowed range, predicate that is True where a value is allowed)
_RANGES: dict[str, tuple[str, Any]] = {
    "E": ("finite and > 0 Pa", lambda x: x > 0),
    "h0": ("finite and > 0 m", lambda x: x > 0),
    "depth": ("finite and > 0 m", lambda x: x > 0),
    "a": ("finite and > 0 m", lambda x: x > 0),
    "Re": ("finite and > 0 m", lambda x: x > 0),
    "rho": ("finite and >= 0 kg/m^3", lambda x: x >= 0),
    "g": ("finite and >= 0 m/s^2", lambda x: x >= 0),
    "prestretch": ("finite, >= 1 and <= 3 (dimensionless)", lambda x: (x >= 1) & (x <= MAX_PRESTRETCH)),
}

# Values this far out are legal but almost surely in the wrong unit.
_SUSPICIOUS: dict[str, tuple[Any, str]] = {
    "depth": (lambda x: x > 0.05, "looks like millimetres; depth is in metres"),
    "h0": (lambda x: x > 0.02, "looks like millimetres; h0 is in metres"),
    "a": (lambda x: x > 0.1, "looks like millimetres; a is in metres"),
    "Re": (lambda x: x > 1.0, "looks like millimetres; Re is in metres"),
    "E": (
        lambda x: (x < 100.0) | (x > 1e11),
        "is outside 100 Pa .. 1e11 Pa; E is in Pa (1 MPa = 1e6)",
    ),
}


class ParameterError(ValueError):
    """A `ValueError` that also records which parameter was at fault.

    **Arguments:**

    - `message`: the readable error message.
    - `parameter`: the name of the offending parameter (e.g. `"E"`), used by the CSV
        reader to name the column.
    """

    def __init__(self, message: str, parameter: str):
        super().__init__(message)
        self.parameter = parameter


def _fmt(x: float) -> str:
    return repr(float(x))


def _where(mask: np.ndarray) -> tuple[tuple[int, ...], str]:
    """Index of the first True element of `mask` and a suffix naming it ('' if 0-d)."""
    if mask.ndim == 0:
        return (), ""
    flat = int(np.flatnonzero(mask.reshape(-1))[0])
    index = np.unravel_index(flat, mask.shape)
    index = tuple(int(i) for i in index)
    label = str(index[0]) if len(index) == 1 else str(index)
    return index, f" (element {label})"


def _as_float_array(name: str, value: Any) -> np.ndarray:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error", np.exceptions.ComplexWarning)
            return np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, np.exceptions.ComplexWarning) as e:
        raise ParameterError(
            f"{name} must be a real number or array of real numbers in "
            f"{UNITS[name]}; got {name}={value!r} ({e})",
            name,
        ) from None


def _hint(name: str, x: float) -> str | None:
    if name not in _SUSPICIOUS:
        return None
    predicate, text = _SUSPICIOUS[name]
    if bool(predicate(np.float64(x))):
        return f"{name}={_fmt(x)} {UNITS[name]} {text}"
    return None


def check_contact(contact: Any) -> str:
    """Check a contact law name.

    **Arguments:**

    - `contact`: the contact law, one of `CONTACT_LAWS` (`"stick"`, `"slip"`,
        `"rounded"`). Surrounding whitespace and letter case are ignored.

    **Returns:**

    The normalised name (lower case, stripped).

    **Raises:**

    `ValueError` naming the value and the allowed names.
    """
    if isinstance(contact, str):
        normalised = contact.strip().lower()
        if normalised in CONTACT_LAWS:
            return normalised
    allowed = ", ".join(repr(c) for c in CONTACT_LAWS)
    raise ParameterError(f"contact must be one of {allowed}; got contact={contact!r}", "contact")


# Solver options of `solve` (plain Python values, never traced).
SOLVER_NAMES: tuple[str, ...] = ("dopri8", "tsit5", "dopri5", "kvaerno5")
RTOL_RANGE: tuple[float, float] = (1e-14, 1e-3)
MAX_SEGMENTS = 65536
MAX_PROFILE_POINTS = 1_000_000


WRINKLING_LAWS: tuple[str, ...] = ("taut", "relaxed")


def check_wrinkling(wrinkling: Any) -> str:
    """The wrinkling law, checked: "taut" or "relaxed" (case-insensitive)."""
    if isinstance(wrinkling, str) and wrinkling.strip().lower() in WRINKLING_LAWS:
        return wrinkling.strip().lower()
    raise ParameterError(
        f"wrinkling = {wrinkling!r} is not allowed; allowed: {', '.join(map(repr, WRINKLING_LAWS))}", "wrinkling"
    )


def _is_integer(value: Any) -> bool:
    if isinstance(value, bool):
        return False
    if isinstance(value, (int, np.integer)):
        return True
    return isinstance(value, (float, np.floating)) and math.isfinite(value) and float(value).is_integer()


def check_options(*, rtol: Any, solver: Any, n_segments: Any, n_profile_points: Any) -> None:
    """Check `solve`'s solver options.

    **Arguments:**

    - `rtol`: relative ODE tolerance (-), a real number in `RTOL_RANGE` (1e-14 to 1e-3).
    - `solver`: one of `SOLVER_NAMES`.
    - `n_segments`: None (chosen per case) or an integer from 1 to `MAX_SEGMENTS`.
    - `n_profile_points`: an integer from 2 to `MAX_PROFILE_POINTS`.

    **Raises:**

    `ParameterError` naming the option, its value and the allowed range.
    """
    lo, hi = RTOL_RANGE
    try:
        r = float(rtol)
    except (TypeError, ValueError):
        r = float("nan")
    if isinstance(rtol, bool) or not (lo <= r <= hi):
        raise ParameterError(f"rtol must be a number from {lo:g} to {hi:g}; got rtol={rtol!r}", "rtol")
    if not isinstance(solver, str) or solver not in SOLVER_NAMES:
        allowed = ", ".join(repr(s) for s in SOLVER_NAMES)
        raise ParameterError(f"solver must be one of {allowed}; got solver={solver!r}", "solver")
    if n_segments is not None and not (_is_integer(n_segments) and 1 <= n_segments <= MAX_SEGMENTS):
        raise ParameterError(
            f"n_segments must be None (chosen per case) or an integer from 1 to {MAX_SEGMENTS}; "
            f"got n_segments={n_segments!r}",
            "n_segments",
        )
    if not (_is_integer(n_profile_points) and 2 <= n_profile_points <= MAX_PROFILE_POINTS):
        raise ParameterError(
            f"n_profile_points must be an integer from 2 to {MAX_PROFILE_POINTS}; "
            f"got n_profile_points={n_profile_points!r}",
            "n_profile_points",
        )


def check_parameters(
    E: Any,
    h0: Any,
    depth: Any,
    contact: Any,
    a: Any,
    Re: Any,
    rho: Any,
    g: Any,
    prestretch: Any = 1.0,
) -> dict[str, Any]:
    """Check and broadcast the physical parameters of one solve or a batch of solves.

    Warns (`UserWarning`) where a value is legal but looks like it is in the wrong unit
    (e.g. a depth of 6, surely millimetres).

    **Arguments:**

    - `E`: Young's modulus, Pa; finite and > 0.
    - `h0`: membrane thickness, m; finite and > 0.
    - `depth`: indentation depth, m; finite, > 0 and <= `Re`.
    - `contact`: contact law, one of `CONTACT_LAWS`.
    - `a`: punch radius, m; finite, > 0 and < `Re`.
    - `Re`: membrane radius, m; finite and > 0.
    - `rho`: liquid density, kg/m^3; finite and >= 0 (0 switches gravity off).
    - `g`: gravitational acceleration, m/s^2; finite and >= 0.
    - `prestretch`: equibiaxial pre-stretch, dimensionless; finite, >= 1 and <= 3.

    Numeric arguments may be scalars or arrays that broadcast together.

    **Returns:**

    A dict with keys `E, h0, depth, a, Re, rho, g, prestretch` holding float64 NumPy arrays, all of
    the broadcast shape, and `contact` holding the normalised contact law name.

    **Raises:**

    `ValueError` (a `ParameterError`, whose `.parameter` names the culprit) naming the
    parameter, the offending value (with its index when array-valued) and the allowed
    range.
    """
    values = {"E": E, "h0": h0, "depth": depth, "a": a, "Re": Re, "rho": rho, "g": g, "prestretch": prestretch}
    arrays = {name: _as_float_array(name, values[name]) for name in NUMERIC_PARAMETERS}

    for name in NUMERIC_PARAMETERS:
        x = arrays[name]
        description, predicate = _RANGES[name]
        with np.errstate(invalid="ignore"):
            bad = ~(np.isfinite(x) & predicate(x))
        if np.any(bad):
            index, where = _where(bad)
            value = x[index]
            raise ParameterError(
                f"{name} must be {description}; got {name}={_fmt(value)}{where}", name
            )

    contact = check_contact(contact)

    try:
        shape = np.broadcast_shapes(*(arrays[n].shape for n in NUMERIC_PARAMETERS))
    except ValueError:
        shapes = ", ".join(f"{n}: {arrays[n].shape}" for n in NUMERIC_PARAMETERS)
        raise ParameterError(
            f"parameters must broadcast to a common shape; got shapes {shapes}",
            "shape",
        ) from None
    out = {
        n: np.array(np.broadcast_to(arrays[n], shape), dtype=np.float64) for n in NUMERIC_PARAMETERS
    }

    hints: dict[str, str] = {}
    for name in _SUSPICIOUS:
        x = out[name]
        suspicious = _SUSPICIOUS[name][0](x)
        if np.any(suspicious):
            index, where = _where(np.asarray(suspicious))
            hint = _hint(name, x[index])
            assert hint is not None
            hints[name] = hint + where

    bad = out["a"] >= out["Re"]
    if np.any(bad):
        index, where = _where(bad)
        raise ParameterError(
            f"a must be < Re (the punch must be smaller than the membrane); got "
            f"a={_fmt(out['a'][index])} m, Re={_fmt(out['Re'][index])} m{where}",
            "a",
        )
    bad = out["depth"] > out["Re"]
    if np.any(bad):
        index, where = _where(bad)
        message = (
            f"depth must be <= Re (the geometric limit of the indentation); got "
            f"depth={_fmt(out['depth'][index])} m, Re={_fmt(out['Re'][index])} m{where}"
        )
        if "depth" in hints:
            message += f"; note: {hints['depth']}"
        raise ParameterError(message, "depth")

    for hint in hints.values():
        warnings.warn(hint, UserWarning, stacklevel=2)

    out["contact"] = contact
    return out


def _parse_cell(text: str) -> float:
    """Parse one numeric CSV cell; raise `ValueError` with a short reason.

    Accepts what a spreadsheet writes for a real number (`6e-3`, ` 0.006 `, `1E6`);
    refuses empty cells, non-finite values (`nan`, `inf`, `1e999`) and two forms that
    Python's `float` would take but that are surely typos in a data file: digit
    separators (`1_000`, read by `float` as 1000 and `0_5` as 5) and decimal commas
    (`0,5` in a quoted cell).
    """
    # ASCII whitespace only: `str.strip` also removes control characters such as
    # '\x1c' that `float` refuses (found by the CSV fuzzer: 'E\n\x1c1' read as E = 1).
    stripped = text.strip(" \t\r\n\f\v")
    if stripped == "":
        raise ValueError("empty cell")
    if "_" in stripped:
        raise ValueError(f"{text!r} is not a number (no '_' digit separators)")
    try:
        value = float(stripped)
    except ValueError:
        hint = ""
        if re.fullmatch(r"[+-]?\d*,\d+([eE][+-]?\d+)?", stripped):
            hint = " (decimal comma? write the decimal point '.')"
        raise ValueError(f"{text!r} is not a number{hint}") from None
    if not math.isfinite(value):
        raise ValueError(f"{text!r} is not a finite number")
    return value


def header_hint(header: list[str]) -> str:
    """A hint for a header that is not comma-separated or is a data line; '' if none."""
    joined = ",".join(header)
    for sep, name in ((";", "semicolon"), ("\t", "tab"), ("|", "pipe")):
        if sep in joined:
            return f" (the file looks {name}-separated; separate the columns with commas)"
    try:
        for cell in header:
            if cell.strip():
                _parse_cell(cell)
    except ValueError:
        return ""
    return " (the first line holds numbers: is the header row missing?)"


def empty_header_error(where: str, header: list[str]) -> str | None:
    """The message for a header with an empty column name, or None."""
    empty = [i + 1 for i, c in enumerate(header) if c == ""]
    if not empty:
        return None
    trailing = " (a trailing comma?)" if empty[-1] == len(header) else ""
    return (
        f"{where}: empty column name in the header at position(s) "
        f"{', '.join(map(str, empty))}{trailing}"
    )


def read_cases_csv(path: str | os.PathLike[str]) -> list[dict[str, Any]]:
    """Read and validate a CSV of cases, one solve per data row.

    The header holds any subset of `E, h0, depth, contact, a, Re, rho, g` (SI units:
    Pa, m, m, -, m, m, kg/m^3, m/s^2), in any order; missing columns take the values in
    `DEFAULTS`. Lines with every cell empty (e.g. trailing blank lines from a
    spreadsheet) are skipped; any other empty cell is an error.

    **Arguments:**

    - `path`: the CSV file.

    **Returns:**

    One dict per data row, in file order, with float values for the numeric columns and
    the normalised contact law name under `contact`.

    **Raises:**

    `ValueError` naming the file and, for a bad cell, the data row (1-based), the line
    of the file and the column: a missing file, a file that is not UTF-8 text or not
    CSV, an empty file or one with no data rows, empty, unknown or duplicate column
    names (with a hint for semicolon- or tab-separated files and a missing header), a
    row with the wrong number of cells, an empty or non-numeric or non-finite cell
    (also `1_000` and decimal commas), a value out of range, an unknown contact law,
    `a >= Re` or `depth > Re`. Nothing else: no other exception escapes.
    """
    name = os.fspath(path)
    try:
        handle = open(name, newline="", encoding="utf-8-sig")
    except FileNotFoundError:
        raise ValueError(f"{name}: no such file") from None
    except IsADirectoryError:
        raise ValueError(f"{name}: is a directory, not a CSV file") from None
    except OSError as e:
        raise ValueError(f"{name}: cannot open ({e.strerror or e})") from None

    with handle:
        try:
            rows = _read_rows(name, handle)
        except UnicodeDecodeError as e:
            raise ValueError(f"{name}: not a UTF-8 text file ({e.reason})") from None
        except csv.Error as e:
            raise ValueError(f"{name}: malformed CSV ({e})") from None
        except OSError as e:
            raise ValueError(f"{name}: cannot read ({e.strerror or e})") from None
    return rows


def _read_rows(name: str, handle: Any) -> list[dict[str, Any]]:
    reader = csv.reader(handle)
    header: list[str] | None = None
    for raw in reader:
        if any(cell.strip() for cell in raw):
            header = [cell.strip() for cell in raw]
            break
    if header is None:
        raise ValueError(f"{name}: empty file (expected a header row, e.g. 'E,depth')")

    message = empty_header_error(f"{name} line {reader.line_num}", header)
    if message is not None:
        raise ValueError(message)
    unknown = [c for c in header if c not in CSV_COLUMNS]
    if unknown:
        allowed = ", ".join(CSV_COLUMNS)
        raise ValueError(
            f"{name} line {reader.line_num}: unknown column(s) "
            f"{', '.join(repr(c) for c in unknown)}; allowed columns: {allowed}"
            f"{header_hint(header)}"
        )
    duplicates = sorted({c for c in header if header.count(c) > 1})
    if duplicates:
        raise ValueError(
            f"{name} line {reader.line_num}: duplicate column(s) "
            f"{', '.join(repr(c) for c in duplicates)}"
        )

    cases: list[dict[str, Any]] = []
    row_number = 0
    for raw in reader:
        if not any(cell.strip() for cell in raw):
            continue
        row_number += 1
        where = f"{name} row {row_number} (line {reader.line_num})"
        if len(raw) != len(header):
            raise ValueError(
                f"{where}: expected {len(header)} cells (columns "
                f"{', '.join(header)}), got {len(raw)}"
            )
        case: dict[str, Any] = dict(DEFAULTS)
        for column, cell in zip(header, raw, strict=True):
            try:
                if column == "contact":
                    case[column] = check_contact(cell)
                else:
                    case[column] = _parse_cell(cell)
            except ValueError as e:
                raise ValueError(f"{where}, column {column!r}: {e}") from None
        cases.append(_check_row(where, case))

    if not cases:
        raise ValueError(f"{name}: no data rows after the header")
    return cases


def _check_row(where: str, case: Mapping[str, Any]) -> dict[str, Any]:
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            checked = check_parameters(**case)
        except ParameterError as e:
            raise ValueError(f"{where}, column {e.parameter!r}: {e}") from None
    for w in caught:
        warnings.warn(f"{where}: {w.message}", w.category, stacklevel=4)
    out: dict[str, Any] = {n: float(checked[n]) for n in NUMERIC_PARAMETERS}
    out["contact"] = checked["contact"]
    return {c: out[c] for c in CSV_COLUMNS}
