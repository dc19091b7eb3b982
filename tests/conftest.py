"""Shared pytest set-up.

float64 is switched on before anything imports JAX (the solver requires it), and the
repository root is importable without an install.
"""

import os
import sys

os.environ.setdefault("JAX_ENABLE_X64", "1")
sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


import pytest  # noqa: E402


# Every XLA:CPU executable keeps its machine code in memory mappings of its own, and the
# default suite compiles well over a thousand programs in one process: without care the
# process ran into the kernel's per-process mapping limit (`vm.max_map_count`, 65530
# here) and died with a segmentation fault inside XLA compilation (measured: ~20,000
# mappings at 45 % of the suite; the slow fit tests, which compile several large
# programs per test, crossed it in one module, session 15). So JAX's compiled programs
# are dropped after any test that leaves more than `MAPPINGS_HIGH` (30,000) mappings,
# and only then, so that modules that need the same program share it. Until session 26
# they were also dropped after every module, and each module compiled its programs
# again (one solve program takes ~50 s to trace and compile here, measured session 26).
@pytest.fixture(autouse=True)
def _release_compiled_programs_when_crowded():
    """Drop JAX's compiled programs after a test that left many mappings (see above)."""
    yield
    from membrane_jax._process import release_if_crowded

    release_if_crowded()
