"""Fuzzing the CSV readers with malformed files (issue 6, item 4).

Readers: `membrane_jax._validate.read_cases_csv` (`membrane-jax solve --cases FILE.csv`,
raises `ValueError`) and `membrane_jax._fit_cli.read_curve_csv` (`membrane-jax fit
FILE.csv`, raises `InputError`).

The property: a reader either returns data that satisfy the documented constraints (all
numbers finite and in range, contact law known) or raises its documented error, whose
message names the file and, for a bad cell, the data row, the line and the column.
Never another exception, never silently wrong data.

Two kinds of generated files:

- *Structured* files come with an oracle: a table of good values (any column order and
  subset, padding, letter case of contact names, quoting, CRLF, BOM, blank and
  whitespace-only lines, cells with embedded newlines) with mutations injected (bad
  cells: empty, non-numeric, NaN/inf, overflow to inf or underflow to 0, negative or
  zero, `1_000`, decimal commas, unknown contact names, `a >= Re`, `depth > Re`; ragged
  rows; duplicate, unknown, empty, wrongly cased or missing header names; no header;
  semicolon separators; trailing commas). The oracle knows the outcome: the exact
  values, or the error with its row, line and column.
- *Unstructured* files: arbitrary bytes, and text drawn from a CSV-ish alphabet (after
  a valid header or not). Their successes are checked against an independent parse
  with the `csv` module.

Counts (hypothesis `max_examples`, i.e. generated files per property per run):

| test | files |
|---|---|
| test_cases_reader_structured | 200 |
| test_cases_reader_csvish_text | 200 |
| test_cases_reader_random_bytes | 200 |
| test_curve_reader_structured (also through `check_data`) | 200 |
| test_curve_reader_csvish_text | 200 |
| test_curve_reader_random_bytes | 200 |
| test_solve_cli_fuzzed_cases (in-process CLI, fake solver) | 25 |
| test_fit_cli_fuzzed_curves (in-process CLI, fake fit) | 25 |
| test_hand_picked_cases_files (reader and CLI) | 30 |
| test_hand_picked_curve_files (reader and CLI) | 30 |

That is 1250 generated files plus 60 hand-picked ones per run. The CLI runs use fakes
for the solver and the fit (no JAX compilation): they check exit code 2 with a message
and no traceback on bad input, and that an existing output file (`--out`, `--plot`) is
left byte for byte as it was and no temporary file is left behind.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import io
import json
import math
import shutil
import tempfile
import warnings
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import membrane_jax
import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from membrane_jax import _cli
from membrane_jax._cli import InputError
from membrane_jax._fit_cli import read_curve_csv
from membrane_jax._validate import (
    CONTACT_LAWS,
    CSV_COLUMNS,
    DEFAULTS,
    NUMERIC_PARAMETERS,
    read_cases_csv,
)

READER_EXAMPLES = 200
CLI_EXAMPLES = 25

READER_SETTINGS = settings(
    max_examples=READER_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
CLI_SETTINGS = settings(
    max_examples=CLI_EXAMPLES,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)

# Made by the first test that writes a file (not at import: every pytest-xdist worker
# imports this module, and only the one that runs it removes the directory).
_DIR: list[str] = []
_COUNTER = [0]


@pytest.fixture(scope="module", autouse=True)
def _remove_fuzz_files():
    yield
    for directory in _DIR:
        shutil.rmtree(directory, ignore_errors=True)
    _DIR.clear()


def write_file(data: bytes | str, name: str = "fuzz.csv") -> Path:
    """A fresh file in its own directory (so that leftover temporary files show)."""
    if not _DIR:
        _DIR.append(tempfile.mkdtemp(prefix="membrane_jax_fuzz_"))
    _COUNTER[0] += 1
    directory = Path(_DIR[0]) / f"f{_COUNTER[0]}"
    directory.mkdir()
    path = directory / name
    path.write_bytes(data.encode("utf-8") if isinstance(data, str) else data)
    return path


def quietly(function, *args, **kwargs):
    """Call `function`, swallowing (and returning) the warnings it emits."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = function(*args, **kwargs)
    return out, caught


# --------------------------------------------------------------------------- tokens

# Cells that are not a finite number, whatever the column ("parse" errors).
PARSE_BAD = [
    "",
    " ",
    "abc",
    "nan",
    "NaN",
    "-nan",
    "inf",
    "-Infinity",
    "1e999",
    "-1e999",
    "1e6e3",
    "--1",
    "1.2.3",
    "0x10",
    "1_000",
    "0_5",
    "0,5",
    "6 mm",
    "1e6 Pa",
    "1\n2",
    'x"y',
    "\ufeff1",
    "\x00",
    "e",
    ".",
    "+",
    "1e",
    "\u00bd",
    "\u221e",
    "1e6;2e6",
    "None",
    "true",
]
CONTACT_BAD = ["sticky", "", " ", "stick slip", "1e6", "glue", "st\u00edck", "st ick", "none"]
# Numbers out of the column's own range (parameter-wise checks).
RANGE_BAD = {
    "E": ["-1", "0", "-0", "-1e-300", "-1e308", "1e-400"],
    "h0": ["-1", "0", "-0", "-1e-3", "1e-400"],
    "depth": ["-1", "0", "-0.0", "-6e-3", "1e-400"],
    "a": ["-1", "0", "-5.5e-3"],
    "Re": ["-1", "0", "-0.05"],
    "rho": ["-1", "-1e-300", "-1000"],
    "g": ["-1", "-9.81"],
    "prestretch": ["0", "0.999", "-1", "3.0000001", "1e9"],
}
# Numbers in their own range that break a < Re or depth <= Re (Re is at most 0.5 here).
CROSS_BAD = {"a": ["1", "0.5", "0.75"], "depth": ["1", "0.6", "6"]}

