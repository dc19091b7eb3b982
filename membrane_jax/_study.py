"""Studies: sweeps too large for one call, split into shards, checkpointed, resumable.

A study is a grid (the axes of `sweep`, written as a TOML file or a dict) and a study
directory. Its cases are numbered in the C order of the grid (contact axis first when
several laws are given). Shard `K` of `N` owns the cases `K-1, K-1+N, K-1+2N, ...`
(interleaved, so that every shard meets easy and hard cases alike); within a shard the
cases are grouped by their starting mesh and cut into chunks of `chunk_size` cases, in
an order fixed by the grid alone. Each solved chunk is written as one `.npz` file,
atomically (a temporary file in the same directory, synced, then renamed), so a killed
process leaves only whole chunks behind, and running the same command again solves
only the chunks that are missing.

`merge_study` joins the parts, checks that every case is there exactly once, and
writes one `.npy` file per column under `DIR/columns/` (NumPy's own format: no
dependency, and each column memory-maps, so a table larger than memory is read a
column or a slice at a time). `read_study` reads them back in one call, as a dict of
1-D arrays that `pandas.DataFrame` takes as it is.

Layout of a study directory:

    DIR/study.json                    the grid, its hash and the columns' units
    DIR/part-K-of-N/chunk-000000.npz  one solved chunk of shard K
    DIR/part-K-of-N/done.json         shard K finished (its counts)
    DIR/columns/<name>.npy            the merged table (after `merge_study`)
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import json
import math
import os
import re
import shutil
import sys
import time
import uuid
from collections.abc import Mapping
from typing import Any, TextIO

import numpy as np

from . import _sweep, _validate
from ._cli import write_bytes_atomic

AXIS_ORDER: tuple[str, ...] = _validate.NUMERIC_PARAMETERS
OPTIONS: dict[str, Any] = {"rtol": 1e-10, "wrinkling": "taut", "n_segments": None, "chunk_size": 512}
# Solution fields stored per case (`sweep`'s), the wrinkled zones as 1-D start/end columns.
FLOAT_OUTPUTS: tuple[str, ...] = tuple(_sweep._OUTPUTS)
N_ZONES = 4
ZONE_COLUMNS: tuple[str, ...] = tuple(f"zone{i}_{end}" for i in range(1, N_ZONES + 1) for end in ("start", "end"))
COLUMNS: tuple[str, ...] = (
    "case", "contact", *AXIS_ORDER, *FLOAT_OUTPUTS, *ZONE_COLUMNS,
    "wrinkled", "n_wrinkled_zones", "success", "result", "iterations",
)  # fmt: skip
UNITS: dict[str, str] = {
    "case": "-", "contact": "-", **_sweep.UNITS, **{c: "m" for c in ZONE_COLUMNS},
    **{c: "-" for c in ("lam_s0", "lam_phi0", "wrinkled", "n_wrinkled_zones", "success", "result", "iterations")},
}  # fmt: skip
_CHUNK_FILE = re.compile(r"^chunk-(\d{6})\.npz$")
_PART_DIR = re.compile(r"^part-(\d+)-of-(\d+)$")


class StudyError(ValueError):
    """A study directory that does not fit the command: another grid, another split,
    or (at merge) cases missing or present twice."""


# --------------------------------------------------------------------------- grid


def _axis(name: str, value: Any) -> list[float] | float:
    """A grid entry: a number, a list of numbers, or `{linspace|geomspace = [lo, hi, n]}`."""
    if isinstance(value, Mapping):
        if len(value) != 1 or next(iter(value)) not in ("linspace", "geomspace"):
            raise ValueError(f"{name}: a table must be {{linspace = [lo, hi, n]}} or {{geomspace = [lo, hi, n]}}, "
                             f"got {dict(value)!r}")
        kind, spec = next(iter(value.items()))
        if not (isinstance(spec, (list, tuple)) and len(spec) == 3):
            raise ValueError(f"{name}: {kind} needs [lo, hi, n], got {spec!r}")
        lo, hi, n = spec
        if not (isinstance(n, int) and n >= 1):
            raise ValueError(f"{name}: {kind}'s n must be an integer >= 1, got {n!r}")
        if kind == "geomspace" and not (float(lo) > 0 and float(hi) > 0):
            raise ValueError(f"{name}: geomspace needs lo, hi > 0, got {lo!r}, {hi!r}")
        return [float(v) for v in getattr(np, kind)(float(lo), float(hi), n)]
    if isinstance(value, (list, tuple)):
        if not value:
            raise ValueError(f"{name}: an empty axis")
        try:
            return [float(v) for v in value]
        except (TypeError, ValueError):
            raise ValueError(f"{name}: an axis must be a list of numbers, got {value!r}") from None
    try:
        return float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{name}: must be a number, a list of numbers or a linspace/geomspace table, "
                         f"got {value!r}") from None


def load_grid(grid: str | os.PathLike[str] | Mapping[str, Any]) -> dict[str, Any]:
    """The canonical form of a study's grid, from a TOML file or a mapping.

    Keys (all optional; SI units): the parameters `E` (Pa), `h0` (m), `depth` (m),
    `a` (m), `Re` (m), `rho` (kg/m^3), `g` (m/s^2), `prestretch` (-), each a number (held
    fixed), a list (an axis) or `{linspace = [lo, hi, n]}` / `{geomspace = [lo, hi, n]}`;
    `contact` (a law or a list of laws: an axis); and the options `rtol`, `wrinkling`,
    `n_segments`, `chunk_size` (cases per checkpointed chunk, default 512). Unset
    parameters take `sweep`'s defaults (the paper's case).

    **Returns:** `{"parameters": {name: float | list}, "contact": str | list, "options": {...}}`.

    **Raises:** `ValueError` naming the key for an unknown key or a bad value (every
    case's parameters are checked as `solve` checks them).
    """
    if not isinstance(grid, Mapping):
        import tomllib

        path = os.fspath(grid)
        try:
            with open(path, "rb") as f:
                grid = tomllib.load(f)
        except OSError as e:
            raise ValueError(f"grid {path}: cannot read it ({e.strerror or e})") from None
        except tomllib.TOMLDecodeError as e:
            raise ValueError(f"grid {path}: not valid TOML ({e})") from None
    if set(grid) == {"parameters", "contact", "options"}:  # already canonical
        grid = {**grid["parameters"], "contact": grid["contact"], **grid["options"]}
    known = set(AXIS_ORDER) | {"contact"} | set(OPTIONS)
    unknown = sorted(set(grid) - known)
    if unknown:
        raise ValueError(f"grid: unknown key(s) {', '.join(unknown)}; allowed: {', '.join(sorted(known))}")
    defaults = dict(_validate.DEFAULTS)
    parameters = {name: _axis(name, grid.get(name, defaults[name])) for name in AXIS_ORDER}
    contact = grid.get("contact", "stick")
    if isinstance(contact, (list, tuple)):
        if not contact:
            raise ValueError("contact: an empty list of contact laws")
        contact = [_validate.check_contact(c) for c in contact]
    else:
        contact = _validate.check_contact(contact)
    options = dict(OPTIONS)
    options.update({k: grid[k] for k in OPTIONS if k in grid})
    _validate.check_options(rtol=options["rtol"], solver="dopri8", n_segments=options["n_segments"],
                            n_profile_points=256)
    options["rtol"] = float(options["rtol"])
    options["wrinkling"] = _validate.check_wrinkling(options["wrinkling"])
    if not (isinstance(options["chunk_size"], int) and options["chunk_size"] >= 1):
        raise ValueError(f"chunk_size: an integer >= 1, got {options['chunk_size']!r}")
    canonical = {"parameters": parameters, "contact": contact, "options": options}
    _Plan(canonical)  # checks every case's parameters
    return canonical


def grid_hash(grid: Mapping[str, Any]) -> str:
    """A short hash of the canonical grid (what a study directory belongs to)."""
    text = json.dumps(grid, sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _Plan:
    """The cases of a grid, flattened (contact axis first), and their chunks."""

    def __init__(self, grid: Mapping[str, Any]):
        params = grid["parameters"]
        self.laws = list(grid["contact"]) if isinstance(grid["contact"], list) else [grid["contact"]]
        self.contact_axis = isinstance(grid["contact"], list)
        self.options = dict(grid["options"])
        self.axes = {n: np.asarray(v, dtype=np.float64) for n, v in params.items() if isinstance(v, list)}
        numeric = [n for n in AXIS_ORDER if n in self.axes]
        self.grid_shape = tuple(self.axes[n].size for n in numeric)
        self.shape = ((len(self.laws),) if self.contact_axis else ()) + self.grid_shape
        n_grid = math.prod(self.grid_shape)
        flat = {}
        for name in AXIS_ORDER:
            v = np.asarray(params[name], dtype=np.float64)
            if v.ndim == 1:
                k = numeric.index(name)
                v = v.reshape([v.size if i == k else 1 for i in range(len(self.grid_shape))])
            flat[name] = np.broadcast_to(v, self.grid_shape).reshape(-1)
        _validate.check_parameters(contact=self.laws[0], **flat)
        self.n_grid = n_grid
        self.size = n_grid * len(self.laws)
        self.flat = flat

    def inputs(self, cases: np.ndarray) -> tuple[str, dict[str, np.ndarray]]:
        """The law and the SI inputs of cases that share a law."""
        law = self.laws[int(cases[0]) // self.n_grid]
        g = cases % self.n_grid
        return law, {n: self.flat[n][g] for n in AXIS_ORDER}

    def chunks(self, shard: tuple[int, int]) -> list[np.ndarray]:
        """Shard `K/N`'s chunks (case numbers), in a fixed order: by law, then by the
        mesh `solve` starts the case on, then by case number."""
        from ._sweep import starting_meshes

        k, n = shard
        cases = np.arange(k - 1, self.size, n, dtype=np.int64)
        size = int(self.options["chunk_size"])
        out = []
        for j, law in enumerate(self.laws):
            mine = cases[(cases // self.n_grid) == j]
            if mine.size == 0:
                continue
            seg = starting_meshes(self.inputs(mine)[1], law, self.options["n_segments"])
            for N in np.unique(seg):
                group = mine[seg == N]
                out += [group[lo : lo + size] for lo in range(0, group.size, size)]
        return out


def parse_shard(text: str) -> tuple[int, int]:
    """`"K/N"` -> `(K, N)`, `1 <= K <= N`."""
    m = re.fullmatch(r"\s*(\d+)\s*/\s*(\d+)\s*", str(text))
    if not m or not (1 <= int(m.group(1)) <= int(m.group(2))):
        raise ValueError(f"shard: K/N with 1 <= K <= N (e.g. 2/8), got {text!r}")
    return int(m.group(1)), int(m.group(2))


# --------------------------------------------------------------------------- files


def _write_json(path: str, value: Any) -> None:
    write_bytes_atomic(path, (json.dumps(value, indent=1, sort_keys=True) + "\n").encode())


def _manifest(out: str, grid: Mapping[str, Any] | None) -> dict[str, Any]:
    """The study's manifest: written on first use, checked against `grid` after."""
    path = os.path.join(out, "study.json")
    if os.path.exists(path):
        with open(path) as f:
            manifest = json.load(f)
        if grid is not None and manifest.get("hash") != grid_hash(grid):
            raise StudyError(f"{out} holds the study of another grid (hash {manifest.get('hash')}, this grid's "
                             f"{grid_hash(grid)}); use another --out directory")
        return manifest
    if grid is None:
        raise StudyError(f"{out}: no study here (no study.json)")
    from . import __version__

    plan = _Plan(grid)
    manifest = {
        "hash": grid_hash(grid), "grid": grid, "cases": plan.size, "shape": list(plan.shape),
        "axes": (["contact"] if plan.contact_axis else []) + [n for n in AXIS_ORDER if n in plan.axes],
        "columns": list(COLUMNS), "units": UNITS, "membrane_jax": __version__,
    }  # fmt: skip
    _write_json(path, manifest)
    return manifest


def _part_dir(out: str, shard: tuple[int, int]) -> str:
    return os.path.join(out, f"part-{shard[0]}-of-{shard[1]}")


def _splits(out: str) -> set[int]:
    return {int(m.group(2)) for d in os.listdir(out) if (m := _PART_DIR.match(d))}


def _read_chunk(path: str, names: tuple[str, ...] = COLUMNS) -> dict[str, np.ndarray] | None:
    """A chunk's columns `names` (an `.npz` reads each on demand), or None where the
    file cannot be read or lacks a column of the study."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if not set(COLUMNS) <= set(z.files):
                return None
            return {k: z[k] for k in names}
    except Exception:  # noqa: BLE001 - any unreadable chunk is solved again
        return None


def _solve_chunk(plan: _Plan, cases: np.ndarray, devices: Any) -> dict[str, np.ndarray]:
    from ._solve import solve

    law, inputs = plan.inputs(cases)
    opts = plan.options
    sol = solve(contact=law, throw=False, n_segments=opts["n_segments"], rtol=opts["rtol"],
                wrinkling=opts["wrinkling"], devices=devices, **inputs)
    cols: dict[str, np.ndarray] = {"case": cases, "contact": np.full(cases.size, law), **inputs}
    for name in FLOAT_OUTPUTS:
        cols[name] = np.asarray(getattr(sol, name), dtype=np.float64)
    zones = np.asarray(sol.wrinkled_zones, dtype=np.float64).reshape(cases.size, -1)
    for i, name in enumerate(ZONE_COLUMNS):
        cols[name] = zones[:, i]
    for name in ("wrinkled", "success"):
        cols[name] = np.asarray(getattr(sol, name), dtype=bool)
    for name in ("n_wrinkled_zones", "result", "iterations"):
        cols[name] = np.asarray(getattr(sol, name), dtype=np.int64)
    return cols


# --------------------------------------------------------------------------- run


@dataclasses.dataclass(frozen=True)
class StudyReport:
    """What one `run_study` call did.

    - `out`: the study directory; `shard`: `(K, N)`.
    - `cases`: the shard's cases; `resumed`: those found solved on disk;
      `solved`: those solved by this call (`resumed + solved == cases`).
    - `failed`: the shard's cases that did not succeed (codes in the chunk files).
    - `elapsed`: wall time (s), compilation included.
    - `merged`: the columns' directory when this call merged the study, else None.
    """

    out: str
    shard: tuple[int, int]
    cases: int
    resumed: int
    solved: int
    failed: int
    elapsed: float
    merged: str | None = None


class _Progress:
    def __init__(self, total: int, done: int, stream: TextIO, label: str, width: int = 30):
        self.total, self.first, self.stream, self.label, self.width = total, done, stream, label, width
        self.start = time.perf_counter()
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def update(self, done: int, failed: int) -> None:
        elapsed = time.perf_counter() - self.start
        rate = (done - self.first) / elapsed if elapsed > 0 else 0.0
        left = (self.total - done) / rate if rate > 0 else math.nan
        filled = int(round(self.width * (done / self.total if self.total else 1.0)))
        bar = "#" * filled + "." * (self.width - filled)
        tail = f", ~{left:.0f} s left" if done < self.total and math.isfinite(left) else ""
        text = (f"{self.label} [{bar}] {done}/{self.total} cases ({failed} failed), "
                f"{rate:.1f} cases/s, {elapsed:.0f} s{tail}")
        self.stream.write(("\r" + text + ("\n" if done >= self.total else "")) if self.tty else text + "\n")
        self.stream.flush()


def run_study(
    grid: str | os.PathLike[str] | Mapping[str, Any],
    out: str | os.PathLike[str],
    *,
    shard: tuple[int, int] | str = (1, 1),
    devices: Any = None,
    progress: bool | None = None,
    stream: TextIO | None = None,
    merge: bool | None = None,
) -> StudyReport:
    """Solve shard `K/N` of a study into `out`, checkpointing every chunk; resumable.

    Chunks already in `out` are kept, not solved again, so the same call after an
    interruption (even `SIGKILL`) finishes the rest and gives the table an
    uninterrupted run gives. Each chunk is one `solve` call on its cases (`devices`
    as in `solve`: by default every local device).

    **Arguments:**

    - `grid`: a TOML file or a mapping (see `load_grid`).
    - `out`: the study directory (created if missing; it must hold this grid's study
      or nothing).
    - `shard`: `(K, N)` or `"K/N"` (1-based): solve the K-th of N interleaved shares.
    - `devices`: as in `solve`.
    - `progress`: a progress line per chunk on `stream` (stderr): cases done, rate and
      time left; `None` shows it when the shard has more than one chunk.
    - `merge`: merge the study when this call completes it (`None`: when `N == 1`).

    **Returns:** a `StudyReport`.

    **Raises:** `ValueError` for a bad grid or shard; `StudyError` when `out` holds
    another grid's study or a split into another number of shards.
    """
    canonical = load_grid(grid)
    shard = parse_shard(shard) if isinstance(shard, str) else parse_shard(f"{shard[0]}/{shard[1]}")
    out = os.fspath(out)
    os.makedirs(out, exist_ok=True)
    _manifest(out, canonical)
    other = _splits(out) - {shard[1]}
    if other:
        raise StudyError(f"{out} holds parts of a split into {sorted(other)} shard(s), not {shard[1]}; "
                         "keep the split of the first run, or use another --out directory")
    part = _part_dir(out, shard)
    os.makedirs(part, exist_ok=True)
    for name in os.listdir(part):  # what a killed writer of this shard left half-written
        if name.startswith(".chunk-") and name.endswith(".tmp"):
            os.unlink(os.path.join(part, name))
    plan = _Plan(canonical)
    start = time.perf_counter()
    chunks = plan.chunks(shard)
    total = int(sum(c.size for c in chunks))
    todo, resumed, failed = [], 0, 0
    for i, cases in enumerate(chunks):
        cols = _read_chunk(os.path.join(part, f"chunk-{i:06d}.npz"), ("case", "success"))
        if cols is not None and np.array_equal(cols["case"], cases):
            resumed += cases.size
            failed += int(np.sum(~cols["success"]))
        else:
            todo.append(i)
    show = (len(chunks) > 1) if progress is None else bool(progress)
    label = f"study {shard[0]}/{shard[1]}"
    bar = _Progress(total, resumed, stream if stream is not None else sys.stderr, label) if show else None
    if bar is not None:
        bar.stream.write(f"{label}: {total} cases in {len(chunks)} chunks; {resumed} of {total} cases "
                         f"already solved in {part}\n")
        bar.stream.flush()
    done, solved = resumed, 0
    for i in todo:
        cols = _solve_chunk(plan, chunks[i], devices)
        buffer = io.BytesIO()
        np.savez(buffer, **cols)
        write_bytes_atomic(os.path.join(part, f"chunk-{i:06d}.npz"), buffer.getvalue())
        solved += chunks[i].size
        done += chunks[i].size
        failed += int(np.sum(~cols["success"]))
        if bar is not None:
            bar.update(done, failed)
    _write_json(os.path.join(part, "done.json"),
                {"shard": list(shard), "cases": total, "chunks": len(chunks), "failed": failed})
    merged = None
    if merge or (merge is None and shard[1] == 1):
        merged = merge_study(out)
    return StudyReport(out, shard, total, resumed, solved, failed, time.perf_counter() - start, merged)


# --------------------------------------------------------------------------- merge, read


def _all_chunks(out: str) -> list[str]:
    paths = []
    for d in sorted(os.listdir(out)):
        if _PART_DIR.match(d):
            paths += [os.path.join(out, d, f) for f in sorted(os.listdir(os.path.join(out, d))) if _CHUNK_FILE.match(f)]
    return paths


def _check_complete(out: str, manifest: Mapping[str, Any]) -> list[tuple[str, np.ndarray]]:
    """`(path, case numbers)` of every chunk, after checking that every case of the
    study is there exactly once."""
    n = int(manifest["cases"])
    seen = np.zeros(n, dtype=np.int64)
    where: list[tuple[str, np.ndarray]] = []
    for path in _all_chunks(out):
        cols = _read_chunk(path, ("case",))
        if cols is None:
            raise StudyError(f"{path}: not a readable chunk; delete it and run the study again")
        cases = cols["case"]
        if cases.size and (cases.min() < 0 or cases.max() >= n):
            raise StudyError(f"{path}: case numbers outside 0..{n - 1}")
        np.add.at(seen, cases, 1)
        where.append((path, cases))
    twice = np.nonzero(seen > 1)[0]
    if twice.size:
        raise StudyError(f"{out}: {twice.size} case(s) solved more than once (first: case {int(twice[0])})")
    missing = np.nonzero(seen == 0)[0]
    if missing.size:
        splits = sorted(_splits(out))
        undone = [d for d in sorted(os.listdir(out)) if _PART_DIR.match(d)
                  and not os.path.exists(os.path.join(out, d, "done.json"))]
        raise StudyError(f"{out}: {missing.size} of {n} case(s) not solved yet (first: case {int(missing[0])}; "
                         f"split into {splits or 'no'} shard(s); unfinished parts: {undone or 'none started'}); "
                         "run the missing shards, then merge")
    return where


def merge_study(out: str | os.PathLike[str]) -> str:
    """Join a study's parts into `out/columns/<name>.npy` (one 1-D array per column, in
    case order), after checking that every case is there exactly once. The columns are
    filled chunk by chunk through memory maps, so the table need not fit in memory;
    they appear all at once (written beside, then renamed).

    **Returns:** the columns' directory.

    **Raises:** `StudyError` when a case is missing or present twice.
    """
    out = os.fspath(out)
    manifest = _manifest(out, None)
    where = _check_complete(out, manifest)
    n = int(manifest["cases"])
    first = _read_chunk(where[0][0])
    tmp = os.path.join(out, f".columns.{uuid.uuid4().hex[:12]}.tmp")
    os.makedirs(tmp)
    try:
        maps = {}
        for name in COLUMNS:
            dtype = first[name].dtype
            if name == "contact":
                dtype = np.dtype(f"<U{max(len(c) for c in _validate.CONTACT_LAWS)}")
            maps[name] = np.lib.format.open_memmap(os.path.join(tmp, f"{name}.npy"), mode="w+", dtype=dtype,
                                                   shape=(n,))
        for path, cases in where:
            cols = _read_chunk(path)
            for name in COLUMNS:
                maps[name][cases] = cols[name]
        for m in maps.values():
            m.flush()
        del maps
        _write_json(os.path.join(tmp, "index.json"), {"cases": n, "shape": manifest["shape"], "units": UNITS,
                                                       "columns": list(COLUMNS), "hash": manifest["hash"]})
        final = os.path.join(out, "columns")
        if os.path.exists(final):
            old = os.path.join(out, f".columns.{uuid.uuid4().hex[:12]}.old")
            os.replace(final, old)
            os.replace(tmp, final)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.replace(tmp, final)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return final


def read_study(out: str | os.PathLike[str], columns: Any = None, mmap: bool = True) -> dict[str, np.ndarray]:
    """A study's table in one call: `{column: 1-D array}` in case order (the grid's C
    order, contact axis first), SI units as in `study.json`'s `"units"`.

    Reads the merged columns (memory-mapped with `mmap`, so a column is read when it is
    used); an unmerged study whose parts are complete is joined in memory.
    `pandas.DataFrame(read_study(out))` gives a data frame. `result` holds the result
    codes (`RESULTS.message(code)` says what each means); failed cases' outputs are NaN.

    **Arguments:**

    - `out`: the study directory.
    - `columns`: the columns to read (default: all, `COLUMNS`).
    - `mmap`: memory-map the merged columns instead of reading them.

    **Raises:** `StudyError` when the study is incomplete.
    """
    out = os.fspath(out)
    names = list(COLUMNS if columns is None else columns)
    bad = [c for c in names if c not in COLUMNS]
    if bad:
        raise ValueError(f"columns: unknown {bad}; known: {', '.join(COLUMNS)}")
    final = os.path.join(out, "columns")
    manifest = _manifest(out, None)
    if os.path.isdir(final):
        with open(os.path.join(final, "index.json")) as f:
            if json.load(f).get("hash") == manifest["hash"]:
                return {c: np.load(os.path.join(final, f"{c}.npy"), mmap_mode="r" if mmap else None) for c in names}
    where = _check_complete(out, manifest)
    order = np.argsort(np.concatenate([cases for _, cases in where]), kind="stable")
    parts = [_read_chunk(path, tuple(names)) for path, _ in where]
    return {c: np.concatenate([p[c] for p in parts])[order] for c in names}


def csv_text(table: Mapping[str, np.ndarray]) -> str:
    """A study's table (`read_study`) as CSV: a header, then one row per case; failed
    values are empty cells (the format of `SweepResult.csv_text`)."""
    return _sweep.table_csv(dict(table))
