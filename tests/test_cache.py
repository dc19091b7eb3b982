"""The persistent compilation cache (`membrane_jax._cache`).

Where the cache goes and which flags are set is decided at `import membrane_jax`, once
per process, so most tests run a fresh Python process on small jitted programs
(milliseconds to compile: with JAX's default threshold of 1 s none would be cached).
Every process gets its own `XDG_CACHE_HOME`, so no test touches the real cache.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import jax
import membrane_jax
import numpy as np
import pytest
from membrane_jax import _cache

ROOT = Path(__file__).resolve().parents[1]

# A child process: applies config updates given as JSON in argv[1] before the import,
# runs the small programs numbered in argv[2], and prints one JSON line.
CHILD = r"""
import json, os, sys, time, warnings
import jax
import jax.monitoring

for key, value in json.loads(sys.argv[1]).items():
    jax.config.update(key, value)
events = {"hits": 0, "misses": 0}

def count(event, **kwargs):
    if event == "/jax/compilation_cache/cache_hits":
        events["hits"] += 1
    elif event == "/jax/compilation_cache/cache_misses":
        events["misses"] += 1

jax.monitoring.register_event_listener(count)
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    import jax.numpy as jnp
    import membrane_jax as mj
    barrier = os.environ.get("TEST_BARRIER")
    if barrier:
        open(barrier + ".ready-" + str(os.getpid()), "w").close()
        while not os.path.exists(barrier):
            time.sleep(0.005)
    x = jnp.linspace(0.0, 1.0, 64)
    results = {}
    for i in json.loads(sys.argv[2]):
        def f(x, i=i):
            y = x
            for k in range(8):
                y = 0.5 * jnp.sin(y + 0.1 * k) + jnp.cos(x * (0.01 * i + 1.0))
            return jnp.sum(y) + i
        results[str(i)] = float(jax.jit(f)(x))