NUMBER_FORMATS = ["repr", ".17g", ".17e", ".17E", "+repr"]
PADDING = ["", "", "", " ", "  ", "\t", "\n"]


@dataclasses.dataclass
class Cell:
    text: str  # what the reader sees in the cell (after csv unquoting)
    value: Any = None  # the value it must return for a good cell
    bad: str | None = None  # None (good), "parse", "range", "cross" or "zero"


@dataclasses.dataclass
class Record:
    cells: list[Cell]
    kind: str  # "header", "data" or "blank"


@dataclasses.dataclass
class Outcome:
    ok: bool
    value: Any = None  # the expected return value
    fragments: tuple[str, ...] = ()  # all must appear in the error message


@dataclasses.dataclass
class Spec:
    text: str
    bom: bool
    outcome: Outcome
    note: str
    extra: dict[str, Any] = dataclasses.field(default_factory=dict)

    def data(self) -> bytes:
        return ("\ufeff" if self.bom else "").encode() + self.text.encode("utf-8")


def fmt_number(draw, value: float) -> Cell:
    style = draw(st.sampled_from(NUMBER_FORMATS))
    if style == "repr":
        text = repr(value)
    elif style == "+repr":
        text = repr(value) if math.copysign(1.0, value) < 0 else "+" + repr(value)
    else:
        text = format(value, style)
    text = draw(st.sampled_from(PADDING)) + text + draw(st.sampled_from(PADDING))
    return Cell(text, value)


def fmt_contact(draw, law: str) -> Cell:
    flips = draw(st.lists(st.booleans(), min_size=len(law), max_size=len(law)))
    text = "".join(c.upper() if f else c for c, f in zip(law, flips, strict=True))
    text = draw(st.sampled_from(["", " "])) + text + draw(st.sampled_from(["", " ", "\t"]))
    return Cell(text, law)


def blank_record(draw, width: int) -> Record:
    n = draw(st.integers(1, max(1, width + 1)))
    cells = [Cell(draw(st.sampled_from(["", " ", "\t", "  "]))) for _ in range(n)]
    return Record(cells, "blank")


def render(draw, records: list[Record], delimiter: str = ",") -> tuple[str, list[int]]:
    """CSV text of `records` and the file line on which each record ends."""
    buffer = io.StringIO()
    terminator = draw(st.sampled_from(["\n", "\r\n"]))
    quoting = draw(st.sampled_from([csv.QUOTE_MINIMAL, csv.QUOTE_MINIMAL, csv.QUOTE_ALL]))
    writer = csv.writer(buffer, lineterminator=terminator, quoting=quoting, delimiter=delimiter)
    ends, line = [], 0
    for record in records:
        writer.writerow([c.text for c in record.cells])
        line += 1 + sum(c.text.count("\n") for c in record.cells)
        ends.append(line)
    text = buffer.getvalue()
    if records and draw(st.integers(0, 4)) == 4:
        text = text[: -len(terminator)]  # no newline at the end of the file
    return text, ends


def nonblank(record: Record) -> bool:
    return any(c.text.strip() for c in record.cells)


def with_blank_lines(draw, records: list[Record], width: int) -> list[Record]:
    out = []
    for record in records:
        while draw(st.integers(0, 7)) == 7:
            out.append(blank_record(draw, width))
        out.append(record)
    while draw(st.integers(0, 3)) == 3:
        out.append(blank_record(draw, width))
    return out


def outcome_event(outcome: Outcome) -> None:
    """Label the example for `--hypothesis-show-statistics` (what the oracle expects)."""
    if outcome.ok:
        event("accepted")
    else:
        text = outcome.fragments[0] if outcome.fragments else "error"
        if "column '" in text:
            event("refused: bad cell")
        elif ": expected" in text:
            event("refused: ragged row")
        else:
            event("refused: " + text.split(": ")[-1])


# --------------------------------------------------------------------------- cases files


def good_case(draw, columns: list[str]) -> dict[str, Cell]:
    Re = draw(st.floats(0.01, 0.5)) if "Re" in columns else DEFAULTS["Re"]
    values: dict[str, Any] = {
        "E": draw(st.one_of(st.floats(1e3, 1e9), st.sampled_from([1e308, 5e-324, 100.0, 1e11]))),
        "h0": draw(st.one_of(st.floats(1e-5, 1e-2), st.sampled_from([1e300, 5e-324]))),
        "depth": draw(st.floats(1e-5, Re)),
        "a": draw(st.floats(1e-4, 0.9 * Re)),
        "Re": Re,
        "rho": draw(st.one_of(st.floats(0.0, 1e4), st.just(0.0))),
        "g": draw(st.one_of(st.floats(0.0, 20.0), st.just(0.0))),
        "prestretch": draw(st.one_of(st.floats(1.0, 3.0), st.just(1.0))),
    }
    cells = {}
    for c in columns:
        if c == "contact":
            cells[c] = fmt_contact(draw, draw(st.sampled_from(CONTACT_LAWS)))
        else:
            cells[c] = fmt_number(draw, values[c])
    return cells


