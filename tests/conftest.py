"""Shared pytest set-up.

float64 is switched on before anything imports JAX (the solver requires it), and the
repository root is importable without an install.
"""

import os
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")
_ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, _ROOT)

# The suite's time is mostly XLA compilation (85 % of the workers' time, measured), and
# the pytest-xdist workers compile many of the same programs. JAX's persistent
# compilation cache shares them between the workers (and between runs), but a program
# with a host callback never hits it (the callback's address is part of the cache key).
# The only callbacks in the solver's programs are diffrax's checks of its inputs
# (`eqx.error_if`: dt0's sign, `SaveAt.ts` increasing and inside [t0, t1]), which the
# solver always satisfies; with
# `EQX_ON_ERROR=nan` equinox compiles such checks as "return NaN" instead of a
# callback (a NaN result is a failure to the solver, so a check that did fire would
# still fail its test). Both are set here, before equinox and JAX are imported; set
# MEMBRANE_JAX_TEST_CACHE to "" to switch the cache off, or to another directory.
os.environ.setdefault("EQX_ON_ERROR", "nan")
import jax  # noqa: E402
import pytest  # noqa: E402

from helpers import TEST_CACHE as _CACHE  # noqa: E402 (no JAX import there)

if _CACHE:
    jax.config.update("jax_compilation_cache_dir", _CACHE)


# Every XLA:CPU executable keeps its machine code in memory mappings of its own, and the
# default suite compiles well over a thousand programs in one process: without care the
# process ran into the kernel's per-process mapping limit (`vm.max_map_count`, 65530
# here) and died with a segmentation fault inside XLA compilation (measured: ~20,000
# mappings at 45 % of the suite; the slow fit tests, which compile several large
# programs per test, crossed it in one module). So JAX's compiled programs are dropped
# after any test that leaves more than `MAPPINGS_HIGH` (30,000) mappings, and only then,
# so that modules that need the same program share it (one solve program takes ~50 s to
# trace and compile here).
@pytest.fixture(autouse=True)
def _release_compiled_programs_when_crowded():
    """Drop JAX's compiled programs after a test that left many mappings (see above)."""
    yield
    from membrane_jax._process import release_if_crowded

    release_if_crowded()


# With `--dist loadfile` (pyproject.toml) each test file runs whole on one worker, and the
# files are handed out in collection order. The files that take longest (compiling
# programs no other file uses) go first, so that the workers finish together: in
# alphabetical order test_wrinkling.py (4-5 min) ran last, alone, while the other
# worker sat idle (measured).
LONGEST_FIRST = ("test_wrinkling.py", "test_study.py", "test_fit_noise.py", "test_prestretch.py")


def pytest_collection_modifyitems(session, config, items):
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))  # stable within a file