print(json.dumps({
    "cache_dir": mj.cache_dir(),
    "jax_dir": jax.config.jax_compilation_cache_dir,
    "min_time": jax.config.jax_persistent_cache_min_compile_time_secs,
    "min_size": jax.config.jax_persistent_cache_min_entry_size_bytes,
    "results": results,
    "warnings": [f"{w.category.__name__}: {w.message}" for w in caught],
    **events,
}))
"""


def expected(i: int) -> float:
    x = np.linspace(0.0, 1.0, 64)
    y = x
    for k in range(8):
        y = 0.5 * np.sin(y + 0.1 * k) + np.cos(x * (0.01 * i + 1.0))
    return float(np.sum(y) + i)


def child_env(tmp_path: Path, **extra: str) -> dict[str, str]:
    env = {
        k: v
        for k, v in os.environ.items()
        if not k.startswith(("JAX_", "MEMBRANE_JAX_", "XLA_")) and k != "EQX_ON_ERROR"
    }
    env["XDG_CACHE_HOME"] = str(tmp_path / "xdg")
    env["PYTHONPATH"] = str(ROOT)
    env.update(extra)
    return env


def start(env: dict[str, str], programs=(0,), config=None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", CHILD, json.dumps(config or {}), json.dumps(list(programs))],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def finish(proc: subprocess.Popen, timeout: float = 120) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err
    report = json.loads(out.strip().splitlines()[-1])
    for i, value in report["results"].items():
        assert value == pytest.approx(expected(int(i)), rel=1e-9), i
    report["stderr"] = err
    return report


def run(env: dict[str, str], programs=(0,), config=None) -> dict:
    return finish(start(env, programs, config))


def release_together(procs: list[subprocess.Popen], barrier: str, timeout: float = 120) -> None:
    """Wait until every child is ready at the barrier (its `<barrier>.ready-<pid>`
    file), then let them all go at once."""
    folder, stem = os.path.split(barrier)
    deadline = time.monotonic() + timeout
    while len([p for p in os.listdir(folder) if p.startswith(stem + ".ready-")]) < len(procs):
        assert time.monotonic() < deadline and all(p.poll() is None for p in procs)
        time.sleep(0.01)
    Path(barrier).touch()


def entries(path: Path) -> list[str]:
    return _cache.cache_entries(str(path))


# --------------------------------------------------------------------------- choice


def test_requested_dir_from_the_environment(tmp_path):
    xdg = str(tmp_path / "xdg")
    tag = _cache._version_tag()
    assert tag == (
        f"{membrane_jax.__version__}-jax{jax.__version__}-{__import__('jaxlib').__version__}"
    )
    assert _cache.requested_cache_dir({"XDG_CACHE_HOME": xdg}) == os.path.join(
        xdg, "membrane_jax", tag
    )
    home_default = os.path.join(os.path.expanduser("~"), ".cache", "membrane_jax", tag)
    assert _cache.requested_cache_dir({}) == home_default
    assert _cache.requested_cache_dir({"XDG_CACHE_HOME": "relative/dir"}) == home_default
    assert _cache.requested_cache_dir({"MEMBRANE_JAX_CACHE_DIR": "/some/where"}) == "/some/where"
    assert _cache.requested_cache_dir({"MEMBRANE_JAX_CACHE_DIR": "~/c"}) == os.path.expanduser(
        "~/c"
    )
    assert _cache.requested_cache_dir({"MEMBRANE_JAX_CACHE_DIR": "rel"}) == os.path.abspath("rel")
    for off in ("off", "OFF", " Off "):
        assert _cache.requested_cache_dir({"MEMBRANE_JAX_CACHE_DIR": off}) is None
    assert _cache.requested_cache_dir({"MEMBRANE_JAX_CACHE_DIR": "", "XDG_CACHE_HOME": xdg}) == (
        os.path.join(xdg, "membrane_jax", tag)
    )


def test_cache_dir_reports_jax_setting():
    # tests/conftest.py chose the suite's own directory before the import: it is kept.
    assert membrane_jax.cache_dir() == (jax.config.jax_compilation_cache_dir or None)


# ------------------------------------------------------------------ fresh processes


def test_default_dir_caches_every_program(tmp_path):
    report = run(child_env(tmp_path), programs=(0, 1))
    path = Path(report["cache_dir"])
    assert path == tmp_path / "xdg" / "membrane_jax" / _cache._version_tag()
    assert report["jax_dir"] == str(path)
    assert report["min_time"] == 0.0 and report["min_size"] == -1
    assert len(entries(path)) >= 2  # compiled in milliseconds, still written
    assert report["misses"] >= 2 and report["warnings"] == []
    again = run(child_env(tmp_path), programs=(0, 1))
    assert again["misses"] == 0 and again["hits"] >= 2


def test_env_var_moves_the_cache(tmp_path):
    target = tmp_path / "elsewhere" / "cache"
    report = run(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target)))
    assert report["cache_dir"] == str(target)
    assert entries(target) and not (tmp_path / "xdg").exists()


def test_off_switches_it_off(tmp_path):
    report = run(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR="off"))
    assert report["cache_dir"] is None and report["jax_dir"] is None
    assert report["min_time"] == 1.0 and report["min_size"] == 0  # JAX's defaults, untouched
    assert report["hits"] == report["misses"] == 0
    assert not (tmp_path / "xdg").exists()


def test_users_jax_dir_is_never_replaced(tmp_path):
    theirs = tmp_path / "theirs"
    env = child_env(
        tmp_path, JAX_COMPILATION_CACHE_DIR=str(theirs), MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "x")
    )
    report = run(env)
    assert report["cache_dir"] == report["jax_dir"] == str(theirs)
    assert entries(theirs) and not (tmp_path / "x").exists()
    # Set by jax.config.update before the import, and with the cache switched off.
    mine = tmp_path / "mine"
    report = run(child_env(tmp_path), config={"jax_compilation_cache_dir": str(mine)})
    assert report["cache_dir"] == str(mine) and entries(mine)
    report = run(child_env(tmp_path), config={"jax_enable_compilation_cache": False})
    assert report["cache_dir"] is None and report["misses"] == 0
    assert not (tmp_path / "xdg").exists()


def test_users_thresholds_are_kept(tmp_path):
    env = child_env(tmp_path, JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS="30")
    report = run(env, config={"jax_persistent_cache_min_entry_size_bytes": 123})
    assert report["min_time"] == 30.0 and report["min_size"] == 123
    assert entries(Path(report["cache_dir"])) == []  # nothing takes 30 s to compile


def test_unusable_dir_warns_once_and_runs(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a directory")
    for target in (blocker, blocker / "cache"):
        report = run(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target)), programs=(0, 1, 2))
        assert report["cache_dir"] is None and report["jax_dir"] is None
        (warning,) = report["warnings"]
        assert warning.startswith("CacheWarning: ") and str(target) in warning
        assert "cannot be used" in warning and "MEMBRANE_JAX_CACHE_DIR" in warning
    assert blocker.read_text() == "not a directory"


@pytest.mark.skipif(os.name != "posix" or os.geteuid() == 0, reason="root writes anywhere")
def test_read_only_dir_warns_and_runs(tmp_path):
    target = tmp_path / "ro"
    target.mkdir()
    target.chmod(0o500)
    try:
        report = run(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target)))
    finally:
        target.chmod(0o700)
    assert report["cache_dir"] is None
    assert len(report["warnings"]) == 1 and "cannot be used" in report["warnings"][0]


def test_write_probe_leaves_nothing(tmp_path):
    """The set-up's write test leaves nothing behind in a good directory."""
    target = tmp_path / "fine"
    run(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target)), programs=())
    assert [n for n in os.listdir(target) if not n.endswith("-cache")] == []