def bad_case_cell(draw, column: str) -> Cell:
    if column == "contact":
        return Cell(draw(st.sampled_from(CONTACT_BAD)), bad="parse")
    kinds = ["parse", "range"] + (["cross"] if column in CROSS_BAD else [])
    kind = draw(st.sampled_from(kinds))
    table = {"parse": PARSE_BAD, "range": RANGE_BAD[column], "cross": CROSS_BAD.get(column)}
    return Cell(draw(st.sampled_from(table[kind])), bad=kind)


def expected_case_error(columns: list[str], cells: list[Cell]) -> str:
    """The column the reader must name for a row with bad cells (its check order)."""
    for column, cell in zip(columns, cells, strict=True):
        if cell.bad == "parse":
            return column
    for column in NUMERIC_PARAMETERS:
        if column in columns and cells[columns.index(column)].bad == "range":
            return column
    for column in ("a", "depth"):
        if column in columns and cells[columns.index(column)].bad == "cross":
            return column
    raise AssertionError("no bad cell")


def cases_outcome(records: list[Record], ends: list[int]) -> Outcome:
    """What `read_cases_csv` must do with these records (the specification)."""
    lines = [(r, end) for r, end in zip(records, ends, strict=True) if nonblank(r)]
    if not lines:
        return Outcome(False, fragments=("empty file",))
    (header, header_line), data = lines[0], lines[1:]
    names = [c.text.strip() for c in header.cells]
    where = f"line {header_line}: "
    if "" in names:
        return Outcome(False, fragments=(where + "empty column name",))
    if any(n not in CSV_COLUMNS for n in names):
        return Outcome(False, fragments=(where + "unknown column",))
    if len(set(names)) < len(names):
        return Outcome(False, fragments=(where + "duplicate column",))
    rows = []
    for k, (record, line) in enumerate(data, start=1):
        where = f"row {k} (line {line})"
        if len(record.cells) != len(names):
            return Outcome(False, fragments=(where + ": expected",))
        if any(c.bad for c in record.cells):
            column = expected_case_error(names, record.cells)
            return Outcome(False, fragments=(f"{where}, column {column!r}: ",))
        row = dict(DEFAULTS)
        row.update({n: c.value for n, c in zip(names, record.cells, strict=True)})
        rows.append(row)
    if not rows:
        return Outcome(False, fragments=("no data rows",))
    return Outcome(True, value=rows)


HEADER_MUTATIONS = [None] * 8 + ["dup", "unknown", "empty", "missing", "semicolon", "case"]
UNKNOWN_CASE_COLUMNS = ["depht", "E (Pa)", "mu", "x", "force", "\ufeffE", "E;depth", "1e6"]


@st.composite
def cases_files(draw) -> Spec:
    columns = draw(st.lists(st.sampled_from(CSV_COLUMNS), min_size=1, max_size=8, unique=True))
    header = [Cell(draw(st.sampled_from(["", " "])) + c + draw(st.sampled_from(["", " "])))
              for c in columns]
    mutation = draw(st.sampled_from(HEADER_MUTATIONS))
    if mutation == "semicolon" and len(columns) < 2:
        mutation = None
    if mutation == "dup":
        header.insert(draw(st.integers(0, len(header))), Cell(draw(st.sampled_from(columns))))
    elif mutation == "unknown":
        name = draw(st.sampled_from(UNKNOWN_CASE_COLUMNS))
        # A U+FEFF that opens the file is a byte-order mark (stripped), not part of a
        # column name: "\ufeffE" is unknown only after the first column.
        first = 1 if name.startswith("\ufeff") else 0
        header.insert(draw(st.integers(first, len(header))), Cell(name))
    elif mutation == "empty":
        header.insert(draw(st.sampled_from([len(header), 0])), Cell(""))
    elif mutation == "case":
        j = draw(st.integers(0, len(header) - 1))
        header[j] = Cell(header[j].text.swapcase())
    records = [] if mutation == "missing" else [Record(header, "header")]

    for _ in range(draw(st.sampled_from([1, 2, 3, 4, 5, 0]))):
        cells = good_case(draw, columns)
        row = [cells[c] for c in columns]
        event = draw(st.sampled_from(["good"] * 7 + ["bad", "bad", "ragged"]))
        if event == "bad":  # one or two bad cells
            for _ in range(draw(st.integers(1, 2))):
                j = draw(st.integers(0, len(columns) - 1))
                row[j] = bad_case_cell(draw, columns[j])
        elif event == "ragged":  # ragged row
            if len(row) >= 2 and draw(st.booleans()):
                row = row[:-1]
            else:
                row = row + [Cell(draw(st.sampled_from(["1", "", "stick"])))]
        records.append(Record(row, "data"))
    records = with_blank_lines(draw, records, len(columns))
    text, ends = render(draw, records, ";" if mutation == "semicolon" else ",")
    if mutation == "semicolon":
        # The whole header becomes one (unknown) name, whatever else the file holds.
        outcome = Outcome(False, fragments=("semicolon-separated",))
    else:
        outcome = cases_outcome(records, ends)
    return Spec(text, draw(st.booleans()), outcome, f"columns {columns}, header {mutation}")


