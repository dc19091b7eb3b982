"""Stability map: cold-start success of `membrane_jax.solve` over a wide grid.

What it measures: for every case of the grid below, whether a cold start succeeds, folds
(the model's limit) or fails numerically, with its Newton evaluations and first-integral
error, and the force of a random sample of successes against SciPy `solve_bvp`. With
`--crosscheck` it instead re-solves the successes of an earlier map's CSV that sit on many
shooting segments (the thin gravity boundary layers) and compares each with `solve_bvp`.

How long: the whole grid (`--budget 0 --workers 2`) takes 30-85 min on the 2-core CPU
machine with nothing else running (22 min for the latest map's 1764 cases); the default
run stops after `--budget` (12 min); a pre-stretch map (`--prestretch`) has the grid's
cases times the number of values, and its time scales with its distinct cases (about half
of them), but costs less per case: the flat tension of a pre-stretch thickens the gravity
boundary layer, so at prestretch >= 1.01 every case of the box sits on <= 256 segments
(the unstretched map spends most of its time on its few cases at 512-8192), while its
shallowest depths (d/Re <= 1e-4) tend to end `no_convergence` after ~500-600 Newton steps
(a few s a lane). Estimate, not measured: the whole box x 3 values (5292 cases, 2772 distinct) 15-30 min with
`--workers 2`, `--points 5 --minor-points 2` x 3 values (1200 cases) 5-10 min;
`--quick` takes a few minutes (mostly compilation); `--crosscheck` takes 1-10 min per
case, `solve_bvp` at 4001 nodes being the slower side (the latest map has 72 successes
at 2048 segments or more: `--limit N` takes the first N, `--resume` goes on).

Where it writes: `benchmarks/results/stability_map.{csv,md,png}` (`--out DIR` elsewhere;
`--quick` writes `stability_map_quick.*`; any `--prestretch` other than the default 1 writes
`stability_map_prestretch.*`, with `--quick` `stability_map_prestretch_quick.*`, so the
unstretched map is not overwritten), and `--crosscheck` writes
`benchmarks/results/stability_map_crosscheck.md` (`stability_map_prestretch_crosscheck.md`
when the CSV has pre-stretched cases).

Grid (log-spaced): E 1e3-1e9 Pa x depth 1 um-20 mm (`--points` each) x h0 0.1-3 mm x
a/Re 0.02-0.5 (`--minor-points` each) x contact (stick, slip) x gravity (on: rho = 1000
kg/m^3, g = 9.81 m/s^2; off: rho = 0) x pre-stretch (`--prestretch LAM [LAM ...]`, the
equibiaxial pre-stretch passed to `solve` as `prestretch=`, 1 <= LAM <= 3; default 1 only:
the unstretched map, its cases in the same order). **Re is fixed at 50 mm and a varies**
(a = (a/Re) Re, 1-25 mm), so every depth up to 20 mm stays below Re, the geometric limit
`solve` checks (with a fixed at 5.5 mm, a/Re = 0.5 would mean Re = 11 mm < 20 mm).

Every case is solved cold (`solve` takes no user guess), in batches with `throw=False` so
that a failing lane stops nothing. `solve` sees only a/Re, d/Re, G = rho g Re^2 / C (C
= E h0 / 3) and the pre-stretch, so cases with equal (contact, a/Re, d/Re, G, prestretch)
are one computation (without gravity, E and h0 drop out): each is solved once and copied
with force and P0 rescaled
(`--no-dedupe` solves all; `--dedupe-verify K` solves K copies anyway and compares). Each
(contact law, expected segment count) is one compiled configuration; its cases are solved
in chunks of `--batch` lanes of one depth each (a batch runs in lockstep, so mixing a tiny
depth, many ODE steps, with a soft deep case, many Newton iterations, costs their
product), short chunks padded to the same shape, so each configuration compiles once. (The
expected segment count comes from `membrane_jax._solve.segments_for`, read-only, for
grouping only, given the flat tension T0 = 1 - prestretch^-6 as `solve` gives it; without
it the script still runs, with more compilations.) Chunks run in
one solver subprocess (`--workers N`: N side by side, each preferring chunks of a
configuration it has compiled), cheapest first (by segment count, then deepest first); a chunk that
runs past `--chunk-timeout` (times N/128 above 128 segments) is run again warm (its first
call may have compiled one of `solve`'s second attempts, and gets `--compile-allowance`
more), and if that run is past the limit too it is stopped and a fresh subprocess takes the rest;
the lanes of a stopped chunk are queued again one per chunk (the lockstep made the chunk as
slow as its slowest lane times its width), each with the same limit, and a single lane
past it is `timed_out` (a numerical failure: too slow). Above `--single-above` segments
(1024) every chunk has one lane. At the end, a last pass solves each lane that timed out or
whose worker died once more, alone: in a fresh subprocess with no other worker running, with
the same limits, keeping only that outcome (`--no-last-pass`: keep the first). After
`--budget` minutes the remaining chunks are `not_run`.

Per case (CSV): parameters (`prestretch` among them), success, result code, name and message, class
(`success`, `model_limit` = code 3 `edge_folded`, the membrane folds over the punch,
outside the model; `numerical` = every other failure), iterations,
first_integral_error, force, P0, and for a random subsample of successes (`--check`)
the relative disagreement of force and P0 with SciPy `solve_bvp`
(`tests/reference_scipy.py`, tol `--ref-tol`, per-case time limit `--ref-timeout`; given
`prestretch=` where its `reference_solve` takes it, else only unstretched successes are
checked and the summary says so).

Outputs (under `--out`, default benchmarks/results/): stability_map.csv,
stability_map.md (counts by code and by contact/gravity, and by pre-stretch when there is
one, worst errors, failures grouped by reason with parameter ranges, the pre-stretch's
among them), stability_map.png (E against depth per contact and gravity, colour = most
frequent failure reason over h0 x a/Re, and over the pre-stretch values too when there
are several, as the title says; text = successes/cases).

Usage:
  python benchmarks/stability_map.py              # default grid; stops after --budget (12 min)
  python benchmarks/stability_map.py --budget 0 --workers 2   # the whole grid, every problem solved
  python benchmarks/stability_map.py --quick      # smoke run: 16 cases, 2 cross-checks
  python benchmarks/stability_map.py --crosscheck # thin layers of stability_map.csv vs solve_bvp
  python benchmarks/stability_map.py --budget 28 --workers 2 --prestretch 1.01 1.1 1.5
                                                  # a pre-stretch map: stability_map_prestretch.*
  options: --points N (E, depth; 7) --minor-points M (h0, a/Re; 3) --prestretch LAM ... (1)
           --batch B (4) --workers W (1)
           --single-above N (1024)
           --chunk-timeout S (30) --budget MIN (12; 0 = run everything) --check K (30)
           --ref-tol T (1e-10) --ref-timeout S (30) --ref-budget S (180) --contacts ...
           --no-dedupe --out DIR
           --crosscheck [CSV] --crosscheck-segments N (2048) --crosscheck-tol T (1e-9)
           --crosscheck-timeout S (600) --limit N --resume
"""

from __future__ import annotations

import argparse
import collections
import csv
import datetime
import inspect
import itertools
import math
import multiprocessing
import os
import platform
import signal
import subprocess
import sys
import threading
import time
from importlib import metadata

import jax
import membrane_jax as mj
import numpy as np
from membrane_jax._process import release_if_crowded

