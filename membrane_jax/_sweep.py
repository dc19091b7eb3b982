"""Parameter sweeps: `solve` over an outer-product grid, in fixed-size batched chunks.

Every parameter of `sweep` is a scalar or a 1-D array; each 1-D array is one axis of
the grid, in the fixed order `E, h0, depth, a, Re, rho, g, prestretch` (and a leading `contact`
axis when several contact laws are given). The grid is flattened and solved in
chunks of `chunk_size` cases, each chunk one `vmap`-ed `solve` call. A chunk is
padded to the full chunk size (by repeating its last case) so that every chunk of a
given configuration reuses the same compiled XLA program; cases are grouped by their
number of shooting segments first for the same reason.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import math
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

import numpy as np

from . import _validate

AXIS_ORDER: tuple[str, ...] = _validate.NUMERIC_PARAMETERS
UNITS: dict[str, str] = {
    **_validate.UNITS,
    "force": "N",
    "force_membrane": "N",
    "force_pressure": "N",
    "force_pressure_ratio": "-",
    "pressure": "Pa",
    "R0": "m",
    "edge_angle": "rad",
    "edge_tension": "N/m",
    "min_hoop_tension": "N/m",
    "first_integral_error": "-",
}
# Float outputs copied from each chunk's `Solution` (name in SweepResult: name in Solution).
_OUTPUTS: dict[str, str] = {
    "force": "force",
    "force_membrane": "force_membrane",
    "force_pressure": "force_pressure",
    "pressure": "pressure",
    "R0": "R0",
    "edge_angle": "edge_angle",
    "edge_tension": "edge_tension",
    "lam_s0": "lam_s0",
    "lam_phi0": "lam_phi0",
    "min_hoop_tension": "min_hoop_tension",
    "first_integral_error": "first_integral_error",
}
CSV_COLUMNS: tuple[str, ...] = (
    "contact",
    *AXIS_ORDER,
    "force",
    "force_membrane",
    "force_pressure",
    "force_pressure_ratio",
    "pressure",
    "R0",
    "edge_angle",
    "edge_tension",
    "lam_s0",
    "lam_phi0",
    "min_hoop_tension",
    "wrinkled",
    "n_wrinkled_zones",
    "first_integral_error",
    "success",
    "message",
)


def table_csv(columns: dict[str, np.ndarray]) -> str:
    """Columns of equal length as CSV text: a header (the keys), then one row per
    index. Booleans are `true`/`false`, floats are written with full precision
    (`repr`), and non-finite floats (failed values) are empty cells."""
    buffer = io.StringIO()
    writer = csv.writer(buffer, lineterminator="\n")
    writer.writerow(list(columns))
    cols = [np.asarray(c).reshape(-1) for c in columns.values()]
    for i in range(cols[0].shape[0] if cols else 0):
        row = []
        for v in (c[i] for c in cols):
            if isinstance(v, (bool, np.bool_)):
                row.append("true" if v else "false")
            elif isinstance(v, (str, np.str_)):
                row.append(str(v))
            elif isinstance(v, (int, np.integer)):
                row.append(str(int(v)))
            else:
                x = float(v)
                row.append(repr(x) if math.isfinite(x) else "")
        writer.writerow(row)
    return buffer.getvalue()


@dataclasses.dataclass(frozen=True)
class SweepResult:
    """The solutions of a sweep, as NumPy arrays of the grid's shape.

    **Fields:**

    - `axes`: the grid's axes in order, `{name: 1-D values}` (SI); `"contact"` (an
      array of law names) comes first when several laws were swept.
    - `parameters`: every input broadcast to the grid's shape (`E`, `h0`, `depth`,
      `a`, `Re`, `rho`, `g`, `prestretch` as floats, `contact` as strings).
    - `force`, `force_membrane`, `force_pressure` (N), `pressure` (`P0`, Pa), `R0`
      (m), `edge_angle` (rad), `edge_tension` (`T_s(R0+)`, N/m), `lam_s0`,
      `lam_phi0` (-), `min_hoop_tension` (N/m), `first_integral_error` (-): as in
      `Solution`, NaN where a case failed.
    - `wrinkled`, `success` (bool), `result` (int codes, see `RESULTS`),
      `n_wrinkled_zones` (int; with `wrinkling="relaxed"`, the wrinkled zones' count).
    - `elapsed`: wall time of the sweep (s), compilation included.

    **Properties:** `shape`, `size`, `force_pressure_ratio` (`Fp/F`), `message`,
    `cases_per_second`. **Methods:** `to_csv(path)`, `csv_text()`.
    """

    axes: dict[str, np.ndarray]
    parameters: dict[str, np.ndarray]
    force: np.ndarray
    force_membrane: np.ndarray
    force_pressure: np.ndarray
    pressure: np.ndarray
    R0: np.ndarray
    edge_angle: np.ndarray
    edge_tension: np.ndarray
    lam_s0: np.ndarray
    lam_phi0: np.ndarray
    min_hoop_tension: np.ndarray
    first_integral_error: np.ndarray
    wrinkled: np.ndarray
    success: np.ndarray
    result: np.ndarray
    elapsed: float
    n_wrinkled_zones: np.ndarray | None = None

    @property
    def shape(self) -> tuple[int, ...]:
        """The grid's shape (one entry per axis)."""
        return self.success.shape

    @property
    def size(self) -> int:
        """The number of cases."""
        return int(self.success.size)

    @property
    def force_pressure_ratio(self) -> np.ndarray:
        """`Fp / F` (-), the pressure's share of the punch force (paper Fig. 9)."""
        with np.errstate(invalid="ignore", divide="ignore"):
            return self.force_pressure / self.force

    @property
    def message(self) -> np.ndarray:
        """Readable reason per case ("" where successful)."""
        from ._solution import RESULTS

        flat = [RESULTS.message(c) for c in self.result.reshape(-1)]
        return np.asarray(flat, dtype=object).reshape(self.shape).astype(str)

    @property
    def cases_per_second(self) -> float:
        """Throughput of the sweep, compilation included."""
        return self.size / self.elapsed if self.elapsed > 0 else math.inf

    def csv_text(self) -> str:
        """The sweep as CSV text: a header (`CSV_COLUMNS`), then one row per case in
        C order of the grid. Floats are written with full precision; failed values
        are empty cells."""
        columns: dict[str, np.ndarray] = {}
        for name in CSV_COLUMNS:
            if name in self.parameters:
                columns[name] = self.parameters[name].reshape(-1)
            elif name == "message":
                columns[name] = self.message.reshape(-1)
            else:
                columns[name] = np.asarray(getattr(self, name)).reshape(-1)
        return table_csv(columns)

    def to_csv(self, path: Any) -> None:
        """Write `csv_text()` to `path` atomically (all or nothing).

        **Arguments:**

        - `path`: the destination file.
        """
        from ._cli import write_text_atomic

        write_text_atomic(path, self.csv_text())


class _ProgressBar:
    """A plain text progress bar on a stream (no dependency)."""

    def __init__(self, total: int, stream: TextIO, width: int = 30) -> None:
        self.total = total
        self.stream = stream
        self.width = width
        self.start = time.perf_counter()
        self.tty = bool(getattr(stream, "isatty", lambda: False)())

    def update(self, done: int, failed: int) -> None:
        elapsed = time.perf_counter() - self.start
        frac = done / self.total if self.total else 1.0
        filled = int(round(self.width * frac))
        eta = elapsed / frac - elapsed if frac > 0 else math.nan
        bar = "#" * filled + "." * (self.width - filled)
        eta_text = f", ~{eta:.0f} s left" if done < self.total and math.isfinite(eta) else ""
        text = (
            f"sweep [{bar}] {done}/{self.total} cases"
            f" ({failed} failed), {elapsed:.0f} s{eta_text}"
        )
        if self.tty:
            self.stream.write("\r" + text + ("\n" if done >= self.total else ""))
        else:
            self.stream.write(text + "\n")
        self.stream.flush()


def starting_meshes(params: dict[str, np.ndarray], law: str, n_segments: int | None = None) -> np.ndarray:
    """The mesh `solve` starts each case on (SI inputs, 1-D each): chunks of one mesh
    share one compiled program. `n_segments` given: that, for every case."""
    if n_segments is not None:
        return np.full(np.shape(params["E"]), int(n_segments))
    from ._solve import segments_for

    C = params["E"] * params["h0"] / 3.0
    Re = params["Re"]
    return segments_for(params["a"] / Re, params["depth"] / Re, params["rho"] * params["g"] * Re**2 / C, law)


def _contacts(contact: str | Sequence[str]) -> tuple[list[str], bool]:
    if isinstance(contact, str):
        return [_validate.check_contact(contact)], False
    laws = [_validate.check_contact(c) for c in contact]
    if not laws:
        raise ValueError("contact: an empty sequence of contact laws")
    return laws, True


def sweep(
    E: Any = 1.0e6,
    h0: Any = 1.0e-3,
    depth: Any = 6.0e-3,
    a: Any = 5.5e-3,
    Re: Any = 0.05,
    rho: Any = 1000.0,
    g: Any = 9.81,
    prestretch: Any = 1.0,
    *,
    contact: str | Sequence[str] = "stick",
    chunk_size: int = 128,
    progress: bool | None = None,
    stream: TextIO | None = None,
    devices: Any = None,
    **solve_kwargs: Any,
) -> SweepResult:
    """Solve the indentation problem on the outer-product grid of the given values.

    Each parameter given as a 1-D array (a list, a tuple or an array, even of length 1)
    is one axis of the grid; scalars are held fixed. Axes come in the order
    `E, h0, depth, a, Re, rho, g, prestretch`, preceded by a `contact` axis when `contact` is a
    sequence of laws. The cases are solved as `vmap`-ed batches of `chunk_size`
    cases; each case succeeds or fails on its own (failed values are NaN, see
    `success` and `message`).

    Each chunk is one call of `solve` on its cases, so a case gets exactly the outcome
    `solve` gives it (a case beyond what the solver resolves is reported, not raised).
    Cases are grouped by the mesh `solve` will start them on, so that a chunk holds
    alike cases; compiled programs are shared between chunks and with `solve`. A study
    too large for one call (checkpointed, resumable, split over processes or hosts)
    is `run_study` (CLI `membrane-jax sweep GRID.toml`).

    **Arguments:**

    - `E`, `h0`, `depth`, `a`, `Re`, `rho`, `g`, `prestretch`: as in `solve` (SI;
      `prestretch` dimensionless); scalar or 1-D. Defaults: the paper's case (E = 1 MPa,
      h0 = 1 mm, d = 6 mm, a = 5.5 mm, Re = 50 mm, water, g = 9.81 m/s^2, no
      pre-stretch).
    - `contact`: a law ("stick", "slip", "rounded") or a sequence of laws (an axis).
    - `chunk_size`: cases per batched solve (>= 1); smaller chunks need less memory,
      larger ones amortise the per-call overhead. A chunk never exceeds the number of
      cases that share a configuration.
    - `progress`: print a text progress bar to `stream` (stderr); `None` (default)
      prints it when the sweep takes more than one chunk.
    - `stream`: where the progress bar goes (default `sys.stderr`).
    - `devices`: as in `solve` (by default every local accelerator, one CPU device).
    - `solve_kwargs`: passed on to `solve` (e.g. `rtol`, `material`, `n_segments`, `wrinkling`);
      `throw` and `profiles` are not accepted.

    **Returns:** a `SweepResult`.

    **Raises:** `ValueError` for bad parameters (before anything is solved).
    """
    for bad in ("throw", "profiles"):
        if bad in solve_kwargs:
            raise TypeError(f"sweep() does not accept {bad}=")
    chunk_size = int(chunk_size)
    if chunk_size < 1:
        raise ValueError(f"chunk_size: must be >= 1, got {chunk_size}")

    from ._solution import RESULTS
    from ._solve import solve

    laws, contact_axis = _contacts(contact)
    given = dict(E=E, h0=h0, depth=depth, a=a, Re=Re, rho=rho, g=g, prestretch=prestretch)
    axes: dict[str, np.ndarray] = {}
    if contact_axis:
        axes["contact"] = np.asarray(laws, dtype=str)
    values_1d: dict[str, np.ndarray] = {}
    for name in AXIS_ORDER:
        v = np.asarray(given[name], dtype=np.float64)
        if v.ndim > 1:
            raise ValueError(f"{name}: a sweep axis must be a scalar or 1-D, got shape {v.shape}")
        if v.ndim == 1:
            if v.size == 0:
                raise ValueError(f"{name}: an empty axis")
            axes[name] = v
        values_1d[name] = v

    # Broadcast every parameter to the (numeric) grid's shape.
    numeric_names = [n for n in AXIS_ORDER if n in axes]
    grid_shape = tuple(axes[n].size for n in numeric_names)
    params: dict[str, np.ndarray] = {}
    for name in AXIS_ORDER:
        v = values_1d[name]
        if v.ndim == 1:
            k = numeric_names.index(name)
            shape = [1] * len(grid_shape)
            shape[k] = v.size
            v = v.reshape(shape)
        params[name] = np.broadcast_to(v, grid_shape).astype(np.float64)
    # Validate the whole grid up front (raises ValueError naming the parameter).
    _validate.check_parameters(contact=laws[0], **params)
    flat = {n: params[n].reshape(-1) for n in AXIS_ORDER}
    n_grid = int(np.prod(grid_shape, dtype=np.int64)) if grid_shape else 1
    n_total = n_grid * len(laws)

    # Shooting segments per case, so chunks of one configuration share one program.
    # (The count depends on the contact law: one array per law.)
    segs = [starting_meshes(flat, law, solve_kwargs.get("n_segments")) for law in laws]
    kwargs = {k: v for k, v in solve_kwargs.items() if k != "n_segments"}
    user_segments = solve_kwargs.get("n_segments")

    outputs = {name: np.full((len(laws), n_grid), np.nan) for name in _OUTPUTS}
    result = np.full((len(laws), n_grid), RESULTS.no_convergence, dtype=np.int64)
    wrinkled = np.zeros((len(laws), n_grid), dtype=bool)
    zones = np.zeros((len(laws), n_grid), dtype=np.int64)

    groups = [[(N, np.nonzero(seg == N)[0]) for N in np.unique(seg)] for seg in segs]
    n_chunks = sum(math.ceil(len(idx) / min(chunk_size, len(idx))) for law in groups for _, idx in law)
    show = (n_chunks > 1) if progress is None else bool(progress)
    bar = _ProgressBar(n_total, stream if stream is not None else sys.stderr) if show else None

    start = time.perf_counter()
    done = 0
    for j, law in enumerate(laws):
        for N, idx in groups[j]:
            size = min(chunk_size, len(idx))
            for lo in range(0, len(idx), size):
                part = idx[lo : lo + size]
                # The same call as `solve` on these cases alone: the grouping by mesh
                # only keeps each chunk's cases alike (solve pads its own chunks).
                sol = solve(
                    contact=law,
                    throw=False,
                    n_segments=user_segments,
                    devices=devices,
                    **{n: flat[n][part] for n in AXIS_ORDER},
                    **kwargs,
                )
                keep = slice(0, len(part))
                for name, attr in _OUTPUTS.items():
                    outputs[name][j, part] = np.asarray(getattr(sol, attr))[keep]
                result[j, part] = np.asarray(sol.result)[keep]
                wrinkled[j, part] = np.asarray(sol.wrinkled)[keep]
                zones[j, part] = np.asarray(sol.n_wrinkled_zones)[keep]
                done += len(part)
                if bar is not None:
                    bar.update(done, int(np.sum(result != RESULTS.successful)) - (n_total - done))
    elapsed = time.perf_counter() - start

    out_shape = ((len(laws),) if contact_axis else ()) + grid_shape

    def shaped(v: np.ndarray) -> np.ndarray:
        return v.reshape(out_shape)

    parameters = {
        n: np.broadcast_to(params[n], out_shape).copy() if contact_axis else params[n].copy()
        for n in AXIS_ORDER
    }
    contact_grid = np.asarray(laws, dtype=str).reshape((len(laws),) + (1,) * len(grid_shape))
    parameters["contact"] = (
        np.broadcast_to(contact_grid, out_shape).copy()
        if contact_axis
        else np.full(grid_shape, laws[0], dtype=np.asarray(laws).dtype)
    )
    success = result == RESULTS.successful
    return SweepResult(
        axes=axes,
        parameters=parameters,
        **{name: shaped(v) for name, v in outputs.items()},
        wrinkled=shaped(wrinkled & success),
        success=shaped(success),
        result=shaped(result),
        elapsed=elapsed,
        n_wrinkled_zones=shaped(np.where(success, zones, 0)),
    )