def check_cases_rows(rows: Any) -> None:
    """The documented constraints of `read_cases_csv`'s result."""
    assert isinstance(rows, list) and rows
    for row in rows:
        assert list(row) == list(CSV_COLUMNS)
        assert row["contact"] in CONTACT_LAWS
        for name in NUMERIC_PARAMETERS:
            x = row[name]
            assert type(x) is float and math.isfinite(x), (name, x)
        for name in ("E", "h0", "depth", "a", "Re"):
            assert row[name] > 0, (name, row[name])
        assert row["rho"] >= 0 and row["g"] >= 0
        assert row["a"] < row["Re"] and row["depth"] <= row["Re"]


def read_cases(path: Path) -> tuple[Any, Exception | None]:
    try:
        rows, caught = quietly(read_cases_csv, path)
    except ValueError as e:
        assert not isinstance(e, UnicodeDecodeError), "raw UnicodeDecodeError escaped"
        assert str(path) in str(e), str(e)
        return None, e
    for w in caught:
        assert issubclass(w.category, UserWarning)
        assert f"{path} row " in str(w.message), str(w.message)
    check_cases_rows(rows)
    return rows, None


@READER_SETTINGS
@given(spec=cases_files())
def test_cases_reader_structured(spec):
    outcome_event(spec.outcome)
    path = write_file(spec.data())
    rows, error = read_cases(path)
    if spec.outcome.ok:
        assert error is None, f"{spec.note}: {error}\n{spec.text!r}"
        assert rows == spec.outcome.value, spec.note
    else:
        assert error is not None, f"{spec.note}: accepted {rows}\n{spec.text!r}"
        for fragment in spec.outcome.fragments:
            assert fragment in str(error), f"{fragment!r} not in {str(error)!r}\n{spec.text!r}"


def independent_records(data: bytes) -> list[list[str]] | None:
    """The non-blank records of a file by the csv module alone (None: unreadable)."""
    try:
        text = data.decode("utf-8-sig")
        records = list(csv.reader(io.StringIO(text, newline="")))
    except (UnicodeDecodeError, csv.Error):
        return None
    return [r for r in records if any(c.strip() for c in r)]


def check_cases_against_csv(data: bytes, rows: list[dict[str, Any]]) -> None:
    records = independent_records(data)
    assert records is not None
    header = [c.strip() for c in records[0]]
    assert len(rows) == len(records) - 1
    for row, record in zip(rows, records[1:], strict=True):
        for name, cell in zip(header, record, strict=True):
            if name == "contact":
                assert row[name] == cell.strip().lower()
            else:
                assert row[name] == float(cell)
        for name in set(CSV_COLUMNS) - set(header):
            assert row[name] == DEFAULTS[name]


CSVISH = list(",;\n\r\t \"'.-+_eE0123456789naifNAIFxyz\ufeff") + ["stick", "slip", "rounded"]


@st.composite
def csvish_text(draw, headers: list[str]) -> bytes:
    body = "".join(draw(st.lists(st.sampled_from(CSVISH), max_size=80)))
    if draw(st.booleans()):
        body = draw(st.sampled_from(headers)) + "\n" + body
    return body.encode("utf-8")


CASES_HEADERS = ["E", "depth", "E,depth", "contact,E", "E,h0,depth,contact,a,Re,rho,g", "rho,g"]


@READER_SETTINGS
@given(data=csvish_text(CASES_HEADERS))
def test_cases_reader_csvish_text(data):
    rows, _ = read_cases(write_file(data))
    if rows is not None:
        check_cases_against_csv(data, rows)


@READER_SETTINGS
@given(
    data=st.one_of(
        st.binary(max_size=200),
        st.builds(lambda h, b: h + b, st.sampled_from([b"E\n", b"E,depth\n", b"\xef\xbb\xbfE\n"]),
                  st.binary(max_size=100)),
    )
)
def test_cases_reader_random_bytes(data):
    rows, _ = read_cases(write_file(data))
    if rows is not None:
        check_cases_against_csv(data, rows)


# --------------------------------------------------------------------------- curve files

CURVE_RANGE_BAD = {
    "depth": [("-1", "range"), ("-1e-3", "range"), ("0", "zero"), ("0.0", "zero"),
              ("-0", "zero"), ("1e-400", "zero")],
    "force": [],
    "sigma": [("0", "range"), ("-1", "range"), ("-0", "range"), ("1e-400", "range"),
              ("-1e-3", "range")],
}
UNKNOWN_CURVE_COLUMNS = ["time", "Force/N", "d", "depth m", "E", "depth;force"]
CURVE_MUTATIONS = [None] * 8 + ["dup", "unknown", "empty", "missing", "semicolon", "drop"]


