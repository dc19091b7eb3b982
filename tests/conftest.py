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