ROOT = os.path.abspath(os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
sys.path.insert(0, ROOT)

RE = 0.05  # m, fixed; a = (a/Re) * RE
RHO, G_ACC = 1000.0, 9.81
RANGES = dict(E=(1e3, 1e9), depth=(1e-6, 20e-3), h0=(1e-4, 3e-3), ratio=(0.02, 0.5))
CONTACTS = ("stick", "slip")
# outcomes of this script, not RESULTS codes (all three count as numerical failures)
EXCEPTION = -1  # the batched call raised
TIMEOUT = -2  # the chunk ran past --chunk-timeout (its solver subprocess was stopped)
NOT_RUN = -3  # not attempted: the --budget ran out first
COLOURS = {
    "successful": "#2ca02c",
    "edge_folded": "#1f77b4",
    "no_convergence": "#d62728",
    "no_convergence_steep": "#ff7f0e",
    "verification_failed": "#9467bd",
    "boundary_layer_too_thin": "#8c564b",
    "invalid_input": "#7f7f7f",
    "timed_out": "#e377c2",
    "not_run": "#c7c7c7",
    "exception": "#000000",
}
_T0 = time.perf_counter()


def log(msg: str) -> None:
    print(f"[{time.perf_counter() - _T0:7.1f} s] {msg}", flush=True)


# --------------------------------------------------------------------------- results codes
def code_names() -> dict[int, str]:
    names = {
        v: k
        for k, v in vars(mj.RESULTS).items()
        if isinstance(v, int) and not isinstance(v, bool) and not k.startswith("_")
    }
    names[EXCEPTION] = "exception"
    names[TIMEOUT] = "timed_out"
    names[NOT_RUN] = "not_run"
    return names


NAMES = code_names()


def name_of(code: int) -> str:
    return NAMES.get(int(code), f"code_{int(code)}")


def message_of(code: int) -> str:
    if code == EXCEPTION:
        return "the batched call raised (see the log)"
    if code == TIMEOUT:
        return (
            "not finished: its solve ran past --chunk-timeout (too slow), alone in its chunk "
            "and again in the last pass, alone on the machine (or --budget ran out first)"
        )
    if code == NOT_RUN:
        return "not attempted: the --budget for the solves ran out"
    try:
        return mj.RESULTS.message(int(code))
    except (IndexError, KeyError, ValueError):
        return ""


def class_of(code: int) -> str:
    if code == mj.RESULTS.successful:
        return "success"
    if code == mj.RESULTS.edge_folded:
        return "model_limit"
    return "numerical"


# --------------------------------------------------------------------------- machine
def version(pkg: str) -> str:
    try:
        return metadata.version(pkg)
    except metadata.PackageNotFoundError:
        return "-"


def machine_lines() -> list[str]:
    def git(*args):
        try:
            return subprocess.run(
                ["git", *args], cwd=ROOT, capture_output=True, text=True, timeout=10
            ).stdout.strip()
        except (OSError, subprocess.SubprocessError):
            return ""

    dev = jax.devices()[0]
    dirty = git("status", "--porcelain", "--", "membrane_jax")
    vers = ", ".join(
        f"{p} {version(p)}" for p in ("jax", "jaxlib", "diffrax", "optimistix", "scipy", "numpy")
    )
    load = f"{os.getloadavg()[0]:.2f}" if hasattr(os, "getloadavg") else "?"
    return [
        f"- machine: {platform.platform()}, {platform.machine()}, {os.cpu_count()} cores, "
        f"load average at start {load}",
        f"- device: {dev.platform} ({getattr(dev, 'device_kind', '')})",
        f"- versions: python {platform.python_version()}, membrane_jax {version('membrane_jax')} "
        f"(git {git('rev-parse', '--short', 'HEAD')}"
        f"{', membrane_jax/ has uncommitted changes' if dirty else ''}), {vers}",
        f"- date: {datetime.datetime.now().isoformat(timespec='seconds')}",
    ]


# --------------------------------------------------------------------------- grid
def axis(name: str, n: int) -> np.ndarray:
    lo, hi = RANGES[name]
    return np.array([math.sqrt(lo * hi)]) if n == 1 else np.geomspace(lo, hi, n)


def build_grid(points: int, minor: int, contacts, prestretch=(1.0,)) -> dict[str, np.ndarray]:
    """The case grid; `prestretch` is its outermost axis (one value: the unstretched map's
    cases, in the same order)."""
    axes = dict(
        E=axis("E", points), depth=axis("depth", points), h0=axis("h0", minor),
        ratio=axis("ratio", minor),
    )  # fmt: skip
    rows = list(
        itertools.product(
            [float(x) for x in prestretch], contacts, (True, False), axes["E"], axes["depth"],
            axes["h0"], axes["ratio"],
        )
    )  # fmt: skip
    cols = list(zip(*rows, strict=True))
    g = dict(
        prestretch=np.array(cols[0], dtype=float), contact=np.array(cols[1]),
        gravity=np.array(cols[2], dtype=bool), E=np.array(cols[3]), depth=np.array(cols[4]),
        h0=np.array(cols[5]), ratio=np.array(cols[6]),
    )  # fmt: skip
    g["Re"] = np.full(len(rows), RE)
    g["a"] = g["ratio"] * RE
    g["rho"] = np.where(g["gravity"], RHO, 0.0)
    g["g"] = np.full(len(rows), G_ACC)
    return g


def flat_tension(prestretch) -> np.ndarray:
    """The flat pre-stretched membrane's tension / C, neo-Hookean: 1 - prestretch^-6 (0
    without pre-stretch), the `T0` that `solve` gives `segments_for`."""
    return 1.0 - np.asarray(prestretch, dtype=float) ** -6


def expected_segments(g) -> np.ndarray | None:
    """Segment count `solve` will pick per case (private helper; grouping only)."""
    try:
        from membrane_jax._solve import segments_for

        C = g["E"] * g["h0"] / 3.0
        G = g["rho"] * g["g"] * g["Re"] ** 2 / C
        T0 = flat_tension(g["prestretch"])
        seg = np.concatenate([
            segments_for(g["a"][m] / g["Re"][m], g["depth"][m] / g["Re"][m], G[m], law, T0=T0[m])
            for law in np.unique(g["contact"]) for m in [g["contact"] == law]])
        order = np.concatenate([np.nonzero(g["contact"] == law)[0] for law in np.unique(g["contact"])])
        seg = seg[np.argsort(order)]
        return np.asarray(seg, dtype=int).reshape(-1)
    except Exception as exc:  # noqa: BLE001 - any change in the private helper
        log(f"warning: cannot group by segment count ({exc!r}); more compilations follow")
        return None


# --------------------------------------------------------------------------- solving
FIELDS = ("result", "iterations", "first_integral_error", "force", "pressure", "edge_angle")
SOLVE_INPUTS = ("E", "h0", "depth", "a", "Re", "rho", "g", "prestretch")  # solve's numbers


def _worker_main(conn) -> None:
    """Subprocess: solve chunks sent over `conn` until None arrives.

    After each chunk (its time already sent), the compiled programs are dropped if the
    process holds many memory mappings (`release_if_crowded`): a worker that has compiled
    many segment counts can otherwise die inside LLVM ("Cannot allocate memory"), the
    per-process mapping limit."""
    while True:
        msg = conn.recv()
        if msg is None:
            return
        contact, kw = msg
        t0 = time.perf_counter()
        try:
            sol = mj.solve(contact=contact, throw=False, **kw)
            jax.block_until_ready(sol.force)
            payload = {k: np.asarray(getattr(sol, k)) for k in FIELDS}
            conn.send(("ok", payload, time.perf_counter() - t0))
        except Exception as exc:  # noqa: BLE001 - reported per chunk
            conn.send(("error", f"{type(exc).__name__}: {exc}", time.perf_counter() - t0))
        release_if_crowded()


class Worker:
    """One solver subprocess at a time. A chunk that runs past its time limit is stopped by
    killing the subprocess (a running XLA computation cannot be interrupted otherwise);
    the next chunk starts a fresh one, which compiles again what it needs."""

    def __init__(self, in_process: bool):
        self.in_process = in_process
        self.proc = None
        self.conn = None
        self.compiled: set = set()
        self.restarts = 0

    def _start(self):
        ctx = multiprocessing.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child,), daemon=True)
        self.proc.start()
        child.close()
        self.compiled = set()

    def run(self, key, contact, kw, limit):
        if self.in_process:
            t0 = time.perf_counter()
            try:
                sol = mj.solve(contact=contact, throw=False, **kw)
                jax.block_until_ready(sol.force)
                self.compiled.add(key)
                return (
                    "ok",
                    {k: np.asarray(getattr(sol, k)) for k in FIELDS},
                    time.perf_counter() - t0,
                )
            except Exception as exc:  # noqa: BLE001
                return "error", f"{type(exc).__name__}: {exc}", time.perf_counter() - t0
        if self.proc is None or not self.proc.is_alive():
            self._start()
        t0 = time.perf_counter()
        self.conn.send((contact, kw))
        if self.conn.poll(limit):
            try:
                status, payload, dt = self.conn.recv()
            except EOFError:
                self.kill()
                return "error", "the solver subprocess died", time.perf_counter() - t0
            if status == "ok":
                self.compiled.add(key)
            return status, payload, dt
        self.kill()
        self.restarts += 1
        return "timeout", None, time.perf_counter() - t0

    def kill(self):
        if self.proc is not None:
            self.proc.kill()
            self.proc.join()
        self.proc = None

    def close(self):
        if self.proc is not None and self.proc.is_alive():
            self.conn.send(None)
            self.proc.join(10)
        self.kill()


