"""Where the test suite's time goes: JAX tracing and XLA compilation per test.

A pytest plugin that sums JAX's compile-time events (`jax.monitoring`: tracing,
lowering to MLIR, XLA compilation) for every test and appends one JSON line per test
to the file named by `$PROBE_OUT` (default `compile_probe.jsonl`); run as a script it
summarises such a file per test file and lists the slowest tests. Works with
pytest-xdist (each worker appends its own lines).

    PYTHONPATH=benchmarks PROBE_OUT=/tmp/probe.jsonl python -m pytest -p compile_probe
    python benchmarks/compile_probe.py /tmp/probe.jsonl

Times are seconds of wall time in the worker that ran the test (with two workers on
two cores, compilation in one slows the other).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import time

_TRACE = "/jax/core/compile/jaxpr_trace_duration"
_LOWER = "/jax/core/compile/jaxpr_to_mlir_module_duration"
_COMPILE = "/jax/core/compile/backend_compile_duration"
_HIT = "/jax/compilation_cache/cache_hits"
_MISS = "/jax/compilation_cache/cache_misses"
_acc: dict = {}


def _listener(event, duration, **kwargs):
    _acc[event] = _acc.get(event, 0.0) + duration
    _acc[event + "#n"] = _acc.get(event + "#n", 0) + 1


def _event_listener(event, **kwargs):
    if event in (_HIT, _MISS):
        _acc[event] = _acc.get(event, 0) + 1


def pytest_configure(config):
    import jax.monitoring

    jax.monitoring.register_event_duration_secs_listener(_listener)
    jax.monitoring.register_event_listener(_event_listener)


def _hookwrapper(f):
    import pytest

    return pytest.hookimpl(hookwrapper=True)(f)


@_hookwrapper
def pytest_runtest_protocol(item, nextitem):
    _acc.clear()
    start = time.perf_counter()
    yield
    record = {"id": item.nodeid, "wall": time.perf_counter() - start, **_acc}
    with open(os.environ.get("PROBE_OUT", "compile_probe.jsonl"), "a") as f:
        f.write(json.dumps(record) + "\n")


def summarise(path: str, top: int = 20) -> str:
    rows = [json.loads(line) for line in open(path)]
    lines = []
    tot = {k: sum(r.get(k, 0.0) for r in rows) for k in ("wall", _TRACE, _LOWER, _COMPILE)}
    lines.append(
        f"{len(rows)} tests: {tot['wall']:.0f} s in the workers, of which XLA compilation "
        f"{tot[_COMPILE]:.0f} s, tracing {tot[_TRACE]:.0f} s, lowering {tot[_LOWER]:.0f} s; "
        f"{sum(r.get(_COMPILE + '#n', 0) for r in rows)} programs compiled, persistent "
        f"cache {sum(r.get(_HIT, 0) for r in rows)} hits, {sum(r.get(_MISS, 0) for r in rows)} misses"
    )
    by_file = collections.defaultdict(lambda: [0, 0.0, 0.0, 0.0])
    for r in rows:
        b = by_file[r["id"].split("::")[0]]
        b[0] += 1
        b[1] += r["wall"]
        b[2] += r.get(_COMPILE, 0.0)
        b[3] += r.get(_TRACE, 0.0)
    lines += ["", "| file | tests | wall (s) | compile (s) | trace (s) |", "|---|---|---|---|---|"]
    for f, (n, w, c, t) in sorted(by_file.items(), key=lambda kv: -kv[1][1]):
        lines.append(f"| {f} | {n} | {w:.0f} | {c:.0f} | {t:.0f} |")
    lines += ["", "| test | wall (s) | compile (s) | programs | trace (s) |", "|---|---|---|---|---|"]
    for r in sorted(rows, key=lambda r: -r["wall"])[:top]:
        lines.append(f"| {r['id']} | {r['wall']:.0f} | {r.get(_COMPILE, 0.0):.0f} | "
                     f"{r.get(_COMPILE + '#n', 0)} | {r.get(_TRACE, 0.0):.0f} |")
    return "\n".join(lines)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("path", help="JSON lines written by the plugin")
    ap.add_argument("--top", type=int, default=20, help="slowest tests listed")
    print(summarise(ap.parse_args().path, ap.parse_args().top))


if __name__ == "__main__":
    main()