# ------------------------------------------------------------------ damaged entries


@pytest.mark.parametrize("damage", ["truncated", "empty", "garbage"])
def test_damaged_entry_warns_recompiles_and_is_removable(tmp_path, damage):
    target = tmp_path / "cache"
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target))
    run(env, programs=())
    before = set(entries(target))
    run(env, programs=(3,))
    (entry,) = set(entries(target)) - before  # program 3
    data = Path(entry).read_bytes()
    damaged = {"truncated": data[: len(data) // 2], "empty": b"", "garbage": os.urandom(999)}
    Path(entry).write_bytes(damaged[damage])
    report = run(env, programs=(3,))  # JAX: a warning, a compilation, the right answer
    (warning,) = report["warnings"]
    assert "Error reading persistent compilation cache entry" in warning
    assert Path(entry).read_bytes() == damaged[damage]  # JAX never replaces an entry
    assert _cache.remove_damaged_entries(str(target)) == [entry]
    assert _cache.remove_damaged_entries(str(target)) == []
    run(env, programs=(3,))  # written afresh
    clean = run(env, programs=(3,))
    assert clean["warnings"] == [] and clean["misses"] == 0 and clean["hits"] >= 1


def test_remove_damaged_entries_keeps_good_ones(tmp_path):
    from jax._src.compilation_cache import compress_executable

    good = tmp_path / "aaa-cache"
    good.write_bytes(compress_executable(b"\0\0\0\1" + b"executable" * 100))
    cut = tmp_path / "bbb-cache"
    cut.write_bytes(good.read_bytes()[:-7])
    empty = tmp_path / "ccc-cache"
    empty.write_bytes(b"")
    other = tmp_path / "notes.txt"
    other.write_bytes(b"")
    removed = _cache.remove_damaged_entries(str(tmp_path))
    assert removed == [str(cut), str(empty)]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["aaa-cache", "notes.txt"]
    assert _cache.remove_damaged_entries(str(tmp_path / "missing")) == []


# ---------------------------------------------------------------------- concurrency


def test_two_processes_fill_one_cache_at_once(tmp_path):
    """Two processes compile overlapping programs in lockstep on one new cache; a
    third reads every program back: right answers, no warnings, nothing recompiled."""
    target = tmp_path / "shared"
    barrier = str(tmp_path / "go")
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target), TEST_BARRIER=barrier)
    shared = list(range(12))
    procs = [start(env, shared + [100, 101, 102]), start(env, shared + [200, 201, 202])]
    release_together(procs, barrier)
    writers = [finish(p) for p in procs]
    for w in writers:
        assert not [m for m in w["warnings"] if "Error" in m], w["warnings"]
        assert w["hits"] + w["misses"] >= 15
    reader = run(
        child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(target)),
        programs=shared + [100, 101, 102, 200, 201, 202],
    )
    assert reader["warnings"] == [] and reader["misses"] == 0
    assert reader["hits"] >= 18
    assert _cache.remove_damaged_entries(str(target)) == []


# ------------------------------------------------------------------- the real solver