def good_curve_cell(draw, column: str, allow_zero: bool) -> Cell:
    if column == "depth":
        choices = [st.floats(1e-5, 0.05)] + ([st.just(0.0)] if allow_zero else [])
        return fmt_number(draw, draw(st.one_of(*choices)))
    if column == "force":
        return fmt_number(draw, draw(st.one_of(st.floats(-1e3, 1e3),
                                               st.sampled_from([1e300, -1e300, 5e-324]))))
    return fmt_number(draw, draw(st.one_of(st.floats(1e-6, 10.0),
                                           st.sampled_from([1e300, 5e-324]))))


def bad_curve_cell(draw, column: str) -> Cell:
    options = [(t, "parse") for t in PARSE_BAD] + CURVE_RANGE_BAD[column]
    text, kind = draw(st.sampled_from(options))
    return Cell(text, bad=kind)


def curve_outcome(records: list[Record], ends: list[int], allow_zero: bool) -> Outcome:
    """What `read_curve_csv` must do with these records (the specification)."""
    lines = [(r, end) for r, end in zip(records, ends, strict=True) if nonblank(r)]
    if not lines:
        return Outcome(False, fragments=("empty file",))
    (header, header_line), data = lines[0], lines[1:]
    names = [c.text.strip().lower() for c in header.cells]
    where = f"line {header_line}: "
    if "" in names:
        return Outcome(False, fragments=(where + "empty column name",))
    if any(n not in ("depth", "force", "sigma") for n in names):
        return Outcome(False, fragments=(where + "unknown column",))
    if len(set(names)) < len(names):
        return Outcome(False, fragments=(where + "duplicate column",))
    for need in ("depth", "force"):
        if need not in names:
            return Outcome(False, fragments=(where + f"no '{need}' column",))
    cols: dict[str, list[float]] = {n: [] for n in names}
    k = 0
    for k, (record, line) in enumerate(data, start=1):
        where = f"row {k} (line {line})"
        if len(record.cells) != len(names):
            return Outcome(False, fragments=(where + ": expected",))
        for name, cell in zip(names, record.cells, strict=True):
            if cell.bad == "zero" and allow_zero:
                cols[name].append(0.0)
            elif cell.bad:
                return Outcome(False, fragments=(f"{where}, column {name!r}: ",))
            else:
                cols[name].append(cell.value)
    if k == 0:
        return Outcome(False, fragments=("no data rows",))
    return Outcome(True, value=cols)


@st.composite
def curve_files(draw) -> Spec:
    columns = draw(st.permutations(["depth", "force"]))
    if draw(st.booleans()):
        columns.insert(draw(st.integers(0, 2)), "sigma")
    allow_zero = draw(st.booleans())

    def name(c: str) -> Cell:
        cased = draw(st.sampled_from([c, c.upper(), c.title()]))
        return Cell(draw(st.sampled_from(["", " "])) + cased + draw(st.sampled_from(["", " "])))

    header = [name(c) for c in columns]
    mutation = draw(st.sampled_from(CURVE_MUTATIONS))
    if mutation == "dup":
        header.insert(draw(st.integers(0, len(header))), name(draw(st.sampled_from(columns))))
    elif mutation == "unknown":
        header.insert(
            draw(st.integers(0, len(header))), Cell(draw(st.sampled_from(UNKNOWN_CURVE_COLUMNS)))
        )
    elif mutation == "empty":
        header.insert(draw(st.sampled_from([len(header), 0])), Cell(""))
    drop = None
    if mutation == "drop":
        drop = columns.index(draw(st.sampled_from(["depth", "force"])))
        del header[drop]
    records = [] if mutation == "missing" else [Record(header, "header")]

    for _ in range(draw(st.sampled_from([1, 2, 3, 4, 5, 6, 0]))):
        row = [good_curve_cell(draw, c, allow_zero) for c in columns]
        event = draw(st.sampled_from(["good"] * 7 + ["bad", "bad", "ragged"]))
        if event == "bad":
            for _ in range(draw(st.integers(1, 2))):
                j = draw(st.integers(0, len(columns) - 1))
                row[j] = bad_curve_cell(draw, columns[j])
        elif event == "ragged":
            if draw(st.booleans()):
                row = row[:-1]
            else:
                row = row + [Cell(draw(st.sampled_from(["1", "", "0.1"])))]
        if drop is not None:
            del row[min(drop, len(row) - 1)]
        records.append(Record(row, "data"))
    records = with_blank_lines(draw, records, len(columns))
    text, ends = render(draw, records, ";" if mutation == "semicolon" else ",")
    if mutation == "semicolon":
        outcome = Outcome(False, fragments=("semicolon-separated",))
    else:
        outcome = curve_outcome(records, ends, allow_zero)
    spec = Spec(text, draw(st.booleans()), outcome, f"columns {columns}, header {mutation}")
    spec.extra["allow_zero"] = allow_zero
    return spec


def check_curve(result: Any, allow_zero: bool) -> None:
    """The documented constraints of `read_curve_csv`'s result."""
    depth, force, sigma = result
    for x in (depth, force) + (() if sigma is None else (sigma,)):
        assert isinstance(x, np.ndarray) and x.dtype == np.float64 and x.ndim == 1
        assert x.size == depth.size >= 1
        assert np.all(np.isfinite(x))
    assert np.all(depth >= 0) if allow_zero else np.all(depth > 0)
    assert sigma is None or np.all(sigma > 0)