def nondimensional(g):
    C = g["E"] * g["h0"] / 3.0
    return C, g["a"] / g["Re"], g["depth"] / g["Re"], g["rho"] * g["g"] * g["Re"] ** 2 / C


def representatives(g, dedupe: bool) -> np.ndarray:
    """Index of the case whose solve stands for each case. `solve` sees only a/Re, d/Re,
    G = rho g Re^2 / C (C = E h0 / 3) and the pre-stretch, and scales force by C Re and P0
    by C / Re, so cases with equal (contact, a/Re, d/Re, G, prestretch) are one computation
    (without gravity, E and h0 drop out entirely)."""
    n = len(g["E"])
    if not dedupe:
        return np.arange(n)
    _, a_nd, delta, G = nondimensional(g)
    first: dict = {}
    rep = np.empty(n, dtype=int)
    for i in range(n):
        key = (
            g["contact"][i], f"{a_nd[i]:.12g}", f"{delta[i]:.12g}", f"{G[i]:.12g}",
            f"{g['prestretch'][i]:.12g}",
        )  # fmt: skip
        rep[i] = first.setdefault(key, i)
    return rep


def solve_all(g, args):
    """Solve every representative case; copy (and rescale) results to its duplicates."""
    n = len(g["E"])
    out = dict(
        result=np.full(n, NOT_RUN, dtype=int), iterations=np.zeros(n, dtype=int),
        first_integral_error=np.full(n, np.nan), force=np.full(n, np.nan),
        pressure=np.full(n, np.nan), edge_angle=np.full(n, np.nan),
        time_per_case_s=np.full(n, np.nan), first_chunk=np.zeros(n, dtype=bool),
    )  # fmt: skip
    seg = expected_segments(g)
    g["segments_expected"] = seg if seg is not None else np.full(n, -1)
    C, a_nd, delta, G = nondimensional(g)
    rep = representatives(g, args.dedupe)
    solve_idx = set(np.unique(rep).tolist())
    # a few duplicates solved on their own too: checks that copying is exact
    dups = np.nonzero(rep != np.arange(n))[0]
    rng = np.random.default_rng(args.seed + 1)
    verify = (
        rng.choice(dups, size=min(args.dedupe_verify, dups.size), replace=False)
        if dups.size
        else []
    )
    solve_idx |= {int(i) for i in verify}
    g["solved_as"] = np.where(np.isin(np.arange(n), list(solve_idx)), np.arange(n), rep)
    # groups = compiled configurations; chunks of one shape per group
    groups = collections.defaultdict(list)
    for i in sorted(solve_idx):
        groups[(g["contact"][i], int(g["segments_expected"][i]))].append(i)
    # A batch runs its lanes in lockstep: its cost is about (most Newton iterations of any
    # lane) x (most ODE steps of any lane) x width, so one chunk never mixes depths (tiny
    # depths need many steps, soft deep cases many iterations); within a depth, by G.
    chunks = []
    for key, idx in groups.items():
        # above --single-above segments one lane per chunk: the lockstep costs (most
        # iterations of any lane) x width, and a single core gains nothing from the width
        width = args.batch if key[1] <= args.single_above else 1
        size = min(width, len(idx))
        runs = collections.defaultdict(list)
        for i in idx:
            runs[f"{delta[i]:.12g}"].append(i)
        for run in runs.values():
            run = sorted(run, key=lambda i: (G[i], a_nd[i], g["prestretch"][i]))
            for start in range(0, len(run), size):
                chunks.append((key, size, np.array(run[start : start + size])))
    # cheap chunks first: by segment count (0 = not attempted, answered at once; the cost of
    # an evaluation grows with the count), deepest first within a count. Slow chunks, and
    # the restarts their time limit causes, come last, and a restart only has to recompile
    # the configuration at hand; a --budget that runs out leaves the costliest unrun.
    chunks.sort(key=lambda c: (c[0][1], -np.min(delta[c[2]])))
    log(
        f"{n} cases, {len(solve_idx)} distinct solves ({n - len(solve_idx)} copies of an identical "
        f"nondimensional problem), {len(groups)} (contact, segments) groups, {len(chunks)} chunks "
        f"of <= {args.batch}"
    )
    n_workers = max(1, int(args.workers))
    workers = [Worker(in_process=args.chunk_timeout <= 0) for _ in range(n_workers)]
    group_times = collections.defaultdict(float)
    first_call_s: dict = {}
    stats_rerun = [0]
    stats_split = [0]
    t_start = time.perf_counter()
    done = [0]
    lock = threading.Lock()
    pending = list(range(len(chunks)))
    claimed: dict = {}  # configuration -> the worker that compiled it first

    def next_chunk(w: int):
        """The next chunk for worker `w`: the first one of a configuration it has compiled,
        else the first one of a configuration no other worker has, else the first left (so
        each configuration is compiled once while there is other work, twice at the end)."""
        with lock:
            if not pending:
                return None
            mine = [j for j in pending if claimed.get(chunks[j][0]) == w]
            free = [j for j in pending if chunks[j][0] not in claimed]
            j = (mine or free or pending)[0]
            claimed.setdefault(chunks[j][0], w)
            pending.remove(j)
            return j

    def run_chunk(worker: Worker, k: int) -> None:
        (contact, N), size, part = chunks[k]
        m = len(part)
        if args.budget > 0 and time.perf_counter() - t_start > 60.0 * args.budget:
            with lock:
                done[0] += m
            return  # stays NOT_RUN
        lanes = np.concatenate([part, np.repeat(part[-1:], size - m)])  # pad: one shape
        kw = {name: g[name][lanes] for name in SOLVE_INPUTS}
        shape_key = (contact, N, size)
        fresh = shape_key not in worker.compiled
        allowance = args.compile_allowance
        # per worker: another worker's first call of the same configuration may not have
        # compiled the second attempts this chunk needs
        own = (id(worker), shape_key)
        # A chunk of several lanes that this worker has compiled before gets 1.5 times that
        # first call as its allowance (past it, the chunk is only split). A single lane gets
        # the full allowance: past it, it is `timed_out`, and it may compile programs that the
        # worker's first call of the configuration did not need (`solve`'s second attempts,
        # its loading path).
        with lock:
            if own in first_call_s and size > 1:  # recompiling after a restart: known cost
                allowance = min(allowance, 1.5 * first_call_s[own])
        # an evaluation at N segments costs ~N/128 times one at 128 (the march is linear
        # in N): the time limit grows with it, so a limit means "too slow" at any N
        limit = args.chunk_timeout * max(1.0, N / 128.0)
        # Every chunk may compile: `solve`'s second attempts (slip from stick, stragglers
        # re-solved apart) compile their programs on first use, inside the call. So the
        # call gets the compile allowance; one that runs past `limit` is run again, warm,
        # in the same worker, and only that run's time counts (past `limit`: timed_out).
        status, payload, dt = worker.run(shape_key, contact, kw, limit + allowance)
        if status == "ok" and fresh:
            with lock:
                first_call_s.setdefault(own, dt)
        rerun = status == "ok" and dt > limit
        if rerun:  # the time kept is the warm re-run's (no compilation in it)
            status, payload, dt = worker.run(shape_key, contact, kw, limit)
            with lock:
                stats_rerun[0] += 1
        if status == "ok":
            for key in FIELDS:
                out[key][part] = np.asarray(payload[key])[:m]
        else:
            out["result"][part] = TIMEOUT if status == "timeout" else EXCEPTION
            log(f"  chunk {status}: {payload if payload else f'over {limit:.0f} s'}")
            if status == "timeout" and size > 1:
                # the lockstep made the chunk as slow as its slowest lane times its width:
                # its lanes are tried again one per chunk, each with the same limit
                with lock:
                    for i in part:
                        chunks.append(((contact, N), 1, np.array([i])))
                        pending.append(len(chunks) - 1)
                    stats_split[0] += m
                    done[0] -= m
                log(f"  its {m} cases are queued again one per chunk")
        out["time_per_case_s"][part] = dt / len(lanes)
        out["first_chunk"][part] = fresh and not rerun
        ok = (out["result"][part] == mj.RESULTS.successful).mean()
        with lock:
            group_times[(contact, N)] += dt
            done[0] += m
            solved = done[0]
        log(
            f"  chunk {k + 1}/{len(chunks)}{f' [worker {workers.index(worker)}]' if n_workers > 1 else ''} "
            f"{contact:5s} N={N:4d} d/Re >= "
            f"{np.min(delta[part]):.2g}: {m} cases{f' (+{size - m} pad)' if size > m else ''} "
            f"in {dt:6.1f} s{' (warm re-run)' if rerun else ' (incl. compile)' if fresh else ''}, success {ok:.0%}; "
            f"{solved}/{len(solve_idx)} solved"
        )

    def drain(w: int) -> None:
        while (k := next_chunk(w)) is not None:
            run_chunk(workers[w], k)

    last_pass = []  # (case, code before, code after, seconds)
    try:
        if n_workers == 1:
            drain(0)
        else:
            threads = [threading.Thread(target=drain, args=(w,)) for w in range(n_workers)]
            for t in threads:
                t.start()
            for t in threads:
                t.join()
        # The last pass, alone: a lane that timed out or whose worker died is solved once
        # more in a fresh subprocess, with no other worker beside it, and only this outcome
        # is kept. A lane timed beside another worker's compilation is not timed on its own
        # (a lane can time out at 30 s warm there and take 2 s alone), and a worker that has
        # compiled many programs can die inside LLVM.
        retry = [int(i) for i in sorted(solve_idx) if out["result"][i] in (TIMEOUT, EXCEPTION)]
        if retry and args.last_pass and args.chunk_timeout > 0:
            for worker in workers:
                worker.close()
            log(f"last pass, alone: {len(retry)} lanes that timed out or whose worker died")
            for i in retry:
                before = int(out["result"][i])
                with lock:
                    chunks.append(((g["contact"][i], int(g["segments_expected"][i])), 1, np.array([i])))
                    done[0] -= 1
                workers[0].close()
                workers[0] = Worker(in_process=False)  # fresh: nothing compiled, not crowded
                t0 = time.perf_counter()
                run_chunk(workers[0], len(chunks) - 1)
                last_pass.append((i, before, int(out["result"][i]), time.perf_counter() - t0))
    finally:
        for worker in workers:
            worker.close()
    # copies: same codes and dimensionless numbers; force scales with C Re, P0 with C / Re
    for i in np.nonzero(g["solved_as"] != np.arange(n))[0]:
        r = g["solved_as"][i]
        for key in ("result", "iterations", "first_integral_error", "edge_angle"):
            out[key][i] = out[key][r]
        out["force"][i] = out["force"][r] * (C[i] * g["Re"][i]) / (C[r] * g["Re"][r])
        out["pressure"][i] = out["pressure"][r] * (C[i] / g["Re"][i]) / (C[r] / g["Re"][r])
        out["time_per_case_s"][i] = 0.0
    verify_rows = []
    for i in verify:
        r = rep[i]
        scale = (C[i] * g["Re"][i]) / (C[r] * g["Re"][r])
        same = out["result"][i] == out["result"][r]
        both = out["result"][i] == mj.RESULTS.successful and same
        diff = abs(out["force"][i] / (out["force"][r] * scale) - 1.0) if both else float("nan")
        verify_rows.append((int(i), int(r), bool(same), diff))
    stats = dict(
        distinct=len(solve_idx), chunks=len(chunks), restarts=sum(w.restarts for w in workers), workers=n_workers,
        timed_out=int((out["result"] == TIMEOUT).sum()), reruns=stats_rerun[0], split=stats_split[0],
        not_run=int((out["result"] == NOT_RUN).sum()), verify=verify_rows, last_pass=last_pass,
        group_times=sorted((c, N, len(groups[(c, N)]), t) for (c, N), t in group_times.items()),
    )  # fmt: skip
    return out, stats