SOLVE_TWICE = r"""
import json, sys
import jax.monitoring

hits, traces = [], []
jax.monitoring.register_event_listener(
    lambda event, **kw: hits.append(1) if event == "/jax/compilation_cache/cache_hits" else None
)
jax.monitoring.register_event_duration_secs_listener(
    lambda event, duration, **kw: traces.append(kw.get("fun_name", "?"))
    if event == "/jax/core/compile/jaxpr_trace_duration" else None
)
import contextlib, io
from membrane_jax._cli import main

out = io.StringIO()
with contextlib.redirect_stdout(out):
    code = main(["solve", "--json"])
print(json.dumps({"code": code, "record": json.loads(out.getvalue()), "hits": len(hits), "traced": traces}))
"""


@pytest.mark.slow
@pytest.mark.integration
def test_solve_command_in_a_second_process_reads_the_cache(tmp_path):
    """`membrane-jax solve` twice, each in a fresh process, on one new cache: the second
    loads programs from it and prints the same answer (minutes: two real compilations
    of the default case's programs, less what the cache saves)."""
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "cache"))
    reports = []
    for _ in range(2):
        proc = subprocess.run(
            [sys.executable, "-c", SOLVE_TWICE],
            env=env,
            capture_output=True,
            text=True,
            timeout=1200,
        )
        assert proc.returncode == 0, proc.stderr
        reports.append(json.loads(proc.stdout.strip().splitlines()[-1]))
    cold, warm = reports
    assert cold["code"] == warm["code"] == 0
    assert cold["record"]["success"] is True and cold["record"] == warm["record"]
    assert cold["hits"] == 0 and warm["hits"] >= 1
    # The batch driver's program was loaded, not traced, in the second process (what
    # it traces is the call of the exported program).
    assert "_cold_batch" in cold["traced"], cold["traced"]
    assert "_cold_batch" not in warm["traced"] and "_cold_batch__exported" in warm["traced"], warm["traced"]


# --------------------------------------------------------------- exported programs

# A child process: a small jitted function with a pytree argument, a static argument
# (not first) and a keyword, kept as an exported program (`_programs.persistent`); the
# body counts how often it is traced. argv[1]: the shape of `x`; argv[2]: "callback" to
# put a host callback in the program.
PROGRAM_CHILD = r"""
import json, os, sys, time
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import membrane_jax
from membrane_jax import _programs

traced = []


class Pair(eqx.Module):
    p: jax.Array
    q: jax.Array
    label: str = eqx.field(static=True)


def body(pair, power, x, *, scale):
    traced.append(1)
    if sys.argv[2] == "callback":
        jax.debug.callback(lambda v: None, x)
    y = jnp.sin(x) ** power * pair.p + pair.q
    return {"y": y * scale, "pair": Pair(jnp.sum(y), scale * 2.0, pair.label + "!")}


f = _programs.persistent(jax.jit(body, static_argnums=(1,)), static_argnums=(1,))
barrier = os.environ.get("TEST_BARRIER")
if barrier:
    open(barrier + ".ready-" + str(os.getpid()), "w").close()
    while not os.path.exists(barrier):
        time.sleep(0.005)
n = int(sys.argv[1])
x = np.linspace(0.0, 1.0, n)
out = f(Pair(np.float64(2.0), np.arange(n) * 0.5, "a"), 3, x, scale=np.float64(1.5))
# Traced inputs take the plain path (and still work).
g = jax.grad(lambda s: f(Pair(np.float64(2.0), np.zeros(n), "a"), 3, x, scale=s)["pair"].q)(1.0)
print(json.dumps({
    "traced": len(traced),
    "y": np.asarray(out["y"]).tolist(),
    "sum": float(out["pair"].p), "q": float(out["pair"].q), "label": out["pair"].label,
    "type": type(out["pair"]).__name__, "grad": float(g),
    "dir": _programs.program_dir(),
}))
"""


def run_program(env, n=16, mode="plain", timeout=120) -> dict:
    proc = start_program(env, n, mode)
    return finish_program(proc, timeout)


def start_program(env, n=16, mode="plain") -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-c", PROGRAM_CHILD, str(n), mode], env=env,
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


def finish_program(proc, timeout=120) -> dict:
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err
    report = json.loads(out.strip().splitlines()[-1])
    n = len(report["y"])
    x = np.linspace(0.0, 1.0, n)
    y = np.sin(x) ** 3 * 2.0 + np.arange(n) * 0.5
    np.testing.assert_allclose(report["y"], 1.5 * y, rtol=1e-14)
    assert report["sum"] == pytest.approx(np.sum(y), rel=1e-14)
    assert report["q"] == 3.0 and report["label"] == "a!" and report["type"] == "Pair"
    assert report["grad"] == 2.0
    report["stderr"] = err
    return report


