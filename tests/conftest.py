"""Shared pytest set-up.

float64 is switched on before anything imports JAX (the solver requires it), and the
repository root is importable without an install.
"""

import os
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_compiled_programs():
    """Drop JAX's compiled programs after each test module.

    Every XLA:CPU executable keeps its machine code in memory mappings of its own. The
    default suite compiles well over a thousand programs in one process, and without this
    the process ran into the kernel's per-process mapping limit (`vm.max_map_count`,
    65530 here) and died with a segmentation fault inside XLA compilation (measured:
    ~20,000 mappings at 45 % of the suite). Modules rarely share compiled shapes, so the
    recompiles this costs are few.
    """
    yield
    import jax

    jax.clear_caches()


# Within a module: the slow fit tests compile several large programs per test (a fit
# with gravity compiles three, each segment count its own), and one module of them
# alone crossed the limit (segmentation fault in the 4th of 17 slow fit tests, session
# 15). So the caches are also dropped after any test that leaves more than
# `MAPPINGS_HIGH` (30,000) mappings; the default suite, ~20,000 at its peak per module,
# rarely triggers it.
@pytest.fixture(autouse=True)
def _release_compiled_programs_when_crowded():
    """Drop JAX's compiled programs after a test that left many mappings (see above)."""
    yield
    from membrane_jax._process import release_if_crowded

    release_if_crowded()