class _Timeout(Exception):
    pass


def _alarm(signum, frame):
    raise _Timeout


def takes_prestretch(fn) -> bool:
    """Whether the SciPy reference accepts `prestretch=` (it is being extended: without it,
    only unstretched cases can be checked)."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):
        return False
    return any(p.name == "prestretch" or p.kind is p.VAR_KEYWORD for p in params)


def cross_check(g, out, k: int, tol: float, timeout: float, seed: int, budget: float):
    from tests.reference_scipy import reference_solve  # test-only dependency (scipy)

    n = len(g["E"])
    res = dict(
        checked=np.zeros(n, dtype=bool), ref_success=np.zeros(n, dtype=bool),
        ref_force=np.full(n, np.nan), ref_pressure=np.full(n, np.nan),
        rel_force_err=np.full(n, np.nan), rel_P0_err=np.full(n, np.nan),
        ref_time_s=np.full(n, np.nan), ref_note=np.full(n, "", dtype=object),
        ref_prestretch=takes_prestretch(reference_solve),
    )  # fmt: skip
    solved = g["solved_as"] == np.arange(n)  # copies would repeat their representative's check
    checkable = solved if res["ref_prestretch"] else solved & (g["prestretch"] == 1.0)
    if not res["ref_prestretch"] and (g["prestretch"] != 1.0).any():
        log("  reference_solve takes no prestretch=: only unstretched successes are checked")
    ok = np.nonzero((out["result"] == mj.RESULTS.successful) & checkable)[0]
    if not k or not ok.size:
        return res
    # unstretched cases call it as before (a reference without the keyword works there)
    stretch = (
        (lambda i: {"prestretch": float(g["prestretch"][i])})
        if res["ref_prestretch"]
        else (lambda i: {})
    )
    pick = np.random.default_rng(seed).choice(ok, size=min(k, ok.size), replace=False)
    use_alarm = hasattr(signal, "SIGALRM") and timeout > 0
    if use_alarm:
        old = signal.signal(signal.SIGALRM, _alarm)
    t_all = time.perf_counter()
    try:
        for j, i in enumerate(pick):
            if budget > 0 and time.perf_counter() - t_all > budget:
                log(f"  SciPy budget of {budget:g} s spent: {len(pick) - j} checks skipped")
                break
            res["checked"][i] = True
            t0 = time.perf_counter()
            try:
                if use_alarm:
                    signal.setitimer(signal.ITIMER_REAL, timeout)
                r = reference_solve(
                    g["E"][i], g["h0"][i], g["depth"][i], g["contact"][i], g["a"][i], g["Re"][i],
                    g["rho"][i], g["g"][i], tol=tol, **stretch(i),
                )  # fmt: skip
            except _Timeout:
                r = None
                res["ref_note"][i] = f"timeout {timeout:g} s"
            finally:
                if use_alarm:
                    signal.setitimer(signal.ITIMER_REAL, 0)
            res["ref_time_s"][i] = time.perf_counter() - t0
            if r is not None:
                res["ref_success"][i] = bool(r["success"])
                res["ref_force"][i], res["ref_pressure"][i] = r["force"], r["pressure"]
                if r["success"]:
                    res["rel_force_err"][i] = abs(out["force"][i] / r["force"] - 1.0)
                    res["rel_P0_err"][i] = abs(out["pressure"][i] / r["pressure"] - 1.0)
                else:
                    res["ref_note"][i] = (
                        "reference folded"
                        if r.get("folded")
                        else f"reference tol met {r.get('tol_met')}"
                    )
            log(
                f"  check {j + 1}/{len(pick)}: {g['contact'][i]} E={g['E'][i]:.3g} "
                f"d={g['depth'][i]:.3g} "
                f"h0={g['h0'][i]:.3g} a/Re={g['ratio'][i]:.3g} rho={g['rho'][i]:g} "
                f"prestretch={g['prestretch'][i]:g}: "
                f"force err {res['rel_force_err'][i]:.1e} ({res['ref_time_s'][i]:.1f} s) "
                f"{res['ref_note'][i]}"
            )
    finally:
        if use_alarm:
            signal.signal(signal.SIGALRM, old)
    return res


# --------------------------------------------------------------------------- outputs
def write_csv(path, g, out, chk):
    # The case's inputs at full precision (shortest round-trip repr): near the fold a
    # relative change of 1e-6 in h0 can change the outcome, so a case re-solved from the
    # CSV is the same case.
    def num(v, spec):
        return format(float(v), spec)

    with open(path, "w", newline="") as fh:
        w = None
        for i in range(len(g["E"])):
            code = int(out["result"][i])
            c = bool(chk["checked"][i])
            row = {
                "contact": g["contact"][i],
                "gravity": "on" if g["gravity"][i] else "off",
                "E": repr(float(g["E"][i])),
                "depth": repr(float(g["depth"][i])),
                "h0": repr(float(g["h0"][i])),
                "a": repr(float(g["a"][i])),
                "Re": repr(float(g["Re"][i])),
                "a_over_Re": repr(float(g["ratio"][i])),
                "prestretch": repr(float(g["prestretch"][i])),
                "rho": num(g["rho"][i], "g"),
                "g": num(g["g"][i], "g"),
                "segments_expected": int(g["segments_expected"][i]),
                "solved_as": int(g["solved_as"][i]),
                "success": code == mj.RESULTS.successful,
                "result": code,
                "result_name": name_of(code),
                "class": class_of(code),
                "message": message_of(code),
                "iterations": int(out["iterations"][i]),
                "first_integral_error": num(out["first_integral_error"][i], ".3e"),
                "force": num(out["force"][i], ".12g"),
                "pressure": num(out["pressure"][i], ".12g"),
                "edge_angle": num(out["edge_angle"][i], ".8g"),
                "time_per_case_s": num(out["time_per_case_s"][i], ".4g"),
                "chunk_compiled": bool(out["first_chunk"][i]),
                "checked": c,
                "ref_success": bool(chk["ref_success"][i]) if c else "",
                "ref_force": num(chk["ref_force"][i], ".12g") if c else "",
                "ref_pressure": num(chk["ref_pressure"][i], ".12g") if c else "",
                "rel_force_err": num(chk["rel_force_err"][i], ".3e") if c else "",
                "rel_P0_err": num(chk["rel_P0_err"][i], ".3e") if c else "",
                "ref_time_s": num(chk["ref_time_s"][i], ".3g") if c else "",
                "ref_note": chk["ref_note"][i],
            }
            if w is None:
                w = csv.DictWriter(fh, fieldnames=list(row))
                w.writeheader()
            w.writerow(row)


def rng_str(v, spec: str = ".3g") -> str:
    v = np.asarray(v, dtype=float)
    lo, hi = v.min(), v.max()
    return f"{lo:{spec}}" if lo == hi else f"{lo:{spec}} - {hi:{spec}}"


def stretched(g) -> bool:
    """Whether the grid has a pre-stretch other than none (the unstretched map's text
    leaves it out)."""
    return bool((np.asarray(g["prestretch"]) != 1.0).any())


def case_str(g, i) -> str:
    return (
        f"{g['contact'][i]}, gravity {'on' if g['gravity'][i] else 'off'}, E = {g['E'][i]:.3g} Pa, "
        f"depth = {g['depth'][i]:.3g} m, h0 = {g['h0'][i]:.3g} m, a/Re = {g['ratio'][i]:.3g}"
        + (f", prestretch = {g['prestretch'][i]:.4g}" if stretched(g) else "")
    )


def _ladder_limit() -> str:
    """The solver's limit on the decay number, read from its private constants (text only)."""
    try:
        from membrane_jax._batch import MAX_DECAY_NUMBER, MAX_FIRST_SEGMENTS

        return f"{MAX_DECAY_NUMBER:.0f}, beyond {MAX_FIRST_SEGMENTS} segments"
    except ImportError:
        return "the solver's limit"


