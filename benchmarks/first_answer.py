"""Time to first answer: each entry point in a fresh process, cold and with the cache warm.

For each entry point (the `membrane-jax solve` and `membrane-jax fit` commands, the
default `solve`, a 200-case batch, `jax.grad` of the force, `sweep`, and
`import membrane_jax` alone) this runs two fresh Python processes one after the other
on the same, initially empty, compilation cache directory (`MEMBRANE_JAX_CACHE_DIR`,
a temporary directory per entry point): *cold* (empty cache) and *warm* (the cache
the cold process filled). For each it reports the wall time of the whole process
(interpreter start to exit) and, inside it, the import time (JAX included), the time spent tracing
(`/jax/core/compile/jaxpr_trace_duration`), lowering to MLIR
(`.../jaxpr_to_mlir_module_duration`) and in the backend
(`.../backend_compile_duration`: XLA compilation, or loading from the cache), the
persistent cache's hits and misses, and the programs compiled, each with its times
and whether it was a cache hit, a miss, or not cacheable (a host callback). Nested
traces are counted once (the union of the time spans).

The fit entry point fits a 20-point gravity curve (stick, E = 1 MPa, h0 = 1 mm,
depth 0.3-6 mm) made with `solve` in a preparatory process on a cache of its own.

Run time: the solver's programs take 30-200 s each to compile on a 2-core machine, so
a full run takes tens of minutes cold (the warm half takes seconds per entry point);
`--quick` runs only the entry points with targets (import, `membrane-jax solve`,
`membrane-jax fit`), `--only NAME` chosen ones.

Writes the table to stdout and to `benchmarks/results/first_answer.md` (`--out`), with
each process's program list below it.

Usage: python benchmarks/first_answer.py [--quick] [--only NAME ...] [--out FILE]
       [--env KEY=VALUE ...] [--timeout SECONDS]
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from typing import Any

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(HERE)
DEFAULT_OUT = os.path.join(HERE, "results", "first_answer.md")

CURVE_E = 1e6
CURVE_H0 = 1e-3
CURVE_POINTS = 20

# name -> (what it runs, Python code run in the child after `import membrane_jax as mj`;
# `CURVE` is the path of the fit's CSV).
ENTRIES: dict[str, tuple[str, str]] = {
    "import": ("import membrane_jax", "pass"),
    "cli-solve": (
        "membrane-jax solve",
        "from membrane_jax._cli import main\nEXIT = main(['solve'])",
    ),
    "cli-fit": (
        f"membrane-jax fit (a {CURVE_POINTS}-point gravity curve) --h0 1e-3",
        "from membrane_jax._cli import main\nEXIT = main(['fit', CURVE, '--h0', '1e-3'])",
    ),
    "solve": (
        "solve(E=1e6, h0=1e-3, depth=6e-3)",
        "sol = mj.solve(E=1e6, h0=1e-3, depth=6e-3)\nprint(float(sol.force))",
    ),
    "batch": (
        "solve(E=np.logspace(4, 7, 200), h0=1e-3, depth=6e-3, throw=False)",
        "import numpy as np\n"
        "sol = mj.solve(E=np.logspace(4, 7, 200), h0=1e-3, depth=6e-3, throw=False)\n"
        "print(int(np.sum(sol.success)), 'of 200 solved')",
    ),
    "grad": (
        "jax.grad(lambda E: solve(E=E, h0=1e-3, depth=6e-3).force)(1e6)",
        "import jax\n"
        "print(float(jax.grad(lambda E: mj.solve(E=E, h0=1e-3, depth=6e-3).force)(1e6)))",
    ),
    "sweep": (
        "sweep(E=[1e5, 1e6, 1e7], depth=[2e-3, 4e-3, 6e-3])",
        "res = mj.sweep(E=[1e5, 1e6, 1e7], depth=[2e-3, 4e-3, 6e-3], progress=False)\n"
        "print(int(res.success.sum()), 'of 9 solved')",
    ),
}
QUICK = ("import", "cli-solve", "cli-fit")
TARGETS = {"import": (2.0, 2.0), "cli-solve": (20.0, 3.0), "cli-fit": (40.0, 4.0)}
SMALL_PROGRAM_S = 0.5


# --------------------------------------------------------------------------- child


def _union(spans: list[tuple[float, float]]) -> float:
    total, end = 0.0, -float("inf")
    for a, b in sorted(spans):
        if b <= end:
            continue
        total += b - max(a, end)
        end = b
    return total


def child(name: str, result_path: str, curve: str | None) -> int:
    """Run one entry point in this (fresh) process and write its measurements as JSON."""
    t_start = time.perf_counter()
    import logging

    import jax.monitoring

    events = {
        "/jax/core/compile/jaxpr_trace_duration": "trace",
        "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower",
        "/jax/core/compile/backend_compile_duration": "compile",
    }
    spans: dict[str, list[tuple[float, float]]] = {k: [] for k in events.values()}
    programs: list[dict[str, Any]] = []
    counts = {"hits": 0, "misses": 0}
    # The compiler logs a program's fate inside its backend compilation, which ends
    # (and is recorded) after: the fates logged since the last compilation are its own.
    pending: list[str] = []

    def on_span(event: str, start: float, end: float, **kw: Any) -> None:
        kind = events.get(event)
        if kind is None:
            return
        spans[kind].append((start, end))
        if kind == "compile":
            fate = next((f for f in ("callback", "hit", "miss") if f in pending), "uncached")
            pending.clear()
            programs.append(
                {"name": str(kw.get("fun_name", "?")), "compile_s": end - start, "fate": fate}
            )

    def on_event(event: str, **kw: Any) -> None:
        if event == "/jax/compilation_cache/cache_hits":
            counts["hits"] += 1
        elif event == "/jax/compilation_cache/cache_misses":
            counts["misses"] += 1

    class Fates(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            text = record.getMessage()
            for marker, fate in (
                ("Persistent compilation cache hit for '", "hit"),
                ("PERSISTENT COMPILATION CACHE MISS for '", "miss"),
                ("because it uses host callbacks", "callback"),
            ):
                if marker in text:
                    pending.append(fate)

    jax.monitoring.register_event_time_span_listener(on_span)
    jax.monitoring.register_event_listener(on_event)
    compiler_log = logging.getLogger("jax._src.compiler")
    compiler_log.setLevel(logging.DEBUG)
    compiler_log.addHandler(Fates())
    compiler_log.propagate = False

    import membrane_jax as mj

    import_s = time.perf_counter() - t_start
    namespace: dict[str, Any] = {"mj": mj, "CURVE": curve, "EXIT": 0}
    t_run = time.perf_counter()
    exec(ENTRIES[name][1], namespace)
    run_s = time.perf_counter() - t_run

    result = {
        "name": name,
        "cache_dir": mj.cache_dir(),
        "exit": int(namespace["EXIT"] or 0),
        "import_s": import_s,
        "run_s": run_s,
        "trace_s": _union(spans["trace"]),
        "lower_s": _union(spans["lower"]),
        "compile_s": _union(spans["compile"]),
        "hits": counts["hits"],
        "misses": counts["misses"],
        "programs": programs,
    }
    with open(result_path, "w") as f:
        json.dump(result, f)
    if name.startswith("cli-"):
        # The console script's exit (`membrane_jax._cli.entry`): no JAX clean-up.
        from membrane_jax._cli import exit_promptly

        exit_promptly(0)
    return 0


# --------------------------------------------------------------------------- parent


def _run_child(
    name: str, cache: str, curve: str | None, env_extra: dict[str, str], timeout: float
) -> dict[str, Any]:
    with tempfile.NamedTemporaryFile(suffix=".json", delete=False) as f:
        result_path = f.name
    env = dict(os.environ, MEMBRANE_JAX_CACHE_DIR=cache, **env_extra)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    argv = [sys.executable, os.path.abspath(__file__), "--child", name, result_path]
    if curve is not None:
        argv.append(curve)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run(argv, env=env, capture_output=True, text=True, timeout=timeout)
        wall = time.perf_counter() - t0
        code, stderr = proc.returncode, proc.stderr
    except subprocess.TimeoutExpired:
        wall, code, stderr = time.perf_counter() - t0, None, f"timed out after {timeout:.0f} s"
    try:
        with open(result_path) as f:
            result = json.load(f)
    except (OSError, ValueError):
        result = {"name": name, "programs": []}
    os.unlink(result_path)
    result.update(wall_s=wall, process_exit=code)
    if code != 0:
        result["error"] = stderr.strip().splitlines()[-1] if stderr.strip() else f"exit {code}"
    return result


def _make_curve(directory: str, env_extra: dict[str, str], timeout: float) -> str:
    path = os.path.join(directory, "curve.csv")
    code = (
        "import numpy as np, membrane_jax as mj\n"
        f"d = np.linspace(3e-4, 6e-3, {CURVE_POINTS})\n"
        f"F = np.asarray(mj.solve(E={CURVE_E!r}, h0={CURVE_H0!r}, depth=d).force)\n"
        f"with open({path!r}, 'w') as f:\n"
        "    f.write('depth,force\\n')\n"
        "    f.writelines(f'{x!r},{y!r}\\n' for x, y in zip(d.tolist(), F.tolist()))\n"
    )
    env = dict(os.environ, MEMBRANE_JAX_CACHE_DIR=os.path.join(directory, "curve-cache"))
    env.update(env_extra)
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=timeout)
    return path


def _fmt(x: Any, digits: int = 1) -> str:
    return "n/a" if x is None else f"{x:.{digits}f}"


def _row(name: str, phase: str, r: dict[str, Any]) -> str:
    target = TARGETS.get(name)
    limit = None if target is None else target[0 if phase == "cold" else 1]
    verdict = "" if limit is None else ("ok" if r["wall_s"] <= limit else "over")
    n_programs = len(r.get("programs", []))
    cells = [
        name,
        phase,
        _fmt(r["wall_s"]),
        "" if limit is None else f"<= {limit:g} ({verdict})",
        _fmt(r.get("import_s")),
        _fmt(r.get("trace_s")),
        _fmt(r.get("lower_s")),
        _fmt(r.get("compile_s")),
        str(n_programs),
        f"{r.get('hits', 0)}/{r.get('misses', 0)}",
        str(sum(p.get("fate") == "callback" for p in r.get("programs", []))),
        r.get("error", "ok" if r.get("exit", 0) == 0 else f"exit {r.get('exit')}"),
    ]
    return "| " + " | ".join(cells) + " |"


HEADER = (
    "| entry | cache | wall [s] | target [s] | import [s] | trace [s] | lower [s] "
    "| backend [s] | programs | hits/misses | callback | outcome |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def _programs(name: str, phase: str, r: dict[str, Any]) -> list[str]:
    programs = r.get("programs", [])
    big = [p for p in programs if p["compile_s"] >= SMALL_PROGRAM_S]
    small = [p for p in programs if p["compile_s"] < SMALL_PROGRAM_S]
    lines = [f"- `{name}` {phase}: {len(programs)} programs"]
    for p in sorted(big, key=lambda p: -p["compile_s"]):
        lines.append(f"  - `{p['name']}`: {p['compile_s']:.1f} s, {p['fate']}")
    if small:
        fates: dict[str, int] = {}
        for p in small:
            fates[p["fate"]] = fates.get(p["fate"], 0) + 1
        tally = ", ".join(f"{n} {f}" for f, n in sorted(fates.items()))
        total = sum(p["compile_s"] for p in small)
        lines.append(
            f"  - {len(small)} programs under {SMALL_PROGRAM_S} s each "
            f"({total:.1f} s in all; {tally})"
        )
    return lines


def _machine() -> str:
    import importlib.metadata

    try:
        commit = (
            subprocess.run(
                ["git", "-C", ROOT, "rev-parse", "--short", "HEAD"], capture_output=True, text=True
            ).stdout.strip()
            or "? (not a git checkout)"
        )
        changes = subprocess.run(
            ["git", "-C", ROOT, "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
        ).stdout.strip()
        if changes:
            commit += " with uncommitted changes"
    except OSError:
        commit = "?"
    versions = ", ".join(
        f"{p} {importlib.metadata.version(p)}"
        for p in ("membrane_jax", "jax", "jaxlib", "equinox", "diffrax")
    )
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "?"
    return (
        f"{platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}, {versions}; commit {commit}; load average "
        f"{load} at the start; {datetime.datetime.now().isoformat(timespec='seconds')}"
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--only",
        nargs="+",
        choices=list(ENTRIES),
        metavar="NAME",
        help=f"run only these entry points ({', '.join(ENTRIES)})",
    )
    parser.add_argument(
        "--quick",
        action="store_true",
        help=f"only the entry points with targets ({', '.join(QUICK)})",
    )
    parser.add_argument("--out", default=DEFAULT_OUT, help="markdown file for the table")
    parser.add_argument(
        "--env",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="extra environment for the measured processes (e.g. EQX_ON_ERROR=nan)",
    )
    parser.add_argument(
        "--timeout",
        type=float,
        default=1800.0,
        help="seconds allowed to one process (default 1800)",
    )
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--child"]:
        return child(argv[1], argv[2], argv[3] if len(argv) > 3 else None)
    args = build_parser().parse_args(argv)
    names = args.only or (list(QUICK) if args.quick else list(ENTRIES))
    env_extra = dict(kv.split("=", 1) for kv in args.env)
    header = _machine()
    if env_extra:
        header += f"; environment {env_extra}"
    print(header, flush=True)
    print(HEADER, flush=True)
    rows, details = [], []
    with tempfile.TemporaryDirectory(prefix="first_answer-") as work:
        curve = _make_curve(work, env_extra, args.timeout) if "cli-fit" in names else None
        for name in names:
            cache = os.path.join(work, f"cache-{name}")
            os.makedirs(cache)
            for phase in ("cold", "warm"):
                r = _run_child(name, cache, curve, env_extra, args.timeout)
                rows.append(_row(name, phase, r))
                details.extend(_programs(name, phase, r))
                print(rows[-1], flush=True)
    text = "\n".join(
        [
            "# Time to first answer (`benchmarks/first_answer.py`)",
            "",
            header,
            "",
            "Each row is one fresh process; cold: an empty compilation cache, warm: the cache "
            "filled by the cold process just before. wall: the whole process; backend: XLA "
            "compilation or loading from the cache; hits/misses: persistent-cache reads that "
            "found / did not find the program; callback: programs never cached (they contain "
            "a host callback).",
            "",
            "| entry | runs |",
            "|---|---|",
            *(f"| `{n}` | `{ENTRIES[n][0]}` |" for n in names),
            "",
            HEADER,
            *rows,
            "",
            "## Programs compiled",
            "",
            *details,
            "",
        ]
    )
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"written to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