def program_files(path) -> list[Path]:
    return sorted(Path(path).glob("*.jaxexport")) if path else []


def test_exported_program_is_traced_once_across_processes(tmp_path):
    """The first process traces the function and writes its exported program; a
    second, with the same shapes, loads it (no tracing) and gets the same answer bit
    for bit; another shape is a new program."""
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "cache"))
    first = run_program(env)
    assert first["traced"] >= 1 and first["dir"] == str(tmp_path / "cache" / "programs")
    assert len(program_files(first["dir"])) == 1
    second = run_program(env)
    # The gradient's call is traced (traced inputs run the plain jit); the concrete
    # call is not.
    assert second["traced"] == first["traced"] - 1
    assert second["y"] == first["y"] and second["sum"] == first["sum"]
    other = run_program(env, n=8)
    assert other["traced"] == first["traced"] and len(program_files(first["dir"])) == 2
    # A setting read while tracing (equinox's error mode) is a new program too.
    moded = run_program({**env, "EQX_ON_ERROR": "nan"})
    assert moded["traced"] == first["traced"] and len(program_files(first["dir"])) == 3


def test_damaged_program_file_is_exported_again(tmp_path):
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "cache"))
    first = run_program(env)
    (path,) = program_files(first["dir"])
    path.write_bytes(path.read_bytes()[: 100])
    again = run_program(env)
    assert again["traced"] == first["traced"] and "Traceback" not in again["stderr"]
    assert run_program(env)["traced"] == first["traced"] - 1  # replaced by a whole one


def test_programs_off_with_the_cache_and_callbacks_never_exported(tmp_path):
    off = run_program(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR="off"))
    assert off["dir"] is None
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "cache"))
    first = run_program(env, mode="callback")
    assert program_files(first["dir"]) == []
    assert run_program(env, mode="callback")["traced"] == first["traced"]


def test_two_processes_export_one_program_at_once(tmp_path):
    barrier = str(tmp_path / "go")
    env = child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "cache"), TEST_BARRIER=barrier)
    procs = [start_program(env), start_program(env)]
    release_together(procs, barrier)
    writers = [finish_program(p) for p in procs]
    directory = writers[0]["dir"]
    assert len(program_files(directory)) == 1 and not list(Path(directory).glob(".tmp-*"))
    reader = run_program(child_env(tmp_path, MEMBRANE_JAX_CACHE_DIR=str(tmp_path / "cache")))
    assert reader["traced"] == writers[0]["traced"] - 1


@pytest.mark.parametrize("cache", ["on", "off"])
def test_scalars_of_any_type_run_one_compiled_program(cache):
    """A kept program called with the same values as a Python float, a NumPy scalar and
    a weak-typed JAX scalar compiles once, with the cache on and off (a weak-typed
    input made `jit` trace and compile the whole program again)."""
    import jax.monitoring
    import jax.numpy as jnp
    from membrane_jax import _programs

    def scaled(x, s):
        return x * s

    scaled.__qualname__ = f"scaled_{cache}_{time.time_ns()}"  # a program of its own
    program = _programs.persistent(jax.jit(scaled))
    enabled = jax.config.jax_enable_compilation_cache
    jax.config.update("jax_enable_compilation_cache", cache == "on")
    events = []

    def record(event, duration, **kwargs):
        if event in ("/jax/core/compile/jaxpr_trace_duration", "/jax/core/compile/backend_compile_duration"):
            events.append((event, kwargs.get("fun_name")))

    try:
        assert (_programs.program_dir() is not None) == (cache == "on")
        np.testing.assert_array_equal(program(np.ones(3), 2.0), 2.0)
        scalars = (np.float64(2.0), jnp.asarray(2.0), 2.0)
        jax.monitoring.register_event_duration_secs_listener(record)
        for s in scalars:
            np.testing.assert_array_equal(program(np.ones(3), s), 2.0)
    finally:
        jax.monitoring.unregister_event_duration_listener(record)
        jax.config.update("jax_enable_compilation_cache", enabled)
    assert events == []