def last_pass_lines(g, rows, args) -> list[str]:
    """The last pass's table: each lane that timed out or whose worker died, solved again
    at the end in a fresh subprocess with no other worker running."""
    if not args.last_pass or args.chunk_timeout <= 0:
        return ["No last pass (`--no-last-pass`, or solved in this process).", ""]
    if not rows:
        return ["Last pass: no lane timed out and no worker died, so none was solved again.", ""]
    L = [
        f"**Last pass, alone:** the {len(rows)} lanes that timed out or whose worker died, each "
        "solved again at the end in a fresh subprocess with no other worker running (same limits; "
        "only this outcome is kept):",
        "",
        "| case | before | last pass | time (s, incl. compile) |",
        "|---|---|---|---|",
    ]
    for i, before, after, dt in rows:
        L.append(f"| {case_str(g, i)} | `{name_of(before)}` | `{name_of(after)}` | {dt:.1f} |")
    return L + [""]


def summary(g, out, chk, args, stats, wall, png) -> list[str]:
    group_times = stats["group_times"]
    n = len(g["E"])
    codes = out["result"]
    ok = codes == mj.RESULTS.successful
    folded = codes == mj.RESULTS.edge_folded
    numerical = ~ok & ~folded
    L = ["# Stability map: cold-start solves over the grid", ""]
    L += args.machine  # taken when the run started (its commit, load and date)
    L += [
        f"- command: `python benchmarks/stability_map.py {' '.join(args.argv)}`",
        f"- wall time: {wall:.0f} s (solves incl. compilation "
        f"{sum(t for *_, t in group_times):.0f} s)",
        "",
        "Grid (log-spaced): E " + ", ".join(f"{x:.3g}" for x in np.unique(g["E"])) + " Pa; depth "
        + ", ".join(f"{x:.3g}" for x in np.unique(g["depth"])) + " m; h0 "
        + ", ".join(f"{x:.3g}" for x in np.unique(g["h0"])) + " m; a/Re "
        + ", ".join(f"{x:.3g}" for x in np.unique(g["ratio"]))
        + (
            "; prestretch " + ", ".join(f"{x:.4g}" for x in dict.fromkeys(g["prestretch"]))
            + " (equibiaxial, before clamping; flat tension C (1 - prestretch^-6))"
            if stretched(g)
            else ""
        )
        + f" with **Re fixed at {RE * 1e3:g} mm and a = (a/Re) Re varied** (every depth <= 20 mm "
        f"stays below Re); contact {', '.join(dict.fromkeys(g['contact']))}; gravity on (rho = "
        f"{RHO:g} kg/m^3, g = {G_ACC} m/s^2) and off (rho = 0). {n} cases, every one a cold start "
        "with the default settings of `solve` (solver, rtol, segment count chosen per case), "
        f"solved in batches of <= {args.batch} with `throw=False`.",
        "",
        f"**Distinct solves: {stats['distinct']}.** `solve` sees only a/Re, d/Re, the gravity "
        "number G = rho g Re^2 / C (C = E h0 / 3) and the pre-stretch, and scales the force by "
        "C Re and P0 by C / Re, so cases with equal (contact, a/Re, d/Re, G, prestretch) are one "
        "computation (without gravity E and h0 drop out); "
        + (
            "each is solved once and its result copied, force and P0 rescaled (column "
            "`solved_as`). "
            if args.dedupe
            else "`--no-dedupe`: every case solved. "
        )
        + (
            f"Copying checked on {len(stats['verify'])} duplicates solved on their own: same "
            f"code in {sum(v[2] for v in stats['verify'])}, largest relative force difference "
            f"{np.nanmax([v[3] for v in stats['verify']] + [0.0]):.1e}."
            if stats["verify"]
            else ""
        ),
        "",
        f"Chunks: {stats['chunks']} ({'one solver subprocess' if stats['workers'] == 1 else str(stats['workers']) + ' solver subprocesses side by side, each taking the next chunk of a configuration it has compiled when there is one (solve times below are summed over them)'}; a chunk gets {args.chunk_timeout:g} s "
        f"x max(1, N/128) at N segments, +{args.compile_allowance:g} s as it may compile; one "
        f"past the first limit is run again warm ({stats['reruns']} were), and past it again "
        f"its lanes are tried once more one per chunk ({stats['split']} cases were; one lane per chunk throughout above {args.single_above} segments) and a single lane past it is `timed_out`): {stats['timed_out']} cases timed out, "
        f"{stats['restarts']} subprocess restarts, {stats['not_run']} cases not run (budget {args.budget:g} min).",
        "",
        *last_pass_lines(g, stats["last_pass"], args),
        "**Classification.** `edge_folded` (code 3: the meridian angle reaches pi/2, the membrane "
        "folds over the punch) is the model's own limit. **Every other failure is numerical** (a "
        "limit of this solver, not of the model) - including `no_convergence_steep` (no "
        "convergence "
        "while the edge angle approached pi/2: probably near the fold, but not shown to be outside "
        "the model) and `boundary_layer_too_thin` (not attempted: the gravity boundary layer is "
        f"too thin for the segment ladder: k (Re - a)/Re > {_ladder_limit()}).",
        "",
        f"Overall: **{ok.sum()}/{n} successful ({ok.mean():.1%})**, {folded.sum()} folded (model "
        f"limit), **{numerical.sum()} numerical failures**; success within the model (folded cases "
        f"excluded): {ok.sum()}/{n - folded.sum()} ({ok.sum() / max(1, n - folded.sum()):.1%}).",
        "",
        "## By result code",
        "",
        "| code | name | class | cases | share | message |",
        "|---|---|---|---|---|---|",
    ]  # fmt: skip
    for code, cnt in sorted(collections.Counter(codes.tolist()).items()):
        L.append(
            f"| {code} | `{name_of(code)}` | {class_of(code).replace('_', ' ')} | {cnt} | "
            f"{cnt / n:.1%} | {message_of(code)} |"
        )
    present = sorted(set(codes.tolist()) - {mj.RESULTS.successful})
    shown = [c for c in present if c != mj.RESULTS.edge_folded]

    def head(*labels) -> list[str]:
        return [
            "| " + " | ".join(labels) + " | cases | success | folded (model) | numerical | "
            + " | ".join(f"`{name_of(c)}`" for c in shown)
            + " | worst first-integral error | solve time incl. compile (s) |",
            "|---" * (len(labels) + 6 + len(shown)) + "|",
        ]  # fmt: skip

    def row(sel, *labels) -> str:
        fi = out["first_integral_error"][sel & ok]
        t = np.nansum(out["time_per_case_s"][sel])
        return (
            "| " + " | ".join(labels) + f" | {sel.sum()} | {(sel & ok).sum()} "
            f"({(sel & ok).sum() / sel.sum():.0%}) | {(sel & folded).sum()} | "
            f"{(sel & numerical).sum()} | "
            + " | ".join(str((sel & (codes == c)).sum()) for c in shown)
            + f" | {np.max(fi) if fi.size else float('nan'):.1e} | {t:.0f} |"
        )

    L += ["", "## By contact law and gravity", "", *head("contact", "gravity")]
    for contact in dict.fromkeys(g["contact"]):
        for grav in (True, False):
            sel = (g["contact"] == contact) & (g["gravity"] == grav)
            if sel.any():
                L.append(row(sel, contact, "on" if grav else "off"))
    if stretched(g):
        L += ["", "## By pre-stretch", "", *head("prestretch", "contact", "gravity")]
        for lam in dict.fromkeys(g["prestretch"]):
            sel = g["prestretch"] == lam
            L.append(row(sel, f"**{lam:.4g}**", "all", "all"))
            for contact in dict.fromkeys(g["contact"]):
                for grav in (True, False):
                    part = sel & (g["contact"] == contact) & (g["gravity"] == grav)
                    if part.any():
                        L.append(row(part, f"{lam:.4g}", contact, "on" if grav else "off"))
    L += ["", "Time per group (first chunk includes compilation):", ""]
    L += [f"- {c}, {N} segments: {m} cases, {t:.1f} s" for c, N, m, t in group_times]
    # accuracy among successes
    L += ["", "## Accuracy where it succeeds", ""]
    if ok.any():
        fi = np.where(ok, out["first_integral_error"], -np.inf)
        i = int(np.argmax(fi))
        L.append(
            f"- first integral: worst {fi[i]:.2e} ({case_str(g, i)}), median "
            f"{np.median(out['first_integral_error'][ok]):.1e}"
        )
        L.append(
            f"- Newton iterations (all continuation steps): median "
            f"{np.median(out['iterations'][ok]):.0f}, max {out['iterations'][ok].max()}"
        )
    checked = chk["checked"]
    good = checked & chk["ref_success"]
    if stretched(g) and not chk.get("ref_prestretch", True):
        L.append(
            "- against SciPy: **not available for prestretch != 1** (`tests/reference_scipy.py` "
            "`reference_solve` takes no `prestretch=` yet): only unstretched successes were checked"
        )
    if checked.any():
        L.append(
            f"- against SciPy solve_bvp (tol {args.ref_tol:g}) on {checked.sum()} random successes "
            f"(seed {args.seed}): reference converged on {good.sum()}"
        )
        if good.any():
            e = np.where(good, chk["rel_force_err"], -np.inf)
            i = int(np.argmax(e))
            L.append(
                f"- **worst relative force disagreement {e[i]:.2e}** ({case_str(g, i)}); median "
                f"{np.median(chk['rel_force_err'][good]):.1e}; worst P0 disagreement "
                f"{np.nanmax(chk['rel_P0_err'][good]):.2e}"
            )
        for i in np.nonzero(checked & ~chk["ref_success"])[0]:
            L.append(f"- reference not converged ({chk['ref_note'][i]}): {case_str(g, i)}")
    # failures by reason
    L += ["", "## Failures by reason", ""]
    if not present:
        L.append("None.")
    for code in present:
        sel = codes == code
        kind = "model limit" if code == mj.RESULTS.edge_folded else "numerical"
        per = collections.Counter(
            f"{c}/{'on' if gr else 'off'}"
            for c, gr in zip(g["contact"][sel], g["gravity"][sel], strict=True)
        )
        L += [
            f"### `{name_of(code)}` (code {code}, {kind}): {sel.sum()} cases",
            "",
            f"- {message_of(code)}",
            f"- contact/gravity: {', '.join(f'{k} {v}' for k, v in sorted(per.items()))}",
            f"- E {rng_str(g['E'][sel])} Pa; depth {rng_str(g['depth'][sel])} m; h0 "
            f"{rng_str(g['h0'][sel])} m; a/Re {rng_str(g['ratio'][sel])}; depth/Re "
            f"{rng_str(g['depth'][sel] / g['Re'][sel])}"
            + (f"; prestretch {rng_str(g['prestretch'][sel], '.4g')}" if stretched(g) else ""),
        ]
        if stretched(g):
            per_lam = collections.Counter(g["prestretch"][sel].tolist())
            L.append(
                "- by prestretch [cases]: "
                + "; ".join(f"{lam:.4g} [{per_lam.get(lam, 0)}]" for lam in dict.fromkeys(g["prestretch"]))
            )
        cells = collections.Counter(zip(g["E"][sel], g["depth"][sel], strict=True))
        L.append(
            "- (E, depth) cells [cases]: "
            + "; ".join(f"({E:.3g}, {d:.3g}) [{m}]" for (E, d), m in sorted(cells.items()))
        )
        L.append("")
    L += [f"![stability map]({os.path.basename(png)})", ""]
    return L