def read_curve(path: Path, allow_zero: bool) -> tuple[Any, Exception | None]:
    try:
        result, _ = quietly(read_curve_csv, path, allow_zero_depth=allow_zero)
    except InputError as e:
        assert str(path) in str(e), str(e)
        return None, e
    check_curve(result, allow_zero)
    return result, None


def check_data_property(result: Any, allow_zero: bool) -> None:
    """`check_data` on a read curve: a ValueError, or weights that a fit can use."""
    from membrane_jax._fit import check_data

    depth, force, sigma = result
    p = 2 if allow_zero else 1
    try:
        (d, F, w), _ = quietly(check_data, depth, force, sigma, n_params=p,
                               allow_zero_depth=allow_zero)
    except ValueError as e:
        assert str(e)
        return
    assert np.array_equal(d, depth) and np.array_equal(F, force)
    assert np.all(np.isfinite(w)) and np.all(w > 0)
    assert np.unique(d).size >= p and np.count_nonzero(F > 0) * 2 >= F.size
    assert math.isfinite(float(np.sum(w * F**2)))


@READER_SETTINGS
@given(spec=curve_files())
def test_curve_reader_structured(spec):
    outcome_event(spec.outcome)
    allow_zero = spec.extra["allow_zero"]
    path = write_file(spec.data())
    result, error = read_curve(path, allow_zero)
    if spec.outcome.ok:
        assert error is None, f"{spec.note}: {error}\n{spec.text!r}"
        depth, force, sigma = result
        expected = spec.outcome.value
        assert depth.tolist() == expected["depth"] and force.tolist() == expected["force"]
        assert (sigma is None) == ("sigma" not in expected)
        assert sigma is None or sigma.tolist() == expected["sigma"]
        check_data_property(result, allow_zero)
    else:
        assert error is not None, f"{spec.note}: accepted {result}\n{spec.text!r}"
        for fragment in spec.outcome.fragments:
            assert fragment in str(error), f"{fragment!r} not in {str(error)!r}\n{spec.text!r}"


def check_curve_against_csv(data: bytes, result: Any) -> None:
    records = independent_records(data)
    assert records is not None
    header = [c.strip().lower() for c in records[0]]
    assert result[0].size == len(records) - 1
    arrays = dict(zip(("depth", "force", "sigma"), result, strict=True))
    for name in header:
        assert arrays[name].tolist() == [float(r[header.index(name)]) for r in records[1:]]


CURVE_HEADERS = [
    "depth,force", "force,depth", "depth,force,sigma", "Depth, Force", "sigma,force,depth"
]


@READER_SETTINGS
@given(data=csvish_text(CURVE_HEADERS), allow_zero=st.booleans())
def test_curve_reader_csvish_text(data, allow_zero):
    result, _ = read_curve(write_file(data), allow_zero)
    if result is not None:
        check_curve_against_csv(data, result)
        check_data_property(result, allow_zero)


@READER_SETTINGS
@given(
    data=st.one_of(
        st.binary(max_size=200),
        st.builds(lambda h, b: h + b,
                  st.sampled_from([b"depth,force\n", b"\xef\xbb\xbfdepth,force,sigma\n"]),
                  st.binary(max_size=100)),
    ),
    allow_zero=st.booleans(),
)
def test_curve_reader_random_bytes(data, allow_zero):
    result, _ = read_curve(write_file(data), allow_zero)
    if result is not None:
        check_curve_against_csv(data, result)


# --------------------------------------------------------------------------- CLI


def fake_solve(*, E, h0, depth, contact, a, Re, rho, g, throw=True, **kwargs):
    """Stands in for `membrane_jax.solve` (no JAX): every case succeeds."""
    E, h0, depth, a, Re, rho, g = np.broadcast_arrays(
        *(np.asarray(x, dtype=np.float64) for x in (E, h0, depth, a, Re, rho, g))
    )
    force = 1.0 * depth
    ones = np.ones(E.shape)
    return SimpleNamespace(
        force=force, force_membrane=force, force_pressure=0 * force, pressure=ones,
        R0=a, edge_angle=ones, edge_tension=ones, min_hoop_tension=ones,
        wrinkled=ones < 0, success=ones > 0, message=np.full(E.shape, "converged"),
    )


class FakeFit:
    """Stands in for `_fit.fit`, `_fit.fit_stiffness` and `_fit.plot_fit` (no JAX)."""

    def __init__(self):
        self.calls = 0

    def fit(self, depth, force, *args, **kwargs):
        self.calls += 1
        result = SimpleNamespace(success=True, message="converged")
        result.to_dict = lambda: {"E": 1.0, "success": True, "n_points": int(np.size(depth))}
        result.summary = lambda: "fake fit"
        return result

    def plot_fit(self, results, path, title=None):
        _cli.write_bytes_atomic(path, b"new plot")


