"""The `membrane-jax` command line.

`build_parser()` makes the top-level parser; each subcommand is added by a function
`add_*_command(subparsers)` that registers its options and sets `handler` (a function
`argparse.Namespace -> int`) with `set_defaults`. To add a subcommand from another
module, write such a function there and list it in `_EXTRA_COMMANDS` as
`"module:function"`; it is imported only when the parser is built.

JAX and the solver are imported only when a solve actually runs, so bad input is
rejected at once.
"""

from __future__ import annotations

import argparse
import csv
import importlib
import io
import json
import logging
import math
import os
import sys
import uuid
import warnings
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from ._validate import (
    CONTACT_LAWS,
    CSV_COLUMNS,
    DEFAULTS,
    NUMERIC_PARAMETERS,
    UNITS,
    WRINKLING_LAWS,
    check_parameters,
    read_cases_csv,
)

PROG = "membrane-jax"

# Subcommands contributed by other modules, as "module:function"; each function takes
# the subparsers action and adds one subcommand (see `add_solve_command`).
_EXTRA_COMMANDS: list[str] = [
    "membrane_jax._figures_cli:add_figures_command",
    "membrane_jax._fit_cli:add_fit_command",
    "membrane_jax._warmup_cli:add_warmup_command",
    "membrane_jax._study_cli:add_study_commands",
]

INPUT_KEYS: tuple[str, ...] = CSV_COLUMNS
RESULT_KEYS: tuple[str, ...] = (
    "force",
    "force_membrane",
    "force_pressure",
    "pressure",
    "R0",
    "edge_angle",
    "edge_tension",
    "min_hoop_tension",
    "wrinkled",
    "wrinkled_zones",
    "success",
    "message",
)
_FLOAT_RESULTS: tuple[str, ...] = RESULT_KEYS[:8]
# A successful case must carry finite values for these; otherwise it is demoted.
_MUST_BE_FINITE: tuple[str, ...] = (
    "force",
    "force_membrane",
    "force_pressure",
    "pressure",
    "R0",
)
PROFILE_KEYS: tuple[str, ...] = ("R", "r", "z", "lam_s", "lam_phi", "T_s", "T_phi", "wrinkle")


class InputError(Exception):
    """Bad input from the command line: reported on stderr, exit code 2."""


# --------------------------------------------------------------------------- files