def plot_map(g, out, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    Es, ds = np.unique(g["E"]), np.unique(g["depth"])

    def edges(v):
        if len(v) == 1:
            return np.array([v[0] / 3, v[0] * 3])
        lv = np.log10(v)
        mid = (lv[1:] + lv[:-1]) / 2
        return 10 ** np.concatenate([[2 * lv[0] - mid[0]], mid, [2 * lv[-1] - mid[-1]]])

    cats = list(COLOURS) + ["other"]
    cmap = ListedColormap([COLOURS.get(c, "#000000") for c in cats])
    contacts = list(dict.fromkeys(g["contact"]))
    fig, axes = plt.subplots(
        len(contacts), 2, figsize=(11, 4.6 * len(contacts)), squeeze=False, sharex=True, sharey=True
    )
    annotate = len(Es) * len(ds) <= 225
    for r, contact in enumerate(contacts):
        for c, grav in enumerate((True, False)):
            ax = axes[r][c]
            Z = np.full((len(ds), len(Es)), np.nan)
            for iE, E in enumerate(Es):
                for id_, d in enumerate(ds):
                    sel = (
                        (g["contact"] == contact)
                        & (g["gravity"] == grav)
                        & (g["E"] == E)
                        & (g["depth"] == d)
                    )
                    codes = out["result"][sel]
                    if not codes.size:
                        continue
                    fails = [name_of(x) for x in codes if x != mj.RESULTS.successful]
                    top = collections.Counter(fails).most_common(1)[0][0] if fails else "successful"
                    Z[id_, iE] = cats.index(top) if top in cats else len(cats) - 1
                    if annotate:
                        ax.text(
                            E, d, f"{len(codes) - len(fails)}/{len(codes)}", ha="center",
                            va="center", fontsize=6, color="white",
                        )  # fmt: skip
            ax.pcolormesh(edges(Es), edges(ds), Z, cmap=cmap, vmin=-0.5, vmax=len(cats) - 0.5)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_title(f"{contact}, gravity {'on' if grav else 'off'}")
            ax.set_xlabel("E (Pa)")
            ax.set_ylabel("depth (m)")
    used = {name_of(x) for x in out["result"]}
    handles = [Patch(color=COLOURS.get(k, "#000000"), label=k) for k in cats if k in used]
    handles += [Patch(color="#000000", label=k) for k in sorted(used - set(cats))]
    fig.legend(handles=handles, loc="lower center", ncol=4, fontsize=8)
    lams = list(dict.fromkeys(g["prestretch"].tolist()))
    over = "prestretch x h0 x a/Re" if len(lams) > 1 else "h0 x a/Re"
    which = (
        f" (prestretch {', '.join(f'{x:.4g}' for x in lams)}"
        + (", aggregated" if len(lams) > 1 else "")
        + ")"
        if stretched(g)
        else ""
    )
    fig.suptitle(
        f"Cold-start outcome over {over} per (E, depth) cell{which}: colour = most frequent "
        "failure (green: all succeeded), text = successes/cases;\nedge_folded = model limit, "
        "every other failure numerical",
        fontsize=9,
    )
    fig.tight_layout(rect=(0, 0.06, 1, 0.95))
    fig.savefig(path, dpi=120)
    plt.close(fig)


# --------------------------------------------------------------------------- cross-check
CROSSCHECK_HEADER = (
    "| contact | gravity | E (Pa) | depth (m) | h0 (m) | a/Re | prestretch | segments | outcome "
    "| force error | P0 error | Fm/F | Fm error | edge angle error | membrane_jax (s) | solve_bvp (s) "
    "| ref. tol met |"
)
CROSSCHECK_COLUMNS = 17  # rows written before the prestretch column have 16 (prestretch 1)


def crosscheck_cases(path: str, min_segments: int) -> list[dict]:
    """The successes of a map's CSV that were solved on at least `min_segments` segments
    (copies of an identical nondimensional problem left out), inputs at full precision."""
    cases = []
    with open(path, newline="") as fh:
        for i, row in enumerate(csv.DictReader(fh)):
            if row["result_name"] != "successful" or int(row["solved_as"]) != i:
                continue
            if int(row["segments_expected"]) < min_segments:
                continue
            cases.append(dict(
                contact=row["contact"], gravity=row["gravity"], segments=int(row["segments_expected"]),
                E=float(row["E"]), depth=float(row["depth"]), h0=float(row["h0"]), a=float(row["a"]),
                Re=float(row["Re"]), rho=float(row["rho"]), g=float(row["g"]),
                ratio=float(row["a_over_Re"]), prestretch=float(row.get("prestretch") or 1.0),
            ))  # fmt: skip
    return cases


def _crosscheck_key(c: dict) -> tuple[str, ...]:
    return (c["contact"], c["gravity"], f"{c['E']:.6g}", f"{c['depth']:.6g}", f"{c['h0']:.6g}",
            f"{c['ratio']:.6g}", f"{c['prestretch']:.6g}")  # fmt: skip


def _relative_errors(sol, ref) -> tuple[float, float, float, float]:
    """Relative differences of force, P0, membrane force and edge angle."""
    return (
        abs(float(sol.force) / ref["force"] - 1.0),
        abs(float(sol.pressure) / ref["pressure"] - 1.0),
        abs(float(sol.force_membrane) / ref["force_membrane"] - 1.0),
        abs(float(sol.edge_angle) / ref["alpha0"] - 1.0),
    )


def crosscheck(args) -> int:
    """`--crosscheck`: re-solve the thin-layer successes of a map's CSV with the current
    solver (cold start, the segment count it picks) and with SciPy `solve_bvp`
    (`tests/reference_scipy.py`, tol `--crosscheck-tol`, 4001 initial nodes), and write the
    relative errors of the force, P0, the membrane force `Fm` and the edge angle.

    Rows are written as they finish (a stopped run keeps what it did; `--resume` keeps the
    rows already written and solves the rest). Where `solve_bvp` meets only a looser
    tolerance, the row shows the differences from that looser solution, marked, and it is
    summarised apart, not counted as compared."""
    from tests.reference_scipy import reference_solve  # test-only dependency (scipy)

    source = args.crosscheck or os.path.join(args.out, "stability_map.csv")
    cases = crosscheck_cases(source, args.crosscheck_segments)
    # a pre-stretched map's cross-check has its own file, like the map
    stem = "stability_map_prestretch" if any(c["prestretch"] != 1.0 for c in cases) else "stability_map"
    out_path = os.path.join(args.out, f"{stem}_crosscheck.md")
    cases = cases[: args.limit]
    ref_prestretch = takes_prestretch(reference_solve)
    if not ref_prestretch and any(c["prestretch"] != 1.0 for c in cases):
        log("reference_solve takes no prestretch=: the pre-stretched cases get no reference")
    log(f"{len(cases)} cases from {source} (successes at >= {args.crosscheck_segments} segments)")
    head = [
        "# Stability map cross-check: membrane_jax against SciPy `solve_bvp`",
        "",
        *args.machine,
        f"- command: `python benchmarks/stability_map.py {' '.join(args.argv)}`",
        f"- cases: the successes of `{os.path.relpath(source, ROOT)}` at >= {args.crosscheck_segments} "
        f"shooting segments, re-solved cold; reference `tests/reference_scipy.py`, tol "
        f"{args.crosscheck_tol:g}, 4001 initial nodes, at most {args.crosscheck_timeout:g} s per case. "
        "Times include compilation (the first case of each configuration compiles).",
        "",
        "`Fm/F` is the membrane's share of the force (the rest, `pi a^2 (P0 + rho g d)`, is the "
        "liquid's): where it is small the force error says little about the membrane, so the "
        "membrane force `Fm` and the edge angle are compared on their own.",
        "",
        CROSSCHECK_HEADER,
        "|---" * CROSSCHECK_COLUMNS + "|",
    ]
    rows: list[str] = []
    compared: list[tuple[float, ...]] = []
    loose: list[tuple[float, ...]] = []
    done: set = set()
    if args.resume and os.path.exists(out_path):
        with open(out_path) as fh:
            for line in fh:
                cells = [c.strip() for c in line.strip().strip("|").split("|")]
                if len(cells) not in (CROSSCHECK_COLUMNS - 1, CROSSCHECK_COLUMNS) or cells[0] not in CONTACTS:
                    continue
                if len(cells) == CROSSCHECK_COLUMNS - 1:  # written before the prestretch column
                    cells.insert(6, "1")
                    line = "| " + " | ".join(cells) + " |"
                rows.append(line.rstrip("\n"))
                done.add((cells[0], cells[1], *(f"{float(x):.6g}" for x in cells[2:7])))
                errs = tuple(float(cells[i]) for i in (9, 10, 12, 13)) if cells[9] not in ("-", "failed") else ()
                if cells[8] == "successful":
                    compared.append(errs)
                elif cells[8].startswith("successful (reference at tol"):
                    loose.append(errs)
        log(f"{len(rows)} rows kept from {out_path}")

    def write() -> None:
        tail = [""]
        if compared:
            e = np.array(compared)
            tail.append(
                f"- {len(compared)} compared (both successful): force error worst {e[:, 0].max():.1e}, "
                f"median {np.median(e[:, 0]):.1e}; P0 worst {e[:, 1].max():.1e}; Fm worst "
                f"{e[:, 2].max():.1e}; edge angle worst {e[:, 3].max():.1e}; "
                f"{int((e[:, 0] > 1e-8).sum())} above 1e-8 in the force"
            )
        if loose:
            e = np.array(loose)
            tail.append(
                f"- {len(loose)} against a reference that met only a looser tolerance (not counted as "
                f"compared): force error worst {e[:, 0].max():.1e}, P0 worst {e[:, 1].max():.1e}"
            )
        tail.append(f"- {len(rows)} of {len(cases)} cases done")
        os.makedirs(os.path.dirname(out_path) or ".", exist_ok=True)
        with open(out_path, "w") as fh:
            fh.write("\n".join(head + rows + tail) + "\n")

    use_alarm = hasattr(signal, "SIGALRM") and args.crosscheck_timeout > 0
    for c in cases:
        if _crosscheck_key(c) in done:
            continue
        kw = {k: c[k] for k in ("E", "h0", "depth", "a", "Re", "rho", "g")}
        t0 = time.perf_counter()
        sol = mj.solve(contact=c["contact"], throw=False, prestretch=c["prestretch"], **kw)
        jax.block_until_ready(sol.force)
        t1 = time.perf_counter()
        old = signal.signal(signal.SIGALRM, _alarm) if use_alarm else None
        try:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, args.crosscheck_timeout)
            if ref_prestretch:
                kw_ref = dict(kw, prestretch=c["prestretch"])
            elif c["prestretch"] == 1.0:
                kw_ref = kw  # a reference without the keyword: unstretched cases only
            else:
                kw_ref = None
            ref = (
                reference_solve(contact=c["contact"], tol=args.crosscheck_tol, n_nodes=4001, **kw_ref)
                if kw_ref is not None
                else dict(success=False, tol_met=None)
            )
        except _Timeout:
            ref = dict(success=False, tol_met=None, timed_out=True)
        finally:
            if use_alarm:
                signal.setitimer(signal.ITIMER_REAL, 0)
                signal.signal(signal.SIGALRM, old)
        t2 = time.perf_counter()
        ok = bool(sol.success)
        outcome = name_of(int(sol.result))
        tol_met = ref.get("tol_met")
        if ok and ref["success"]:
            errs = _relative_errors(sol, ref)
            compared.append(errs)
        elif ok and tol_met is not None and math.isfinite(tol_met) and not ref.get("folded", False):
            errs = _relative_errors(sol, ref)
            loose.append(errs)
            outcome += f" (reference at tol {tol_met:.0e} only)"
        else:
            errs = ()
            if ok:
                outcome += " (solve_bvp past the time limit)" if ref.get("timed_out") else " (no reference)"
        if errs:
            eF, eP, eM, eA = errs
            share = float(sol.force_membrane) / float(sol.force)
            cells = f"{eF:.1e} | {eP:.1e} | {share:.1e} | {eM:.1e} | {eA:.1e}"
        else:
            cells = "- | - | - | - | -" if ok else "failed | failed | - | - | -"
        met = "none" if tol_met is None else f"{tol_met:.0e}"
        rows.append(
            f"| {c['contact']} | {c['gravity']} | {c['E']:.6g} | {c['depth']:.6g} | {c['h0']:.6g} | "
            f"{c['ratio']:.6g} | {c['prestretch']:.6g} | {c['segments']} | {outcome} | {cells} | {t1 - t0:.1f} | {t2 - t1:.1f} | {met} |"
        )
        log(rows[-1])
        write()
    write()
    log(f"wrote {out_path}")
    return 0