def run_main(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = _cli.main(argv)
    return code, out.getvalue(), err.getvalue()


def assert_clean_failure(code: int, out: str, err: str, command: str, target: Path) -> None:
    assert code == 2, (code, out, err)
    assert f"membrane-jax {command}: error: " in err
    assert "Traceback" not in err + out
    assert target.read_bytes() == b"precious"
    assert sorted(p.name for p in target.parent.iterdir()) == sorted(["fuzz.csv", target.name])


def solve_cli_case(data: bytes, expected_ok: bool | None) -> None:
    path = write_file(data)
    target = path.parent / "result.json"
    target.write_bytes(b"precious")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(membrane_jax, "solve", fake_solve, raising=False)
        code, out, err = run_main(["solve", "--cases", str(path), "--out", str(target)])
    if code == 2:
        assert expected_ok is not True, err
        assert_clean_failure(code, out, err, "solve", target)
    else:
        assert expected_ok is not False, f"bad file accepted (exit {code})"
        assert code == 0 and "Traceback" not in err
        records = json.loads(target.read_text())
        assert isinstance(records, list) and records


def fit_cli_case(data: bytes, offset: bool, expected_ok: bool | None) -> None:
    from membrane_jax import _fit

    path = write_file(data)
    target = path.parent / "fit.png"
    target.write_bytes(b"precious")
    fake = FakeFit()
    argv = ["fit", str(path), "--h0", "1e-3", "--plot", str(target)] + (["--offset"] * offset)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(_fit, "fit", fake.fit)
        mp.setattr(_fit, "fit_stiffness", fake.fit)
        mp.setattr(_fit, "plot_fit", fake.plot_fit)
        code, out, err = run_main(argv)
    if code == 2:
        assert expected_ok is not True, err
        assert fake.calls == 0
        assert_clean_failure(code, out, err, "fit", target)
    else:
        assert expected_ok is not False, f"bad file accepted (exit {code})"
        assert code == 0 and fake.calls == 1 and "Traceback" not in err
        assert target.read_bytes() == b"new plot"


@CLI_SETTINGS
@given(
    case=st.one_of(
        cases_files().map(lambda spec: (spec.data(), spec.outcome.ok)),
        st.binary(max_size=120).map(lambda data: (data, None)),
    )
)
def test_solve_cli_fuzzed_cases(case):
    solve_cli_case(*case)


def loading_branch(columns: dict[str, list[float]]) -> dict[str, list[float]]:
    """The rows the CLI fits: up to the first maximum depth if a smaller depth follows."""
    depth = columns["depth"]
    top = depth.index(max(depth))
    if not any(d < depth[top] for d in depth[top + 1:]):
        return columns
    return {name: values[: top + 1] for name, values in columns.items()}


@CLI_SETTINGS
@given(spec=curve_files())
def test_fit_cli_fuzzed_curves(spec):
    from membrane_jax._fit import check_data

    allow_zero = spec.extra["allow_zero"]
    expected = spec.outcome.ok
    if expected:
        value = loading_branch(spec.outcome.value)
        try:
            quietly(check_data, value["depth"], value["force"], value.get("sigma"),
                    n_params=2 if allow_zero else 1, allow_zero_depth=allow_zero)
        except ValueError:
            expected = False
    fit_cli_case(spec.data(), allow_zero, expected)


# --------------------------------------------------------------------------- hand-picked

GOOD_CASES = "E,depth,contact\n1e6,6e-3,stick\n"
HAND_PICKED_CASES = [
    ("empty", b"", "empty file"),
    ("only blank lines", b"\n\r\n  \n,,\n", "empty file"),
    ("header only", b"E,depth\n", "no data rows"),
    ("header and blank lines", b"E,depth\n\n,\n \n", "no data rows"),
    ("random bytes", bytes(range(256)), "not a UTF-8 text file"),
    ("latin-1 text", "E\n1e6\ncontact\nstick\u00e9\n".encode("latin-1"), "not a UTF-8"),
    ("utf-16", "E\n1e6\n".encode("utf-16"), "not a UTF-8"),
    ("semicolons", b"E;depth\n1e6;6e-3\n", "semicolon-separated"),
    ("tabs", b"E\tdepth\n1e6\t6e-3\n", "tab-separated"),
    ("no header", b"1e6,6e-3\n2e6,6e-3\n", "is the header row missing?"),
    ("trailing comma header", b"E,depth,\n1e6,6e-3,\n", "empty column name"),
    ("trailing comma rows", b"E,depth\n1e6,6e-3,\n", "row 1 (line 2): expected 2 cells"),
    ("duplicate header", b"E,depth,E\n1e6,6e-3,1e6\n", "duplicate column(s) 'E'"),
    ("wrong case header", b"e,depth\n1e6,6e-3\n", "unknown column(s) 'e'"),
    ("unit in header", b"E [Pa],depth\n1e6,6e-3\n", "unknown column(s) 'E [Pa]'"),
    ("ragged short", b"E,depth\n1e6,6e-3\n1e6\n", "row 2 (line 3): expected 2 cells"),
    ("ragged long", b"E,depth\n1e6,6e-3,7\n", "row 1 (line 2): expected 2 cells"),
    ("non-numeric", b"E,depth\n1e6,abc\n", "row 1 (line 2), column 'depth'"),
    ("nan", b"E,depth\nnan,6e-3\n", "column 'E': 'nan' is not a finite number"),
    ("inf", b"E,depth\n1e6,inf\n", "column 'depth': 'inf' is not a finite number"),
    ("overflow", b"E\n1e400\n", "column 'E': '1e400' is not a finite number"),
    ("underflow to zero", b"E\n1e-400\n", "column 'E': E must be finite and > 0"),
    ("negative", b"E,h0\n1e6,-1e-3\n", "column 'h0': h0 must be finite and > 0"),
    ("zero depth", b"depth\n0\n", "column 'depth': depth must be finite and > 0"),
    ("decimal comma", b'E,depth\n1e6,"0,006"\n', "decimal comma"),
    ("digit separator", b"E\n1_000_000\n", "no '_' digit separators"),
    ("unknown contact", b"contact\nglued\n", "column 'contact': contact must be one of"),
    ("depth in mm", b"depth\n6\n", "column 'depth': depth must be <= Re"),
    ("a >= Re", b"a,Re\n0.05,0.05\n", "column 'a': a must be < Re"),
    ("huge field", b"E\n" + b"1" * 200_000 + b"\n", "malformed CSV"),
]


@pytest.mark.parametrize("name, data, fragment", HAND_PICKED_CASES,
                         ids=[c[0] for c in HAND_PICKED_CASES])
def test_hand_picked_cases_files(name, data, fragment):
    path = write_file(data)
    with pytest.raises(ValueError) as info:
        quietly(read_cases_csv, path)
    assert fragment in str(info.value) and str(path) in str(info.value)
    solve_cli_case(data, False)


HAND_PICKED_CURVES = [
    ("empty", b"", "empty file"),
    ("only blank lines", b"\n \n,,\n", "empty file"),
    ("header only", b"depth,force\n", "no data rows"),
    ("random bytes", bytes(range(256)), "not a UTF-8 text file"),
    ("utf-16", "depth,force\n0.001,0.1\n".encode("utf-16"), "not a UTF-8"),
    ("semicolons", b"depth;force\n0.001;0.1\n", "semicolon-separated"),
    ("no header", b"0.001,0.1\n0.002,0.2\n", "is the header row missing?"),
    ("trailing comma header", b"depth,force,\n0.001,0.1,\n", "empty column name"),
    ("trailing comma rows", b"depth,force\n0.001,0.1,\n", "row 1 (line 2): expected 2 cells"),
    ("duplicate force", b"depth,force,force\n0.001,0.1,0.2\n", "duplicate column(s) 'force'"),
    ("duplicate depth", b"Depth,depth,force\n0.001,0.001,0.1\n", "duplicate column(s) 'depth'"),
    ("no force", b"depth,sigma\n0.001,0.1\n", "no 'force' column"),
    ("no depth", b"force\n0.1\n", "no 'depth' column"),
    ("unknown unit", b"depth [in],force\n0.001,0.1\n", "column 'depth [in]': unknown depth unit"),
    ("ragged", b"depth,force\n0.001,0.1\n0.002\n", "row 2 (line 3): expected 2 cells"),
    ("blank lines shift lines", b"depth,force\n\n\n0.001,x\n", "row 1 (line 4), column 'force'"),
    ("nan force", b"depth,force\n0.001,nan\n", "column 'force': 'nan' is not a finite"),
    ("inf depth", b"depth,force\ninf,0.1\n", "column 'depth': 'inf' is not a finite"),
    ("overflow", b"depth,force\n0.001,1e999\n", "'1e999' is not a finite number"),
    ("negative depth", b"depth,force\n-0.001,0.1\n", "column 'depth': depth must be > 0"),
    ("zero depth", b"depth,force\n0,0.1\n0.001,0.2\n", "allowed only with --offset"),
    ("zero sigma", b"depth,force,sigma\n0.001,0.1,0\n", "column 'sigma': sigma must be > 0"),
    ("negative sigma", b"depth,force,sigma\n0.001,0.1,-1\n", "sigma must be > 0"),
    ("empty cell", b"depth,force\n0.001,\n0.002,0.2\n", "column 'force': empty cell"),
    ("decimal comma", b'depth,force\n0.001,"0,1"\n', "decimal comma"),
    ("digit separator", b"depth,force\n0.001,1_0\n", "no '_' digit separators"),
    ("quoted newline", b'depth,force\n"0.001\n5",0.1\n', "row 1 (line 3), column 'depth'"),
    ("huge field", b"depth,force\n" + b"1" * 200_000 + b",1\n", "malformed CSV"),
    # These pass the reader but not check_data (over the whole curve):
    ("all forces zero", b"depth,force\n0.001,0\n0.002,0\n", "zero at every point"),
    ("force decreasing", b"depth,force\n0.001,0.3\n0.002,0.2\n0.003,0.1\n", "does not increase"),
]


@pytest.mark.parametrize("name, data, fragment", HAND_PICKED_CURVES,
                         ids=[c[0] for c in HAND_PICKED_CURVES])
def test_hand_picked_curve_files(name, data, fragment):
    from membrane_jax._fit import check_data

    path = write_file(data)
    with pytest.raises((InputError, ValueError)) as info:
        depth, force, sigma = read_curve_csv(path)
        check_data(depth, force, sigma)
    assert fragment in str(info.value)
    fit_cli_case(data, False, False)


def test_reader_errors_are_documented_types():
    """`InputError` is the CLI's error; the cases reader's is `ValueError` (for the API)."""
    assert not issubclass(InputError, ValueError)
    with pytest.raises(ValueError):
        read_cases_csv(write_file(b"E\nx\n"))
    with pytest.raises(InputError):
        read_curve_csv(write_file(b"depth,force\nx,1\n"))
