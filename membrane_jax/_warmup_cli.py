"""The `membrane-jax warmup` subcommand: compile the common programs into the cache.

Run once after installing: every later process finds these programs in the persistent
compilation cache (`_cache`) instead of compiling them, and their traced form in its
`programs/` (`_programs`) instead of tracing them. Refused (exit code 2) when the
cache is off, since the programs would be compiled only to be thrown away.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from typing import Any

from ._cli import PROG, InputError
from ._validate import DEFAULTS

CURVE_POINTS = 20


def add_warmup_command(subparsers: Any) -> argparse.ArgumentParser:
    """Add the `warmup` subcommand (listed in `_cli._EXTRA_COMMANDS`)."""
    p = subparsers.add_parser(
        "warmup",
        help="compile the common programs into the compilation cache (run once after install)",
        description=(
            "Compile the programs of the common commands into the persistent compilation "
            "cache, so that later processes load them instead of compiling them: the "
            "default solve for each contact law (stick, slip, rounded), the gradient of "
            "the force with respect to E, and a fit of a "
            f"{CURVE_POINTS}-point gravity curve with --h0 (its data made with solve; its "
            "program serves fits under every contact law). "
            "One progress line per program with its time, then a summary with the cache "
            "directory. Damaged cache entries are removed first. Exit code: 0 all "
            "compiled, 1 some step failed, 2 the cache is off (MEMBRANE_JAX_CACHE_DIR=off, "
            "an unusable directory or jax_enable_compilation_cache=False): nothing would "
            "be kept."
        ),
        allow_abbrev=False,
    )
    p.set_defaults(handler=run_warmup)
    return p


def _solve_default(contact: str) -> Callable[[], Any]:
    def step() -> Any:
        from ._cli import _solve_cases

        records, _ = _solve_cases([dict(DEFAULTS, contact=contact)])
        return bool(records[0]["success"])

    return step


def _gradient() -> Any:
    import jax

    import membrane_jax as mj

    grad = jax.grad(lambda E: mj.solve(E=E, h0=DEFAULTS["h0"], depth=DEFAULTS["depth"]).force)
    return bool(abs(float(grad(DEFAULTS["E"]))) > 0)


_curve: dict[str, Any] = {}


def _make_curve() -> Any:
    import numpy as np

    import membrane_jax as mj

    depth = np.linspace(0.05, 1.0, CURVE_POINTS) * DEFAULTS["depth"]
    sol = mj.solve(**dict(DEFAULTS, depth=depth), throw=False)
    _curve.update(depth=depth, force=np.asarray(sol.force))
    return bool(np.all(sol.success))


def _fit_curve() -> Any:
    from . import _fit

    if "depth" not in _curve:
        _make_curve()
    result = _fit.fit(_curve["depth"], _curve["force"], DEFAULTS["h0"], contact="stick")
    return bool(result.success)


def warmup_steps() -> list[tuple[str, Callable[[], Any]]]:
    """The programs `membrane-jax warmup` compiles, in order: (label, function).

    Each function runs one entry point on the default case (so it compiles exactly that
    entry point's programs) and returns whether its answer was a success.
    """
    return [
        ("solve, stick (the default case)", _solve_default("stick")),
        ("solve, slip", _solve_default("slip")),
        ("solve, rounded", _solve_default("rounded")),
        ("jax.grad of the force with respect to E", _gradient),
        (f"solve, {CURVE_POINTS} depths (the curve fitted next)", _make_curve),
        (f"fit of a {CURVE_POINTS}-point gravity curve (stick, --h0)", _fit_curve),
    ]


class _Programs:
    """Counts the XLA programs compiled, loaded from the cache, and not cacheable (a host
    callback: JAX never writes those to the cache) while it is active."""

    COMPILE = "/jax/core/compile/backend_compile_duration"
    HIT = "/jax/compilation_cache/cache_hits"

    def __init__(self) -> None:
        self.compiles = 0
        self.hits = 0
        self.callbacks = 0

    def _duration(self, event: str, duration: float, **kwargs: Any) -> None:
        if event == self.COMPILE:
            self.compiles += 1

    def _event(self, event: str, **kwargs: Any) -> None:
        if event == self.HIT:
            self.hits += 1

    def __enter__(self) -> _Programs:
        import logging

        import jax.monitoring

        counter = self

        class _Callbacks(logging.Handler):
            def emit(self, record: logging.LogRecord) -> None:
                if "because it uses host callbacks" in record.getMessage():
                    counter.callbacks += 1

        self._handler = _Callbacks(logging.DEBUG)
        self._logger = logging.getLogger("jax._src.compiler")
        self._level = self._logger.level
        self._logger.addHandler(self._handler)
        self._logger.setLevel(logging.DEBUG)
        jax.monitoring.register_event_duration_secs_listener(self._duration)
        jax.monitoring.register_event_listener(self._event)
        return self

    def __exit__(self, *exc: Any) -> None:
        import jax.monitoring

        self._logger.removeHandler(self._handler)
        self._logger.setLevel(self._level)
        for name, listener in (
            ("unregister_event_duration_listener", self._duration),
            ("unregister_event_listener", self._event),
        ):
            unregister = getattr(jax.monitoring, name, None)
            if unregister is not None:
                unregister(listener)

    def summary(self) -> str:
        text = f"{self.compiles - self.hits} compiled, {self.hits} from the cache"
        if self.callbacks:
            text += f"; {self.callbacks} not cacheable (host callback)"
        return text


def _size(paths: list[str]) -> float:
    total = 0
    for path in paths:
        try:
            total += os.path.getsize(path)
        except OSError:
            pass
    return total / 2**20


def run_warmup(args: argparse.Namespace) -> int:
    """Run `membrane-jax warmup`; returns the exit code (InputError -> 2 via `main`)."""
    from . import _cache

    directory = _cache.cache_dir()
    if directory is None:
        raise InputError(
            "the persistent compilation cache is off (MEMBRANE_JAX_CACHE_DIR=off, an "
            "unusable cache directory, or jax_enable_compilation_cache=False), so the "
            "compiled programs would not be kept; unset MEMBRANE_JAX_CACHE_DIR or set it "
            "to a writable directory"
        )
    print(f"{PROG} warmup: compiling the common programs into {directory}", flush=True)
    removed = _cache.remove_damaged_entries(directory)
    if removed:
        print(f"  removed {len(removed)} damaged cache entr{'y' if len(removed) == 1 else 'ies'}")
    steps = warmup_steps()
    failed = []
    start = time.perf_counter()
    for i, (label, step) in enumerate(steps, 1):
        print(f"  [{i}/{len(steps)}] {label} ...", end="", flush=True)
        t0 = time.perf_counter()
        with _Programs() as programs:
            try:
                ok = step()
                error = None
            except Exception as e:  # a step that fails must not stop the others
                ok, error = False, f"{type(e).__name__}: {e}"
        elapsed = time.perf_counter() - t0
        counts = programs.summary()
        if error is not None:
            failed.append(label)
            print(f" FAILED after {elapsed:.1f} s ({counts}): {error}", flush=True)
        else:
            note = "" if ok else "; the case itself did not succeed"
            print(f" {elapsed:.1f} s ({counts}{note})", flush=True)
    entries = _cache.cache_entries(directory)
    total = time.perf_counter() - start
    print(
        f"{PROG} warmup: {len(steps) - len(failed)} of {len(steps)} steps in {total:.1f} s; "
        f"cache {directory}: {len(entries)} entries, {_size(entries):.1f} MiB",
        flush=True,
    )
    if failed:
        print(f"{PROG} warmup: failed: {', '.join(failed)}", file=sys.stderr)
        return 1
    return 0