# --------------------------------------------------------------------------- main
def build_parser() -> argparse.ArgumentParser:
    """The command line (its defaults are the harness's settings)."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--quick", action="store_true", help="smoke run: 2x2x1x1 grid (16 cases), 2 checks"
    )
    parser.add_argument("--points", type=int, default=7, help="grid points for E and for depth")
    parser.add_argument("--minor-points", type=int, default=3, help="grid points for h0 and a/Re")
    parser.add_argument("--contacts", nargs="+", default=list(CONTACTS))
    parser.add_argument(
        "--prestretch", nargs="+", type=float, default=[1.0], metavar="LAM",
        help="equibiaxial pre-stretch values, 1 <= LAM <= 3: a grid axis (default 1: none); "
        "anything else writes stability_map_prestretch.*",
    )  # fmt: skip
    parser.add_argument("--batch", type=int, default=4, help="lanes per batched solve")
    parser.add_argument(
        "--workers", type=int, default=1,
        help="solver subprocesses side by side (one per core at most; needs --chunk-timeout > 0)",
    )  # fmt: skip
    parser.add_argument(
        "--chunk-timeout",
        type=float,
        default=30.0,
        help="s per chunk (x N/128 above 128 segments) before its subprocess is stopped (<= 0: solve in this process, no limit)",
    )
    parser.add_argument(
        "--single-above", type=int, default=1024,
        help="one lane per chunk above this many segments (the lockstep's width buys nothing on a CPU core)",
    )  # fmt: skip
    parser.add_argument(
        "--compile-allowance", type=float, default=240.0, help="extra s for a chunk that compiles"
    )
    parser.add_argument(
        "--no-last-pass", dest="last_pass", action="store_false",
        help="keep a timed-out or died lane's first outcome (default: solve it again at the end, alone)",
    )  # fmt: skip
    parser.add_argument(
        "--budget", type=float, default=12.0, help="minutes for the solves (0: none); rest not run"
    )
    parser.add_argument(
        "--no-dedupe", dest="dedupe", action="store_false", help="solve identical problems again"
    )
    parser.add_argument("--dedupe-verify", type=int, default=4, help="duplicates solved anyway")
    parser.add_argument("--check", type=int, default=30, help="random successes checked vs SciPy")
    parser.add_argument("--ref-tol", type=float, default=1e-10)
    parser.add_argument("--ref-timeout", type=float, default=30.0, help="s per SciPy check")
    parser.add_argument("--ref-budget", type=float, default=180.0, help="s for all SciPy checks")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=os.path.join(ROOT, "benchmarks", "results"))
    cross = parser.add_argument_group("cross-check of the thin layers against solve_bvp")
    cross.add_argument(
        "--crosscheck", nargs="?", const="", default=None, metavar="CSV",
        help="instead of solving the grid, re-solve the successes of a map's CSV (default: "
        "OUT/stability_map.csv) on many segments and compare them with SciPy solve_bvp",
    )  # fmt: skip
    cross.add_argument("--crosscheck-segments", type=int, default=2048,
                       help="only cases solved on at least this many segments")
    cross.add_argument("--crosscheck-tol", type=float, default=1e-9, help="solve_bvp tolerance")
    cross.add_argument("--crosscheck-timeout", type=float, default=600.0, help="s per solve_bvp reference")
    cross.add_argument("--limit", type=int, default=None, help="only the first N cases")
    cross.add_argument("--resume", action="store_true", help="keep the rows already written")
    return parser


def main(argv=None) -> int:
    parser = build_parser()
    argv = sys.argv[1:] if argv is None else list(argv)
    args = parser.parse_args(argv)
    args.argv = argv
    if args.workers < 1 or (args.workers > 1 and args.chunk_timeout <= 0):
        parser.error(
            f"--workers {args.workers}: must be >= 1, and 1 when --chunk-timeout <= 0 "
            "(in-process solving)"
        )
    bad = [x for x in args.prestretch if not (math.isfinite(x) and 1.0 <= x <= 3.0)]
    if bad:
        parser.error(
            f"--prestretch {' '.join(f'{x:g}' for x in bad)}: each value must be finite and "
            "1 <= LAM <= 3 (1: no pre-stretch)"
        )
    args.prestretch = list(dict.fromkeys(args.prestretch))  # a value given twice: one axis value
    if args.crosscheck is not None:
        args.machine = machine_lines()
        return crosscheck(args)
    if args.quick:
        args.points, args.minor_points, args.check, args.dedupe_verify = 2, 1, 2, 1
        args.budget = min(args.budget, 6.0)
    # a pre-stretched map has its own files: the unstretched map's are not overwritten
    stem = "stability_map" + ("_prestretch" if args.prestretch != [1.0] else "")
    stem += "_quick" if args.quick else ""
    os.makedirs(args.out, exist_ok=True)
    paths = {ext: os.path.join(args.out, f"{stem}.{ext}") for ext in ("csv", "md", "png")}
    # The machine, versions, commit and date as the run starts: a commit made during a
    # long run must not be named.
    args.machine = machine_lines()
    for line in args.machine:
        print(line)
    t_start = time.perf_counter()
    g = build_grid(args.points, args.minor_points, args.contacts, args.prestretch)
    out, stats = solve_all(g, args)
    log(f"solves done; cross-checking {args.check} random successes against SciPy solve_bvp")
    chk = cross_check(
        g, out, args.check, args.ref_tol, args.ref_timeout, args.seed, args.ref_budget
    )
    wall = time.perf_counter() - t_start
    write_csv(paths["csv"], g, out, chk)
    plot_map(g, out, paths["png"])
    lines = summary(g, out, chk, args, stats, wall, paths["png"])
    with open(paths["md"], "w") as fh:
        fh.write("\n".join(lines))
    print()
    print("\n".join(lines))
    log(f"wrote {', '.join(paths.values())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