def write_bytes_atomic(path: str | os.PathLike[str], data: bytes) -> None:
    """Write a file atomically: all of `data` or, on any failure, nothing.

    The data go to a temporary file in the same directory, which is flushed, synced and
    then renamed over `path` (`os.replace`, atomic on POSIX and Windows). An existing
    file at `path` is left untouched unless the whole write succeeds; it keeps its
    permission bits. A new file gets the usual permissions (0o666 less the umask).

    **Arguments:**

    - `path`: the destination file.
    - `data`: the bytes to write.

    **Returns:**

    Nothing.

    **Raises:**

    `OSError` if the directory is missing or not writable; the destination is then
    unchanged and no temporary file is left behind.
    """
    path = os.fspath(path)
    directory = os.path.dirname(os.path.abspath(path))
    base = os.path.basename(path)
    tmp = os.path.join(directory, f".{base}.{uuid.uuid4().hex[:12]}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        try:
            os.chmod(tmp, os.stat(path).st_mode & 0o7777)
        except FileNotFoundError:
            pass
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def write_text_atomic(path: str | os.PathLike[str], text: str, encoding: str = "utf-8") -> None:
    """Write a text file atomically (see `write_bytes_atomic`).

    **Arguments:**

    - `path`: the destination file.
    - `text`: the text, written as is (no newline translation).
    - `encoding`: the text encoding.

    **Returns:**

    Nothing.
    """
    write_bytes_atomic(path, text.encode(encoding))


def _check_writable_target(option: str, path: str) -> None:
    """Fail before a (possibly long) solve if an output path cannot be written."""
    directory = os.path.dirname(os.path.abspath(path))
    if os.path.isdir(path):
        raise InputError(f"{option} {path}: is a directory")
    if not os.path.isdir(directory):
        raise InputError(f"{option} {path}: directory {directory} does not exist")
    if not os.access(directory, os.W_OK):
        raise InputError(f"{option} {path}: directory {directory} is not writable")


# --------------------------------------------------------------------------- values


def _json_value(x: Any) -> Any:
    """A JSON-safe Python value: non-finite floats become None (null)."""
    if isinstance(x, (str, bool)) or x is None:
        return x
    if isinstance(x, (list, tuple)):
        return [_json_value(v) for v in x]
    if isinstance(x, np.bool_):
        return bool(x)
    if isinstance(x, np.str_):
        return str(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    value = float(x)
    return value if math.isfinite(value) else None


def _element(value: Any, i: int) -> Any:
    return np.asarray(value).reshape(-1)[i]


def _case_records(sol: Any, inputs: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One flat record (results, then inputs echoed) per case of a solution."""
    records = []
    for i, case in enumerate(inputs):
        record: dict[str, Any] = {}
        for key in _FLOAT_RESULTS:
            record[key] = float(_element(getattr(sol, key), i))
        record["wrinkled"] = bool(_element(sol.wrinkled, i))
        zones = getattr(sol, "wrinkled_zones", None)
        record["wrinkled_zones"] = []
        if zones is not None:
            zones = np.asarray(zones).reshape(-1, *np.shape(zones)[-2:])[i]
            record["wrinkled_zones"] = [[float(v) for v in z] for z in zones if np.isfinite(z[0])]
        record["success"] = bool(_element(sol.success, i))
        record["message"] = str(_element(sol.message, i))
        if record["success"]:
            nonfinite = [k for k in _MUST_BE_FINITE if not math.isfinite(record[k])]
            if nonfinite:
                # The solver's contract is "never a NaN marked successful"; enforce it
                # here too rather than print a NaN as a result.
                record["success"] = False
                record["message"] = (
                    f"non-finite {', '.join(nonfinite)} reported as a success "
                    f"(solver message: {record['message']!r}); treated as a failure"
                )
        for key in INPUT_KEYS:
            record[key] = case[key]
        records.append(record)
    return records


def _solve_cases(
    cases: Sequence[dict[str, Any]], profiles: bool = False, wrinkling: str = "taut"
) -> tuple[list[dict[str, Any]], Any]:
    """Solve cases, one batched call per contact law; records come back in order.

    **Returns:**

    The list of records, and (when `profiles`) the solution object of the single case.
    """
    import membrane_jax

    groups: dict[str, list[int]] = {}
    for i, case in enumerate(cases):
        groups.setdefault(case["contact"], []).append(i)

    records: list[dict[str, Any] | None] = [None] * len(cases)
    last_sol = None
    for contact in CONTACT_LAWS:
        if contact not in groups:
            continue
        indices = groups[contact]
        members = [cases[i] for i in indices]
        arrays = {
            n: np.array([c[n] for c in members], dtype=np.float64) for n in NUMERIC_PARAMETERS
        }
        if len(cases) == 1:
            arrays = {n: float(v[0]) for n, v in arrays.items()}
        kwargs: dict[str, Any] = dict(arrays, contact=contact, throw=False, wrinkling=wrinkling)
        if profiles:
            kwargs["profiles"] = True
        try:
            sol = membrane_jax.solve(**kwargs)
        except ValueError as e:
            raise InputError(str(e)) from None
        for i, record in zip(indices, _case_records(sol, members), strict=True):
            records[i] = record
        last_sol = sol
    assert all(r is not None for r in records)
    return records, last_sol  # type: ignore[return-value]


# --------------------------------------------------------------------------- output


def _num(x: float, width: int = 13) -> str:
    return f"{x:>{width}.6e}" if math.isfinite(x) else f"{'n/a':>{width}}"


def _format_single(record: dict[str, Any]) -> str:
    lines = [f"{PROG} solve: membrane on an incompressible liquid, contact = {record['contact']}"]
    lines.append("  inputs")
    labels = {
        "E": "E (Young's modulus)",
        "h0": "h0 (thickness)",
        "depth": "depth",
        "a": "a (punch radius)",
        "Re": "Re (membrane radius)",
        "rho": "rho (liquid density)",
        "g": "g (gravity)",
        "prestretch": "prestretch lam_pre",
    }
    for key in NUMERIC_PARAMETERS:
        lines.append(f"    {labels[key]:<24} {_num(record[key])} {UNITS[key]}")
    force = record["force"]
    ratio = record["force_pressure"] / force if force else float("nan")
    angle = record["edge_angle"]
    rows = [
        ("force F", record["force"], "N", ""),
        ("force_membrane Fm", record["force_membrane"], "N", ""),
        (
            "force_pressure Fp",
            record["force_pressure"],
            "N",
            f"Fp/F = {100 * ratio:.2f} %" if math.isfinite(ratio) else "",
        ),
        ("pressure P0", record["pressure"], "Pa", ""),
        ("R0 (edge radius)", record["R0"], "m", ""),
        (
            "edge_angle",
            angle,
            "rad",
            f"{math.degrees(angle):.4f} deg" if math.isfinite(angle) else "",
        ),
        ("edge_tension T_s(R0+)", record["edge_tension"], "N/m", ""),
        (
            "min_hoop_tension",
            record["min_hoop_tension"],
            "N/m",
            f"wrinkled: {'yes' if record['wrinkled'] else 'no'}",
        ),
    ]
    for k, (r1, r2) in enumerate(record.get("wrinkled_zones", [])):
        rows.append((f"wrinkled zone {k + 1}", r1, "m", f"R from here to {_num(r2).strip()} m"))
    lines.append("  results")
    for label, value, unit, note in rows:
        tail = f"   ({note})" if note else ""
        lines.append(f"    {label:<24} {_num(value)} {unit:<4}{tail}".rstrip())
    status = "yes" if record["success"] else "NO"
    lines.append(f"  success: {status}  {record['message']}".rstrip())
    return "\n".join(lines)


def _format_table(records: Sequence[dict[str, Any]]) -> str:
    columns: list[tuple[str, str, Callable[[dict[str, Any]], str]]] = [
        ("row", "", lambda r: str(r["_row"])),
        ("contact", "", lambda r: r["contact"]),
        ("E", "Pa", lambda r: f"{r['E']:.4g}"),
        ("h0", "m", lambda r: f"{r['h0']:.4g}"),
        ("depth", "m", lambda r: f"{r['depth']:.4g}"),
        ("a", "m", lambda r: f"{r['a']:.4g}"),
        ("Re", "m", lambda r: f"{r['Re']:.4g}"),
        ("rho*g", "N/m^3", lambda r: f"{r['rho'] * r['g']:.4g}"),
        ("F", "N", lambda r: _num(r["force"], 0)),
        ("Fp", "N", lambda r: _num(r["force_pressure"], 0)),
        ("P0", "Pa", lambda r: _num(r["pressure"], 0)),
        ("R0", "m", lambda r: _num(r["R0"], 0)),
        (
            "edge_angle",
            "deg",
            lambda r: (
                f"{math.degrees(r['edge_angle']):.3f}" if math.isfinite(r["edge_angle"]) else "n/a"
            ),
        ),
        ("min_T_phi", "N/m", lambda r: _num(r["min_hoop_tension"], 0)),
        ("wrinkled", "", lambda r: "yes" if r["wrinkled"] else "no"),
        ("success", "", lambda r: "yes" if r["success"] else "NO"),
        ("message", "", lambda r: r["message"]),
    ]
    rows = [dict(r, _row=i + 1) for i, r in enumerate(records)]
    header = [name for name, _, _ in columns]
    units = [f"[{u}]" if u else "" for _, u, _ in columns]
    body = [[fmt(r) for _, _, fmt in columns] for r in rows]
    widths = [max(len(x) for x in col) for col in zip(header, units, *body, strict=True)]
    lines = []
    for line in (header, units, *body):
        cells = [
            cell.ljust(w) if j in (1, len(columns) - 1) else cell.rjust(w)
            for j, (cell, w) in enumerate(zip(line, widths, strict=True))
        ]
        lines.append("  ".join(cells).rstrip())
    n_ok = sum(r["success"] for r in records)
    lines.append(f"{n_ok} of {len(records)} cases solved")
    return "\n".join(lines)


def _to_json(records: Sequence[dict[str, Any]], single: bool) -> str:
    clean = [{k: _json_value(v) for k, v in r.items()} for r in records]
    payload: Any = clean[0] if single else clean
    return json.dumps(payload, indent=2, allow_nan=False) + "\n"


def _profiles_csv(sol: Any) -> str:
    """The profiles of a single solve as CSV text (SI units).

    Reads `sol.profiles` (a mapping, or an object with attributes) if present, else
    attributes of `sol` itself, for the names in `PROFILE_KEYS`.
    """
    source = getattr(sol, "profiles", None)
    if source is None:
        source = sol
    columns = {}
    for key in PROFILE_KEYS:
        value = source[key] if isinstance(source, dict) else getattr(source, key)
        columns[key] = np.asarray(value, dtype=np.float64).reshape(-1)
    lengths = {len(v) for v in columns.values()}
    if len(lengths) != 1:
        raise RuntimeError(
            f"profiles of unequal length: { {k: len(v) for k, v in columns.items()} }"
        )
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(PROFILE_KEYS)
    for row in zip(*columns.values(), strict=True):
        writer.writerow([repr(float(x)) if math.isfinite(x) else "" for x in row])
    return buffer.getvalue()


# --------------------------------------------------------------------------- solve


def add_solve_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `solve` subcommand.

    **Arguments:**

    - `subparsers`: the action returned by `ArgumentParser.add_subparsers`.

    **Returns:**

    The `solve` subparser.
    """
    p = subparsers.add_parser(
        "solve",
        help="solve the indentation problem for one case or a CSV of cases",
        description=(
            "Solve the indentation of a neo-Hookean membrane on an incompressible "
            "liquid by a flat punch. SI units throughout. With no options, solves the "
            "paper's case (E = 1 MPa, h0 = 1 mm, depth = 6 mm, a = 5.5 mm, "
            "Re = 50 mm, water, g = 9.81 m/s^2, stick contact). Exit code: 0 when "
            "every case solved, 1 when some case failed to solve (all are still "
            "printed), 2 on bad input."
        ),
        allow_abbrev=False,
    )
    single = p.add_argument_group("single case (defaults: the paper's case)")
    help_for = {
        "E": "Young's modulus, Pa",
        "h0": "membrane thickness, m",
        "depth": "indentation depth, m",
        "a": "punch radius, m",
        "Re": "membrane (clamp) radius, m",
        "rho": "liquid density, kg/m^3 (0 switches gravity off)",
        "g": "gravitational acceleration, m/s^2",
        "prestretch": "equibiaxial pre-stretch of the membrane before clamping, dimensionless, 1-3 (1: none)",
    }
    for key in NUMERIC_PARAMETERS:
        single.add_argument(
            f"--{key}",
            type=float,
            default=None,
            metavar=key.upper(),
            help=f"{help_for[key]} (default {DEFAULTS[key]:g})",
        )
    single.add_argument(
        "--contact",
        choices=CONTACT_LAWS,
        default=None,
        help=f"contact law at the punch edge (default {DEFAULTS['contact']})",
    )
    single.add_argument(
        "--profiles-out",
        metavar="FILE.csv",
        default=None,
        help="write the profiles R, r, z, lam_s, lam_phi, T_s, T_phi, wrinkle (SI) to a CSV",
    )
    p.add_argument(
        "--wrinkling",
        choices=WRINKLING_LAWS,
        default="taut",
        help="taut: the membrane law as it is (compressive hoop tension allowed, flagged "
        "'wrinkled'); relaxed: tension-field membrane, wrinkled with no hoop tension where "
        "it would be compressive (default taut)",
    )
    p.add_argument(
        "--cases",
        metavar="FILE.csv",
        default=None,
        help="CSV of cases, header any of E,h0,depth,contact,a,Re,rho,g,prestretch (missing "
        "columns take the defaults); solved as batches, reported in row order",
    )
    p.add_argument("--json", action="store_true", help="print JSON instead of a summary")
    p.add_argument(
        "--out",
        metavar="FILE.json",
        default=None,
        help="also write the JSON result to this file (atomically)",
    )
    p.set_defaults(handler=run_solve)
    return p


def run_solve(args: argparse.Namespace) -> int:
    """Run `membrane-jax solve`.

    **Arguments:**

    - `args`: the parsed options of the `solve` subcommand.

    **Returns:**

    The exit code: 0 when every case solved, 1 when some case did not.

    **Raises:**

    `InputError` on bad input (reported by `main` with exit code 2).
    """
    given = [k for k in (*NUMERIC_PARAMETERS, "contact") if getattr(args, k) is not None]
    if args.cases is not None:
        if given or args.profiles_out is not None:
            options = ", ".join(f"--{k}" for k in given) or "--profiles-out"
            raise InputError(
                f"--cases cannot be combined with {options}; put those values in the CSV as columns"
            )
        try:
            cases = read_cases_csv(args.cases)
        except ValueError as e:
            raise InputError(str(e)) from None
        single = False
    else:
        values = {k: (getattr(args, k) if k in given else DEFAULTS[k]) for k in INPUT_KEYS}
        try:
            checked = check_parameters(**values)
        except ValueError as e:
            raise InputError(str(e)) from None
        case = {k: float(checked[k]) for k in NUMERIC_PARAMETERS}
        case["contact"] = checked["contact"]
        cases = [{k: case[k] for k in INPUT_KEYS}]
        single = True

    for option, target in (("--out", args.out), ("--profiles-out", args.profiles_out)):
        if target is not None:
            _check_writable_target(option, target)

    records, sol = _solve_cases(cases, profiles=args.profiles_out is not None, wrinkling=args.wrinkling)

    text = _to_json(records, single) if (args.json or args.out) else ""
    outputs = []
    if args.out is not None:
        outputs.append(("--out", args.out, text))
    if args.profiles_out is not None:
        outputs.append(("--profiles-out", args.profiles_out, _profiles_csv(sol)))
    for option, target, content in outputs:
        try:
            write_text_atomic(target, content)
        except OSError as e:
            raise InputError(f"{option} {target}: cannot write ({e})") from None

    if args.json:
        sys.stdout.write(text)
    elif single:
        print(_format_single(records[0]))
    else:
        print(_format_table(records))
    return 0 if all(r["success"] for r in records) else 1


# --------------------------------------------------------------------------- main


def build_parser() -> argparse.ArgumentParser:
    """Build the `membrane-jax` argument parser with every subcommand.

    The subparsers action is kept as the parser's `subparsers` attribute, so further
    subcommands can be added to a built parser too.

    **Returns:**

    The top-level parser.
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Indentation of a neo-Hookean membrane on an incompressible "
        "liquid (JAX solver). SI units throughout.",
        allow_abbrev=False,
    )
    try:
        from importlib.metadata import PackageNotFoundError, version

        parser.add_argument(
            "--version", action="version", version=f"%(prog)s {version('membrane_jax')}"
        )
    except PackageNotFoundError:
        pass
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    parser.subparsers = subparsers  # type: ignore[attr-defined]
    add_solve_command(subparsers)
    for spec in _EXTRA_COMMANDS:
        module_name, _, function_name = spec.partition(":")
        module = importlib.import_module(module_name)
        getattr(module, function_name)(subparsers)
    return parser


def _show_warning(
    message: Warning | str,
    category: type[Warning],
    filename: str,
    lineno: int,
    file: Any = None,
    line: str | None = None,
) -> None:
    print(f"{PROG}: warning: {message}", file=sys.stderr)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `membrane-jax` console script.

    A subcommand handler returns its exit code and raises `InputError` for bad input,
    which is printed on stderr (no traceback) with exit code 2.

    **Arguments:**

    - `argv`: the arguments without the program name; `None` reads `sys.argv[1:]`.

    **Returns:**

    The exit code: 0 success, 1 some case failed to solve, 2 bad input.
    """
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as e:
        return e.code if isinstance(e.code, int) else (0 if e.code is None else 2)
    handler = getattr(args, "handler", None)
    if handler is None:
        parser.print_help()
        return 0
    with warnings.catch_warnings():
        warnings.simplefilter("always", UserWarning)
        warnings.showwarning = _show_warning
        try:
            return int(handler(args))
        except InputError as e:
            print(f"{PROG} {args.command}: error: {e}", file=sys.stderr)
            return 2


def entry() -> None:
    """The `membrane-jax` console script: `main`, then a prompt exit with its code.

    At exit JAX frees every compiled program and cache (its `atexit` clean-up): 0.6 s of
    a 3.5 s warm `membrane-jax solve` on 2 cores, spent on nothing a finished command
    needs. So once `main` has returned, pending device effects are awaited, logging and
    the output streams are flushed, and the process ends with `os._exit`. Everything
    the command writes (results, the compilation cache, exported programs) is written
    and closed before `main` returns. A `jax.distributed` process (`--distributed`)
    exits normally: it must tell its coordinator. An exception in `main` propagates as
    usual."""
    argv = sys.argv[1:]
    code = main(argv)
    if "--distributed" in argv:
        sys.exit(code)
    exit_promptly(code)


def exit_promptly(code: int) -> None:
    """End the process with `code` without JAX's exit clean-up (see `entry`)."""
    if "jax" in sys.modules:
        sys.modules["jax"].effects_barrier()
    logging.shutdown()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (`| head`): nothing more to say
            pass
    os._exit(code)


if __name__ == "__main__":
    entry()
